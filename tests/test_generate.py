"""Sampling filters against HF's logits warpers, seeded determinism, the decode loop's stopping rule."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from transformers.generation import logits_process as lp

from sp_jax import generate as gen


def _hf_filter(logits: np.ndarray, s: gen.SamplingConfig) -> np.ndarray:
    scores = torch.from_numpy(logits.copy())
    warpers = [lp.TemperatureLogitsWarper(s.temperature)]
    if s.top_k:
        warpers.append(lp.TopKLogitsWarper(s.top_k))
    if s.top_p < 1:
        warpers.append(lp.TopPLogitsWarper(s.top_p))
    for w in warpers:
        scores = w(None, scores)
    return scores.numpy()


@pytest.mark.parametrize(
    "sampling",
    [
        gen.PAPER_SAMPLING,
        gen.SamplingConfig(do_sample=True, temperature=0.7, top_k=20, top_p=0.8),  # Qwen3-VL's generation_config
        gen.SamplingConfig(do_sample=True, temperature=1.3, top_p=0.5),
        gen.SamplingConfig(do_sample=True, top_k=7),
    ],
    ids=["paper", "qwen", "top_p_only", "top_k_only"],
)
def test_filter_matches_hf_warpers(sampling):
    logits = np.random.default_rng(0).normal(scale=3.0, size=(6, 300)).astype(np.float32)
    want = _hf_filter(logits, sampling)
    got = np.asarray(gen.filter_logits(jnp.asarray(logits), sampling))
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-6)
    if sampling.top_k:
        assert (np.isfinite(got).sum(-1) <= sampling.top_k).all()


def test_top_p_keeps_the_smallest_nucleus():
    probs = np.array([[0.5, 0.3, 0.15, 0.05]], np.float32)
    keep = lambda p: np.isfinite(
        np.asarray(gen.filter_logits(jnp.log(probs), gen.SamplingConfig(do_sample=True, top_p=p)))
    )[0].tolist()
    assert keep(0.4) == [True, False, False, False]
    assert keep(0.7) == [True, True, False, False]
    assert keep(0.9) == [True, True, True, False]
    assert keep(1.0) == [True, True, True, True]


def test_sampling_is_seeded_and_respects_the_support():
    logits = jnp.tile(jnp.log(jnp.array([0.4, 0.3, 0.2, 0.1])), (4000, 1)).T  # [V, B], as the model gives them
    s = gen.SamplingConfig(do_sample=True, top_k=2)
    a = np.asarray(gen.next_token(logits, s, jax.random.key(1)))
    b = np.asarray(gen.next_token(logits, s, jax.random.key(1)))
    c = np.asarray(gen.next_token(logits, s, jax.random.key(2)))
    np.testing.assert_array_equal(a, b)
    assert (a != c).any()
    assert set(np.unique(a).tolist()) == {0, 1}
    assert abs((a == 0).mean() - 0.4 / 0.7) < 0.03  # renormalised over the top-2
    greedy = gen.next_token(logits[:, :3], gen.SamplingConfig(), jax.random.key(0))
    np.testing.assert_array_equal(greedy, [0, 0, 0])


def test_bad_sampling_settings_are_refused():
    with pytest.raises(ValueError, match="top_p"):
        gen.SamplingConfig(do_sample=True, top_p=0.0)
    with pytest.raises(ValueError, match="temperature"):
        gen.SamplingConfig(do_sample=True, temperature=0.0)
    with pytest.raises(ValueError, match="top_k"):
        gen.SamplingConfig(top_k=-1)


def test_decode_loop_stops_per_row_and_early():
    """A toy model whose next token is (its input position + 1) mod V, so the tokens spell out the positions fed."""
    vocab = 12

    def step(tok, pos, calls):
        return jax.nn.one_hot((pos + 1) % vocab, vocab).T * 10.0, calls + 1  # [V, B]

    @jax.jit
    def run(first):
        return gen.decode_loop(
            step,
            first,
            jnp.int32(0),
            jnp.array([3, 10]),
            jax.random.key(0),
            max_new_tokens=8,
            eos_ids=[9, 11],
            pad_id=0,
            sampling=gen.SamplingConfig(),
        )

    tokens, steps = run(jax.nn.one_hot(jnp.array([5, 7]), vocab).T)
    # row 0: first token 5, then positions 3, 4, ... give 4, 5, ..., 9 (eos); row 1: 7, then 11 (eos), then pads.
    np.testing.assert_array_equal(tokens, [[5, 4, 5, 6, 7, 8, 9, 0], [7, 11, 0, 0, 0, 0, 0, 0]])
    assert int(steps) == 7  # stopped early: 7 of 8 columns (the prefill's token + 6 steps)


def test_decode_loop_runs_to_max_new_tokens():
    step = lambda tok, pos, cache: (jax.nn.one_hot(jnp.zeros_like(tok), 4).T, cache)
    tokens, steps = gen.decode_loop(
        step,
        jnp.zeros((4, 1)),
        None,
        jnp.array([0]),
        jax.random.key(0),
        max_new_tokens=5,
        eos_ids=[3],
        pad_id=2,
        sampling=gen.SamplingConfig(),
    )
    np.testing.assert_array_equal(tokens, [[0, 0, 0, 0, 0]])
    assert int(steps) == 5


def test_greedy_token_is_argmax_first_maximum_and_nan():
    """The two-reduction argmax of greedy decoding equals jnp.argmax: the first of tied maxima, the first NaN."""
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(6, 1000)).astype(np.float32)
    logits[1, [17, 400, 999]] = 9.0  # ties: the first wins
    logits[2, :] = -1.0  # all equal
    logits[3, [5, 600]] = np.nan  # a NaN wins, the first one
    logits[4, 0] = np.inf
    logits[5, [3, 8]] = -np.inf
    got = np.asarray(jax.jit(gen.greedy_token)(jnp.asarray(logits.T)))  # vocabulary-major [V, B]
    np.testing.assert_array_equal(got, np.asarray(jnp.argmax(jnp.asarray(logits), axis=-1)))
    np.testing.assert_array_equal(got[:5], [got[0], 17, 0, 5, 0])
    assert got.dtype == np.int32


def test_compiled_decode_loop_copies_no_layer_weights_and_no_stacked_cache():
    """Inside the compiled decode loop no instruction produces a per-layer weight or the stacked [L, B, S, K, H]
    cache: the layers' weights are read from buffers of their own (`split_layers`, once per call) and each layer's
    cache buffer is updated in place. Slicing the stacked layer tree or cache in the loop copies them at every step
    (docs/performance.md: about 10-20% of a decode step of the bench model)."""
    import re

    from flax import linen as nn
    from hf_reference import tiny_config

    from sp_jax.models.batch import Batch
    from sp_jax.models.model import init_params

    config = tiny_config(text={"intermediate_size": 136})  # a width no activation has
    params = nn.unbox(jax.eval_shape(lambda: init_params(config, jax.random.key(0))))
    b, t, new = 2, 8, 4
    ids = np.full((b, t), 7, np.int32)
    batch = Batch(
        input_ids=ids,
        attention_mask=np.ones_like(ids),
        positions=np.broadcast_to(np.arange(t, dtype=np.int32), (3, b, t)).copy(),
    )
    kw = dict(config=config, max_new_tokens=new, eos_ids=(-1,), pad_id=0)
    hlo = gen.generate_jit.lower(params, batch, jnp.zeros((b, 1), jnp.int32), jax.random.key(0), **kw).compile()
    tc = config.text
    layers = jax.tree.leaves(params["language_model"]["layers"])  # stacked: [L, ...]
    shapes = {f"f32[{','.join(map(str, a.shape[1:]))}]" for a in layers if a.ndim >= 3}
    shapes.add(f"f32[{tc.num_hidden_layers},{b},{t + new - 1},{tc.num_key_value_heads},{tc.head_dim}]")
    produced = []
    for line in hlo.as_text().splitlines():
        m = re.match(r"\s*(?:ROOT )?%\S+ = (f32\[[\d,]*\])\S* ([\w-]+)\(.*op_name=\"([^\"]*)\"", line)
        if m and "decode_step" in m[3] and m[1] in shapes and m[2] not in ("parameter", "get-tuple-element", "tuple"):
            produced.append(line.strip()[:200])
    assert len(shapes) >= 6
    assert not produced, "\n".join(produced)
