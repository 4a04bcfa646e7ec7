"""Packed batches: as many whole samples per row as fit `seq_len` tokens and `patches_per_row` patches per tower.

grain's `FirstFitPackIterDataset` does the packing: it packs several features of an element into the same row, each
against its own budget, and emits a row only when no open bin (of `num_bins`) can take the next element. Each
processor example is flattened into the features it packs (`packable`):

  token features  input_ids, targets, loss_mask [L], positions [L, 3]  (M-RoPE ids transposed: grain packs axis 0)
  patch features  rgb, depth [N, C·Tp·p·p]                             (budget `patches_per_row`; depth has the same
                                                                        N as its image, it lies on the same grid)
  per-sample meta rgb_grid, depth_grid [1, 3]                          (kept as one list per row)

`PackedCollate` turns B packed rows into a `models.batch.Batch` (docs/architecture.md, "Packed batches"):
`attention_mask` is grain's segment id of each token (1, 2, ... per sample in the row, 0 = padding), so the decoder
attends causally within a sample only; `positions` are each sample's own M-RoPE ids (computed by the processor as if
it were alone); `rgb` / `depth` are `[B, P, ...]` vision inputs, one image per sample with the sample's segment id, so
the vision tower attends within an image and never across rows. grain's own per-feature `*_positions` (0..n-1 per
segment) are not used: M-RoPE ids are not a running count.

A sample that cannot fit an empty row is an error naming the record (`pipeline.ProcessRecord` checks both budgets
before packing), never truncated.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import grain
import numpy as np

from sp_jax.models import vision_layout
from sp_jax.models.batch import Batch
from sp_jax.models.config import VisionConfig

TOKEN_FEATURES = ("input_ids", "positions", "targets", "loss_mask")
TOWERS = ("rgb", "depth")


def packable(example: dict[str, Any]) -> dict[str, Any]:
    """A processor example → the flat dict of features grain packs (module docstring)."""
    out = {k: example[k] for k in TOKEN_FEATURES}
    out["positions"] = np.ascontiguousarray(example["positions"].T)  # [L, 3]
    for key in TOWERS:
        if key in example:
            out[key] = example[key]["pixel_values"]
            out[f"{key}_grid"] = example[key]["grid_thw"]
    return out


def pack(
    ds: grain.IterDataset, *, seq_len: int, patches_per_row: int, num_bins: int, pad_token_id: int, depth: bool
) -> grain.IterDataset:
    """First-fit packing of processor examples into rows (grain `FirstFitPackIterDataset`, bins kept in order)."""
    towers = TOWERS if depth else TOWERS[:1]
    lengths = {k: seq_len for k in TOKEN_FEATURES} | {k: patches_per_row for k in towers}
    padding = {k: 0 for k in lengths} | {"input_ids": pad_token_id, "targets": pad_token_id}
    return grain.experimental.FirstFitPackIterDataset(
        ds.map(packable),
        length_struct=lengths,
        num_packing_bins=num_bins,
        shuffle_bins=False,
        meta_features=tuple(f"{k}_grid" for k in towers),
        padding_struct=padding,
    )


class PackedCollate:
    """Picklable batch_fn: B packed rows → a packed `Batch` (static shapes [B, T] and [B, P, ...])."""

    def __init__(self, vision: VisionConfig, patches_per_row: int):
        self.vision, self.patches_per_row = vision, patches_per_row

    def _tower(self, rows: Sequence[dict[str, Any]], key: str) -> dict[str, np.ndarray]:
        per_row = []
        for row in rows:
            grids = np.concatenate(list(row[f"{key}_grid"])).reshape(-1, 3)
            n = int(grids.prod(axis=1).sum())
            per_row.append(
                vision_layout.vision_inputs(
                    grids, self.vision, pad_patches_to=self.patches_per_row, pixel_values=row[key][:n]
                )
            )
            # One image per sample: the vision segment of each patch is its sample's segment in the row.
            if not np.array_equal(per_row[-1]["segment_ids"], row[f"{key}_segment_ids"]):
                raise ValueError(f"packed row: {key} image segments differ from the samples' (one image per sample)")
        return {k: np.stack([r[k] for r in per_row]) for k in per_row[0]}

    def __call__(self, rows: Sequence[dict[str, Any]]) -> Batch:
        stack = lambda key: np.stack([r[key] for r in rows])
        return Batch(
            input_ids=stack("input_ids"),
            attention_mask=stack("input_ids_segment_ids"),
            positions=np.ascontiguousarray(stack("positions").transpose(2, 0, 1)),  # [3, B, T]
            rgb=self._tower(rows, "rgb"),
            depth=self._tower(rows, "depth") if "depth" in rows[0] else None,
            loss_mask=stack("loss_mask"),
            targets=stack("targets"),
        )
