"""Qwen3 text decoder vs HF `Qwen3VLTextModel`: M-RoPE, padding, DeepStack; scan on/off; remat; KV cache; tree."""

from __future__ import annotations

import functools
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from hf_reference import tiny_config, tiny_hf_model

from sp_jax.input_pipeline.positions import rope_index, token_types
from sp_jax.models.text import KVCache, TextDecoder, split_layers

# Compared with HF / PyTorch / float64 references at float32 tolerances (tests/conftest.py).
pytestmark = pytest.mark.highest_precision


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().float().numpy().copy()


def hf_language_model_to_params(hf_model, config) -> dict[str, Any]:
    """HF `model.language_model.*` (+ `lm_head` when untied) → `language_model/` (and `lm_head/`) of the tree."""
    t = config.text
    d, n, k, h = t.hidden_size, t.num_attention_heads, t.num_key_value_heads, t.head_dim
    sd = hf_model.state_dict()
    p = "model.language_model."

    def layer(i: int) -> dict[str, Any]:
        w = lambda name: _np(sd[f"{p}layers.{i}.{name}"])
        return {
            "input_layernorm": {"scale": w("input_layernorm.weight")},
            "post_attention_layernorm": {"scale": w("post_attention_layernorm.weight")},
            "self_attn": {
                "q_proj": {"kernel": w("self_attn.q_proj.weight").T.reshape(d, n, h)},
                "k_proj": {"kernel": w("self_attn.k_proj.weight").T.reshape(d, k, h)},
                "v_proj": {"kernel": w("self_attn.v_proj.weight").T.reshape(d, k, h)},
                "o_proj": {"kernel": w("self_attn.o_proj.weight").T.reshape(n, h, d)},
                "q_norm": {"scale": w("self_attn.q_norm.weight")},
                "k_norm": {"scale": w("self_attn.k_norm.weight")},
            },
            "mlp": {name: {"kernel": w(f"mlp.{name}.weight").T} for name in ("gate_proj", "up_proj", "down_proj")},
        }

    layers = [layer(i) for i in range(t.num_hidden_layers)]
    params = {
        "language_model": {
            "embed_tokens": {"embedding": _np(sd[p + "embed_tokens.weight"])},
            "layers": jax.tree.map(lambda *xs: np.stack(xs), *layers),
            "norm": {"scale": _np(sd[p + "norm.weight"])},
        }
    }
    if not config.tie_word_embeddings:
        params["lm_head"] = {"kernel": _np(sd["lm_head.weight"]).T}
    return params


CONFIG = tiny_config()
IMG = CONFIG.image_token_id


@pytest.fixture(scope="module")
def reference():
    hf = tiny_hf_model(CONFIG, seed=1)
    return hf, hf_language_model_to_params(hf, CONFIG)["language_model"]


def batch_with_padding():
    """Two samples with an 'image run' of pads (so the three M-RoPE rows differ), left-padded to a common length."""
    rng = np.random.default_rng(0)
    rows = [
        [*rng.integers(0, 400, 3), 502, *[IMG] * 6, 503, *rng.integers(0, 400, 5)],
        [*rng.integers(0, 400, 2), 502, *[IMG] * 4, 503, *rng.integers(0, 400, 2)],
    ]
    grids = np.array([[1, 4, 6], [1, 4, 4]])
    length = max(map(len, rows))
    ids = np.zeros((2, length), np.int32)
    mask = np.zeros((2, length), np.int32)
    for b, r in enumerate(rows):
        ids[b, length - len(r) :], mask[b, length - len(r) :] = r, 1
    positions, _ = rope_index(ids, token_types(ids, CONFIG), grids, attention_mask=mask)
    return ids, mask, positions


def hf_hidden(hf, ids, mask, positions, deepstack=None):
    kwargs = {}
    if deepstack is not None:
        kwargs = dict(
            visual_pos_masks=torch.from_numpy(ids == IMG),
            deepstack_visual_embeds=[torch.from_numpy(np.asarray(f)) for f in deepstack],
        )
    with torch.no_grad():
        out = hf.model.language_model(
            input_ids=torch.from_numpy(ids).long(),
            attention_mask=torch.from_numpy(mask).long(),
            position_ids=torch.from_numpy(positions).long(),
            **kwargs,
        )
    return _np(out.last_hidden_state)


@functools.partial(jax.jit, static_argnums=1)
def run(params, config, ids, mask, positions, deepstack=None, cache=None):
    model = TextDecoder(config)
    embeds = model.apply({"params": params}, ids, method=TextDecoder.embed)
    return model.apply({"params": params}, embeds, positions, mask, deepstack, cache)


def deepstack_inputs(ids, length=None, k=2, seed=0):
    """Random DeepStack features for the image-pad rows of `ids[:, :length]` plus two padded (dropped) rows.

    Returns the features (for HF) and `(rows, features)` for the decoder, rows flattened over [B, length].
    """
    length = ids.shape[1] if length is None else length
    b, t = np.nonzero(ids[:, :length] == IMG)
    feats = np.random.default_rng(seed).normal(size=(k, b.size, CONFIG.text.hidden_size)).astype(np.float32)
    rows = np.concatenate([b * length + t, [ids.shape[0] * length] * 2]).astype(np.int32)
    padded = np.concatenate([feats, np.full((k, 2, feats.shape[-1]), 7.0, np.float32)], axis=1)
    return feats, (jnp.asarray(rows), jnp.asarray(padded))


def real(x, mask):
    return np.asarray(x)[mask.astype(bool)]


def test_hidden_states_match_hf_with_padding_and_mrope(reference):
    hf, params = reference
    ids, mask, positions = batch_with_padding()
    ours, _ = run(params, CONFIG, ids, mask, positions)
    ref = hf_hidden(hf, ids, mask, positions)
    diff = np.abs(real(ours, mask) - real(ref, mask)).max()
    assert diff < 1e-4, diff


def test_deepstack_matches_hf(reference):
    hf, params = reference
    ids, mask, positions = batch_with_padding()
    feats, deepstack = deepstack_inputs(ids)
    ours, _ = run(params, CONFIG, ids, mask, positions, deepstack)
    ref = hf_hidden(hf, ids, mask, positions, feats)
    without = hf_hidden(hf, ids, mask, positions)
    assert np.abs(real(ref, mask) - real(without, mask)).max() > 0.1  # DeepStack changes the result
    diff = np.abs(real(ours, mask) - real(ref, mask)).max()
    assert diff < 1e-4, diff


def test_scan_off_gives_the_same_result(reference):
    _, params = reference
    ids, mask, positions = batch_with_padding()
    _, deepstack = deepstack_inputs(ids)
    scanned, _ = run(params, CONFIG, ids, mask, positions, deepstack)
    unrolled, _ = run(params, CONFIG.replace(runtime={"scan_layers": False}), ids, mask, positions, deepstack)
    np.testing.assert_allclose(np.asarray(unrolled), np.asarray(scanned), atol=1e-5, rtol=0)


@pytest.mark.slow
def test_scan_off_and_remat_give_the_same_values_and_gradients(reference):
    _, params = reference
    ids, mask, positions = batch_with_padding()
    _, deepstack = deepstack_inputs(ids)

    def value_and_grad(config):
        def loss(params):
            model = TextDecoder(config)
            embeds = model.apply({"params": params}, ids, method=TextDecoder.embed)
            hidden, _ = model.apply({"params": params}, embeds, positions, mask, deepstack)
            return jnp.sum(jnp.sin(hidden) * mask[..., None])

        return jax.jit(jax.value_and_grad(loss))(params)

    want = value_and_grad(CONFIG)
    for scan, policy in [(True, "dots_with_no_batch_dims"), (False, "full")]:
        got = value_and_grad(CONFIG.replace(runtime={"scan_layers": scan, "remat_policy": policy}))
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-4, rtol=1e-4, err_msg=f"{scan} {policy}")


def test_bfloat16_compute_stays_close_to_float32(reference):
    _, params = reference
    ids, mask, positions = batch_with_padding()
    ref, _ = run(params, CONFIG, ids, mask, positions)
    got, _ = run(params, CONFIG.replace(runtime={"dtype": "bfloat16"}), ids, mask, positions)
    assert got.dtype == jnp.bfloat16
    err = np.abs(real(got.astype(jnp.float32), mask) - real(ref, mask)).max() / np.abs(real(ref, mask)).max()
    assert err < 0.05, err


def test_kv_cache_prefill_then_decode_equals_full_forward(reference):
    _, params = reference
    ids, mask, positions = batch_with_padding()
    prompt = ids.shape[1] - 3
    cache = KVCache.init(CONFIG, batch_size=2, max_length=ids.shape[1] + 2)
    # All image pads lie in the prompt, so DeepStack at prefill only reproduces the full forward exactly.
    _, deepstack = deepstack_inputs(ids, prompt)
    full, _ = run(params, CONFIG, ids, mask, positions, deepstack_inputs(ids)[1])
    pre, cache = run(params, CONFIG, ids[:, :prompt], mask[:, :prompt], positions[:, :, :prompt], deepstack, cache)
    np.testing.assert_allclose(np.asarray(pre), np.asarray(full)[:, :prompt], atol=1e-5, rtol=0)
    assert int(cache.index) == prompt
    steps = []
    for t in range(prompt, ids.shape[1]):
        h, cache = run(params, CONFIG, ids[:, t : t + 1], mask[:, t : t + 1], positions[:, :, t : t + 1], None, cache)
        steps.append(np.asarray(h)[:, 0])
    np.testing.assert_allclose(np.stack(steps, 1), np.asarray(full)[:, prompt:], atol=1e-5, rtol=0)
    assert int(cache.index) == ids.shape[1]


def test_per_layer_cache_and_split_layers_decode_like_the_stacked_cache(reference):
    """Generation's decode layout (one cache buffer per layer, `layers/` split per layer) gives the stacked cache's
    hidden states and cache contents; the stacked `layers/` tree with a per-layer cache too."""
    _, params = reference
    ids, mask, positions = batch_with_padding()
    prompt = ids.shape[1] - 3
    cache = KVCache.init(CONFIG, batch_size=2, max_length=ids.shape[1] + 2)
    prompt_cols = (ids[:, :prompt], mask[:, :prompt], positions[:, :, :prompt])
    _, cache = run(params, CONFIG, *prompt_cols, deepstack_inputs(ids, prompt)[1], cache)
    split = {**params, "layers": split_layers(params["layers"], CONFIG.text.num_hidden_layers)}
    assert len(split["layers"]) == CONFIG.text.num_hidden_layers
    stacked, per_layer, per_layer_stacked_params = cache, cache.per_layer(), cache.per_layer()
    assert per_layer.is_per_layer and not stacked.is_per_layer
    for t in range(prompt, ids.shape[1]):
        cols = (ids[:, t : t + 1], mask[:, t : t + 1], positions[:, :, t : t + 1], None)
        want, stacked = run(params, CONFIG, *cols, stacked)
        got, per_layer = run(split, CONFIG, *cols, per_layer)
        also, per_layer_stacked_params = run(params, CONFIG, *cols, per_layer_stacked_params)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5, rtol=0)
        np.testing.assert_allclose(np.asarray(also), np.asarray(want), atol=1e-5, rtol=0)
    for name in ("k", "v"):
        np.testing.assert_allclose(np.stack(getattr(per_layer, name)), getattr(stacked, name), atol=1e-5, rtol=0)
    assert int(per_layer.index) == int(stacked.index) == ids.shape[1]


def test_parameter_tree_and_logical_axes():
    config = CONFIG
    ids = jnp.zeros((1, 4), jnp.int32)
    pos = jnp.zeros((3, 1, 4), jnp.int32)

    def init():
        forward = lambda m, ids, pos, seg: m(m.embed(ids), pos, seg)
        return TextDecoder(config).init(jax.random.key(0), ids, pos, jnp.ones_like(ids), method=forward)

    boxed = jax.eval_shape(init)["params"]
    t = config.text
    L, D, N, K, H, F = (
        t.num_hidden_layers,
        t.hidden_size,
        t.num_attention_heads,
        t.num_key_value_heads,
        t.head_dim,
        t.intermediate_size,
    )
    expected = {
        ("embed_tokens", "embedding"): ((t.vocab_size, D), ("vocab", "embed")),
        ("layers", "input_layernorm", "scale"): ((L, D), ("layers", "norm")),
        ("layers", "post_attention_layernorm", "scale"): ((L, D), ("layers", "norm")),
        ("layers", "self_attn", "q_proj", "kernel"): ((L, D, N, H), ("layers", "embed", "heads", "head_dim")),
        ("layers", "self_attn", "k_proj", "kernel"): ((L, D, K, H), ("layers", "embed", "kv_heads", "head_dim")),
        ("layers", "self_attn", "v_proj", "kernel"): ((L, D, K, H), ("layers", "embed", "kv_heads", "head_dim")),
        ("layers", "self_attn", "o_proj", "kernel"): ((L, N, H, D), ("layers", "heads", "head_dim", "embed")),
        ("layers", "self_attn", "q_norm", "scale"): ((L, H), ("layers", "norm")),
        ("layers", "self_attn", "k_norm", "scale"): ((L, H), ("layers", "norm")),
        ("layers", "mlp", "gate_proj", "kernel"): ((L, D, F), ("layers", "embed", "mlp")),
        ("layers", "mlp", "up_proj", "kernel"): ((L, D, F), ("layers", "embed", "mlp")),
        ("layers", "mlp", "down_proj", "kernel"): ((L, F, D), ("layers", "mlp", "embed")),
        ("norm", "scale"): ((D,), ("norm",)),
    }
    flat = flax.traverse_util.flatten_dict(boxed, is_leaf=lambda _, x: isinstance(x, flax.linen.LogicallyPartitioned))
    got = {path: (leaf.value.shape, tuple(leaf.names)) for path, leaf in flat.items()}
    assert got == expected
