"""Generation: prefill + KV-cache decoding as one jitted `lax.while_loop`, greedy or sampled.

Prompts are LEFT padded (`attention_mask` 0 at the start of a row), so every row's last prompt token sits at index
T-1 and the new tokens of all rows are written to the same cache slots. Positions continue with the rope delta
(docs/qwen3vl.md): the n-th new token of row b gets `len_b + n + delta_b` on all three M-RoPE axes, where `len_b` is
the row's number of real prompt tokens. DeepStack and the vision towers run only in the prefill.

Sampling follows HF's processor order: temperature, then top-k, then top-p (nucleus; a token is kept while the
probability mass ranked strictly above it is < p, so the top token always survives), then a categorical draw. Ties at
a threshold are all kept (HF breaks them by index). A row stops after emitting one of `eos_ids`; its later slots hold
`pad_id`, and the loop exits early once every row has stopped. With `log_probs=True` the loop also returns each chosen
token's log-probability under the model's unfiltered distribution (HF's `output_logits`, reduced to the chosen token).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from sp_jax import sharding
from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig
from sp_jax.models.model import SpatialPointModel
from sp_jax.models.text import KVCache, split_layers

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    """How the next token is chosen. `do_sample=False` is greedy (argmax) and ignores the rest."""

    do_sample: bool = False
    temperature: float = 1.0
    top_k: int = 0  # 0 = off
    top_p: float = 1.0  # 1.0 = off

    def __post_init__(self) -> None:
        if self.do_sample and not self.temperature > 0:
            raise ValueError(f"temperature must be > 0 when sampling, got {self.temperature}")
        if self.top_k < 0:
            raise ValueError(f"top_k must be >= 0, got {self.top_k}")
        if not 0 < self.top_p <= 1:
            raise ValueError(f"top_p must be in (0, 1], got {self.top_p}")


# SpatialPoint's decoding settings (paper: nucleus p = 0.9, top-k 50, temperature 0.1).
PAPER_SAMPLING = SamplingConfig(do_sample=True, temperature=0.1, top_k=50, top_p=0.9)


def filter_logits(logits: Array, sampling: SamplingConfig) -> Array:
    """Temperature, top-k and top-p applied to logits [B, V] → float32 logits with the removed entries at -inf."""
    logits = logits.astype(jnp.float32) / sampling.temperature
    neg_inf = jnp.float32(-jnp.inf)
    if sampling.top_k:
        # Descending top-k values; everything below the k-th is removed.
        ranked = jax.lax.top_k(logits, min(sampling.top_k, logits.shape[-1]))[0]
        logits = jnp.where(logits < ranked[..., -1:], neg_inf, logits)
    elif sampling.top_p < 1:
        ranked = -jnp.sort(-logits, axis=-1)
    if sampling.top_p < 1:
        probs = jax.nn.softmax(ranked, axis=-1)
        mass_above = jnp.cumsum(probs, axis=-1) - probs
        n_keep = jnp.sum(mass_above < sampling.top_p, axis=-1, keepdims=True)  # >= 1: the top token has mass 0 above
        threshold = jnp.take_along_axis(ranked, n_keep - 1, axis=-1)
        logits = jnp.where(logits < threshold, neg_inf, logits)
    return logits


def greedy_token(logits: Array) -> Array:
    """`jnp.argmax(logits, axis=0)` of vocabulary-major logits [V, B] → [B] int32 (the first maximum; the first NaN
    if a column has one), as a max and a min over V: two plain reductions that XLA:CPU vectorises, where argmax's
    (value, index) reduction runs an order of magnitude slower over a 151936-word vocabulary."""
    top = jnp.max(logits, axis=0, keepdims=True)
    ids = jax.lax.broadcasted_iota(jnp.int32, logits.shape, 0)
    hit = (logits == top) | jnp.isnan(logits)
    return jnp.min(jnp.where(hit, ids, logits.shape[0]), axis=0)


def next_token(logits: Array, sampling: SamplingConfig, rng: Array) -> Array:
    """Vocabulary-major logits [V, B] (as the model's `vocab_major_logits` gives them) → token ids [B] int32 (argmax,
    or a draw from the filtered distribution)."""
    if not sampling.do_sample:
        return greedy_token(logits)
    return jax.random.categorical(rng, filter_logits(logits.T, sampling), axis=-1).astype(jnp.int32)


StepFn = Callable[[Array, Array, Any], tuple[Array, Any]]


def decode_loop(
    step: StepFn,
    first_logits: Array,
    cache: Any,
    next_positions: Array,
    rng: Array,
    *,
    max_new_tokens: int,
    eos_ids: Sequence[int],
    pad_id: int,
    sampling: SamplingConfig,
    log_probs: bool = False,
) -> tuple[Array, ...]:
    """The decode `while_loop` after a prefill.

    Args:
      step: `(tokens [B] int32, positions [B] int32, cache) -> (logits [V, B], cache)`: one decoding step at the given
        (1D, broadcast over the three M-RoPE axes) positions; logits vocabulary-major, as the model's
        `vocab_major_logits`.
      first_logits: [V, B] logits at the last prompt token (from the prefill).
      cache: the KV cache after the prefill, with room for `max_new_tokens - 1` more tokens.
      next_positions: [B] position of the first new token (`len_b + delta_b`).
      rng: PRNG key (unused when greedy).
      log_probs: also return the chosen tokens' log-probabilities.

    Returns:
      (tokens [B, max_new_tokens] int32, padded with `pad_id` after a row's eos and after the last step;
       length [] int32, the number of new-token columns filled, <= max_new_tokens; the loop ran `length - 1`
       steps), and with `log_probs` a third array [B, max_new_tokens] float32: `log_softmax(logits)` of each
       chosen token before temperature and filtering, 0 where `tokens` holds padding.
    """
    b = first_logits.shape[1]
    eos = jnp.asarray(list(eos_ids), jnp.int32)

    def choose(logits: Array, done: Array, key: Array) -> tuple[Array, Array, Array | None]:
        tok = next_token(logits, sampling, key)
        tok = jnp.where(done, jnp.int32(pad_id), tok)
        logp = None
        if log_probs:  # traced only when asked for: the default loop is unchanged
            logp = jnp.take_along_axis(jax.nn.log_softmax(logits.astype(jnp.float32), axis=0), tok[None], axis=0)[0]
            logp = jnp.where(done, 0.0, logp)
        return tok, done | jnp.isin(tok, eos), logp

    def record(scores: Array | None, logp: Array | None, n: Array) -> Array | None:
        return None if scores is None else jax.lax.dynamic_update_slice_in_dim(scores, logp[:, None], n, axis=1)

    rng, key = jax.random.split(rng)
    tok, done, logp = choose(first_logits, jnp.zeros((b,), bool), key)
    tokens = jnp.full((b, max_new_tokens), pad_id, jnp.int32).at[:, 0].set(tok)
    scores = record(jnp.zeros((b, max_new_tokens), jnp.float32) if log_probs else None, logp, 0)

    def cond(state: tuple[Any, ...]) -> Array:
        n, _, _, _, done, _, _ = state
        return (n < max_new_tokens) & ~jnp.all(done)

    def body(state: tuple[Any, ...]) -> tuple[Any, ...]:
        n, tokens, scores, tok, done, cache, rng = state
        logits, cache = step(tok, next_positions + n - 1, cache)
        rng, key = jax.random.split(rng)
        tok, done, logp = choose(logits, done, key)
        tokens = jax.lax.dynamic_update_slice_in_dim(tokens, tok[:, None], n, axis=1)
        scores = record(scores, logp, n)
        return n + 1, tokens, scores, tok, done, cache, rng

    init = (jnp.int32(1), tokens, scores, tok, done, cache, rng)
    n, tokens, scores, *_ = jax.lax.while_loop(cond, body, init)
    return (tokens, n, scores) if log_probs else (tokens, n)


def generate(
    params: dict[str, Any],
    batch: Batch,
    rope_deltas: Array,
    rng: Array,
    *,
    config: ModelConfig,
    max_new_tokens: int,
    eos_ids: tuple[int, ...],
    pad_id: int,
    sampling: SamplingConfig = SamplingConfig(),
    mesh: jax.sharding.Mesh | None = None,
    log_probs: bool = False,
) -> tuple[Array, ...]:
    """Prefill a left-padded prompt batch and decode up to `max_new_tokens`; jit with the keyword args static
    (`generate_jit`). With `mesh`, traced under it and the logical-axis rules (the models' activation constraints
    act).

    Args:
      params: the model parameters (plain tree).
      batch: the model inputs (`input_ids`, `attention_mask`, `positions` and optionally `rgb` / `depth`); the last
        column must be a real token of every row.
      rope_deltas: [B, 1] from `input_pipeline.positions.rope_index`.
      rng: PRNG key for sampling.

    Returns:
      (new tokens [B, max_new_tokens] int32, number of columns filled []), and with `log_probs` the chosen tokens'
      log-probabilities [B, max_new_tokens] float32, as `decode_loop`.
    """
    with sharding.logical_rules(mesh):
        return _generate(params, batch, rope_deltas, rng, config, max_new_tokens, eos_ids, pad_id, sampling, log_probs)


def _generate(
    params: dict[str, Any],
    batch: Batch,
    rope_deltas: Array,
    rng: Array,
    config: ModelConfig,
    max_new_tokens: int,
    eos_ids: tuple[int, ...],
    pad_id: int,
    sampling: SamplingConfig,
    log_probs: bool,
) -> tuple[Array, ...]:
    model = SpatialPointModel(config)
    b, t = batch.input_ids.shape
    # The last new token is never fed back, so the cache needs T + max_new_tokens - 1 slots.
    cache = KVCache.init(config, b, t + max_new_tokens - 1, jnp.dtype(config.runtime.dtype))
    first, cache = model.apply({"params": params}, batch, cache, method="prefill")
    lengths = jnp.sum(batch.attention_mask != 0, axis=-1).astype(jnp.int32)
    # The loop carries one cache buffer per layer and reads each layer's weights from a buffer of its own (split
    # once here): slices of the stacked layers would be copied at every step.
    lm = params["language_model"]
    layers = split_layers(lm["layers"], config.text.num_hidden_layers)
    step_variables = {"params": {**params, "language_model": {**lm, "layers": layers}}}

    def step(tokens: Array, positions: Array, cache: KVCache) -> tuple[Array, KVCache]:
        positions = jnp.broadcast_to(positions, (3, b))
        return model.apply(step_variables, tokens, positions, cache, method="decode_step")

    return decode_loop(
        step,
        first,
        cache.per_layer(),
        lengths + rope_deltas[:, 0].astype(jnp.int32),
        rng,
        max_new_tokens=max_new_tokens,
        eos_ids=eos_ids,
        pad_id=pad_id,
        sampling=sampling,
        log_probs=log_probs,
    )


generate_jit = jax.jit(
    generate, static_argnames=("config", "max_new_tokens", "eos_ids", "pad_id", "sampling", "mesh", "log_probs")
)
