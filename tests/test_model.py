"""Full Qwen3-VL forward vs HF `Qwen3VLForConditionalGeneration` (logits), KV-cache generation path, 4B tree size."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from hf_reference import hf_vision_to_params, tiny_config, tiny_hf_model
from paths import REFERENCE_4B, needs_reference_4b
from test_text import hf_language_model_to_params

from sp_jax.input_pipeline.positions import rope_index, token_types
from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig
from sp_jax.models.model import SpatialPointModel, check_batch, init_params
from sp_jax.models.text import KVCache
from sp_jax.models.vision_layout import vision_inputs

# Compared with HF / PyTorch / float64 references at float32 tolerances (tests/conftest.py).
pytestmark = pytest.mark.highest_precision

CONFIG = tiny_config()
IMG, VS, VE = CONFIG.image_token_id, CONFIG.vision_start_token_id, CONFIG.vision_end_token_id


def hf_to_params(hf, config):
    return {"visual": hf_vision_to_params(hf, config), **hf_language_model_to_params(hf, config)}


@pytest.fixture(scope="module")
def references():
    """tied → (config, HF model, converted params), built on first use and shared by the module."""
    cache = {}

    def get(tied: bool):
        if tied not in cache:
            config = CONFIG.replace(tie_word_embeddings=tied)
            hf = tiny_hf_model(config, seed=3)
            cache[tied] = config, hf, hf_to_params(hf, config)
        return cache[tied]

    return get


def make_inputs(samples, config, pad_patches_to=None, pad_side="left", seed=0):
    """samples: per row, a list of ("text", n) | ("image", (h, w)) segments. Returns (batch, HF kwargs)."""
    rng = np.random.default_rng(seed)
    rows, grids = [], []
    for segments in samples:
        ids = []
        for kind, arg in segments:
            if kind == "text":
                ids += rng.integers(0, 400, arg).tolist()
            else:
                grids.append((1, *arg))
                ids += [VS] + [IMG] * (arg[0] * arg[1] // 4) + [VE]
        rows.append(ids)
    length = max(map(len, rows))
    ids = np.zeros((len(rows), length), np.int32)
    mask = np.zeros_like(ids)
    for b, r in enumerate(rows):
        sl = slice(length - len(r), length) if pad_side == "left" else slice(0, len(r))
        ids[b, sl], mask[b, sl] = r, 1
    grid = np.array(grids, np.int64)
    pixels = rng.normal(size=(int(grid.prod(1).sum()), config.vision.patch_dim)).astype(np.float32)
    types = token_types(ids, config)
    positions, deltas = rope_index(ids, types, grid, attention_mask=mask, spatial_merge_size=2)
    batch = Batch(
        input_ids=ids,
        attention_mask=mask,
        positions=positions,
        rgb=vision_inputs(grid, config.vision, pad_patches_to=pad_patches_to, pixel_values=pixels),
    )
    hf_kwargs = dict(
        input_ids=torch.from_numpy(ids).long(),
        attention_mask=torch.from_numpy(mask).long(),
        pixel_values=torch.from_numpy(pixels),
        image_grid_thw=torch.from_numpy(grid),
        mm_token_type_ids=torch.from_numpy(types).long(),
    )
    return batch, hf_kwargs, deltas


def forward_logits(config, params, batch):
    model = SpatialPointModel(config)

    @jax.jit
    def fwd(params, batch):
        hidden = model.apply({"params": params}, batch)
        return model.apply({"params": params}, hidden, method="logits")

    check_batch(batch, config)
    return np.asarray(fwd(params, batch))


# (samples, pad_patches_to, pad side); padded patches must be dropped, left and right padding both match HF.
CASES = {
    "one_image": ([[("text", 3), ("image", (4, 6)), ("text", 4)]], None, "left"),
    "two_images_of_different_sizes": ([[("text", 2), ("image", (4, 4)), ("image", (6, 4)), ("text", 3)]], 64, "left"),
    "batch_of_two_left_padded": (
        [[("text", 2), ("image", (4, 6)), ("text", 5)], [("text", 1), ("image", (2, 4)), ("text", 2)]],
        48,
        "left",
    ),
    "batch_of_two_right_padded": (
        [[("text", 1), ("image", (2, 2)), ("text", 2)], [("text", 3), ("image", (4, 4)), ("text", 3)]],
        None,
        "right",
    ),
}


# Every case with one head; each head with single images, two images and padding (compiles are the cost here).
@pytest.mark.parametrize(
    "case, tied",
    [
        ("one_image", True),
        ("two_images_of_different_sizes", False),
        ("batch_of_two_left_padded", True),
        ("batch_of_two_right_padded", False),
    ],
)
def test_logits_match_hf(references, case, tied):
    config, hf, params = references(tied)
    samples, pad_to, side = CASES[case]
    batch, hf_kwargs, _ = make_inputs(samples, config, pad_patches_to=pad_to, pad_side=side)
    ours = forward_logits(config, params, batch)
    with torch.no_grad():
        ref = hf(**hf_kwargs).logits.numpy()
    real = batch.attention_mask.astype(bool)
    diff = np.abs(ours[real] - ref[real]).max()
    print(f"{case} tied={config.tie_word_embeddings}: max |logits - HF| = {diff:.2e} (scale {np.abs(ref).max():.1f})")
    assert diff < 1e-4


# Max |logits - HF| at the backend's default f32 matmul precision, relative to the largest |logit| (docs/testing.md):
# XLA:CPU computes f32 dots in f32 at every precision setting (so the 1e-4 above holds); GPUs default to TF32 (10-bit
# mantissa) and TPUs to one bf16 pass (7-bit), whose rounding errors grow with the contraction length.
DEFAULT_PRECISION_TOLERANCE = {"cpu": 1e-4, "gpu": 1e-2, "tpu": 3e-2}


def test_logits_match_hf_at_default_precision(references):
    """Production never raises the matmul precision: parity at the backend's default, with the tolerance it allows."""
    config, hf, params = references(True)
    samples, pad_to, side = CASES["batch_of_two_left_padded"]
    batch, hf_kwargs, _ = make_inputs(samples, config, pad_patches_to=pad_to, pad_side=side)
    with jax.default_matmul_precision("default"):
        ours = forward_logits(config, params, batch)
    with torch.no_grad():
        ref = hf(**hf_kwargs).logits.numpy()
    real = batch.attention_mask.astype(bool)
    scale = np.abs(ref[real]).max()
    backend = jax.default_backend()
    assert np.abs(ours[real] - ref[real]).max() < DEFAULT_PRECISION_TOLERANCE[backend] * max(scale, 1.0)
    if backend == "cpu":  # the measured fact behind the CPU entry: default and highest give the same bits here
        with jax.default_matmul_precision("highest"):
            np.testing.assert_array_equal(forward_logits(config, params, batch), ours)


def test_prefill_and_decode_steps_equal_the_full_forward(references):
    config, _, params = references(False)
    samples = [[("text", 2), ("image", (4, 6)), ("text", 6)], [("text", 1), ("image", (2, 4)), ("text", 4)]]
    batch, _, deltas = make_inputs(samples, config, pad_patches_to=48)
    full = forward_logits(config, params, batch)
    new = 3  # the last 3 columns are decoded one by one, as generation would
    prompt = batch.replace(
        input_ids=batch.input_ids[:, :-new],
        attention_mask=batch.attention_mask[:, :-new],
        positions=batch.positions[:, :, :-new],
    )
    model = SpatialPointModel(config)
    prefill = jax.jit(lambda p, b, c: model.apply({"params": p}, b, c, method="prefill"))
    step = jax.jit(lambda p, t, pos, c: model.apply({"params": p}, t, pos, c, method="decode_step"))
    cache = KVCache.init(config, batch_size=2, max_length=batch.input_ids.shape[1] + 4)
    last, cache = prefill(params, prompt, cache)
    got = [np.asarray(last).T]  # generation's logits are vocabulary-major [V, B]
    n_real = batch.attention_mask[:, :-new].sum(1)
    for i in range(new):
        col = batch.input_ids.shape[1] - new + i
        # Text after the image: its M-RoPE position is (number of real tokens before it) + rope delta on all axes.
        positions = np.broadcast_to((n_real + i + deltas[:, 0]).astype(np.int32), (3, 2))
        np.testing.assert_array_equal(positions, batch.positions[:, :, col])
        last, cache = step(params, batch.input_ids[:, col], positions, cache)
        got.append(np.asarray(last).T)
    diff = np.abs(np.stack(got, 1) - full[:, -new - 1 :]).max()  # prefill's last column, then each decoded one
    print(f"prefill+decode vs full forward: max diff {diff:.2e}")
    assert diff < 1e-4


def test_check_batch_rejects_mismatched_image_pads():
    batch, _, _ = make_inputs([[("text", 2), ("image", (4, 4)), ("text", 2)]], CONFIG, pad_patches_to=32)
    check_batch(batch, CONFIG)
    bad = batch.replace(input_ids=np.where(batch.input_ids == IMG, 7, batch.input_ids))
    with pytest.raises(ValueError, match=r"0 <\|image_pad\|> tokens .* give 4 merged tokens"):
        check_batch(bad, CONFIG)
    with pytest.raises(ValueError, match="positions"):
        check_batch(batch.replace(positions=batch.positions[:2]), CONFIG)


@pytest.mark.parametrize("tied", [True, False])
def test_tiny_tree_matches_the_hf_model(tied):
    """Same leaves, shapes and sizes as the HF model: the converter covers every tensor, nothing is left over."""
    config = CONFIG.replace(tie_word_embeddings=tied)
    shapes = nn.unbox(jax.eval_shape(lambda: init_params(config, jax.random.key(0))))
    assert ("lm_head" in shapes) == (not tied)
    hf = tiny_hf_model(config, seed=0)
    converted = hf_to_params(hf, config)
    assert jax.tree.structure(shapes) == jax.tree.structure(converted)
    assert jax.tree.map(lambda s: s.shape, shapes) == jax.tree.map(lambda a: a.shape, converted)
    assert sum(x.size for x in jax.tree.leaves(converted)) == sum(p.numel() for p in hf.parameters())


@needs_reference_4b
def test_4b_parameter_count():
    config = ModelConfig.from_json(REFERENCE_4B / "config.json")
    shapes = nn.unbox(jax.eval_shape(lambda: init_params(config, jax.random.key(0))))
    count = lambda tree: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))
    assert count(shapes) == 4_437_815_808
    assert count(shapes["visual"]) == 415_347_712 and "lm_head" not in shapes
    assert shapes["language_model"]["layers"]["self_attn"]["q_proj"]["kernel"].shape == (36, 2560, 32, 128)
    assert jnp.dtype(shapes["language_model"]["embed_tokens"]["embedding"].dtype) == jnp.float32
