"""External detections (any detector: caption, box, mask as PNG or COCO RLE) + depth + intrinsics -> air QA frames.

The JSON file (docs/data_formats.md) holds `{"intrinsics": ..., "depth_scale_mm": ..., "frames": [...]}`; each frame
gives a unique `id`, `image`, `depth`, optionally its own `intrinsics` / `depth_scale_mm`, and `detections`. Relative
paths resolve against the JSON file's folder; absolute paths are used as given. Bad frames and detections are skipped
under a named reason in the build report.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sp_jax.data_engine import air
from sp_jax.data_engine import report as rep
from sp_jax.data_engine.frames import (
    Frame,
    InputError,
    parse_intrinsics,
    read_depth,
    read_intrinsics,
    read_mask,
    read_rgb,
    rle_decode,
)


def _intrinsics(value: Any, root: Path, where: str) -> tuple[float, float, float, float]:
    if value is None:
        raise InputError(rep.INTRINSICS_FIELDS, f"{where}: no intrinsics (set them per frame or at the top level)")
    return read_intrinsics(root / value) if isinstance(value, str) else parse_intrinsics(value, where)


def _number(raw: dict, key: str, default: float, where: str) -> float:
    """`raw[key]` as a finite number (`default` when absent); anything else is a BAD_FIELD naming the field."""
    value = raw.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InputError(rep.BAD_FIELD, f"{where}: field {key!r}: expected a number, got {value!r}")
    return float(value)


def _detection(raw: Any, root: Path, size: tuple[int, int], where: str) -> air.Detection:
    """One detection; a box (x0, y0, x1, y1 pixels) must lie in the image, the mask is required."""
    if not isinstance(raw, dict) or not isinstance(raw.get("caption"), str) or "mask" not in raw:
        raise InputError(rep.BAD_FIELD, f"{where}: a detection needs 'caption' (string) and 'mask'")
    w, h = size
    box = raw.get("box")
    if box is not None:
        if not isinstance(box, list) or len(box) != 4:
            raise InputError(rep.BAD_FIELD, f"{where}: field 'box': expected [x0, y0, x1, y1] pixels, got {box!r}")
        x0, y0, x1, y1 = (_number({"box": v}, "box", 0.0, where) for v in box)
        if not (0 <= x0 <= x1 <= w and 0 <= y0 <= y1 <= h):
            raise InputError(rep.POINTS_OUTSIDE, f"{where}: box {box} outside the {w}x{h} image")
    mask = raw["mask"]
    if isinstance(mask, str):
        mask = read_mask(root / mask, _number(raw, "mask_threshold", 0.5, where))
    else:
        mask = rle_decode(mask, where)
    return air.Detection(raw["caption"], mask)


def read_frames(path: str | Path, report: rep.BuildReport) -> Iterator[tuple[Frame, list[air.Detection]]]:
    """Frames of a detections JSON file with their detections; unusable frames / detections are skipped and counted."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(rep.UNREADABLE, f"{path}: cannot read detections JSON ({e})") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise InputError(rep.BAD_FIELD, f"{path}: expected an object with a 'frames' list")
    root = path.parent
    top_scale = _number(doc, "depth_scale_mm", 1.0, str(path))
    seen: set[str] = set()
    for n, raw in enumerate(doc["frames"]):
        where = f"{path}: frames[{n}]"
        try:
            if not isinstance(raw, dict) or not all(k in raw for k in ("id", "image", "depth", "detections")):
                raise InputError(rep.BAD_FIELD, f"{where}: needs 'id', 'image', 'depth' and 'detections'")
            where = f"{path}: frame {raw['id']!r}"
            if not isinstance(raw["id"], str | int) or isinstance(raw["id"], bool) or str(raw["id"]) in seen:
                raise InputError(rep.BAD_FIELD, f"{where}: field 'id': expected a unique string, got {raw['id']!r}")
            for key in ("image", "depth"):
                if not isinstance(raw[key], str):
                    raise InputError(rep.BAD_FIELD, f"{where}: field {key!r}: expected a path, got {raw[key]!r}")
            if not isinstance(raw["detections"], list):
                raise InputError(
                    rep.BAD_FIELD, f"{where}: field 'detections': expected a list, got {raw['detections']!r}"
                )
            rgb = read_rgb(root / raw["image"])
            depth = read_depth(root / raw["depth"], _number(raw, "depth_scale_mm", top_scale, where))
            if depth.shape != rgb.shape[:2]:
                raise InputError(rep.DEPTH_SIZE, f"{where}: depth {depth.shape[::-1]} vs image {rgb.shape[1::-1]}")
            intrinsics = _intrinsics(raw.get("intrinsics", doc.get("intrinsics")), root, where)
            frame = Frame(str(raw["id"]), rgb, depth, intrinsics)
            seen.add(frame.id)
        except InputError as e:
            report.skip(e.reason, str(e))
            continue
        detections = []
        for i, det in enumerate(raw["detections"]):
            try:
                detections.append(_detection(det, root, frame.image_size, f"{where}: detection {i}"))
            except InputError as e:
                report.skip(e.reason, str(e))
        report.keep("frames")
        yield frame, detections


def frame_qas(frame: Frame, detections: list[air.Detection], seed: int, report: rep.BuildReport) -> list:
    """Air QA of one frame (deterministic per seed and frame id)."""
    objects = air.lift_objects(frame, detections, report)
    rng = np.random.default_rng(np.random.SeedSequence([seed, *frame.id.encode()]))
    qas = air.frame_queries(frame, objects, rng, frame.id, report)
    report.keep("queries", len(qas))
    return qas
