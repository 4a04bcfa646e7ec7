"""Depth for RGB-only sources (issue 12): a transformers depth-estimation model (a tiny random Depth Anything saved with
`save_pretrained` here; no weights are downloaded) in `bench roboafford` and `data build`, `--depth DIR`, and the
error a depth model gets on a bench without depth."""

import json

import numpy as np
import pytest
from helpers import run_cli
from PIL import Image

from sp_jax import cli
from sp_jax import points as pts
from sp_jax.data_engine import lifting
from sp_jax.data_engine import report as rep
from sp_jax.depth_estimation import DepthEstimationError, DepthEstimator
from sp_jax.eval import bench

W, H = 64, 48


def _tiny_depth_anything(folder, kind="metric"):
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
    from transformers.models.dpt.image_processing_pil_dpt import DPTImageProcessorPil

    backbone = Dinov2Config(
        hidden_size=16,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=32,
        image_size=28,
        patch_size=14,
        out_features=["stage1", "stage2"],
        reshape_hidden_states=False,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=16,
        reassemble_factors=[2, 1],
        neck_hidden_sizes=[8, 16],
        fusion_hidden_size=8,
        head_hidden_size=8,
        patch_size=14,
        depth_estimation_type=kind,
        max_depth=20,
    )
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(config)
    with torch.no_grad():  # a random init predicts a near-constant depth; spread the weights so pixels differ
        for p in model.parameters():
            p.normal_(0.0, 0.5)
    model.save_pretrained(folder)
    DPTImageProcessorPil(
        size={"height": 28, "width": 28}, keep_aspect_ratio=True, ensure_multiple_of=14
    ).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def depth_model(tmp_path_factory):
    return _tiny_depth_anything(tmp_path_factory.mktemp("depth_anything"))


def _rgb(seed=0):
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def test_estimator_gives_metric_mm_through_the_models_own_processing(depth_model):
    import torch
    from transformers import AutoImageProcessor, AutoModelForDepthEstimation

    rgb = _rgb()
    mm = DepthEstimator(depth_model)(rgb)
    assert mm.dtype == np.uint16 and mm.shape == (H, W)
    # The same folder through transformers directly: its processor, its model, its post-processing, metres -> mm.
    processor = AutoImageProcessor.from_pretrained(depth_model)
    model = AutoModelForDepthEstimation.from_pretrained(depth_model).eval()
    with torch.no_grad():
        out = model(**processor(images=Image.fromarray(rgb), return_tensors="pt"))
    metres = processor.post_process_depth_estimation(out, target_sizes=[(H, W)])[0]["predicted_depth"].numpy()
    # Metres -> mm, rounded; the resize back to the image (bicubic) can undershoot 0 m: such pixels are invalid (0).
    metres = metres.astype(np.float64)
    np.testing.assert_array_equal(mm, np.where(metres > 0, np.rint(metres * 1000), 0).astype(np.uint16))
    assert len(np.unique(mm)) > 10  # a real per-pixel map, not a constant


def test_relative_depth_model_is_refused(tmp_path):
    folder = _tiny_depth_anything(tmp_path / "relative", kind="relative")
    with pytest.raises(DepthEstimationError, match="relative depth.*--depth DIR"):
        DepthEstimator(folder)
    with pytest.raises(DepthEstimationError, match="no config.json"):
        DepthEstimator(tmp_path)


def _roboafford_src(tmp_path):
    """A two-image RoboAfford-Eval-shaped folder (annotations_normxy.json, images/, masks/)."""
    src = tmp_path / "src"
    (src / "images").mkdir(parents=True)
    (src / "masks").mkdir()
    entries = []
    for i in range(2):
        Image.fromarray(_rgb(i)).save(src / "images" / f"{i:02d}.jpg")
        Image.fromarray(np.full((H, W), 255 * (i % 2), np.uint8)).save(src / "masks" / f"{i:02d}_m.png")
        entries.append(
            {"category": "object reference", "question": "Point to the cup.", "answer": "", "img": f"{i:02d}.jpg"}
            | {"mask": f"{i:02d}_m.png"}
        )
    (src / "annotations_normxy.json").write_text(json.dumps(entries))
    return src


def _bench_roboafford(tmp_path, *depth_args: str) -> list[str]:
    """`sp-jax bench roboafford` over a fresh two-image source in `tmp_path`, written to `tmp_path/out`."""
    src = _roboafford_src(tmp_path)
    return ["bench", "roboafford", "--src", str(src), "--out", str(tmp_path / "out"), *depth_args]


def test_bench_roboafford_estimates_depth_with_a_depth_model(tmp_path, depth_model):
    assert cli.main(_bench_roboafford(tmp_path, "--depth-model", str(depth_model))) == 0
    queries = bench.load_bench(tmp_path / "out" / "bench.jsonl")
    estimator = DepthEstimator(depth_model)
    for q in queries:
        assert q.depth_ref is None and q.depth is not None  # model input, not a reference: only Acc2D is scored
        np.testing.assert_array_equal(bench.load_depth(q, "depth"), estimator(bench.load_image(q)))


def test_bench_roboafford_takes_depth_maps(tmp_path, capsys):
    (tmp_path / "depth").mkdir()
    maps = [np.random.default_rng(i).integers(1, 65535, (H, W), dtype=np.uint16) for i in range(2)]
    for i, d in enumerate(maps):
        Image.fromarray(d).save(tmp_path / "depth" / f"{i:02d}.png")
    args = _bench_roboafford(tmp_path, "--depth", str(tmp_path / "depth"))
    assert cli.main(args) == 0
    for q, d in zip(bench.load_bench(tmp_path / "out" / "bench.jsonl"), maps, strict=True):
        np.testing.assert_array_equal(bench.load_depth(q, "depth"), d)
    Image.fromarray(np.zeros((H, W), np.uint8)).save(tmp_path / "depth" / "01.png")  # 8-bit: not millimetres
    rc, err = run_cli(args, capsys)
    assert rc == 2 and "01.png: expected a single-channel 16-bit PNG in mm" in err


def test_data_build_lifts_rgb_only_records_with_estimated_depth(tmp_path, depth_model):
    (tmp_path / "images").mkdir()
    rgb = _rgb(3)
    Image.fromarray(rgb).save(tmp_path / "images" / "a.png")
    (tmp_path / "intr.json").write_text(json.dumps({"fx": 60, "fy": 60, "cx": 32, "cy": 24}))
    depth = DepthEstimator(depth_model)(rgb)
    rows, cols = np.nonzero(depth)
    picked = [(int(cols[k]), int(rows[k])) for k in (0, len(rows) - 1)]  # two pixels with valid estimated depth
    answer = "[" + ", ".join(f"({x}, {y})" for x, y in picked) + "]"
    record = {"id": "r", "image": "images/a.png", "conversations": [{"value": "q"}, {"value": answer}]}
    (tmp_path / "data.json").write_text(json.dumps([record]))
    [(frame, qa)] = lifting.read_records(
        tmp_path / "data.json",
        None,
        tmp_path / "intr.json",
        rep.BuildReport(),
        estimate_depth=DepthEstimator(depth_model),
    )
    np.testing.assert_array_equal(frame.depth_mm, depth)
    assert [p[2] for p in pts.parse(qa.answer).points] == [int(depth[y, x]) for x, y in picked]
    args = ["data", "build", "--source", "roboafford-json", "--input", str(tmp_path / "data.json")]
    args += [
        "--intrinsics",
        str(tmp_path / "intr.json"),
        "--depth-model",
        str(depth_model),
        "--out",
        str(tmp_path / "o"),
    ]
    assert cli.main(args) == 0
