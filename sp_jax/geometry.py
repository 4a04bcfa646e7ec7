"""Camera-frame geometry shared by the data engine and the evaluation (docs/evaluation.md, docs/data_formats.md).

Frame: OpenCV camera frame, metres — x right, y down, z forward (away from the camera). Pixel coordinates follow the
OpenCV convention too: integer coordinates are pixel centres, column x, row y. Everything here is plain numpy on the
host; a query's evaluation and its synthesis call the very same functions, so a target the data engine accepts is a
target the scorer accepts.
"""

from __future__ import annotations

import itertools
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np

Intrinsics = tuple[float, float, float, float]  # fx, fy, cx, cy (pixels)

# Tolerance for "exactly on the boundary" comparisons (cone angle, corridor ends, box faces): geometry built from
# rounded floats must not flip a boundary case, and 1e-9 is far below any physical resolution used here (mm).
_EPS = 1e-9


def check_intrinsics(intrinsics: Sequence[float]) -> Intrinsics:
    """Returns `(fx, fy, cx, cy)` as floats; raises ValueError unless 4 finite values with fx, fy > 0."""
    values = tuple(float(v) for v in intrinsics)
    if len(values) != 4:
        raise ValueError(f"intrinsics must be (fx, fy, cx, cy), got {len(values)} values: {values}")
    if not all(np.isfinite(values)) or values[0] <= 0 or values[1] <= 0:
        raise ValueError(f"intrinsics must be finite with fx, fy > 0, got {values}")
    return values  # type: ignore[return-value]


def _points(p: np.ndarray, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name} must have shape [N, {dim}], got {np.shape(p)}")
    return arr


def _vector(v: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite 3-vector, got {v!r}")
    return arr


# ----------------------------------------------------------------------------------------------------------------------
# Projection.


def backproject(xy: np.ndarray, z_m: np.ndarray, intrinsics: Sequence[float]) -> np.ndarray:
    """Pixels `xy [N, 2]` (x = column, y = row) at depths `z_m [N]` (metres) -> camera points `[N, 3]`."""
    fx, fy, cx, cy = check_intrinsics(intrinsics)
    xy = _points(xy, 2, "xy")
    z = np.asarray(z_m, dtype=np.float64).reshape(-1)
    if z.shape[0] != xy.shape[0]:
        raise ValueError(f"xy has {xy.shape[0]} points but z_m has {z.shape[0]}")
    return np.stack([(xy[:, 0] - cx) * z / fx, (xy[:, 1] - cy) * z / fy, z], axis=-1)


def project(xyz: np.ndarray, intrinsics: Sequence[float]) -> np.ndarray:
    """Camera points `[N, 3]` -> pixels `[N, 2]` (x = column, y = row). Raises for points with z <= 0."""
    fx, fy, cx, cy = check_intrinsics(intrinsics)
    xyz = _points(xyz, 3, "xyz")
    bad = np.flatnonzero(~(xyz[:, 2] > 0))
    if bad.size:
        raise ValueError(f"cannot project points with z <= 0 (behind the camera): rows {bad[:10].tolist()}")
    return np.stack([fx * xyz[:, 0] / xyz[:, 2] + cx, fy * xyz[:, 1] / xyz[:, 2] + cy], axis=-1)


def in_frustum(xyz: np.ndarray, intrinsics: Sequence[float], image_size: tuple[int, int]) -> np.ndarray:
    """bool `[N]`: z > 0 and the projection falls inside the image (0 <= x < W, 0 <= y < H)."""
    xyz = _points(xyz, 3, "xyz")
    w, h = image_size
    front = xyz[:, 2] > 0
    out = np.zeros(xyz.shape[0], dtype=bool)
    if front.any():
        xy = project(xyz[front], intrinsics)
        out[front] = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    return out


def lift_mask(mask: np.ndarray, depth_mm: np.ndarray, intrinsics: Sequence[float]) -> np.ndarray:
    """Camera points `[N, 3]` of the mask's pixels `[H, W]` that have valid depth (uint16 mm, 0 = invalid)."""
    mask = np.asarray(mask, dtype=bool)
    depth = np.asarray(depth_mm)
    if mask.shape != depth.shape or mask.ndim != 2:
        raise ValueError(f"mask {mask.shape} and depth {depth.shape} must be the same [H, W] shape")
    rows, cols = np.nonzero(mask & (depth > 0))
    z = depth[rows, cols].astype(np.float64) / 1000.0
    return backproject(np.stack([cols, rows], axis=-1).astype(np.float64), z, intrinsics)


# ----------------------------------------------------------------------------------------------------------------------
# Directions.

# Every non-zero (dx, dy, dz) in {-1, 0, 1}^3, normalised: [26, 3]. Order: itertools.product over (-1, 0, 1).
DIRECTIONS: np.ndarray = np.array([d for d in itertools.product((-1, 0, 1), repeat=3) if any(d)], dtype=np.float64)
DIRECTIONS /= np.linalg.norm(DIRECTIONS, axis=-1, keepdims=True)
DIRECTIONS.setflags(write=False)

# Words per axis and sign: left -x, right +x, above -y, below +y, in front of -z, behind +z.
_AXIS_WORDS = (("left", "right"), ("above", "below"), ("in front of", "behind"))


def direction_words(d: np.ndarray) -> str:
    """Name a direction by the signs of its components: "left", "above and behind", "right, below and in front of".

    Components with magnitude below 1e-6 of the vector's norm count as zero, so any vector along one of the 26
    directions gets that direction's words.
    """
    d = _vector(d, "direction")
    norm = np.linalg.norm(d)
    if norm == 0:
        raise ValueError("direction must be non-zero")
    words = [_AXIS_WORDS[i][int(c > 0)] for i, c in enumerate(d / norm) if abs(c) > 1e-6]
    if len(words) == 1:
        return words[0]
    return ", ".join(words[:-1]) + " and " + words[-1]


# ----------------------------------------------------------------------------------------------------------------------
# Boxes.


@dataclass(frozen=True, eq=False)
class Box:
    """Axis-aligned camera-frame box, metres: `lo [3] <= hi [3]` per axis."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo, hi = _vector(self.lo, "Box.lo"), _vector(self.hi, "Box.hi")
        if np.any(lo > hi):
            raise ValueError(f"Box needs lo <= hi per axis, got lo={lo.tolist()} hi={hi.tolist()}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def center(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo

    @property
    def body_length(self) -> float:
        """Half the box diagonal: the unit of body-length queries."""
        return float(np.linalg.norm(self.size) / 2)

    def inflate(self, margin_m: float) -> Box:
        return Box(self.lo - margin_m, self.hi + margin_m)

    def contains(self, p: np.ndarray) -> np.ndarray:
        """bool `[N]`: inside or on the faces (inclusive)."""
        p = _points(p, 3, "p")
        return np.all((p >= self.lo - _EPS) & (p <= self.hi + _EPS), axis=-1)


def proxy_box(points: np.ndarray, lo_pct: float = 2.0, hi_pct: float = 98.0) -> Box:
    """An object's proxy box: per-axis percentile trim of its lifted mask points `[N, 3]` (docs/evaluation.md)."""
    pts = _points(points, 3, "points")
    if pts.shape[0] == 0:
        raise ValueError("proxy_box needs at least one point (the mask has no pixel with valid depth)")
    if not np.all(np.isfinite(pts)):
        raise ValueError("proxy_box points must be finite")
    if not 0 <= lo_pct <= hi_pct <= 100:
        raise ValueError(f"need 0 <= lo_pct <= hi_pct <= 100, got {lo_pct}, {hi_pct}")
    return Box(np.percentile(pts, lo_pct, axis=0), np.percentile(pts, hi_pct, axis=0))


# ----------------------------------------------------------------------------------------------------------------------
# Relations (docs/evaluation.md).


def in_cone(p: np.ndarray, anchor: np.ndarray, direction: np.ndarray, max_angle_deg: float = 30.0) -> np.ndarray:
    """bool `[N]`: the angle between `p - anchor` and `direction` is <= `max_angle_deg` (the anchor itself: False)."""
    p = _points(p, 3, "p")
    anchor, direction = _vector(anchor, "anchor"), _vector(direction, "direction")
    dn = np.linalg.norm(direction)
    if dn == 0:
        raise ValueError("direction must be non-zero")
    off = p - anchor
    r = np.linalg.norm(off, axis=-1)
    cos = (off @ direction) / np.maximum(r * dn, np.finfo(np.float64).tiny)
    return (r > 0) & (cos >= np.cos(np.deg2rad(max_angle_deg)) - _EPS)


def segment_coords(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(t [N], dist [N])`: the fraction along a -> b of p's projection, and p's distance to the segment (metres)."""
    p = _points(p, 3, "p")
    a, b = _vector(a, "a"), _vector(b, "b")
    ab = b - a
    length2 = float(ab @ ab)
    if length2 == 0:
        raise ValueError("segment end points coincide")
    t = ((p - a) @ ab) / length2
    closest = a + np.clip(t, 0.0, 1.0)[:, None] * ab
    return t, np.linalg.norm(p - closest, axis=-1)


def in_between(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, lo: float = 0.1, hi: float = 0.9, max_dist_m: float = 0.10
) -> np.ndarray:
    """bool `[N]`: projection on segment a-b within [lo, hi] of its length and distance to the segment <= max_dist."""
    t, dist = segment_coords(p, a, b)
    return (t >= lo - _EPS) & (t <= hi + _EPS) & (dist <= max_dist_m + _EPS)


def is_free(
    p: np.ndarray, boxes: Sequence[Box], referenced: Collection[int] = (), margin_m: float = 0.02
) -> np.ndarray:
    """bool `[N]`: outside every box inflated by `margin_m`, except referenced boxes, which count un-inflated."""
    p = _points(p, 3, "p")
    free = np.ones(p.shape[0], dtype=bool)
    for i, box in enumerate(boxes):
        free &= ~(box if i in referenced else box.inflate(margin_m)).contains(p)
    return free
