"""Vision tower and its host-side layout against HF transformers' `Qwen3VLVisionModel` (tiny, fully random)."""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import transformers
from hf_reference import hf_vision_forward, hf_vision_to_params, tiny_config, tiny_hf_model
from paths import REFERENCE_4B, needs_reference_4b
from transformers import vision_utils
from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLVisionModel

from sp_jax.models.config import ModelConfig
from sp_jax.models.vision import VisionTower, sincos_position_table
from sp_jax.models.vision_layout import check_pixel_values, merged_token_counts, vision_inputs

# Compared with HF / PyTorch / float64 references at float32 tolerances (tests/conftest.py).
pytestmark = pytest.mark.highest_precision

TOL = 1e-4

CONFIG = tiny_config()


@pytest.fixture(scope="module")
def hf_model():
    return tiny_hf_model(CONFIG, seed=0)


@pytest.fixture(scope="module")
def params(hf_model):
    return hf_vision_to_params(hf_model, CONFIG)


def _pixels(grid: np.ndarray, seed: int = 0) -> np.ndarray:
    n = int(np.prod(grid, axis=1).sum())
    return np.random.RandomState(seed).randn(n, CONFIG.vision.patch_dim).astype(np.float32)


_FORWARDS = {}


def _forward(config, params, inputs, method="__call__"):
    """Jitted tower forward, one compiled function per (config, method)."""
    key = (config, method)
    if key not in _FORWARDS:
        tower = VisionTower(config)
        _FORWARDS[key] = jax.jit(lambda p, x: tower.apply({"params": p}, x, method=method))
    return jax.tree.map(np.asarray, _FORWARDS[key](params, inputs))


# --- layout (host side) ------------------------------------------------------------------------------------------


def test_layout_matches_hf_helpers_bit_exactly():
    grid = np.array([[1, 16, 22], [2, 4, 2], [1, 50, 60], [1, 2, 2]])
    config = tiny_config(vision={"num_position_embeddings": 2304}).vision  # the real 48x48 grid
    out = vision_inputs(grid, config)
    index, weight = vision_utils.get_vision_interpolation_indices_and_weights(
        torch.tensor(grid), 48, mode="bilinear", align_corners=True, spatial_merge_size=2
    )
    np.testing.assert_array_equal(out["pos_embed_index"], index.numpy())
    np.testing.assert_array_equal(out["pos_embed_weight"], weight.numpy())
    np.testing.assert_array_equal(out["positions"], vision_utils.get_vision_position_ids(torch.tensor(grid), 2))
    cu = vision_utils.get_vision_cu_seqlens(torch.tensor(grid)).numpy()
    np.testing.assert_array_equal(np.bincount(out["segment_ids"])[1:], np.diff(cu))  # one segment per frame
    np.testing.assert_array_equal(merged_token_counts(grid, config), [88, 4, 750, 1])


def test_layout_padding():
    grid = np.array([[1, 2, 4]])
    pixels = _pixels(grid)
    out = vision_inputs(grid, CONFIG.vision, pad_patches_to=16, pixel_values=pixels)
    assert {k: v.shape for k, v in out.items()} == {
        "positions": (16, 2),
        "pos_embed_index": (16, 4),
        "pos_embed_weight": (16, 4),
        "segment_ids": (16,),
        "pixel_values": (16, CONFIG.vision.patch_dim),
    }
    np.testing.assert_array_equal(out["segment_ids"], [1] * 8 + [0] * 8)
    np.testing.assert_array_equal(out["pixel_values"][:8], pixels)
    assert not out["pixel_values"][8:].any() and not out["pos_embed_weight"][8:].any()


@pytest.mark.parametrize(
    "grid, match",
    [
        ([[1, 4, 5]], r"grid_thw\[0\].*multiples of spatial_merge_size"),
        ([[1, 4, 4], [0, 4, 4]], r"grid_thw\[1\].*t must be >= 1"),
        ([[1, 4, 4], [1, 4, 4], [1, 1, 4]], r"grid_thw\[2\].*smaller than one 2x2 merge block"),
        ([[1.0, 4.0, 4.0]], r"grid_thw: expected an integer array"),
        ([1, 4, 4], r"grid_thw: expected an integer array \[num_images, 3\]"),
    ],
)
def test_layout_rejects_bad_grids(grid, match):
    with pytest.raises(ValueError, match=match):
        vision_inputs(np.array(grid), CONFIG.vision)


def test_layout_rejects_bad_pixels_and_padding():
    grid = np.array([[1, 2, 4]])
    with pytest.raises(ValueError, match=r"pixel_values: 7 patch rows but grid_thw .* needs sum\(t\*h\*w\) = 8"):
        check_pixel_values(np.zeros((7, 1536)), grid, CONFIG.vision)
    with pytest.raises(ValueError, match=r"pixel_values: shape \(8, 768\), expected \[N, 1536\]"):
        vision_inputs(grid, CONFIG.vision, pixel_values=np.zeros((8, 768)))
    with pytest.raises(ValueError, match="pad_patches_to = 4: must be >= the 8 patches"):
        vision_inputs(grid, CONFIG.vision, pad_patches_to=4)
    with pytest.raises(ValueError, match="pad_patches_to = 10: .* multiple of m\\*m = 4"):
        vision_inputs(grid, CONFIG.vision, pad_patches_to=10)
    with pytest.raises(ValueError, match="num_position_embeddings = 60 is not a square"):
        vision_inputs(grid, tiny_config(vision={"num_position_embeddings": 60}).vision)


# --- tower ---------------------------------------------------------------------------------------------------------


def test_param_tree_and_logical_axes(params):
    """Init gives exactly the docs/architecture.md tree (the converter's shapes), each leaf with logical names."""
    grid = np.array([[1, 2, 2]])
    inputs = vision_inputs(grid, CONFIG.vision, pixel_values=_pixels(grid))
    for scan in (True, False):
        boxed = jax.eval_shape(
            VisionTower(CONFIG.replace(runtime={"scan_layers": scan})).init, jax.random.key(0), inputs
        )
        leaves = jax.tree.leaves(boxed["params"], is_leaf=lambda x: isinstance(x, nn.Partitioned))
        assert all(isinstance(x, nn.Partitioned) and len(x.names) == x.value.ndim for x in leaves)
        shapes = jax.tree.map(lambda x: x.shape, nn.meta.unbox(boxed["params"]))
        assert shapes == jax.tree.map(np.shape, params)
    assert boxed["params"]["blocks"]["attn"]["qkv"]["kernel"].names == (
        "layers", "vit_embed", "vit_qkv", "vit_heads", "vit_head_dim"
    )  # fmt: skip
    assert boxed["params"]["deepstack_mergers"]["fc1"]["kernel"].names == ("deepstack", "vit_merge", "vit_mlp")


@pytest.mark.parametrize(
    "grid",
    [[[1, 6, 6]], [[1, 4, 6], [1, 10, 8]], [[1, 2, 12]], [[2, 4, 4]]],
    ids=["one_image", "two_sizes", "non_square", "video_two_frames"],
)
def test_parity_with_hf(hf_model, params, grid):
    grid = np.array(grid)
    pixels = _pixels(grid)
    hidden_ref, merged_ref, ds_ref = hf_vision_forward(hf_model, pixels, grid)
    inputs = vision_inputs(grid, CONFIG.vision, pixel_values=pixels)
    hidden, _ = _forward(CONFIG, params, inputs, "hidden_states")
    merged, ds = _forward(CONFIG, params, inputs)
    assert ds.shape == (len(ds_ref), *merged_ref.shape)
    assert np.abs(hidden - hidden_ref).max() <= TOL
    assert np.abs(merged - merged_ref).max() <= TOL
    for k, ref in enumerate(ds_ref):
        assert np.abs(ds[k] - ref).max() <= TOL, k


@pytest.fixture(scope="module")
def grad_case(params):
    """Inputs for the scan / remat checks and the scanned, un-rematerialised reference (outputs, loss, grads)."""
    grid = np.array([[1, 4, 4], [1, 2, 6]])
    inputs = vision_inputs(grid, CONFIG.vision, pixel_values=_pixels(grid))
    return inputs, _forward(CONFIG, params, inputs), _loss_and_grad(CONFIG, params, inputs)


def _loss_and_grad(config, params, inputs):
    tower = VisionTower(config)
    loss = lambda p: sum(jnp.sum(jnp.sin(y)) for y in tower.apply({"params": p}, inputs))
    return jax.tree.map(np.asarray, jax.jit(jax.value_and_grad(loss))(params))


def test_scan_off_matches_scan(params, grad_case):
    inputs, ref_out, _ = grad_case
    out = _forward(CONFIG.replace(runtime={"scan_layers": False}), params, inputs)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5), out, ref_out)


@pytest.mark.parametrize(
    "scan, policy",
    [(True, "full"), (False, "dots"), pytest.param(True, "dots_with_no_batch_dims", marks=pytest.mark.slow)],
)
def test_remat_keeps_loss_and_grads(params, grad_case, scan, policy):
    inputs, _, (ref_loss, ref_grad) = grad_case
    loss, grad = _loss_and_grad(CONFIG.replace(runtime={"scan_layers": scan, "remat_policy": policy}), params, inputs)
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-4), grad, ref_grad)


def test_padding_patches_do_not_change_real_outputs(params):
    grid = np.array([[1, 4, 6], [1, 2, 2]])
    pixels = _pixels(grid)
    n, m = len(pixels), len(pixels) // 4
    merged, ds = _forward(CONFIG, params, vision_inputs(grid, CONFIG.vision, pixel_values=pixels))
    padded = vision_inputs(grid, CONFIG.vision, pad_patches_to=n + 12, pixel_values=pixels)
    merged_p, ds_p = _forward(CONFIG, params, padded)
    assert merged_p.shape[0] == m + 3 and np.isfinite(merged_p).all()
    np.testing.assert_allclose(merged_p[:m], merged, atol=1e-6)
    np.testing.assert_allclose(ds_p[:, :m], ds, atol=1e-6)


def test_bfloat16_compute(params):
    grid = np.array([[1, 4, 4]])
    inputs = vision_inputs(grid, CONFIG.vision, pixel_values=_pixels(grid))
    merged, ds = _forward(CONFIG, params, inputs)
    merged_bf, ds_bf = _forward(CONFIG.replace(runtime={"dtype": "bfloat16"}), params, inputs)
    assert merged_bf.dtype == ds_bf.dtype == jnp.bfloat16
    scale = np.abs(merged).max()
    assert np.abs(merged_bf.astype(np.float32) - merged).max() <= 0.05 * scale


def test_tower_rejects_bad_config_and_inputs(params):
    grid = np.array([[1, 2, 2]])
    inputs = vision_inputs(grid, CONFIG.vision, pixel_values=_pixels(grid))
    with pytest.raises(ValueError, match="deepstack_visual_indexes = \\(2, 0\\): must be strictly increasing"):
        VisionTower(tiny_config(vision={"deepstack_visual_indexes": (2, 0)})).apply({"params": params}, inputs)
    with pytest.raises(ValueError, match="hidden_act = 'relu'"):
        VisionTower(tiny_config(vision={"hidden_act": "relu"})).apply({"params": params}, inputs)
    with pytest.raises(ValueError, match=r"pixel_values: shape \(4, 768\), expected \[N, 1536\]"):
        VisionTower(CONFIG).apply({"params": params}, {**inputs, "pixel_values": np.zeros((4, 768), np.float32)})


def test_sincos_position_init_writes_each_patch_its_row_and_column():
    side, dim = 4, 8  # two frequencies per axis
    freqs = 1.0 / 10000.0 ** (np.arange(2) / 2)
    code = lambda p: np.r_[np.sin(p * freqs), np.cos(p * freqs)]
    expected = np.stack([np.r_[code(r), code(c)] for r in range(side) for c in range(side)])
    np.testing.assert_allclose(np.asarray(sincos_position_table(side, dim)), expected, atol=1e-6)

    grid = np.array([[1, 4, 4]])
    inputs = vision_inputs(grid, CONFIG.vision, pixel_values=_pixels(grid))
    tower = lambda how: VisionTower(CONFIG.replace(runtime={"vision_position_init": how}))
    init = lambda how: tower(how).init(jax.random.key(0), inputs)
    table = nn.unbox(init("sincos")["params"]["pos_embed"]["embedding"])
    side = math.isqrt(CONFIG.vision.num_position_embeddings)
    np.testing.assert_allclose(np.asarray(table), np.asarray(sincos_position_table(side, CONFIG.vision.hidden_size)))
    # From it alone a linear read-out recovers every table cell's row and column exactly.
    rows, cols = np.divmod(np.arange(side * side), side)
    features = np.c_[np.asarray(table), np.ones(side * side)]
    for place in (rows, cols):
        fit = features @ np.linalg.lstsq(features, place, rcond=None)[0]
        np.testing.assert_allclose(fit, place, atol=1e-3)
    normal = np.asarray(nn.unbox(init("normal")["params"]["pos_embed"]["embedding"]))
    assert 0.015 < normal.std() < 0.025  # HF's N(0, 0.02)
    with pytest.raises(ValueError, match="runtime.vision_position_init = 'zeros'"):
        CONFIG.replace(runtime={"vision_position_init": "zeros"})


@needs_reference_4b
def test_real_4b_tower_shapes_match_hf():
    """The 4B tower (eval_shape, nothing allocated) has exactly HF's parameter count: 415,347,712."""
    config = ModelConfig.from_json(REFERENCE_4B)
    grid = np.array([[1, 2, 2]])
    inputs = vision_inputs(grid, config.vision, pixel_values=np.zeros((4, config.vision.patch_dim), np.float32))
    shapes = nn.meta.unbox(jax.eval_shape(VisionTower(config).init, jax.random.key(0), inputs))["params"]
    with torch.device("meta"):
        hf = Qwen3VLVisionModel(transformers.Qwen3VLConfig(**config.to_hf_dict()).vision_config)
    n_hf = sum(p.numel() for p in hf.parameters())
    assert sum(x.size for x in jax.tree.leaves(shapes)) == n_hf == 415_347_712
    assert shapes["blocks"]["attn"]["qkv"]["kernel"].shape == (24, 1024, 3, 16, 64)
    assert shapes["deepstack_mergers"]["fc2"]["kernel"].shape == (3, 4096, 2560)
