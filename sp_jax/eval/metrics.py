"""Touchable and air metrics of SpatialPoint-Bench (paper §3.4 and supplement §A; the rules: docs/evaluation.md).

Geometry comes only from `sp_jax.geometry` (the module the data engine synthesises with), and the answer parsing only
from `sp_jax.points`. Conventions that the paper leaves implicit and this scorer fixes:

- A point is a well-formed integer tuple of the answer. Tuples outside the valid range (`u`/`v` outside [0, 1000),
  impossible Z) are predicted points that are wrong: misses for touchable, relation-wrong for air — except that a
  touchable point with `u, v` in range and an impossible Z is still scored by its mask (Acc2D is 2D: Z never changes
  it); its Z is counted as out of range for MAE_Z instead.
- A query with no point (empty, unparsable, or no prediction at all) scores 0 (touchable) and counts as one wrong point
  in every air denominator it belongs to, so silence never raises a micro average.
- A touchable point `(u, v, ...)` is looked up by the query's pixel rule: "floor" (the synthetic bench) reads column
  floor(u·W/1000), row floor(v·H/1000); "roboafford" (RoboAfford-Eval) is its official `evaluation.py` rule,
  `roboafford_pixel`. A point whose pixel falls outside the image is a miss that counts.
- MAE_Z uses points with a Z and a valid (non-zero) reference depth; the others are counted, not averaged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sp_jax import geometry, points
from sp_jax.eval import bench as bench_lib
from sp_jax.eval.bench import Query

_EPS = 1e-9  # metric-tolerance comparisons: a distance error of exactly 5 cm passes


@dataclass(frozen=True)
class AirRules:
    """Air-point tolerances (supplement §A). `free_margin_m` inflates non-referenced boxes; `free_space=False` skips
    the occupancy test altogether."""

    cone_deg: float = 30.0
    between_lo: float = 0.1
    between_hi: float = 0.9
    corridor_m: float = 0.10
    free_space: bool = True
    free_margin_m: float = 0.02
    distance_tol_m: float = 0.05


PAPER_RULES = AirRules()


@dataclass
class PointResult:
    """One predicted point. `correct`: in the mask (touchable) or relation-correct and in free space (air)."""

    uvz: tuple[int, ...]
    correct: bool
    xyz: np.ndarray | None = None  # [3] camera frame, metres (air points with a valid Z)
    dist_err_m: float | None = None  # |r - r*| (air, distance-constrained, valid Z)
    z_err_mm: float | None = None  # |Z - Z_ref| (touchable with a reference depth)
    z_ref_invalid: bool = False  # touchable: the reference depth is 0 (invalid) at this point's pixel
    z_out_of_range: bool = False  # touchable: u, v in range but Z outside (0, 65535] (scored in 2D, not in MAE_Z)
    pixel: tuple[int, int] | None = None  # touchable: the (row, col) it was scored at; None outside the image


@dataclass
class QueryResult:
    query: Query
    text: str | None  # None: no prediction for this query
    parsed: points.ParseResult
    points: list[PointResult] = field(default_factory=list)

    @property
    def score(self) -> float:
        """Fraction of correct points (0 when there is none)."""
        return sum(p.correct for p in self.points) / len(self.points) if self.points else 0.0

    @property
    def n_counted(self) -> int:
        """Points in the micro denominators: a query without points counts as one wrong point."""
        return max(len(self.points), 1)


# ----------------------------------------------------------------------------------------------------------------------
# Per query.


def roboafford_pixel(u: int, v: int, size: tuple[int, int]) -> tuple[int, int] | None:
    """(row, col) RoboAfford-Eval's official `evaluation.py` reads for a point (u, v): it takes the normalised point
    x = u/1000, y = v/1000 and reads column int(round(x·W)), row int(round(y·H)) — Python's round, half to even — of
    the mask; None when that pixel is outside the image (a miss that still counts in the query's denominator)."""
    w, h = size
    col, row = int(round(u / points.UV_RANGE * w)), int(round(v / points.UV_RANGE * h))
    return (row, col) if 0 <= col < w and 0 <= row < h else None


def floor_pixel(u: int, v: int, size: tuple[int, int]) -> tuple[int, int]:
    """(row, col) = (floor(v·H/1000), floor(u·W/1000)): the project's lookup (`points.pixel_of_uv`)."""
    row, col = points.pixel_of_uv(u, v, *size)
    return int(row), int(col)


PIXEL_RULES = {"floor": floor_pixel, "roboafford": roboafford_pixel}


def score_touchable(q: Query, parsed: points.ParseResult) -> list[PointResult]:
    mask = bench_lib.load_mask(q)
    depth = bench_lib.load_depth(q) if q.depth_ref is not None else None
    lookup = PIXEL_RULES[q.pixel_rule]
    in_range = lambda t: len(t) == 3 and all(0 <= c < points.UV_RANGE for c in t[:2])
    # Out-of-range tuples with u, v in range have an impossible Z: still scored in 2D, their Z counted as invalid.
    candidates = [(p, False) for p in parsed.points] + [(t, True) for t in parsed.out_of_range if in_range(t)]
    out = []
    for uvz, bad_z in candidates:
        pixel = lookup(uvz[0], uvz[1], q.image_size)
        result = PointResult(tuple(uvz), pixel is not None and bool(mask[pixel]), z_out_of_range=bad_z, pixel=pixel)
        if depth is not None and pixel is not None and uvz[2] is not None and not bad_z:
            ref = int(depth[pixel])
            result.z_err_mm, result.z_ref_invalid = (float(abs(uvz[2] - ref)), False) if ref > 0 else (None, True)
        out.append(result)
    # u or v outside [0, 1000): outside the image, misses.
    return out + [PointResult(t, False) for t in parsed.out_of_range if not in_range(t)]


def score_air(q: Query, parsed: points.ParseResult, rules: AirRules) -> list[PointResult]:
    valid = [p for p in parsed.points if p[2] is not None]
    out = [PointResult(p, False) for p in parsed.points if p[2] is None]  # no Z: cannot be placed in 3D
    out += [PointResult(t, False) for t in parsed.out_of_range]
    if not valid:
        return out
    xyz = points.to_camera(valid, q.image_size, q.intrinsics)  # [N, 3]
    centers = [q.objects[i].box.center for i in q.anchors]
    if q.subtype.startswith("between"):
        relation = geometry.in_between(
            xyz, centers[0], centers[1], rules.between_lo, rules.between_hi, rules.corridor_m
        )
    else:
        relation = geometry.in_cone(xyz, centers[0], q.direction, rules.cone_deg)
    if rules.free_space:
        boxes = [o.box for o in q.objects]
        relation &= geometry.is_free(xyz, boxes, referenced=set(q.anchors), margin_m=rules.free_margin_m)
    errs: list[float | None] = [None] * len(valid)
    if q.distance_constrained:
        c = q.objects[q.distance_from].box.center if q.subtype == "between_offset" else centers[0]
        errs = np.abs(np.linalg.norm(xyz - c, axis=-1) - q.distance_m).tolist()
    return [PointResult(p, bool(ok), x, err) for p, ok, x, err in zip(valid, relation, xyz, errs, strict=True)] + out


def score_query(q: Query, text: str | None, rules: AirRules) -> QueryResult:
    parsed = points.parse(text) if text is not None else points.ParseResult()
    pts = score_touchable(q, parsed) if q.kind == "touchable" else score_air(q, parsed, rules)
    return QueryResult(q, text, parsed, pts)


# ----------------------------------------------------------------------------------------------------------------------
# Aggregation.


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _ratio(num: int, den: int) -> float | None:
    return num / den if den else None


def touchable_metrics(results: Sequence[QueryResult]) -> dict[str, Any]:
    by_cat: dict[str, list[float]] = {}
    for r in results:
        by_cat.setdefault(r.query.category, []).append(r.score)
    pts = [p for r in results for p in r.points]
    z_in = [p.z_err_mm for p in pts if p.z_err_mm is not None and p.correct]
    z_out = [p.z_err_mm for p in pts if p.z_err_mm is not None and not p.correct]
    return {
        "overall": _mean([r.score for r in results]),
        "by_category": {c: _mean(s) for c, s in sorted(by_cat.items())},
        "mae_z_mm": {"in": _mean(z_in), "out": _mean(z_out), "all": _mean(z_in + z_out)},
        "n_queries": len(results),
        "n_points": len(pts),
        "n_depth_invalid": sum(p.z_ref_invalid for p in pts),
        "n_z_out_of_range": sum(p.z_out_of_range for p in pts),
        "n_no_z": sum(r.parsed.missing_z for r in results),
        "n_no_point": sum(not r.points for r in results),
    }


def _air_block(results: Sequence[QueryResult], tol_m: float) -> dict[str, Any]:
    n_all = sum(r.n_counted for r in results)
    n_rel = sum(p.correct for r in results for p in r.points)
    dist = [r for r in results if r.query.distance_constrained]
    cond = [p.dist_err_m for r in dist for p in r.points if p.correct]  # relation-correct, distance-constrained
    n_met = sum(e <= tol_m + _EPS for e in cond)
    mean_err = _mean(cond)
    return {
        "DirPt": _ratio(n_rel, n_all),
        "MetPt@5cm": _ratio(n_met, len(cond)),
        "FullPt": _ratio(n_met, sum(r.n_counted for r in dist)),
        "MeanErr_cm": None if mean_err is None else 100.0 * mean_err,
        "n_points": n_all,
        "n_metric_points": sum(r.n_counted for r in dist),
        "n_relation_correct_metric": len(cond),
    }


def air_metrics(results: Sequence[QueryResult], rules: AirRules) -> dict[str, Any]:
    out = _air_block(results, rules.distance_tol_m)
    cats = sorted({r.query.category for r in results})
    out["by_category"] = {
        c: _air_block([r for r in results if r.query.category == c], rules.distance_tol_m) for c in cats
    }
    out["n_queries"] = len(results)
    out["n_no_point"] = sum(not r.points for r in results)
    return out


@dataclass
class Scores:
    metrics: dict[str, Any]  # the metrics JSON (issue 5)
    results: list[QueryResult]  # per query, bench order


def score(bench: Sequence[Query], predictions: Mapping[str, str], rules: AirRules = PAPER_RULES) -> Scores:
    """Score raw model texts `{id: text}` against a bench; queries without a prediction count as wrong."""
    results = [score_query(q, predictions.get(q.id), rules) for q in bench]
    metrics: dict[str, Any] = {}
    touch = [r for r in results if r.query.kind == "touchable"]
    air = [r for r in results if r.query.kind == "air"]
    if touch:
        metrics["touchable"] = touchable_metrics(touch)
    if air:
        metrics["air"] = air_metrics(air, rules)
    missing = [q.id for q in bench if q.id not in predictions]
    metrics["missing"] = {"n": len(missing), "ids": missing}
    return Scores(metrics, results)
