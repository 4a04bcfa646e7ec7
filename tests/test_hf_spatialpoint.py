"""SpatialPoint through `sp_jax.hf`: `from_pretrained` / `logits` / `generate` with depth inputs against the PyTorch
SpatialPoint module, the lossless HF → sp-jax → HF round trip, and `sp-jax convert --depth` from a plain Qwen3-VL."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import transformers
from hf_reference import tiny_config, tiny_hf_model
from safetensors.numpy import load_file

from sp_jax import cli, hf
from sp_jax.hf.torch_spatialpoint import SpatialPointForConditionalGeneration
from sp_jax.models.config import DepthConfig
from sp_jax.models.model import spatialpoint_from_qwen3vl

# Compared with HF / PyTorch / float64 references at float32 tolerances (tests/conftest.py).
pytestmark = pytest.mark.highest_precision

PLAIN = tiny_config(tie_word_embeddings=False)
CONFIG = PLAIN.replace(depth={"input": "spatialbot"})
IMG, VS, VE = CONFIG.image_token_id, CONFIG.vision_start_token_id, CONFIG.vision_end_token_id
DS, DE, DPT = CONFIG.depth.start_token_id, CONFIG.depth.end_token_id, CONFIG.depth.pad_token_id
GRID = np.array([[1, 4, 4]])  # 4 merged tokens


def _hf_config(config) -> transformers.Qwen3VLConfig:
    out = transformers.Qwen3VLConfig(**config.to_hf_dict())
    for c in (out, out.vision_config, out.text_config):
        c._attn_implementation = "eager"
    return out


def _tensors(folder: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for f in sorted(folder.glob("*.safetensors")):
        out |= load_file(f)
    return out


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(torch SpatialPoint with a depth tower unlike the RGB one, its HF folder, the folder loaded by hf)."""
    torch_model = SpatialPointForConditionalGeneration(_hf_config(CONFIG)).eval()
    torch_model.load_state_dict(tiny_hf_model(PLAIN, seed=3).state_dict(), strict=False)
    torch_model.model.depth_visual.load_state_dict(tiny_hf_model(PLAIN, seed=4).model.visual.state_dict())
    folder = tmp_path_factory.mktemp("sp") / "hf"
    torch_model.save_pretrained(folder)
    return torch_model, folder, hf.from_pretrained(folder)


@pytest.fixture(scope="module")
def inputs():
    """Two left-padded prompts, each with an image and its depth image (HF processor-style numpy inputs)."""
    rng = np.random.default_rng(0)
    rows = []
    for n_text in (3, 7):
        text = rng.integers(0, 400, n_text).tolist()
        rows.append([VS, *[IMG] * 4, VE, DS, *[DPT] * 4, DE, *text])
    t = max(map(len, rows))
    ids = np.full((2, t), CONFIG.text.bos_token_id, np.int64)
    mask = np.zeros((2, t), np.int64)
    for i, r in enumerate(rows):
        ids[i, t - len(r) :], mask[i, t - len(r) :] = r, 1
    pixels = [rng.uniform(-1, 1, (32, CONFIG.vision.patch_dim)).astype(np.float32) for _ in "rd"]
    grid = np.concatenate([GRID, GRID])
    return dict(
        input_ids=ids,
        attention_mask=mask,
        pixel_values=pixels[0],
        image_grid_thw=grid,
        depth_pixel_values=pixels[1],
        depth_grid_thw=grid,
    )


def _torch(inputs):
    return {k: torch.from_numpy(v) for k, v in inputs.items()}


def test_from_pretrained_reads_the_spatialpoint_folder(exported):
    _, folder, model = exported
    assert model.config == CONFIG
    assert "spatialpoint" in json.loads((folder / "config.json").read_text())
    assert sorted(model.params) == ["depth_visual", "language_model", "lm_head", "visual"]


def test_logits_equal_torch_spatialpoint(exported, inputs):
    """Both sides take their depth positions from the same `rope_index`: for those this is a consistency check. The
    positions themselves are checked by hand (test_positions.py, test_torch_spatialpoint.py)."""
    torch_model, _, model = exported
    with torch.no_grad():
        theirs = torch_model(**_torch(inputs)).logits.numpy()
    ours = model.logits(**inputs)
    real = inputs["attention_mask"].astype(bool)
    assert np.abs(theirs[real]).max() > 1.0
    np.testing.assert_allclose(ours[real], theirs[real], rtol=0, atol=1e-4)
    # HF-style types (depth pads typed as text) and sp-jax's (typed 3) are both accepted.
    hf_types = (inputs["input_ids"] == IMG).astype(np.int64)
    np.testing.assert_array_equal(model.logits(**inputs, mm_token_type_ids=hf_types), ours)


def test_greedy_generate_equals_torch(exported, inputs):
    torch_model, _, model = exported
    with torch.no_grad():
        theirs = torch_model.generate(**_torch(inputs), max_new_tokens=4, do_sample=False).numpy()
    ours = model.generate(**inputs, max_new_tokens=4, eos_token_id=-1)
    np.testing.assert_array_equal(ours, theirs[:, : ours.shape[1]])
    assert ours.shape[1] == inputs["input_ids"].shape[1] + 4


def test_depth_inputs_are_checked(exported, inputs):
    _, _, model = exported
    no_depth = {k: v for k, v in inputs.items() if not k.startswith("depth_")}
    with pytest.raises(ValueError, match=r"8 <dpt_pad> tokens .* depth_grid_thw \[\] gives 0 merged depth tokens"):
        model.logits(**no_depth)
    with pytest.raises(ValueError, match="depth_pixel_values and depth_grid_thw must be given together"):
        model.logits(**{**inputs, "depth_grid_thw": None})
    plain = hf.Model(PLAIN, {k: v for k, v in model.params.items() if k != "depth_visual"})
    with pytest.raises(ValueError, match="depth_pixel_values given, but the model config has depth.input = 'none'"):
        plain.logits(**inputs)


def test_round_trip_hf_spjax_hf_is_tensor_equal(exported, tmp_path):
    _, folder, _ = exported
    assert cli.main(["convert", str(folder), str(tmp_path / "spjax"), "--to", "sp-jax"]) == 0
    assert cli.main(["convert", str(tmp_path / "spjax"), str(tmp_path / "hf"), "--to", "hf"]) == 0
    before, after = _tensors(folder), _tensors(tmp_path / "hf")
    assert before.keys() == after.keys() and any(k.startswith("model.depth_visual.") for k in after)
    for name in before:
        np.testing.assert_array_equal(after[name], before[name], err_msg=name)
    config = json.loads((tmp_path / "hf" / "config.json").read_text())
    assert config["spatialpoint"] == json.loads((folder / "config.json").read_text())["spatialpoint"]


@pytest.mark.parametrize("tied", [True, False])
def test_convert_plain_qwen3vl_to_spatialpoint(tied, tmp_path):
    plain = PLAIN.replace(tie_word_embeddings=tied)
    src = tmp_path / "plain"
    tiny_hf_model(plain, seed=5).save_pretrained(src)
    argv = ["convert", str(src), str(tmp_path / "sp"), "--to", "hf", "--depth", "xyz", "--depth-positions", "aligned"]
    assert cli.main(argv) == 0
    plain_t, sp_t = _tensors(src), _tensors(tmp_path / "sp")
    # The depth tower is the RGB tower; everything else is unchanged except the depth token rows.
    rgb = {k[len("model.visual.") :]: v for k, v in plain_t.items() if k.startswith("model.visual.")}
    for k, v in rgb.items():
        np.testing.assert_array_equal(sp_t[f"model.depth_visual.{k}"], v, err_msg=k)
    # The tiny vocabulary (512) cannot hold the real depth ids 151669-151671: it grows, new rows zero.
    ids = [151669, 151670, 151671]
    heads = ["model.language_model.embed_tokens.weight"] + ([] if tied else ["lm_head.weight"])
    for name in heads:
        want = np.zeros((151672, 64), np.float32)
        want[:512] = plain_t[name]
        want[ids] = plain_t[name].mean(axis=0)
        np.testing.assert_allclose(sp_t[name], want, rtol=1e-6, atol=1e-7, err_msg=name)
    others = set(plain_t) - set(heads)
    assert all(np.array_equal(sp_t[k], plain_t[k]) for k in others)
    # The result runs in the PyTorch SpatialPoint module with the requested switches.
    loaded = SpatialPointForConditionalGeneration.from_pretrained(tmp_path / "sp")
    assert loaded.model.sp_config.depth == DepthConfig(input="xyz", positions="aligned")
    assert loaded.config.text_config.vocab_size == 151672


def test_depth_flags_need_depth(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["convert", str(tmp_path), str(tmp_path / "x"), "--to", "hf", "--depth-tower", "shared"])
    assert "need --depth" in capsys.readouterr().err


def test_spatialpoint_from_qwen3vl_grows_a_small_vocabulary():
    params = {
        "visual": {"w": np.ones((2, 2), np.float32)},
        "language_model": {"embed_tokens": {"embedding": np.arange(512 * 4, dtype=np.float32).reshape(512, 4)}},
        "lm_head": {"kernel": np.ones((4, 512), np.float32)},
    }
    depth = DepthConfig(input="spatialbot", start_token_id=600, end_token_id=601, pad_token_id=602)
    config, out = spatialpoint_from_qwen3vl(PLAIN, params, depth)
    assert config.text.vocab_size == 603 and config.depth == depth
    table = np.asarray(out["language_model"]["embed_tokens"]["embedding"])
    assert table.shape == (603, 4)
    np.testing.assert_array_equal(table[:512], params["language_model"]["embed_tokens"]["embedding"])
    np.testing.assert_array_equal(table[512:600], 0)  # new, never-used rows
    np.testing.assert_allclose(table[600:], np.tile(table[:512].mean(0), (3, 1)))
    assert np.asarray(out["lm_head"]["kernel"]).shape == (4, 603)
    assert np.array_equal(out["depth_visual"]["w"], params["visual"]["w"])
    # Ids inside the table (Qwen's padded rows): the table keeps its size, rows above the ids stay as they were.
    inside = DepthConfig(input="spatialbot", start_token_id=506, end_token_id=507, pad_token_id=508)
    config, out = spatialpoint_from_qwen3vl(PLAIN, params, inside)
    table, old = np.asarray(out["language_model"]["embed_tokens"]["embedding"]), np.arange(512 * 4).reshape(512, 4)
    assert config.text.vocab_size == 512
    np.testing.assert_allclose(table[506:509], np.tile(old[:506].mean(0), (3, 1)))
    np.testing.assert_array_equal(np.delete(table, [506, 507, 508], 0), np.delete(old, [506, 507, 508], 0))
    with pytest.raises(ValueError, match="already has depth.input = 'spatialbot'"):
        spatialpoint_from_qwen3vl(config, out, depth)
