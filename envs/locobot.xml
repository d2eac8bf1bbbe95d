<!-- LoCoBot navigation: a home-like room [-3,3]x[-2,2] with box furniture.
     Geoms named furn_* and wall_* are the obstacles (axis-aligned boxes); the env reads
     their footprints from the compiled model, so the layout lives only here.
     Colours avoid saturated red and blue: those are the robot's two markers. -->
<mujoco model="locobot_room">
  <compiler angle="radian"/>
  <option timestep="0.01" gravity="0 0 0"/>
  <visual>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <quality shadowsize="0"/>
  </visual>
  <asset>
    <material name="marker_red" rgba="1 0 0 1" emission="1" specular="0" shininess="0"/>
    <material name="marker_blue" rgba="0 0 1 1" emission="1" specular="0" shininess="0"/>
  </asset>
  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="obstacle">
      <geom type="box" contype="1" conaffinity="1"/>
    </default>
  </default>
  <worldbody>
    <light directional="true" pos="0 0 5" dir="0 0 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
    <geom name="floor" type="plane" size="3.2 2.2 0.1" rgba="0.86 0.86 0.82 1"/>

    <geom name="wall_n" class="obstacle" pos="0 2.05 0.15" size="3.1 0.05 0.15" rgba="0.35 0.35 0.35 1"/>
    <geom name="wall_s" class="obstacle" pos="0 -2.05 0.15" size="3.1 0.05 0.15" rgba="0.35 0.35 0.35 1"/>
    <geom name="wall_e" class="obstacle" pos="3.05 0 0.15" size="0.05 2.1 0.15" rgba="0.35 0.35 0.35 1"/>
    <geom name="wall_w" class="obstacle" pos="-3.05 0 0.15" size="0.05 2.1 0.15" rgba="0.35 0.35 0.35 1"/>

    <geom name="furn_couch" class="obstacle" pos="-1.3 -0.5 0.225" size="0.35 0.9 0.225" rgba="0.36 0.46 0.30 1"/>
    <geom name="furn_tv_stand" class="obstacle" pos="-2.8 -0.5 0.25" size="0.2 0.6 0.25" rgba="0.25 0.25 0.22 1"/>
    <geom name="furn_table" class="obstacle" pos="0.4 0.3 0.25" size="0.6 0.4 0.25" rgba="0.62 0.55 0.42 1"/>
    <geom name="furn_chair_1" class="obstacle" pos="0.4 -0.35 0.225" size="0.2 0.2 0.225" rgba="0.55 0.52 0.35 1"/>
    <geom name="furn_chair_2" class="obstacle" pos="0.4 0.95 0.225" size="0.2 0.2 0.225" rgba="0.55 0.52 0.35 1"/>
    <geom name="furn_chair_3" class="obstacle" pos="1.3 0.3 0.225" size="0.2 0.2 0.225" rgba="0.55 0.52 0.35 1"/>
    <geom name="furn_counter" class="obstacle" pos="1.9 1.65 0.3" size="1.1 0.35 0.3" rgba="0.70 0.70 0.66 1"/>

    <camera name="top" pos="0 0 6" xyaxes="1 0 0 0 1 0" fovy="55.4"/>
    <camera name="overhead" pos="0 0 6" xyaxes="1 0 0 0 1 0" fovy="48"/>

    <body name="robot" pos="0 0 0">
      <joint name="robot_x" type="slide" axis="1 0 0"/>
      <joint name="robot_y" type="slide" axis="0 1 0"/>
      <joint name="robot_yaw" type="hinge" axis="0 0 1"/>
      <geom name="robot_base" type="cylinder" size="0.18 0.1" pos="0 0 0.1" contype="2" conaffinity="1"
            rgba="0.2 0.2 0.2 1" mass="5"/>
      <geom name="robot_mast" type="cylinder" size="0.03 0.3" pos="0 0 0.4" rgba="0.3 0.3 0.3 1" mass="0.5"/>
      <geom name="robot_plate" type="box" size="0.16 0.08 0.005" pos="0 0 0.69" rgba="0.95 0.95 0.95 1" mass="0.1"/>
      <geom name="marker_red" type="cylinder" size="0.05 0.005" pos="0.1 0 0.7" material="marker_red"
            mass="0.01"/>
      <geom name="marker_blue" type="cylinder" size="0.05 0.005" pos="-0.1 0 0.7" material="marker_blue"
            mass="0.01"/>
    </body>

    <body name="ghost" mocap="true" pos="0 0 -5">
      <geom name="ghost_base" type="cylinder" size="0.18 0.01" pos="0 0 0.8" rgba="0.1 0.8 0.2 0.45"/>
      <geom name="ghost_heading" type="box" size="0.12 0.03 0.01" pos="0.12 0 0.82" rgba="0.05 0.45 0.1 0.8"/>
    </body>
  </worldbody>
</mujoco>
