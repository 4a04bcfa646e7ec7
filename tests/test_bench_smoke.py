"""Smoke test: every bench runs end to end at a microscopic size (`--tiny`) and prints one JSON object with the keys
kept for comparison across runs. No timing assertions (timings belong to the benches, never to tests)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"

TRAIN_KEYS = (
    "sp_jax_samples_per_s",
    "hf_samples_per_s",
    "ratio",
    "achieved_flops_per_s",
    "matmul_peak_flops_per_s",
    "fraction_of_peak",
)
DECODE_KEYS = ("sp_jax_tokens_per_s", "hf_tokens_per_s", "ratio")


def run_bench(name: str, capsys, *args: str) -> dict:
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    capsys.readouterr()
    module.main(["--tiny", *args])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert len(lines) == 1, f"{name}: expected exactly one line of JSON on stdout, got {lines}"
    result = json.loads(lines[0])
    assert isinstance(result, dict)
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


def test_decode_bench(capsys):
    r = run_bench("decode", capsys, "--warmup", "1", "--repeats", "1")
    for batch in ("batch_1", "batch_4"):
        for key in DECODE_KEYS:
            assert positive(r[batch][key]), (batch, key, r[batch][key])
        assert r[batch]["new_tokens"] == 32


def test_sharding_memory_bench(capsys):
    r = run_bench("sharding_memory", capsys)
    tiny = r["tiny"]
    assert tiny["unsharded_per_device_bytes"] == tiny["total_bytes"]
    assert 0 < tiny["fsdp8_per_device_bytes"] < tiny["total_bytes"]
    assert tiny["ratio_to_total_over_8"] >= 1.0
