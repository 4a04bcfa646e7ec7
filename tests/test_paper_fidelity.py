"""Paper fidelity (issue 12): the touchable pixel rules, RoboAfford-Eval's official scoring rule, Acc2D without Z.

Each test states the rule it checks with hand-computed expectations; none compares the project with itself.
"""

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from sp_jax import points as pts
from sp_jax.data_engine import lifting, touchable
from sp_jax.data_engine import report as rep
from sp_jax.eval import bench, metrics


def _depth_map(w: int, h: int) -> np.ndarray:
    """uint16 [H, W] in which every pixel differs from its 8 neighbours (so a pixel off by one reads another Z)."""
    rows, cols = np.mgrid[:h, :w]
    return ((cols * 7 + rows * 13) % 60000 + 1).astype(np.uint16)


def _assert_every_pixel_reads_back(w: int, h: int) -> None:
    depth = _depth_map(w, h)
    rows, cols = np.mgrid[:h, :w]
    xy = np.stack([cols.ravel(), rows.ravel()], axis=-1).astype(np.float64)  # every integer pixel, as annotations
    uvz, valid = touchable.lift(xy, depth)
    assert valid.all()
    u, v, z = uvz.T
    # The scorer's lookup: column floor(u·W/1000), row floor(v·H/1000), here in plain integer arithmetic.
    np.testing.assert_array_equal((u * w) // 1000, cols.ravel())
    np.testing.assert_array_equal((v * h) // 1000, rows.ravel())
    np.testing.assert_array_equal(z, depth.ravel())
    assert u.max() < 1000 and v.max() < 1000


def test_every_pixel_of_640x480_lifts_to_itself_and_its_depth():
    _assert_every_pixel_reads_back(640, 480)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 500).map(lambda n: 2 * n - 1), st.integers(1, 500).map(lambda n: 2 * n - 1))
def test_every_pixel_of_odd_sizes_lifts_to_itself(w, h):
    _assert_every_pixel_reads_back(w, h)


def test_roboafford_json_annotations_read_back_their_pixel(tmp_path):
    """`data build --source roboafford-json` on a 640x480 frame: (333, 111) was lifted to (520, 231), column 332."""
    w, h = 640, 480
    (tmp_path / "images").mkdir()
    (tmp_path / "depth").mkdir()
    Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(tmp_path / "images" / "f.png")
    depth = _depth_map(w, h)
    Image.fromarray(depth).save(tmp_path / "depth" / "f.png")
    (tmp_path / "intr.json").write_text(json.dumps({"fx": 500, "fy": 500, "cx": 320, "cy": 240}))
    annotated = [(333, 111), (0, 0), (639, 479), (320, 240), (17, 463)]
    answer = "[" + ", ".join(f"({x}, {y})" for x, y in annotated) + "]"
    record = {"id": "r", "image": "images/f.png", "conversations": [{"value": "<image>\nq"}, {"value": answer}]}
    (tmp_path / "data.json").write_text(json.dumps([record]))
    [(_, qa)] = lifting.read_records(
        tmp_path / "data.json", tmp_path / "depth", tmp_path / "intr.json", rep.BuildReport()
    )
    got = pts.parse(qa.answer).points
    # (333, 111) -> u = ceil(333 000 / 640) = 521, v = ceil(111 000 / 480) = 232 -> column 333, row 111.
    assert got[0][:2] == (521, 232)
    for (x, y), (u, v, z) in zip(annotated, got, strict=True):
        assert ((u * w) // 1000, (v * h) // 1000) == (x, y)
        assert z == depth[y, x]


# ----------------------------------------------------------------------------------------------------------------------
# RoboAfford-Eval: tyb197/RoboAfford evaluation.py, `calculate_accuracy`, for a normalised point (x, y) = (u, v) / 1000:
#     col = int(round(x * width)); row = int(round(y * height))        # Python round: half to even
#     hit = 0 <= col < width and 0 <= row < height and mask[row, col] / 255 > 0.5
#     accuracy = hits / len(points)                                     # a point outside the image still counts


def _one_pixel_bench(tmp_path, cases):
    """A touchable bench scored by the RoboAfford rule: per case a `size` (W, H) and the mask pixels (col, row) lit."""
    records = []
    for i, (size, lit) in enumerate(cases):
        w, h = size
        mask = np.zeros((h, w), np.uint8)
        for col, row in lit:
            mask[row, col] = 255
        Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(tmp_path / f"img{i}.png")
        Image.fromarray(mask).save(tmp_path / f"mask{i}.png")
        records.append(
            {
                "id": f"q{i}",
                "kind": "touchable",
                "category": "OAP",
                "image": f"img{i}.png",
                "image_size": [w, h],
                "mask": f"mask{i}.png",
                "pixel_rule": "roboafford",
                "question": "q",
            }
        )
    bench.write_bench(tmp_path / "bench.jsonl", records)
    return bench.load_bench(tmp_path / "bench.jsonl")


def test_roboafford_queries_are_scored_by_the_official_round_rule(tmp_path):
    queries = _one_pixel_bench(
        tmp_path,
        [
            ((100, 100), [(0, 0)]),  # 5/1000·100 = 0.5 rounds to 0 (hit); 0.7 rounds to 1 (miss; floor would hit)
            ((100, 100), [(2, 0)]),  # 1.5 -> 2 and 2.5 -> 2 (half to even): both hit; floor or half-up miss one
            ((100, 100), [(4, 2)]),  # 4.5 -> 4 and rows: 2.5 -> 2, 1.5 -> 2
            ((640, 480), [(639, 0), (639, 479)]),  # v = 999: 479.52 rounds to row 480, outside: a miss that counts
        ],
    )
    pred = {
        "q0": "[(5, 0, 900), (7, 0, 900)]",
        "q1": "[(15, 0, 900), (25, 0, 900)]",
        "q2": "[(45, 25, 900), (45, 15, 900)]",
        "q3": "[(999, 0, 900), (999, 999, 900)]",
    }
    scores = metrics.score(queries, pred)
    assert [r.score for r in scores.results] == [0.5, 1.0, 1.0, 0.5]
    assert scores.metrics["touchable"]["overall"] == 0.75
    assert scores.metrics["touchable"]["n_points"] == 8


def test_the_synthetic_bench_keeps_its_floor_rule(tmp_path):
    """Without `pixel_rule` a point reads column floor(u·W/1000): the cases above score differently."""
    queries = _one_pixel_bench(tmp_path, [((100, 100), [(0, 0)]), ((640, 480), [(639, 0), (639, 479)])])
    queries = [dataclasses.replace(q, pixel_rule="floor") for q in queries]
    scores = metrics.score(queries, {"q0": "[(5, 0, 900), (7, 0, 900)]", "q1": "[(999, 0, 900), (999, 999, 900)]"})
    assert [r.score for r in scores.results] == [1.0, 1.0]


def test_unknown_pixel_rule_is_refused(tmp_path):
    _one_pixel_bench(tmp_path, [((4, 4), [(0, 0)])])
    line = json.loads((tmp_path / "bench.jsonl").read_text())
    line["pixel_rule"] = "nearest"
    (tmp_path / "bench.jsonl").write_text(json.dumps(line) + "\n")
    with pytest.raises(bench.BenchError, match="field 'pixel_rule'"):
        bench.load_bench(tmp_path / "bench.jsonl")


# ----------------------------------------------------------------------------------------------------------------------
# Acc2D is 2D: the mask decides; Z only enters MAE_Z.


def test_acc2d_does_not_depend_on_z(tmp_path):
    mask = np.zeros((8, 10), bool)
    mask[:, :5] = True
    Image.new("RGB", (10, 8)).save(tmp_path / "rgb.png")
    bench.save_mask(tmp_path / "mask.png", mask)
    bench.save_depth(tmp_path / "depth.png", np.full((8, 10), 1000, np.uint16))
    common = {"kind": "touchable", "category": "OAP", "image": "rgb.png", "image_size": [10, 8], "mask": "mask.png"}
    records = [{"id": f"t{i}", "depth_ref": "depth.png", "question": "q", **common} for i in range(3)]
    bench.write_bench(tmp_path / "bench.jsonl", records)
    queries = bench.load_bench(tmp_path / "bench.jsonl")
    # (100, 100) reads column 1, row 0: inside the mask; (900, 100) reads column 9: outside.
    pred = {
        "t0": "[(100, 100, 900), (900, 100, 900)]",
        "t1": "[(100, 100, 0), (900, 100, 0)]",
        "t2": "[(100, 100, 70000), (900, 100, 70000)]",
    }
    t = metrics.score(queries, pred).metrics["touchable"]
    assert t["overall"] == 0.5 and t["by_category"] == {"OAP": 0.5}  # every query 1/2, whatever its Z
    assert t["n_points"] == 6 and t["n_z_out_of_range"] == 4
    assert t["mae_z_mm"] == {"in": 100.0, "out": 100.0, "all": 100.0}  # only t0's Z are scored
