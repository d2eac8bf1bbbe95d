"""Offscreen rendering of MuJoCo scenes and camera projection of world points.

``MUJOCO_GL`` defaults to ``egl`` (headless GPU/CPU rendering; OSMesa is not installed
on the project machines). It must be set before ``mujoco`` is imported anywhere, so
every env module imports this module first.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402


class SceneRenderer:
    """Renders one model's data from a named camera; one GL context per image size.

    Contexts are created lazily (rendering is never needed inside ``step``) and kept,
    because creating one costs far more than a frame.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

    def render(self, data: mujoco.MjData, camera: str, width: int, height: int | None = None) -> np.ndarray:
        """An RGB uint8 image (height, width, 3) of ``data`` seen from ``camera``.

        ``data`` must have its kinematics computed (``mj_kinematics``); camera and light
        poses are updated here."""
        height = width if height is None else height
        key = (width, height)
        r = self._renderers.get(key)
        if r is None:
            _ensure_offscreen_buffer(self.model, width, height)
            r = mujoco.Renderer(self.model, height=height, width=width)
            self._renderers[key] = r
        mujoco.mj_camlight(self.model, data)
        r.update_scene(data, camera=camera)
        return r.render().copy()

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:
            pass


def _ensure_offscreen_buffer(model: mujoco.MjModel, width: int, height: int) -> None:
    if model.vis.global_.offwidth < width:
        model.vis.global_.offwidth = width
    if model.vis.global_.offheight < height:
        model.vis.global_.offheight = height


def project_points(
    model: mujoco.MjModel, data: mujoco.MjData, camera: str, points: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Pixel coordinates (n, 2) as (column, row) of world points (n, 3) in a rendered image.

    Uses the camera's pose in ``data`` (call ``mj_kinematics`` first) and its vertical
    field of view. Pixel (0, 0) is the centre of the top-left pixel, the convention of
    image moments on the returned arrays.
    """
    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam_id < 0:
        raise ValueError(f"camera {camera!r} not in the model")
    pos = data.cam_xpos[cam_id]
    rot = data.cam_xmat[cam_id].reshape(3, 3)  # columns: camera axes in world frame
    p_cam = (np.asarray(points, dtype=np.float64) - pos) @ rot
    depth = -p_cam[:, 2]
    if np.any(depth <= 0):
        raise ValueError("some points lie behind the camera")
    f = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cam_id]) / 2)
    col = width / 2 + f * p_cam[:, 0] / depth - 0.5
    row = height / 2 - f * p_cam[:, 1] / depth - 0.5
    return np.stack([col, row], axis=-1)
