"""The answer format `[(u, v, Z), ...]`: formatting, a total parser, and the pixel / camera conversions.

`u, v` are integers in [0, 1000) relative to the image width / height, `Z` is the depth in integer millimetres. The
pixel rules (docs/data_formats.md): a continuous image coordinate x quantises as u = floor(1000·x/W) (`to_uv`); an
integer pixel (an annotation, a mask pixel) as u = ceil(1000·col/W) (`uv_of_pixel`); a lookup reads column
floor(u·W/1000), row floor(v·H/1000) (`pixel_of_uv`), which gives back that integer pixel.

The parser never raises: every string yields the valid points it contains plus a `(fragment, reason)` for each
candidate it refused, so a scorer can count a bad answer as wrong and say why.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sp_jax import geometry

UV_RANGE = 1000  # u, v in [0, UV_RANGE)
Z_MAX_MM = 65535  # depth is uint16 millimetres; a larger Z cannot come from any depth map

Point = tuple[int, int, int | None]  # (u, v, Z mm); Z is None when the answer gave a 2-tuple

# Innermost parenthesised group: no brackets inside, so nested / extra brackets around tuples are harmless.
_TUPLE = re.compile(r"\(([^()\[\]]*)\)")
_INT = re.compile(r"[+-]?[0-9]+", re.ASCII)
_FLOAT = re.compile(r"[+-]?([0-9]+\.[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?|[+-]?[0-9]+[eE][+-]?[0-9]+", re.ASCII)
_DIGIT = re.compile(r"[0-9]", re.ASCII)
_FLOOR_GUARD = 1e-6
_MAX_FRAGMENT = 80  # characters of a dropped fragment kept for the report


@dataclass
class ParseResult:
    """Valid points `[(u, v, Z | None), ...]` in answer order, and `(fragment, reason)` for everything refused.

    `out_of_range` repeats the refused tuples that were well-formed integers (u or v outside [0, 1000), or an
    impossible Z): they are points the model did predict, so scorers count them as wrong points, not as silence.
    """

    points: list[Point] = field(default_factory=list)
    dropped: list[tuple[str, str]] = field(default_factory=list)
    out_of_range: list[tuple[int, ...]] = field(default_factory=list)

    @property
    def missing_z(self) -> int:
        """How many points came as 2-tuples (no depth)."""
        return sum(p[2] is None for p in self.points)


def _short(text: str) -> str:
    return text if len(text) <= _MAX_FRAGMENT else text[: _MAX_FRAGMENT - 3] + "..."


def _integers(body: str) -> list[int] | str:
    """One tuple's inside -> its 2 or 3 integers, or the reason it is not a well-formed integer tuple."""
    fields = [f.strip() for f in body.split(",")]
    if len(fields) not in (2, 3):
        return f"expected 2 or 3 values, got {len(fields) if body.strip() else 0}"
    values = []
    for name, text in zip(("u", "v", "Z"), fields, strict=False):
        if _INT.fullmatch(text):
            values.append(int(text))
        elif _FLOAT.fullmatch(text):
            return f"{name} is not an integer: {_short(text)!r}"
        else:
            return f"{name} is not a number: {_short(text)!r}"
    return values


def _range_error(values: Sequence[int]) -> str | None:
    for name, c in zip(("u", "v"), values[:2], strict=True):
        if not 0 <= c < UV_RANGE:
            return f"{name}={c} outside [0, {UV_RANGE})"
    if len(values) == 3 and not 0 < values[2] <= Z_MAX_MM:
        return f"Z={values[2]} mm outside (0, {Z_MAX_MM}]"
    return None


def parse(text: object) -> ParseResult:
    """Every `(u, v, Z)` / `(u, v)` tuple of `text`, validated; total (never raises, whatever `text` is)."""
    result = ParseResult()
    if not isinstance(text, str):
        result.dropped.append((_short(repr(text)), f"answer is not a string but {type(text).__name__}"))
        return result
    rest = []  # text outside the matched tuples, to report numbers the format could not place
    pos = 0
    for m in _TUPLE.finditer(text):
        rest.append(text[pos : m.start()])
        pos = m.end()
        values = _integers(m.group(1))
        if isinstance(values, str):
            result.dropped.append((_short(m.group(0)), values))
        elif reason := _range_error(values):
            result.dropped.append((_short(m.group(0)), reason))
            result.out_of_range.append(tuple(values))
        else:
            result.points.append((values[0], values[1], values[2] if len(values) == 3 else None))
    tail = text[pos:]
    # An opening parenthesis with no closing one is a truncated tuple (generation hit its length limit).
    if "(" in tail:
        cut = tail.rindex("(")
        rest.append(tail[:cut])
        result.dropped.append((_short(tail[cut:]), "unclosed tuple (truncated answer)"))
    else:
        rest.append(tail)
    for chunk in rest:
        if _DIGIT.search(chunk):
            result.dropped.append((_short(chunk.strip()), "numbers outside any (...) tuple"))
    return result


def format_points(points: Iterable[Sequence[int | None]]) -> str:
    """`[(u, v, Z), ...]` (or `(u, v)` where Z is None / absent); raises ValueError for values the parser would drop."""
    parts = []
    for i, p in enumerate(points):
        p = tuple(p)
        if len(p) == 3 and p[2] is None:
            p = p[:2]
        if len(p) not in (2, 3) or not all(isinstance(c, int | np.integer) and not isinstance(c, bool) for c in p):
            raise ValueError(f"point {i}: expected 2 or 3 integers, got {p!r}")
        if reason := _range_error([int(c) for c in p]):
            raise ValueError(f"point {i}: {reason}")
        parts.append("(" + ", ".join(str(int(c)) for c in p) + ")")
    return "[" + ", ".join(parts) + "]"


# ----------------------------------------------------------------------------------------------------------------------
# Pixels <-> (u, v).


def to_uv(x: np.ndarray | float, y: np.ndarray | float, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates in [0, W] x [0, H] -> int `(u, v)`: floor(1000·x/W), floor(1000·y/H), clipped to
    0..999. For points that come from geometry (air targets); an integer pixel quantises with `uv_of_pixel`.

    The clip only matters on the far edge (x == W); coordinates outside the image raise instead of being clipped.
    The floor carries a 1e-6 guard (in u units, i.e. 1e-9·W pixels) so that x = u·W/1000 that went through floating
    point (back-projection and projection) maps back to u rather than u - 1; the range check allows the same slack.
    """
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    for name, c, size in (("x", x, width), ("y", y, height)):
        if size <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        rel = UV_RANGE * c / size
        bad = ~np.isfinite(c) | (rel < -_FLOOR_GUARD) | (rel > UV_RANGE + _FLOOR_GUARD)
        if bad.any():
            raise ValueError(f"{name} outside the image [0, {size}]: {c[bad].reshape(-1)[:5].tolist()}")
    u = np.clip(np.floor(UV_RANGE * x / width + _FLOOR_GUARD), 0, UV_RANGE - 1).astype(np.int64)
    v = np.clip(np.floor(UV_RANGE * y / height + _FLOOR_GUARD), 0, UV_RANGE - 1).astype(np.int64)
    return u, v


def pixel_of_point(
    x: np.ndarray | float, y: np.ndarray | float, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates in [0, W] x [0, H] -> int `(col, row)` of the pixel they fall in: floor, with the
    far edge (x == W, y == H) in the last pixel. An integer coordinate (an annotated pixel) is that very pixel."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    for name, c, size in (("x", x, width), ("y", y, height)):
        bad = ~np.isfinite(c) | (c < 0) | (c > size)
        if bad.any():
            raise ValueError(f"{name} outside the image [0, {size}]: {c[bad].reshape(-1)[:5].tolist()}")
    return np.minimum(np.floor(x), width - 1).astype(np.int64), np.minimum(np.floor(y), height - 1).astype(np.int64)


def uv_of_pixel(col: np.ndarray | int, row: np.ndarray | int, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The quantisation of an integer pixel (col, row): u = ceil(1000·col/W), v = ceil(1000·row/H), at most 999.

    It is the smallest `(u, v)` whose lookup (`pixel_of_uv`) reads pixel (col, row) back — exact for W, H <= 1000,
    where every pixel has such a u. (A floor, as `to_uv` does for continuous coordinates, lands on the neighbour up
    and to the left for most pixels.) For W > 1000 some columns have no u of their own; theirs reads a neighbour.
    Synthetic targets and lifted external annotations both quantise with this one rule.
    """
    col, row = np.asarray(col, dtype=np.int64), np.asarray(row, dtype=np.int64)
    for name, c, size in (("col", col, width), ("row", row, height)):
        if np.any((c < 0) | (c >= size)):
            raise ValueError(f"{name} outside [0, {size}): {c[(c < 0) | (c >= size)].reshape(-1)[:5].tolist()}")
    u = np.minimum(-(-UV_RANGE * col // width), UV_RANGE - 1)
    return u, np.minimum(-(-UV_RANGE * row // height), UV_RANGE - 1)


def pixel_of_uv(u: np.ndarray | int, v: np.ndarray | int, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """`(row, col)` a mask or depth lookup reads for `(u, v)`: floor(v·H/1000), floor(u·W/1000), in exact integer
    arithmetic (the project's rule; RoboAfford-Eval queries use its official rule, `eval.roboafford.official_pixel`)."""
    return (np.asarray(v) * height) // UV_RANGE, (np.asarray(u) * width) // UV_RANGE


def from_uv(u: np.ndarray | int, v: np.ndarray | int, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """`(u, v)` -> pixel coordinates `(x, y)` = (u·W/1000, v·H/1000); lookups read column floor(x), row floor(y)."""
    return (np.asarray(u, dtype=np.float64) * width / UV_RANGE, np.asarray(v, dtype=np.float64) * height / UV_RANGE)


# ----------------------------------------------------------------------------------------------------------------------
# (u, v, Z) <-> camera frame.


def _uvz_array(points: Iterable[Sequence[int | None]] | np.ndarray) -> np.ndarray:
    rows = []
    for i, p in enumerate(points):
        p = tuple(p)
        if len(p) != 3 or p[2] is None:
            raise ValueError(f"point {i} has no Z (a 2-tuple): it cannot be placed in the camera frame")
        rows.append([float(c) for c in p])
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def to_camera(
    points: Iterable[Sequence[int | None]] | np.ndarray, image_size: tuple[int, int], intrinsics: Sequence[float]
) -> np.ndarray:
    """`(u, v, Z mm)` points -> camera-frame float `[N, 3]` metres (x = u·W/1000, y = v·H/1000, then back-project)."""
    uvz = _uvz_array(points)
    x, y = from_uv(uvz[:, 0], uvz[:, 1], *image_size)
    return geometry.backproject(np.stack([x, y], axis=-1), uvz[:, 2] / 1000.0, intrinsics)


def from_camera(xyz: np.ndarray, image_size: tuple[int, int], intrinsics: Sequence[float]) -> np.ndarray:
    """Camera-frame `[N, 3]` metres -> int `[N, 3]` `(u, v, Z mm)`; raises for points outside the image or behind it."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    xy = geometry.project(xyz, intrinsics)
    u, v = to_uv(xy[:, 0], xy[:, 1], *image_size)
    z = np.rint(xyz[:, 2] * 1000.0).astype(np.int64)
    return np.stack([u, v, z], axis=-1)


@dataclass(frozen=True)
class Prediction:
    """One answer. `points[i]` is `(u, v, Z mm)` (Z None for a 2-tuple); `xyz_m[i]` its camera-frame point in metres
    (OpenCV axes; NaN where Z or the intrinsics are missing); `dropped` the `(fragment, reason)` pairs the parser
    refused."""

    text: str
    points: list[Point]
    xyz_m: np.ndarray  # [N, 3] float64
    dropped: list[tuple[str, str]]
    image_size: tuple[int, int]  # (W, H) of the input image

    @classmethod
    def of_answer(cls, text: str, image_size: tuple[int, int], intrinsics: Sequence[float] | None) -> Prediction:
        """Parse `text` and back-project its points for an image of `image_size` (W, H) with `intrinsics`."""
        parsed = parse(text)
        xyz = np.full((len(parsed.points), 3), np.nan)
        with_z = [i for i, p in enumerate(parsed.points) if p[2] is not None]
        if with_z and intrinsics is not None:
            xyz[with_z] = to_camera([parsed.points[i] for i in with_z], image_size, intrinsics)
        return cls(text, parsed.points, xyz, parsed.dropped, tuple(image_size))

    def pixels(self) -> np.ndarray:
        """[N, 2] (x, y) pixel coordinates of the points in the input image."""
        if not self.points:
            return np.zeros((0, 2))
        uv = np.asarray([p[:2] for p in self.points], np.float64)
        return np.stack(from_uv(uv[:, 0], uv[:, 1], *self.image_size), axis=-1)

    def to_json(self) -> dict[str, Any]:
        return {
            "text": self.text,
            "points": [list(p) for p in self.points],
            "xyz_m": [[None if math.isnan(c) else float(c) for c in row] for row in self.xyz_m],
            "dropped": [{"fragment": f, "reason": r} for f, r in self.dropped],
            "image_size": list(self.image_size),
        }

    def summary(self) -> str:
        lines = [f"answer: {self.text!r}"]
        if not self.points:
            lines.append("no parsable point in the answer")
        for i, (p, xyz) in enumerate(zip(self.points, self.xyz_m, strict=True)):
            where = "no Z (2-tuple)" if p[2] is None else f"XYZ = ({xyz[0]:+.3f}, {xyz[1]:+.3f}, {xyz[2]:.3f}) m"
            lines.append(f"point {i}: (u, v, Z) = {p}  ->  {where}")
        lines += [f"dropped {f!r}: {r}" for f, r in self.dropped]
        return "\n".join(lines)
