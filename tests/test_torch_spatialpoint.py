"""The PyTorch SpatialPoint module against stock transformers Qwen3-VL.

Reference: stock `Qwen3VLForConditionalGeneration` with the same weights, given the depth segment as a second image
whose features come from the depth tower (through `mm_encoder_outputs`) and the M-RoPE positions written out by hand.
So the depth merge, the joint DeepStack and the depth positions are checked against code this module did not write.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
import transformers
from hf_reference import tiny_config, tiny_hf_model
from transformers.models.qwen3_vl.modeling_qwen3_vl import BaseModelOutputWithDeepstackFeatures

from sp_jax.hf.torch_spatialpoint import SpatialPointForConditionalGeneration

BASE = tiny_config()
IMG, VS, VE = BASE.image_token_id, BASE.vision_start_token_id, BASE.vision_end_token_id
DS, DE, DPT = BASE.depth.start_token_id, BASE.depth.end_token_id, BASE.depth.pad_token_id
GRID = torch.tensor([[1, 4, 4]])  # 16 patches -> 2 x 2 = 4 merged tokens per image
# Sample 0; sample 1 is the same prompt two tokens shorter, left-padded by two.
IDS = [10, 11, VS, *[IMG] * 4, VE, DS, *[DPT] * 4, DE, 12, 13]
T = len(IDS)
_IMAGE_THW = [(3, 3, 3), (3, 3, 4), (3, 4, 3), (3, 4, 4)]
# (T, H, W) per token of sample 0, by hand (module docstring of input_pipeline/positions.py).
POSITIONS = {
    "sequential": [*[(p,) * 3 for p in (0, 1, 2)], *_IMAGE_THW, (5,) * 3, (6,) * 3]
    + [(7, 7, 7), (7, 7, 8), (7, 8, 7), (7, 8, 8)]
    + [(p,) * 3 for p in (9, 10, 11)],
    "aligned": [*[(p,) * 3 for p in (0, 1, 2)], *_IMAGE_THW, (5,) * 3, (6,) * 3, *_IMAGE_THW]
    + [(p,) * 3 for p in (7, 8, 9)],
}


def _hf_config(config) -> transformers.Qwen3VLConfig:
    hf_config = transformers.Qwen3VLConfig(**config.to_hf_dict())
    for c in (hf_config, hf_config.vision_config, hf_config.text_config):
        c._attn_implementation = "eager"
    return hf_config


@pytest.fixture(scope="module")
def stock() -> transformers.Qwen3VLForConditionalGeneration:
    return tiny_hf_model(BASE)


@pytest.fixture(scope="module")
def other_tower() -> dict[str, torch.Tensor]:
    """A second fully random vision tower: a trained depth tower no longer equals the RGB one."""
    return tiny_hf_model(BASE, seed=1).model.visual.state_dict()


@pytest.fixture(scope="module")
def inputs() -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(0)
    pixels = [torch.from_numpy(rng.standard_normal((2 * 16, BASE.vision.patch_dim)).astype(np.float32)) for _ in "rd"]
    pad = 0
    ids = torch.tensor([IDS, [pad, pad, *IDS[:-2]]])
    mask = torch.ones_like(ids)
    mask[1, :2] = 0
    grid = torch.cat([GRID, GRID])
    return dict(
        input_ids=ids,
        attention_mask=mask,
        pixel_values=pixels[0],
        image_grid_thw=grid,
        depth_pixel_values=pixels[1],
        depth_grid_thw=grid,
    )


def _expected_positions(rule: str) -> torch.Tensor:
    """[3, 2, T] for the two-sample batch: sample 1 has zeros at its pads, then sample 0's first T-2 positions."""
    p0 = torch.tensor(POSITIONS[rule]).T  # [3, T]
    p1 = torch.cat([torch.zeros(3, 2, dtype=p0.dtype), p0[:, :-2]], 1)
    return torch.stack([p0, p1], 1)


def _spatialpoint(stock, other_tower, **depth) -> SpatialPointForConditionalGeneration:
    config = BASE.replace(depth={"input": "spatialbot", **depth})
    model = SpatialPointForConditionalGeneration(_hf_config(config)).eval()
    result = model.load_state_dict(stock.state_dict(), strict=False)
    assert not result.unexpected_keys
    if config.depth.tower == "dual":
        assert result.missing_keys and all(k.startswith("model.depth_visual.") for k in result.missing_keys)
        model.model.depth_visual.load_state_dict(other_tower)
    else:
        assert not result.missing_keys
    return model


def _tower_features(tower, pixels: torch.Tensor, grid: torch.Tensor) -> tuple[list[torch.Tensor], list[list]]:
    """Per image: merged features, and per DeepStack layer the per-image features."""
    with torch.no_grad():
        out = tower(pixels, grid_thw=grid, return_dict=True)
    sizes = (grid.prod(-1) // 4).tolist()
    return list(out.pooler_output.split(sizes)), [list(f.split(sizes)) for f in out.deepstack_features]


def _reference_logits(stock, depth_tower, inputs, rule: str, deepstack: bool) -> torch.Tensor:
    """Stock Qwen3-VL, the depth segment fed as an extra image per sample with the depth tower's features."""
    rgb, rgb_ds = _tower_features(stock.model.visual, inputs["pixel_values"], inputs["image_grid_thw"])
    dep, dep_ds = _tower_features(depth_tower, inputs["depth_pixel_values"], inputs["depth_grid_thw"])
    if not deepstack:
        dep_ds = [[torch.zeros_like(f) for f in layer] for layer in dep_ds]
    # Image order in the sequence: sample 0 rgb, sample 0 depth, sample 1 rgb, sample 1 depth.
    encoded = BaseModelOutputWithDeepstackFeatures(
        pooler_output=(rgb[0], dep[0], rgb[1], dep[1]),
        deepstack_features=[(r[0], d[0], r[1], d[1]) for r, d in zip(rgb_ds, dep_ds, strict=True)],
    )
    ids = inputs["input_ids"].masked_fill(inputs["input_ids"] == DPT, IMG)
    with torch.no_grad():
        return stock(
            input_ids=ids,
            attention_mask=inputs["attention_mask"],
            position_ids=_expected_positions(rule),
            mm_encoder_outputs={"image": encoded},
        ).logits


@pytest.mark.slow  # a fresh interpreter importing torch + transformers: ~20 s on a busy 2-core machine
def test_importable_without_jax():
    code = "import sys, sp_jax.hf.torch_spatialpoint; sys.exit('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_depth_tower_starts_as_a_copy_of_the_rgb_tower(inputs):
    model = SpatialPointForConditionalGeneration(_hf_config(BASE.replace(depth={"input": "spatialbot"}))).eval()
    rgb, dep = model.model.visual.state_dict(), model.model.depth_visual.state_dict()
    assert rgb.keys() == dep.keys() and all(torch.equal(rgb[k], dep[k]) for k in rgb)
    assert rgb["blocks.0.attn.qkv.weight"].data_ptr() != dep["blocks.0.attn.qkv.weight"].data_ptr()  # not shared
    with torch.no_grad():
        grid, pixels = inputs["image_grid_thw"], inputs["pixel_values"]
        rgb_features = torch.cat(model.model.get_image_features(pixels, grid, return_dict=True).pooler_output)
        depth_features, _ = model.model.get_depth_features(pixels, grid)
    torch.testing.assert_close(depth_features, rgb_features, rtol=0, atol=0)


@pytest.mark.parametrize("rule", ["sequential", "aligned"])
def test_rope_index_matches_hand_written_positions(stock, other_tower, inputs, rule):
    model = _spatialpoint(stock, other_tower, positions=rule)
    positions, deltas = model.model.get_rope_index(
        inputs["input_ids"],
        image_grid_thw=inputs["image_grid_thw"],
        attention_mask=inputs["attention_mask"],
        depth_grid_thw=inputs["depth_grid_thw"],
    )
    torch.testing.assert_close(positions, _expected_positions(rule), rtol=0, atol=0)
    last = 11 if rule == "sequential" else 9  # highest position id of sample 0
    assert deltas.tolist() == [[last + 1 - T], [last - 1 - (T - 2)]]


@pytest.mark.parametrize(
    "tower, deepstack, rule",
    [
        ("dual", True, "sequential"),
        ("dual", False, "sequential"),
        ("dual", True, "aligned"),
        ("shared", True, "sequential"),
        ("shared", False, "aligned"),
    ],
)
def test_logits_equal_stock_qwen3vl_with_depth_as_extra_image(stock, other_tower, inputs, tower, deepstack, rule):
    model = _spatialpoint(stock, other_tower, tower=tower, deepstack=deepstack, positions=rule)
    assert hasattr(model.model, "depth_visual") == (tower == "dual")
    with torch.no_grad():
        logits = model(**inputs).logits
    reference = _reference_logits(stock, model.model.depth_tower, inputs, rule, deepstack)
    mask = inputs["attention_mask"].bool()
    assert logits.abs().max() > 1.0  # a real signal, not near-zero logits
    torch.testing.assert_close(logits[mask], reference[mask], rtol=0, atol=1e-5)


def test_depth_deepstack_switch_changes_the_output(stock, other_tower, inputs):
    with torch.no_grad():
        on = _spatialpoint(stock, other_tower, deepstack=True)(**inputs).logits
        off = _spatialpoint(stock, other_tower, deepstack=False)(**inputs).logits
    assert (on - off).abs().max() > 1e-2


def test_without_depth_it_is_stock_qwen3vl(stock, inputs):
    model = SpatialPointForConditionalGeneration(_hf_config(BASE)).eval()
    model.load_state_dict(stock.state_dict())
    assert not hasattr(model.model, "depth_visual")
    rgb_only = {k: inputs[k] for k in ("attention_mask", "pixel_values", "image_grid_thw")}
    ids = inputs["input_ids"].masked_fill(inputs["input_ids"] == DPT, 20)  # depth pads are plain text here
    with torch.no_grad():
        ours = model(input_ids=ids, **rgb_only).logits
        theirs = stock(input_ids=ids, mm_token_type_ids=(ids == IMG).int(), **rgb_only).logits
    torch.testing.assert_close(ours, theirs, rtol=0, atol=0)
    with pytest.raises(ValueError, match="no spatialpoint depth input"):
        model(input_ids=ids, depth_pixel_values=inputs["depth_pixel_values"], depth_grid_thw=inputs["depth_grid_thw"])


def test_placeholder_count_mismatch_is_a_clear_error(stock, other_tower, inputs):
    model = _spatialpoint(stock, other_tower)
    bad = dict(inputs, input_ids=inputs["input_ids"].masked_fill(inputs["input_ids"] == DPT, 20))
    with pytest.raises(ValueError, match="depth features and depth placeholder tokens do not match"):
        model(**bad)


def test_generate_matches_teacher_forced_forward(stock, other_tower, inputs):
    """KV-cache decoding continues the depth-aware positions (rope deltas) and encodes depth only at prefill; the
    token types M-RoPE needs are derived from the ids (stock generate would silently use 1D positions without them)."""
    model = _spatialpoint(stock, other_tower, positions="aligned")
    with torch.no_grad():
        out = model.generate(
            **inputs,
            max_new_tokens=3,
            do_sample=False,
            output_logits=True,
            return_dict_in_generate=True,
        )
        mask = torch.cat([inputs["attention_mask"], torch.ones(2, 3, dtype=torch.long)], 1)
        full = model(**dict(inputs, input_ids=out.sequences, attention_mask=mask)).logits
    stepped = torch.stack(out.logits, 1)  # [B, 3, V]
    torch.testing.assert_close(stepped, full[:, T - 1 : T + 2], rtol=0, atol=1e-4)


@pytest.mark.parametrize("tower", ["dual", "shared"])
def test_save_and_load_pretrained(stock, other_tower, inputs, tmp_path, tower):
    model = _spatialpoint(stock, other_tower, tower=tower)
    model.save_pretrained(tmp_path)
    loaded = SpatialPointForConditionalGeneration.from_pretrained(tmp_path, attn_implementation="eager").eval()
    names = set(loaded.state_dict())
    assert any(n.startswith("model.depth_visual.") for n in names) == (tower == "dual")
    assert loaded.model.sp_config == model.model.sp_config
    with torch.no_grad():
        torch.testing.assert_close(loaded(**inputs).logits, model(**inputs).logits, rtol=0, atol=0)
