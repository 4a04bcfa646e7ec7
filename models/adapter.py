"""The model as pure functions of `(params, Batch)`: what training, evaluation and benchmarks need from a model.

`build_model(config)` adapts `SpatialPointModel`; tests and benchmarks may pass any other `ModelFns` (a tiny stand-in
model) to the trainer instead.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax

from sp_jax.models import model as model_lib
from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig


def _no_check(batch: Batch) -> None:
    del batch


@dataclasses.dataclass(frozen=True)
class ModelFns:
    """A model on the canonical parameter tree: a boxed init and the pure functions the train step calls."""

    init: Callable[[jax.Array], Any]  # rng -> boxed parameter tree (flax `Partitioned` leaves with logical axes)
    hidden: Callable[[Any, Batch], jax.Array]  # (params, micro-batch) -> final-normed hidden states [B, T, H]
    head: Callable[[Any], Any]  # params -> the subtree the LM head reads (only it enters the chunked loss)
    logits: Callable[[Any, jax.Array], jax.Array]  # (head subtree, hidden [..., H]) -> logits [..., V]
    check_batch: Callable[[Batch], None] = _no_check  # host-side consistency check of one micro-batch


def build_model(config: ModelConfig) -> ModelFns:
    """`SpatialPointModel(config)` as `ModelFns` (init: `model.init_params`; check: `model.check_batch`)."""
    module = model_lib.SpatialPointModel(config)
    return ModelFns(
        init=lambda rng: model_lib.init_params(config, rng),
        hidden=lambda p, b: module.apply({"params": p}, b),
        head=lambda p: model_lib.lm_head_params(config, p),
        logits=lambda head, h: module.apply({"params": head}, h, method="logits"),
        check_batch=lambda b: model_lib.check_batch(b, config),
    )
