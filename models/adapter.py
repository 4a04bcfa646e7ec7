"""The model as pure functions of `(params, Batch)`: what training, evaluation and benchmarks need from a model.

`build_model(config)` adapts `SpatialPointModel`; tests and benchmarks may pass any other `ModelFns` (a tiny stand-in
model) to the trainer instead. `build_model(config, vocab_ids)` trains only the LM-head rows of `vocab_ids`
(`VocabRows`, the trainer's `train.vocab_rows`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sp_jax.models import model as model_lib
from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig


def _no_check(batch: Batch) -> None:
    del batch


@dataclasses.dataclass(frozen=True)
class VocabRows:
    """An LM head cut to the token ids `ids` [N] of a data set: every other row of the vocabulary table is tied to
    one shared row (`shared`, the first id outside `ids`), so the cut head has N + 1 columns and the last one holds
    the logit of all `absent` = V - N tied rows (`train.loss` counts it `absent` times). The loss is the
    full-vocabulary cross-entropy of the model with those rows tied, at the cost of N + 1 rows instead of V."""

    ids: np.ndarray  # [N] sorted, unique token ids
    vocab_size: int

    @property
    def absent(self) -> int:
        return self.vocab_size - len(self.ids)

    @property
    def shared(self) -> int:
        outside = np.setdiff1d(np.arange(len(self.ids) + 1), self.ids)
        return int(outside[0])

    @property
    def columns(self) -> np.ndarray:
        """The vocabulary rows of the cut head's columns [N + 1]."""
        return np.append(self.ids, self.shared)

    def index(self, token_ids: jax.Array) -> jax.Array:
        """Token ids (all in `ids`) → their column in the cut head's logits."""
        lookup = np.zeros(self.vocab_size, np.int32)
        lookup[self.ids] = np.arange(len(self.ids), dtype=np.int32)
        return jnp.asarray(lookup)[token_ids]


@dataclasses.dataclass(frozen=True)
class ModelFns:
    """A model on the canonical parameter tree: a boxed init and the pure functions the train step calls."""

    init: Callable[[jax.Array], Any]  # rng -> boxed parameter tree (flax `Partitioned` leaves with logical axes)
    hidden: Callable[[Any, Batch], jax.Array]  # (params, micro-batch) -> final-normed hidden states [B, T, H]
    head: Callable[[Any], Any]  # params -> the subtree the LM head reads (only it enters the chunked loss)
    vocab_major_logits: Callable[[Any, jax.Array], jax.Array]  # (head subtree, rows [C, H]) -> logits [V, C]
    head_axes: Any = None  # logical axes of the `head` subtree's leaves, "vocab" among them (None: not known)
    check_batch: Callable[[Batch], None] = _no_check  # host-side consistency check of one micro-batch
    vocab: VocabRows | None = None  # `head`/`vocab_major_logits` cover only these rows (None: the whole vocabulary)
    keep_vocab: Callable[[Any], Any] = lambda params: params  # params -> params with the rows outside `vocab` tied


def build_model(config: ModelConfig, vocab_ids: np.ndarray | None = None) -> ModelFns:
    """`SpatialPointModel(config)` as `ModelFns` (init: `model.init_params`; check: `model.check_batch`); with
    `vocab_ids`, its head cut to those rows (`VocabRows`)."""
    module = model_lib.SpatialPointModel(config)
    fns = ModelFns(
        init=lambda rng: model_lib.init_params(config, rng),
        hidden=lambda p, b: module.apply({"params": p}, b),
        head=lambda p: model_lib.lm_head_params(config, p),
        vocab_major_logits=lambda head, h: module.apply({"params": head}, h, method="vocab_major_logits"),
        head_axes=model_lib.lm_head_axes(config),
        check_batch=lambda b: model_lib.check_batch(b, config),
    )
    if vocab_ids is None:
        return fns
    ids = np.unique(np.asarray(vocab_ids, np.int64))
    if ids.size == 0 or ids[0] < 0 or ids[-1] >= config.text.vocab_size or ids.size == config.text.vocab_size:
        raise ValueError(f"vocab_ids: expected some token ids in [0, {config.text.vocab_size}), got {ids.size}")
    vocab = VocabRows(ids, config.text.vocab_size)
    cut = model_lib.SpatialPointModel(config.replace(text={"vocab_size": int(ids.size) + 1}))
    return dataclasses.replace(
        fns,
        head=lambda p: model_lib.lm_head_rows(config, model_lib.lm_head_params(config, p), vocab.columns),
        vocab_major_logits=lambda head, h: cut.apply({"params": head}, h, method="vocab_major_logits"),
        vocab=vocab,
        keep_vocab=lambda p: model_lib.tie_vocab_rows(config, p, ids, vocab.shared),
    )
