"""SpatialPoint's switches (docs/spatialpoint.md) in the JAX model; its logits against the PyTorch SpatialPoint module.

One tiny network with the real Qwen3-VL token ids (so the real processor and tokenizer build the inputs) and the
full 151936-row vocabulary. Its weights come from a random PyTorch SpatialPoint (`sp_jax.hf.torch_spatialpoint`, a
depth tower different from the RGB tower), exported with `save_pretrained` and read by `sp_jax.hf.checkpoint`.
The torch module itself is checked against stock transformers in tests/test_torch_spatialpoint.py.

Compiles are the cost on CPU, so one jitted forward serves every config with the same *module*: the module reads
only `depth.enabled`, `depth.tower` and `depth.deepstack`; the encoding, the markers and the positions are host side
(`test_host_only_switches_do_not_change_the_module` pins that down).
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest
import torch
import transformers
from hf_reference import tiny_config, tiny_hf_model

from sp_jax.hf import checkpoint
from sp_jax.hf.torch_spatialpoint import SpatialPointForConditionalGeneration
from sp_jax.input_pipeline.processor import Processor, ProcessorConfig, collate
from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig
from sp_jax.models.model import SpatialPointModel, check_batch, depth_tower_from_rgb, example_batch, init_params
from sp_jax.models.vision import VisionTower
from sp_jax.tokenizer import load_tokenizer

# Compared with HF / PyTorch / float64 references at float32 tolerances (tests/conftest.py).
pytestmark = pytest.mark.highest_precision

REAL_IDS = dict(image_token_id=151655, video_token_id=151656, vision_start_token_id=151652, vision_end_token_id=151653)
IMG, VS, VE = 151655, 151652, 151653
DS, DE, DPT = 151669, 151670, 151671
PROCESSOR = ProcessorConfig(image_size=(64, 64))  # 4 x 4 patches -> 4 merged tokens per segment
N_TOKENS = 4
K = (60.0, 60.0, 32.0, 32.0)  # intrinsics of the synthetic frames (the xyz encoding needs them)
INSTRUCTIONS = ("Point to the red cube.", "Where can the mug go, 10 cm left of the bowl?")


def real_token_config(depth_input: str = "none", **depth) -> ModelConfig:
    """`tiny_config` with Qwen3-VL's real token ids and vocabulary size (the tokenizer's ids)."""
    return tiny_config(
        text={"vocab_size": 151936, "bos_token_id": 151643, "eos_token_id": 151645},
        depth={"input": depth_input, "start_token_id": DS, "end_token_id": DE, "pad_token_id": DPT, **depth},
        **REAL_IDS,
    )


# name -> depth switches; "none" is plain Qwen3-VL.
VARIANTS = {
    "none": dict(depth_input="none"),
    "spatialbot": dict(depth_input="spatialbot"),
    "depth3ch": dict(depth_input="depth3ch"),
    "xyz": dict(depth_input="xyz"),
    "shared": dict(depth_input="spatialbot", tower="shared"),
    "vision_markers": dict(depth_input="spatialbot", markers="vision"),
    "no_depth_deepstack": dict(depth_input="spatialbot", deepstack=False),
    "aligned": dict(depth_input="spatialbot", positions="aligned"),
}


def variant(name: str) -> ModelConfig:
    return real_token_config(**VARIANTS[name])


def module_config(config: ModelConfig) -> ModelConfig:
    """The config with its host-only switches at fixed values: what the Flax module actually depends on."""
    if not config.depth.enabled:
        return config
    return config.replace(depth={"input": "spatialbot", "markers": "special", "positions": "sequential"})


@functools.cache
def forward(config: ModelConfig):
    model = SpatialPointModel(config)
    return jax.jit(lambda p, b: model.apply({"params": p}, model.apply({"params": p}, b), method="logits"))


def logits(config: ModelConfig, params, batch) -> np.ndarray:
    check_batch(batch, config)
    return np.asarray(forward(module_config(config))(params, batch))


def for_config(params: dict, config: ModelConfig) -> dict:
    """The exported (dual-tower) tree restricted to what `config` has."""
    if config.depth.enabled and config.depth.tower == "dual":
        return params
    return {k: v for k, v in params.items() if k != "depth_visual"}


@pytest.fixture(scope="module")
def tokenizer():
    return load_tokenizer()


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 96, 80, 3), dtype=np.uint8)
    depth = rng.integers(300, 4000, (2, 96, 80)).astype(np.uint16)
    depth[:, :8, :8] = 0  # invalid pixels
    return rgb, depth


def hf_config(config: ModelConfig) -> transformers.Qwen3VLConfig:
    out = transformers.Qwen3VLConfig(**config.to_hf_dict())
    for c in (out, out.vision_config, out.text_config):
        c._attn_implementation = "eager"
    return out


def torch_spatialpoint(config: ModelConfig, state_dict: dict) -> SpatialPointForConditionalGeneration:
    """The PyTorch SpatialPoint for `config` holding `state_dict` (without `depth_visual` when it has no dual tower)."""
    model = SpatialPointForConditionalGeneration(hf_config(config)).eval()
    keep = set(model.state_dict())
    model.load_state_dict({k: v for k, v in state_dict.items() if k in keep})
    return model


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """(torch state dict, JAX params): random weights, a depth tower unlike the RGB one, through an HF export."""
    config = variant("spatialbot")
    state = dict(tiny_hf_model(real_token_config()).state_dict())
    other = tiny_hf_model(real_token_config(), seed=1).model.visual.state_dict()
    state |= {f"model.depth_visual.{k}": v for k, v in other.items()}
    folder = tmp_path_factory.mktemp("spatialpoint")
    torch_spatialpoint(config, state).save_pretrained(folder)
    loaded_config, params = checkpoint.load_hf_folder(folder)
    assert loaded_config == config
    return state, params


def examples(config: ModelConfig, tokenizer, frames) -> list[dict]:
    processor = Processor(config, PROCESSOR, tokenizer)
    rgb, depth = frames
    use_depth = config.depth.enabled
    return [
        processor(rgb[i], depth[i] if use_depth else None, INSTRUCTIONS[i], intrinsics=K if use_depth else None)
        for i in range(2)
    ]


def batch_for(config: ModelConfig, tokenizer, frames) -> Batch:
    """Two samples of different lengths, left padded (the generation layout)."""
    return collate(examples(config, tokenizer, frames), config.vision, padding_side="left", pad_token_id=151643)


# --- token layout and forward, one test per switch ------------------------------------------------------------------


@pytest.mark.parametrize("name", list(VARIANTS))
def test_switch_builds_runs_and_lays_out_tokens(name, tokenizer, frames, reference):
    config = variant(name)
    ex = examples(config, tokenizer, frames)[0]
    ids, pos = ex["input_ids"], ex["positions"]
    s = int(np.argmax(ids == IMG))  # first image pad
    assert ids[s - 1] == VS and (ids[s : s + N_TOKENS] == IMG).all() and ids[s + N_TOKENS] == VE
    image_pos, e = pos[:, s : s + N_TOKENS], s + N_TOKENS  # e: <|vision_end|>
    if not config.depth.enabled:
        assert "depth" not in ex and not (ids == DPT).any() and not np.isin(ids, (DS, DE)).any()
    else:
        start, end = (VS, VE) if config.depth.markers == "vision" else (DS, DE)
        d = e + 2  # first <dpt_pad>
        assert ids[e + 1] == start and (ids[d : d + N_TOKENS] == DPT).all() and ids[d + N_TOKENS] == end
        assert (ids == DPT).sum() == N_TOKENS
        depth_pos = pos[:, d : d + N_TOKENS]
        if config.depth.positions == "aligned":  # the image's (t, h, w) ids; the end marker follows the start one
            np.testing.assert_array_equal(depth_pos, image_pos)
            assert (pos[:, d + N_TOKENS] == pos[:, e + 1] + 1).all()
        else:  # a second image: same grid shape, starting after the start marker
            np.testing.assert_array_equal(depth_pos - depth_pos[:, :1], image_pos - image_pos[:, :1])
            assert (depth_pos[:, 0] == pos[0, e + 1] + 1).all()
    _, params = reference
    batch = batch_for(config, tokenizer, frames)
    out = logits(config, for_config(params, config), batch)
    assert out.shape == (*batch.input_ids.shape, 151936) and np.isfinite(out).all()


def test_depth_encodings_reach_the_depth_tower(tokenizer, frames):
    """The three encodings give three different depth images, while the RGB patches stay the same."""
    pixels = {n: examples(variant(n), tokenizer, frames)[0] for n in ("spatialbot", "depth3ch", "xyz")}
    rgb = [p["rgb"]["pixel_values"] for p in pixels.values()]
    depth = [p["depth"]["pixel_values"] for p in pixels.values()]
    assert all(np.array_equal(rgb[0], r) for r in rgb[1:])
    assert not np.array_equal(depth[0], depth[1]) and not np.array_equal(depth[1], depth[2])


def test_host_only_switches_do_not_change_the_module():
    """The module (hence the parameter tree) depends on the tower and DeepStack switches only."""

    @functools.cache
    def tree(config: ModelConfig):
        shapes = jax.eval_shape(lambda: init_params(config, jax.random.key(0)))
        return jax.tree.map(lambda x: (x.shape, x.dtype), shapes)

    for name in VARIANTS:
        config = variant(name)
        assert tree(config) == tree(module_config(config)), name
    assert "depth_visual" in tree(variant("spatialbot")) and "depth_visual" not in tree(variant("shared"))


# --- the depth tower ------------------------------------------------------------------------------------------------


def test_shared_tower_has_one_set_of_vision_params():
    shapes = jax.eval_shape(lambda: init_params(variant("shared"), jax.random.key(0)))
    assert sorted(shapes) == ["language_model", "visual"]
    dual = jax.eval_shape(lambda: init_params(variant("spatialbot"), jax.random.key(0)))
    assert sorted(dual) == ["depth_visual", "language_model", "visual"]
    assert jax.tree.structure(dual["depth_visual"]) == jax.tree.structure(dual["visual"])


def test_depth_tower_from_rgb_gives_identical_features(reference):
    _, params = reference
    config = variant("spatialbot")
    copied = depth_tower_from_rgb(for_config(params, variant("shared")), config)
    rgb_leaves, depth_leaves = jax.tree.leaves(copied["visual"]), jax.tree.leaves(copied["depth_visual"])
    assert all(a is not b and np.array_equal(a, b) for a, b in zip(rgb_leaves, depth_leaves, strict=True))
    assert depth_tower_from_rgb(params, variant("shared")) is params  # nothing to add without a dual tower
    tower = VisionTower(config)
    inputs = example_batch(config).rgb | {"pixel_values": np.random.default_rng(1).standard_normal((4, 1536))}
    apply = jax.jit(lambda p: tower.apply({"params": p}, inputs))
    (m_rgb, ds_rgb), (m_dep, ds_dep) = apply(copied["visual"]), apply(copied["depth_visual"])
    np.testing.assert_array_equal(m_rgb, m_dep)
    np.testing.assert_array_equal(ds_rgb, ds_dep)


@pytest.mark.slow  # a full `init` compile: ~30 s on a busy 2-core CPU
def test_init_params_starts_the_depth_tower_as_a_copy():
    params = init_params(variant("spatialbot"), jax.random.key(0))
    for a, b in zip(jax.tree.leaves(params["visual"]), jax.tree.leaves(params["depth_visual"]), strict=True):
        np.testing.assert_array_equal(a, b)


def test_dual_tower_copied_from_rgb_equals_shared_tower(reference, tokenizer, frames):
    _, params = reference
    shared = variant("shared")
    batch = batch_for(shared, tokenizer, frames)
    dual = logits(variant("spatialbot"), depth_tower_from_rgb(for_config(params, shared), variant("spatialbot")), batch)
    np.testing.assert_array_equal(dual, logits(shared, for_config(params, shared), batch))
    # ...while the model's own (different) depth tower changes the answer.
    assert np.abs(logits(variant("spatialbot"), params, batch) - dual).max() > 1e-3


def test_check_batch_pairs_depth_pads_with_depth_images(tokenizer, frames):
    config = variant("spatialbot")
    batch = batch_for(config, tokenizer, frames)
    check_batch(batch, config)
    with pytest.raises(ValueError, match="<dpt_pad> tokens .* batch.depth give 0 merged tokens"):
        check_batch(batch.replace(depth=None), config)
    with pytest.raises(ValueError, match="batch.depth given, but the model config has depth.input = 'none'"):
        check_batch(batch, variant("none"))


# --- against the PyTorch SpatialPoint module ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["spatialbot", "no_depth_deepstack", "aligned", "shared"])
def test_logits_equal_torch_spatialpoint(name, reference, tokenizer, frames):
    state, params = reference
    config = variant(name)
    exs = examples(config, tokenizer, frames)
    batch = collate(exs, config.vision, padding_side="left", pad_token_id=151643)
    with torch.no_grad():
        theirs = torch_spatialpoint(config, state)(
            input_ids=torch.from_numpy(batch.input_ids).long(),
            attention_mask=torch.from_numpy(batch.attention_mask).long(),
            pixel_values=torch.from_numpy(np.concatenate([e["rgb"]["pixel_values"] for e in exs])),
            image_grid_thw=torch.from_numpy(np.concatenate([e["rgb"]["grid_thw"] for e in exs])),
            depth_pixel_values=torch.from_numpy(np.concatenate([e["depth"]["pixel_values"] for e in exs])),
            depth_grid_thw=torch.from_numpy(np.concatenate([e["depth"]["grid_thw"] for e in exs])),
        ).logits.numpy()
    ours = logits(config, for_config(params, config), batch)
    real = batch.attention_mask.astype(bool)
    assert np.abs(theirs[real]).max() > 1.0
    np.testing.assert_allclose(ours[real], theirs[real], rtol=0, atol=1e-4)
