"""Paper fidelity (issue 12): the touchable pixel rules, RoboAfford-Eval's official scoring rule, Acc2D without Z.

Each test states the rule it checks with hand-computed expectations; none compares the project with itself.
"""

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from sp_jax import points as pts
from sp_jax.data_engine import lifting, touchable
from sp_jax.data_engine import report as rep
from sp_jax.eval import bench, metrics


def _depth_map(w: int, h: int) -> np.ndarray:
    """uint16 [H, W] in which every pixel differs from its 8 neighbours (so a pixel off by one reads another Z)."""
    rows, cols = np.mgrid[:h, :w]
    return ((cols * 7 + rows * 13) % 60000 + 1).astype(np.uint16)


def _assert_every_pixel_reads_back(w: int, h: int) -> None:
    depth = _depth_map(w, h)
    rows, cols = np.mgrid[:h, :w]
    xy = np.stack([cols.ravel(), rows.ravel()], axis=-1).astype(np.float64)  # every integer pixel, as annotations
    uvz, valid = touchable.lift(xy, depth)
    assert valid.all()
    u, v, z = uvz.T
    # The scorer's lookup: column floor(u·W/1000), row floor(v·H/1000), here in plain integer arithmetic.
    np.testing.assert_array_equal((u * w) // 1000, cols.ravel())
    np.testing.assert_array_equal((v * h) // 1000, rows.ravel())
    np.testing.assert_array_equal(z, depth.ravel())
    assert u.max() < 1000 and v.max() < 1000


def test_every_pixel_of_640x480_lifts_to_itself_and_its_depth():
    _assert_every_pixel_reads_back(640, 480)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 500).map(lambda n: 2 * n - 1), st.integers(1, 500).map(lambda n: 2 * n - 1))
def test_every_pixel_of_odd_sizes_lifts_to_itself(w, h):
    _assert_every_pixel_reads_back(w, h)


def test_roboafford_json_annotations_read_back_their_pixel(tmp_path):
    """`data build --source roboafford-json` on a 640x480 frame: (333, 111) was lifted to (520, 231), column 332."""
    w, h = 640, 480
    (tmp_path / "images").mkdir()
    (tmp_path / "depth").mkdir()
    Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(tmp_path / "images" / "f.png")
    depth = _depth_map(w, h)
    Image.fromarray(depth).save(tmp_path / "depth" / "f.png")
    (tmp_path / "intr.json").write_text(json.dumps({"fx": 500, "fy": 500, "cx": 320, "cy": 240}))
    annotated = [(333, 111), (0, 0), (639, 479), (320, 240), (17, 463)]
    answer = "[" + ", ".join(f"({x}, {y})" for x, y in annotated) + "]"
    record = {"id": "r", "image": "images/f.png", "conversations": [{"value": "<image>\nq"}, {"value": answer}]}
    (tmp_path / "data.json").write_text(json.dumps([record]))
    [(_, qa)] = lifting.read_records(
        tmp_path / "data.json", tmp_path / "depth", tmp_path / "intr.json", rep.BuildReport()
    )
    got = pts.parse(qa.answer).points
    # (333, 111) -> u = ceil(333 000 / 640) = 521, v = ceil(111 000 / 480) = 232 -> column 333, row 111.
    assert got[0][:2] == (521, 232)
    for (x, y), (u, v, z) in zip(annotated, got, strict=True):
        assert ((u * w) // 1000, (v * h) // 1000) == (x, y)
        assert z == depth[y, x]


# ----------------------------------------------------------------------------------------------------------------------
# RoboAfford-Eval: tyb197/RoboAfford evaluation.py, `calculate_accuracy`, for a normalised point (x, y) = (u, v) / 1000:
#     col = int(round(x * width)); row = int(round(y * height))        # Python round: half to even
#     hit = 0 <= col < width and 0 <= row < height and mask[row, col] / 255 > 0.5
#     accuracy = hits / len(points)                                     # a point outside the image still counts


def _one_pixel_bench(tmp_path, cases):
    """A touchable bench scored by the RoboAfford rule: per case a `size` (W, H) and the mask pixels (col, row) lit."""
    records = []
    for i, (size, lit) in enumerate(cases):
        w, h = size
        mask = np.zeros((h, w), np.uint8)
        for col, row in lit:
            mask[row, col] = 255
        Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(tmp_path / f"img{i}.png")
        Image.fromarray(mask).save(tmp_path / f"mask{i}.png")
        records.append(
            {
                "id": f"q{i}",
                "kind": "touchable",
                "category": "OAP",
                "image": f"img{i}.png",
                "image_size": [w, h],
                "mask": f"mask{i}.png",
                "pixel_rule": "roboafford",
                "question": "q",
            }
        )
    bench.write_bench(tmp_path / "bench.jsonl", records)
    return bench.load_bench(tmp_path / "bench.jsonl")


def test_roboafford_queries_are_scored_by_the_official_round_rule(tmp_path):
    queries = _one_pixel_bench(
        tmp_path,
        [
            ((100, 100), [(0, 0)]),  # 5/1000·100 = 0.5 rounds to 0 (hit); 0.7 rounds to 1 (miss; floor would hit)
            ((100, 100), [(2, 0)]),  # 1.5 -> 2 and 2.5 -> 2 (half to even): both hit; floor or half-up miss one
            ((100, 100), [(4, 2)]),  # 4.5 -> 4 and rows: 2.5 -> 2, 1.5 -> 2
            ((640, 480), [(639, 0), (639, 479)]),  # v = 999: 479.52 rounds to row 480, outside: a miss that counts
        ],
    )
    pred = {
        "q0": "[(5, 0, 900), (7, 0, 900)]",
        "q1": "[(15, 0, 900), (25, 0, 900)]",
        "q2": "[(45, 25, 900), (45, 15, 900)]",
        "q3": "[(999, 0, 900), (999, 999, 900)]",
    }
    scores = metrics.score(queries, pred)
    assert [r.score for r in scores.results] == [0.5, 1.0, 1.0, 0.5]
    assert scores.metrics["touchable"]["overall"] == 0.75
    assert scores.metrics["touchable"]["n_points"] == 8


def test_the_synthetic_bench_keeps_its_floor_rule(tmp_path):
    """Without `pixel_rule` a point reads column floor(u·W/1000): the cases above score differently."""
    queries = _one_pixel_bench(tmp_path, [((100, 100), [(0, 0)]), ((640, 480), [(639, 0), (639, 479)])])
    queries = [dataclasses.replace(q, pixel_rule="floor") for q in queries]
    scores = metrics.score(queries, {"q0": "[(5, 0, 900), (7, 0, 900)]", "q1": "[(999, 0, 900), (999, 999, 900)]"})
    assert [r.score for r in scores.results] == [1.0, 1.0]


def test_unknown_pixel_rule_is_refused(tmp_path):
    _one_pixel_bench(tmp_path, [((4, 4), [(0, 0)])])
    line = json.loads((tmp_path / "bench.jsonl").read_text())
    line["pixel_rule"] = "nearest"
    (tmp_path / "bench.jsonl").write_text(json.dumps(line) + "\n")
    with pytest.raises(bench.BenchError, match="field 'pixel_rule'"):
        bench.load_bench(tmp_path / "bench.jsonl")


# ----------------------------------------------------------------------------------------------------------------------
# Acc2D is 2D: the mask decides; Z only enters MAE_Z.


def test_acc2d_does_not_depend_on_z(tmp_path):
    mask = np.zeros((8, 10), bool)
    mask[:, :5] = True
    Image.new("RGB", (10, 8)).save(tmp_path / "rgb.png")
    bench.save_mask(tmp_path / "mask.png", mask)
    bench.save_depth(tmp_path / "depth.png", np.full((8, 10), 1000, np.uint16))
    common = {"kind": "touchable", "category": "OAP", "image": "rgb.png", "image_size": [10, 8], "mask": "mask.png"}
    records = [{"id": f"t{i}", "depth_ref": "depth.png", "question": "q", **common} for i in range(3)]
    bench.write_bench(tmp_path / "bench.jsonl", records)
    queries = bench.load_bench(tmp_path / "bench.jsonl")
    # (100, 100) reads column 1, row 0: inside the mask; (900, 100) reads column 9: outside.
    pred = {
        "t0": "[(100, 100, 900), (900, 100, 900)]",
        "t1": "[(100, 100, 0), (900, 100, 0)]",
        "t2": "[(100, 100, 70000), (900, 100, 70000)]",
    }
    t = metrics.score(queries, pred).metrics["touchable"]
    assert t["overall"] == 0.5 and t["by_category"] == {"OAP": 0.5}  # every query 1/2, whatever its Z
    assert t["n_points"] == 6 and t["n_z_out_of_range"] == 4
    assert t["mae_z_mm"] == {"in": 100.0, "out": 100.0, "all": 100.0}  # only t0's Z are scored


# ----------------------------------------------------------------------------------------------------------------------
# The 4B recipe: an answer budget from the data, and one image size for training and every inference path.


def _long_sample(i: int, n_points: int) -> dict:
    uvz = [[999, 999, 65535]] * n_points
    return {
        "id": f"s{i}",
        "rgb": np.zeros((32, 32, 3), np.uint8),
        "depth_mm": np.full((32, 32), 900, np.uint16),
        "intrinsics": [30.0, 30.0, 16.0, 16.0],
        "kind": "touchable",
        "subtype": "object_pointing",
        "question": f"question {i}",
        "answer": pts.format_points(uvz),
        "points": uvz,
        "meta": {},
    }


def test_4b_config_has_room_for_ten_points():
    from sp_jax import tokenizer as tk
    from sp_jax.configs import spatialpoint_4b
    from sp_jax.input_pipeline import processor as proc
    from sp_jax.models.config import ModelConfig

    tok = tk.load_tokenizer()
    ten = len(tok(pts.format_points([(999, 999, 65535)] * 10)).input_ids) + 1  # the answer and its <|im_end|>
    assert ten == 171  # one token per digit
    assert proc.Processor(ModelConfig(), proc.ProcessorConfig(), tok).supervised_tokens(
        [pts.format_points([(999, 999, 65535)] * 10)]
    ) == [ten]
    assert spatialpoint_4b.get_config().data.max_answer_tokens >= ten


def test_pipeline_start_names_the_record_whose_answer_is_too_long(tmp_path):
    import ml_collections

    from sp_jax.input_pipeline import pipeline, tfds_builder
    from sp_jax.models.config import ModelConfig

    samples = [_long_sample(0, 1), _long_sample(1, 8), _long_sample(2, 2)]  # 8 points: 137 tokens with <|im_end|>
    path = tfds_builder.write_dataset(tmp_path, {"train": tfds_builder.samples_source(samples)})
    data = ml_collections.ConfigDict(
        dict(path=str(path), split="train", seq_len=512, max_answer_tokens=96, image_size=32, shuffle_seed=0)
    )
    data.num_workers, data.prefetch = 0, 2
    config = ModelConfig().replace(depth={"input": "none"})
    with pytest.raises(ValueError, match=r"record 's1'.* 137 tokens .*max_answer_tokens = 96"):
        pipeline.make_iterator(data, config, batch_size=1)
    data.max_answer_tokens = 137
    it, n = pipeline.make_iterator(data, config, batch_size=1)
    assert n == 3 and next(it).input_ids.shape == (1, 512)


@pytest.fixture(scope="module")
def exported_64(tmp_path_factory):
    """The mini recipe trained at data.image_size=64, exported as `sp-jax train` does; plus a 640x480 bench."""
    import jax
    from flax import linen as nn

    from sp_jax.configs import mini
    from sp_jax.configs.common import model_config_from
    from sp_jax.models.model import init_params
    from sp_jax.train.cli import export_model

    tmp = tmp_path_factory.mktemp("exported")
    config = mini.get_config()
    config.data.image_size = 64
    model_config = model_config_from(config)
    # Zeros of the right shapes: the decode loop is spied on below, so no value is ever computed (and no init compiled).
    shapes = nn.unbox(jax.eval_shape(lambda: init_params(model_config, jax.random.key(0))))
    params = jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), shapes)
    folder = export_model(config, params, tmp / "model")
    Image.fromarray(np.zeros((480, 640, 3), np.uint8)).save(tmp / "rgb.png")
    bench.save_mask(tmp / "mask.png", np.ones((480, 640), bool))
    bench.save_depth(tmp / "depth.png", np.full((480, 640), 900, np.uint16))
    record = {"id": "t", "kind": "touchable", "category": "OAP", "image": "rgb.png", "image_size": [640, 480]}
    record |= {"mask": "mask.png", "depth_ref": "depth.png", "question": "Point to the cup."}
    bench.write_bench(tmp / "bench.jsonl", [record])
    return config, model_config, params, folder, tmp / "bench.jsonl"


def _patch_grid_spy(monkeypatch) -> list:
    """Replace the decode loop by a spy that records each batch's RGB patch grid (rows, cols) and emits one token."""
    from sp_jax import generate

    grids = []

    def fake_generate_jit(params, batch, deltas, key, **kwargs):
        rgb = batch.rgb
        real = np.asarray(rgb["segment_ids"]) > 0
        grids.append(tuple(int(x) + 1 for x in np.asarray(rgb["positions"])[real].max(axis=0)))
        return np.zeros((deltas.shape[0], 1), np.int32), 1

    monkeypatch.setattr(generate, "generate_jit", fake_generate_jit)
    return grids


def test_exported_folder_records_the_training_image_size(exported_64):
    from sp_jax.input_pipeline import processor as proc

    _, _, _, folder, _ = exported_64
    pre = json.loads((folder / "preprocessor_config.json").read_text())
    assert pre["fixed_size"] == [64, 64]
    assert proc.processor_config_from_folder(folder).image_size == (64, 64)


def test_predict_and_hf_api_use_the_folders_image_size(exported_64):
    from sp_jax import hf
    from sp_jax.input_pipeline.processor import Processor
    from sp_jax.sampler import Sampler

    _, model_config, _, folder, _ = exported_64
    assert hf.from_pretrained(folder).processor.target_size(480, 640) == (64, 64)  # hf.api's Model.predict
    assert Sampler.from_folder(folder).processor.target_size(480, 640) == (64, 64)  # `sp-jax predict`, eval run
    assert Processor.from_folder(folder, model_config).target_size(480, 640) == (64, 64)


def test_eval_run_feeds_the_training_image_size(exported_64, monkeypatch, tmp_path):
    from sp_jax.eval import run
    from sp_jax.generate import SamplingConfig

    _, _, _, folder, bench_file = exported_64
    grids = _patch_grid_spy(monkeypatch)
    run.run(bench_file, run.model_generate_fn(folder, SamplingConfig(), 1), tmp_path / "eval")
    assert grids == [(4, 4)]  # 64 px / 16 px patches, not the 30x40 grid of a smart-resized 640x480 frame


def test_periodic_bench_eval_feeds_the_training_image_size(exported_64, monkeypatch, tmp_path):
    import types

    from sp_jax.eval import run

    config, model_config, params, _, bench_file = exported_64
    config = config.copy_and_resolve_references()
    config.train.eval_bench = str(bench_file)
    grids = _patch_grid_spy(monkeypatch)
    run.periodic_eval_hook(config, model_config, tmp_path)(1, types.SimpleNamespace(params=params))
    assert grids == [(4, 4)]


def test_depth_model_on_a_bench_without_depth_is_told_how_to_supply_it(exported_64, tmp_path, capsys):
    """RoboAfford-Eval ships no depth: `eval run` of a depth model names the query and the two ways to add depth."""
    from sp_jax import cli

    _, _, _, folder, bench_file = exported_64
    line = json.loads(bench_file.read_text())
    line |= {
        "depth_ref": None,
        "image": str(bench_file.parent / "rgb.png"),
        "mask": str(bench_file.parent / "mask.png"),
    }
    (tmp_path / "bench.jsonl").write_text(json.dumps(line) + "\n")
    args = [
        "eval",
        "run",
        "--model",
        str(folder),
        "--bench",
        str(tmp_path / "bench.jsonl"),
        "--out",
        str(tmp_path / "o"),
    ]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "query 't' has no depth map" in err and "--depth DEPTH_DIR" in err and "--depth-model MODEL_DIR" in err
