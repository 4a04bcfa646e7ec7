"""The full model: SpatialPoint = Qwen3-VL (vision tower + Qwen3 decoder) + a depth tower (docs/spatialpoint.md).

Functional API, every method a pure function of `(params, inputs)`:

    model = SpatialPointModel(config)
    params = nn.unbox(init_params(config, rng))                      # or an HF import
    hidden = model.apply({"params": params}, batch)                 # [B, T, D], after the final norm
    logits = model.apply({"params": params}, hidden, method="logits")           # [..., V]
    cache = KVCache.init(config, batch_size=B, max_length=S)         # S >= prompt + new tokens
    last, cache = model.apply({"params": params}, batch, cache, method="prefill")  # [V, B] logits at T-1
    last, cache = model.apply({"params": params}, tokens, positions, cache, method="decode_step")  # [B], [3, B]

Generation's logits and the training loss's chunks are vocabulary-major, `[V, B]` (`vocab_major_logits`).

`batch` is a `models.batch.Batch`: `input_ids` [B, T], `attention_mask` [B, T] (segment ids; 0 = padding),
`positions` [3, B, T] (from `input_pipeline.positions.rope_index`) and, when the batch has images, `rgb` (the dict of
`models.vision_layout.vision_inputs`, with `pixel_values`). The vision tower's merged tokens replace the
`<|image_pad|>` rows in flattened (B, T) order; padded patches (segment 0) give padded merged tokens, which are
dropped (at the end of the patch list, or at the end of each row's patch budget in packed batches). DeepStack
features are added to the outputs of the first K decoder layers at the same rows, at prefill only (`decode_step`
never sees images). Prefill expects left padding (the last column is a real token of every row); the decode
position of the n-th real token (0-based) is `n + rope_delta` on all three axes.

SpatialPoint (`depth.input != "none"`): `batch.depth` is the same kind of dict for the encoded depth images (the
encoding, the segment markers and the depth M-RoPE positions are all host side). The depth tower's merged tokens
replace the `<dpt_pad>` rows the same way, and with `depth.deepstack` its DeepStack features are added at those rows
alongside the RGB ones. `depth.tower = "dual"` runs a separate tower, `depth_visual/` (same tree as `visual/`,
initialised as a copy of it: `init_params`, `depth_tower_from_rgb`); `"shared"` runs `visual/` on depth too.

Call `check_batch(batch, config)` on the host before jitting: it verifies that the number of `<|image_pad|>` (and
`<dpt_pad>`) tokens equals the number of merged tokens of the real images (under jit a mismatch would silently drop
or keep rows).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sp_jax.models.batch import Batch
from sp_jax.models.config import DepthConfig, ModelConfig
from sp_jax.models.text import KVCache, TextDecoder
from sp_jax.models.vision import VisionTower
from sp_jax.models.vision_layout import vision_inputs

Array = jax.Array


def placeholder_rows(input_ids: Array, token_id: int, count: int) -> Array:
    """Flattened (B*T) rows of the first `count` `token_id` tokens, in order; missing ones point past the end (B*T)."""
    flat = input_ids.reshape(-1) == token_id
    return jnp.nonzero(flat, size=count, fill_value=flat.shape[0])[0].astype(jnp.int32)


def merged_token_rows(input_ids: Array, token_id: int, segment_ids: Array, merge_unit: int) -> Array:
    """Flattened (B*T) row of each merged vision token `[M]`: the k-th real one goes to the k-th `token_id` token,
    padded ones (patch segment 0) past the end (B*T, dropped by the scatter).

    `segment_ids` `[N]` or `[R, P]` (per-row patch budgets put padding between rows, not only at the end).
    """
    real = segment_ids.reshape(-1)[::merge_unit] != 0  # [M]
    rows = placeholder_rows(input_ids, token_id, real.shape[0])
    rank = jnp.cumsum(real) - 1
    return jnp.where(real, rows[jnp.maximum(rank, 0)], input_ids.size).astype(jnp.int32)


def _merged_tokens(images: dict[str, Any] | None, config: ModelConfig) -> int:
    if images is None:
        return 0
    return int((np.asarray(images["segment_ids"]) != 0).sum()) // config.vision.merge_unit


def check_batch(batch: Batch, config: ModelConfig) -> None:
    """Host-side (numpy) check that the image / depth pad tokens and the real merged tokens pair up one to one."""
    ids = np.asarray(batch.input_ids)
    if ids.ndim != 2:
        raise ValueError(f"batch.input_ids: expected [B, T], got shape {ids.shape}")
    for key, shape in (("attention_mask", ids.shape), ("positions", (3, *ids.shape))):
        if np.shape(getattr(batch, key)) != shape:
            raise ValueError(f"batch.{key}: shape {np.shape(getattr(batch, key))}, expected {shape}")
    if batch.depth is not None and not config.depth.enabled:
        raise ValueError("batch.depth given, but the model config has depth.input = 'none' (RGB only)")
    segments = [("<|image_pad|>", config.image_token_id, "rgb")]
    if config.depth.enabled:
        segments.append(("<dpt_pad>", config.depth.pad_token_id, "depth"))
    for token, token_id, key in segments:
        n_pads = int((ids == token_id).sum())
        n_merged = _merged_tokens(getattr(batch, key), config)
        if n_pads != n_merged:
            raise ValueError(
                f"batch: {n_pads} {token} tokens (id {token_id}) in input_ids but the images of "
                f"batch.{key} give {n_merged} merged tokens"
            )


def example_batch(config: ModelConfig) -> Batch:
    """The smallest batch that touches every parameter (one merge-block image, its depth image when depth is on,
    one text token), for `init`."""
    m = config.vision.spatial_merge_size
    grid = np.array([[1, m, m]])
    pixels = np.zeros((m * m, config.vision.patch_dim), np.float32)
    ids = [config.vision_start_token_id, config.image_token_id, config.vision_end_token_id]
    rgb = vision_inputs(grid, config.vision, pixel_values=pixels)
    depth = None
    d = config.depth
    if d.enabled:
        ids += [d.start_token_id, d.pad_token_id, d.end_token_id]
        depth = vision_inputs(grid, config.vision, pixel_values=pixels)
    ids = np.array([ids + [0]], np.int32)
    t = ids.shape[1]
    positions = np.broadcast_to(np.arange(t, dtype=np.int32), (3, 1, t)).copy()
    return Batch(input_ids=ids, attention_mask=np.ones_like(ids), positions=positions, rgb=rgb, depth=depth)


def depth_tower_from_rgb(params: dict[str, Any], config: ModelConfig) -> dict[str, Any]:
    """`params` with `depth_visual/` set to a copy of `visual/` (the paper's initialisation of the depth backbone)
    when `config` has a dual depth tower; unchanged otherwise. Works on boxed (logically partitioned) trees too."""
    if not (config.depth.enabled and config.depth.tower == "dual"):
        return params
    # A copy, not the same arrays: a donated train state may not hold one buffer twice.
    return {**params, "depth_visual": jax.tree.map(jnp.copy, params["visual"])}


def spatialpoint_from_qwen3vl(
    config: ModelConfig, params: dict[str, Any], depth: DepthConfig
) -> tuple[ModelConfig, dict[str, Any]]:
    """A plain Qwen3-VL `(config, params)` → a SpatialPoint one with the switches `depth`.

    The dual depth tower is a copy of the RGB tower (`depth_tower_from_rgb`). The embedding rows of `<dpt_start>`,
    `<dpt_end>`, `<dpt_pad>` (and, untied, their LM-head columns) are set to the mean of the *trained* rows: the ids
    below the first depth token, i.e. the tokenizer's vocabulary before the depth tokens were added (Qwen pads its
    table past the vocabulary with untrained rows). A table too small for the depth ids grows to the largest id + 1;
    its new rows are zero except the depth tokens'.
    """
    if config.depth.enabled:
        raise ValueError(f"config already has depth.input = {config.depth.input!r}; expected a plain Qwen3-VL")
    if not depth.enabled:
        raise ValueError("depth: input = 'none' is plain Qwen3-VL; pick spatialbot, depth3ch or xyz")
    ids = jnp.asarray([depth.start_token_id, depth.end_token_id, depth.pad_token_id])
    trained = min(depth.start_token_id, depth.end_token_id, depth.pad_token_id, config.text.vocab_size)
    if trained < 1:
        raise ValueError(f"depth token ids {ids.tolist()}: no trained rows below them to average")
    vocab = max(config.text.vocab_size, int(ids.max()) + 1)
    new_config = config.replace(depth=depth, text={"vocab_size": vocab})

    def set_rows(table: Array, axis: int) -> Array:
        rows = jnp.moveaxis(jnp.asarray(table), axis, 0)  # [V, H]
        rows = jnp.concatenate([rows, jnp.zeros((vocab - rows.shape[0], *rows.shape[1:]), rows.dtype)])
        mean = rows[:trained].astype(jnp.float32).mean(axis=0).astype(rows.dtype)
        return jnp.moveaxis(rows.at[ids].set(mean), 0, axis)

    lm = params["language_model"]
    embedding = set_rows(lm["embed_tokens"]["embedding"], 0)
    out = {**params, "language_model": {**lm, "embed_tokens": {"embedding": embedding}}}
    if "lm_head" in params:
        out["lm_head"] = {"kernel": set_rows(params["lm_head"]["kernel"], 1)}
    return new_config, depth_tower_from_rgb(out, new_config)


def init_params(config: ModelConfig, rng: Array) -> dict[str, Any]:
    """Randomly initialised parameters (boxed with their logical axis names; `nn.unbox` for plain arrays), the depth
    tower (if dual) a copy of the RGB tower.

    `jax.eval_shape(lambda: init_params(config, jax.random.key(0)))` gives the abstract tree without allocating.
    """
    params = SpatialPointModel(config).init(rng, example_batch(config))["params"]
    return depth_tower_from_rgb(dict(params), config)


def lm_head_params(config: ModelConfig, params: dict[str, Any]) -> dict[str, Any]:
    """The subtree `SpatialPointModel.logits` reads: the token embedding when tied, else `lm_head/`."""
    if config.tie_word_embeddings:
        return {"language_model": {"embed_tokens": params["language_model"]["embed_tokens"]}}
    return {"lm_head": params["lm_head"]}


def lm_head_axes(config: ModelConfig) -> dict[str, Any]:
    """The logical axes of `lm_head_params`' leaves (and of a head cut by `lm_head_rows`, the same tree)."""
    if config.tie_word_embeddings:
        return {"language_model": {"embed_tokens": {"embedding": ("vocab", "embed")}}}
    return {"lm_head": {"kernel": ("embed", "vocab")}}


def _head_table(config: ModelConfig) -> tuple[tuple[str, ...], int]:
    """Path of the LM head's vocabulary table and its vocabulary axis: `embedding` [V, D] when tied, `kernel` [D, V]."""
    if config.tie_word_embeddings:
        return ("language_model", "embed_tokens", "embedding"), 0
    return ("lm_head", "kernel"), 1


def lm_head_rows(config: ModelConfig, head: dict[str, Any], ids: np.ndarray) -> dict[str, Any]:
    """`lm_head_params`' subtree cut to the vocabulary rows `ids` [N]: the head of `config` with `vocab_size` N
    (`SpatialPointModel(config.replace(text={"vocab_size": N})).logits` reads it)."""
    path, axis = _head_table(config)
    table = head
    for key in path:
        table = table[key]
    rows = jnp.take(table, jnp.asarray(ids), axis=axis)
    for key in reversed(path):
        rows = {key: rows}
    return rows


def tie_vocab_rows(config: ModelConfig, params: dict[str, Any], keep: np.ndarray, shared: int) -> dict[str, Any]:
    """`params` with every row of the LM head's vocabulary table outside the token ids `keep` set to row `shared`
    (tied: the input embeddings too), so that they all have one logit."""
    path, axis = _head_table(config)
    out = dict(params)
    parent = out
    for key in path[:-1]:
        parent[key] = dict(parent[key])
        parent = parent[key]
    table = parent[path[-1]]
    kept = np.zeros(table.shape[axis], bool)
    kept[keep] = True
    row = jnp.take(table, shared, axis=axis)
    if axis == 0:
        parent[path[-1]] = jnp.where(jnp.asarray(kept)[:, None], table, row[None, :])
    else:
        parent[path[-1]] = jnp.where(jnp.asarray(kept)[None, :], table, row[:, None])
    return out


class SpatialPointModel(nn.Module):
    """Parameters `visual/`, `language_model/`, untied `lm_head/` and, with a dual depth tower, `depth_visual/`."""

    config: ModelConfig

    def setup(self) -> None:
        cfg = self.config
        self.visual = VisionTower(cfg)
        if cfg.depth.enabled and cfg.depth.tower == "dual":
            self.depth_visual = VisionTower(cfg)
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

    def embed(self, batch: Batch) -> tuple[Array, tuple[Array, Array] | None]:
        """Token embeddings with the image (and depth) features in place:
        ([B, T, D], DeepStack (rows [M], features [K, M, D]) of every segment that adds DeepStack features)."""
        cfg = self.config
        ids = batch.input_ids
        embeds = self.language_model.embed(ids)
        b, t, d = embeds.shape
        # (batch key, tower, placeholder id, whether its DeepStack features are added)
        segments = [("rgb", self.visual, cfg.image_token_id, True)]
        if cfg.depth.enabled:
            tower = self.depth_visual if cfg.depth.tower == "dual" else self.visual
            segments.append(("depth", tower, cfg.depth.pad_token_id, cfg.depth.deepstack))
        flat = embeds.reshape(b * t, d)
        stack_rows, stack_feats = [], []
        for key, tower, token_id, adds_deepstack in segments:
            images = getattr(batch, key)
            if images is None:
                continue
            merged, deepstack = tower(images)  # [M, D], [K, M, D]
            rows = merged_token_rows(ids, token_id, images["segment_ids"], cfg.vision.merge_unit)
            flat = flat.at[rows].set(merged.astype(flat.dtype), mode="drop")
            if adds_deepstack:
                stack_rows.append(rows)
                stack_feats.append(deepstack)
        embeds = flat.reshape(b, t, d)
        if not stack_rows:
            return embeds, None
        # Segments occupy disjoint rows, so one concatenated scatter-add equals one per segment.
        return embeds, (jnp.concatenate(stack_rows), jnp.concatenate(stack_feats, axis=1))

    def __call__(self, batch: Batch) -> Array:
        """Hidden states [B, T, D] after the final norm (no LM head: training takes logits where it needs them)."""
        embeds, deepstack = self.embed(batch)
        hidden, _ = self.language_model(embeds, batch.positions, batch.attention_mask, deepstack)
        if self.is_initializing():
            self.logits(hidden)  # creates lm_head/ too, so `init` returns the whole tree
        return hidden

    def logits(self, hidden: Array) -> Array:
        """LM head [..., D] → [..., V]: `hidden @ embed_tokens.T` when tied, `lm_head/kernel` otherwise."""
        if self.config.tie_word_embeddings:
            return self.language_model.attend(hidden)
        return self.lm_head(hidden)

    def vocab_major_logits(self, hidden: Array) -> Array:
        """The LM head over a batch of rows, vocabulary-major: [B, D] → [V, B], `logits` transposed (generation's
        next-token logits, the training loss's chunks); tied, as `language_model.attend_vocab_major` (the head's
        fastest form on XLA:CPU; the greedy choice then reduces over V in place)."""
        if self.config.tie_word_embeddings:
            return self.language_model.attend_vocab_major(hidden)
        return self.lm_head(hidden).T

    def prefill(self, batch: Batch, cache: KVCache) -> tuple[Array, KVCache]:
        """Runs the (left-padded) prompt into an empty `cache`; returns the last position's logits [V, B] and it."""
        embeds, deepstack = self.embed(batch)
        hidden, cache = self.language_model(embeds, batch.positions, batch.attention_mask, deepstack, cache)
        return self.vocab_major_logits(hidden[:, -1]), cache

    def decode_step(self, tokens: Array, positions: Array, cache: KVCache) -> tuple[Array, KVCache]:
        """One token per row: tokens [B], positions [3, B] → (logits [V, B], cache advanced by one slot).

        The new token joins segment 1, so the prompt's real tokens must carry attention_mask 1 (no packing). With a
        per-layer cache (`KVCache.per_layer`) `language_model/layers` may be split (`text.split_layers`).
        """
        ids = tokens[:, None]
        embeds = self.language_model.embed(ids)
        hidden, cache = self.language_model(embeds, positions[:, :, None], jnp.ones_like(ids, jnp.int32), None, cache)
        return self.vocab_major_logits(hidden[:, 0]), cache
