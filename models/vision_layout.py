"""Host-side (numpy) patch metadata for the vision tower: everything it needs besides the pixels.

All images (and video frames) of a batch are packed into one sequence of N patches, in image order, each image in
HF's merge-block-major order `(t, block_row, block_col, in_row, in_col)` (docs/qwen3vl.md). `vision_inputs` returns
the dict the jitted `VisionTower` reads — `batch["rgb"]` / `batch["depth"]` of docs/architecture.md:

| key                | shape           | meaning                                                                     |
|--------------------|-----------------|-----------------------------------------------------------------------------|
| `pixel_values`     | `[N, C*Tp*p*p]` | patch rows (only when `pixel_values` is passed); padding rows are zero      |
| `positions`        | `[N, 2]` int32  | (row, col) of the patch in its image's patch grid, for the 2D rope   |
| `pos_embed_index`  | `[N, 4]` int32  | position-table rows of the bilinear taps (a0,b0), (a0,b1), (a1,b0), (a1,b1) |
| `pos_embed_weight` | `[N, 4]` f32    | their align-corners bilinear weights, HF 5.x closed form             |
| `segment_ids`      | `[N]` int32     | 1, 2, ... one per frame (attention is block-diagonal over them); 0 = pad    |

With `pad_patches_to` the arrays are padded at the end to that static length (a multiple of m*m); padding patches
have segment 0, position (0, 0) and zero position-embedding weights. Merged token j of the tower covers patches
4j..4j+3, so `segment_ids[::m*m]` tells which merged tokens are real. `merged_token_counts` gives the number of
merged (LLM) tokens per image, i.e. its number of `<|image_pad|>` tokens.
"""

from __future__ import annotations

import math

import numpy as np

from sp_jax.models.config import VisionConfig


def _validate_grid(grid_thw: np.ndarray, config: VisionConfig) -> np.ndarray:
    grid = np.asarray(grid_thw)
    if grid.ndim != 2 or grid.shape[1] != 3 or not np.issubdtype(grid.dtype, np.integer):
        raise ValueError(f"grid_thw: expected an integer array [num_images, 3], got {grid.dtype} {grid.shape}")
    m = config.spatial_merge_size
    for i, (t, h, w) in enumerate(grid.tolist()):
        if t < 1:
            raise ValueError(f"grid_thw[{i}] = {(t, h, w)}: t must be >= 1")
        if h < m or w < m:
            raise ValueError(
                f"grid_thw[{i}] = {(t, h, w)}: image smaller than one {m}x{m} merge block "
                f"({m * config.patch_size}x{m * config.patch_size} pixels)"
            )
        if h % m or w % m:
            raise ValueError(f"grid_thw[{i}] = {(t, h, w)}: h and w must be multiples of spatial_merge_size {m}")
    return grid.astype(np.int64)


def merged_token_counts(grid_thw: np.ndarray, config: VisionConfig) -> np.ndarray:
    """`[n, 3]` grids → `[n]` int32: merged tokens (= `<|image_pad|>` tokens) per image, t*h*w / m^2."""
    grid = _validate_grid(grid_thw, config)
    return (grid.prod(axis=1) // config.merge_unit).astype(np.int32)


def check_pixel_values(pixel_values: np.ndarray, grid_thw: np.ndarray, config: VisionConfig) -> None:
    """Raise ValueError unless `pixel_values` is `[sum(t*h*w), C*Tp*p*p]` for these grids."""
    grid = _validate_grid(grid_thw, config)
    shape = np.shape(pixel_values)
    n = int(grid.prod(axis=1).sum())
    if len(shape) != 2 or shape[1] != config.patch_dim:
        raise ValueError(
            f"pixel_values: shape {shape}, expected [N, {config.patch_dim}] "
            f"(C*Tp*p*p = {config.in_channels}*{config.temporal_patch_size}*{config.patch_size}^2)"
        )
    if shape[0] != n:
        raise ValueError(f"pixel_values: {shape[0]} patch rows but grid_thw {grid.tolist()} needs sum(t*h*w) = {n}")


def _block_major_rows_cols(h: int, w: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of the h*w patches of one frame, in merge-block-major order."""
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    order = (h // m, m, w // m, m)
    return rows.reshape(order).transpose(0, 2, 1, 3).ravel(), cols.reshape(order).transpose(0, 2, 1, 3).ravel()


def _axis_taps(index: np.ndarray, n: int, side: int) -> tuple[np.ndarray, np.ndarray]:
    """Align-corners linear taps `[P, 2]` and weights `[P, 2]` float32 (HF `_interpolation_axis_taps_weights`)."""
    src = index.astype(np.float32) * np.float32(side - 1) / np.float32(max(n - 1, 1))
    floor = np.floor(src)
    offsets = np.arange(2)
    taps = np.clip(floor.astype(np.int64)[:, None] + offsets, 0, side - 1)
    distance = np.abs(src[:, None] - floor[:, None] - offsets.astype(np.float32))
    return taps, np.maximum(np.float32(1) - distance, np.float32(0))


def vision_inputs(
    grid_thw: np.ndarray,
    config: VisionConfig,
    pad_patches_to: int | None = None,
    pixel_values: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The tower's input dict (module docstring) for `grid_thw` `[n, 3]` (t, h, w in patches), in image order.

    Args:
      grid_thw: `[n, 3]` integer grids, as HF's image processor returns them (`image_grid_thw`).
      config: the tower's `VisionConfig`.
      pad_patches_to: pad every array to this many patches (static shapes for jit); a multiple of m*m, >= N.
      pixel_values: `[N, C*Tp*p*p]`; checked against the grids, padded with zero rows, stored as `pixel_values`.
    """
    grid = _validate_grid(grid_thw, config)
    side = math.isqrt(config.num_position_embeddings)  # a square table (VisionConfig checks)
    m = config.spatial_merge_size
    positions, index, weight, segments = [], [], [], []
    frame = 0
    for t, h, w in grid.tolist():
        rows, cols = _block_major_rows_cols(h, w, m)
        row_taps, row_w = _axis_taps(rows, h, side)
        col_taps, col_w = _axis_taps(cols, w, side)
        idx = (row_taps[:, :, None] * side + col_taps[:, None, :]).reshape(-1, 4)
        wgt = (row_w[:, :, None] * col_w[:, None, :]).reshape(-1, 4)
        pos = np.stack([rows, cols], axis=-1)
        for _ in range(t):  # every frame is its own attention segment, with the same spatial embedding
            frame += 1
            positions.append(pos)
            index.append(idx)
            weight.append(wgt)
            segments.append(np.full(h * w, frame))
    n = int(grid.prod(axis=1).sum())
    out = {
        "positions": np.concatenate(positions or [np.zeros((0, 2))]).astype(np.int32),
        "pos_embed_index": np.concatenate(index or [np.zeros((0, 4))]).astype(np.int32),
        "pos_embed_weight": np.concatenate(weight or [np.zeros((0, 4))]).astype(np.float32),
        "segment_ids": np.concatenate(segments or [np.zeros(0)]).astype(np.int32),
    }
    if pixel_values is not None:
        check_pixel_values(pixel_values, grid, config)
        out["pixel_values"] = np.asarray(pixel_values)
    if pad_patches_to is None:
        return out
    if pad_patches_to < n or pad_patches_to % config.merge_unit:
        raise ValueError(
            f"pad_patches_to = {pad_patches_to}: must be >= the {n} patches of grid_thw and a multiple of "
            f"m*m = {config.merge_unit}"
        )
    return {k: np.pad(v, [(0, pad_patches_to - n)] + [(0, 0)] * (v.ndim - 1)) for k, v in out.items()}
