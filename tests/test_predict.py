"""`sp-jax predict` / `Sampler.predict`.

End to end: a tiny random model exported to an HF folder (with tokenizer and a small-image preprocessor config) runs
on the real TUM RGB-D frame of ../shared/data/rgbd (skipped when absent). The answer paths (points, 2-tuples, no
point) are checked with `ScriptedSampler`, a sampler whose `generate` returns a fixed answer, so the parsing and
back-projection are compared with hand-computed camera-frame points.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import flax.linen as nn
import jax
import numpy as np
import pytest
from hf_reference import tiny_config
from paths import DATA
from PIL import Image

from sp_jax import cli
from sp_jax import depth as depth_lib
from sp_jax import predict as predict_lib
from sp_jax import tokenizer as tokenizer_lib
from sp_jax.hf import checkpoint
from sp_jax.input_pipeline.processor import Processor, ProcessorConfig
from sp_jax.models.model import init_params
from sp_jax.points import Prediction
from sp_jax.sampler import Sampler

RGBD = DATA / "rgbd" / "tum"
needs_rgbd = pytest.mark.skipif(not RGBD.is_dir(), reason="real RGB-D frames (../shared/data/rgbd) not present")
TUM_K = (525.0, 525.0, 319.5, 239.5)  # PROVENANCE: PrimeSense defaults used by Open3D for these frames
TUM_SCALE = 0.2  # TUM_depth.png is metres * 5000 -> mm per unit = 1000 / 5000

# Real Qwen3-VL token ids (the tokenizer's), with a tiny network and the full 151936-row vocabulary.
REAL_IDS = dict(image_token_id=151655, video_token_id=151656, vision_start_token_id=151652, vision_end_token_id=151653)
# Smart-resize target of a 640x480 frame with this area cap: 96x160 -> 6x10 patches, 15 merged tokens per segment.
SMALL = ProcessorConfig(min_pixels=32 * 32, max_pixels=160 * 128)


def real_token_config(depth_input: str = "none"):
    return tiny_config(
        text={"vocab_size": 151936, "bos_token_id": 151643, "eos_token_id": 151645},
        depth={"input": depth_input, "start_token_id": 151669, "end_token_id": 151670, "pad_token_id": 151671},
        **REAL_IDS,
    )


@pytest.fixture(scope="module")
def tokenizer():
    return tokenizer_lib.load_tokenizer()


@pytest.fixture(scope="module")
def tum() -> tuple[np.ndarray, np.ndarray]:
    if not RGBD.is_dir():
        pytest.skip("real RGB-D frames not present")
    return predict_lib.load_rgb(RGBD / "TUM_color.png"), predict_lib.load_depth(RGBD / "TUM_depth.png")


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    """A tiny random SpatialPoint (SpatialBot depth, dual tower) exported as an HF folder with tokenizer and
    preprocessor files."""
    config = real_token_config("spatialbot")
    params = random_params(config)
    folder = tmp_path_factory.mktemp("tiny") / "model"

    def extra(tmp: Path) -> None:
        tokenizer_lib.save_tokenizer_files(tmp, preprocessor_config=SMALL.to_hf_preprocessor_config(config.vision))

    return checkpoint.save_hf_folder(config, params, folder, write_extra=extra)


def random_params(config, seed: int = 0) -> dict:
    """Random parameters of `config`'s tree without running `init` (which costs ~1 min on a busy 2-core CPU)."""
    rng = np.random.default_rng(seed)
    shapes = nn.unbox(jax.eval_shape(lambda: init_params(config, jax.random.key(0))))

    def draw(path, leaf):
        noise = 0.05 * rng.standard_normal(leaf.shape, dtype=np.float32)
        return noise + 1 if jax.tree_util.keystr(path).endswith("['scale']") else noise

    return jax.tree_util.tree_map_with_path(draw, shapes)


class ScriptedSampler(Sampler):
    """A sampler whose `generate` answers `answer` + `<|im_end|>`; it records the batch and sampling it got."""

    def __init__(self, processor: Processor, answer: str):
        super().__init__(processor.model_config, None, processor)
        self.answer_text = answer
        self.calls: list[dict] = []

    def generate(self, batch, max_new_tokens, sampling, rng=None, eos_ids=None, pad_id=None):
        self.calls.append(dict(batch=batch, sampling=sampling, rng=rng))
        new = self.processor.tokenizer(self.answer_text).input_ids + [self.config.text.eos_token_id]
        return np.asarray([new])


@pytest.fixture(scope="module")
def depth_processor(tokenizer) -> Processor:
    return Processor(real_token_config("spatialbot"), SMALL, tokenizer)


def _scripted(processor: Processor, answer: str) -> ScriptedSampler:
    return ScriptedSampler(processor, answer)


@needs_rgbd
def test_depth_scale_reproduces_the_derived_mm_map(tum):
    """TUM_depth_mm.png is PROVENANCE's round(value / 5) of TUM_depth.png: --depth-scale 0.2 must give it exactly."""
    _, raw = tum
    expected = predict_lib.load_depth(RGBD / "TUM_depth_mm.png")
    np.testing.assert_array_equal(depth_lib.units_to_mm(raw, TUM_SCALE, "depth_mm"), expected)


@needs_rgbd
def test_points_are_parsed_and_back_projected(tokenizer, depth_processor, tum):
    rgb, raw = tum
    model = _scripted(depth_processor, "[(500, 500, 1000), (0, 999, 2500), (250, 100)] and (1200, 5, 7)")
    pred = model.predict(rgb, raw, "Where?", TUM_K, depth_scale_mm=TUM_SCALE)
    assert pred.points == [(500, 500, 1000), (0, 999, 2500), (250, 100, None)]
    # x = u * 640 / 1000, y = v * 480 / 1000; X = (x - cx) Z / fx, Y = (y - cy) Z / fy.
    expected = [
        [(320 - 319.5) * 1.0 / 525, (240 - 239.5) * 1.0 / 525, 1.0],
        [(0 - 319.5) * 2.5 / 525, (479.52 - 239.5) * 2.5 / 525, 2.5],
    ]
    np.testing.assert_allclose(pred.xyz_m[:2], expected, rtol=0, atol=1e-12)
    assert np.isnan(pred.xyz_m[2]).all()
    assert [f for f, _ in pred.dropped] == ["(1200, 5, 7)"]
    assert pred.image_size == (640, 480)
    # The model got both segments: the depth patches are the SpatialBot encoding of the resized mm map.
    (call,) = model.calls
    batch = call["batch"]
    for images in (batch.rgb, batch.depth):  # one 6x10-patch image each (the rest is bucket padding)
        assert images["pixel_values"].shape[1] == 1536 and (images["segment_ids"] > 0).sum() == 60
        np.testing.assert_array_equal(images["positions"][:60].max(0) + 1, [6, 10])
    n_depth = int((batch.input_ids == 151671).sum())
    assert n_depth == int((batch.input_ids == REAL_IDS["image_token_id"]).sum()) == 15
    assert not call["sampling"].do_sample
    summary = pred.summary()
    assert "point 0: (u, v, Z) = (500, 500, 1000)" in summary and "no Z (2-tuple)" in summary


@needs_rgbd
def test_answer_without_points_is_reported_not_raised(tokenizer, depth_processor, tum):
    rgb, raw = tum
    model = _scripted(depth_processor, "I cannot see a mug. [(12, 34, 5")
    pred = model.predict(rgb, raw, "Where?", TUM_K, depth_scale_mm=TUM_SCALE)
    assert pred.points == [] and pred.xyz_m.shape == (0, 3)
    assert "no parsable point in the answer" in pred.summary()
    assert json.loads(json.dumps(pred.to_json()))["points"] == []


def test_paper_sampling_is_passed_to_generate(depth_processor):
    model = _scripted(depth_processor, "[(1, 2, 3)]")
    rgb, depth = np.zeros((64, 64, 3), np.uint8), np.full((64, 64), 900, np.uint16)
    model.predict(rgb, depth, "x", TUM_K, do_sample=True, seed=7)
    call = model.calls[0]
    s = call["sampling"]
    assert (s.do_sample, s.temperature, s.top_k, s.top_p) == (True, 0.1, 50, 0.9)
    np.testing.assert_array_equal(jax.random.key_data(call["rng"]), jax.random.key_data(jax.random.key(7)))


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(depth_mm=np.zeros((64, 48), np.uint16)), r"depth_mm: size \(64, 48\)"),
        (dict(depth_mm=np.full((64, 64), np.nan, np.float32)), "depth_mm: contains NaN"),
        (dict(depth_mm=np.full((64, 64), -1.0)), "depth_mm: contains negative"),
        (dict(depth_mm=np.full((64, 64), 0.9)), "depth_mm: dtype float64"),
        (dict(depth_mm=np.full((64, 64), -3, np.int32), depth_scale_mm=0.2), "depth_mm: contains negative"),
        (dict(depth_mm=np.full((64, 64), 60000, np.uint16), depth_scale_mm=2.0), "does not fit uint16 mm"),
        (dict(depth_scale_mm=0.0), "depth_scale_mm: must be a positive"),
        (dict(depth_mm=None), "depth_mm: required by this model"),
        (dict(intrinsics=None), "intrinsics: required"),
        (dict(intrinsics=(0.0, 525.0, 32.0, 32.0)), "intrinsics: focal lengths must be positive"),
        (dict(intrinsics=(525.0, 525.0, 32.0)), "intrinsics: expected 4 finite numbers"),
        (dict(rgb=np.zeros((64, 64), np.uint8)), "rgb: expected a uint8"),
        (dict(instruction="go " * 3000), "instruction: the example is .* over max_length"),
        (dict(max_new_tokens=0), "max_new_tokens: must be >= 1"),
    ],
)
def test_bad_input_names_the_argument(tokenizer, change, match):
    processor = Processor(
        real_token_config("spatialbot"), ProcessorConfig(image_size=(64, 64), max_length=512), tokenizer
    )
    args = dict(
        rgb=np.zeros((64, 64, 3), np.uint8),
        depth_mm=np.full((64, 64), 800, np.uint16),
        instruction="Point at the cup.",
        intrinsics=TUM_K,
        depth_scale_mm=1.0,
        max_new_tokens=4,
    )
    args |= change
    model = _scripted(processor, "[(1, 2, 3)]")
    with pytest.raises(ValueError, match=match):
        model.predict(**args)
    assert not model.calls


def test_viz_draws_rings_at_the_points(tmp_path):
    rgb = np.full((100, 200, 3), 40, np.uint8)
    pred = Prediction.of_answer("[(250, 500, 800)]", (200, 100), TUM_K)
    predict_lib.draw(rgb, pred, tmp_path / "viz.png")
    out = np.asarray(Image.open(tmp_path / "viz.png").convert("RGB")).astype(int)
    assert out.shape == rgb.shape
    changed = np.argwhere((out != 40).any(-1))
    assert len(changed) > 0
    # Ring around (x, y) = (50, 50) (plus its label to the right): nothing far left of or below it changes.
    assert changed[:, 1].min() >= 50 - 8 and changed[:, 0].max() <= 50 + 8
    assert (out[100 - 20 :, :] == 40).all()


@needs_rgbd
def test_cli_end_to_end_on_a_real_frame(model_dir, tum, tmp_path, capsys):
    from sp_jax import hf

    out_json, out_png = tmp_path / "pred.json", tmp_path / "viz.png"
    argv = ["--model", str(model_dir), "--image", str(RGBD / "TUM_color.png"), "--depth", str(RGBD / "TUM_depth.png")]
    argv += ["--depth-scale", str(TUM_SCALE), "--intrinsics", ",".join(map(str, TUM_K))]
    argv += ["--instruction", "Point to the globe.", "--max-new-tokens", "6", "--json", str(out_json)]
    argv += ["--viz", str(out_png)]
    assert predict_lib.main(argv) == 0
    printed = capsys.readouterr().out
    record = json.loads(out_json.read_text())
    # The CLI's answer is the model's greedy answer to these inputs (same image, depth units, intrinsics, instruction
    # and token budget), computed here through the Python API: a flag that is dropped or misread changes it.
    rgb, raw = tum
    want = hf.from_pretrained(model_dir).predict(
        rgb, raw, "Point to the globe.", TUM_K, depth_scale_mm=TUM_SCALE, max_new_tokens=6
    )
    assert record == json.loads(json.dumps(want.to_json())) and printed == want.summary() + "\n"
    assert record["image_size"] == [640, 480]
    assert Image.open(out_png).size == (640, 480)


@needs_rgbd
def test_model_predict_on_a_real_frame(model_dir, tum):
    """`hf.from_pretrained(dir).predict(...)`: the same pipeline from Python (uint16 mm or scaled units alike)."""
    from sp_jax import hf

    rgb, raw = tum
    model = hf.from_pretrained(model_dir)
    assert model.config.depth.input == "spatialbot" and "depth_visual" in model.params
    depth_mm = depth_lib.units_to_mm(raw, TUM_SCALE, "depth_mm")
    greedy = model.predict(rgb, depth_mm, "Point to the globe.", TUM_K, max_new_tokens=6)
    again = model.predict(rgb, raw, "Point to the globe.", TUM_K, depth_scale_mm=TUM_SCALE, max_new_tokens=6)
    assert greedy.text == again.text and greedy.image_size == (640, 480)
    assert model.processor.config.max_pixels == SMALL.max_pixels  # the folder's preprocessor config was used
    with pytest.raises(ValueError, match="depth_mm: required by this model"):
        model.predict(rgb, None, "Point to the globe.", TUM_K)


@needs_rgbd
@pytest.mark.parametrize(
    "flags, match",
    [
        (["--intrinsics", "525,525,319.5"], "argument --intrinsics: expected fx,fy,cx,cy"),
        (["--depth", str(RGBD / "TUM_color.png")], "--depth: .* has image mode 'RGB'"),
        (["--depth", str(RGBD / "missing.png")], "--depth: .*missing.png: cannot read depth"),
        (["--depth-scale", "-1"], "--depth-scale: must be a positive"),
        (["--intrinsics=-525,525,319.5,239.5"], "--intrinsics: focal lengths must be positive"),
    ],
)
def test_cli_bad_input(model_dir, capsys, flags, match):
    argv = ["--model", str(model_dir), "--image", str(RGBD / "TUM_color.png"), "--depth", str(RGBD / "TUM_depth.png")]
    argv += ["--depth-scale", str(TUM_SCALE), "--intrinsics", "525,525,319.5,239.5", "--instruction", "x"]
    argv += flags
    try:
        rc = cli.main(["predict", *argv])
    except SystemExit as e:  # argparse rejects malformed flags itself
        rc = e.code
    assert rc == 2
    assert re.search(match, capsys.readouterr().err)
