"""TFDS builder: round trip of samples, the index field, errors naming the record and file, the Beam path."""

import json

import numpy as np
import pytest

from sp_jax.input_pipeline import tfds_builder as tb


def _sample(i: int, h: int = 12, w: int = 16) -> dict:
    rng = np.random.default_rng(i)
    return {
        "id": f"s{i}",
        "rgb": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        "depth_mm": rng.integers(0, 65536, (h, w), dtype=np.uint16),  # full 16-bit range must survive
        "intrinsics": [20.0, 21.0, 8.0, 6.0],
        "kind": "air" if i % 2 else "touchable",
        "subtype": "direction",
        "question": f"question {i}",
        "answer": f"[({i}, 2, 3)]",
        "points": [[i, 2, 3]],
        "meta": {"anchors": [0], "i": i},
    }


def _by_index(source: tb.RecordSource) -> list[dict]:
    return sorted((source[i] for i in range(len(source))), key=lambda r: r["index"])


def test_round_trip_keeps_every_field(tmp_path):
    samples = [_sample(i) for i in range(4)]
    path = tb.write_dataset(tmp_path, {"train": tb.samples_source(samples), "bench": tb.samples_source([_sample(7)])})
    train = tb.RecordSource(path, "train")
    assert len(train) == 4 and len(tb.RecordSource(path, "bench")) == 1
    for index, (rec, ref) in enumerate(zip(_by_index(train), samples, strict=True)):
        assert rec["index"] == index and rec["id"] == ref["id"]
        np.testing.assert_array_equal(rec["rgb"], ref["rgb"])
        assert rec["depth_mm"].dtype == np.uint16
        np.testing.assert_array_equal(rec["depth_mm"], ref["depth_mm"])
        np.testing.assert_array_equal(rec["intrinsics"], np.float32(ref["intrinsics"]))
        np.testing.assert_array_equal(rec["points"], np.int32(ref["points"]))
        assert rec["points"].dtype == np.int32
        assert (rec["kind"], rec["question"], rec["answer"]) == (ref["kind"], ref["question"], ref["answer"])
        assert json.loads(rec["meta"]) == ref["meta"]


def test_encode_rejects_bad_samples_by_name():
    bad = _sample(0) | {"depth_mm": np.zeros((3, 3), np.uint16)}
    with pytest.raises(tb.RecordError, match=r"'s0'.*'depth_mm'"):
        tb.encode_sample(bad, 0)
    with pytest.raises(tb.RecordError, match=r"'intrinsics'"):
        tb.encode_sample(_sample(1) | {"intrinsics": [0.0, 1.0, 2.0, 3.0]}, 0)
    with pytest.raises(tb.RecordError, match=r"'kind'"):
        tb.encode_sample(_sample(1) | {"kind": "floating"}, 0)


def test_corrupt_record_names_id_and_file(tmp_path, monkeypatch):
    encode = tb.encode_sample

    def truncating(sample, index):
        record = encode(sample, index)
        if sample["id"] == "s2":
            record["rgb"] = record["rgb"][:40]  # a PNG cut short: header intact, data gone
        return record

    monkeypatch.setattr(tb, "encode_sample", truncating)
    source = tb.RecordSource(
        tb.write_dataset(tmp_path, {"train": tb.samples_source([_sample(i) for i in range(3)])}), "train"
    )
    position = next(i for i in range(3) if source._source[i]["id"] == b"s2")
    with pytest.raises(tb.RecordError, match=r"record 's2' \(index 2\) in .*spatialpoint-train\.array_record.*'rgb'"):
        source[position]


def test_beam_direct_runner_gives_the_same_records(tmp_path):
    beam = pytest.importorskip("apache_beam")
    sources = {"train": tb.samples_source([_sample(i) for i in range(3)])}
    local = _by_index(tb.RecordSource(tb.write_dataset(tmp_path / "local", sources), "train"))
    beamed = _by_index(
        tb.RecordSource(tb.write_dataset(tmp_path / "beam", sources, beam_runner=beam.runners.DirectRunner()), "train")
    )
    assert [r["id"] for r in beamed] == [r["id"] for r in local] and [r["index"] for r in beamed] == [0, 1, 2]
    for a, b in zip(local, beamed, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
