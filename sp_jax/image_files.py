"""Image, depth-map and mask files → arrays: the one reader every command uses (predict, the data engine, the bench).

Each reader raises `ImageFileError` (a `UserError`) whose message starts with the file's path; the caller adds its
own context in front (a flag, a bench line and field) or maps it to its own error (the data engine's reasons, by
`ImageFileError.unreadable`).
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image

from sp_jax import depth as depth_lib
from sp_jax.errors import UserError

_MASK_MODES = ("1", "L", "I;16", "I")  # read as stored; any other mode is converted to luminance ("L") first


class ImageFileError(UserError):
    """A file that is not the image / depth map / mask asked for. `unreadable`: it could not be decoded at all (as
    opposed to decoded but holding the wrong kind of values)."""

    def __init__(self, path: str | os.PathLike, problem: str, unreadable: bool = False):
        super().__init__(f"{path}: {problem}")
        self.path = path
        self.unreadable = unreadable


def _open(path: str | os.PathLike, what: str) -> Image.Image:
    try:
        return Image.open(path)
    except (OSError, ValueError) as e:
        raise ImageFileError(path, f"cannot read {what} ({e})", unreadable=True) from e


def _decode(path: str | os.PathLike, what: str, im: Image.Image) -> np.ndarray:
    try:
        return np.asarray(im)
    except (OSError, ValueError) as e:  # a truncated file fails here, when the pixels are decoded
        raise ImageFileError(path, f"cannot read {what} ({e})", unreadable=True) from e


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """An image file → uint8 [H, W, 3] (alpha dropped, grayscale expanded)."""
    with _open(path, "image") as im:
        try:
            im = im.convert("RGB")
        except (OSError, ValueError) as e:
            raise ImageFileError(path, f"cannot read image ({e})", unreadable=True) from e
        return _decode(path, "image", im)


def read_depth(path: str | os.PathLike, scale_mm: float = 1.0, scale_hint: str = "--depth-scale") -> np.ndarray:
    """A single-channel integer (16-bit) depth image → uint16 [H, W] mm: value · `scale_mm`, rounded; 0 stays invalid.

    An 8-bit image is refused (255 mm at most; the message points at `scale_hint`, the caller's name for the scale),
    so is any other mode than a single integer channel; a map with almost no valid pixel warns (DepthWarning)."""
    with _open(path, "depth") as im:
        mode, raw = im.mode, _decode(path, "depth", im)
    if raw.ndim != 2 or raw.dtype.kind not in "uib":
        raise ImageFileError(
            path, f"has image mode {mode!r}; expected a single-channel integer depth image (e.g. a 16-bit PNG)"
        )
    try:
        depth_lib.check_depth_image(raw, str(path), scale_hint)
    except ValueError as e:
        raise ImageFileError(path, str(e).removeprefix(f"{path}: ")) from e
    mm = raw if scale_mm == 1 else np.rint(raw.astype(np.float64) * scale_mm)
    if mm.min(initial=0) < 0 or mm.max(initial=0) > np.iinfo(np.uint16).max:
        raise ImageFileError(path, f"depth · {scale_mm} leaves the uint16 millimetre range")
    mm = mm.astype(np.uint16)
    depth_lib.warn_if_mostly_invalid(mm, str(path))
    return mm


def read_mask(path: str | os.PathLike, threshold: float) -> np.ndarray:
    """A mask image → bool [H, W]: value / full scale (255; 65535 for 16-bit) > `threshold`; 1-bit images as stored.
    Colour masks are converted to luminance first."""
    with _open(path, "mask") as im:
        try:
            im = im if im.mode in _MASK_MODES else im.convert("L")
        except (OSError, ValueError) as e:
            raise ImageFileError(path, f"cannot read mask ({e})", unreadable=True) from e
        raw = _decode(path, "mask", im)
    if raw.dtype == bool:
        return raw
    full = 255.0 if raw.dtype == np.uint8 else 65535.0
    return raw.astype(np.float64) / full > threshold
