"""Bench / prediction files: valid records load; bad input fails with an error naming the line and field."""

import json

import numpy as np
import pytest
from PIL import Image

from sp_jax.eval import bench


@pytest.fixture
def folder(tmp_path):
    Image.new("RGB", (8, 6)).save(tmp_path / "rgb.png")
    bench.save_mask(tmp_path / "mask.png", np.ones((6, 8), bool))
    bench.save_mask(tmp_path / "small.png", np.ones((5, 8), bool))
    return tmp_path


def touch(qid="t", **kw):
    r = {"id": qid, "kind": "touchable", "category": "OAP", "image": "rgb.png", "image_size": [8, 6]}
    return {**r, "mask": "mask.png", "depth_ref": None, "question": "where?", **kw}


def air(qid="a", **kw):
    objects = [{"name": "cup", "box_min": [0, 0, 1], "box_max": [0.1, 0.1, 1.1]}] * 2
    r = {"id": qid, "kind": "air", "subtype": "direction", "image": "rgb.png", "image_size": [8, 6]}
    return {**r, "intrinsics": [5, 5, 4, 3], "objects": objects, "anchors": [0], "direction": [1, 0, 0],
            "question": "q", "answer": "[(1, 2, 3)]", **kw}  # fmt: skip


def write(folder, records, name="bench.jsonl"):
    path = folder / name
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in records))
    return path


def test_valid_bench_loads(folder):
    qs = bench.load_bench(write(folder, [touch(), "", air(), air("b", subtype="between", anchors=[0, 1])]))
    assert [q.id for q in qs] == ["t", "a", "b"]
    assert qs[0].mask == folder / "mask.png" and qs[0].depth_ref is None
    assert qs[1].category == "direction" and qs[2].category == "between"
    assert qs[1].objects[0].box.contains(np.array([[0.05, 0.05, 1.05]])).tolist() == [True]
    assert bench.load_mask(qs[0]).all()


@pytest.mark.parametrize(
    "record, message",
    [
        (lambda: {k: v for k, v in touch().items() if k != "mask"}, ":1: missing field 'mask'"),
        (lambda: touch(mask="nope.png"), "field 'mask': file not found"),
        (lambda: touch(image_size=[8]), "field 'image_size'"),
        (lambda: touch(kind="surface"), "field 'kind'"),
        (lambda: air(subtype="sideways"), "field 'subtype'"),
        (lambda: air(intrinsics=[0, 5, 4, 3]), "field 'intrinsics'"),
        (lambda: air(anchors=[5]), "field 'anchors'"),
        (lambda: air(subtype="between"), "needs 2 anchor"),
        (lambda: air(subtype="between", anchors=[1, 1]), "two different objects"),
        (lambda: air(direction=[0, 0, 0]), "field 'direction'"),
        (lambda: air(subtype="direction_offset"), "missing field 'distance_m'"),
        (lambda: air(subtype="direction_offset", distance_m=-1), "field 'distance_m': must be > 0"),
        (lambda: air(subtype="body_length", distance_m=0.2), "missing field 'body_lengths'"),
        (lambda: air(subtype="between_offset", anchors=[0, 1], distance_m=0.1), "missing field 'distance_from'"),
        (lambda: air(objects=[{"name": "x", "box_min": [1, 0, 0], "box_max": [0, 1, 1]}]), "exceeds box_max"),
        (lambda: "{not json", ":1: not valid JSON"),
        (lambda: "[1, 2]", "expected a JSON object"),
    ],
)
def test_bad_bench_lines(folder, record, message):
    with pytest.raises(bench.BenchError, match=message.replace("(", r"\(")):
        bench.load_bench(write(folder, [record()]))


def test_duplicate_ids_and_empty_bench(folder):
    with pytest.raises(bench.BenchError, match=r"bench.jsonl:2: duplicate id 't' \(first at line 1\)"):
        bench.load_bench(write(folder, [touch(), touch()]))
    with pytest.raises(bench.BenchError, match="no queries"):
        bench.load_bench(write(folder, [""]))
    with pytest.raises(bench.BenchError, match="duplicate id 't'"):
        bench.write_bench(folder / "out.jsonl", [touch(), touch()])


def test_mask_size_mismatch_names_the_line(folder):
    (q,) = bench.load_bench(write(folder, [touch(mask="small.png")]))
    with pytest.raises(bench.BenchError, match=r"bench.jsonl:1: field 'mask': .*small.png is 8x5, image_size is 8x6"):
        bench.load_mask(q)


def test_predictions_validation(folder):
    qs = bench.load_bench(write(folder, [touch("t1"), touch("t2")]))
    ok = write(folder, [{"id": "t1", "text": "[(1, 2, 3)]"}], "pred.jsonl")
    assert bench.load_predictions(ok, qs) == {"t1": "[(1, 2, 3)]"}
    cases = [
        ([{"id": "zz", "text": ""}], "pred.jsonl:1: prediction id 'zz' is not in the bench"),
        ([{"id": "t1", "text": ""}, {"id": "t1", "text": ""}], r"pred.jsonl:2: duplicate prediction id 't1'"),
        ([{"id": "t1"}], "pred.jsonl:1: expected an object with 'id' and 'text'"),
        ([{"id": "t1", "text": None}], "field 'text': expected a string"),
    ]
    for records, message in cases:
        with pytest.raises(bench.BenchError, match=message):
            bench.load_predictions(write(folder, records, "pred.jsonl"), qs)


def test_depth_round_trip_and_validation(folder):
    depth = (np.arange(48, dtype=np.uint16).reshape(6, 8) * 1300).astype(np.uint16)
    bench.save_depth(folder / "d.png", depth)
    (q,) = bench.load_bench(write(folder, [touch(depth_ref="d.png")]))
    np.testing.assert_array_equal(bench.load_depth(q), depth)
    with pytest.raises(ValueError, match="uint16"):
        bench.save_depth(folder / "bad.png", depth.astype(np.float32))
