"""The jitted, sharded train step: gradient accumulation, answer-only cross-entropy, trainable-only gradients.

The batch that reaches the step holds `grad_accum` micro-batches stacked on a new leading axis: every leaf is
`[A, ...]` with the micro-batch's own layout behind it (`input_ids [A, B, T]`, `positions [A, 3, B, T]`, ...). The step
scans over `A`, summing cross-entropy and token counts, and divides once at the end, so the loss is the token-weighted
mean over the whole optimiser batch however it is split.

Logits are computed only at supervised positions, in chunks, for only as many chunks as the batch's answers fill
(`sp_jax.train.loss`): with V = 151936 the LM head dominates a small model's step otherwise.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.sharding import NamedSharding, PartitionSpec

from sp_jax import sharding
from sp_jax.models.adapter import ModelFns
from sp_jax.models.batch import Batch
from sp_jax.train import loss
from sp_jax.train.metrics import group_norms, is_logged
from sp_jax.train.state import StateLayout, TrainState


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
                lambda tp: loss.loss_sums(fns, merge(tp, frozen_p), mb, groups, chunk), has_aux=True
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
    layout: StateLayout,
    batch_shardings: Batch,
    logits_chunk: int = 64,
    log_every: int = 1,
    total_steps: int = 0,
) -> Callable[[TrainState, Batch], tuple[TrainState, dict]]:
    """`train_step(state, batch) -> (state, metrics)`, jitted with the layout's shardings, donating `state`.

    `batch_shardings`: of the `[A, ...]` stack (`sharding.batch_shardings(stack, mesh, stacked=True)`).
    `logits_chunk`: LM-head rows computed at once per batch shard (memory `[chunk, V]` per shard at a time). The step
    is traced under the mesh and the logical-axis rules (`sharding.logical_rules`), so the models' activation
    constraints act.
    `log_every`, `total_steps`: the steps the trainer logs (a multiple of `log_every`, and the last); only they compute
    the per-group gradient and update norms, the other steps return NaN for them (one compiled program either way).
    """
    opt, shardings = layout.opt, layout.shardings
    grads_fn = accumulated_grads(fns, opt.trainable, sharding.batch_shard_count(layout.mesh), logits_chunk)

    def step(state: TrainState, batch: Batch):
        with sharding.logical_rules(layout.mesh):
            return update(state, batch)

    def update(state: TrainState, batch: Batch):
        grads, metrics = grads_fn(state.params, batch)
        updates, opt_state = opt.tx.update(grads, state.opt_state, state.params)
        # Frozen leaves are passed through untouched (not `p + 0`), so they stay bit-identical and alias the input.
        params = jax.tree.map(lambda p, u, t: p + u.astype(p.dtype) if t else p, state.params, updates, opt.trainable)
        # A cut head (`train.vocab_rows`) trains the shared row; the rows tied to it follow.
        params = fns.keep_vocab(params)
        metrics.update({f"lr/{name}": sched(state.step) for name, sched in opt.schedules.items()})
        # Per part of the model (towers, mergers, DeepStack, LM, embedding): what the loss asks of it and what moves.
        # Two more passes over every parameter (4-8% of the bench's step), so only on the steps that are logged.
        logged = is_logged(state.step + 1, log_every, total_steps)
        metrics.update(jax.lax.cond(logged, norms, skipped_norms, grads, updates))
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics

    def norms(grads: Any, updates: Any) -> dict[str, jax.Array]:
        return group_norms("grad_norm", grads) | group_norms("update_norm", updates)

    def skipped_norms(grads: Any, updates: Any) -> dict[str, jax.Array]:
        return jax.tree.map(lambda x: jnp.full(x.shape, jnp.nan, x.dtype), jax.eval_shape(norms, grads, updates))

    replicated = NamedSharding(layout.mesh, PartitionSpec())
    return jax.jit(
        step,
        in_shardings=(shardings, batch_shardings),
        out_shardings=(shardings, replicated),
        donate_argnums=(0,),
    )
