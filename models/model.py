"""The full model: Qwen3-VL (vision tower + Qwen3 decoder), growing into SpatialPoint (+ a depth tower).

Functional API, every method a pure function of `(params, inputs)`:

    model = SpatialPointModel(config)
    params = nn.unbox(init_params(config, rng))                      # or an HF import
    hidden = model.apply({"params": params}, batch)                 # [B, T, D], after the final norm
    logits = model.apply({"params": params}, hidden, method="logits")           # [..., V]
    cache = KVCache.init(config, batch_size=B, max_length=S)         # S >= prompt + new tokens
    last, cache = model.apply({"params": params}, batch, cache, method="prefill")  # [B, V] logits at T-1
    last, cache = model.apply({"params": params}, tokens, positions, cache, method="decode_step")  # [B], [3, B]

`batch` follows docs/architecture.md: `input_ids` [B, T], `attention_mask` [B, T] (segment ids; 0 = padding),
`positions` [3, B, T] (from `input_pipeline.positions.rope_index`) and, when the batch has images, `rgb` (the dict of
`models.vision_layout.vision_inputs`, with `pixel_values`). The vision tower's merged tokens replace the
`<|image_pad|>` rows in flattened (B, T) order; padded patches (segment 0) give padded merged tokens at the end,
which are dropped. DeepStack features are added to the outputs of the first K decoder layers at the same rows, at
prefill only (`decode_step` never sees images). Prefill expects left padding (the last column is a real token of
every row); the decode position of the n-th real token (0-based) is `n + rope_delta` on all three axes.

Call `check_batch(batch, config)` on the host before jitting: it verifies that the number of `<|image_pad|>` tokens
equals the number of merged tokens of the real images (under jit a mismatch would silently drop or keep rows).

`depth.input != "none"` (SpatialPoint's `depth_visual/` tower, whose merged tokens replace the `<dpt_pad>` rows the
same way) is not implemented yet and is refused with an error.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sp_jax.models.config import ModelConfig
from sp_jax.models.text import KVCache, TextDecoder
from sp_jax.models.vision import VisionTower
from sp_jax.models.vision_layout import vision_inputs

Array = jax.Array


def placeholder_rows(input_ids: Array, token_id: int, count: int) -> Array:
    """Flattened (B*T) rows of the first `count` `token_id` tokens, in order; missing ones point past the end (B*T)."""
    flat = input_ids.reshape(-1) == token_id
    return jnp.nonzero(flat, size=count, fill_value=flat.shape[0])[0].astype(jnp.int32)


def check_batch(batch: dict[str, Any], config: ModelConfig) -> None:
    """Host-side (numpy) check that `<|image_pad|>` tokens and the real merged image tokens pair up one to one."""
    ids = np.asarray(batch["input_ids"])
    if ids.ndim != 2:
        raise ValueError(f"batch['input_ids']: expected [B, T], got shape {ids.shape}")
    for key, shape in (("attention_mask", ids.shape), ("positions", (3, *ids.shape))):
        if key in batch and np.shape(batch[key]) != shape:
            raise ValueError(f"batch[{key!r}]: shape {np.shape(batch[key])}, expected {shape}")
    n_pads = int((ids == config.image_token_id).sum())
    n_merged = 0
    if "rgb" in batch:
        real_patches = int((np.asarray(batch["rgb"]["segment_ids"]) != 0).sum())
        n_merged = real_patches // config.vision.merge_unit
    if n_pads != n_merged:
        raise ValueError(
            f"batch: {n_pads} <|image_pad|> tokens (id {config.image_token_id}) in input_ids but the images of "
            f"batch['rgb'] give {n_merged} merged tokens"
        )


def example_batch(config: ModelConfig) -> dict[str, Any]:
    """The smallest batch that touches every parameter (one merge-block image + one text token), for `init`."""
    m = config.vision.spatial_merge_size
    grid = np.array([[1, m, m]])
    ids = np.array([[config.vision_start_token_id, config.image_token_id, config.vision_end_token_id, 0]], np.int32)
    pixels = np.zeros((m * m, config.vision.patch_dim), np.float32)
    return {
        "input_ids": ids,
        "attention_mask": np.ones_like(ids),
        "positions": np.broadcast_to(np.arange(4, dtype=np.int32), (3, 1, 4)).copy(),
        "rgb": vision_inputs(grid, config.vision, pixel_values=pixels),
    }


def init_params(config: ModelConfig, rng: Array) -> dict[str, Any]:
    """Randomly initialised parameters (boxed with their logical axis names; `nn.unbox` for plain arrays).

    `jax.eval_shape(lambda: init_params(config, jax.random.key(0)))` gives the abstract tree without allocating.
    """
    return SpatialPointModel(config).init(rng, example_batch(config))["params"]


class SpatialPointModel(nn.Module):
    """Qwen3-VL (`depth.input == "none"`); parameters `visual/`, `language_model/` and, untied, `lm_head/`."""

    config: ModelConfig

    def setup(self) -> None:
        cfg = self.config
        if cfg.depth.enabled:
            raise NotImplementedError(
                f"depth.input = {cfg.depth.input!r}: the SpatialPoint depth tower is not implemented yet; "
                "use depth.input='none' (plain Qwen3-VL)"
            )
        self.visual = VisionTower(cfg)
        self.language_model = TextDecoder(cfg)
        if not cfg.tie_word_embeddings:
            t = cfg.text
            self.lm_head = nn.DenseGeneral(
                t.vocab_size,
                use_bias=False,
                dtype=jnp.dtype(cfg.runtime.dtype),
                param_dtype=jnp.dtype(cfg.runtime.param_dtype),
                kernel_init=nn.with_logical_partitioning(nn.initializers.normal(0.02), ("embed", "vocab")),
            )

    def embed(self, batch: dict[str, Any]) -> tuple[Array, tuple[Array, Array] | None]:
        """Token embeddings with the image features in place: ([B, T, D], DeepStack (rows [M], features [K, M, D]))."""
        ids = batch["input_ids"]
        embeds = self.language_model.embed(ids)
        if "rgb" not in batch:
            return embeds, None
        merged, deepstack = self.visual(batch["rgb"])  # [M, D], [K, M, D]
        rows = placeholder_rows(ids, self.config.image_token_id, merged.shape[0])
        b, t, d = embeds.shape
        embeds = embeds.reshape(b * t, d).at[rows].set(merged.astype(embeds.dtype), mode="drop").reshape(b, t, d)
        return embeds, (rows, deepstack)

    def __call__(self, batch: dict[str, Any]) -> Array:
        """Hidden states [B, T, D] after the final norm (no LM head: training takes logits where it needs them)."""
        embeds, deepstack = self.embed(batch)
        hidden, _ = self.language_model(embeds, batch["positions"], batch["attention_mask"], deepstack)
        if self.is_initializing():
            self.logits(hidden)  # creates lm_head/ too, so `init` returns the whole tree
        return hidden

    def logits(self, hidden: Array) -> Array:
        """LM head [..., D] → [..., V]: `hidden @ embed_tokens.T` when tied, `lm_head/kernel` otherwise."""
        if self.config.tie_word_embeddings:
            return self.language_model.attend(hidden)
        return self.lm_head(hidden)

    def prefill(self, batch: dict[str, Any], cache: KVCache) -> tuple[Array, KVCache]:
        """Runs the (left-padded) prompt into an empty `cache`; returns the last position's logits [B, V] and it."""
        embeds, deepstack = self.embed(batch)
        hidden, cache = self.language_model(embeds, batch["positions"], batch["attention_mask"], deepstack, cache)
        return self.logits(hidden[:, -1]), cache

    def decode_step(self, tokens: Array, positions: Array, cache: KVCache) -> tuple[Array, KVCache]:
        """One token per row: tokens [B], positions [3, B] → (logits [B, V], cache advanced by one slot).

        The new token joins segment 1, so the prompt's real tokens must carry attention_mask 1 (no packing).
        """
        ids = tokens[:, None]
        embeds = self.language_model.embed(ids)
        hidden, cache = self.language_model(embeds, positions[:, :, None], jnp.ones_like(ids, jnp.int32), None, cache)
        return self.logits(hidden[:, 0]), cache
