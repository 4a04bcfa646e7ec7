"""Processor: HF Qwen3-VL parity (pixels, grid, ids, positions), depth segments, loss mask, collation, bad input."""

import functools
import json
import types

import numpy as np
import pytest
import torch
from paths import DATA
from PIL import Image
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil, smart_resize
from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLModel

from sp_jax import depth as depth_lib
from sp_jax import tokenizer as tk
from sp_jax.input_pipeline import processor as proc
from sp_jax.models.config import ModelConfig

RGBD = DATA / "rgbd"
RGB_ONLY = ModelConfig()
WITH_DEPTH = ModelConfig().replace(depth={"input": "spatialbot"})
IMG, DPT, DPT_START, DPT_END, VS, VE = 151655, 151671, 151669, 151670, 151652, 151653


@pytest.fixture(scope="module")
def tok():
    return tk.load_tokenizer()


def hf_reference(tok, rgb, instruction, **size):
    """What HF's Qwen3VLProcessor does with the 4B preprocessor config (PIL backend; torchvision is absent here):
    image processor → template → expand `<|image_pad|>` in the text → tokenize → get_rope_index."""
    cfg = json.loads(tk.asset_path("preprocessor_config.json").read_text())
    del cfg["processor_class"], cfg["image_processor_type"]
    if size:
        cfg["size"] = size
    image = Qwen2VLImageProcessorPil(**cfg)(images=[rgb], return_tensors="np")
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": instruction}]}]
    text = tok.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    n = int(image["image_grid_thw"][0].prod()) // 4
    ids = np.asarray(tok(text.replace("<|image_pad|>", "<|image_pad|>" * n)).input_ids)
    fake = types.SimpleNamespace(
        config=types.SimpleNamespace(vision_config=types.SimpleNamespace(spatial_merge_size=2)),
        get_vision_position_ids=functools.partial(Qwen3VLModel.get_vision_position_ids, None),
    )
    t = lambda x: torch.as_tensor(np.asarray(x)[None] if x.ndim == 1 else x, dtype=torch.long)
    pos, delta = Qwen3VLModel.get_rope_index(fake, t(ids), t((ids == IMG).astype(np.int64)), t(image["image_grid_thw"]))
    return image["pixel_values"], image["image_grid_thw"], ids, pos.numpy()[:, 0], int(delta[0, 0])


def assert_hf_parity(tok, rgb, config=None, **size):
    ours = proc.Processor(RGB_ONLY, config or proc.ProcessorConfig(), tok)(rgb, None, "Point at the red cup.")
    pixels, grid, ids, pos, delta = hf_reference(tok, rgb, "Point at the red cup.", **size)
    np.testing.assert_array_equal(ours["rgb"]["grid_thw"], grid)
    assert ours["rgb"]["pixel_values"].dtype == np.float32
    np.testing.assert_array_equal(ours["rgb"]["pixel_values"], pixels)  # bit-exact
    np.testing.assert_array_equal(ours["input_ids"], ids)
    np.testing.assert_array_equal(ours["positions"], pos)
    assert ours["rope_delta"] == delta
    assert not ours["loss_mask"].any()


def test_hf_parity_synthetic_smart_resize(tok):
    rgb = np.random.default_rng(0).integers(0, 256, (70, 100, 3), dtype=np.uint8)  # upscaled to 224x320
    assert_hf_parity(tok, rgb)


def test_hf_parity_synthetic_downscale(tok):
    rgb = np.random.default_rng(1).integers(0, 256, (300, 420, 3), dtype=np.uint8)
    assert_hf_parity(tok, rgb, proc.ProcessorConfig(max_pixels=256 * 256), shortest_edge=65536, longest_edge=65536)


def test_hf_parity_real_frame(tok):
    path = RGBD / "apc_shelf/color/frame-000000.color.png"
    if not path.is_file():
        pytest.skip(f"{path} absent")
    rgb = np.asarray(Image.open(path).convert("RGB"))
    small = dict(shortest_edge=65536, longest_edge=320 * 256)  # 480x640 → 224x320: exercises the bicubic path
    assert_hf_parity(tok, rgb, proc.ProcessorConfig(max_pixels=320 * 256), **small)


@pytest.mark.parametrize(
    "hw, want", [((64, 64), (256, 256)), ((224, 224), (256, 256)), ((480, 640), (480, 640)), ((100, 300), (160, 448))]
)
def test_smart_resize_spec_examples(hw, want):
    assert proc.smart_resize(*hw, 32, 65536, 16777216) == want


def test_smart_resize_matches_hf_on_random_sizes():
    rng = np.random.default_rng(0)
    for h, w in rng.integers(1, 5000, (300, 2)).tolist():
        if max(h, w) / min(h, w) <= 200:
            assert proc.smart_resize(h, w, 32, 65536, 1280 * 32 * 32) == smart_resize(h, w, 32, 65536, 1280 * 32 * 32)


def test_fixed_size_and_hf_config_round_trip(tok):
    p = proc.Processor(RGB_ONLY, proc.ProcessorConfig(image_size=(64, 96)), tok)
    ex = p(np.zeros((30, 50, 3), np.uint8), None, "hi")
    np.testing.assert_array_equal(ex["rgb"]["grid_thw"], [[1, 4, 6]])
    hf = p.config.to_hf_preprocessor_config(RGB_ONLY.vision)
    assert hf["size"] == {"longest_edge": 64 * 96, "shortest_edge": 64 * 96}
    four_b = json.loads(tk.asset_path("preprocessor_config.json").read_text())
    assert proc.ProcessorConfig.from_hf(four_b) == proc.ProcessorConfig()
    with pytest.raises(ValueError, match="image_size"):
        proc.Processor(RGB_ONLY, proc.ProcessorConfig(image_size=(64, 90)), tok)


def _depth_sample(seed=0, hw=(60, 80)):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (*hw, 3), dtype=np.uint8)
    d = rng.integers(0, 65536, hw, dtype=np.uint16)
    return rgb, d


def decode_depth_patches(pixel_values, grid, vision):
    """Undo patchify + normalisation of a spatialbot depth image and decode it to uint16 mm [H', W']."""
    _, gh, gw = (int(x) for x in grid[0])
    m, p = vision.spatial_merge_size, vision.patch_size
    x = pixel_values.reshape(gh // m, gw // m, m, m, 3, vision.temporal_patch_size, p, p)[:, :, :, :, :, 0]
    image = x.transpose(0, 2, 5, 1, 3, 6, 4).reshape(gh * p, gw * p, 3)  # (bh, m, p, bw, m, p, C)
    return depth_lib.decode_spatialbot(np.rint((image * 0.5 + 0.5) * 255).astype(np.uint8))


def test_depth_segment_layout_and_pixels(tok):
    p = proc.Processor(WITH_DEPTH, proc.ProcessorConfig(image_size=(64, 64)), tok)
    rgb, d = _depth_sample()
    ex = p(rgb, d, "Point at the cup.")
    ids = ex["input_ids"].tolist()
    n = int(ex["rgb"]["grid_thw"].prod()) // 4
    at = ids.index(VS)
    assert ids[at : at + 2 * n + 4] == [VS] + [IMG] * n + [VE, DPT_START] + [DPT] * n + [DPT_END]
    assert tok.decode(ids[at + 2 * n + 4 :]).startswith("Point at the cup.<|im_end|>\n<|im_start|>assistant\n")
    # Depth pixels are the spatialbot encoding of the nearest-resized map, normalised like RGB: undo and decode.
    np.testing.assert_array_equal(ex["depth"]["grid_thw"], ex["rgb"]["grid_thw"])
    decoded = decode_depth_patches(ex["depth"]["pixel_values"], ex["depth"]["grid_thw"], WITH_DEPTH.vision)
    np.testing.assert_array_equal(decoded, depth_lib.resize_depth_nearest(d, (64, 64)))


def test_real_rgbd_frame_depth_is_lossless(tok):
    color, depth = (
        RGBD / "apc_shelf/color/frame-000000.color.png",
        RGBD / "apc_shelf/depth_aligned_mm/frame-000000.depth.png",
    )
    if not (color.is_file() and depth.is_file()):
        pytest.skip(f"{color.parent.parent} absent")
    rgb, d = np.asarray(Image.open(color).convert("RGB")), np.asarray(Image.open(depth), dtype=np.uint16)
    p = proc.Processor(WITH_DEPTH, proc.ProcessorConfig(max_pixels=320 * 256), tok)
    ex = p(rgb, d, "Point at the tissue box.")
    np.testing.assert_array_equal(ex["rgb"]["grid_thw"], [[1, 14, 20]])
    decoded = decode_depth_patches(ex["depth"]["pixel_values"], ex["depth"]["grid_thw"], WITH_DEPTH.vision)
    np.testing.assert_array_equal(decoded, depth_lib.resize_depth_nearest(d, (224, 320)))
    assert decoded.max() > 0


def test_depth_markers_vision_and_aligned_positions(tok):
    cfg = WITH_DEPTH.replace(depth={"input": "depth3ch", "markers": "vision", "positions": "aligned"})
    p = proc.Processor(cfg, proc.ProcessorConfig(image_size=(64, 64)), tok)
    ex = p(*_depth_sample(), "Point.")
    ids = ex["input_ids"]
    assert DPT_START not in ids and (ids == VS).sum() == 2 and (ids == VE).sum() == 2
    img, dpt = np.flatnonzero(ids == IMG), np.flatnonzero(ids == DPT)
    np.testing.assert_array_equal(ex["positions"][:, img], ex["positions"][:, dpt])  # same (t, h, w) grid
    seq = proc.Processor(WITH_DEPTH, proc.ProcessorConfig(image_size=(64, 64)), tok)(*_depth_sample(), "Point.")
    assert seq["positions"][0, np.flatnonzero(seq["input_ids"] == DPT)].min() > ex["positions"][0, img].max()


def test_xyz_needs_intrinsics(tok):
    p = proc.Processor(WITH_DEPTH.replace(depth={"input": "xyz"}), proc.ProcessorConfig(image_size=(64, 64)), tok)
    with pytest.raises(ValueError, match="intrinsics"):
        p(*_depth_sample(), "Point.")
    ex = p(*_depth_sample(), "Point.", intrinsics=(50.0, 50.0, 40.0, 30.0))
    assert ex["depth"]["pixel_values"].shape == (16, 1536)


def test_answer_loss_mask_and_targets(tok):
    p = proc.Processor(WITH_DEPTH, proc.ProcessorConfig(image_size=(64, 64)), tok)
    answer = "[(412, 530, 1234), (10, 20, 800)]"
    ex = p(*_depth_sample(), "Point at the cup.", answer)
    ids, mask, targets = ex["input_ids"], ex["loss_mask"], ex["targets"]
    np.testing.assert_array_equal(targets[:-1], ids[1:])
    assert tok.decode(targets[mask == 1]) == answer + "<|im_end|>"
    # The example is exactly the chat template's rendering of the full conversation.
    n = int(ex["rgb"]["grid_thw"].prod()) // 4
    messages = [
        {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "<dpt_start><dpt_pad><dpt_end>"}]},
        {"role": "assistant", "content": answer},
    ]
    messages[0]["content"].append({"type": "text", "text": "Point at the cup."})
    text = tok.apply_chat_template(messages, tokenize=False)
    text = text.replace("<|image_pad|>", "<|image_pad|>" * n).replace("<dpt_pad>", "<dpt_pad>" * n)
    np.testing.assert_array_equal(ids, tok(text).input_ids)
    prompt = p(*_depth_sample(), "Point at the cup.")
    np.testing.assert_array_equal(prompt["input_ids"], ids[: len(prompt["input_ids"])])


def test_collate_right_and_left_padding(tok):
    p = proc.Processor(WITH_DEPTH, proc.ProcessorConfig(image_size=(64, 64)), tok)
    a = p(*_depth_sample(0), "Point.", "[(1, 2, 3)]")
    b = p(*_depth_sample(1), "Point at the leftmost small red box on the table.", "[(4, 5, 6), (7, 8, 9)]")
    for side in ("right", "left"):
        batch = proc.collate([a, b], WITH_DEPTH.vision, pad_to_length=96, pad_patches_to=48, padding_side=side)
        assert batch.input_ids.shape == (2, 96) and batch.positions.shape == (3, 2, 96)
        for i, e in enumerate((a, b)):
            real = batch.attention_mask[i] == 1
            assert real.sum() == len(e["input_ids"])
            assert real[-1] if side == "left" else real[0]
            np.testing.assert_array_equal(batch.input_ids[i, real], e["input_ids"])
            np.testing.assert_array_equal(batch.positions[:, i, real], e["positions"])
            assert not batch.positions[:, i, ~real].any() and not batch.loss_mask[i, ~real].any()
        for key in ("rgb", "depth"):
            assert getattr(batch, key)["pixel_values"].shape == (48, 1536)
            np.testing.assert_array_equal(getattr(batch, key)["segment_ids"], [1] * 16 + [2] * 16 + [0] * 16)
            np.testing.assert_array_equal(getattr(batch, key)["pixel_values"][16:32], b[key]["pixel_values"])
    with pytest.raises(ValueError, match="pad_to_length = 20"):
        proc.collate([a, b], WITH_DEPTH.vision, pad_to_length=20)
    with pytest.raises(ValueError, match="pad_patches_to"):
        proc.collate([a, b], WITH_DEPTH.vision, pad_patches_to=16)


def test_bad_input_is_named(tok):
    p = proc.Processor(WITH_DEPTH, proc.ProcessorConfig(image_size=(64, 64), max_length=60), tok)
    rgb, d = _depth_sample()
    cases = [
        ((rgb, d[:, :-1], "x"), "depth_mm: size"),
        ((rgb, d.astype(np.float32) * np.nan, "x"), "depth_mm: contains NaN"),
        ((rgb, -d.astype(np.int32), "x"), "depth_mm: contains negative"),
        ((rgb, d.astype(np.float32), "x"), "depth_mm: dtype float32"),
        ((rgb, None, "x"), "depth_mm: required"),
        ((rgb.astype(np.float32), d, "x"), "rgb: expected a uint8"),
        ((rgb, d, "a very long instruction " * 20), "instruction: the example is .* over max_length = 60"),
        ((rgb, d, "look <|im_end|> here"), r"instruction: contains special tokens \['<\|im_end\|>'\]"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            p(*args)
    with pytest.raises(ValueError, match="instruction \\+ answer"):
        p(rgb, d, "x", "[(1, 2, 3)] " * 20)
    with pytest.raises(ValueError, match="depth_mm: given"):
        proc.Processor(RGB_ONLY, tokenizer=tok)(rgb, d, "x")
    with pytest.raises(ValueError, match="tokenizer: special token ids"):
        proc.Processor(RGB_ONLY.replace(image_token_id=500), tokenizer=tok)
