"""Answer-only cross-entropy through the LM head, computed in row chunks that skip padding.

With V = 151936 the LM head dominates a small model's step, and answers are short and of uneven length. So:

1. `supervised_rows` moves each batch shard's supervised positions to the front of one flat row axis
   (hidden `[B, T, H]` → `[G, N, H]`, G = batch shards, so the gather never crosses a shard): the padding of one
   sequence's short answer is filled by the next sequence's tokens instead of being multiplied through the head.
2. `chunked_cross_entropy` runs the head over `chunk` rows at a time, for only as many chunks as the fullest shard
   needs (a `while` loop with a data-dependent trip count: no recompilation as answer lengths vary). Each chunk's
   gradient w.r.t. the hidden rows and the head weights is computed right there from `softmax - onehot`, so
   `[rows, V]` logits never exist for more than one chunk and the backward pass only scales the stored gradients
   (the "fused linear cross-entropy" of Liger / vocab tiling in MaxText). Each shard group's chunk runs on its own
   shard against the head gathered once before the loop, and every sum is carried per group and added up after
   it: on a mesh nothing vocabulary-sized crosses devices per chunk.
3. Each chunk's logits are vocabulary-major, `[V, C]`: on XLA:CPU a chunk (its logits, row and table gradients)
   then runs 8-40% faster than as `[C, V]` at 32-96 rows (docs/performance.md, train step).
4. With a head cut to the rows a data set uses (`models.adapter.VocabRows`), the last row of the logits is the one
   logit of `absent` vocabulary rows tied to one shared row: it enters the log-sum-exp and the softmax `absent` times
   (as `logit + log(absent)`), the argmax of "correct" once.

Einsum letters: G batch shards, N rows per shard, C rows per chunk, H hidden, V vocabulary.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sp_jax.models.adapter import ModelFns
from sp_jax.models.batch import Batch

LogitsFn = Callable[[Any, jax.Array], jax.Array]  # (head params, rows [C, H]) -> logits [V, C], vocabulary-major
HeadFn = Callable[[Any], Any]  # head params -> the same values in the form the chunk loop uses


def _gathered_head(axes: Any, dtype: Any, head: Any) -> Any:
    """The head cast to the compute `dtype` and gathered over the batch shards (its vocabulary axis over `tensor`):
    every shard multiplies its own rows by the whole table, so the chunk loop moves no vocabulary-sized array
    between devices. `axes`: the logical axes of `head`'s leaves ("vocab" among them); None leaves the layout to XLA.
    """
    head = jax.tree.map(lambda x: x.astype(dtype), head)
    if axes is None:
        return head
    is_axes = lambda x: isinstance(x, tuple) and all(isinstance(a, str) for a in x)
    layout = jax.tree.map(lambda a: tuple("act_vocab" if n == "vocab" else None for n in a), axes, is_leaf=is_axes)
    return nn.with_logical_constraint(head, layout)


def supervised_rows(
    hidden: jax.Array, loss_mask: jax.Array, targets: jax.Array, groups: int, chunk: int
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Each group's supervised positions first, in order, then zero-weight padding.

    hidden [B, T, H], loss_mask [B, T], targets [B, T] -> hidden [G, N, H], targets [G, N], weights [G, N],
    counts [G] (supervised rows per group). Group g holds sequences g·B/G ... (g+1)·B/G - 1, i.e. one batch shard;
    N = (B/G)·T rounded up to a multiple of `chunk`.
    """
    b, t, h = hidden.shape
    if b % groups:
        raise ValueError(f"batch {b} is not divisible into {groups} shard groups")
    n = -(-(b // groups) * t // chunk) * chunk
    mask = loss_mask.reshape(groups, -1)  # [G, (B/G)·T]
    idx = jax.vmap(lambda m: jnp.nonzero(m > 0, size=n, fill_value=0)[0])(mask)  # [G, N]
    counts = jnp.sum(mask > 0, axis=1)  # [G]
    valid = jnp.arange(n)[None, :] < counts[:, None]
    rows = jnp.take_along_axis(hidden.reshape(groups, -1, h), idx[..., None], axis=1)
    rows = jnp.where(valid[..., None], rows, 0)
    tgt = jnp.take_along_axis(targets.reshape(groups, -1), idx, axis=1)
    w = jnp.where(valid, jnp.take_along_axis(mask, idx, axis=1), 0).astype(jnp.float32)
    return rows, tgt, w, counts.astype(jnp.int32)


def _chunk_loop(
    logits_fn: LogitsFn,
    chunk: int,
    absent: int,
    prepare_head: HeadFn | None,
    head: Any,
    rows: jax.Array,
    targets: jax.Array,
    weights: jax.Array,
    counts: jax.Array,
    grad_head: bool,
    grad_rows: bool,
):
    """Sums of weighted cross-entropy and of weighted correct tokens over the used chunks; with `grad_*`, also the
    gradients of the cross-entropy sum w.r.t. `head` and `rows` (None otherwise).

    Each chunk is computed per shard group (vmapped over G) and the loop carries every sum per group (`[G]`, the head
    gradient `[G, ...]`), adding the groups up after it: a group's rows live on its batch shard, so on a mesh the
    loop runs without communication and the head gradient is reduced across shards once, not once per chunk.
    """
    n = rows.shape[1]
    if n % chunk:
        raise ValueError(f"{n} rows per shard group are not a multiple of the chunk {chunk}")
    num_chunks = (jnp.max(counts, initial=0) + chunk - 1) // chunk  # data-dependent; padding-only chunks are skipped
    # The arrays the loop multiplies by, made once before it; the gradient is accumulated in `head`'s own dtypes.
    used = head if prepare_head is None else prepare_head(head)

    def group_chunk(h: jax.Array, t: jax.Array, w: jax.Array):
        """One group's chunk: rows h [C, H], targets t and weights w [C] -> (CE sum, correct sum, head gradient,
        row gradient [C, H]); the gradients None unless asked for."""
        if grad_head or grad_rows:
            logits, vjp = jax.vjp(logits_fn, used, h)
        else:
            logits = logits_fn(used, h)
        logits32 = logits.astype(jnp.float32)  # [V, C]; CE in fp32 even under bf16 compute
        # One exp pass serves the log-sum-exp and the softmax; "correct" compares with the max the lse needs anyway
        # (an argmax would be one more pass over [V, C]).
        if absent:  # the last row stands for `absent` vocabulary rows with that logit each; "correct" counts it once
            best = jnp.max(logits32, axis=0)
            logits32 = logits32.at[-1].add(jnp.log(jnp.float32(absent)))
        top = jnp.max(logits32, axis=0, keepdims=True)
        if not absent:
            best = top[0]
        exp = jnp.exp(logits32 - top)
        total = jnp.sum(exp, axis=0, keepdims=True)
        target_logit = jnp.take_along_axis(logits32, t[None], axis=0)[0]
        ce = jnp.sum((top[0] + jnp.log(total[0]) - target_logit) * w)
        correct = jnp.sum((target_logit >= best) * w)
        if not (grad_head or grad_rows):
            return ce, correct, None, None
        # d CE / d logits = softmax - onehot(target), per row times its weight.
        d_logits = (exp * (w / total)).at[t, jnp.arange(chunk)].add(-w)
        g_head, g_rows = vjp(d_logits.astype(logits.dtype))
        return ce, correct, g_head, g_rows

    def chunk_at(i):
        """Chunk i of every group (vmapped over G): CE, correct [G], head gradient [G, ...], row gradient [G, C, H]."""
        part = lambda x: jax.lax.dynamic_slice_in_dim(x, i * chunk, chunk, axis=1)
        return jax.vmap(group_chunk)(part(rows), part(targets), part(weights))

    def body(i, carry):
        ce_sum, correct_sum, d_head, d_rows = carry
        ce, correct, g_head, g_rows = chunk_at(i)
        if grad_head:
            d_head = jax.tree.map(lambda d, u: d + u.astype(d.dtype), d_head, g_head)
        if grad_rows:
            d_rows = jax.lax.dynamic_update_slice_in_dim(d_rows, g_rows.astype(rows.dtype), i * chunk, axis=1)
        return ce_sum + ce, correct_sum + correct, d_head, d_rows

    # Chunk 0 starts every sum, so no zero-filled head gradient is written and then added to (a pass over [G, V, H]
    # each). It is computed even when no row is used: zero weights give zero sums and gradients.
    ce, correct, g_head, g_rows = chunk_at(0)
    d_head = jax.tree.map(lambda u, p: u.astype(p.dtype), g_head, head) if grad_head else None
    d_rows = jnp.zeros_like(rows).at[:, :chunk].set(g_rows.astype(rows.dtype)) if grad_rows else None
    ce_sum, correct_sum, d_head, d_rows = jax.lax.fori_loop(1, num_chunks, body, (ce, correct, d_head, d_rows))
    if grad_head:
        d_head = jax.tree.map(lambda d: jnp.sum(d, axis=0), d_head)
    return jnp.sum(ce_sum), jnp.sum(correct_sum), d_head, d_rows


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2, 3))
def chunked_cross_entropy(
    logits_fn: LogitsFn,
    chunk: int,
    absent: int,
    prepare_head: HeadFn | None,
    head: Any,
    rows: jax.Array,
    targets: jax.Array,
    weights: jax.Array,
    counts: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """(sum of `weights · CE(logits_fn(head, rows), targets)`, sum of `weights · [target has the largest logit]`).

    rows [G, N, H] with each group's `counts[g]` used rows first (`supervised_rows`), targets / weights [G, N];
    `logits_fn` (head, rows [C, H]) -> logits [V, C] is the head vocabulary-major (`ModelFns.vocab_major_logits`).
    `absent` > 0: the last row of `logits_fn`'s output is the logit of `absent` vocabulary rows tied to one row
    (targets are never among them). `prepare_head`: `head` -> what `logits_fn` is given instead, the same values
    (cast to the compute dtype, laid out for the loop); None gives it `head`.
    Differentiable w.r.t. `head` and `rows` (the correct count has zero gradient).
    """
    ce_sum, correct_sum, _, _ = _chunk_loop(
        logits_fn, chunk, absent, prepare_head, head, rows, targets, weights, counts, False, False
    )
    return ce_sum, correct_sum


def _forward(logits_fn, chunk, absent, prepare_head, head, rows, targets, weights, counts):
    # symbolic_zeros: each argument leaf arrives as CustomVJPPrimal(value, perturbed); unperturbed gradients are skipped
    is_primal = lambda x: isinstance(x, jax.custom_derivatives.CustomVJPPrimal)
    head_value = jax.tree.map(lambda p: p.value, head, is_leaf=is_primal)
    grad_head = any(p.perturbed for p in jax.tree.leaves(head, is_leaf=is_primal))
    ce_sum, correct_sum, d_head, d_rows = _chunk_loop(
        logits_fn,
        chunk,
        absent,
        prepare_head,
        head_value,
        rows.value,
        targets.value,
        weights.value,
        counts.value,
        grad_head,
        rows.perturbed,
    )
    return (ce_sum, correct_sum), (d_head, d_rows, head_value)


def _backward(logits_fn, chunk, absent, prepare_head, residuals, cotangents):
    d_head, d_rows, head = residuals
    g = cotangents[0]  # the correct count is piecewise constant
    if isinstance(g, jax.custom_derivatives.SymbolicZero):
        g = jnp.zeros((), jnp.float32)
    # Cotangents keep their primal's dtype (the f32 loss scale must not widen bf16 rows: the backward would mix dtypes).
    scale = lambda d: (d * g).astype(d.dtype)
    head_ct = jax.tree.map(jnp.zeros_like, head) if d_head is None else jax.tree.map(scale, d_head)
    rows_ct = None if d_rows is None else scale(d_rows)
    return head_ct, rows_ct, None, None, None


chunked_cross_entropy.defvjp(_forward, _backward, symbolic_zeros=True)


def loss_sums(fns: ModelFns, params: Any, batch: Batch, groups: int, chunk: int) -> tuple[jax.Array, dict]:
    """Summed cross-entropy over the supervised tokens of one micro-batch (the training loss; evaluation's
    teacher-forced answer loss too), with token and correct counts.

    `groups`: batch shards (the supervised rows are gathered within each); `chunk`: LM-head rows per shard at once.
    With `fns.vocab` the head covers only the data set's rows; targets become their columns in it.
    """
    hidden = fns.hidden(params, batch)
    targets, absent = batch.targets, 0
    if fns.vocab is not None:
        targets, absent = fns.vocab.index(targets), fns.vocab.absent
    rows, targets, weights, counts = supervised_rows(hidden, batch.loss_mask, targets, groups, chunk)
    head = fns.head(params)
    compute = jax.eval_shape(fns.vocab_major_logits, head, rows[0, :1]).dtype
    ce, correct = chunked_cross_entropy(
        fns.vocab_major_logits,
        chunk,
        absent,
        functools.partial(_gathered_head, fns.head_axes, compute),
        head,
        rows,
        targets,
        weights,
        counts,
    )
    return ce, {"tokens": jnp.sum(weights), "correct": correct}
