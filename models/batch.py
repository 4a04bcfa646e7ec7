"""The batch contract between the host and the jitted model: one typed pytree, `Batch`.

`input_pipeline.processor.collate` produces it, the model, the train step and generation read it, and
`sp_jax.sharding.batch_shardings` shards it; every field declares its batch axis here (`batch_axis` metadata), so the
producer, the consumers and the sharding rules agree by construction. A field that is None is absent: it carries no
leaves through `jit`, and its sharding is None too.

A gradient-accumulation stack (`grad_accum` micro-batches on a new leading axis `A`) is the same `Batch` with every
leaf `[A, ...]` (`stack`); its batch axes are one further right.

The vision inputs come in two layouts: one patch list for the whole batch (`[N, ...]`, inference), replicated, or
one row of patches per sequence (`[B, P, ...]`, training batches, packed or not), split along B like the tokens, so
that each device and each process holds only its rows' images.

To add a field (e.g. packed-sequence metadata): give it a shape note, a default of None, and `batch_axis` metadata
(the axis of the sequences, or None for per-batch arrays that are replicated).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import flax.struct
import jax
import numpy as np

Array = Any  # numpy on the host, jax.Array on device
VisionInputs = Mapping[str, Array]  # `models.vision_layout.vision_inputs`: all images of the batch as one patch list


def _field(batch_axis: int | None, **kwargs: Any) -> Any:
    return flax.struct.field(metadata={"batch_axis": batch_axis}, **kwargs)


@flax.struct.dataclass
class Batch:
    """Static-shape model inputs of B sequences of T tokens (shapes of one micro-batch; `[A, ...]` when stacked).

    input_ids       [B, T] int32    token ids, vision / depth pads expanded
    attention_mask  [B, T] int32    segment ids: 1 = real token (packed rows: 1, 2, ... per sample), 0 = padding
    positions       [3, B, T] int32 M-RoPE (T, H, W) positions, 0 at padding
    rgb             dict            vision inputs of all RGB images of the batch (`[N, ...]`, or per row `[B, P, ...]`)
    depth           dict | None     the same for the encoded depth images (SpatialPoint only)
    loss_mask       [B, T] float32  1 where the *next* token is supervised (the answer and its `<|im_end|>`); training
    targets         [B, T] int32    next-token ids (input_ids shifted left); training
    rope_deltas     [B, 1] int32    M-RoPE position offset of the tokens after the prompt; generation
    """

    input_ids: Array = _field(0)
    attention_mask: Array = _field(0)
    positions: Array = _field(1)
    rgb: VisionInputs | None = _field(0, default=None)  # per-row layout only; a flat patch list is replicated
    depth: VisionInputs | None = _field(0, default=None)
    loss_mask: Array | None = _field(0, default=None)
    targets: Array | None = _field(0, default=None)
    rope_deltas: Array | None = _field(0, default=None)

    @property
    def shape(self) -> tuple[int, int]:
        """(B, T) of one micro-batch (the last two axes of `input_ids`)."""
        return tuple(np.shape(self.input_ids)[-2:])

    def without_training_fields(self) -> Batch:
        """The model's forward inputs only (no loss_mask / targets): what inference passes to the model."""
        return self.replace(loss_mask=None, targets=None)


VISION_FIELDS = ("rgb", "depth")


def batch_axes() -> dict[str, int | None]:
    """`{field: batch axis}` of a micro-batch (None: the field has no sequence axis and is replicated)."""
    return {f.name: f.metadata["batch_axis"] for f in dataclasses.fields(Batch)}


def vision_per_row(images: VisionInputs, stacked: bool = False) -> bool:
    """Whether vision inputs have the per-row layout `[B, P, ...]` (`[A, B, P, ...]` when `stacked`) rather than one
    patch list `[N, ...]`."""
    if "segment_ids" in images:  # [B, P] / [N]
        return np.ndim(images["segment_ids"]) == 2 + int(stacked)
    return np.ndim(images["pixel_values"]) == 3 + int(stacked)  # [B, P, C] / [N, C]


def stack(micro_batches: Sequence[Batch]) -> Batch:
    """`[A, ...]`: host micro-batches stacked on a new leading axis (they must have the same fields and shapes)."""
    return jax.tree.map(lambda *xs: np.stack(xs), *micro_batches)
