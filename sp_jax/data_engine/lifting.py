"""External 2D pointing data (RoboAfford / RoboPoint-style LLaVA JSON) + any depth map -> touchable (u, v, Z) QA.

Each record: `{"id", "image", "conversations": [{"from": "human", "value": "<image>\\n..."}, {"from": "gpt", "value":
"[(x, y), ...]"}], "category"?}`; points are absolute pixels (`coords="abs"`, RoboAfford) or fractions of the image
size (`coords="norm"`, RoboPoint). Depth comes from `depth_dir/<image stem>.png`, or, for RGB-only sources, from a
depth estimator (`sp_jax.depth_estimation.DepthEstimator`, metric mm); the paper lifts RoboAfford this way with
monocular depth (§3.1). Points are lifted by the pixel rules of docs/data_formats.md (`touchable.lift`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from sp_jax import points as pts
from sp_jax.data_engine import report as rep
from sp_jax.data_engine import touchable
from sp_jax.data_engine.frames import QA, Frame, InputError, read_depth, read_intrinsics, read_rgb

_POINT = re.compile(r"\(\s*([-+]?[0-9]*\.?[0-9]+)\s*,\s*([-+]?[0-9]*\.?[0-9]+)\s*\)")
# The source's own answer-format instruction asks for 2D pixel tuples; our answers are (u, v, Z), so it is cut.
_FORMAT_HINT = re.compile(r"\s*Your answer should be formatted.*$", re.DOTALL)
SUBTYPE_OF_CATEGORY = {
    "object affordance": "object_affordance",
    "object reference": "object_reference",
    "spatial affordance": "region_reference",
}


def _turns(record: dict, where: str) -> tuple[str, str]:
    conv = record.get("conversations")
    if not isinstance(conv, list) or len(conv) < 2 or not all(isinstance(t, dict) and "value" in t for t in conv[:2]):
        raise InputError(rep.BAD_FIELD, f"{where}: 'conversations' needs a human and a gpt turn")
    question = _FORMAT_HINT.sub("", conv[0]["value"].replace("<image>", "")).strip()
    return question, conv[1]["value"]


DepthFn = Callable[[str, np.ndarray], np.ndarray]  # (image path, RGB uint8 [H, W, 3]) -> depth uint16 mm [H, W]


def depth_from_folder(depth_dir: Path, depth_scale_mm: float) -> DepthFn:
    """Depth maps `depth_dir/<image stem>.png` (value x `depth_scale_mm` mm)."""
    return lambda image, rgb: read_depth(depth_dir / f"{Path(image).stem}.png", depth_scale_mm)


def depth_from_estimator(estimate: Callable[[np.ndarray], np.ndarray]) -> DepthFn:
    """Estimated depth; consecutive records on the same image (the usual layout) reuse one estimate."""
    last: dict[str, np.ndarray] = {}

    def depth(image: str, rgb: np.ndarray) -> np.ndarray:
        if image not in last:
            last.clear()
            last[image] = estimate(rgb)
        return last[image]

    return depth


def lift_record(
    record: dict,
    root: Path,
    depth_of: DepthFn,
    intrinsics: tuple,
    coords: str,
    report: rep.BuildReport,
    where: str,
) -> tuple[Frame, QA]:
    """One record -> (frame, touchable QA); raises InputError with a named reason."""
    if not isinstance(record, dict) or not isinstance(record.get("image"), str):
        raise InputError(rep.BAD_FIELD, f"{where}: needs an 'image' path")
    rid = str(record.get("id", Path(record["image"]).stem))
    where = f"{where} ({rid!r})"
    question, answer = _turns(record, where)
    rgb = read_rgb(root / record["image"])
    depth = depth_of(record["image"], rgb)
    h, w = rgb.shape[:2]
    if depth.shape != (h, w):
        raise InputError(rep.DEPTH_SIZE, f"{where}: depth {depth.shape[::-1]} vs image {(w, h)}")
    xy = np.array([[float(x), float(y)] for x, y in _POINT.findall(answer)]).reshape(-1, 2)
    if coords == "norm":
        xy = xy * [w, h]
    if not len(xy):
        raise InputError(rep.BAD_FIELD, f"{where}: no (x, y) points in the answer {answer[:60]!r}")
    outside = (xy < 0).any(axis=1) | (xy[:, 0] > w) | (xy[:, 1] > h)
    if outside.any():
        raise InputError(rep.POINTS_OUTSIDE, f"{where}: point {xy[outside][0].tolist()} outside the {w}x{h} image")
    uvz, valid = touchable.lift(xy, depth)
    for _ in range(int((~valid).sum())):
        report.skip(rep.NO_DEPTH_AT_POINT, f"{where}: a point was dropped (depth 0 under it)")
    if not valid.any():
        raise InputError(rep.NO_DEPTH_AT_POINT, f"{where}: no target point has valid depth")
    subtype = SUBTYPE_OF_CATEGORY.get(str(record.get("category", "")).lower(), "object_pointing")
    qa = QA(
        rid,
        "touchable",
        subtype,
        question,
        pts.format_points(uvz[valid].tolist()),
        uvz[valid],
        {"category": touchable.CATEGORY[subtype]},
    )
    return Frame(rid, rgb, depth, intrinsics), qa


def read_records(
    path: str | Path,
    depth_dir: str | Path | None,
    intrinsics_file: str | Path,
    report: rep.BuildReport,
    depth_scale_mm: float = 1.0,
    coords: str = "abs",
    estimate_depth: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Iterator[tuple[Frame, QA]]:
    """Lift every usable record of a LLaVA-style JSON list; the others are skipped under a named reason. Depth: the
    maps in `depth_dir`, else `estimate_depth` (RGB uint8 [H, W, 3] -> uint16 mm [H, W]); exactly one is needed."""
    if coords not in ("abs", "norm"):
        raise ValueError(f"coords must be 'abs' or 'norm', got {coords!r}")
    if (depth_dir is None) == (estimate_depth is None):
        raise ValueError("read_records needs depth maps (depth_dir) or a depth estimator (estimate_depth), one of them")
    depth_of = (
        depth_from_folder(Path(depth_dir), depth_scale_mm)
        if depth_dir is not None
        else depth_from_estimator(estimate_depth)
    )
    path = Path(path)
    intrinsics = read_intrinsics(Path(intrinsics_file))
    try:
        records = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(rep.UNREADABLE, f"{path}: cannot read JSON ({e})") from e
    if not isinstance(records, list):
        raise InputError(rep.BAD_FIELD, f"{path}: expected a JSON list of records")
    for n, record in enumerate(records):
        try:
            yield lift_record(record, path.parent, depth_of, intrinsics, coords, report, f"{path}: record {n}")
        except InputError as e:
            report.skip(e.reason, str(e))
        else:
            report.keep("queries")
