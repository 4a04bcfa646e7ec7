"""`sp-jax demo` end to end at a tiny size (mini model, a few scenes and steps), its resume, and its report helpers."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sp_jax import cli, demo
from sp_jax.eval import bench as bench_lib

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "--config", str(REPO / "configs" / "mini.py"),
    "--scenes", "5", "--bench-scenes", "2", "--examples", "1",
    "--config.stage1.num_steps=2", "--config.stage2.num_steps=2", "--config.train.batch_size=2",
    "--config.data.image_size=64", "--config.data.seq_len=192", "--config.data.max_answer_tokens=64",
    "--config.train.eval_every=2", "--curve-queries=4",
]  # fmt: skip


def _run_demo(workdir: Path) -> subprocess.CompletedProcess:
    # A subprocess on one CPU device: the suite's 8 simulated devices (conftest) would not divide a batch of 2. XLA
    # backend level 0: the run is compile-bound (25 programs for 4 steps), and nothing here checks speed or last bits.
    env = {**os.environ, "XLA_FLAGS": "--xla_backend_optimization_level=0", "JAX_PLATFORMS": "cpu"}
    cmd = [sys.executable, "-m", "sp_jax.cli", "demo", "--workdir", str(workdir), *TINY]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)


def _numbers(tree):
    if isinstance(tree, dict):
        for v in tree.values():
            yield from _numbers(v)
    elif isinstance(tree, list):
        for v in tree:
            yield from _numbers(v)
    elif isinstance(tree, int | float) and not isinstance(tree, bool):
        yield float(tree)


def test_demo_end_to_end_and_resume(tmp_path):
    first = _run_demo(tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    report = (tmp_path / "report.md").read_text()
    sections = ("## Headline", "## Does the model use the image?", "## Learning curves", "## Metrics: depth")
    for section in (*sections, "## Metrics: baseline", "## Predictions"):
        assert section in report
    for plot in ("loss", "accuracy", "dependence", "norms"):
        with Image.open(tmp_path / "figures" / f"{plot}.png") as img:
            assert img.size[0] >= 800, plot
    drawn = re.findall(r"!\[depth\]\((figures/[^)]+)\)", report)
    assert drawn and all((tmp_path / f).is_file() for f in drawn)

    out = json.loads((tmp_path / "metrics.json").read_text())
    assert set(out["metrics"]) == {"depth", "baseline"}
    assert all(math.isfinite(x) for x in _numbers(out))
    dependence = out["image_dependence"]["depth"]
    assert dependence["gap"] == pytest.approx(dependence["other_ce"] - dependence["own_ce"])
    assert f"gap {dependence['gap']:+.5f}" in report
    bound = out["resolution_bound"]  # cell_oracle_answers' scores (tests/test_eval_grounding.py)
    assert bound["merged_token"]["cell_px"] == 2 * bound["patch"]["cell_px"]
    assert f"Acc2D {bound['merged_token']['acc2d']:.3f} on this bench" in report
    places = out["localisation"]  # grounding.localisation (tests/test_eval_grounding.py)
    assert set(places) == {"depth", "baseline"} and places["baseline"]["spread"] == 0.0
    assert all(f"- {n}: {demo._localisation_text(r)}" in report for n, r in places.items())
    base = out["metrics"]["baseline"]
    # The baseline answers every query with one point that has a Z, so these are always defined.
    assert base["touchable"]["n_no_point"] == 0 and base["air"]["n_no_point"] == 0
    assert math.isfinite(base["touchable"]["mae_z_mm"]["all"])
    labels = [label for _, _, label, _ in demo.HEADLINE]
    assert list(out["headline"]["depth"]) == labels
    for h in out["headline"]["depth"].values():
        assert set(h) == {"model", "baseline", "abs", "rel", "better"}
    assert (tmp_path / "depth" / "model" / "config.json").is_file()
    n_queries = len(bench_lib.load_bench(tmp_path / "data" / "bench.jsonl"))
    assert len((tmp_path / "depth" / "eval" / "predictions.jsonl").read_text().splitlines()) == n_queries
    logged = {s: (tmp_path / "depth" / s / "metrics.jsonl").read_text() for s in ("stage1", "stage2")}
    # per stage: steps 1 and 2, then the held-out curves of step 2 (the hook's own line)
    assert all(len(text.splitlines()) == 3 for text in logged.values())
    last = [json.loads(line) for line in logged["stage2"].splitlines()]
    assert {"grad_norm/rgb_tower", "grad_norm/depth_merger", "update_norm/embedding"} <= set(last[1])
    assert last[0]["grad_norm/depth_tower"] > 0 and last[0]["update_norm/lm_layers"] > 0
    curve = last[2]
    assert curve["heldout/gap"] == pytest.approx(curve["heldout/other_ce"] - curve["heldout/own_ce"])
    assert {"features/rgb_rms", "features/depth_rms", "features/text_rms"} <= set(curve)
    stage1 = json.loads(logged["stage1"].splitlines()[0])
    assert stage1["grad_norm/depth_tower"] > 0 and stage1["update_norm/rgb_tower"] == 0  # stage 1: depth tower only
    probe = out["probe"]["depth"]
    assert set(probe["init"]) == {"rgb_col", "rgb_row", "depth_col", "depth_row", "depth_value"}

    # Same workdir again: data, both stages and the evaluation are reused, nothing retrains.
    second = _run_demo(tmp_path)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "data: reusing" in second.stdout and "reusing the evaluation of step 2" in second.stdout
    assert {s: (tmp_path / "depth" / s / "metrics.jsonl").read_text() for s in logged} == logged
    assert json.loads((tmp_path / "metrics.json").read_text())["metrics"] == out["metrics"]


def _query(tmp_path: Path, depth: np.ndarray) -> bench_lib.Query:
    bench_lib.save_depth(tmp_path / "d.png", depth)
    Image.fromarray(np.zeros((*depth.shape, 3), np.uint8)).save(tmp_path / "i.png")
    h, w = depth.shape
    return bench_lib.Query("q", "touchable", "OAR", tmp_path / "i.png", (w, h), "?", None, "x:1",
                           depth_ref=tmp_path / "d.png")  # fmt: skip


def test_baseline_is_centre_at_median_valid_depth(tmp_path):
    depth = np.array([[0, 1000, 1200], [0, 1300, 0], [1100, 0, 5000]], np.uint16)  # zeros are invalid
    assert demo.baseline_text(_query(tmp_path, depth)) == "[(500, 500, 1200)]"


def test_headline_deltas_respect_direction():
    model = {"touchable": {"overall": 0.5, "mae_z_mm": {"all": 30.0}}, "air": {"DirPt": 0.1, "MeanErr_cm": None}}
    base = {"touchable": {"overall": 0.25, "mae_z_mm": {"all": 20.0}}, "air": {"DirPt": 0.0, "MeanErr_cm": 4.0}}
    h = demo.headline(model, base)
    assert h["touchable Acc2D (overall)"] == {"model": 0.5, "baseline": 0.25, "abs": 0.25, "rel": 1.0, "better": True}
    assert h["touchable MAE_Z all (mm)"]["better"] is False  # lower is better
    assert h["air DirPt"]["rel"] is None and h["air DirPt"]["better"] is True  # no relative change from 0
    assert h["air MeanErr (cm)"]["better"] is False  # undefined never counts as a win


@pytest.mark.parametrize("argv", [["--compare", "--config.model.depth.input=none"], ["--config.no.such=1"]])
def test_bad_arguments_exit_2(argv, tmp_path):
    assert cli.main(["demo", "--workdir", str(tmp_path), *argv]) == 2
