<!-- Block Pusher: a Sawyer-like finger (mocap cylinder) pushes a puck on a table with
     two wall boxes (GEAR layout). The puck slides on x/y slide joints whose damping
     and friction loss stand in for table friction; gravity acts along z only, so it
     never moves the puck. The puck's joint ranges keep it where the finger can always get
     behind it (the hand range shrunk by the finger-puck contact distance 0.035). Geoms named wall_* are read by the env as hand obstacles. -->
<mujoco model="block_pusher">
  <compiler angle="radian"/>
  <option timestep="0.0025" gravity="0 0 -9.81">
    <flag warmstart="disable"/>
  </option>
  <visual>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <quality shadowsize="0"/>
  </visual>
  <asset>
    <material name="puck_red" rgba="0.9 0.1 0.1 1" emission="0.6" specular="0" shininess="0"/>
  </asset>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light directional="true" pos="0 0.6 2" dir="0 0 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0.6 -0.05" size="1 1 0.1" rgba="0.3 0.3 0.32 1"/>
    <geom name="table" type="box" pos="0 0.6 -0.01" size="0.4 0.2 0.01" rgba="0.78 0.74 0.66 1"/>
    <geom name="wall_1" type="box" pos="-0.1 0.5 0.03" size="0.025 0.15 0.03" contype="1" conaffinity="1"
          rgba="0.3 0.3 0.3 1"/>
    <geom name="wall_2" type="box" pos="0.1 0.7 0.03" size="0.025 0.15 0.03" contype="1" conaffinity="1"
          rgba="0.3 0.3 0.3 1"/>
    <camera name="top" pos="0 0.6 1.0" xyaxes="1 0 0 0 1 0" fovy="45.6"/>

    <body name="puck" pos="0 0 0">
      <joint name="puck_x" type="slide" axis="1 0 0" limited="true" range="-0.265 0.265"
             damping="0.5" frictionloss="0.05"/>
      <joint name="puck_y" type="slide" axis="0 1 0" limited="true" range="0.485 0.715"
             damping="0.5" frictionloss="0.05"/>
      <geom name="puck" type="cylinder" size="0.02 0.015" pos="0 0 0.015" mass="0.2"
            contype="3" conaffinity="3" condim="3" friction="0.1 0.005 0.0001" solref="0.005 1" material="puck_red"/>
    </body>

    <body name="hand" mocap="true" pos="0 0 0">
      <geom name="finger" type="cylinder" size="0.015 0.03" pos="0 0 0.03" contype="2" conaffinity="2"
            condim="3" friction="0.1 0.005 0.0001" solref="0.005 1" rgba="0.2 0.35 0.9 1"/>
    </body>

    <body name="ghost_puck" mocap="true" pos="0 0 -1">
      <geom name="ghost_puck" type="cylinder" size="0.02 0.002" pos="0 0 0.08" rgba="0.1 0.85 0.2 0.55"/>
    </body>
    <body name="ghost_hand" mocap="true" pos="0 0 -1">
      <geom name="ghost_hand" type="cylinder" size="0.015 0.002" pos="0 0 0.085" rgba="0.1 0.85 0.2 0.35"/>
    </body>
  </worldbody>
</mujoco>
