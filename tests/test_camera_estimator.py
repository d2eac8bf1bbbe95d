"""Camera state estimation: synthetic images in closed form, then rendered MuJoCo frames
against the simulator's true state."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import numpy as np
import pytest

from envs.camera_estimator import (
    BLUE,
    RED,
    ColourRange,
    MarkerNotFound,
    ObjectPositionEstimator,
    PlaneCalibration,
    PoseEstimateError,
    RobotPoseEstimator,
    find_blob,
)
from envs.locobot import FORWARD, MARKER_OFFSET, MARKER_Z, wrap_theta
from envs.pusher import PUCK_RADIUS, PusherEnv, circle_box_depth
from envs.robot_interface import CameraStateReader, SimulatedLocobot, rendered_plane_calibration

# a synthetic camera: 100 px per metre, world y up, origin at the image's bottom-left
SYNTH_H = 300
SYNTH_CAL = PlaneCalibration.from_correspondences(
    np.array([[0, SYNTH_H], [400, SYNTH_H], [400, 0], [0, 0]], dtype=float),
    np.array([[0, 0], [4, 0], [4, 3], [0, 3]], dtype=float),
)


def _synthetic_frame(front_xy=None, back_xy=None) -> np.ndarray:
    img = np.full((SYNTH_H, 400, 3), 220, dtype=np.uint8)
    for xy, rgb in ((front_xy, (255, 0, 0)), (back_xy, (0, 0, 255))):
        if xy is not None:
            centre = (int(round(xy[0] * 100)), int(round(SYNTH_H - xy[1] * 100)))
            cv2.circle(img, centre, 6, rgb, -1)
    return img


def test_calibration_recovers_world_points():
    pix = np.array([[0.0, 300.0], [400.0, 0.0], [200.0, 150.0]])
    np.testing.assert_allclose(SYNTH_CAL.to_world(pix), [[0, 0], [4, 3], [2, 1.5]], atol=1e-9)
    with pytest.raises(ValueError, match="at least 4"):
        PlaneCalibration.from_correspondences(pix, pix)


def test_pose_from_synthetic_markers_in_closed_form():
    est = RobotPoseEstimator(SYNTH_CAL, marker_spacing=0.2)
    # front marker north-east of the back one: heading 45 deg = 0.25 in units of pi
    d = 0.1 / np.sqrt(2)
    pose = est.estimate(_synthetic_frame((2.0 + d, 1.5 + d), (2.0 - d, 1.5 - d)))
    np.testing.assert_allclose(pose, [2.0, 1.5, 0.25], atol=0.01)
    # facing -x: theta = 1 exactly on the (-1, 1] convention, never -1
    pose = est.estimate(_synthetic_frame((1.0, 1.0), (1.2, 1.0)))
    np.testing.assert_allclose(pose, [1.1, 1.0, 1.0], atol=1e-9)
    bgr = _synthetic_frame((1.0, 1.0), (1.2, 1.0))[:, :, ::-1].copy()
    np.testing.assert_allclose(est.estimate(bgr, bgr=True), pose, atol=1e-12)


def test_missing_or_implausible_markers_raise():
    est = RobotPoseEstimator(SYNTH_CAL, marker_spacing=0.2)
    with pytest.raises(MarkerNotFound) as err:
        est.estimate(_synthetic_frame((1.0, 1.0), None))
    assert err.value.marker == "blue" and "blue" in str(err.value)
    with pytest.raises(MarkerNotFound) as err:
        est.estimate(_synthetic_frame(None, (1.0, 1.0)))
    assert err.value.marker == "red"
    with pytest.raises(PoseEstimateError, match="apart"):  # a stray red object far away
        est.estimate(_synthetic_frame((3.5, 2.5), (1.0, 1.0)))
    tiny = np.full((50, 50, 3), 220, dtype=np.uint8)
    tiny[10, 10] = (255, 0, 0)  # a single red pixel is noise, not a marker
    with pytest.raises(MarkerNotFound, match="px"):
        find_blob(tiny, RED)
    with pytest.raises(ValueError):
        ColourRange("bad", ((170, 200),))


@pytest.fixture(scope="module")
def sim_robot():
    return SimulatedLocobot(width=640, height=480)


def test_rendered_frames_match_true_pose(sim_robot):
    """>= 50 random collision-free poses: position within 2 cm, heading within 3 deg."""
    model = sim_robot.env.model  # the estimator's constants describe the model's markers
    np.testing.assert_allclose(model.geom("marker_red").pos, [MARKER_OFFSET, 0, MARKER_Z - 0.005])
    np.testing.assert_allclose(model.geom("marker_blue").pos, [-MARKER_OFFSET, 0, MARKER_Z - 0.005])
    reader = CameraStateReader(sim_robot, sim_robot.pose_estimator())
    rng = np.random.default_rng(0)
    poses = sim_robot.env.sample_free_states(rng, 60)
    pos_err, head_err = [], []
    for pose in poses:
        sim_robot.env.reset(options={"state": pose})
        est = reader.read_state()
        pos_err.append(np.hypot(*(est[:2] - pose[:2])))
        head_err.append(abs(float(wrap_theta(est[2] - pose[2]))) * 180.0)
    assert max(pos_err) < 0.02, f"position error up to {max(pos_err):.4f} m"
    assert max(head_err) < 3.0, f"heading error up to {max(head_err):.2f} deg"
    assert np.mean(pos_err) < 0.006  # measured: mean 2 mm, max 4 mm


def test_camera_reading_follows_the_robot(sim_robot):
    reader = CameraStateReader(sim_robot, sim_robot.pose_estimator())
    sim_robot.env.reset(options={"state": np.array([2.0, -1.0, 0.5])})
    before = reader.read_state()
    sim_robot.send_action(FORWARD)
    after = reader.read_state()
    np.testing.assert_allclose(after - before, [0.0, 0.25, 0.0], atol=0.012)
    np.testing.assert_allclose(after, sim_robot.true_state, atol=0.01)


@pytest.mark.parametrize("hidden", ["blue", "red"])
def test_hidden_marker_raises_marker_not_found(hidden):
    robot = SimulatedLocobot(width=320, height=240, hidden_markers=(hidden,))
    est = robot.pose_estimator()
    robot.env.reset(options={"state": np.array([0.5, -1.2, 0.3])})
    with pytest.raises(MarkerNotFound) as err:
        est.estimate(robot.read_frame())
    assert err.value.marker == hidden
    with pytest.raises(ValueError, match="unknown marker"):
        SimulatedLocobot(env=robot.env, hidden_markers=("green",))


def test_marker_out_of_view_raises(sim_robot):
    est = sim_robot.pose_estimator()
    sim_robot.env.reset(options={"state": np.array([0.0, 0.0, 0.0])})
    frame = sim_robot.read_frame()
    frame[:, 280:] = 200  # the right half (the red marker) covered
    with pytest.raises(MarkerNotFound) as err:
        est.estimate(frame)
    assert err.value.marker == "red"


def test_puck_position_from_rendered_pusher_frames():
    env = PusherEnv()
    width = height = 256
    table = np.array([[-0.35, 0.42], [0.35, 0.42], [0.35, 0.78], [-0.35, 0.78], [0.0, 0.6]])
    cal = rendered_plane_calibration(env.model, env.data, "top", width, height, 0.03, table)
    est = ObjectPositionEstimator(cal, RED)
    rng = np.random.default_rng(1)
    errs = []
    while len(errs) < 20:
        puck = rng.uniform([-0.25, 0.5], [0.25, 0.7])
        if circle_box_depth(puck, PUCK_RADIUS, env.walls) > -0.005:
            continue  # inside or against a wall (hidden or partly occluded)
        state = np.array([0.25, 0.46, *puck]) if puck[0] < 0 else np.array([-0.25, 0.46, *puck])
        errs.append(np.linalg.norm(est.estimate(env.render_state(state, None, size=width)) - puck))
    assert max(errs) < 0.005, f"puck error up to {max(errs):.4f} m"
    assert BLUE.name == "blue"
