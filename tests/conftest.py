"""Shared test setup: 8 simulated CPU devices and XLA backend level 0 (set before jax is imported), and the matmul
precision policy.

Level 0 (docs/testing.md "Suite time"): XLA:CPU compiles without LLVM optimisation of the generated code. Most of the
suite's time is compiling the mini model's programs, which run once or a few times on tiny inputs; level 0 compiles
them faster and runs them slower, for about a fifth less suite time. XLA's semantics do not change with the level,
only last bits; a test that compares with programs compiled at XLA's default passes `helpers.XLA_DEFAULT_LEVEL`.

Precision (docs/testing.md): tests run at the backend's default matmul precision, as production does (sp-jax never
sets `jax_default_matmul_precision`). Tests marked `highest_precision` (module-wide in the parity modules: they compare
with HF / PyTorch / float64 references at 1e-4 and tighter) run at "highest"; on XLA:CPU the two give the same bits
(`test_model.py::test_logits_match_hf_at_default_precision` checks it); on GPU/TPU only "highest" meets those
tolerances. Module-scoped fixtures are built before this function-scoped setting applies (the same bits on CPU).

Time (docs/testing.md): the files that take longest are collected first, so that `tests/run.sh` (`--dist loadfile
--no-loadscope-reorder`) starts them first and no worker is left running one of them alone at the end.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8 --xla_backend_optimization_level=0")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _matmul_precision(request):
    if request.node.get_closest_marker("highest_precision"):
        with jax.default_matmul_precision("highest"):
            yield
    else:
        yield


# The longest files first (measured, docs/testing.md); the others follow in their usual order.
LONGEST_FIRST = (
    "test_demo.py",
    "test_packing.py",
    "test_trainer.py",
    "test_bench_smoke.py",
    "test_vocab_rows.py",
    "test_spatialpoint_training.py",
    "test_pipeline.py",
    "test_checkpoint.py",
    "test_grounding.py",
    "test_sharding.py",
    "test_model.py",
    "test_vision.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
