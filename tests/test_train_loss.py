"""The chunked answer-only cross-entropy against a plain full-logits reference: values, gradients, skipped padding."""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from sp_jax.train import loss

# Compared with HF / PyTorch / float64 references at float32 tolerances (tests/conftest.py).
pytestmark = pytest.mark.highest_precision

B, T, H, V = 4, 10, 8, 50


def logits_fn(head, h):  # [C, H] -> [V, C], vocabulary-major as the model's head
    return jnp.einsum("ch,vh->vc", h, head["w"])


@pytest.fixture(scope="module")
def inputs():
    r = np.random.default_rng(0)
    hidden = jnp.asarray(r.normal(size=(B, T, H)), jnp.float32)
    w = jnp.asarray(r.normal(size=(V, H)), jnp.float32)
    mask = np.zeros((B, T), np.float32)
    mask[0, 5:9] = 1  # uneven answers; row 2 has none, row 1 a fractional weight
    mask[1, 2:3] = 0.5
    mask[3, 1:10] = 1
    targets = jnp.asarray(r.integers(0, V, (B, T)), jnp.int32)
    return hidden, w, jnp.asarray(mask), targets


def reference(w, hidden, mask, targets):
    logits = jnp.einsum("bth,vh->btv", hidden, w)
    ce = jax.nn.logsumexp(logits, -1) - jnp.take_along_axis(logits, targets[..., None], -1)[..., 0]
    correct = jnp.argmax(logits, -1) == targets
    return jnp.sum(ce * mask), jnp.sum(correct * mask)


def chunked(w, hidden, mask, targets, groups, chunk):
    rows, t, weights, counts = loss.supervised_rows(hidden, mask, targets, groups, chunk)
    return loss.chunked_cross_entropy(logits_fn, chunk, 0, None, {"w": w}, rows, t, weights, counts)


def test_supervised_rows_gathers_each_group_in_order(inputs):
    hidden, _, mask, targets = inputs
    rows, t, w, counts = loss.supervised_rows(hidden, mask, targets, groups=2, chunk=4)
    assert rows.shape == (2, 20, H) and counts.tolist() == [5, 9]  # (B/G)·T = 20 rows, a multiple of 4
    for g in range(2):
        m = np.asarray(mask[2 * g : 2 * g + 2]).reshape(-1)
        (idx,) = np.nonzero(m)
        np.testing.assert_array_equal(rows[g, : len(idx)], np.asarray(hidden[2 * g : 2 * g + 2]).reshape(-1, H)[idx])
        np.testing.assert_array_equal(t[g, : len(idx)], np.asarray(targets[2 * g : 2 * g + 2]).reshape(-1)[idx])
        np.testing.assert_array_equal(w[g], np.pad(m[idx], (0, 20 - len(idx))))
        assert not np.any(rows[g, len(idx) :])
    with pytest.raises(ValueError, match="batch 4 is not divisible into 3"):
        loss.supervised_rows(hidden, mask, targets, groups=3, chunk=4)


@pytest.mark.parametrize("groups, chunk", [(1, 64), (1, 4), (2, 3), (4, 2)])
def test_value_and_gradients_match_full_logits(inputs, groups, chunk):
    hidden, w, mask, targets = inputs
    ce_ref, correct_ref = reference(w, hidden, mask, targets)
    ce, correct = jax.jit(chunked, static_argnums=(4, 5))(w, hidden, mask, targets, groups, chunk)
    assert float(ce) == pytest.approx(float(ce_ref), rel=1e-6)
    assert float(correct) == float(correct_ref)
    g_ref = jax.grad(lambda *a: reference(*a, mask, targets)[0], argnums=(0, 1))(w, hidden)
    g = jax.jit(jax.grad(lambda *a: chunked(*a, mask, targets, groups, chunk)[0], argnums=(0, 1)))(w, hidden)
    for a, b in zip(g, g_ref, strict=True):
        np.testing.assert_allclose(a, b, atol=2e-6)


def test_frozen_head_gets_a_zero_gradient_and_rows_still_flow(inputs):
    hidden, w, mask, targets = inputs
    g_rows = jax.grad(lambda h: 3.0 * chunked(w, h, mask, targets, 2, 4)[0])(hidden)
    g_ref = jax.grad(lambda h: 3.0 * reference(w, h, mask, targets)[0])(hidden)
    np.testing.assert_allclose(g_rows, g_ref, rtol=1e-6, atol=2e-6)
    g_head = jax.grad(lambda w_: chunked(w_, jax.lax.stop_gradient(hidden), mask, targets, 2, 4)[0])(w)
    np.testing.assert_allclose(g_head, jax.grad(lambda w_: reference(w_, hidden, mask, targets)[0])(w), atol=2e-6)


def test_chunks_holding_only_padding_are_never_computed(inputs):
    hidden, w, mask, targets = inputs
    rows, t, weights, counts = loss.supervised_rows(hidden, mask, targets, groups=1, chunk=4)
    assert int(counts[0]) == 14  # 4 chunks used out of 10
    poisoned = rows.at[:, 16:].set(jnp.nan)  # a computed chunk would turn the sums (and gradients) into NaN
    ce, _ = loss.chunked_cross_entropy(logits_fn, 4, 0, None, {"w": w}, poisoned, t, weights, counts)
    assert float(ce) == pytest.approx(float(reference(w, hidden, mask, targets)[0]), rel=1e-6)
    g = jax.grad(lambda r: loss.chunked_cross_entropy(logits_fn, 4, 0, None, {"w": w}, r, t, weights, counts)[0])(
        poisoned
    )
    assert np.isfinite(np.asarray(g)).all() and not np.any(g[:, 14:])


def test_no_supervised_token_gives_zero(inputs):
    hidden, w, _, targets = inputs
    zeros = jnp.zeros((B, T))
    assert float(chunked(w, hidden, zeros, targets, 2, 4)[0]) == 0.0
    assert not np.any(jax.grad(lambda h: chunked(w, h, zeros, targets, 2, 4)[0])(hidden))


def _table_sized_zero_fills(jaxpr, shape: tuple[int, ...]) -> int:
    """Zero-filled arrays of `shape` (`broadcast_in_dim` of a scalar) made anywhere in `jaxpr`, its loops included."""
    found = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "broadcast_in_dim" and tuple(eqn.params["shape"]) == shape:
            found += 1
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            found += _table_sized_zero_fills(sub, shape)
    return found


def test_head_gradient_starts_from_the_first_chunk_not_a_zero_fill(inputs):
    """The per-group head-gradient sum is started by chunk 0: a zero-filled `[G, V, H]` accumulator would be one more
    write of the whole table, and one more addition to it, per micro-batch (the 4B head: 1.5 GB each)."""
    hidden, w, mask, targets = inputs
    rows, t, weights, counts = loss.supervised_rows(hidden, mask, targets, groups=2, chunk=4)
    ce = lambda w_: loss.chunked_cross_entropy(logits_fn, 4, 0, None, {"w": w_}, rows, t, weights, counts)[0]
    assert _table_sized_zero_fills(jax.make_jaxpr(jax.grad(ce))(w).jaxpr, (2, V, H)) == 0
    # the probe sees the row gradient's zero fill, so it does look inside the loss
    rows_ce = lambda r: loss.chunked_cross_entropy(logits_fn, 4, 0, None, {"w": w}, r, t, weights, counts)[0]
    assert _table_sized_zero_fills(jax.make_jaxpr(jax.grad(rows_ce))(rows).jaxpr, rows.shape) >= 1


def test_rows_not_a_multiple_of_the_chunk_are_refused(inputs):
    """`dynamic_slice` clamps a chunk that runs past the end, so a ragged last chunk would silently re-count rows."""
    hidden, w, mask, targets = inputs
    rows, t, weights, counts = loss.supervised_rows(hidden, mask, targets, groups=2, chunk=4)  # N = 20 rows
    with pytest.raises(ValueError, match="20 rows per shard group are not a multiple of the chunk 3"):
        loss.chunked_cross_entropy(logits_fn, 3, 0, None, {"w": w}, rows, t, weights, counts)
    with pytest.raises(ValueError, match="not a multiple of the chunk 3"):  # the gradient path checks too
        jax.grad(lambda r: loss.chunked_cross_entropy(logits_fn, 3, 0, None, {"w": w}, r, t, weights, counts)[0])(rows)


def test_bf16_hidden_states_get_bf16_gradients_through_a_bf16_model(inputs):
    """Under bf16 compute the hidden states are bf16: the loss's cotangent must keep that dtype, or the backward of the
    model that produced them mixes bf16 and f32 (the 4B config's train step failed to trace)."""
    hidden, w, mask, targets = inputs
    scale = jnp.ones((H,), jnp.float32)

    def total(scale, w):  # a bf16 layer (norm-like scale) in front of the loss, as the decoder's final norm is
        h = hidden.astype(jnp.bfloat16) * scale.astype(jnp.bfloat16)
        return chunked(w.astype(jnp.bfloat16), h, mask, targets, 1, 4)[0].astype(jnp.float32)

    g_scale, g_w = jax.jit(jax.grad(total, argnums=(0, 1)))(scale, w)
    want = jax.grad(lambda s, w: reference(w, hidden * s, mask, targets)[0], argnums=(0, 1))(scale, w)
    assert g_scale.dtype == jnp.float32 and g_w.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(g_w), np.asarray(want[1]), rtol=0.05, atol=0.05)
    np.testing.assert_allclose(np.asarray(g_scale), np.asarray(want[0]), rtol=0.05, atol=0.5)


def test_tied_absent_rows_give_the_full_vocabulary_loss(inputs):
    """A head cut to the rows `ids` plus one column for the `absent` rows tied to one shared row equals the full
    head with those rows tied: cross-entropy, correct count (a tied row can be the argmax) and the gradients of the
    hidden rows, the kept rows and the shared row (the sum over the rows tied to it)."""
    hidden, w, mask, targets = inputs
    ids = np.unique(np.concatenate([np.asarray(targets).reshape(-1), [3, 7]]))
    absent = np.setdiff1d(np.arange(V), ids)
    # Every kept row has logit -1 against the hidden row at (3, 4) and the shared row +1: there it is the maximum.
    h0 = hidden[3, 4]
    kept = w[ids] - ((w[ids] @ h0 + 1.0) / (h0 @ h0))[:, None] * h0[None]
    shared = h0 / (h0 @ h0)
    lookup = np.zeros(V, np.int32)
    lookup[ids] = np.arange(len(ids))

    def full_table(kept, shared):
        return jnp.zeros_like(w).at[ids].set(kept).at[absent].set(shared)

    def cut(kept, shared, h):
        rows, t, weights, counts = loss.supervised_rows(h, mask, jnp.asarray(lookup)[targets], 2, 3)
        head = {"w": jnp.concatenate([kept, shared[None]])}
        return loss.chunked_cross_entropy(logits_fn, 3, len(absent), None, head, rows, t, weights, counts)

    ce, correct = cut(kept, shared, hidden)
    ref_ce, ref_correct = reference(full_table(kept, shared), hidden, mask, targets)
    np.testing.assert_allclose(ce, ref_ce, rtol=1e-6)
    assert float(correct) == float(ref_correct)
    top = np.asarray(jnp.argmax(jnp.einsum("bth,vh->btv", hidden, full_table(kept, shared)), -1))[np.asarray(mask) > 0]
    assert np.isin(top, ids).any() and not np.isin(top, ids).all()
    grads = jax.grad(lambda k, r, h: cut(k, r, h)[0], argnums=(0, 1, 2))(kept, shared, hidden)
    ref = jax.grad(lambda k, r, h: reference(full_table(k, r), h, mask, targets)[0], argnums=(0, 1, 2))(
        kept, shared, hidden
    )
    for g, r in zip(grads, ref, strict=True):
        np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-6)
