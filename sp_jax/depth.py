"""Depth encodings for the depth tower (docs/spatialpoint.md): uint16 millimetres → a 3-channel uint8 image.

Depth is always uint16 mm with 0 = invalid. It is resized with nearest neighbour *before* encoding, because the
bit-packed `spatialbot` channels (and the quantised `xyz` channels) do not survive interpolation. The encoded image is
then normalised and patchified exactly like an RGB image.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Literal

import numpy as np

DepthKind = Literal["spatialbot", "depth3ch", "xyz"]
KINDS: tuple[str, ...] = ("spatialbot", "depth3ch", "xyz")

# Defaults for the range-based encodings: 0–10 m covers indoor RGB-D sensors; xyz ranges are camera-frame metres
# (OpenCV axes: x right, y down, z forward).
DEFAULT_DEPTH_RANGE_MM: tuple[int, int] = (0, 10_000)
DEFAULT_XYZ_RANGE_M: tuple[tuple[float, float], ...] = ((-5.0, 5.0), (-5.0, 5.0), (0.0, 10.0))


def check_depth_mm(depth_mm: np.ndarray, name: str = "depth_mm") -> np.ndarray:
    """Return `depth_mm` if it is a uint16 [H, W] millimetre map; otherwise raise a ValueError naming `name`."""
    if not isinstance(depth_mm, np.ndarray):
        raise ValueError(f"{name}: expected a numpy uint16 array of millimetres, got {type(depth_mm).__name__}")
    if depth_mm.ndim != 2:
        raise ValueError(f"{name}: expected shape [H, W], got {depth_mm.shape}")
    if depth_mm.dtype == np.uint16:
        return depth_mm
    # Name the most likely mistake, so a float map in metres or a map with holes as NaN is easy to spot.
    if np.issubdtype(depth_mm.dtype, np.floating) and np.isnan(depth_mm).any():
        raise ValueError(f"{name}: contains NaN; depth must be uint16 mm with 0 for invalid pixels")
    if np.issubdtype(depth_mm.dtype, np.number) and (depth_mm < 0).any():
        raise ValueError(f"{name}: contains negative values (min {depth_mm.min()}); depth must be uint16 mm >= 0")
    raise ValueError(
        f"{name}: dtype {depth_mm.dtype}; depth must be uint16 millimetres (convert explicitly, e.g. "
        f"np.round(metres * 1000).astype(np.uint16), so no value is silently truncated)"
    )


# Below this fraction of valid (non-zero) pixels a depth map is almost certainly a wrong file or scale.
MIN_VALID_FRACTION = 0.01


class DepthWarning(UserWarning):
    """A depth map that is readable but almost certainly not what was meant (e.g. nearly every pixel invalid)."""


def check_depth_image(values: np.ndarray, where: str, scale_flag: str = "--depth-scale") -> None:
    """Raise ValueError for a depth image that cannot hold millimetres: 8-bit (255 mm at most)."""
    if values.dtype in (np.uint8, np.int8, bool):
        raise ValueError(
            f"{where}: an 8-bit depth image (max {int(values.max(initial=0))}); expected a 16-bit PNG in millimetres, "
            f"or a 16-bit PNG of sensor units with {scale_flag} (mm per unit)"
        )


def warn_if_mostly_invalid(depth_mm: np.ndarray, where: str) -> None:
    """Warn (DepthWarning) when fewer than MIN_VALID_FRACTION of the pixels have a depth."""
    valid = float(np.count_nonzero(depth_mm)) / max(depth_mm.size, 1)
    if valid < MIN_VALID_FRACTION:
        warnings.warn(
            f"{where}: only {100 * valid:.2f}% of the depth pixels are valid (non-zero); is this the right file and "
            "scale?",
            DepthWarning,
            stacklevel=2,
        )


def encode_spatialbot(depth_mm: np.ndarray) -> np.ndarray:
    """Lossless 16-bit packing, uint16 [H, W] → uint8 [H, W, 3]: R = (D>>10)<<2, G = ((D>>5)&31)<<3, B = (D&31)<<3."""
    d = check_depth_mm(depth_mm).astype(np.uint32)
    rgb = np.stack([(d >> 10) << 2, ((d >> 5) & 31) << 3, (d & 31) << 3], axis=-1)
    return rgb.astype(np.uint8)


def decode_spatialbot(rgb: np.ndarray) -> np.ndarray:
    """Inverse of `encode_spatialbot`: uint8 [H, W, 3] → uint16 [H, W], D = 256·R + 4·G + B/8.

    Raises if the low bits that the packing leaves zero are set: such an image was interpolated or is not a
    spatialbot encoding, and decoding it would give wrong depths.
    """
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
        shape = getattr(rgb, "shape", None)
        raise ValueError(f"rgb: expected a uint8 [H, W, 3] spatialbot image, got {type(rgb).__name__} {shape}")
    c = rgb.astype(np.uint32)
    if (c[..., 0] & 3).any() or (c[..., 1:] & 7).any():
        raise ValueError("rgb: not a spatialbot encoding (low bits set; was the encoded image interpolated?)")
    return (256 * c[..., 0] + 4 * c[..., 1] + c[..., 2] // 8).astype(np.uint16)


def _quantise(x: np.ndarray, lo: float, hi: float, name: str) -> np.ndarray:
    """Clip `x` to [lo, hi] and map it linearly onto 0..255 (rounded to nearest)."""
    if not hi > lo:
        raise ValueError(f"{name}: range ({lo}, {hi}) must have max > min")
    scaled = (np.clip(x, lo, hi) - lo) * (255.0 / (hi - lo))
    return np.rint(scaled).astype(np.uint8)


def encode_depth3ch(
    depth_mm: np.ndarray, min_mm: float = DEFAULT_DEPTH_RANGE_MM[0], max_mm: float = DEFAULT_DEPTH_RANGE_MM[1]
) -> np.ndarray:
    """Depth clipped to [min_mm, max_mm], scaled to 0..255 and replicated: uint16 [H, W] → uint8 [H, W, 3].

    Invalid pixels (0) clip to `min_mm` like any other near value.
    """
    d = check_depth_mm(depth_mm).astype(np.float64)
    q = _quantise(d, float(min_mm), float(max_mm), "depth_range_mm")
    return np.repeat(q[..., None], 3, axis=-1)


def units_to_mm(depth: np.ndarray, depth_scale_mm: float, name: str = "depth_mm") -> np.ndarray:
    """Depth in sensor units → uint16 mm. Scale 1 demands uint16 mm already; otherwise integer units × scale."""
    if not (isinstance(depth_scale_mm, int | float) and math.isfinite(depth_scale_mm) and depth_scale_mm > 0):
        raise ValueError(f"depth_scale_mm: must be a positive number of millimetres per unit, got {depth_scale_mm!r}")
    is_units = isinstance(depth, np.ndarray) and depth.ndim == 2 and np.issubdtype(depth.dtype, np.integer)
    if depth_scale_mm == 1 or not is_units or depth.min(initial=0) < 0:
        return check_depth_mm(depth, name)  # uint16 mm already, or an error naming what is wrong
    mm = np.rint(depth.astype(np.float64) * depth_scale_mm)
    if mm.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError(f"{name}: {mm.max():.0f} mm after depth_scale_mm={depth_scale_mm} does not fit uint16 mm")
    return mm.astype(np.uint16)


def check_intrinsics(intrinsics: Sequence[float] | np.ndarray | None, name: str = "intrinsics") -> np.ndarray:
    """Return (fx, fy, cx, cy) as float64 [4]; raise naming `name` if missing, malformed or fx/fy not positive."""
    if intrinsics is None:
        raise ValueError(f"{name}: required (fx, fy, cx, cy) in pixels")
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape != (4,) or not np.isfinite(k).all():
        raise ValueError(f"{name}: expected 4 finite numbers (fx, fy, cx, cy), got {intrinsics!r}")
    if k[0] <= 0 or k[1] <= 0:
        raise ValueError(f"{name}: focal lengths must be positive, got fx={k[0]}, fy={k[1]}")
    return k


def scale_intrinsics(
    intrinsics: Sequence[float] | np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]
) -> np.ndarray:
    """Intrinsics of an image resized from `from_hw` to `to_hw` (pixel coordinates scale with the axis)."""
    fx, fy, cx, cy = check_intrinsics(intrinsics)
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    return np.array([fx * sx, fy * sy, cx * sx, cy * sy])


def encode_xyz(
    depth_mm: np.ndarray,
    intrinsics: Sequence[float] | np.ndarray,
    ranges: Sequence[tuple[float, float]] = DEFAULT_XYZ_RANGE_M,
) -> np.ndarray:
    """Back-projected point cloud, one axis per channel: uint16 [H, W] → uint8 [H, W, 3].

    Pixel (row y, column x) lifts to X = (x − cx)·Z/fx, Y = (y − cy)·Z/fy, Z (metres, OpenCV camera frame); each axis
    is clipped to its range (metres) and quantised to 0..255. Invalid pixels (depth 0) encode as (0, 0, 0), i.e. the
    low end of every range, rather than as the camera centre.
    """
    d = check_depth_mm(depth_mm)
    fx, fy, cx, cy = check_intrinsics(intrinsics)
    if len(ranges) != 3:
        raise ValueError(f"xyz_range_m: expected 3 (min, max) pairs for x, y, z, got {ranges!r}")
    h, w = d.shape
    z = d.astype(np.float64) / 1000.0
    x = (np.arange(w, dtype=np.float64)[None, :] - cx) * z / fx
    y = (np.arange(h, dtype=np.float64)[:, None] - cy) * z / fy
    axes = zip((x, y, z), ranges, strict=True)
    out = np.stack(
        [_quantise(a, float(lo), float(hi), f"xyz_range_m[{i}]") for i, (a, (lo, hi)) in enumerate(axes)], -1
    )
    out[d == 0] = 0
    return out


def resize_depth_nearest(depth_mm: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of uint16 [H, W] to `size` = (H', W'); never mixes depths of different pixels.

    Output pixel i samples source row floor((i + 0.5)·H/H') (pixel centres aligned), the same rule for both axes.
    """
    d = check_depth_mm(depth_mm)
    out_h, out_w = size
    if out_h <= 0 or out_w <= 0:
        raise ValueError(f"size: expected positive (H, W), got {size}")
    h, w = d.shape
    if (h, w) == (out_h, out_w):
        return d
    rows = ((np.arange(out_h) + 0.5) * (h / out_h)).astype(np.int64)
    cols = ((np.arange(out_w) + 0.5) * (w / out_w)).astype(np.int64)
    return d[np.minimum(rows, h - 1)[:, None], np.minimum(cols, w - 1)[None, :]]


def encode(
    depth_mm: np.ndarray,
    kind: str,
    *,
    intrinsics: Sequence[float] | np.ndarray | None = None,
    depth_range_mm: tuple[float, float] = DEFAULT_DEPTH_RANGE_MM,
    xyz_range_m: Sequence[tuple[float, float]] = DEFAULT_XYZ_RANGE_M,
) -> np.ndarray:
    """Encode uint16 [H, W] depth as uint8 [H, W, 3]; `kind` ∈ spatialbot | depth3ch | xyz (xyz needs intrinsics)."""
    if kind == "spatialbot":
        return encode_spatialbot(depth_mm)
    if kind == "depth3ch":
        return encode_depth3ch(depth_mm, *depth_range_mm)
    if kind == "xyz":
        k = check_intrinsics(intrinsics, "intrinsics (required by depth input 'xyz')")
        return encode_xyz(depth_mm, k, xyz_range_m)
    raise ValueError(f"kind: unknown depth encoding {kind!r}; expected one of {KINDS}")
