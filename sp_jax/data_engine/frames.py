"""Frames and QA pairs: the data engine's unit of input (one RGB-D image) and of output (one query on it).

Also the file readers every external source shares: images, uint16 depth maps and masks (`sp_jax.image_files`, its
errors mapped to reasons), intrinsics files and COCO run-length-encoded masks. Each raises `InputError(reason,
message)` with one of `report`'s named reasons.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sp_jax import image_files
from sp_jax.data_engine import report as rep
from sp_jax.errors import UserError


class InputError(UserError):
    """Bad input; `reason` is one of the report's named reasons, the message names the file / field."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame: `rgb` uint8 [H, W, 3], `depth_mm` uint16 [H, W] (0 = invalid), `intrinsics` (fx, fy, cx, cy)."""

    id: str
    rgb: np.ndarray
    depth_mm: np.ndarray
    intrinsics: tuple[float, float, float, float]

    @property
    def image_size(self) -> tuple[int, int]:
        """(W, H)."""
        return self.rgb.shape[1], self.rgb.shape[0]


@dataclasses.dataclass(frozen=True, eq=False)
class QA:
    """One query on a frame. `points` int [N, 3] (u, v, Z mm); `meta` the evaluation metadata (JSON-able; touchable:
    category + `mask` bool [H, W]; air: the bench fields objects .. distance_from)."""

    id: str
    kind: str
    subtype: str
    question: str
    answer: str
    points: np.ndarray
    meta: dict[str, Any]


# ------------------------------------------------------------------------------------------------------- masks / RLE


def rle_encode(mask: np.ndarray) -> dict[str, Any]:
    """bool [H, W] -> COCO uncompressed RLE {"size": [H, W], "counts": [...]} (column-major runs, zeros first)."""
    flat = np.asarray(mask, dtype=bool).ravel(order="F")
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0, *counts]
    return {"size": list(mask.shape), "counts": counts}


def _coco_string_counts(s: str) -> list[int]:
    """COCO's compressed RLE string (pycocotools `rleToString`): 5-bit groups with continuation, deltas from 2 back."""
    counts: list[int] = []
    i = 0
    while i < len(s):
        x, k, more = 0, 0, True
        while more:
            c = ord(s[i]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            i, k = i + 1, k + 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_decode(rle: Any, where: str) -> np.ndarray:
    """COCO RLE (uncompressed counts list or compressed string) -> bool [H, W]."""
    if not isinstance(rle, dict) or "size" not in rle or "counts" not in rle:
        raise InputError(rep.BAD_FIELD, f"{where}: RLE mask needs 'size' and 'counts', got {str(rle)[:80]}")
    h, w = (int(v) for v in rle["size"])
    counts = rle["counts"]
    counts = _coco_string_counts(counts) if isinstance(counts, str) else [int(c) for c in counts]
    if sum(counts) != h * w or min(counts, default=0) < 0:
        raise InputError(rep.BAD_FIELD, f"{where}: RLE counts sum to {sum(counts)}, size {h}x{w} needs {h * w}")
    values = np.arange(len(counts)) % 2 == 1
    return np.repeat(values, counts).reshape((h, w), order="F")


# --------------------------------------------------------------------------------------------------------- file I/O


@contextlib.contextmanager
def _with_reason() -> Iterator[None]:
    """`image_files.ImageFileError` -> InputError: UNREADABLE when the file cannot be decoded, BAD_FIELD otherwise."""
    try:
        yield
    except image_files.ImageFileError as e:
        raise InputError(rep.UNREADABLE if e.unreadable else rep.BAD_FIELD, str(e)) from e


def read_rgb(path: Path) -> np.ndarray:
    """uint8 [H, W, 3]."""
    with _with_reason():
        return image_files.read_rgb(path)


def read_depth(path: Path, scale_mm: float = 1.0) -> np.ndarray:
    """A single-channel 16-bit depth PNG -> uint16 [H, W] mm (value · `scale_mm`, rounded; 0 stays invalid).

    An 8-bit image is refused (it cannot hold millimetres: 255 mm at most); a map with almost no valid pixel warns."""
    with _with_reason():
        return image_files.read_depth(path, scale_mm, scale_hint="depth_scale_mm")


def read_mask(path: Path, threshold: float = 0.5) -> np.ndarray:
    """A mask image -> bool [H, W]: value / (255 or 65535 for 16-bit) > `threshold`."""
    with _with_reason():
        return image_files.read_mask(path, threshold)


def parse_intrinsics(value: Any, where: str) -> tuple[float, float, float, float]:
    """{"fx", "fy", "cx", "cy"} (extra keys ignored) or [fx, fy, cx, cy] -> a checked tuple."""
    if isinstance(value, dict):
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in value]
        if missing:
            raise InputError(rep.INTRINSICS_FIELDS, f"{where}: intrinsics missing field(s) {missing}")
        value = [value[k] for k in ("fx", "fy", "cx", "cy")]
    try:
        fx, fy, cx, cy = (float(v) for v in value)
    except (TypeError, ValueError) as e:
        raise InputError(rep.INTRINSICS_FIELDS, f"{where}: intrinsics must be fx, fy, cx, cy numbers ({e})") from e
    if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
        raise InputError(rep.INTRINSICS_FIELDS, f"{where}: intrinsics must be finite with fx, fy > 0")
    return fx, fy, cx, cy


def read_intrinsics(path: Path) -> tuple[float, float, float, float]:
    try:
        value = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(rep.UNREADABLE, f"{path}: cannot read intrinsics JSON ({e})") from e
    return parse_intrinsics(value, str(path))
