"""Host-side M-RoPE positions (numpy): HF `Qwen3VLModel.get_rope_index`, plus SpatialPoint's depth segments.

Every token gets three position ids (T, H, W). Text tokens advance all three by one. A visual run (the merged tokens
of one image, one video frame group, or one depth image) of `gt x gh x gw` tokens, in raster order over (t, i, j),
gets `T = cur + t`, `H = cur + i`, `W = cur + j`, after which `cur` advances by `max(gt, gh, gw)`. Padding (attention
mask 0) gets 0 on all three rows. `rope_delta = max(positions) + 1 - number of real tokens` continues the positions
during decoding: token at absolute index `n` (pads excluded) gets `n + rope_delta` on all three axes.

Token types (`mm_token_type_ids`): 0 text, 1 `<|image_pad|>`, 2 `<|video_pad|>`, 3 `<dpt_pad>` (SpatialPoint depth).
Runs are maximal stretches of equal type (as in HF: two visual runs must be separated by a text token such as
`<|vision_end|>`). Grids are consumed from one iterator per type over the whole batch, in batch-then-sequence order;
videos are split into one `(1, h, w)` grid per temporal patch group, as the processor wraps every group separately.

Depth segments, `depth_positions`:
  * `"sequential"`: a depth run is positioned exactly like another image (its grid from `depth_grid_thw`).
  * `"aligned"`: a depth run reuses the exact (T, H, W) ids of the most recent image run of the same sample and does
    not advance `cur`: the text after it continues as if the depth segment took no positions at all (so
    `<dpt_start>`, `<dpt_end>` and the instruction are numbered consecutively). Its grid in `depth_grid_thw` must
    equal that image's grid, and an image must precede it in the sample.
"""

from __future__ import annotations

import itertools
from typing import Literal

import numpy as np

from sp_jax.models.config import ModelConfig

TEXT, IMAGE, VIDEO, DEPTH = 0, 1, 2, 3
_KIND = {IMAGE: "image", VIDEO: "video", DEPTH: "depth"}


def token_types(input_ids: np.ndarray, config: ModelConfig) -> np.ndarray:
    """`mm_token_type_ids` [B, S] int32 from `input_ids` [B, S] and the config's pad token ids.

    `<dpt_pad>` is typed 3 only when the config enables depth; a plain Qwen3-VL treats that id as text.
    """
    input_ids = np.asarray(input_ids)
    types = np.zeros(input_ids.shape, np.int32)
    types[input_ids == config.image_token_id] = IMAGE
    types[input_ids == config.video_token_id] = VIDEO
    if config.depth.enabled:
        types[input_ids == config.depth.pad_token_id] = DEPTH
    return types


def _vision_ids(start: int, grid: np.ndarray, merge: int) -> np.ndarray:
    """[3, gt*gh*gw] (T, H, W) ids of one visual run starting at `start` (HF `get_vision_position_ids`)."""
    gt, gh, gw = int(grid[0]), int(grid[1]) // merge, int(grid[2]) // merge
    t, h, w = np.meshgrid(np.arange(gt), np.arange(gh), np.arange(gw), indexing="ij")
    return np.stack([t, h, w]).reshape(3, -1) + start


def _grid_iter(grids: np.ndarray | None, name: str, split_time: bool):
    if grids is None:
        return iter(())
    grids = np.asarray(grids, np.int64).reshape(-1, 3)
    if split_time:
        grids = np.repeat(grids, grids[:, 0], axis=0)
        grids[:, 0] = 1
    if (grids <= 0).any():
        raise ValueError(f"{name} has non-positive entries: {grids.tolist()}")
    return iter(grids)


def rope_index(
    input_ids: np.ndarray,
    mm_token_type_ids: np.ndarray,
    image_grid_thw: np.ndarray | None = None,
    video_grid_thw: np.ndarray | None = None,
    attention_mask: np.ndarray | None = None,
    spatial_merge_size: int = 2,
    depth_grid_thw: np.ndarray | None = None,
    depth_positions: Literal["sequential", "aligned"] = "sequential",
) -> tuple[np.ndarray, np.ndarray]:
    """M-RoPE position ids `[3, B, S]` int32 and rope deltas `[B, 1]` int32 (see the module docstring).

    `input_ids` [B, S] only fixes the shape; the types come from `mm_token_type_ids` [B, S]. Grids are `[n, 3]`
    (t, h, w) in patch units. Raises ValueError when a visual run's length does not match its grid, when runs and
    grids do not pair up one to one, or (aligned depth) when the depth grid differs from the image it follows.
    """
    if depth_positions not in ("sequential", "aligned"):
        raise ValueError(f"depth_positions = {depth_positions!r}; expected 'sequential' or 'aligned'")
    input_ids = np.asarray(input_ids)
    types = np.asarray(mm_token_type_ids)
    if input_ids.ndim != 2 or types.shape != input_ids.shape:
        raise ValueError(f"input_ids {input_ids.shape} and mm_token_type_ids {types.shape} must both be [B, S]")
    mask = np.ones(types.shape, bool) if attention_mask is None else np.asarray(attention_mask).astype(bool)
    if mask.shape != types.shape:
        raise ValueError(f"attention_mask {mask.shape} does not match input_ids {input_ids.shape}")
    bad = set(np.unique(types).tolist()) - {TEXT, IMAGE, VIDEO, DEPTH}
    if bad:
        raise ValueError(f"mm_token_type_ids has unknown token types {sorted(bad)} (expected 0..3)")

    iters = {
        IMAGE: _grid_iter(image_grid_thw, "image_grid_thw", split_time=False),
        VIDEO: _grid_iter(video_grid_thw, "video_grid_thw", split_time=True),
        DEPTH: _grid_iter(depth_grid_thw, "depth_grid_thw", split_time=False),
    }
    positions = np.zeros((3,) + types.shape, np.int32)
    deltas = np.zeros((types.shape[0], 1), np.int32)
    for b in range(types.shape[0]):
        sample_types = types[b][mask[b]]
        chunks, cur, last_image = [], 0, None
        for kind, run in itertools.groupby(sample_types.tolist()):
            n = len(list(run))
            if kind == TEXT:
                chunks.append(np.broadcast_to(np.arange(cur, cur + n), (3, n)))
                cur += n
                continue
            grid = next(iters[kind], None)
            if grid is None:
                raise ValueError(f"sample {b}: more {_KIND[kind]} runs than rows in {_KIND[kind]}_grid_thw")
            expected = int(grid.prod()) // spatial_merge_size**2
            if n != expected:
                raise ValueError(
                    f"sample {b}: a run of {n} {_KIND[kind]} pad tokens does not match its grid {grid.tolist()} "
                    f"({expected} merged tokens)"
                )
            if kind == DEPTH and depth_positions == "aligned":
                if last_image is None:
                    raise ValueError(f"sample {b}: aligned depth positions need an image before the depth segment")
                image_grid, image_ids = last_image
                if not np.array_equal(grid, image_grid):
                    raise ValueError(
                        f"sample {b}: aligned depth grid {grid.tolist()} differs from its image's {image_grid.tolist()}"
                    )
                chunks.append(image_ids)
                continue
            ids = _vision_ids(cur, grid, spatial_merge_size)
            if kind == IMAGE:
                last_image = (grid, ids)
            chunks.append(ids)
            cur = int(ids.max()) + 1
        ids = np.concatenate(chunks, axis=1) if chunks else np.zeros((3, 0), np.int32)
        positions[:, b, mask[b]] = ids
        deltas[b, 0] = (int(ids.max()) + 1 if ids.size else 0) - ids.shape[1]
    for kind, it in iters.items():
        if next(it, None) is not None:
            raise ValueError(f"{_KIND[kind]}_grid_thw has more rows than {_KIND[kind]} runs in the batch")
    return positions, deltas
