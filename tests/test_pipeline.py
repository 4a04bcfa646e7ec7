"""grain pipeline on a tiny TFDS data set: static shapes, determinism, exact resume, disjoint shards, named errors."""

import re
import time

import jax
import ml_collections
import numpy as np
import pytest

from sp_jax import tokenizer as tk
from sp_jax.input_pipeline import pipeline, tfds_builder
from sp_jax.input_pipeline import processor as proc
from sp_jax.models.config import ModelConfig

CONFIG = ModelConfig().replace(depth={"input": "spatialbot"})
N_RECORDS, SEQ_LEN, BATCH = 10, 48, 2


def _sample(i: int) -> dict:
    rng = np.random.default_rng(i)
    h, w = 24 + 4 * (i % 3), 32  # varied input sizes, all resized to the fixed 32x32
    return {
        "id": f"s{i}",
        "rgb": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        "depth_mm": rng.integers(0, 5000, (h, w), dtype=np.uint16),
        "intrinsics": [30.0, 30.0, 16.0, 12.0],
        "kind": "touchable",
        "subtype": "object pointing",
        "question": f"question {i}",
        "answer": f"[({i}, 2, 3)]",
        "points": [[i, 2, 3]],
        "meta": {},
    }


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("data")
    return tfds_builder.write_dataset(path, {"train": tfds_builder.samples_source([_sample(i) for i in range(10)])})


@pytest.fixture(scope="module")
def processor():
    return proc.Processor(CONFIG, proc.ProcessorConfig(image_size=(32, 32), max_length=SEQ_LEN), tk.load_tokenizer())


def _data_config(path, workers=0, prefetch=2, cache=False):
    return ml_collections.ConfigDict(
        dict(
            path=str(path),
            split="train",
            seq_len=SEQ_LEN,
            max_answer_tokens=SEQ_LEN,
            image_size=32,
            shuffle_seed=7,
            num_workers=workers,
            prefetch=prefetch,
            cache_examples=cache,
        )
    )


def _question_ids(batch, tokenizer) -> list[int]:
    return [int(re.search(r"question (\d+)", tokenizer.decode(row)).group(1)) for row in batch.input_ids]


def _assert_batches_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(path))


def test_batches_have_static_shapes_and_match_the_processor(dataset_dir, processor):
    it, n = pipeline.make_iterator(_data_config(dataset_dir), CONFIG, batch_size=BATCH, tokenizer=processor.tokenizer)
    assert n == N_RECORDS
    batch = next(it)
    assert batch.input_ids.shape == (BATCH, SEQ_LEN) and batch.positions.shape == (3, BATCH, SEQ_LEN)
    assert batch.rgb["pixel_values"].shape == batch.depth["pixel_values"].shape == (BATCH, 4, 1536)  # a row each
    # The same records through the processor + collate directly give the same batch.
    source = tfds_builder.RecordSource(dataset_dir, "train")
    by_question = {int(source[i]["question"].split()[1]): source[i] for i in range(len(source))}
    records = [by_question[q] for q in _question_ids(batch, processor.tokenizer)]
    examples = [processor(r["rgb"], r["depth_mm"], r["question"], r["answer"], r["intrinsics"]) for r in records]
    _assert_batches_equal(batch, proc.collate(examples, CONFIG.vision, SEQ_LEN, patches_per_row=4))


@pytest.mark.parametrize("prefetch", [0, 2])
def test_read_ahead_is_bounded_by_data_prefetch(dataset_dir, processor, monkeypatch, prefetch):
    """Background threads process at most `data.prefetch` batches beyond the one taken. grain's default read-ahead
    (500 items on 16 threads) held 500 demo batches, 12 GB; here it would process the repeated 10 records many times
    over while the test waits."""
    processed = []
    process = pipeline.ProcessRecord.map
    monkeypatch.setattr(pipeline.ProcessRecord, "map", lambda self, r: processed.append(1) or process(self, r))
    config = _data_config(dataset_dir, prefetch=prefetch)
    it, _ = pipeline.make_iterator(config, CONFIG, batch_size=BATCH, tokenizer=processor.tokenizer)
    next(it)
    time.sleep(1.0)  # room for the threads to run ahead (a slow machine only makes the count smaller)
    assert len(processed) <= (1 + prefetch) * BATCH, len(processed)


def test_cached_examples_are_processed_once_and_give_the_same_batches(dataset_dir, processor, monkeypatch):
    """`data.cache_examples`: three epochs process each record once, and the batches (reshuffled every epoch) and a
    restored iterator's are those of the uncached pipeline."""
    processed = []
    process = pipeline.ProcessRecord.map
    monkeypatch.setattr(pipeline.ProcessRecord, "map", lambda self, r: processed.append(r["id"]) or process(self, r))
    epochs = 3 * N_RECORDS // BATCH
    kwargs = dict(batch_size=BATCH, tokenizer=processor.tokenizer)
    cached, _ = pipeline.make_iterator(_data_config(dataset_dir, prefetch=0, cache=True), CONFIG, **kwargs)
    got = [next(cached) for _ in range(epochs)]
    assert sorted(processed) == sorted(f"s{i}" for i in range(N_RECORDS))
    fresh, _ = pipeline.make_iterator(_data_config(dataset_dir, prefetch=0), CONFIG, **kwargs)
    for a, b in zip(got, [next(fresh) for _ in range(epochs)], strict=True):
        _assert_batches_equal(a, b)
    state = cached.get_state()
    restored, _ = pipeline.make_iterator(_data_config(dataset_dir, cache=True), CONFIG, **kwargs)
    restored.set_state(state)
    for _ in range(3):
        _assert_batches_equal(next(cached), next(restored))


def test_restore_reproduces_the_next_batches_and_seed_fixes_the_order(dataset_dir, processor):
    it, _ = pipeline.make_iterator(_data_config(dataset_dir), CONFIG, batch_size=BATCH, tokenizer=processor.tokenizer)
    first = [next(it) for _ in range(2)]
    state = it.get_state()
    after = [next(it) for _ in range(6)]  # crosses into the second (reshuffled) epoch
    fresh, _ = pipeline.make_iterator(
        _data_config(dataset_dir), CONFIG, batch_size=BATCH, tokenizer=processor.tokenizer
    )
    fresh.set_state(state)
    for a, b in zip(after, [next(fresh) for _ in range(6)], strict=True):
        _assert_batches_equal(a, b)
    again, _ = pipeline.make_iterator(
        _data_config(dataset_dir), CONFIG, batch_size=BATCH, tokenizer=processor.tokenizer
    )
    _assert_batches_equal(first[0], next(again))
    epoch1 = [q for b in first + after[:3] for q in _question_ids(b, processor.tokenizer)]
    epoch2 = [q for b in after[3:] for q in _question_ids(b, processor.tokenizer)][:4]
    assert sorted(epoch1) == list(range(N_RECORDS)) and epoch2 != epoch1[:4]


def test_two_processes_get_disjoint_covering_shards(dataset_dir, processor):
    source = tfds_builder.RecordSource(dataset_dir, "train")
    seen = []
    for index in range(2):
        ds = pipeline.make_dataset(
            source, processor, batch_size=1, seq_len=SEQ_LEN, seed=7, shard_index=index, shard_count=2, num_epochs=1
        )
        seen.append({q for b in ds for q in _question_ids(b, processor.tokenizer)})
    assert len(seen[0]) == len(seen[1]) == N_RECORDS // 2
    assert not seen[0] & seen[1] and seen[0] | seen[1] == set(range(N_RECORDS))


def test_worker_process_gives_the_same_batches_and_resumes(dataset_dir, processor):
    # One worker keeps the test cheap (each worker re-imports jax/TFDS); grain interleaves more workers the same way.
    serial, _ = pipeline.make_iterator(
        _data_config(dataset_dir), CONFIG, batch_size=BATCH, tokenizer=processor.tokenizer
    )
    parallel, _ = pipeline.make_iterator(
        _data_config(dataset_dir, workers=1), CONFIG, batch_size=BATCH, tokenizer=processor.tokenizer
    )
    for _ in range(3):
        _assert_batches_equal(next(serial), next(parallel))
    # A checkpoint of the worker iterator resumes in a fresh one (new worker process) at the next batch, across the
    # epoch boundary (the sixth batch starts the reshuffled second epoch).
    state = parallel.get_state()
    parallel.close()
    resumed, _ = pipeline.make_iterator(
        _data_config(dataset_dir, workers=1), CONFIG, batch_size=BATCH, tokenizer=processor.tokenizer
    )
    resumed.set_state(state)
    for _ in range(3):
        _assert_batches_equal(next(serial), next(resumed))
    resumed.close()


def test_corrupt_and_bad_records_are_named(tmp_path, processor, monkeypatch):
    encode = tfds_builder.encode_sample

    def corrupting(sample, index):
        record = encode(sample, index)
        if sample["id"] == "s1":
            record["depth_mm"] = record["depth_mm"][:50]  # truncated PNG
        return record

    monkeypatch.setattr(tfds_builder, "encode_sample", corrupting)
    path = tfds_builder.write_dataset(tmp_path, {"train": tfds_builder.samples_source([_sample(i) for i in range(2)])})
    ds = pipeline.make_dataset(
        tfds_builder.RecordSource(path, "train"), processor, batch_size=2, seq_len=SEQ_LEN, seed=0
    )
    with pytest.raises(
        tfds_builder.RecordError, match=r"record 's1' .* in .*spatialpoint-train\.array_record.*depth_mm"
    ):
        next(iter(ds))
    long = [dict(_sample(0), index=0, question="word " * 40)]  # a decoded record whose prompt overflows seq_len
    long[0]["intrinsics"] = np.float32(long[0]["intrinsics"])
    ds = pipeline.make_dataset(long, processor, batch_size=1, seq_len=SEQ_LEN, seed=0)
    with pytest.raises(tfds_builder.RecordError, match=r"record 's0' \(index 0\): instruction.*max_length = 48"):
        next(iter(ds))
