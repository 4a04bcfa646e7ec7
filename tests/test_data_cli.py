"""`sp-jax data synth|build` end to end on tiny inputs: TFDS splits, bench.jsonl scored by the evaluation, reports."""

import json

import numpy as np
import pytest
from PIL import Image

from sp_jax.data_engine import cli
from sp_jax.data_engine import report as rep
from sp_jax.data_engine.frames import rle_decode
from sp_jax.eval import bench as bench_lib
from sp_jax.eval import metrics
from sp_jax.input_pipeline import tfds_builder


def test_synth_writes_tfds_splits_and_a_perfectly_scored_bench(tmp_path, capsys):
    assert cli.main(["synth", "--out", str(tmp_path), "--scenes", "3", "--size", "48,64", "--seed", "7"]) == 0
    dataset = tmp_path / "tfds" / "spatialpoint" / "1.0.0"
    train, bench = tfds_builder.RecordSource(dataset, "train"), tfds_builder.RecordSource(dataset, "bench")
    queries = bench_lib.load_bench(tmp_path / "bench.jsonl")
    assert len(train) > 0 and len(bench) == len(queries) > 0
    records = [train[i] for i in range(len(train))]
    assert sorted(r["index"] for r in records) == list(range(len(train)))
    assert {r["kind"] for r in records} <= {"touchable", "air"}
    for r in records:
        assert r["rgb"].shape == (48, 64, 3) and r["depth_mm"].shape == (48, 64)
        meta = json.loads(r["meta"])
        if r["kind"] == "touchable":  # the valid-region mask travels with the record
            u, v = r["points"][:, 0], r["points"][:, 1]
            assert rle_decode(meta["mask"], r["id"])[(v * 48) // 1000, (u * 64) // 1000].all()
        else:
            assert meta["anchors"] and meta["objects"]
    m = metrics.score(queries, {q.id: q.answer for q in queries}).metrics
    assert m["touchable"]["overall"] == 1.0
    assert "wrote" in capsys.readouterr().out
    report = json.loads((tmp_path / "build_report.json").read_text())
    assert report["kept"]["scenes"] == 3 and report["kept"]["train queries"] == len(train)


def test_synth_is_deterministic_per_seed(tmp_path):
    for name in ("a", "b"):
        assert cli.main(["synth", "--out", str(tmp_path / name), "--scenes", "2", "--size", "32,32"]) == 0
    assert (tmp_path / "a" / "bench.jsonl").read_text() == (tmp_path / "b" / "bench.jsonl").read_text()


def test_build_detections_and_errors(tmp_path, capsys):
    depth = np.full((30, 40), 900, np.uint16)
    depth[8:22, 12:28] = 700
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(tmp_path / "rgb.png")
    Image.fromarray(depth).save(tmp_path / "d.png")
    mask = np.zeros((30, 40), np.uint8)
    mask[8:22, 12:28] = 255
    Image.fromarray(mask).save(tmp_path / "m.png")
    det = {
        "frames": [
            {
                "id": "f0",
                "image": "rgb.png",
                "depth": "d.png",
                "intrinsics": [40, 40, 20, 15],
                "detections": [{"caption": "box", "box": [12, 8, 28, 22], "mask": "m.png"}],
            }
        ]
    }
    (tmp_path / "det.json").write_text(json.dumps(det))
    out = tmp_path / "out"
    assert cli.main(["build", "--source", "detections", "--input", str(tmp_path / "det.json"), "--out", str(out)]) == 0
    queries = bench_lib.load_bench(out / "bench.jsonl")
    assert queries and all(q.kind == "air" for q in queries)
    assert metrics.score(queries, {q.id: q.answer for q in queries}).metrics["air"]["DirPt"] == 1.0

    det["frames"][0]["intrinsics"] = {"fx": 40}  # the only frame is unusable: the build stops with the reason
    (tmp_path / "det.json").write_text(json.dumps(det))
    with pytest.raises(rep.NothingValidError, match=rep.INTRINSICS_FIELDS):
        cli.main(["build", "--source", "detections", "--input", str(tmp_path / "det.json"), "--out", str(out) + "2"])


def test_build_roboafford_json(tmp_path):
    (tmp_path / "depth").mkdir()
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(tmp_path / "a.png")
    Image.fromarray(np.full((30, 40), 800, np.uint16)).save(tmp_path / "depth" / "a.png")
    (tmp_path / "intr.json").write_text(json.dumps({"fx": 40, "fy": 40, "cx": 20, "cy": 15}))
    data = [
        {
            "id": "r0",
            "image": "a.png",
            "conversations": [
                {"from": "human", "value": "<image>\nPoint to the cup."},
                {"from": "gpt", "value": "[(0.5, 0.25)]"},
            ],
        }
    ]
    (tmp_path / "data.json").write_text(json.dumps(data))
    args = [
        "build",
        "--source",
        "roboafford-json",
        "--input",
        str(tmp_path / "data.json"),
        "--depth",
        str(tmp_path / "depth"),
        "--intrinsics",
        str(tmp_path / "intr.json"),
        "--coords",
        "norm",
    ]
    assert cli.main([*args, "--out", str(tmp_path / "out")]) == 0
    rec = tfds_builder.RecordSource(tmp_path / "out" / "tfds" / "spatialpoint" / "1.0.0", "train")[0]
    # (0.5, 0.25) of 40x30 is pixel (20, 7); an integer pixel quantises as u = ceil(1000·20/40) = 500,
    # v = ceil(1000·7/30) = 234, which reads row floor(234·30/1000) = 7 back (docs/data_formats.md).
    assert rec["answer"] == "[(500, 234, 800)]" and rec["question"] == "Point to the cup."


def test_bad_size_argument():
    with pytest.raises(SystemExit):
        cli.main(["synth", "--out", "x", "--scenes", "1", "--size", "64"])


def test_synth_with_beam_gives_the_same_records(tmp_path):
    pytest.importorskip("apache_beam")
    args = ["synth", "--scenes", "3", "--size", "32,32", "--bench-scenes", "1"]
    for name, extra in (("local", []), ("beam", ["--beam"])):
        assert cli.main([*args, *extra, "--out", str(tmp_path / name)]) == 0
    local, beam = (
        tfds_builder.RecordSource(tmp_path / n / "tfds" / "spatialpoint" / "1.0.0", "train") for n in ("local", "beam")
    )
    by_index = lambda src: sorted((src[i] for i in range(len(src))), key=lambda r: r["index"])
    for a, b in zip(by_index(local), by_index(beam), strict=True):
        assert a["id"] == b["id"] and a["answer"] == b["answer"] and a["meta"] == b["meta"]
        np.testing.assert_array_equal(a["rgb"], b["rgb"])
        np.testing.assert_array_equal(a["depth_mm"], b["depth_mm"])
