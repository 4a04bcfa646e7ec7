"""Qwen3 text decoder (HF `Qwen3VLTextModel`): q/k RMSNorm, GQA, interleaved M-RoPE, SwiGLU, a KV cache.

Einsum letters: B batch, T query length, S key / cache length, D embed, N heads, K kv heads, H head_dim, F mlp,
L layers, V vocab.

The layer stack is one `nn.scan` over `layers/` (leading `layers` axis on every parameter). With
`runtime.scan_layers=False` the same stacked tree is sliced and applied layer by layer in Python (initialisation
always goes through the scan, so the tree never depends on the flag).

Attention follows segment ids [B, T] (the batch's `attention_mask`: 0 = padding, >0 = segment): a query sees keys
of its own segment that are not padding and not in its future. Without a cache (training, evaluation losses, any
packed batch) that is `block_attention.segment_attention`: block-sparse, so a packed row of short samples costs about
the sum of its samples' squared lengths, not T². With a `KVCache`, the new tokens are written at `cache.index` and
attend densely over the whole cache (valid slots only, `decoder_mask`), so one code path serves prefill and decoding;
generation rows hold one sample each.

DeepStack (`deepstack=(rows, features)`): `features[k]` [Nv, D] is added to the output of layer k (k < K) at the
flattened (B*T) rows `rows` [Nv]; rows >= B*T (padded visual features) are dropped.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from sp_jax.models.block_attention import segment_attention
from sp_jax.models.config import ModelConfig, TextConfig
from sp_jax.models.layers import (
    Einsum,
    RMSNorm,
    apply_rope,
    attention,
    causal_mask,
    remat,
    segment_mask,
    unrolled_scan,
)

Array = jax.Array
_INIT = nn.initializers.normal(0.02)  # HF initializer_range


class KVCache(flax.struct.PyTreeNode):
    """Per-layer keys and values of a static maximum length S; the layers axis leads so the cache scans with them.

    `k` and `v` are either stacked, `[L, B, S, K, H]`, or one buffer per layer, tuples of L `[B, S, K, H]` arrays
    (`per_layer`): what the decode loop carries, so that a step writes each layer's new slot in place and attention
    reads the layer's buffer whole (slicing a stacked cache copies one layer in and out at every step).
    """

    k: Array | tuple[Array, ...]  # [L, B, S, K, H], or L x [B, S, K, H]
    v: Array | tuple[Array, ...]  # as k
    segment_ids: Array  # [B, S] int32; 0 = empty slot or padding
    index: Array  # [] int32, the next slot to write

    @classmethod
    def init(cls, config: ModelConfig, batch_size: int, max_length: int, dtype: Any = jnp.float32) -> KVCache:
        t = config.text
        shape = (t.num_hidden_layers, batch_size, max_length, t.num_key_value_heads, t.head_dim)
        return cls(
            k=jnp.zeros(shape, dtype),
            v=jnp.zeros(shape, dtype),
            segment_ids=jnp.zeros((batch_size, max_length), jnp.int32),
            index=jnp.zeros((), jnp.int32),
        )

    @property
    def is_per_layer(self) -> bool:
        return isinstance(self.k, tuple)

    def per_layer(self) -> KVCache:
        """The same cache with one buffer per layer (a copy of each layer, once)."""
        if self.is_per_layer:
            return self
        return self.replace(k=tuple(self.k), v=tuple(self.v))


def split_layers(layers: Any, num_layers: int) -> tuple[Any, ...]:
    """The stacked `layers/` parameter tree (leading `layers` axis) → a tuple of `num_layers` per-layer trees.

    For decoding: with every layer's weights in buffers of their own, the decode loop reads them in place, where a
    slice of the stacked tree is copied at every step (XLA:CPU hands a matmul whole buffers). `TextDecoder` accepts
    `layers/` in either form when it runs over a per-layer cache.
    """
    return tuple(jax.tree.map(lambda a, i=i: a[i], layers) for i in range(num_layers))


def _dtype(config: ModelConfig) -> jnp.dtype:
    return jnp.dtype(config.runtime.dtype)


def _proj(config: ModelConfig, name: str, eqn: str, shape: tuple[int, ...], axes: tuple[str, ...]) -> Einsum:
    """A bias-free decoder projection (Qwen3 has `attention_bias=False`)."""
    pdt = jnp.dtype(config.runtime.param_dtype)
    return Einsum(eqn, shape, axes, kernel_init=_INIT, dtype=_dtype(config), param_dtype=pdt, name=name)


def mrope(positions: Array, config: TextConfig) -> tuple[Array, Array]:
    """Interleaved M-RoPE tables: positions [3, B, T] (T, H, W ids) → cos, sin [B, T, H] float32.

    Frequency j (of H/2) rotates with the H id when j % 3 == 1 and j < 3 * section[1], with the W id when j % 3 == 2
    and j < 3 * section[2], with the T id otherwise (HF `recomposition_frequencies`); the half is then duplicated.
    """
    hd = config.head_dim
    inv_freq = 1.0 / (np.float32(config.rope_theta) ** (np.arange(0, hd, 2, dtype=np.float32) / np.float32(hd)))
    axis = np.zeros(hd // 2, np.int32)
    for a in (1, 2):
        axis[a : 3 * config.mrope_section[a] : 3] = a
    freqs = positions.astype(jnp.float32)[..., None] * jnp.asarray(inv_freq, jnp.float32)  # [3, B, T, H/2]
    freqs = jnp.take_along_axis(freqs, jnp.asarray(axis)[None, None, None, :], axis=0)[0]
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb), jnp.sin(emb)


def _rope(x: Array, cos: Array, sin: Array) -> Array:
    """x [B, T, N, H], cos/sin [B, T, H]; applied in x's dtype, as HF does."""
    return apply_rope(x, cos[:, :, None, :].astype(x.dtype), sin[:, :, None, :].astype(x.dtype))


def decoder_mask(q_segments: Array, kv_segments: Array, q_slots: Array, kv_slots: Array) -> Array:
    """[B, 1, T, S] bool: same segment and key slot not after the query slot ([B, T], [B, S], [T], [S]).

    Padding (segment 0) only meets padding, so real tokens never see it and every row keeps at least one key.
    """
    return segment_mask(q_segments, kv_segments) & causal_mask(q_slots[None], kv_slots[None])


class _Attention(nn.Module):
    config: ModelConfig

    @nn.compact
    def __call__(
        self,
        x: Array,
        rope: tuple[Array, Array],
        attend: dict[str, Array],
        layer_cache: tuple[Array, Array] | None,
        index: Array,
    ) -> tuple[Array, tuple[Array, Array] | None]:
        """`attend`: `{"segments": [B, T]}` (block-sparse, no cache) or `{"mask": [B, 1, T, S]}` (dense, the cache)."""
        t, dtype = self.config.text, _dtype(self.config)
        d, n, k, h = t.hidden_size, t.num_attention_heads, t.num_key_value_heads, t.head_dim
        proj = lambda name, eqn, shape, axes: _proj(self.config, name, eqn, shape, axes)
        q = proj("q_proj", "BTD,DNH->BTNH", (d, n, h), ("embed", "heads", "head_dim"))(x)
        key = proj("k_proj", "BTD,DKH->BTKH", (d, k, h), ("embed", "kv_heads", "head_dim"))(x)
        value = proj("v_proj", "BTD,DKH->BTKH", (d, k, h), ("embed", "kv_heads", "head_dim"))(x)
        q = _rope(RMSNorm(t.rms_norm_eps, name="q_norm")(q), *rope)
        key = _rope(RMSNorm(t.rms_norm_eps, name="k_norm")(key), *rope)
        if layer_cache is not None:
            # Write the new keys/values at `index` and attend over the whole (masked) cache.
            ck, cv = layer_cache
            key = jax.lax.dynamic_update_slice_in_dim(ck, key.astype(ck.dtype), index, axis=1)
            value = jax.lax.dynamic_update_slice_in_dim(cv, value.astype(cv.dtype), index, axis=1)
            layer_cache = (key, value)
        if "mask" in attend:
            out = attention(q, key.astype(dtype), value.astype(dtype), attend["mask"])
        else:
            out = segment_attention(
                q,
                key.astype(dtype),
                value.astype(dtype),
                attend["segments"],
                causal=True,
                block=self.config.runtime.attention_block,
            )
        out = nn.with_logical_constraint(out, ("batch", "length", "act_heads", None))
        return proj("o_proj", "BTNH,NHD->BTD", (n, h, d), ("heads", "head_dim", "embed"))(out), layer_cache


class _Mlp(nn.Module):
    config: ModelConfig

    @nn.compact
    def __call__(self, x: Array) -> Array:
        t = self.config.text
        d, f = t.hidden_size, t.intermediate_size
        proj = lambda name, eqn, shape, axes: _proj(self.config, name, eqn, shape, axes)
        gate = proj("gate_proj", "BTD,DF->BTF", (d, f), ("embed", "mlp"))(x)
        up = proj("up_proj", "BTD,DF->BTF", (d, f), ("embed", "mlp"))(x)
        return proj("down_proj", "BTF,FD->BTD", (f, d), ("mlp", "embed"))(nn.silu(gate) * up)


class _DecoderLayer(nn.Module):
    """One pre-norm layer; the scan signature `(h, (layer index, layer cache), shared) -> (h, layer cache)`."""

    config: ModelConfig

    @nn.compact
    def __call__(self, h: Array, per_layer: tuple[Array, Any], shared: dict[str, Any]) -> tuple[Array, Any]:
        i, layer_cache = per_layer
        t = self.config.text
        attn, layer_cache = _Attention(self.config, name="self_attn")(
            RMSNorm(t.rms_norm_eps, name="input_layernorm")(h),
            shared["rope"],
            shared["attend"],
            layer_cache,
            shared["index"],
        )
        h = h + attn
        h = h + _Mlp(self.config, name="mlp")(RMSNorm(t.rms_norm_eps, name="post_attention_layernorm")(h))
        if shared["deepstack"] is not None:
            rows, feats = shared["deepstack"]  # [Nv], [K, Nv, D]
            b, n, d = h.shape
            # Layers >= K add an exact zero, which keeps one scanned body for every layer.
            add = feats[jnp.minimum(i, feats.shape[0] - 1)] * (i < feats.shape[0]).astype(feats.dtype)
            h = h.reshape(b * n, d).at[rows].add(add.astype(h.dtype), mode="drop").reshape(b, n, d)
        h = nn.with_logical_constraint(h, ("batch", "length", "act_embed"))
        return h, layer_cache


def _layer_class(config: ModelConfig) -> type[nn.Module]:
    # Inside nn.scan the loop already keeps XLA from merging the recomputation away.
    return remat(_DecoderLayer, config.runtime.remat_policy, prevent_cse=not config.runtime.scan_layers)


class TextDecoder(nn.Module):
    """`language_model/`: `embed(ids)`, `__call__(embeds, ...)` → final-norm hidden states, `attend(h)` (tied head)."""

    config: ModelConfig

    def setup(self) -> None:
        t, pdt = self.config.text, jnp.dtype(self.config.runtime.param_dtype)
        self.embed_tokens = nn.Embed(
            t.vocab_size,
            t.hidden_size,
            dtype=_dtype(self.config),
            param_dtype=pdt,
            embedding_init=nn.with_logical_partitioning(_INIT, ("vocab", "embed")),
        )
        self.layers = nn.scan(
            _layer_class(self.config),
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=(0, nn.broadcast),
            length=t.num_hidden_layers,
            metadata_params={nn.PARTITION_NAME: "layers"},
        )(self.config)
        self.norm = RMSNorm(t.rms_norm_eps)

    def embed(self, input_ids: Array) -> Array:
        """[B, T] int → [B, T, D] in the compute dtype."""
        return self.embed_tokens(input_ids)

    def attend(self, h: Array) -> Array:
        """Tied LM head: [B, T, D] → [B, T, V] = h @ embedding.T."""
        return self.embed_tokens.attend(h)

    def attend_vocab_major(self, h: Array) -> Array:
        """Tied LM head at one position per row, vocabulary-major: [B, D] → [V, B] = `embedding @ h.T`.

        Same products as `attend`, transposed. With the [V, D] table as the left operand and its [V, B] product left
        as it is, XLA:CPU runs a matrix-vector product at B = 1 (for `h @ embedding.T` it emits a loop over the
        transposed table) and its fast matrix product at B = 4-16; asked for [B, V], it folds the transpose into
        the product and picks a slower kernel (docs/performance.md, decode).
        """
        dtype = _dtype(self.config)
        return jnp.dot(self.embed_tokens.embedding.astype(dtype), h.astype(dtype).T)

    def __call__(
        self,
        embeds: Array,
        positions: Array,
        segment_ids: Array,
        deepstack: tuple[Array, Array] | None = None,
        cache: KVCache | None = None,
    ) -> tuple[Array, KVCache | None]:
        """embeds [B, T, D], positions [3, B, T], segment_ids [B, T] → (hidden [B, T, D] after the final norm, cache).

        Without a cache, attention is causal within segments over the T tokens (block-sparse). With one, the tokens are
        written at `cache.index` (slots index..index+T-1, which must fit in S) and the returned cache has `index + T`.
        """
        n = embeds.shape[1]
        if cache is None:
            attend, index, kv = {"segments": segment_ids}, jnp.zeros((), jnp.int32), None
        else:
            kv_segments = jax.lax.dynamic_update_slice_in_dim(
                cache.segment_ids, segment_ids.astype(jnp.int32), cache.index, axis=1
            )
            slots, kv_slots = jnp.arange(n, dtype=jnp.int32), jnp.arange(kv_segments.shape[1], dtype=jnp.int32)
            attend = {"mask": decoder_mask(segment_ids, kv_segments, cache.index + slots, kv_slots)}
            index, kv = cache.index, (cache.k, cache.v)
        shared = {"rope": mrope(positions, self.config.text), "attend": attend, "index": index, "deepstack": deepstack}
        layer_ids = jnp.arange(self.config.text.num_hidden_layers, dtype=jnp.int32)
        h = nn.with_logical_constraint(embeds, ("batch", "length", "act_embed"))
        if cache is not None and cache.is_per_layer:
            h, kv = self._per_layer(h, layer_ids, kv, shared)
        elif self.config.runtime.scan_layers or self.is_initializing():
            h, kv = self.layers(h, (layer_ids, kv), shared)
        else:
            h, kv = self._unrolled(h, layer_ids, kv, shared)
        if cache is not None:
            cache = KVCache(k=kv[0], v=kv[1], segment_ids=kv_segments, index=cache.index + n)
        return self.norm(h), cache

    def _unrolled(self, h: Array, layer_ids: Array, kv: Any, shared: dict[str, Any]) -> tuple[Array, Any]:
        """The scan's body applied layer by layer to slices of the same stacked `layers/` parameters."""
        layer = _layer_class(self.config)(self.config, parent=None)  # a detached copy, applied functionally
        return unrolled_scan(layer, self.variables["params"]["layers"], h, (layer_ids, kv), shared)

    def _per_layer(
        self, h: Array, layer_ids: Array, kv: tuple[tuple[Array, ...], tuple[Array, ...]], shared: dict[str, Any]
    ) -> tuple[Array, tuple[tuple[Array, ...], tuple[Array, ...]]]:
        """The layers one by one over a per-layer cache (`KVCache.per_layer`), each on its own weights: `layers/`
        as `split_layers` gives them, or the stacked tree (then sliced here, which copies)."""
        layer = _layer_class(self.config)(self.config, parent=None)
        params = self.variables["params"]["layers"]
        if not isinstance(params, tuple):
            params = split_layers(params, self.config.text.num_hidden_layers)
        keys, values = [], []
        for i, layer_params in enumerate(params):
            h, (k, v) = layer.apply({"params": layer_params}, h, (layer_ids[i], (kv[0][i], kv[1][i])), shared)
            keys.append(k)
            values.append(v)
        return h, (tuple(keys), tuple(values))
