"""RoboAfford-Eval conversion and scoring against the official rules (PROVENANCE.md), recomputed here independently.

Needs the real benchmark at ../shared/data/roboafford_eval (skips when absent); nothing from it enters the repo.
"""

import json

import numpy as np
import pytest
from paths import DATA
from PIL import Image

from sp_jax import cli
from sp_jax.eval import bench, metrics

SRC = DATA / "roboafford_eval"
pytestmark = pytest.mark.skipif(not (SRC / "annotations_normxy.json").is_file(), reason="RoboAfford-Eval not present")

CATS = {"object affordance": "OAP", "object reference": "OAR", "spatial affordance": "SAL"}


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    out = tmp_path_factory.mktemp("roboafford")
    assert cli.main(["bench", "roboafford", "--src", str(SRC), "--out", str(out)]) == 0
    queries = bench.load_bench(out / "bench.jsonl")
    entries = json.loads((SRC / "annotations_normxy.json").read_text())
    # The official valid region, read straight from the source masks: value / 255 > 0.5.
    masks = [np.asarray(Image.open(SRC / "masks" / e["mask"]).convert("L")) / 255.0 > 0.5 for e in entries]
    return queries, entries, masks


def _uv(col, row, w, h):
    """A (u, v) that the official rule reads as column `col`, row `row`: u = round(1000·col / W) (|u·W/1000 - col| is
    at most 0.5·W/1000 < 0.5 for W < 1000, so int(round(u/1000·W)) gives col back)."""
    return round(1000 * col / w), round(1000 * row / h)


def _sample(mask, inside, n, rng):
    rows, cols = np.nonzero(mask if inside else ~mask)
    pick = rng.integers(0, rows.size, size=n)
    return list(zip(cols[pick], rows[pick], strict=True))


def test_conversion_matches_the_benchmark(converted):
    queries, entries, masks = converted
    assert len(queries) == 338
    counts = {c: sum(q.category == c for q in queries) for c in ("OAP", "OAR", "SAL")}
    assert counts == {"OAP": 124, "OAR": 114, "SAL": 100}
    for q, e in zip(queries, entries, strict=True):
        assert q.category == CATS[e["category"]] and q.depth_ref is None and q.image_size == (640, 480)
        assert q.pixel_rule == "roboafford"
        assert "Your answer" not in q.question and e["question"].startswith(q.question)
    # Thresholded masks are written losslessly: spot-check the spatial (JPEG) ones and one object mask.
    for i in [i for i, e in enumerate(entries) if e["category"] == "spatial affordance"][:10] + [0]:
        np.testing.assert_array_equal(bench.load_mask(queries[i]), masks[i])


@pytest.mark.parametrize("inside, expected", [(True, 1.0), (False, 0.0)])
def test_points_inside_score_one_outside_zero(converted, inside, expected):
    queries, _, masks = converted
    rng = np.random.default_rng(1)
    pred = {}
    for q, m in zip(queries, masks, strict=True):
        pts = [(*_uv(c, r, *q.image_size), 1000) for c, r in _sample(m, inside, 3, rng)]
        pred[q.id] = "[" + ", ".join(f"({u}, {v}, {z})" for u, v, z in pts) + "]"
    t = metrics.score(queries, pred).metrics["touchable"]
    assert t["overall"] == expected
    assert t["by_category"] == {"OAP": expected, "OAR": expected, "SAL": expected}


def test_fixed_mix_equals_official_rules(converted):
    queries, entries, masks = converted
    rng = np.random.default_rng(7)
    pred, official = {}, []
    for i, (q, m) in enumerate(zip(queries, masks, strict=True)):
        w, h = q.image_size
        n_in, n_out = i % 4, (i // 4) % 3
        pts = [_uv(c, r, w, h) for c, r in _sample(m, True, n_in, rng) + _sample(m, False, n_out, rng)]
        if i % 5 == 0:
            pts.append((1000 + i, 10))  # outside the image: a miss under the official rules
        if i % 11 == 0:
            pts = []  # no parsable point: 0
        # (u, v) 2-tuples and (u, v, Z) triples alike; the official evaluation.py reads the normalised point
        # (u/1000, v/1000) at column int(round(x·W)), row int(round(y·H)) (Python round); outside the image: a miss.
        text = "[" + ", ".join(f"({u}, {v})" if k % 2 else f"({u}, {v}, 900)" for k, (u, v) in enumerate(pts)) + "]"
        pred[q.id] = text if pts else "I can't tell."
        hits = []
        for u, v in pts:
            x, y = int(round(u / 1000 * w)), int(round(v / 1000 * h))
            hits.append(0 <= x < w and 0 <= y < h and bool(m[y, x]))
        official.append(sum(hits) / len(hits) if hits else 0.0)
    cat = [CATS[e["category"]] for e in entries]
    want = {c: float(np.mean([s for s, k in zip(official, cat, strict=True) if k == c])) for c in ("OAP", "OAR", "SAL")}
    t = metrics.score(queries, pred).metrics["touchable"]
    assert t["overall"] == pytest.approx(float(np.mean(official)), abs=1e-12)
    assert t["by_category"] == pytest.approx(want, abs=1e-12)
    # Overall is the query-weighted mean of the categories (PROVENANCE.md's check).
    assert t["overall"] == pytest.approx((124 * want["OAP"] + 114 * want["OAR"] + 100 * want["SAL"]) / 338)
    assert 0.2 < t["overall"] < 0.8  # a real mix, not a degenerate all-hit / all-miss case
