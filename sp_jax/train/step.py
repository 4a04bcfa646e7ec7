"""The jitted, sharded train step: gradient accumulation, answer-only cross-entropy, trainable-only gradients.

The batch that reaches the step holds `grad_accum` micro-batches stacked on a new leading axis: every leaf is
`[A, ...]` with the micro-batch's own layout behind it (`input_ids [A, B, T]`, `positions [A, 3, B, T]`, ...). The step
scans over `A`, summing cross-entropy and token counts, and divides once at the end, so the loss is the token-weighted
mean over the whole optimiser batch however it is split.

Logits are computed only at supervised positions, in chunks, for only as many chunks as the batch's answers fill
(`sp_jax.train.loss`): with V = 151936 the LM head dominates a small model's step otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from sp_jax.train import loss
from sp_jax.train.metrics import group_norms
from sp_jax.train.optim import Optimizer

Batch = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class ModelFns:
    """The two pure functions the step needs from a model, on the canonical parameter tree."""

    hidden: Callable[[Any, Batch], jax.Array]  # (params, micro-batch) -> final-normed hidden states [B, T, H]
    head: Callable[[Any], Any]  # params -> the subtree the LM head reads (so only it enters the chunked loss)
    logits: Callable[[Any, jax.Array], jax.Array]  # (head subtree, hidden [..., H]) -> logits [..., V]


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimiser steps taken
    params: Any
    opt_state: Any


def init_state(params: Any, opt: Optimizer) -> TrainState:
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt.tx.init(params))


def state_shardings(abstract_state: TrainState, param_shardings: Any, opt: Optimizer, mesh: Mesh) -> TrainState:
    """Shardings for every leaf of the state: optimiser moments follow their parameter, counters are replicated."""
    replicated = NamedSharding(mesh, PartitionSpec())
    masked = lambda x: isinstance(x, optax.MaskedNode)
    opt_sh = optax.tree_map_params(
        opt.tx,
        lambda _, sharding: sharding,
        abstract_state.opt_state,
        param_shardings,
        transform_non_params=lambda _: replicated,
        is_leaf=masked,
    )
    # Keep partition's placeholders where a group holds no state, so the tree matches the state exactly.
    opt_sh = jax.tree.map(lambda a, s: a if masked(a) else s, abstract_state.opt_state, opt_sh, is_leaf=masked)
    return TrainState(step=replicated, params=param_shardings, opt_state=opt_sh)


def loss_sums(fns: ModelFns, params: Any, batch: Batch, groups: int, chunk: int) -> tuple[jax.Array, dict]:
    """Summed cross-entropy over supervised tokens of one micro-batch, with token and correct counts.

    `groups`: batch shards (the supervised rows are gathered within each); `chunk`: LM-head rows per shard at once.
    """
    hidden = fns.hidden(params, batch)
    rows, targets, weights, counts = loss.supervised_rows(hidden, batch["loss_mask"], batch["targets"], groups, chunk)
    ce, correct = loss.chunked_cross_entropy(fns.logits, chunk, fns.head(params), rows, targets, weights, counts)
    return ce, {"tokens": jnp.sum(weights), "correct": correct}


def batch_shards(batch_shardings: Batch) -> int:
    """How many ways the micro-batch axis is split: the mesh axes on `input_ids`' batch axis (behind `[A]`)."""
    s = batch_shardings["input_ids"]
    axes = s.spec[1] if len(s.spec) > 1 else None
    axes = () if axes is None else (axes,) if isinstance(axes, str) else tuple(axes)
    return math.prod(s.mesh.shape[a] for a in axes)


def accumulated_grads(fns: ModelFns, trainable: Any, groups: int = 1, chunk: int = 64) -> Callable:
    """`grads(params, batch) -> (grads, metrics)` over the `[A, ...]` micro-batch stack.

    Gradients are taken w.r.t. trainable leaves only (frozen weights get no gradient buffers at all) and returned as
    a full tree with zeros at frozen leaves; they are the token-weighted mean over the whole stack.
    """
    treedef = jax.tree.structure(trainable)
    is_trainable = jax.tree.leaves(trainable)

    def split(params):
        pairs = list(zip(treedef.flatten_up_to(params), is_trainable, strict=True))
        return [x for x, t in pairs if t], [x for x, t in pairs if not t]

    def merge(train_leaves, frozen_leaves):
        it_t, it_f = iter(train_leaves), iter(frozen_leaves)
        return treedef.unflatten([next(it_t) if t else next(it_f) for t in is_trainable])

    def grads(params: Any, batch: Batch):
        train_p, frozen_p = split(params)

        def micro(acc, mb):
            (ce, aux), g = jax.value_and_grad(
                lambda tp: loss_sums(fns, merge(tp, frozen_p), mb, groups, chunk), has_aux=True
            )(train_p)
            g_acc, ce_acc, aux_acc = acc
            return (jax.tree.map(jnp.add, g_acc, g), ce_acc + ce, jax.tree.map(jnp.add, aux_acc, aux)), None

        zeros = jnp.zeros((), jnp.float32)
        init = (jax.tree.map(jnp.zeros_like, train_p), zeros, {"tokens": zeros, "correct": zeros})
        (g_sum, ce_sum, aux), _ = jax.lax.scan(micro, init, batch)
        n = jnp.maximum(aux["tokens"], 1.0)
        train_g = [g / n for g in g_sum]
        metrics = {
            "loss": ce_sum / n,
            "token_accuracy": aux["correct"] / n,
            "grad_norm": optax.tree.norm(train_g),
            "tokens": aux["tokens"],
        }
        return merge(train_g, [jnp.zeros_like(x) for x in frozen_p]), metrics

    return grads


def make_train_step(
    fns: ModelFns,
    opt: Optimizer,
    shardings: TrainState,
    batch_shardings: Batch,
    logits_chunk: int = 64,
) -> Callable[[TrainState, Batch], tuple[TrainState, dict]]:
    """`train_step(state, batch) -> (state, metrics)`, jitted with explicit shardings, donating `state`.

    `logits_chunk`: LM-head rows computed at once per batch shard (memory `[chunk, V]` per shard at a time).
    """
    grads_fn = accumulated_grads(fns, opt.trainable, batch_shards(batch_shardings), logits_chunk)

    def step(state: TrainState, batch: Batch):
        grads, metrics = grads_fn(state.params, batch)
        updates, opt_state = opt.tx.update(grads, state.opt_state, state.params)
        # Frozen leaves are passed through untouched (not `p + 0`), so they stay bit-identical and alias the input.
        params = jax.tree.map(lambda p, u, t: p + u.astype(p.dtype) if t else p, state.params, updates, opt.trainable)
        metrics.update({f"lr/{name}": sched(state.step) for name, sched in opt.schedules.items()})
        # Per part of the model (towers, mergers, DeepStack, LM, embedding): what the loss asks of it and what moves.
        metrics.update(group_norms("grad_norm", grads) | group_norms("update_norm", updates))
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics

    replicated = NamedSharding(jax.tree.leaves(shardings)[0].mesh, PartitionSpec())
    return jax.jit(
        step,
        in_shardings=(shardings, batch_shardings),
        out_shardings=(shardings, replicated),
        donate_argnums=(0,),
    )
