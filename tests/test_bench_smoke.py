"""Smoke test: every bench runs end to end at a microscopic size (`--tiny --allow-busy`) and prints one JSON object
with the keys kept for comparison across runs; the load gate refuses a busy machine and flags an allowed busy run; the
roofline arithmetic. No timing assertions (timings belong to the benches, never to tests)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))

import common  # noqa: E402

TRAIN_KEYS = (
    "sp_jax_samples_per_s",
    "hf_samples_per_s",
    "ratio",
    "achieved_flops_per_s",
    "matmul_peak_flops_per_s",
    "fraction_of_peak",
    "roofline_fraction",
    "hf_roofline_fraction",
)
DECODE_KEYS = (
    "sp_jax_tokens_per_s",
    "hf_tokens_per_s",
    "ratio",
    "roofline_fraction",
    "jit_roofline_fraction",
    "hf_roofline_fraction",
)


def run_bench(name: str, capsys, *args: str) -> dict:
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    capsys.readouterr()
    module.main(["--tiny", "--allow-busy", *args])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert len(lines) == 1, f"{name}: expected exactly one line of JSON on stdout, got {lines}"
    result = json.loads(lines[0])
    assert isinstance(result, dict)
    assert result["bench"] == name and isinstance(result["busy"], bool)
    assert len(result["load"]["before"]) == 3 and len(result["load"]["after"]) == 3
    return result


def positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def test_train_step_bench(capsys):
    r = run_bench("train_step", capsys, "--warmup", "0", "--repeats", "1")
    for key in TRAIN_KEYS:
        assert positive(r[key]), (key, r[key])
    # Same weights, same batch: the two frameworks start from the same loss.
    assert r["initial_loss"]["sp_jax"] == pytest.approx(r["initial_loss"]["hf"], rel=1e-4)
    assert r["config"]["tiny"] is True
    phases = r["roofline"]["phases"]
    assert set(phases) == {"gradients", "optimizer"} and phases["optimizer"]["bound"] == "memory"
    assert r["roofline_fraction"] == pytest.approx(r["roofline"]["floor_s"] / r["sp_jax_step_s"]["median_s"], rel=1e-4)


def test_decode_bench(capsys):
    r = run_bench("decode", capsys, "--warmup", "0", "--repeats", "1", "--batches", "1,16")
    for batch in ("batch_1", "batch_16"):
        for key in DECODE_KEYS:
            assert positive(r[batch][key]), (batch, key, r[batch][key])
        assert r[batch]["new_tokens"] == 32
        assert set(r[batch]["roofline"]["phases"]) == {"prefill", "decode"}
    # A decode step reads the weights once for the whole batch: 16 rows move far less than 16x the bytes of one.
    one, sixteen = (r[b]["roofline"]["phases"]["decode"]["bytes"] for b in ("batch_1", "batch_16"))
    assert one < sixteen < 4 * one


def test_sharding_memory_bench(capsys):
    r = run_bench("sharding_memory", capsys)
    tiny = r["tiny"]
    assert tiny["unsharded_per_device_bytes"] == tiny["total_bytes"]
    assert 0 < tiny["fsdp8_per_device_bytes"] < tiny["total_bytes"]
    assert tiny["ratio_to_total_over_8"] >= 1.0


def test_busy_machine_is_refused_unless_allowed(monkeypatch, capsys):
    monkeypatch.setattr(common, "loadavg", lambda: [3.5, 2.0, 1.0])
    with pytest.raises(SystemExit, match=r"load average 3.50 > 1.0 at start"):
        common.BenchRun("x", allow_busy=False)
    result = common.BenchRun("x", allow_busy=True).finish({"ratio": 2.0})
    assert result["busy"] is True and "BUSY MACHINE" in result["warning"]
    assert json.loads(capsys.readouterr().out)["busy"] is True
    # A bench that times nothing (bytes from eval_shape) records the load and never refuses.
    assert common.BenchRun("x", allow_busy=False, timed=False).busy is False
    monkeypatch.setattr(common, "loadavg", lambda: [0.4, 0.5, 0.6])
    quiet = common.BenchRun("x", allow_busy=False).finish({})
    assert quiet["busy"] is False and "warning" not in quiet


def test_tiny_replaces_defaults_and_given_flags_win():
    parser = argparse.ArgumentParser()
    parser.add_argument("--tiny", action="store_true")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--scale", type=float, default=0.25)
    tiny = {"repeats": 1, "scale": 0.1}
    assert vars(common.parse_args(parser, ["--tiny"], tiny)) == {"tiny": True, "repeats": 1, "scale": 0.1}
    given = common.parse_args(parser, ["--tiny", "--repeats", "3"], tiny)
    assert (given.repeats, given.scale) == (3, 0.1)
    assert vars(common.parse_args(parser, [], tiny)) == {"tiny": False, "repeats": 5, "scale": 0.25}


def test_roofline_fraction_is_the_sum_of_phase_floors_over_the_time():
    roof = common.Roofline.__new__(common.Roofline)
    roof.matmul_s, roof._matmul_flops = [2.0, 1.0], 100.0  # best: 100 FLOP/s
    roof.read_s, roof._read_bytes = {"sum": [4.0], "matvec": [0.5]}, 10.0  # best: 20 B/s
    out = roof.fraction({"a": (200.0, 20.0), "b": (10.0, 60.0)}, measured_s=10.0)
    # a: max(2 s compute, 1 s memory) = 2 s; b: max(0.1 s, 3 s) = 3 s.
    assert out["phases"]["a"]["bound"] == "compute" and out["phases"]["b"]["bound"] == "memory"
    assert out["floor_s"] == pytest.approx(5.0) and out["roofline_fraction"] == pytest.approx(0.5)


def test_scale_bench(capsys):
    """The compile-only scale table on the tiny config (bf16 compute): one mesh x remat cell."""
    r = run_bench("scale", capsys, "--meshes", "fsdp4_tensor2", "--remat", "full")
    cell = r["cells"]["fsdp4_tensor2/full"]
    assert cell["mesh"] == {"data": 1, "fsdp": 4, "tensor": 2} and r["dtype"]["compute"] == "bfloat16"
    # The state is an argument of the step: XLA's argument bytes hold at least the param + optimiser shards.
    assert cell["argument_bytes"] >= cell["params_bytes"] + cell["opt_state_bytes"] > 0
    assert cell["peak_bytes"] >= cell["argument_bytes"] and cell["temp_bytes"] > 0
    assert set(cell["fits_gib"]) == {"16", "32", "80"}
    assert r["tokens_per_step"] == 8 * 32 and positive(r["flops_per_token"])


def test_scale_bench_without_the_4b_reference_says_so(tmp_path):
    spec = importlib.util.spec_from_file_location("bench_scale", BENCH / "scale.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.FOUR_B_DIR = str(tmp_path / "absent")
    with pytest.raises(SystemExit, match="needs the Qwen3-VL-4B reference config at .*absent"):
        module.main(["--allow-busy", "--meshes", "fsdp8", "--remat", "full"])


def test_packing_bench(capsys):
    """Packed native-resolution rows vs padding on the tiny data set: utilisations, rates and sample counts filled."""
    r = run_bench("packing", capsys)
    assert r["tiny"] is True and r["records"] > 0
    padded, packed = r["modes"]["padded"], r["modes"]["packed"]
    for mode in (padded, packed):
        assert 0 < mode["token_utilisation"] <= 1 and 0 < mode["patch_utilisation"] <= 1
        assert positive(mode["real_tokens_per_s"]) and positive(mode["samples_per_s"])
    # One sample per padded row; a packed row holds several.
    assert padded["samples_per_batch"] == padded["batch_shape"][0]
    assert packed["samples_per_batch"] > packed["batch_shape"][0]
    assert positive(r["ratio_real_tokens_per_s"])


def test_input_pipeline_bench(capsys):
    """The grain pipeline's rate and the train step it feeds, on the mini config: every rate and ratio filled."""
    r = run_bench("input_pipeline", capsys)
    assert r["config"] == "mini" and r["records"] > 0
    assert positive(r["pipeline"]["workers_0"]["samples_per_s"])
    for stage in (1, 2):
        rate = r[f"train_step_stage{stage}_samples_per_s"]
        assert positive(rate)
        assert r[f"ratio_best_pipeline_to_stage{stage}"] == pytest.approx(
            r["pipeline"]["workers_0"]["samples_per_s"] / rate, rel=0.02
        )
