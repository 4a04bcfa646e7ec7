"""The image-dependence diagnostic: pairing with another image, and a gap of exactly 0 for a model blind to images."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from PIL import Image

from sp_jax import points, sharding
from sp_jax.configs import mini
from sp_jax.configs.common import model_config_from
from sp_jax.data_engine import cli as data_cli
from sp_jax.eval import bench as bench_lib
from sp_jax.eval import grounding
from sp_jax.eval import metrics as metrics_lib
from sp_jax.input_pipeline.processor import ProcessorConfig
from sp_jax.models import model as model_lib

SIZE = 64


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("grounding")
    args = ["synth", "--out", str(out), "--scenes", "3", "--bench-scenes", "2", "--size", f"{SIZE},{SIZE}"]
    assert data_cli.main(args) == 0
    return bench_lib.load_bench(out / "bench.jsonl")


@pytest.fixture(scope="module")
def model():
    cfg = model_config_from(mini.get_config())
    params = sharding.init_program(lambda r: model_lib.init_params(cfg, r))(jax.random.key(0))
    return cfg, jax.tree.map(np.asarray, params)


def test_other_image_index_picks_another_image(bench):
    others = grounding.other_image_index(bench)
    assert all(bench[j].image != q.image for q, j in zip(bench, others, strict=True))
    with pytest.raises(ValueError, match="at least two images"):
        grounding.other_image_index([q for q in bench if q.image == bench[0].image])


def _blind(params):
    """Zero the last layer of every merger of both towers: image features are 0 whatever the pixels."""
    out = jax.tree.map(np.array, params)
    for tower in ("visual", "depth_visual"):
        for merger in ("merger", "deepstack_mergers"):
            for leaf in ("kernel", "bias"):
                out[tower][merger]["fc2"][leaf][...] = 0
    return out


def test_gap_is_zero_for_a_blind_model_and_not_for_a_seeing_one(bench, model):
    cfg, params = model
    proc = ProcessorConfig(image_size=(SIZE, SIZE), max_length=192)
    seeing = grounding.image_dependence(cfg, params, bench, proc, batch_size=4)
    blind = grounding.image_dependence(cfg, _blind(params), bench, proc, batch_size=4)
    assert blind["gap"] == 0.0 and blind["own_ce"] == blind["other_ce"]
    assert seeing["gap"] != 0.0 and np.isfinite([seeing["own_ce"], seeing["other_ce"]]).all()
    assert seeing["tokens"] == blind["tokens"] > 0 and seeing["queries"] == len(bench)
    assert "gap +0.00000" in grounding.summary(blind)
    # 15 queries in batches of 4: the last one filled, so both calls ran one compiled program
    assert grounding._loss_sums_fn(cfg, 64, None)._cache_size() == 1


def test_held_out_of_sharded_params_runs_on_their_mesh_and_equals_one_device(bench, model):
    """A training state's parameters (sharded fsdp 4 x tensor 2) are evaluated on their mesh, under its logical rules
    (the models' activation constraints in the traced program), with the one-device numbers."""
    cfg, params = model
    proc = ProcessorConfig(image_size=(SIZE, SIZE), max_length=192)
    held_out = grounding.HeldOut(cfg, bench, proc, batch_size=4)
    want = held_out(params)
    mesh = sharding.make_mesh(data=1, fsdp=4, tensor=2)
    abstract = jax.eval_shape(lambda: model_lib.init_params(cfg, jax.random.key(0)))
    placed = jax.device_put(params, sharding.param_shardings(abstract, mesh))
    assert sharding.params_mesh(placed) == mesh and sharding.params_mesh(params) is None
    got = held_out(placed)
    assert got.keys() == want.keys()
    for key in want:  # the gap is a difference of two losses near 2: their rounding, not relative to it
        assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-5 if key == "gap" else 0), key
    own = held_out._placed[mesh][0][0]
    assert own.input_ids.sharding.spec[0] == ("data", "fsdp")
    assert "sharding_constraint" in grounding._loss_sums_fn(cfg, 64, mesh).lower(placed, own).as_text()


def test_a_filled_last_batch_adds_nothing(bench, model):
    """The copies that fill a last partial batch (15 queries as 4 + 4 + 4 + 3 filled) count no answer token and no
    feature rms: the tokens are those of the unfilled batches, and changing a copy's text changes no rms."""
    cfg, params = model
    proc = ProcessorConfig(image_size=(SIZE, SIZE), max_length=192)
    held_out = grounding.HeldOut(cfg, bench, proc, batch_size=4)
    unfilled = grounding.paired_batches(cfg, bench, proc, batch_size=4)
    assert {own.input_ids.shape[0] for own, _ in held_out.pairs} == {4} and unfilled[-1][0].input_ids.shape[0] == 3
    tokens = sum(int((np.asarray(b.loss_mask) > 0).sum()) for pair in unfilled for b in pair) / 2
    assert held_out(params)["tokens"] == tokens
    last = held_out.pairs[-1][0]
    ids = np.array(last.input_ids)
    media = (cfg.image_token_id, cfg.depth.pad_token_id)
    text = ~np.isin(ids[3], media) & (np.asarray(last.attention_mask)[3] > 0)
    ids[3, text] = 100  # the copy's text tokens
    rms = grounding.feature_rms(cfg, params, last)
    assert grounding.feature_rms(cfg, params, last.replace(input_ids=ids)) == rms


def test_cell_oracle_points_at_the_centre_of_the_best_covered_cell(tmp_path):
    """Two 32x32 frames seen as 16-px cells: a target over a cell's centre is hit (at its depth there), one that fills
    most of a cell away from its centre is missed, whatever finer cells would give."""
    masks = {"hit": np.zeros((32, 32), bool), "miss": np.zeros((32, 32), bool)}
    masks["hit"][22:27, 5:10] = True  # covers pixel (24, 8), the centre of cell (1, 0)
    masks["miss"][16:23, 16:23] = True  # most of cell (1, 1), not its centre (24, 24)
    depth = np.arange(32 * 32, dtype=np.uint16).reshape(32, 32) + 500
    Image.new("RGB", (32, 32)).save(tmp_path / "rgb.png")
    bench_lib.save_depth(tmp_path / "depth.png", depth)
    records = []
    for name, mask in masks.items():
        bench_lib.save_mask(tmp_path / f"{name}.png", mask)
        records.append(
            {"id": name, "kind": "touchable", "category": "OAR", "image": "rgb.png", "image_size": [32, 32],
             "mask": f"{name}.png", "depth_ref": "depth.png", "question": "q"}
        )  # fmt: skip
    queries = bench_lib.write_bench(tmp_path / "bench.jsonl", records)
    answers = grounding.cell_oracle_answers(queries, 16)
    # pixel (row 24, col 8) -> u = ceil(1000 * 8 / 32) = 250, v = 750; depth 24 * 32 + 8 + 500
    assert answers["hit"] == f"[(250, 750, {24 * 32 + 8 + 500})]"
    assert metrics_lib.score(queries, answers).metrics["touchable"]["overall"] == 0.5
    assert metrics_lib.score(queries, grounding.cell_oracle_answers(queries, 4)).metrics["touchable"]["overall"] == 1.0


def test_localisation_says_how_the_points_follow_their_targets(tmp_path):
    """Three 4x4 squares on 32x32 frames. The reference answers: correlation 1, spread 1, 0 px from the mask; the
    same answers halfway to the centre: correlation 1, spread 0.5; the centre everywhere: no correlation, spread 0;
    a point 3 px left of its square: 3 px."""
    corners = {"a": (4, 4), "b": (12, 20), "c": (24, 10)}  # (row, col) of each square's top-left pixel
    Image.new("RGB", (32, 32)).save(tmp_path / "rgb.png")
    records, centres = [], {}
    for name, (row, col) in corners.items():
        mask = np.zeros((32, 32), bool)
        mask[row : row + 4, col : col + 4] = True
        bench_lib.save_mask(tmp_path / f"{name}.png", mask)
        u, v = points.uv_of_pixel(col + 2, row + 2, 32, 32)
        centres[name] = (int(u), int(v))
        records.append(
            {"id": name, "kind": "touchable", "category": "OAR", "image": "rgb.png", "image_size": [32, 32],
             "mask": f"{name}.png", "question": "q", "answer": points.format_points([(int(u), int(v), None)])}
        )  # fmt: skip
    queries = bench_lib.write_bench(tmp_path / "bench.jsonl", records)

    def places(answers: dict[str, tuple[int, int]]) -> dict:
        texts = {k: points.format_points([(u, v, None)]) for k, (u, v) in answers.items()}
        return grounding.localisation(metrics_lib.score(queries, texts).results)

    exact = places(centres)
    assert exact["u_corr"] == pytest.approx(1.0) and exact["v_corr"] == pytest.approx(1.0)
    assert exact["spread"] == pytest.approx(1.0) and exact["median_px_to_mask"] == 0.0
    assert exact["queries"] == exact["points"] == 3
    halfway = places({k: (500 + (u - 500) // 2, 500 + (v - 500) // 2) for k, (u, v) in centres.items()})
    assert halfway["u_corr"] > 0.99 and halfway["v_corr"] > 0.99
    assert halfway["spread"] == pytest.approx(0.5, abs=0.02)
    centre = places({k: (500, 500) for k in centres})
    assert centre["u_corr"] is None and centre["v_corr"] is None and centre["spread"] == 0.0
    u, v = points.uv_of_pixel(1, 6, 32, 32)  # row 6, col 1: 3 px left of square a (cols 4-7)
    assert places({**centres, "a": (int(u), int(v))})["mean_px_to_mask"] == pytest.approx(1.0)
