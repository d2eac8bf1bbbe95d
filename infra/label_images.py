"""Images of comparison pairs, rendered once and stored as PNG.

An image is addressed by its content: the key is
``runs/<run_id>/images/<sha1 of (kind, state, goal, size)>.png``, so rendering the same
state twice writes the same object (idempotent) and a key reveals nothing about the
answer. Beside each PNG a small JSON sidecar (same name, ``.json``) keeps the state and
goal it shows; labelling pages never read it, simulated workers use it as their "eyes"
(see gear_testing.simulated_workers).

A goal image shows the goal as a goal: the env's ``render_goal`` (its marks, no robot);
a state image shows the robot with the goal's marks. The MTurk HIT links one composed
image per question (``store_comparison_images``: goal | left | right side by side, one
URL instead of three, so a HIT's Question stays small whatever the URLs carry); its
sidecar keeps the three states by panel. The local labelling page (served by
infra.label_web) shows the three images apart (``store_pair_images``); both serve the
MTurk path from an S3 store (workers get presigned URLs, never inlined bytes).
"""

from __future__ import annotations

import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from infra.blob_store import BlobStore

IMAGE_SIZE = 128
_KEY_RE_TAIL = ".png"
PANELS = ("goal", "left", "right")  # the panels of a composed comparison image, left to right


@dataclass(frozen=True)
class PairImages:
    """Store keys of the three images of one comparison."""

    goal: str
    s_i: str
    s_j: str


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an RGB uint8 image (cv2 writes BGR, so channels are swapped first)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"an image must be RGB uint8 of shape (h, w, 3), got {image.dtype} {image.shape}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("cv2.imencode could not encode the image as PNG")
    return buf.tobytes()


def image_key(run_id: str, kind: str, state: np.ndarray, goal: np.ndarray | None, size: int) -> str:
    h = hashlib.sha1()
    h.update(kind.encode())
    h.update(np.asarray(state, dtype=np.float64).tobytes())
    if goal is not None:
        h.update(np.asarray(goal, dtype=np.float64).tobytes())
    h.update(str(int(size)).encode())
    return f"runs/{run_id}/images/{h.hexdigest()}.png"


def sidecar_key(png_key: str) -> str:
    if not png_key.endswith(_KEY_RE_TAIL):
        raise ValueError(f"image key {png_key!r} does not end in .png")
    return png_key[: -len(_KEY_RE_TAIL)] + ".json"


def _image_blobs(run_id: str, env, kind: str, state, goal, size: int) -> tuple[str, bytes, bytes]:
    """(key, sidecar JSON, PNG) of one image, rendered in the calling thread (a MuJoCo
    env renders by setting its shared state, with a renderer bound to one thread)."""
    state = np.asarray(state, dtype=np.float64)
    goal_arr = None if goal is None else np.asarray(goal, dtype=np.float64)
    key = image_key(run_id, kind, state, goal_arr, size)
    sidecar = json.dumps({"kind": kind, "state": state.tolist(),
                          "goal": None if goal_arr is None else goal_arr.tolist()}).encode()
    image = env.render_goal(state, size=size) if kind == "goal" else env.render_state(state, goal_arr, size=size)
    return key, sidecar, encode_png(image)


def panel_gap(size: int) -> int:
    """White pixels between the panels of a composed image."""
    return max(2, size // 16)


def compose_panels(images: list[np.ndarray], gap: int) -> np.ndarray:
    """RGB images of one height side by side, ``gap`` white columns between them."""
    heights = {im.shape[0] for im in images}
    if len(heights) != 1:
        raise ValueError(f"panels must share one height, got heights {sorted(heights)}")
    spacer = np.full((heights.pop(), gap, 3), 255, dtype=np.uint8)
    parts = [p for im in images for p in (spacer, im)][1:]
    return np.concatenate(parts, axis=1)


def comparison_key(run_id: str, goal, left, right, size: int) -> str:
    """The store key of a composed comparison image (content-addressed like the others)."""
    as_f64 = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
    return image_key(run_id, "comparison", np.concatenate([as_f64(left), as_f64(right)]), as_f64(goal), size)


def _comparison_blobs(run_id: str, env, goal, left, right, size: int) -> tuple[str, bytes, bytes]:
    """(key, sidecar, PNG) of one composed comparison: goal | left | right."""
    goal, left, right = (np.asarray(x, dtype=np.float64) for x in (goal, left, right))
    key = comparison_key(run_id, goal, left, right, size)
    sidecar = json.dumps({"kind": "comparison", "panels": list(PANELS), "goal": goal.tolist(),
                          "left": left.tolist(), "right": right.tolist()}).encode()
    image = compose_panels([env.render_goal(goal, size=size), env.render_state(left, goal, size=size),
                            env.render_state(right, goal, size=size)], panel_gap(size))
    return key, sidecar, encode_png(image)


def _put_image(store: BlobStore, key: str, sidecar: bytes, png: bytes) -> None:
    # Content-addressed: writing again puts the same bytes, so no existence check (one
    # round trip fewer per image on S3). The sidecar goes first: a PNG never lacks one.
    store.put_bytes(sidecar_key(key), sidecar)
    store.put_bytes(key, png)


def store_image(store: BlobStore, run_id: str, env, state, goal=None, kind: str = "state",
                size: int = IMAGE_SIZE) -> str:
    """Render ``state`` (with ``goal`` marked, if given) and store it; returns its key."""
    key, sidecar, png = _image_blobs(run_id, env, kind, state, goal, size)
    _put_image(store, key, sidecar, png)
    return key


def store_images(store: BlobStore, run_id: str, env, specs: list[tuple], size: int = IMAGE_SIZE,
                 max_workers: int = 8) -> list[str]:
    """Store many images at once: ``specs`` are (kind, state, goal) triples. Each distinct
    image is rendered and written once (a HIT shows the same goal many times; writing one
    key twice at the same moment also trips some S3 servers). Rendering happens here, in
    order; only the writes go to parallel threads, since S3 round trips dominate (boto3
    clients are thread-safe). Returns the keys in order."""
    keys = [image_key(run_id, kind, np.asarray(st, dtype=np.float64),
                      None if g is None else np.asarray(g, dtype=np.float64), size) for kind, st, g in specs]
    unique = {}
    for key, spec in zip(keys, specs):
        unique.setdefault(key, spec)
    blobs = [_image_blobs(run_id, env, kind, st, g, size) for kind, st, g in unique.values()]
    with ThreadPoolExecutor(max_workers=max_workers) as pool:
        list(pool.map(lambda blob: _put_image(store, *blob), blobs))
    return keys


def store_comparison_images(store: BlobStore, run_id: str, env, triples: list[tuple], size: int = IMAGE_SIZE,
                            max_workers: int = 8) -> list[str]:
    """For each (goal, left, right): one composed image, goal | left | right, each panel
    ``size`` pixels square (see :func:`compose_panels`); rendered here, in order, each
    distinct one once, written by parallel threads. Returns the keys in order."""
    keys = [comparison_key(run_id, goal, left, right, size) for goal, left, right in triples]
    unique = dict(zip(keys, triples))
    blobs = [_comparison_blobs(run_id, env, *triple, size) for triple in unique.values()]
    with ThreadPoolExecutor(max_workers=max_workers) as pool:
        list(pool.map(lambda blob: _put_image(store, *blob), blobs))
    return keys


def store_pair_images(store: BlobStore, run_id: str, env, triples: list[tuple], size: int = IMAGE_SIZE) -> list[PairImages]:
    """For each (goal, s_i, s_j): the goal (``env.render_goal``: its marks, no robot) and
    both states (the goal's marks drawn too), stored with :func:`store_images`."""
    specs = [spec for goal, s_i, s_j in triples
             for spec in (("goal", goal, None), ("state", s_i, goal), ("state", s_j, goal))]
    flat = store_images(store, run_id, env, specs, size)
    return [PairImages(*flat[3 * n:3 * n + 3]) for n in range(len(triples))]


def read_sidecar(store: BlobStore, png_key: str) -> dict:
    """The state and goal an image shows (for simulated workers and debugging)."""
    return json.loads(store.get_bytes(sidecar_key(png_key)))
