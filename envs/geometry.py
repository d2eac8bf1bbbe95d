"""Planar geometry for walled 2-D worlds: segment intersection and shortest paths.

Walls are zero-thickness segments given as rows (x0, y0, x1, y1). The shortest path
between two points among such walls bends only at free wall endpoints (a visibility
graph), so distances are: straight line when nothing blocks it, else the best route
start -> corner -> ... -> corner -> goal, with corner-to-corner lengths precomputed.
Everything is vectorised over query points.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def segments_block(p: np.ndarray, q: np.ndarray, walls: np.ndarray, touching: bool = False,
                   closed_ends: bool = False) -> np.ndarray:
    """For each segment p[i]->q[i], whether it crosses any wall.

    With ``touching=False`` (paths), a segment that only touches a wall at a point
    (passes a door corner) is not blocked. With ``touching=True`` (robot moves), ending
    on a wall or touching it in its interior also blocks; passing exactly through a
    wall endpoint does not, unless ``closed_ends`` (a wall's ends are part of it: a move
    that touches or ends on one is blocked too). A move may always start on a wall it
    leaves.
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1, 1, 2)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 1, 2)
    a = walls[None, :, 0:2]
    b = walls[None, :, 2:4]
    r = q - p
    s = b - a
    denom = _cross(r[..., 0], r[..., 1], s[..., 0], s[..., 1])
    ap = a - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = _cross(ap[..., 0], ap[..., 1], s[..., 0], s[..., 1]) / denom
        u = _cross(ap[..., 0], ap[..., 1], r[..., 0], r[..., 1]) / denom
    nonparallel = np.abs(denom) > _EPS
    if touching:
        # the move may start on a wall line it leaves, but may not reach or cross one;
        # passing a wall's endpoint (u in {0, 1}) is allowed unless the ends are closed
        on_wall = ((u >= -_EPS) & (u <= 1 + _EPS)) if closed_ends else ((u > _EPS) & (u < 1 - _EPS))
        hit = nonparallel & (t > _EPS) & (t <= 1 + _EPS) & on_wall
    else:
        hit = nonparallel & (t > _EPS) & (t < 1 - _EPS) & (u > _EPS) & (u < 1 - _EPS)
    # collinear overlap of positive length blocks as well
    collinear = (~nonparallel) & (np.abs(_cross(ap[..., 0], ap[..., 1], r[..., 0], r[..., 1])) < _EPS)
    if collinear.any():
        ss = np.sum(s * s, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = np.sum((p - a) * s, axis=-1) / ss
            t1 = np.sum((q - a) * s, axis=-1) / ss
        lo = np.maximum(np.minimum(t0, t1), 0.0)
        hi = np.minimum(np.maximum(t0, t1), 1.0)
        overlap = (hi - lo) * np.sqrt(ss) > _EPS
        if touching and closed_ends:  # along the wall's line onto its end
            overlap = overlap | ((t1 >= -_EPS) & (t1 <= 1 + _EPS))
        hit = hit | (collinear & overlap)
    return hit.any(axis=1)


def free_corners(walls: np.ndarray, bound: float) -> np.ndarray:
    """Wall endpoints a path can bend around: not on the arena's edge and not inside
    another wall (a T-junction is not a corner)."""
    pts = np.unique(np.concatenate([walls[:, 0:2], walls[:, 2:4]]).round(9), axis=0)
    keep = []
    for x, y in pts:
        if abs(abs(x) - bound) < _EPS or abs(abs(y) - bound) < _EPS:
            continue
        inside = False
        for x0, y0, x1, y1 in walls:
            d = np.array([x1 - x0, y1 - y0])
            w = np.array([x - x0, y - y0])
            if abs(_cross(d[0], d[1], w[0], w[1])) < _EPS:
                t = np.dot(w, d) / np.dot(d, d)
                if _EPS < t < 1 - _EPS:
                    inside = True
                    break
        if not inside:
            keep.append((x, y))
    return np.array(keep, dtype=np.float64).reshape(-1, 2)


def pairwise_corner_distances(corners: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """All-pairs shortest path lengths between corners (Floyd-Warshall on visibility)."""
    n = len(corners)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    blocked = segments_block(corners[i.ravel()], corners[j.ravel()], walls).reshape(n, n)
    dist = np.linalg.norm(corners[:, None] - corners[None], axis=-1)
    dist[blocked] = np.inf
    for k in range(n):
        dist = np.minimum(dist, dist[:, k : k + 1] + dist[k : k + 1, :])
    return dist


def shortest_path_lengths(
    states: np.ndarray, goals: np.ndarray, walls: np.ndarray, corners: np.ndarray, corner_dist: np.ndarray
) -> np.ndarray:
    """Shortest path lengths between states and goals (broadcast over leading axes)."""
    states = np.asarray(states, dtype=np.float64)
    goals = np.asarray(goals, dtype=np.float64)
    shape = np.broadcast_shapes(states.shape, goals.shape)[:-1]
    s = np.broadcast_to(states, shape + (2,)).reshape(-1, 2)
    g = np.broadcast_to(goals, shape + (2,)).reshape(-1, 2)
    n, k = len(s), len(corners)
    direct = np.linalg.norm(s - g, axis=-1)
    direct_blocked = segments_block(s, g, walls)
    if not direct_blocked.any():
        return direct.reshape(shape)
    sb, gb = s[direct_blocked], g[direct_blocked]
    m = len(sb)
    rep_c = np.broadcast_to(corners[None], (m, k, 2)).reshape(-1, 2)
    s_to_c = np.linalg.norm(sb[:, None] - corners[None], axis=-1)
    g_to_c = np.linalg.norm(gb[:, None] - corners[None], axis=-1)
    s_to_c[segments_block(np.repeat(sb, k, axis=0), rep_c, walls).reshape(m, k)] = np.inf
    g_to_c[segments_block(np.repeat(gb, k, axis=0), rep_c, walls).reshape(m, k)] = np.inf
    via = s_to_c[:, :, None] + corner_dist[None] + g_to_c[:, None, :]
    out = direct.copy()
    out[direct_blocked] = via.reshape(m, -1).min(axis=1)
    del n
    return out.reshape(shape)
