"""Qwen3-VL vision tower (HF `Qwen3VLVisionModel`, docs/qwen3vl.md) in Flax Linen.

Input is the packed dict of `models.vision_layout.vision_inputs` (all images of a batch in one sequence of N patches,
merge-block-major); output is the final merger's tokens `[N/4, O]` and one DeepStack merger output per
`deepstack_visual_indexes` entry `[K, N/4, O]`, both in the order of the images' `<|image_pad|>` tokens.

Blocks run under `nn.scan` over the stacked `blocks/*` parameters (leading `layers` axis). The hidden states DeepStack
needs are kept in a `[K, N, D]` scan carry that is overwritten at the chosen layers, so memory never grows with depth.
With `runtime.scan_layers=False` the same scan body runs in a Python loop over slices of the stacked tree
(`layers.unrolled_scan`; parameters are always created by the scanned definition, so the tree never depends on the
flag).

Einsum/shape letters: N patches, M = N/m^2 merged tokens, D vision width, O output width (text hidden), nv heads,
dv head dim, Iv MLP width, K DeepStack layers, L blocks.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sp_jax.models import layers
from sp_jax.models.block_attention import segment_attention
from sp_jax.models.config import ModelConfig, VisionConfig

_ACTIVATIONS = {
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
}


# HF initializer_range: transformers' `_init_weights` draws every vision Linear / Conv3d from N(0, 0.02) too, so a model
# trained from scratch starts where HF's would (lecun_normal gave features ~30x the 0.02-scale text embeddings).
_INIT = nn.initializers.normal(0.02)


def _dense_init(names: tuple[str, ...]) -> Any:
    return nn.with_logical_partitioning(_INIT, names)


def _bias_init(names: tuple[str, ...]) -> Any:
    return nn.with_logical_partitioning(nn.initializers.zeros, names)


def sincos_position_table(side: int, dim: int) -> jax.Array:
    """The 2D sine-cosine position table of MAE for a `side` x `side` grid: `[side², dim]` float32, row r·side + c
    (the layout `vision_layout.vision_inputs` indexes). The first dim/2 channels encode the row, the rest the column,
    each as sines then cosines of the position times dim/4 frequencies 10000^(-k / (dim/4)), k = 0 .. dim/4 - 1.
    """
    if dim % 4:
        raise ValueError(f"sincos_position_table: dim {dim} must be a multiple of 4")
    freqs = 1.0 / 10000.0 ** (jnp.arange(dim // 4, dtype=jnp.float32) / (dim // 4))  # [dim/4]
    angles = jnp.arange(side, dtype=jnp.float32)[:, None] * freqs  # [side, dim/4]
    axis = jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)  # [side, dim/2]
    rows = jnp.repeat(axis, side, axis=0)  # row r·side + c holds row r's code
    cols = jnp.tile(axis, (side, 1))  # ... and column c's
    return jnp.concatenate([rows, cols], axis=-1)


def _sincos_init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
    del key  # deterministic
    return sincos_position_table(math.isqrt(shape[0]), shape[1]).astype(dtype)


_POSITION_INITS = {"normal": nn.initializers.normal(0.02), "sincos": _sincos_init}


class _Attention(nn.Module):
    """Full (non-causal) attention within each segment, 2D rope on q and k in float32."""

    config: VisionConfig
    dtype: jnp.dtype
    param_dtype: jnp.dtype
    attention_block: int

    @nn.compact
    def __call__(self, x: jax.Array, cos: jax.Array, sin: jax.Array, segments: jax.Array) -> jax.Array:
        """x `[N, D]`, cos/sin `[N, dv]` float32, segments `[R, N/R]` int → `[N, D]`.

        The N patches are R rows of N/R (R = 1: the whole batch); attention never crosses a row or a segment and is
        block-sparse (`block_attention.segment_attention`): a row costs about the sum of its images' patches squared.
        """
        c = self.config
        qkv = layers.Einsum(
            "ND,DCnh->NCnh",
            (c.hidden_size, 3, c.num_heads, c.head_dim),
            ("vit_embed", "vit_qkv", "vit_heads", "vit_head_dim"),
            bias_axes=("vit_qkv", "vit_heads", "vit_head_dim"),
            kernel_init=_INIT,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            name="qkv",
        )(x)  # [N, 3, nv, dv]
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
        q = layers.apply_rope(q, cos[:, None], sin[:, None]).astype(self.dtype)
        k = layers.apply_rope(k, cos[:, None], sin[:, None]).astype(self.dtype)
        rows = lambda a: a.reshape(*segments.shape, *a.shape[1:])  # [R, N/R, nv, dv]
        out = segment_attention(rows(q), rows(k), rows(v), segments, causal=False, block=self.attention_block)
        out = out.reshape(q.shape)  # [N, nv, dv]
        return layers.Einsum(
            "Nnh,nhD->ND",
            (c.num_heads, c.head_dim, c.hidden_size),
            ("vit_heads", "vit_head_dim", "vit_embed"),
            bias_axes=("vit_embed",),
            kernel_init=_INIT,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            name="proj",
        )(out)


class _Mlp(nn.Module):
    config: VisionConfig
    dtype: jnp.dtype
    param_dtype: jnp.dtype

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """`[N, D]` → fc1 → tanh-GELU → fc2 → `[N, D]`."""
        c = self.config
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        h = nn.Dense(
            c.intermediate_size,
            kernel_init=_dense_init(("vit_embed", "vit_mlp")),
            bias_init=_bias_init(("vit_mlp",)),
            name="fc1",
            **kw,
        )(x)
        h = _ACTIVATIONS[c.hidden_act](h)
        return nn.Dense(
            c.hidden_size,
            kernel_init=_dense_init(("vit_mlp", "vit_embed")),
            bias_init=_bias_init(("vit_embed",)),
            name="fc2",
            **kw,
        )(h)


def _token_axes(segments: jax.Array) -> tuple[str, str]:
    """Logical axes of a flattened patch activation `[N, D]` (or merged `[M, O]`) given its `segments` `[R, N/R]`.

    Patches packed per row (R > 1) are row-major, so their flat axis is sharded with the rows over the batch axes
    (each shard holds whole rows: `sharding.batch_shardings` makes R divide the batch shard count), and every device
    runs the tower on its own rows only. One patch list of all images (R = 1) is replicated (`vit_tokens`).
    """
    return ("batch" if segments.shape[0] > 1 else "vit_tokens", "act_embed")


class _Block(nn.Module):
    """Pre-norm ViT block: `x + attn(norm1(x))`, then `x + mlp(norm2(x))`."""

    config: VisionConfig
    dtype: jnp.dtype
    param_dtype: jnp.dtype
    attention_block: int

    @nn.compact
    def __call__(self, x: jax.Array, cos: jax.Array, sin: jax.Array, segments: jax.Array) -> jax.Array:
        kw = dict(config=self.config, dtype=self.dtype, param_dtype=self.param_dtype)
        eps = self.config.layer_norm_eps
        attn = _Attention(attention_block=self.attention_block, name="attn", **kw)
        x = x + attn(layers.LayerNorm(eps, name="norm1")(x), cos, sin, segments)
        x = x + _Mlp(name="mlp", **kw)(layers.LayerNorm(eps, name="norm2")(x))
        return nn.with_logical_constraint(x, _token_axes(segments))


def _scan_body(block: _Block, carry: tuple[jax.Array, jax.Array], layer: jax.Array, cos, sin, segments, ds_layers):
    """One scan step: run block `layer`, and keep its output in DeepStack slot k where ds_layers[k] == layer."""
    x, ds = carry  # [N, D], [K, N, D]
    x = block(x, cos, sin, segments)
    hit = jnp.asarray(ds_layers, jnp.int32) == layer  # [K]
    return (x, jnp.where(hit[:, None, None], x[None], ds)), None


class _PatchMerger(nn.Module):
    """LayerNorm, group each 2x2 block's patches into one `[m*m*D]` row, fc1 → erf-GELU → fc2.

    `postshuffle=False` (final merger) normalises each patch over D before grouping; `True` (DeepStack mergers)
    normalises the grouped row over m*m*D.
    """

    config: VisionConfig
    postshuffle: bool
    dtype: jnp.dtype
    param_dtype: jnp.dtype

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """`[N, D]` → `[M, O]`."""
        c = self.config
        width = c.hidden_size * c.merge_unit
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        norm = layers.LayerNorm(c.layer_norm_eps, name="norm")
        x = norm(x.reshape(-1, width)) if self.postshuffle else norm(x).reshape(-1, width)
        x = nn.Dense(
            width,
            kernel_init=_dense_init(("vit_merge", "vit_mlp")),
            bias_init=_bias_init(("vit_mlp",)),
            name="fc1",
            **kw,
        )(x)
        x = jax.nn.gelu(x, approximate=False)
        return nn.Dense(
            c.out_hidden_size,
            kernel_init=_dense_init(("vit_mlp", "embed")),
            bias_init=_bias_init(("embed",)),
            name="fc2",
            **kw,
        )(x)


def _row_segments(inputs: dict[str, jax.Array]) -> jax.Array:
    """The patches' segment ids as rows `[R, N/R]`: one row for a single patch list, else one per packed row."""
    segments = inputs["segment_ids"]
    return segments[None] if segments.ndim == 1 else segments


class VisionTower(nn.Module):
    """The Qwen3-VL vision tower; instantiated as `visual/` and, in SpatialPoint, `depth_visual/`.

    `apply({"params": p}, inputs)` → (merged `[M, O]`, deepstack `[K, M, O]`);
    `apply({"params": p}, inputs, method="hidden_states")` → (last block output `[N, D]`, DeepStack block outputs
    `[K, N, D]`). `inputs` is the dict of `vision_layout.vision_inputs` with `pixel_values`.
    """

    config: ModelConfig

    def setup(self) -> None:
        v, rt = self.config.vision, self.config.runtime
        if v.hidden_act not in _ACTIVATIONS:
            raise ValueError(f"vision_config.hidden_act = {v.hidden_act!r}; supported: {sorted(_ACTIVATIONS)}")
        self._dtype = jnp.dtype(rt.dtype)
        self._param_dtype = jnp.dtype(rt.param_dtype)
        kw = dict(dtype=self._dtype, param_dtype=self._param_dtype)
        self.patch_embed = nn.Dense(
            v.hidden_size,
            kernel_init=_dense_init(("vit_patch", "vit_embed")),
            bias_init=_bias_init(("vit_embed",)),
            **kw,
        )
        self.pos_embed = nn.Embed(
            v.num_position_embeddings,
            v.hidden_size,
            embedding_init=nn.with_logical_partitioning(
                _POSITION_INITS[rt.vision_position_init], ("vit_pos", "vit_embed")
            ),
            dtype=jnp.float32,  # the bilinear sum is done in float32 (docs/qwen3vl.md)
            param_dtype=self._param_dtype,
        )
        block_kw = dict(attention_block=rt.attention_block, **kw)
        self.blocks = layers.remat(_Block, rt.remat_policy, prevent_cse=False)(v, name="blocks", **block_kw)
        self.merger = _PatchMerger(v, postshuffle=False, **kw)
        if v.deepstack_visual_indexes:
            merger_stack = nn.vmap(
                _PatchMerger,
                variable_axes={"params": 0},
                split_rngs={"params": True},
                in_axes=0,
                out_axes=0,
                metadata_params={nn.PARTITION_NAME: "deepstack"},
            )
            self.deepstack_mergers = merger_stack(v, postshuffle=True, **kw)

    def _rope(self, positions: jax.Array) -> tuple[jax.Array, jax.Array]:
        """positions `[N, 2]` (row, col) → cos, sin `[N, dv]` float32: angles `[rows | cols | rows | cols]`."""
        v = self.config.vision
        half = v.head_dim // 2
        inv_freq = 1.0 / (v.rope_theta ** (jnp.arange(0, half, 2, dtype=jnp.float32) / half))  # [dv/4]
        angles = positions.astype(jnp.float32)[:, :, None] * inv_freq  # [N, 2, dv/4]
        angles = angles.reshape(positions.shape[0], half)
        angles = jnp.concatenate([angles, angles], axis=-1)
        return jnp.cos(angles), jnp.sin(angles)

    def _run_blocks(
        self, x: jax.Array, cos: jax.Array, sin: jax.Array, segments: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        v, rt = self.config.vision, self.config.runtime
        ds_layers = v.deepstack_visual_indexes
        ds = jnp.zeros((len(ds_layers), *x.shape), x.dtype)
        if rt.scan_layers or self.is_initializing():
            scan = nn.scan(
                lambda block, carry, layer, cos, sin, seg: _scan_body(block, carry, layer, cos, sin, seg, ds_layers),
                variable_axes={"params": 0},
                split_rngs={"params": True},
                in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast),
                length=v.depth,
                metadata_params={nn.PARTITION_NAME: "layers"},
            )
            (x, ds), _ = scan(self.blocks, (x, ds), jnp.arange(v.depth), cos, sin, segments)
            return x, ds
        # Unscanned: the same body over slices of the stacked tree; prevent_cse keeps XLA from merging the remat
        # recomputation away outside a loop.
        block = layers.remat(_Block, rt.remat_policy, prevent_cse=True)(
            v, dtype=self._dtype, param_dtype=self._param_dtype, attention_block=rt.attention_block, parent=None
        )
        (x, ds), _ = layers.unrolled_scan(
            block,
            nn.meta.unbox(self.variables["params"]["blocks"]),
            (x, ds),
            jnp.arange(v.depth),
            cos,
            sin,
            segments,
            method=lambda blk, carry, layer, cos, sin, seg: _scan_body(blk, carry, layer, cos, sin, seg, ds_layers),
        )
        return x, ds

    def hidden_states(self, inputs: dict[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
        """→ (last block output `[N, D]`, outputs of blocks `deepstack_visual_indexes` `[K, N, D]`)."""
        segments = _row_segments(inputs)
        lead = inputs["segment_ids"].ndim
        flat = lambda a: a.reshape(-1, *a.shape[lead:])  # [R, P, ...] -> [R·P, ...]
        pixels = inputs["pixel_values"]  # [N, C*Tp*p*p] or [R, P, C*Tp*p*p]
        patch_dim = self.config.vision.patch_dim
        if pixels.shape != (*inputs["segment_ids"].shape, patch_dim):
            rows = "R, P" if lead == 2 else "N"
            raise ValueError(f"pixel_values: shape {pixels.shape}, expected [{rows}, {patch_dim}] like segment_ids")
        x = self.patch_embed(flat(pixels).astype(self._dtype))  # [N, D]
        taps = self.pos_embed(flat(inputs["pos_embed_index"]))  # [N, 4, D] float32
        pos = jnp.einsum("ntd,nt->nd", taps, flat(inputs["pos_embed_weight"]).astype(jnp.float32))
        x = nn.with_logical_constraint(x + pos.astype(self._dtype), _token_axes(segments))
        cos, sin = self._rope(flat(inputs["positions"]))
        return self._run_blocks(x, cos, sin, segments)

    def __call__(self, inputs: dict[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
        """→ (final merger output `[M, O]`, DeepStack merger outputs `[K, M, O]`)."""
        x, ds = self.hidden_states(inputs)
        axes = _token_axes(_row_segments(inputs))
        merged = nn.with_logical_constraint(self.merger(x), axes)
        if not self.config.vision.deepstack_visual_indexes:
            return merged, jnp.zeros((0, *merged.shape), merged.dtype)
        return merged, nn.with_logical_constraint(self.deepstack_mergers(ds), ("deepstack", *axes))
