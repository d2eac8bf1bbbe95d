"""Evaluation videos and image strips from RGB frames (OpenCV)."""

from __future__ import annotations

import os
import tempfile

import cv2
import numpy as np


def encode_mp4(frames: list[np.ndarray], fps: int = 10) -> bytes:
    """An MP4 (mp4v) of RGB uint8 frames of one size."""
    if not frames:
        raise ValueError("cannot encode a video of no frames")
    h, w = frames[0].shape[:2]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "video.mp4")
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise RuntimeError("OpenCV could not open an mp4v video writer")
        for f in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
        writer.release()
        with open(path, "rb") as fh:
            return fh.read()


def image_strip_png(frames: list[np.ndarray], n: int = 10) -> bytes:
    """``n`` frames evenly spaced over the rollout, side by side, as a PNG."""
    idx = np.linspace(0, len(frames) - 1, num=min(n, len(frames))).round().astype(int)
    strip = np.concatenate([frames[i] for i in idx], axis=1)
    ok, png = cv2.imencode(".png", cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("OpenCV could not encode the image strip")
    return png.tobytes()
