"""The grain input pipeline: TFDS ArrayRecord → decoded records → processed examples → static-shape batches.

    RecordSource (tfds.data_source + decode_record)  →  shuffle (seed, reshuffled per epoch)  →  repeat  →  Processor
    (resize, depth encoding, patchify, chat template, loss mask, M-RoPE)  →  batch + collate (pad to seq_len, each
    sample's images in its own row of patches)  →  this process's rows  →  worker processes (`mp_prefetch`)

With `data.packing` (`make_packed_dataset`) images keep their native size (smart-resize) and the processed examples
are first-fit packed into rows of `seq_len` tokens and `patches_per_row` patches (`input_pipeline.packing`) before
batching; the workers then run the Processor only, and packing and batching follow in the main process.

Global batches first, then each process's rows: the shuffled record stream is cut into global batches of
`batch_size x shard_count` samples, and process i of n takes rows i·b .. (i+1)·b - 1 of each (its devices hold that
block of the batch axis, `jax.make_array_from_process_local_data`). So the global batches do not depend on the number
of processes: 2 processes of 4 rows see exactly the batches of 1 process of 8. Unpacked, a process reads and
processes only its own rows' records (random access); packed, which rows a sample lands in depends on every sample
before it, so each process packs the whole global stream and keeps its rows (the input work is not divided). The
pipeline is a pure function of (records, seed, shard): the same seed gives the same batches whatever the number of
workers, and `iterator.get_state()` / `set_state()` (grain's checkpointable iterator, saved with
`grain.checkpoint.CheckpointSave` by the trainer) resume it exactly. Every error raised while reading or processing a
record names the record.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import grain
import jax
import ml_collections
import numpy as np

from sp_jax.errors import UserError
from sp_jax.input_pipeline import packing, tfds_builder
from sp_jax.input_pipeline import processor as processor_lib
from sp_jax.models.batch import Batch, batch_axes
from sp_jax.models.config import ModelConfig, VisionConfig


class ProcessRecord(grain.transforms.Map):
    """Decoded record (tfds_builder.decode_record's dict) → processor example; errors name the record.

    `max_patches`: the patch budget one image may fill (a packed row's); a larger image is an error, never cropped.
    """

    def __init__(self, processor: processor_lib.Processor, max_patches: int | None = None):
        self.processor, self.max_patches = processor, max_patches

    def map(self, record: dict[str, Any]) -> dict[str, Any]:
        depth = record["depth_mm"] if self.processor.depth_enabled else None
        try:
            example = self.processor(record["rgb"], depth, record["question"], record["answer"], record["intrinsics"])
            patches = len(example["rgb"]["pixel_values"])
            if self.max_patches is not None and patches > self.max_patches:
                grid = example["rgb"]["grid_thw"][0].tolist()
                raise ValueError(
                    f"rgb: the image is {patches} patches (grid {grid}), over the row's patch budget "
                    f"data.patches_per_row = {self.max_patches}"
                )
            return example
        except ValueError as e:
            raise tfds_builder.RecordError(f"record {record['id']!r} (index {record['index']}): {e}") from e


class Collate:
    """Picklable batch_fn: `processor.collate` to static shapes (right padding, as training wants), each sample's
    images in a row of `patches_per_row` patches."""

    def __init__(self, vision: VisionConfig, seq_len: int, patches_per_row: int, pad_token_id: int):
        self.vision, self.seq_len, self.patches_per_row, self.pad_token_id = (
            vision,
            seq_len,
            patches_per_row,
            pad_token_id,
        )

    def __call__(self, examples: Sequence[dict[str, Any]]) -> Batch:
        return processor_lib.collate(
            examples,
            self.vision,
            self.seq_len,
            padding_side="right",
            pad_token_id=self.pad_token_id,
            patches_per_row=self.patches_per_row,
        )


class ProcessRows(grain.transforms.Map):
    """A global batch → rows `index·b .. (index+1)·b - 1` (b = its rows / `count`) of every field."""

    def __init__(self, index: int, count: int):
        self.index, self.count = index, count

    def map(self, batch: Batch) -> Batch:
        return process_rows(batch, self.index, self.count)


def process_rows(batch: Batch, index: int, count: int) -> Batch:
    """Process `index` of `count`'s block of the rows of `batch` (every field along its `batch_axis`; the vision
    inputs must be per row, `[B, P, ...]`)."""
    b = batch.shape[0] // count
    rows = slice(index * b, (index + 1) * b)
    take = lambda x, axis: x[(slice(None),) * axis + (rows,)]
    out = {}
    for name, axis in batch_axes().items():
        value = getattr(batch, name)
        out[name] = None if value is None else jax.tree.map(lambda x, axis=axis: take(x, axis), value)
    return Batch(**out)


def _check_shard(shard_index: int, shard_count: int, batch_size: int) -> None:
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index {shard_index} outside [0, shard_count={shard_count})")
    if batch_size <= 0:
        raise ValueError(f"batch_size = {batch_size}; expected > 0")


class ProcessedOnce(Sequence[dict[str, Any]]):
    """`source` with `process` applied, each record processed on its first read and then kept in memory.

    Processing is a pure function of the record, so a cached example equals a fresh one; every later epoch reads it
    back instead of decoding its images and tokenising its texts again. Each worker process holds its own cache."""

    def __init__(self, source: Sequence[dict[str, Any]], process: ProcessRecord):
        self.source, self.process = source, process
        self.examples: dict[int, dict[str, Any]] = {}

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> dict[str, Any]:
        example = self.examples.get(index)
        if example is None:
            example = self.examples[index] = self.process.map(self.source[index])
        return example


def _examples(
    source: Sequence[dict[str, Any]], process: ProcessRecord, seed: int, num_epochs: int | None, cache: bool
) -> grain.MapDataset:
    """The global stream of processed examples: `source` shuffled (reshuffled every epoch), repeated and processed,
    the same in every process. `cache`: each record is processed once (`ProcessedOnce`), the same stream."""
    if cache:
        return grain.MapDataset.source(ProcessedOnce(source, process)).shuffle(seed=seed).repeat(num_epochs)
    return grain.MapDataset.source(source).shuffle(seed=seed).repeat(num_epochs).map(process)


def read_options(prefetch: int, items_per_batch: int = 1) -> grain.ReadOptions:
    """Background read-ahead of `prefetch` batches (`items_per_batch` dataset items each) on `prefetch` threads.

    Bounded on purpose: grain's default (16 threads, 500 items) held 500 demo batches, 12 GB, and its threads took the
    cores from the compile and the first steps. 0 reads each item when the step asks for it."""
    return grain.ReadOptions(num_threads=max(prefetch, 1), prefetch_buffer_size=prefetch * items_per_batch)


def make_dataset(
    source: Sequence[dict[str, Any]],
    processor: processor_lib.Processor,
    *,
    batch_size: int,
    seq_len: int,
    seed: int,
    shard_index: int = 0,
    shard_count: int = 1,
    num_epochs: int | None = None,
    cache: bool = False,
) -> grain.MapDataset:
    """This process's `batch_size` rows of each global batch of `batch_size x shard_count` samples of `source`
    (random access to decoded records: only this process's records are read), as a grain MapDataset.

    `num_epochs=None` repeats forever (reshuffling every epoch), so all processes can always take a step; a finite
    count ends after that many passes, dropping the last incomplete global batch. `cache`: keep every processed
    example in memory after its first use (`ProcessedOnce`; the same batches). Needs a fixed
    `processor.config.image_size` so that every batch has the same number of patches.
    """
    if processor.config.image_size is None:
        raise ValueError(
            "processor.config.image_size: unpacked batches need a fixed image size for static shapes "
            "(native resolution needs data.packing)"
        )
    _check_shard(shard_index, shard_count, batch_size)
    vision = processor.model_config.vision
    h, w = processor.config.image_size
    patches = (h // vision.patch_size) * (w // vision.patch_size)
    ds = _examples(source, ProcessRecord(processor), seed, num_epochs, cache)
    # Consecutive blocks of `batch_size` samples; process i takes blocks i, i + n, ...: rows i·b.. of each global batch.
    ds = ds.batch(batch_size, drop_remainder=True, batch_fn=Collate(vision, seq_len, patches, processor.pad_id))
    return ds[: len(ds) // shard_count * shard_count][shard_index::shard_count]


def make_packed_dataset(
    source: Sequence[dict[str, Any]],
    processor: processor_lib.Processor,
    *,
    batch_size: int,
    seq_len: int,
    patches_per_row: int,
    seed: int,
    num_bins: int | None = None,
    shard_index: int = 0,
    shard_count: int = 1,
    num_epochs: int | None = None,
    num_workers: int = 0,
    prefetch: int = 2,
    cache: bool = False,
) -> grain.IterDataset:
    """This process's `batch_size` rows of each global batch of packed rows (`input_pipeline.packing`):
    `batch_size x shard_count` rows of `seq_len` tokens and `patches_per_row` patches per tower, each row holding as
    many whole samples as fit (first fit over `num_bins` open rows, default 4·batch_size·shard_count). Images may have
    any size (smart-resize), so records are processed in their own shapes; every process packs the whole global
    stream (module docstring).

    `num_workers` > 0 processes records in grain worker processes (`mp_prefetch`, which hands them back in order);
    packing and collation stay in this process, so the rows are those of `num_workers = 0` (packing in each worker
    would first-fit each worker's share of the records into different rows). `prefetch`: batches' worth of records
    (`batch_size x shard_count` each) processed ahead (`read_options`). `cache`: as in `make_dataset` (per worker).
    """
    vision = processor.model_config.vision
    if patches_per_row <= 0 or patches_per_row % vision.merge_unit:
        raise ValueError(f"patches_per_row = {patches_per_row}: must be a positive multiple of {vision.merge_unit}")
    _check_shard(shard_index, shard_count, batch_size)
    rows = batch_size * shard_count
    ds = _examples(source, ProcessRecord(processor, max_patches=patches_per_row), seed, num_epochs, cache)
    ds = ds.to_iter_dataset(read_options(prefetch, rows))
    if num_workers > 0:
        ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    ds = packing.pack(
        ds,
        seq_len=seq_len,
        patches_per_row=patches_per_row,
        num_bins=num_bins or 4 * rows,
        pad_token_id=processor.pad_id,
        depth=processor.depth_enabled,
    )
    ds = ds.batch(rows, drop_remainder=True, batch_fn=packing.PackedCollate(vision, patches_per_row))
    return ds.map(ProcessRows(shard_index, shard_count)) if shard_count > 1 else ds


def check_answer_budget(
    answers: Sequence[tuple[str, str]], processor: processor_lib.Processor, max_answer_tokens: int
) -> int:
    """The longest supervised answer (tokens incl. `<|im_end|>`) of `answers` [(id, text)]; raises UserError naming
    the longest record when it exceeds `max_answer_tokens` (a sample that long would stop training mid-run)."""
    counts = processor.supervised_tokens([a for _, a in answers])
    if not counts:
        return 0
    longest = int(max(range(len(counts)), key=counts.__getitem__))
    if counts[longest] > max_answer_tokens:
        n_over = sum(c > max_answer_tokens for c in counts)
        raise UserError(
            f"record {answers[longest][0]!r}: its answer is {counts[longest]} tokens (with <|im_end|>), over "
            f"config.data.max_answer_tokens = {max_answer_tokens} ({n_over} of {len(counts)} records are); set "
            f"config.data.max_answer_tokens >= {counts[longest]}"
        )
    return counts[longest]


def data_vocabulary(
    data_config: ml_collections.ConfigDict, model_config: ModelConfig, tokenizer: Any = None
) -> np.ndarray:
    """Every token id the examples of `data_config`'s split contain (`Processor.text_token_ids`), sorted [N]: the
    vocabulary rows `train.vocab_rows` trains. Reads the texts only (no image is decoded)."""
    processor = processor_lib.Processor(
        model_config, processor_lib.ProcessorConfig.for_training(data_config), tokenizer
    )
    texts = tfds_builder.RecordSource(data_config.path, data_config.split).texts()
    return processor.text_token_ids([q for _, q, _ in texts], [a for _, _, a in texts])


def make_iterator(
    data_config: ml_collections.ConfigDict,
    model_config: ModelConfig,
    *,
    batch_size: int,
    seed: int | None = None,
    shard_index: int | None = None,
    shard_count: int | None = None,
    tokenizer: Any = None,
) -> tuple[grain.DatasetIterator, int]:
    """The training iterator for `config.data` and the number of records in the split (all shards).

    data_config: `path` (the TFDS dataset folder), `split`, `seq_len`, `image_size` (int or (H, W); 0 = native
      resolution, `min_pixels` / `max_pixels`), `num_workers`, `prefetch` (batches read ahead, `read_options`),
      `shuffle_seed` (used unless `seed` is given), `cache_examples` (each processed example kept in memory);
      `packing` (bool) with `patches_per_row` and `packing_bins` (0 = 4 x the global micro-batch) for packed batches.
    batch_size: per process (rows, when packing): each global batch is `batch_size x shard_count` rows, the same
      whatever the number of processes. Shards default to `grain.sharding.ShardByJaxProcess()`.
    The iterator yields `models.batch.Batch`es and has `get_state()` / `set_state(state)`. Before any batch, every
    answer of the split is checked against `max_answer_tokens` (`check_answer_budget`).
    """
    processor = processor_lib.Processor(
        model_config, processor_lib.ProcessorConfig.for_training(data_config), tokenizer
    )
    source = tfds_builder.RecordSource(data_config.path, data_config.split)
    check_answer_budget([(i, a) for i, _, a in source.texts()], processor, data_config.max_answer_tokens)
    if shard_index is None or shard_count is None:
        shard = grain.sharding.ShardByJaxProcess()
        shard_index, shard_count = shard.shard_index, shard.shard_count
    kwargs = dict(
        batch_size=batch_size,
        seq_len=data_config.seq_len,
        seed=data_config.shuffle_seed if seed is None else seed,
        shard_index=shard_index,
        shard_count=shard_count,
        cache=data_config.get("cache_examples", False),
    )
    if data_config.get("packing", False):
        ds = make_packed_dataset(
            source,
            processor,
            patches_per_row=data_config.patches_per_row,
            num_bins=data_config.get("packing_bins", 0),
            num_workers=data_config.num_workers,
            prefetch=data_config.prefetch,
            **kwargs,
        )
    else:
        ds = make_dataset(source, processor, **kwargs).to_iter_dataset(read_options(data_config.prefetch))
        if data_config.num_workers > 0:
            ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=data_config.num_workers))
    return iter(ds), len(source)
