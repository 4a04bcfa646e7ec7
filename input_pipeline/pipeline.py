"""The grain input pipeline: TFDS ArrayRecord → decoded records → processed examples → static-shape batches.

    RecordSource (tfds.data_source + decode_record)  →  this process's shard  →  shuffle (seed, reshuffled per epoch)
    →  repeat  →  Processor (resize, depth encoding, patchify, chat template, loss mask, M-RoPE)  →  batch + collate
    (pad to seq_len and to batch·patches-per-image)  →  worker processes (`mp_prefetch`)

Sharding happens on record indices before shuffling, so the shards of different processes are disjoint and together
cover the split (process i reads records i, i + n, i + 2n, ...; shard sizes differ by at most one). The pipeline is
a pure function of (records, seed, shard): the same seed gives the same batches whatever the number of workers, and
`iterator.get_state()` / `set_state()` (grain's checkpointable iterator, saved with `grain.checkpoint.CheckpointSave`
by the trainer) resume it exactly. Every error raised while reading or processing a record names the record.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import grain
import ml_collections

from sp_jax.input_pipeline import processor as processor_lib
from sp_jax.input_pipeline import tfds_builder
from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig, VisionConfig


class ProcessRecord(grain.transforms.Map):
    """Decoded record (tfds_builder.decode_record's dict) → processor example; errors name the record."""

    def __init__(self, processor: processor_lib.Processor):
        self.processor = processor

    def map(self, record: dict[str, Any]) -> dict[str, Any]:
        depth = record["depth_mm"] if self.processor.depth_enabled else None
        try:
            return self.processor(record["rgb"], depth, record["question"], record["answer"], record["intrinsics"])
        except ValueError as e:
            raise tfds_builder.RecordError(f"record {record['id']!r} (index {record['index']}): {e}") from e


class Collate:
    """Picklable batch_fn: `processor.collate` to static shapes (right padding, as training wants)."""

    def __init__(self, vision: VisionConfig, seq_len: int, pad_patches_to: int, pad_token_id: int):
        self.vision, self.seq_len, self.pad_patches_to, self.pad_token_id = (
            vision,
            seq_len,
            pad_patches_to,
            pad_token_id,
        )

    def __call__(self, examples: Sequence[dict[str, Any]]) -> Batch:
        return processor_lib.collate(
            examples, self.vision, self.seq_len, self.pad_patches_to, "right", pad_token_id=self.pad_token_id
        )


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
) -> grain.MapDataset:
    """Batches of this shard of `source` (random access to decoded records), as a grain MapDataset.

    `num_epochs=None` repeats forever (reshuffling every epoch), so all processes can always take a step; a finite
    count ends after that many passes, dropping the last incomplete batch. Needs a fixed `processor.config.image_size`
    so that every batch has the same number of patches.
    """
    if processor.config.image_size is None:
        raise ValueError("processor.config.image_size: the pipeline needs a fixed image size for static batch shapes")
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index {shard_index} outside [0, shard_count={shard_count})")
    if len(source) < shard_count:
        raise ValueError(f"source: {len(source)} records cannot be sharded over {shard_count} processes")
    if batch_size <= 0:
        raise ValueError(f"batch_size = {batch_size}; expected > 0")
    vision = processor.model_config.vision
    h, w = processor.config.image_size
    patches = (h // vision.patch_size) * (w // vision.patch_size)
    ds = grain.MapDataset.source(source)[shard_index::shard_count].shuffle(seed=seed).repeat(num_epochs)
    ds = ds.map(ProcessRecord(processor))
    collate = Collate(vision, seq_len, batch_size * patches, processor.pad_id)
    return ds.batch(batch_size, drop_remainder=True, batch_fn=collate)


def check_answer_budget(
    answers: Sequence[tuple[str, str]], processor: processor_lib.Processor, max_answer_tokens: int
) -> int:
    """The longest supervised answer (tokens incl. `<|im_end|>`) of `answers` [(id, text)]; raises ValueError naming
    the longest record when it exceeds `max_answer_tokens` (a sample that long would stop training mid-run)."""
    counts = processor.supervised_tokens([a for _, a in answers])
    if not counts:
        return 0
    longest = int(max(range(len(counts)), key=counts.__getitem__))
    if counts[longest] > max_answer_tokens:
        n_over = sum(c > max_answer_tokens for c in counts)
        raise ValueError(
            f"record {answers[longest][0]!r}: its answer is {counts[longest]} tokens (with <|im_end|>), over "
            f"config.data.max_answer_tokens = {max_answer_tokens} ({n_over} of {len(counts)} records are); set "
            f"config.data.max_answer_tokens >= {counts[longest]}"
        )
    return counts[longest]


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

    data_config: `path` (the TFDS dataset folder), `split`, `seq_len`, `image_size` (int or (H, W)), `num_workers`,
      `shuffle_seed` (used unless `seed` is given).
    batch_size: per process. Shards default to `grain.sharding.ShardByJaxProcess()`.
    The iterator yields `models.batch.Batch`es and has `get_state()` / `set_state(state)`. Before any batch, every
    answer of the split is checked against `max_answer_tokens` (`check_answer_budget`).
    """
    processor = processor_lib.Processor(
        model_config, processor_lib.ProcessorConfig.for_training(data_config), tokenizer
    )
    source = tfds_builder.RecordSource(data_config.path, data_config.split)
    check_answer_budget(source.answers(), processor, data_config.max_answer_tokens)
    if shard_index is None or shard_count is None:
        shard = grain.sharding.ShardByJaxProcess()
        shard_index, shard_count = shard.shard_index, shard.shard_count
    ds = make_dataset(
        source,
        processor,
        batch_size=batch_size,
        seq_len=data_config.seq_len,
        seed=data_config.shuffle_seed if seed is None else seed,
        shard_index=shard_index,
        shard_count=shard_count,
    ).to_iter_dataset()
    if data_config.num_workers > 0:
        ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=data_config.num_workers))
    return iter(ds), len(source)
