"""Segment-aware block-sparse attention: a packed row costs about what its samples cost, not its full length squared.

`segment_attention(q, k, v, segment_ids, causal=..., block=...)` is exact softmax attention within segments (a query
sees the keys of its own segment, and with `causal` only those not after it). The sequence is cut into blocks of
`block` slots. Query block i needs the key blocks first[i] .. last[i]: from the block where the segment of its first
query starts to the block where the segment of its last query ends (causal: block i itself). Step d of a loop
gathers key block first[i] + d for every query block at once (masked past last[i]), for as many steps as the widest
query block needs. Those ranges come from the segment ids on device, so a batch of short samples takes a few steps,
a row of one long sample all of them, and nothing recompiles (a `while` loop with a data-dependent trip count, as in
the chunked loss). An unpacked batch is the one-segment case of the same code.

Flash-attention style (the idea of splash attention's block skipping, with the block mask taken from segment ids
instead of a static mask; plain jax, no Pallas): an online softmax over the steps in float32, and a `custom_vjp`
whose backward recomputes the scores per step from the saved log-sum-exp, so no `[T, S]` score tensor is ever
held, in the forward or for the backward.

Padding (segment id <= 0) attends to its own slot only: its outputs are never read, and a long padding tail then
costs one block per query block instead of its length squared.

Einsum letters: B batch, I blocks, T query slot in a block, S key slot in a block, K kv heads, G query heads per kv
head (query head n = k·G + g), H head dim.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

Array = jax.Array


def _blocks(x: Array, nb: int, block: int) -> Array:
    """[B, L, ...] → [B, nb, block, ...], zero-padded at the end to nb·block slots."""
    pad = nb * block - x.shape[1]
    x = jnp.pad(x, [(0, 0), (0, pad)] + [(0, 0)] * (x.ndim - 2))
    return x.reshape(x.shape[0], nb, block, *x.shape[2:])


def key_blocks(segment_ids: Array, causal: bool, block: int) -> tuple[Array, Array, Array]:
    """The key blocks the query blocks of `segment_ids` [B, L] need: first, last [B, I] int32 and the number of
    loop steps [] int32 (the widest query block's last - first + 1).

    A real token needs its segment's first slot .. its last slot (causal: itself); padding only itself. Segments need
    not be contiguous (the range then covers the gap); ids above L share one range, which only widens it.
    """
    b, length = segment_ids.shape
    nb = -(-length // block)
    pos = jnp.arange(length, dtype=jnp.int32)
    ids = jnp.clip(segment_ids, 0, length).astype(jnp.int32)
    real = segment_ids > 0
    first = jax.vmap(lambda s: jax.ops.segment_min(pos, s, num_segments=length + 1))(ids)
    lo = jnp.where(real, jnp.take_along_axis(first, ids, axis=1), pos)
    if causal:
        hi = jnp.broadcast_to(pos, (b, length))
    else:
        last = jax.vmap(lambda s: jax.ops.segment_max(pos, s, num_segments=length + 1))(ids)
        hi = jnp.where(real, jnp.take_along_axis(last, ids, axis=1), pos)
    pad = nb * block - length  # trailing slots of the last block: their own block only
    lo = jnp.pad(lo, ((0, 0), (0, pad)), constant_values=length).reshape(b, nb, block).min(-1) // block
    hi = jnp.pad(hi, ((0, 0), (0, pad))).reshape(b, nb, block).max(-1) // block
    return lo.astype(jnp.int32), hi.astype(jnp.int32), (jnp.max(hi - lo) + 1).astype(jnp.int32)


def _allowed(q_seg: Array, k_seg: Array, q_pos: Array, k_pos: Array, causal: bool) -> Array:
    """[B, I, T], [B, I, S] segments and slots → [B, I, 1, 1, T, S] bool (the module docstring's rule)."""
    same = q_seg[..., :, None] == k_seg[..., None, :]
    own = q_pos[..., :, None] == k_pos[..., None, :]
    ok = same & ((q_seg > 0)[..., :, None] | own)
    if causal:
        ok = ok & (k_pos[..., None, :] <= q_pos[..., :, None])
    return ok[:, :, None, None]


class _Layout:
    """Blocked views of one call's inputs: queries [B, I, T, K, G, H], keys / values [B, I, S, K, H], the segments
    and slots of each block, and the key blocks each query block needs."""

    def __init__(self, q: Array, k: Array, v: Array, segment_ids: Array, causal: bool, block: int):
        b, length, n, h = q.shape
        kv = k.shape[2]
        self.shape, self.block, self.causal = q.shape, block, causal
        self.nb = nb = -(-length // block)
        self.q = _blocks(q, nb, block).reshape(b, nb, block, kv, n // kv, h)
        self.k, self.v = _blocks(k, nb, block), _blocks(v, nb, block)
        self.seg = _blocks(segment_ids.astype(jnp.int32), nb, block)  # block padding: segment 0, i.e. padding
        self.pos = jnp.broadcast_to(jnp.arange(nb * block, dtype=jnp.int32).reshape(1, nb, block), self.seg.shape)
        self.first, self.last, self.steps = key_blocks(segment_ids, causal, block)
        self.scale = h**-0.5

    def step(self, d: Array) -> tuple[Array, Array, Array, Array]:
        """Step d: the key block first[i] + d of every query block i (clamped; masked past last[i]) — its index
        [B, I], keys, values, and the scaled float32 scores [B, I, K, G, T, S] with the mask applied (-inf)."""
        j = jnp.minimum(self.first + d, self.nb - 1)
        take = lambda x: jnp.take_along_axis(x, j.reshape(*j.shape, *([1] * (x.ndim - 2))), axis=1)
        k, v, k_seg, k_pos = take(self.k), take(self.v), take(self.seg), take(self.pos)
        ok = _allowed(self.seg, k_seg, self.pos, k_pos, self.causal)
        ok = ok & (self.first + d <= self.last)[:, :, None, None, None, None]
        s = jnp.einsum("bitkgh,biskh->bikgts", self.q, k, preferred_element_type=jnp.float32) * self.scale
        return j, k, v, jnp.where(ok, s, -jnp.inf)

    def unblock(self, x: Array) -> Array:
        """[B, I, T, K, G, H] → [B, L, N, H]."""
        b, length, n, h = self.shape
        return x.reshape(b, self.nb * self.block, n, h)[:, :length]


def _loop(lay: _Layout, body, init):
    """`body(d, carry)` for the steps d = 0 .. lay.steps - 1. A row of one block always takes exactly one step: it is
    then called once, outside a `while` loop, so XLA fuses it with what surrounds it (an unpacked short row's
    attention is then plain dense attention)."""
    if lay.nb == 1:
        return body(jnp.int32(0), init)
    return jax.lax.fori_loop(0, lay.steps, body, init)


def _forward(q, k, v, segment_ids, causal, block):
    lay = _Layout(q, k, v, segment_ids, causal, block)
    b, nb, t, kv, g, h = lay.q.shape
    stat = jnp.zeros((b, nb, kv, g, t), jnp.float32)

    def body(d, carry):
        m, total, acc = carry
        _, _, vd, s = lay.step(d)
        m_new = jnp.maximum(m, s.max(-1))
        m_safe = jnp.where(jnp.isfinite(m_new), m_new, 0.0)  # no key seen yet: keep exp() away from inf - inf
        p = jnp.exp(s - m_safe[..., None])
        alpha = jnp.exp(m - m_safe)
        pv = jnp.einsum("bikgts,biskh->bikgth", p.astype(vd.dtype), vd, preferred_element_type=jnp.float32)
        return m_new, total * alpha + p.sum(-1), acc * alpha[..., None] + pv

    init = (stat - jnp.inf, stat, jnp.zeros((b, nb, kv, g, t, h), jnp.float32))
    m, total, acc = _loop(lay, body, init)  # every query sees itself: total > 0
    out = (acc / total[..., None]).transpose(0, 1, 4, 2, 3, 5)  # [B, I, T, K, G, H]
    return lay.unblock(out).astype(q.dtype), m + jnp.log(total)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _attention(q: Array, k: Array, v: Array, segment_ids: Array, causal: bool, block: int) -> Array:
    return _forward(q, k, v, segment_ids, causal, block)[0]


def _attention_fwd(q, k, v, segment_ids, causal, block):
    out, lse = _forward(q, k, v, segment_ids, causal, block)
    return out, (q, k, v, segment_ids, out, lse)


def _attention_bwd(causal, block, residuals, d_out):
    q, k, v, segment_ids, out, lse = residuals
    lay = _Layout(q, k, v, segment_ids, causal, block)
    b, nb, t, kv, g, h = lay.q.shape
    do = _blocks(d_out, nb, block).reshape(lay.q.shape)  # [B, I, T, K, G, H]
    o = _blocks(out, nb, block).reshape(lay.q.shape)
    delta = jnp.sum(do.astype(jnp.float32) * o.astype(jnp.float32), -1).transpose(0, 1, 3, 4, 2)  # [B, I, K, G, T]
    rows = jnp.arange(b)[:, None]

    def body(d, carry):
        dq, dk, dv = carry
        j, kd, vd, s = lay.step(d)
        p = jnp.exp(s - lse[..., None])  # the forward's softmax, recomputed (0 where masked)
        dp = jnp.einsum("bitkgh,biskh->bikgts", do, vd, preferred_element_type=jnp.float32)
        ds = p * (dp - delta[..., None]) * lay.scale
        dq = dq + jnp.einsum("bikgts,biskh->bitkgh", ds.astype(kd.dtype), kd, preferred_element_type=jnp.float32)
        dk_d = jnp.einsum("bikgts,bitkgh->biskh", ds.astype(lay.q.dtype), lay.q, preferred_element_type=jnp.float32)
        dv_d = jnp.einsum("bikgts,bitkgh->biskh", p.astype(do.dtype), do, preferred_element_type=jnp.float32)
        return dq, dk.at[rows, j].add(dk_d), dv.at[rows, j].add(dv_d)  # several query blocks may share key block j

    zeros = jnp.zeros(lay.k.shape, jnp.float32)
    dq, dk, dv = _loop(lay, body, (jnp.zeros(lay.q.shape, jnp.float32), zeros, zeros))
    unblock_kv = lambda x, like: x.reshape(b, nb * block, kv, h)[:, : like.shape[1]].astype(like.dtype)
    return lay.unblock(dq).astype(q.dtype), unblock_kv(dk, k), unblock_kv(dv, v), None


_attention.defvjp(_attention_fwd, _attention_bwd)


def segment_attention(q: Array, k: Array, v: Array, segment_ids: Array, *, causal: bool, block: int) -> Array:
    """Softmax attention within segments, scale H^-0.5, float32 softmax, grouped-query when K < N.

    Args:
      q: `[B, L, N, H]`; k, v: `[B, L, K, H]` (self-attention: keys at the queries' slots), N a multiple of K.
      segment_ids: `[B, L]` int; > 0 a segment, <= 0 padding (attends to itself only).
      causal: a query also never sees a later slot. block: slots per block (L is padded to a multiple; a row of at
        most `block` slots is one block of its own length).

    Returns:
      `[B, L, N, H]` in the dtype of `q`; differentiable w.r.t. q, k, v.
    """
    if k.shape != v.shape or k.shape[:2] != q.shape[:2] or q.shape[2] % k.shape[2]:
        raise ValueError(f"segment_attention: q {q.shape}, k {k.shape}, v {v.shape}")
    if segment_ids.shape != q.shape[:2]:
        raise ValueError(f"segment_attention: segment_ids {segment_ids.shape}, expected {q.shape[:2]}")
    return _attention(q, k, v, segment_ids, causal, min(block, q.shape[1]))  # a shorter row is one block
