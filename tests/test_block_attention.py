"""Segment-aware block-sparse attention (models/block_attention.py): exact against dense masked attention, forward
and gradients, and it skips the blocks no segment needs (the reason it exists)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sp_jax.models import block_attention, layers

B, L, N, K, H = 2, 37, 4, 2, 8  # L not a multiple of any block; grouped-query heads


def segments():
    seg = np.zeros((B, L), np.int32)
    seg[0, :10], seg[0, 10:12], seg[0, 12:30] = 1, 2, 3  # a packed row and its padding tail
    seg[1, :33] = 1  # an unpacked row: one segment, right padding
    return jnp.asarray(seg)


def dense(q, k, v, seg, causal):
    """The rule on the full [L, L] mask: same segment (and not later); padding sees only its own slot."""
    own = jnp.eye(L, dtype=bool)[None, None]
    mask = layers.segment_mask(seg, seg) & ((seg > 0)[:, None, :, None] | own)
    if causal:
        mask = mask & layers.causal_mask(jnp.arange(L)[None], jnp.arange(L)[None])
    return layers.attention(q, k, v, mask)


@pytest.fixture(scope="module")
def qkv():
    rng = np.random.default_rng(0)
    normal = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)
    return normal(B, L, N, H), normal(B, L, K, H), normal(B, L, K, H), normal(B, L, N, H)


@pytest.mark.parametrize("causal", [True, False])
@pytest.mark.parametrize("block", [4, 16, 64])  # 64 > L: one block of L slots
def test_equals_dense_masked_attention_and_its_gradients(qkv, causal, block):
    q, k, v, w = qkv
    seg = segments()
    sparse = lambda q, k, v: block_attention.segment_attention(q, k, v, seg, causal=causal, block=block)
    reference = lambda q, k, v: dense(q, k, v, seg, causal)
    np.testing.assert_allclose(jax.jit(sparse)(q, k, v), reference(q, k, v), atol=2e-6)
    loss = lambda f: lambda q, k, v: jnp.sum(f(q, k, v) * w)
    got = jax.jit(jax.grad(loss(sparse), argnums=(0, 1, 2)))(q, k, v)
    want = jax.grad(loss(reference), argnums=(0, 1, 2))(q, k, v)
    for g, r in zip(got, want, strict=True):
        np.testing.assert_allclose(g, r, atol=2e-6 * float(jnp.abs(r).max()))


def test_non_contiguous_segments_stay_exact(qkv):
    q, k, v, _ = qkv
    seg = np.ones((B, L), np.int32)
    seg[:, 5:20] = 2  # segment 1 on both sides of segment 2
    seg = jnp.asarray(seg)
    got = block_attention.segment_attention(q, k, v, seg, causal=False, block=4)
    np.testing.assert_allclose(got, dense(q, k, v, seg, False), atol=2e-6)


def test_only_the_key_blocks_the_segments_need_are_visited():
    """Short segments: a few loop steps, not one per key block; one segment per row: all of them (dense)."""
    steps = lambda seg, causal, block: int(block_attention.key_blocks(jnp.asarray(seg)[None], causal, block)[2])
    short = np.repeat(np.arange(1, 9), 16)  # [128]: 8 samples of 16 slots
    assert steps(short, True, 16) == 1 and steps(short, True, 32) == 1 and steps(short, False, 8) == 2
    assert steps(np.ones(128, np.int32), True, 16) == 8
    assert steps(np.r_[np.ones(20), np.zeros(108)].astype(np.int32), False, 16) == 2  # padding: its own block
    first, last, _ = block_attention.key_blocks(jnp.asarray(short)[None], False, 8)  # a sample spans two blocks
    assert first.tolist() == [[0, 0, 2, 2, 4, 4, 6, 6, 8, 8, 10, 10, 12, 12, 14, 14]]
    assert last.tolist() == [[1, 1, 3, 3, 5, 5, 7, 7, 9, 9, 11, 11, 13, 13, 15, 15]]


def test_a_row_of_one_block_is_dense_attention_without_a_loop(qkv):
    """A row that fits one block always takes one step: it runs outside a `while` loop (so XLA fuses it), forward
    and backward; a row of several blocks loops."""
    q, k, v, _ = qkv
    seg = segments()

    def program(block):
        f = lambda q, k, v: block_attention.segment_attention(q, k, v, seg, causal=True, block=block).sum()
        return jax.jit(jax.grad(f, argnums=(0, 1, 2))).lower(q, k, v).as_text()

    assert "while" not in program(64) and "while" in program(16)
