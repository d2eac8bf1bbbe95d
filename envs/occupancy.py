"""Shortest-path distances on a 2-D occupancy grid around axis-aligned box obstacles.

Used as the synthetic human of the LoCoBot env: the distance from a state to a goal is
the length of the shortest collision-free path of the robot's centre, i.e. a path in
configuration space where every obstacle is inflated by the robot radius.

* :class:`OccupancyGrid` rasterises the inflated boxes on a regular grid (0.05 m cells).
* :func:`distance_field` computes the geodesic distance from one cell to every cell
  (Dijkstra on the 8-connected grid, step costs ``res`` and ``sqrt(2) * res``), by
  vectorised Bellman-Ford sweeps that converge to the same fixed point as Dijkstra.
* :class:`GeodesicDistance` answers batched queries: where the straight segment between
  two points is free (line of sight) the distance is the exact Euclidean one; otherwise
  the path leaves the goal straight to a box corner it sees and follows that corner's
  grid field, precomputed once for every corner (see the class docstring).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

SQRT2 = float(np.sqrt(2.0))
# (di, dj, cost in cells) for the 8 neighbours
_NEIGHBOURS = (
    (1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0),
    (1, 1, SQRT2), (1, -1, SQRT2), (-1, 1, SQRT2), (-1, -1, SQRT2),
)


def circle_box_depth(centres: np.ndarray, radius: float, boxes: np.ndarray) -> np.ndarray:
    """Penetration depth (>0 when overlapping) of discs (..., 2) into the nearest of
    the boxes (cx, cy, hx, hy)."""
    c = np.asarray(centres, dtype=np.float64)[..., None, :]
    q = np.abs(c - boxes[:, :2]) - boxes[:, 2:]
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return np.max(radius - (outside + inside), axis=-1)


def inflate_boxes(boxes: np.ndarray, margin: float) -> np.ndarray:
    """Boxes as rows (cx, cy, hx, hy) grown by ``margin`` on every side."""
    out = np.asarray(boxes, dtype=np.float64).copy()
    out[:, 2:] += margin
    return out


@dataclass(frozen=True)
class OccupancyGrid:
    """A regular grid over ``[low, high]`` whose cells are free or occupied.

    low / high: (x, y) corners of the arena.
    resolution: cell side in metres.
    free: bool array of shape (nx, ny); ``free[i, j]`` is the cell whose centre is
        ``low + (i + 0.5, j + 0.5) * resolution``.
    """

    low: tuple[float, float]
    high: tuple[float, float]
    resolution: float
    free: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        if self.resolution <= 0:
            raise ValueError(f"resolution must be > 0, got {self.resolution}")
        if self.free.ndim != 2 or self.free.dtype != bool:
            raise ValueError(f"free must be a 2-D bool array, got {self.free.dtype} {self.free.shape}")
        if not self.free.any():
            raise ValueError("the occupancy grid has no free cell")

    @classmethod
    def from_boxes(
        cls, low: tuple[float, float], high: tuple[float, float], resolution: float,
        boxes: np.ndarray, wall_margin: float = 0.0,
    ) -> "OccupancyGrid":
        """Cells whose centre lies inside a box (cx, cy, hx, hy) or closer than
        ``wall_margin`` to the arena border are occupied."""
        nx = int(round((high[0] - low[0]) / resolution))
        ny = int(round((high[1] - low[1]) / resolution))
        xs = low[0] + (np.arange(nx) + 0.5) * resolution
        ys = low[1] + (np.arange(ny) + 0.5) * resolution
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        free = (
            (gx > low[0] + wall_margin) & (gx < high[0] - wall_margin)
            & (gy > low[1] + wall_margin) & (gy < high[1] - wall_margin)
        )
        for cx, cy, hx, hy in np.asarray(boxes, dtype=np.float64):
            free &= ~((np.abs(gx - cx) < hx) & (np.abs(gy - cy) < hy))
        return cls(tuple(low), tuple(high), float(resolution), free)

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """Integer cell indices (..., 2) of points (..., 2), clipped to the grid."""
        xy = np.asarray(xy, dtype=np.float64)
        idx = np.floor((xy - np.asarray(self.low)) / self.resolution).astype(np.int64)
        return np.clip(idx, 0, np.asarray(self.shape) - 1)

    def cell_centre(self, idx: np.ndarray) -> np.ndarray:
        return np.asarray(self.low) + (np.asarray(idx, dtype=np.float64) + 0.5) * self.resolution

    def nearest_free_cell(self) -> np.ndarray:
        """For every cell, the flat index of the nearest free cell (itself if free)."""
        best = np.arange(self.free.size)
        occupied = np.argwhere(~self.free)
        if len(occupied) == 0:
            return best
        # the nearest free cell of an occupied one lies on the free side of a border
        pad = np.pad(~self.free, 1, constant_values=False)
        near_occ = np.zeros_like(self.free)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                near_occ |= pad[1 + di:pad.shape[0] - 1 + di, 1 + dj:pad.shape[1] - 1 + dj]
        border = np.argwhere(self.free & near_occ)
        if len(border) == 0:  # only the arena edge is occupied... never with a wall margin
            border = np.argwhere(self.free)
        for start in range(0, len(occupied), 1024):
            chunk = occupied[start:start + 1024]
            d2 = ((chunk[:, None, :] - border[None, :, :]) ** 2).sum(-1)
            nearest = border[np.argmin(d2, axis=1)]
            flat_occ = np.ravel_multi_index(chunk.T, self.shape)
            best[flat_occ] = np.ravel_multi_index(nearest.T, self.shape)
        return best


def distance_field(free: np.ndarray, source: tuple[int, int], resolution: float) -> np.ndarray:
    """Geodesic distance (metres) from cell ``source`` to every cell; inf where unreachable.

    Moves are to the 8 neighbours; a diagonal move needs both side cells free, so
    paths never cut an obstacle corner.
    """
    if not free[source]:
        raise ValueError(f"source cell {source} is occupied")
    nx, ny = free.shape
    dist = np.full((nx + 2, ny + 2), np.inf)
    pad_free = np.zeros((nx + 2, ny + 2), dtype=bool)
    pad_free[1:-1, 1:-1] = free
    dist[source[0] + 1, source[1] + 1] = 0.0
    inner = (slice(1, -1), slice(1, -1))

    def shifted(a: np.ndarray, di: int, dj: int) -> np.ndarray:
        return a[1 + di:nx + 1 + di, 1 + dj:ny + 1 + dj]

    diag_ok = {}
    for di, dj, cost in _NEIGHBOURS:
        if cost > 1.0:
            diag_ok[(di, dj)] = shifted(pad_free, di, 0) & shifted(pad_free, 0, dj)
    while True:
        cur = dist[inner]
        best = cur.copy()
        for di, dj, cost in _NEIGHBOURS:
            cand = shifted(dist, di, dj) + cost
            if cost > 1.0:
                cand = np.where(diag_ok[(di, dj)], cand, np.inf)
            np.minimum(best, cand, out=best)
        best[~free] = np.inf
        if np.array_equal(best, cur):
            break
        dist[inner] = best
    return dist[inner] * resolution


def segments_hit_boxes(p: np.ndarray, q: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether each segment p->q (..., 2) crosses the interior of any box (cx, cy, hx, hy).

    Slab test, vectorised over segments and boxes.
    """
    p = np.asarray(p, dtype=np.float64)[..., None, :]
    d = np.asarray(q, dtype=np.float64)[..., None, :] - p
    lo = boxes[:, :2] - boxes[:, 2:]
    hi = boxes[:, :2] + boxes[:, 2:]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo - p) * inv
        t2 = (hi - p) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    # a zero direction component: inside the slab for all t, or never
    parallel = d == 0
    inside = (p > lo) & (p < hi)
    tmin = np.where(parallel, np.where(inside, -np.inf, np.inf), tmin)
    tmax = np.where(parallel, np.where(inside, np.inf, -np.inf), tmax)
    enter = np.maximum(np.max(tmin, axis=-1), 0.0)
    leave = np.minimum(np.min(tmax, axis=-1), 1.0)
    return np.any(enter < leave - 1e-12, axis=-1)


def box_corners(boxes: np.ndarray, margin: float) -> np.ndarray:
    """The 4 corners (n*4, 2) of each box (cx, cy, hx, hy), pushed ``margin`` outwards
    along both axes (so they sit in free space just off the box)."""
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64)
    return (boxes[:, None, :2] + signs[None] * (boxes[:, None, 2:] + margin)).reshape(-1, 2)


class GeodesicDistance:
    """Batched shortest-path distances between points of an arena with box obstacles.

    boxes: obstacle rows (cx, cy, hx, hy), already inflated by the robot radius.
    grid: the occupancy grid of the same inflated boxes.
    corner_margin: how far off each box corner its anchor point sits.

    A pair in line of sight gets its Euclidean distance. Otherwise a shortest path
    leaves ``b`` straight towards a box corner it sees (paths around boxes bend only at
    corners), so ``d(a, b) = min over corners c visible from b of |b - c| + F_c(a)``, with
    ``F_c`` the grid Dijkstra field from corner ``c``. The fields of all corners are
    computed once, at construction, so a query costs array lookups whatever the goals.
    A pair where ``b`` sees no corner (never in the LoCoBot room) falls back to a field
    from ``b``'s own cell, computed on demand and cached by cell (LRU).
    """

    def __init__(self, grid: OccupancyGrid, boxes: np.ndarray, corner_margin: float = 0.02,
                 max_cached_fields: int = 256) -> None:
        self.grid = grid
        self.boxes = np.asarray(boxes, dtype=np.float64)
        self.max_cached_fields = max_cached_fields
        self._nearest_free = grid.nearest_free_cell()
        self._fields: OrderedDict[int, np.ndarray] = OrderedDict()
        self._box_rows = [tuple(float(v) for v in row) for row in self.boxes]
        self._goal_legs: tuple | None = None
        corners = box_corners(self.boxes, corner_margin)
        low, high = np.asarray(grid.low), np.asarray(grid.high)
        inside = np.all((corners > low) & (corners < high), axis=-1)
        corners = corners[inside]
        cells = grid.cell_of(corners)
        free = grid.free[cells[:, 0], cells[:, 1]] & ~_inside_any(corners, self.boxes)
        self.corners = corners[free]
        flat = np.ravel_multi_index((cells[free, 0], cells[free, 1]), grid.shape)
        self._corner_fields = np.stack([
            distance_field(grid.free, tuple(np.unravel_index(c, grid.shape)), grid.resolution).ravel()
            for c in flat
        ]).astype(np.float32) if len(flat) else np.zeros((0, grid.free.size), dtype=np.float32)

    def field_from(self, flat_cell: int) -> np.ndarray:
        """The distance field (flattened, float32) from a free cell, cached (LRU)."""
        f = self._fields.get(flat_cell)
        if f is None:
            src = np.unravel_index(flat_cell, self.grid.shape)
            f = distance_field(self.grid.free, (int(src[0]), int(src[1])), self.grid.resolution)
            f = f.ravel().astype(np.float32)
            self._fields[flat_cell] = f
            if len(self._fields) > self.max_cached_fields:
                self._fields.popitem(last=False)
        else:
            self._fields.move_to_end(flat_cell)
        return f

    def _free_cells(self, xy: np.ndarray) -> np.ndarray:
        idx = self.grid.cell_of(xy)
        flat = np.ravel_multi_index((idx[..., 0], idx[..., 1]), self.grid.shape)
        return self._nearest_free[flat]

    def _via_corners(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """min over corners c visible from b of |b - c| + F_c(a); inf if b sees none."""
        if len(self.corners) == 0:
            return np.full(len(a), np.inf)
        sees = ~segments_hit_boxes(b[:, None, :], self.corners[None, :, :], self.boxes)
        leg = np.linalg.norm(b[:, None, :] - self.corners[None, :, :], axis=-1)
        rest = self._corner_fields[:, self._free_cells(a)].T  # (n, corners)
        return np.min(np.where(sees, leg + rest, np.inf), axis=-1)

    def _one_pair(self, a: np.ndarray, b: np.ndarray) -> float:
        """The distance of one pair (what an env step asks), as ``__call__`` computes it
        but without numpy's cost per call on tiny arrays: the line of sight in plain
        Python, and ``b``'s legs to the corners kept while ``b`` (the commanded goal)
        stays the same."""
        ax, ay, bx, by = float(a[0]), float(a[1]), float(b[0]), float(b[1])
        straight = math.hypot(ax - bx, ay - by)
        if not _segment_hits_any(ax, ay, bx, by, self._box_rows):
            return straight
        cached = self._goal_legs  # one read: (goal, legs) is replaced whole, never mutated
        if cached is None or cached[0] != (bx, by):
            if len(self.corners):
                sees = ~segments_hit_boxes(b[None, :], self.corners, self.boxes)
                legs = np.where(sees, np.linalg.norm(self.corners - b, axis=-1), np.inf)
            else:
                legs = np.zeros(0)
            cached = ((bx, by), legs)
            self._goal_legs = cached
        cell = self._free_cell_of(ax, ay)
        value = float(np.min(cached[1] + self._corner_fields[:, cell])) if len(cached[1]) else math.inf
        if not math.isfinite(value):
            value = float(self.field_from(self._free_cell_of(bx, by))[cell])
        return max(value, straight)

    def _free_cell_of(self, x: float, y: float) -> int:
        """``_free_cells`` of one point, in plain Python."""
        g = self.grid
        nx, ny = g.shape
        i = min(max(math.floor((x - g.low[0]) / g.resolution), 0), nx - 1)
        j = min(max(math.floor((y - g.low[1]) / g.resolution), 0), ny - 1)
        return int(self._nearest_free[i * ny + j])

    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Distance between points a (..., 2) and b (..., 2), broadcast."""
        a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
        shape = a.shape[:-1]
        if shape == ():
            return np.asarray(self._one_pair(a, b))
        a = a.reshape(-1, 2)
        b = b.reshape(-1, 2)
        out = np.linalg.norm(a - b, axis=-1)
        blocked = segments_hit_boxes(a, b, self.boxes)
        if blocked.any():
            ab, bb = a[blocked], b[blocked]
            vals = self._via_corners(ab, bb)
            missing = ~np.isfinite(vals)
            if missing.any():
                ca = self._free_cells(ab[missing])
                cb = self._free_cells(bb[missing])
                fallback = np.empty(len(ca))
                for cell in np.unique(cb):
                    sel = cb == cell
                    fallback[sel] = self.field_from(int(cell))[ca[sel]]
                vals[missing] = fallback
            # the path can never be shorter than the straight line
            out[blocked] = np.maximum(vals, out[blocked])
        return out.reshape(shape)


def _segment_hits_any(px: float, py: float, qx: float, qy: float, boxes: list[tuple]) -> bool:
    """``segments_hit_boxes`` for one segment, in plain Python (the same slab test)."""
    dx, dy = qx - px, qy - py
    for cx, cy, hx, hy in boxes:
        enter, leave = 0.0, 1.0
        for p, d, lo, hi in ((px, dx, cx - hx, cx + hx), (py, dy, cy - hy, cy + hy)):
            if d == 0.0:
                if not lo < p < hi:
                    enter = math.inf
                    break
            else:
                t1, t2 = (lo - p) / d, (hi - p) / d
                if t1 > t2:
                    t1, t2 = t2, t1
                enter, leave = max(enter, t1), min(leave, t2)
        if enter < leave - 1e-12:
            return True
    return False


def _inside_any(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    q = np.abs(points[:, None, :] - boxes[None, :, :2]) - boxes[None, :, 2:]
    return np.any(np.all(q < 0, axis=-1), axis=-1)
