"""The seam between the learner and a real robot: send a discrete action, read a frame.

A real deployment implements :class:`RobotInterface` over its drivers (a TurtleBot's
velocity commands and a ceiling camera); :class:`SimulatedLocobot` implements it over
the LoCoBot env, rendering the same kind of top-down frames with the two markers, so the
camera pipeline (:class:`CameraStateReader`) is tested end to end without hardware.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import mujoco
import numpy as np

from envs.camera_estimator import PlaneCalibration, RobotPoseEstimator
from envs.locobot import MARKER_OFFSET, MARKER_Z, LocobotEnv
from envs.mujoco_render import project_points


class RobotInterface(ABC):
    """A robot the learner drives one discrete action at a time."""

    n_actions: int

    @abstractmethod
    def send_action(self, action: int) -> None:
        """Execute one discrete action (blocking until it is done)."""

    @abstractmethod
    def read_frame(self) -> np.ndarray:
        """The latest top-down camera image, RGB uint8 (H, W, 3)."""

    def close(self) -> None:  # pragma: no cover - nothing to release by default
        pass


def rendered_plane_calibration(
    model: mujoco.MjModel, data: mujoco.MjData, camera: str, width: int, height: int,
    plane_z: float, world_xy: np.ndarray,
) -> PlaneCalibration:
    """Calibrate a rendered camera as one calibrates a real one: known world points on
    the plane ``z = plane_z`` and their pixels (here by projection through the camera)."""
    world_xy = np.asarray(world_xy, dtype=np.float64)
    pts = np.column_stack([world_xy, np.full(len(world_xy), plane_z)])
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    pixels = project_points(model, data, camera, pts, width, height)
    return PlaneCalibration.from_correspondences(pixels, world_xy)


class SimulatedLocobot(RobotInterface):
    """The LoCoBot env behind the robot seam; frames come from its ``overhead`` camera.

    hidden_markers: marker colours ("red", "blue") left out of the frames (to test that
        a missing marker is reported, not guessed).
    """

    CAMERA = "overhead"
    CALIBRATION_POINTS = np.array(
        [[-2.5, -1.5], [2.5, -1.5], [2.5, 1.5], [-2.5, 1.5], [0.0, 0.0], [1.0, -0.8], [-1.2, 0.9]]
    )

    def __init__(self, env: LocobotEnv | None = None, width: int = 640, height: int = 480,
                 hidden_markers: tuple[str, ...] = ()) -> None:
        self.env = env if env is not None else LocobotEnv()
        self.width, self.height = width, height
        self.n_actions = self.env.spec_.n_actions
        for colour in hidden_markers:
            if colour not in ("red", "blue"):
                raise ValueError(f"unknown marker {colour!r}; the robot has 'red' and 'blue'")
            # geom group 5 is not drawn by the default scene options
            self.env.model.geom_group[self.env.model.geom(f"marker_{colour}").id] = 5

    @property
    def true_state(self) -> np.ndarray:
        return self.env.state

    def send_action(self, action: int) -> None:
        self.env.step(action)

    def read_frame(self) -> np.ndarray:
        return self.env.render_camera(self.env.state, None, self.CAMERA, self.width, self.height)

    def calibration(self) -> PlaneCalibration:
        return rendered_plane_calibration(
            self.env.model, self.env.data, self.CAMERA, self.width, self.height,
            MARKER_Z, self.CALIBRATION_POINTS,
        )

    def pose_estimator(self) -> RobotPoseEstimator:
        return RobotPoseEstimator(self.calibration(), marker_spacing=2 * MARKER_OFFSET)


class CameraStateReader:
    """Reads the robot's state from its camera: frame -> (x, y, theta)."""

    def __init__(self, robot: RobotInterface, estimator: RobotPoseEstimator) -> None:
        self.robot = robot
        self.estimator = estimator

    def read_state(self) -> np.ndarray:
        return self.estimator.estimate(self.robot.read_frame())
