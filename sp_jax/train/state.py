"""The train state and its one setup: abstract init → shardings → optimiser → abstract state and its shardings.

    layout = state_layout(model.init, mesh, optim_config, groups, total_steps)   # nothing is allocated
    state = fresh_state(layout, params)       # params already placed on `layout.param_shardings`
    state = checkpointer.restore(layout.target, ...)                             # or resume into the same layout

The trainer, the benchmarks (memory of the sharded state, the compiled step) and the tests all build their state
here, so they measure and test the state the trainer runs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from sp_jax import sharding
from sp_jax.train import optim
from sp_jax.train.optim import Optimizer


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


@dataclasses.dataclass(frozen=True)
class StateLayout:
    """Everything about a train state but its values."""

    mesh: Mesh
    opt: Optimizer
    boxed_params: Any  # abstract boxed parameter tree (logical axis names on every leaf)
    param_shardings: Any  # NamedSharding per parameter (sp_jax.sharding's rules)
    abstract: TrainState  # ShapeDtypeStruct per leaf
    shardings: TrainState  # NamedSharding per leaf

    @property
    def abstract_params(self) -> Any:
        return self.abstract.params

    @property
    def target(self) -> TrainState:
        """ShapeDtypeStructs carrying their shardings: what a checkpoint restores into."""
        return jax.tree.map(
            lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), self.abstract, self.shardings
        )


def state_layout(
    init: Callable[[jax.Array], Any],
    mesh: Mesh,
    optim_config: Mapping[str, Any],
    groups: Any,
    total_steps: int,
    seed: int = 0,
) -> StateLayout:
    """The layout of the state of `init` (rng -> boxed params) trained with `groups` (regex → settings, see
    `optim.make_optimizer`) for `total_steps` on `mesh`, from abstract evaluation only."""
    boxed = jax.eval_shape(init, jax.random.key(seed))
    param_sh = sharding.param_shardings(boxed, mesh)
    abstract_params = sharding.unbox(boxed)
    opt = optim.make_optimizer(abstract_params, optim_config, groups, total_steps)
    abstract = jax.eval_shape(lambda p: init_state(p, opt), abstract_params)
    return StateLayout(mesh, opt, boxed, param_sh, abstract, state_shardings(abstract, param_sh, opt, mesh))


def fresh_state(layout: StateLayout, params: Any) -> TrainState:
    """Step 0 with a fresh optimiser around `params` (placed on `layout.param_shardings`; donated)."""
    init = jax.jit(lambda p: init_state(p, layout.opt), out_shardings=layout.shardings, donate_argnums=0)
    return init(params)


def random_params(layout: StateLayout, init: Callable[[jax.Array], Any], seed: int) -> Any:
    """`init(key(seed))` unboxed, each leaf created straight in its shards."""
    return sharding.init_program(init, layout.param_shardings)(jax.random.key(seed))
