"""Air QA: every generated target satisfies its relation under the scorer (DirPt = MetPt@5cm = FullPt = 1), on
synthetic scenes and on the real APC shelf frames; detections JSON input and its named skip reasons."""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sp_jax import geometry
from sp_jax import points as pts
from sp_jax.data_engine import air, detections, samples
from sp_jax.data_engine import report as rep
from sp_jax.data_engine.frames import Frame, rle_decode, rle_encode
from sp_jax.eval import bench as bench_lib
from sp_jax.eval import metrics

APC = Path(__file__).resolve().parents[2] / "shared" / "data" / "rgbd" / "apc_shelf"


def _score_bench(tmp_path, frames_qas):
    writer = samples.BenchWriter(tmp_path)
    for frame, qas in frames_qas:
        writer.add(frame, qas)
    queries = bench_lib.load_bench(writer.close())
    return metrics.score(queries, {q.id: q.answer for q in queries}).metrics


def _assert_perfect(m):
    assert m["air"]["DirPt"] == 1.0 and m["air"]["MetPt@5cm"] == 1.0 and m["air"]["FullPt"] == 1.0
    assert m["missing"]["n"] == 0


def test_synthetic_targets_score_perfectly_consistency(tmp_path):
    """A consistency check, not a reference: the generator and the scorer share `sp_jax.geometry`, so an error there
    passes here (test_geometry.py and test_eval_metrics.py check the geometry and the scores by hand)."""
    frames_qas = [samples.scene_qas(seed, (72, 96)) for seed in range(6)]
    air_qas = [q for _, qs in frames_qas for q in qs if q.kind == "air"]
    assert {q.subtype for q in air_qas} == set(air.SUBTYPES)
    m = _score_bench(tmp_path, frames_qas)
    _assert_perfect(m)
    assert m["touchable"]["overall"] == 1.0 and m["touchable"]["mae_z_mm"]["all"] == 0.0


def test_targets_meet_their_metadata(tmp_path):
    frame, qas = samples.scene_qas(11, (72, 96))
    for q in (q for q in qas if q.kind == "air"):
        boxes = [geometry.Box(np.array(o["box_min"]), np.array(o["box_max"])) for o in q.meta["objects"]]
        xyz = pts.to_camera(pts.parse(q.answer).points, frame.image_size, frame.intrinsics)
        assert geometry.in_frustum(xyz, frame.intrinsics, frame.image_size).all()
        assert geometry.is_free(xyz, boxes, referenced=set(q.meta["anchors"])).all()
        if q.subtype == "body_length":
            bl = boxes[q.meta["anchors"][0]].body_length
            assert q.meta["distance_m"] == pytest.approx(q.meta["body_lengths"] * bl)
            assert "body length" in q.question
        if "direction" in q.meta:
            assert air.relation_phrase(np.array(q.meta["direction"])) in q.question


def test_hidden_targets_are_rejected():
    """A target behind a surface no detection explains (e.g. inside the table) is refused."""
    depth = np.full((40, 40), 1000, np.uint16)
    mask = np.zeros((40, 40), bool)
    mask[15:25, 15:25] = True
    depth[mask] = 800
    frame = Frame("f", np.zeros((40, 40, 3), np.uint8), depth, (40.0, 40.0, 20.0, 20.0))
    objects = air.lift_objects(frame, [air.Detection("cup", mask)], rep.BuildReport())
    meta = {"objects": air.objects_meta(objects), "anchors": [0], "direction": [0.0, 0.0, 1.0]}
    # Straight behind the cup: its own pixels explain the occlusion.
    assert air.check_targets(frame, objects, meta, pts.from_camera([[0.0, 0.0, 0.95]], (40, 40), frame.intrinsics))[0]
    # Right of and behind the cup: in front of the wall is fine, behind the wall (no detection there) is not.
    meta["direction"] = [2**-0.5, 0.0, 2**-0.5]
    seen, hidden = pts.from_camera([[0.15, 0.0, 0.95], [0.25, 0.0, 1.2]], (40, 40), frame.intrinsics)
    assert air.check_targets(frame, objects, meta, np.stack([seen, hidden])).tolist() == [True, False]


def test_rle_round_trip_and_coco_string():
    rng = np.random.default_rng(0)
    mask = rng.random((7, 9)) > 0.5
    np.testing.assert_array_equal(rle_decode(rle_encode(mask), "t"), mask)
    # pycocotools' compressed string of a 3x3 mask with the centre pixel set: counts [4, 1, 4] -> "42" + "1" + "4"...
    assert rle_decode({"size": [3, 3], "counts": "414"}, "t").sum() == 1


def _write_detections(tmp_path, frames):
    path = tmp_path / "det.json"
    path.write_text(json.dumps({"frames": frames}))
    return path


def test_detections_json_named_skips(tmp_path):
    depth = np.full((30, 40), 900, np.uint16)
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(tmp_path / "rgb.png")
    Image.fromarray(depth).save(tmp_path / "d.png")
    Image.fromarray(np.zeros((30, 40), np.uint16)).save(tmp_path / "d0.png")
    mask = np.zeros((30, 40), bool)
    mask[10:20, 10:20] = True
    good = {"caption": "mug", "mask": rle_encode(mask)}
    frames = [
        {
            "id": "a",
            "image": "rgb.png",
            "depth": "d.png",
            "intrinsics": {"fx": 40, "fy": 40, "cx": 20, "cy": 15},
            "detections": [good, {"caption": "big", "mask": rle_encode(np.ones((31, 40), bool))}],
        },
        {"id": "b", "image": "rgb.png", "depth": "d.png", "intrinsics": {"fx": 40}, "detections": [good]},
        {"id": "c", "image": "rgb.png", "depth": "d0.png", "intrinsics": [40, 40, 20, 15], "detections": [good]},
    ]
    report = rep.BuildReport()
    read = list(detections.read_frames(_write_detections(tmp_path, frames), report))
    assert [f.id for f, _ in read] == ["a", "c"] and report.skipped[rep.INTRINSICS_FIELDS] == 1
    for frame, dets in read:
        detections.frame_qas(frame, dets, 0, report)
    assert report.skipped[rep.MASK_SIZE] == 1 and report.skipped[rep.NO_DEPTH_UNDER_OBJECT] == 1
    assert report.kept["objects"] == 1


@pytest.mark.skipif(not APC.is_dir(), reason="APC shelf frames not present")
def test_apc_shelf_frames_with_their_masks_as_detections(tmp_path):
    objects = sorted(p.name.removesuffix(".thresh.txt") for p in (APC / "fcn_masks").glob("*.thresh.txt"))
    frames = []
    for n in range(3):
        stem = f"frame-{n:06d}"
        frames.append(
            {
                "id": stem,
                "image": str(APC / "color" / f"{stem}.color.png"),
                "depth": str(APC / "depth_aligned_mm" / f"{stem}.depth.png"),
                "intrinsics": str(APC / "intrinsics.json"),
                "detections": [
                    {
                        "caption": o.replace("_", " "),
                        "mask": str(APC / "fcn_masks" / f"{stem}.{o}.mask.png"),
                        "mask_threshold": float((APC / "fcn_masks" / f"{o}.thresh.txt").read_text()),
                    }
                    for o in objects
                ],
            }
        )
    report = rep.BuildReport()
    frames_qas = [
        (f, detections.frame_qas(f, d, 0, report))
        for f, d in detections.read_frames(_write_detections(tmp_path, frames), report)
    ]
    assert report.kept["frames"] == 3 and report.kept["objects"] >= 6 and report.kept["queries"] >= 6
    _assert_perfect(_score_bench(tmp_path / "bench", frames_qas))
