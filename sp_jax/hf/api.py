"""`hf.from_pretrained(path)`: a Qwen3-VL model object for people coming from HF transformers.

    model = hf.from_pretrained(path)                    # an HF Qwen3-VL folder or an sp-jax folder
    logits = model.logits(**processor_outputs)          # numpy float32 [B, T, V]
    ids = model.generate(**processor_outputs, max_new_tokens=32)   # numpy [B, T + new], like HF generate
    model.save_pretrained(out_dir)                      # an HF folder stock transformers loads

Inputs are exactly what HF's `Qwen3VLProcessor(..., return_tensors="np")` returns: `input_ids` / `attention_mask`
[B, T], `pixel_values` [N, 1536] (all images' patches, merge-block-major) and `image_grid_thw` [n, 3];
`mm_token_type_ids` is accepted and checked. A SpatialPoint model (config with `spatialpoint`) also takes
`depth_pixel_values` [Nd, 1536] and `depth_grid_thw` [nd, 3], the depth images for its `<dpt_pad>` tokens (the names
of `sp_jax.hf.torch_spatialpoint`). They are validated on the host (grids against pixel rows, pad tokens against the
grids), M-RoPE positions come from `input_pipeline.positions.rope_index` and the patch metadata from
`models.vision_layout.vision_inputs`.

    prediction = model.predict(rgb, depth_mm, instruction, intrinsics)   # sp_jax.predict: text, (u, v, Z), XYZ m

Shapes are bucketed so repeated calls reuse compiled programs: the sequence is padded to a bucket (on the right for
`logits`, where padding is its own attention segment; on the left for `generate`, which needs the prompt's last
column to be real), the patches to a bucket of whole merge blocks; the padding is cut off the results.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sp_jax import generate as gen
from sp_jax import points as points_lib
from sp_jax.hf import checkpoint
from sp_jax.input_pipeline.positions import rope_index, token_types
from sp_jax.input_pipeline.processor import Processor
from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig
from sp_jax.models.vision_layout import check_pixel_values, merged_token_counts, vision_inputs
from sp_jax.sampler import Sampler, bucket, load_folder


class Model:
    """One Qwen3-VL / SpatialPoint model with HF-style `logits` / `generate` / `save_pretrained` (and `predict`),
    over its `Sampler`."""

    def __init__(
        self,
        config: ModelConfig,
        params: dict[str, Any],
        generation_config: dict[str, Any] | None = None,
        mesh: jax.sharding.Mesh | None = None,
        folder: str | os.PathLike | None = None,
    ):
        self.sampler = Sampler(config, params, None, generation_config, mesh, folder)

    @property
    def config(self) -> ModelConfig:
        return self.sampler.config

    @property
    def params(self) -> dict[str, Any]:
        return self.sampler.params

    @property
    def generation_config(self) -> dict[str, Any]:
        return self.sampler.generation_config

    @property
    def processor(self) -> Processor:
        """The host preprocessing for this model: the folder's tokenizer and `preprocessor_config.json` when it has
        them, else the packaged Qwen3-VL ones."""
        return self.sampler.processor

    # --- host-side inputs ------------------------------------------------------------------------------------------

    def _prepare(
        self,
        input_ids: Any,
        attention_mask: Any,
        pixel_values: Any,
        image_grid_thw: Any,
        mm_token_type_ids: Any,
        pad_side: str,
        depth_pixel_values: Any = None,
        depth_grid_thw: Any = None,
    ) -> tuple[Batch, int]:
        """→ (batch with bucketed T and patches and the rope deltas, number of columns added on `pad_side`)."""
        cfg = self.config
        ids = np.asarray(input_ids)
        if ids.ndim != 2 or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"input_ids: expected an integer array [B, T], got {ids.dtype} {ids.shape}")
        if ids.min() < 0 or ids.max() >= cfg.text.vocab_size:
            raise ValueError(f"input_ids: ids must lie in [0, vocab_size={cfg.text.vocab_size})")
        mask = np.ones_like(ids) if attention_mask is None else np.asarray(attention_mask)
        if mask.shape != ids.shape:
            raise ValueError(f"attention_mask {mask.shape} does not match input_ids {ids.shape}")
        if not np.isin(mask, (0, 1)).all():
            raise ValueError("attention_mask: values must be 0 (padding) or 1")
        types = token_types(ids, cfg)
        # HF's processors type `<dpt_pad>` as text (0); sp-jax's own convention types it 3: both are accepted.
        given = None if mm_token_type_ids is None else np.asarray(mm_token_type_ids)
        if given is not None and not any(np.array_equal(given, t) for t in (types, np.where(types == 3, 0, types))):
            raise ValueError("mm_token_type_ids disagrees with the image/video/depth pad tokens of input_ids")
        if (types[mask == 0] != 0).any():
            raise ValueError("input_ids: image/video/depth pad tokens at padding positions (attention_mask 0)")
        if (types == 2).any():
            raise ValueError("input_ids: <|video_pad|> tokens given, but video inputs are not supported")
        if not cfg.depth.enabled and (depth_pixel_values is not None or depth_grid_thw is not None):
            raise ValueError("depth_pixel_values given, but the model config has depth.input = 'none' (RGB only)")
        segments = [
            ("rgb", "pixel_values", "image_grid_thw", "<|image_pad|>", cfg.image_token_id, pixel_values, image_grid_thw)
        ]
        if cfg.depth.enabled:
            segments.append(
                (
                    "depth",
                    "depth_pixel_values",
                    "depth_grid_thw",
                    "<dpt_pad>",
                    cfg.depth.pad_token_id,
                    depth_pixel_values,
                    depth_grid_thw,
                )
            )
        grids: dict[str, np.ndarray | None] = {}
        images: dict[str, np.ndarray] = {}
        for key, pixels_name, grid_name, token, token_id, pixels, grid in segments:
            if (pixels is None) != (grid is None):
                raise ValueError(f"{pixels_name} and {grid_name} must be given together")
            n_merged = 0
            if grid is not None:
                grid = np.asarray(grid).reshape(-1, 3) if np.size(grid) else np.zeros((0, 3), int)
                pixels = np.asarray(pixels, np.float32)
                check_pixel_values(pixels, grid, cfg.vision)
                n_merged = int(merged_token_counts(grid, cfg.vision).sum())
                if len(grid):
                    images[key] = pixels
            grids[key] = grid
            n_pads = int((ids == token_id).sum())
            if n_pads != n_merged:
                raise ValueError(
                    f"input_ids has {n_pads} {token} tokens (id {token_id}) but {grid_name} "
                    f"{[] if grid is None else grid.tolist()} gives {n_merged} merged "
                    f"{'image' if key == 'rgb' else 'depth'} tokens"
                )
        positions, deltas = rope_index(
            ids,
            types,
            image_grid_thw=grids["rgb"],
            attention_mask=mask,
            spatial_merge_size=cfg.vision.spatial_merge_size,
            depth_grid_thw=grids.get("depth"),
            depth_positions=cfg.depth.positions,
        )
        b, t = ids.shape
        extra = bucket(t) - t
        pad = [(0, 0), (extra, 0)] if pad_side == "left" else [(0, 0), (0, extra)]
        vision = {
            key: vision_inputs(grids[key], cfg.vision, pad_patches_to=bucket(len(pixels)), pixel_values=pixels)
            for key, pixels in images.items()
        }
        batch = Batch(
            input_ids=np.pad(ids.astype(np.int32), pad, constant_values=cfg.text.bos_token_id),
            attention_mask=np.pad(mask.astype(np.int32), pad),
            positions=np.pad(positions, [(0, 0), *pad]),
            rope_deltas=np.asarray(deltas, np.int32),
            **vision,
        )
        return batch, extra

    # --- public API ------------------------------------------------------------------------------------------------

    def logits(
        self,
        input_ids: Any,
        attention_mask: Any = None,
        pixel_values: Any = None,
        image_grid_thw: Any = None,
        mm_token_type_ids: Any = None,
        depth_pixel_values: Any = None,
        depth_grid_thw: Any = None,
    ) -> np.ndarray:
        """float32 logits [B, T, V], as HF `Qwen3VLForConditionalGeneration(...).logits` (SpatialPoint: as
        `torch_spatialpoint.SpatialPointForConditionalGeneration(...).logits`).

        Rows at padding positions (attention_mask 0) are returned but mean nothing, as in HF.
        """
        batch, extra = self._prepare(
            input_ids,
            attention_mask,
            pixel_values,
            image_grid_thw,
            mm_token_type_ids,
            "right",
            depth_pixel_values,
            depth_grid_thw,
        )
        out = self.sampler.logits(batch)
        t = batch.input_ids.shape[1] - extra
        return np.asarray(out[:, :t], np.float32)

    def generate(
        self,
        input_ids: Any,
        attention_mask: Any = None,
        pixel_values: Any = None,
        image_grid_thw: Any = None,
        mm_token_type_ids: Any = None,
        depth_pixel_values: Any = None,
        depth_grid_thw: Any = None,
        max_new_tokens: int = 32,
        do_sample: bool = False,
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        seed: int = 0,
        eos_token_id: int | list[int] | None = None,
        pad_token_id: int | None = None,
    ) -> np.ndarray:
        """Token ids [B, T + new] like HF `generate`: the prompt (left padded) followed by the new tokens, rows that
        stopped early padded with `pad_token_id`; the new part is as long as the longest row (<= max_new_tokens).

        eos / pad ids default to the folder's `generation_config.json` (else the config's eos); sampling settings
        follow HF's names (`PAPER_SAMPLING` in `sp_jax.generate` holds the paper's).
        """
        if max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be >= 1, got {max_new_tokens}")
        ids = np.asarray(input_ids)
        mask = np.ones_like(ids) if attention_mask is None else np.asarray(attention_mask)
        if mask.ndim == 2 and mask.shape == ids.shape and (mask[:, -1] == 0).any():
            raise ValueError("generate expects left padding: the last column of attention_mask must be 1 in every row")
        sampling = gen.SamplingConfig(do_sample, temperature, top_k, top_p)
        batch, _ = self._prepare(
            ids, mask, pixel_values, image_grid_thw, mm_token_type_ids, "left", depth_pixel_values, depth_grid_thw
        )
        eos = None if eos_token_id is None else (eos_token_id if isinstance(eos_token_id, list) else [eos_token_id])
        new = self.sampler.generate(batch, max_new_tokens, sampling, jax.random.key(seed), eos, pad_token_id)
        return np.concatenate([ids.astype(new.dtype), new], axis=1)

    def predict(
        self,
        rgb: np.ndarray,
        depth_mm: np.ndarray | None,
        instruction: str,
        intrinsics: Any,
        **kwargs: Any,
    ) -> points_lib.Prediction:
        """One RGB-D frame + instruction → `sp_jax.points.Prediction` (answer text, (u, v, Z) points, XYZ metres);
        `kwargs` as `Sampler.predict` (`depth_scale_mm`, `max_new_tokens`, `do_sample`, `seed`)."""
        return self.sampler.predict(rgb, depth_mm, instruction, intrinsics, **kwargs)

    def save_pretrained(self, path: str | os.PathLike, **kwargs: Any) -> Path:
        """An HF folder (see `checkpoint.save_hf_folder` for `max_shard_bytes`, `dtype`, `write_extra`)."""
        return checkpoint.save_hf_folder(
            self.config, self.params, path, generation_config=self.generation_config, **kwargs
        )


def from_pretrained(
    path: str | os.PathLike,
    dtype: Any = jnp.float32,
    mesh: jax.sharding.Mesh | None = None,
) -> Model:
    """Load an HF Qwen3-VL folder (or an sp-jax folder). With `mesh`, parameters land sharded by the logical-axis
    rules of `sp_jax.sharding` (each tensor placed straight into its shards); inputs are replicated and XLA
    propagates the parameter shardings."""
    config, params, generation_config = load_folder(path, dtype, mesh)
    return Model(config, params, generation_config, mesh, Path(path))
