"""Touchable and air metrics on small hand-computed benches (every number below is worked out in the comments)."""

import math

import numpy as np
import pytest
from PIL import Image

from sp_jax.eval import bench, metrics

# Air camera: W = H = 1000, f = 1000, c = 500, and every answer at Z = 2000 mm, so a point (u, v, 2000) is
# X = (u - 500) * 0.002 m, Y = (v - 500) * 0.002 m, Z = 2 m: the 3D positions below are exact by construction.
AIR_K = [1000.0, 1000.0, 500.0, 500.0]


def _box(center, half=0.05):
    c = np.asarray(center, float)
    return {"box_min": (c - half).tolist(), "box_max": (c + half).tolist()}


OBJECTS = [
    {"name": "A", **_box([0.0, 0.0, 2.0])},
    {"name": "B", **_box([0.6, 0.0, 2.0])},
    {
        "name": "C",
        **_box([-0.4, 0.0, 2.0]),
    },  # an obstacle on A's left: box x in [-0.45, -0.35], inflated [-0.47, -0.33]
]
BODY_B = 0.5 * math.sqrt(3 * 0.1**2)  # half the diagonal of a 10 cm cube


def _air(qid, subtype, **kw):
    return {
        "id": qid,
        "kind": "air",
        "subtype": subtype,
        "image": "rgb.png",
        "image_size": [1000, 1000],
        "intrinsics": AIR_K,
        "objects": OBJECTS,
        "question": f"{subtype} question",
        "answer": "[(600, 500, 2000)]",
        **kw,
    }


AIR_RECORDS = [
    _air("q1", "direction", anchors=[0], direction=[1, 0, 0]),
    _air("q2", "direction_offset", anchors=[0], direction=[-1, 0, 0], distance_m=0.3),
    _air("q3", "body_length", anchors=[1], direction=[1, 0, 0], body_lengths=2, distance_m=2 * BODY_B),
    _air("q4", "between", anchors=[0, 1]),
    _air("q5", "between_offset", anchors=[0, 1], distance_from=0, distance_m=0.2),
    _air("q6", "direction", anchors=[0], direction=[0, -1, 0]),
    _air("q7", "direction_offset", anchors=[0], direction=[-1, 0, 0], distance_m=0.3),
]
AIR_PRED = {
    # X = 0.2 right of A: correct; (0, 0.2): below A, 90° off: wrong.
    "q1": "[(600, 500, 2000), (500, 600, 2000)]",
    # X = -0.3: correct, err 0; X = -0.34: inside C's 2 cm-inflated box only: wrong; X = -0.2: correct, err 0.1.
    "q2": "[(350, 500, 2000), (330, 500, 2000), (400, 500, 2000)]",
    # X = 0.8: right of B, r = 0.2 against r* = 2 * BODY_B = 0.1732: err 0.0268 (within 5 cm).
    "q3": "[(900, 500, 2000)]",
    # t = 0.5 on the axis: correct; 11 cm off: wrong; 9 cm off: correct.
    "q4": "[(650, 500, 2000), (650, 555, 2000), (650, 545, 2000)]",
    # X = 0.2 (t = 1/3), r from A = 0.2: correct, err 0; a 2-tuple has no Z: wrong.
    "q5": "[(600, 500, 2000), (600, 500)]",
    "q6": "",  # empty: one wrong point
    # q7: no prediction at all: one wrong point
}


@pytest.fixture
def air_bench(tmp_path):
    Image.new("RGB", (1000, 1000)).save(tmp_path / "rgb.png")
    bench.write_bench(tmp_path / "bench.jsonl", AIR_RECORDS)
    return bench.load_bench(tmp_path / "bench.jsonl")


def test_air_metrics_mixed_bench(air_bench):
    m = metrics.score(air_bench, AIR_PRED).metrics
    air = m["air"]
    # Counted points 2+3+1+3+2+1+1 = 13; relation-correct 1+2+1+2+1 = 7.
    assert air["DirPt"] == pytest.approx(7 / 13)
    assert air["n_points"] == 13
    # Distance-constrained q2, q3, q5, q7: 3+1+2+1 = 7 points; relation-correct among them: errors 0, 0.1, 0.0268, 0.
    err3 = 0.2 - 2 * BODY_B
    assert air["MetPt@5cm"] == pytest.approx(3 / 4)
    assert air["FullPt"] == pytest.approx(3 / 7)
    assert air["MeanErr_cm"] == pytest.approx(100 * (0 + 0.1 + err3 + 0) / 4)
    cats = air["by_category"]
    assert set(cats) == {"direction", "between", "body_length"}
    d = cats["direction"]  # q1, q2, q6, q7: 2+3+1+1 = 7 points, 3 correct; metric q2, q7: 4 points, errs 0, 0.1
    assert (d["DirPt"], d["MetPt@5cm"], d["FullPt"]) == pytest.approx((3 / 7, 1 / 2, 1 / 4))
    assert d["MeanErr_cm"] == pytest.approx(5.0)
    b = cats["between"]  # q4, q5: 5 points, 3 correct; metric q5: 2 points, one correct with err 0
    assert (b["DirPt"], b["MetPt@5cm"], b["FullPt"], b["MeanErr_cm"]) == pytest.approx((3 / 5, 1.0, 1 / 2, 0.0))
    bl = cats["body_length"]
    assert (bl["DirPt"], bl["MetPt@5cm"], bl["FullPt"]) == pytest.approx((1.0, 1.0, 1.0))
    assert bl["MeanErr_cm"] == pytest.approx(100 * err3)
    assert m["missing"] == {"n": 1, "ids": ["q7"]}
    assert air["n_no_point"] == 2


def test_free_space_margin_is_an_option(air_bench):
    # Without inflation, q2's X = -0.34 point (outside C proper) becomes correct with err 0.04 <= 5 cm.
    m = metrics.score(air_bench, AIR_PRED, metrics.AirRules(free_margin_m=0.0)).metrics["air"]
    assert m["DirPt"] == pytest.approx(8 / 13)
    assert m["MetPt@5cm"] == pytest.approx(4 / 5)
    assert m["FullPt"] == pytest.approx(4 / 7)
    # Free-space test off: the same here (the point is not inside C's un-inflated box).
    off = metrics.score(air_bench, AIR_PRED, metrics.AirRules(free_space=False)).metrics["air"]
    assert off["DirPt"] == pytest.approx(8 / 13)


def test_air_point_inside_referenced_box_is_occupied(air_bench):
    # Inside A itself (X = 0.04, t = 0.067): a referenced box counts un-inflated, and this is inside it.
    q = next(q for q in air_bench if q.id == "q1")
    r = metrics.score_query(q, "[(520, 500, 2000), (530, 500, 2000)]", metrics.AirRules())
    # X = 0.04 lies in A's box: occupied. X = 0.06 is within A's would-be inflation but A is referenced: free.
    assert [p.correct for p in r.points] == [False, True]


def test_between_fractions_through_the_scorer(air_bench):
    q = next(q for q in air_bench if q.id == "q4")  # A at X = 0, B at X = 0.6
    # t = 5 %, 50 %, 95 %: X = 0.03 (inside A anyway), 0.3, 0.57 (inside B anyway); 10 % / 90 % at X = 0.06 / 0.54.
    r = metrics.score_query(
        q, "[(515, 500, 2000), (650, 500, 2000), (785, 500, 2000), (530, 500, 2000)]", metrics.AirRules()
    )
    assert [p.correct for p in r.points] == [False, True, False, True]
    r = metrics.score_query(q, "[(770, 500, 2000), (775, 500, 2000)]", metrics.AirRules(free_space=False))
    assert [p.correct for p in r.points] == [True, False]  # t = 0.9 exactly passes, t = 0.9167 fails


def test_unparsable_and_out_of_range_air_answers(air_bench):
    q = air_bench[0]
    for text in ["", "no idea", "[(12, 34, 5", "[(1.5, 2.5, 3.5)]"]:
        r = metrics.score_query(q, text, metrics.AirRules())
        assert r.points == [] and r.n_counted == 1 and r.score == 0.0
    r = metrics.score_query(q, "[(1200, 500, 2000), (600, 500, 2000)]", metrics.AirRules())
    assert [p.correct for p in r.points] == [True, False] and r.n_counted == 2


# ----------------------------------------------------------------------------------------------------------------------
# Touchable: a 10 x 8 image whose left half (columns 0..4) is the mask; reference depth 1000 mm except row 7, column 0.


@pytest.fixture
def touch_bench(tmp_path):
    mask = np.zeros((8, 10), bool)
    mask[:, :5] = True
    depth = np.full((8, 10), 1000, np.uint16)
    depth[7, 0] = 0
    Image.new("RGB", (10, 8)).save(tmp_path / "rgb.png")
    bench.save_mask(tmp_path / "mask.png", mask)
    bench.save_depth(tmp_path / "depth.png", depth)
    common = {"kind": "touchable", "image": "rgb.png", "image_size": [10, 8], "mask": "mask.png", "question": "q"}
    records = [
        {"id": "t1", "category": "OAP", "depth_ref": "depth.png", **common},
        {"id": "t2", "category": "OAR", "depth_ref": "depth.png", **common},
        {"id": "t3", "category": "SAL", "depth_ref": "depth.png", **common},
        {"id": "t4", "category": "SAL", "depth_ref": None, **common},
    ]
    bench.write_bench(tmp_path / "bench.jsonl", records)
    return bench.load_bench(tmp_path / "bench.jsonl")


def test_touchable_metrics(touch_bench):
    pred = {
        # column floor(u * 10 / 1000): 450 -> 4 (in), 500 -> 5 (out); u = 1200 is outside the image: a miss. 1/3.
        "t1": "[(450, 100, 1000), (500, 100, 1100), (1200, 50, 7)]",
        # all in the mask: 3/3. No Z; |990 - 1000| = 10; (0, 999) reads row 7, column 0 where the depth is invalid.
        "t2": "[(100, 100), (200, 200, 990), (0, 999, 1000)]",
        "t3": "I cannot answer that.",
        # t4 missing
    }
    m = metrics.score(touch_bench, pred).metrics
    t = m["touchable"]
    assert t["overall"] == pytest.approx((1 / 3 + 1 + 0 + 0) / 4)
    assert t["by_category"] == pytest.approx({"OAP": 1 / 3, "OAR": 1.0, "SAL": 0.0})
    assert t["mae_z_mm"] == pytest.approx({"in": 5.0, "out": 100.0, "all": 110 / 3})
    assert (t["n_queries"], t["n_points"], t["n_depth_invalid"], t["n_no_z"], t["n_no_point"]) == (4, 6, 1, 1, 2)
    assert m["missing"] == {"n": 1, "ids": ["t4"]}
    assert "air" not in m


def test_touchable_without_depth_reference_has_no_mae(touch_bench):
    t = metrics.score(touch_bench[3:], {"t4": "[(0, 0, 500)]"}).metrics["touchable"]
    assert t["overall"] == 1.0
    assert t["mae_z_mm"] == {"in": None, "out": None, "all": None}
