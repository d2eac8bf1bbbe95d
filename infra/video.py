"""Evaluation videos and image strips from RGB frames (OpenCV)."""

from __future__ import annotations

import contextlib
import os
import tempfile

import cv2
import numpy as np


@contextlib.contextmanager
def _stderr_silenced():
    """File descriptor 2 pointed at /dev/null for the block (C code's prints included)."""
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def encode_webm(frames: list[np.ndarray], fps: int = 10) -> bytes:
    """A WebM (VP8) video of RGB uint8 frames of one size: the format browsers play, so
    the MLflow UI shows it (OpenCV's mp4 is MPEG-4 Part 2, ``mp4v``, which Chromium
    refuses with MEDIA_ERR_SRC_NOT_SUPPORTED, and its wheel has no H.264 encoder)."""
    if not frames:
        raise ValueError("cannot encode a video of no frames")
    h, w = frames[0].shape[:2]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "video.webm")
        with _stderr_silenced():  # FFmpeg's WebM muxer keeps no codec tags: OpenCV prints that it ignores "VP80"
            writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"VP80"), fps, (w, h))
        if not writer.isOpened():
            raise RuntimeError("OpenCV could not open a VP8 (WebM) video writer")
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
