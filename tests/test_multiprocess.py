"""Multi-process training on one machine (issue 16): the global batches do not depend on the number of processes, and
`sp-jax train` in 2 processes x 4 CPU devices (gloo collectives over a 127.0.0.1 coordinator) is the same job as 1
process x 8 devices: same losses, same final parameters, one checkpoint it resumes from."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import numpy as np
import pytest

from sp_jax import tokenizer as tk
from sp_jax.configs import common, mini
from sp_jax.hf.checkpoint import load_sp_jax_folder
from sp_jax.input_pipeline import pipeline, tfds_builder
from sp_jax.input_pipeline import processor as proc
from sp_jax.models import model as model_lib
from sp_jax.models.batch import Batch, batch_axes
from sp_jax.train import checkpoint

ROOT = Path(__file__).resolve().parents[1]
N_RECORDS, GLOBAL_ROWS, SEQ_LEN = 12, 4, 96
DEPTH_CFG = common.model_config_from(mini.get_config())


def sample(i: int, size: tuple[int, int] = (32, 32)) -> dict:
    rng = np.random.default_rng(i)
    h, w = size
    return {
        "id": f"s{i}",
        "rgb": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        "depth_mm": rng.integers(300, 5000, (h, w), dtype=np.uint16),
        "intrinsics": [30.0, 30.0, w / 2, h / 2],
        "kind": "touchable",
        "subtype": "object pointing",
        "question": f"Point at object {i}." + " Far." * (i % 3),
        "answer": f"[({100 * i + 7}, {50 * i + 3}, {1000 + i})]",
        "points": [[100 * i + 7, 50 * i + 3, 1000 + i]],
        "meta": {},
    }


class CountingSource:
    """A record source that remembers which records were read."""

    def __init__(self, records):
        self.records, self.read = records, set()

    def __len__(self):
        return len(self.records)

    def __getitem__(self, i):
        self.read.add(int(i))
        return self.records[i]


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    """Decoded records of varied native sizes (fixed-size batches resize them all to 32x32)."""
    sizes = [(32, 32), (32, 64), (64, 32), (64, 64)]
    samples = [sample(i, sizes[i % 4]) for i in range(N_RECORDS)]
    path = tfds_builder.write_dataset(tmp_path_factory.mktemp("data"), {"train": tfds_builder.samples_source(samples)})
    source = tfds_builder.RecordSource(path, "train")
    return [source[i] for i in range(len(source))]


def concat_rows(batches: list[Batch]) -> Batch:
    """The processes' batches joined along every field's batch axis (vision inputs per row: axis 0)."""
    out = {}
    for name, axis in batch_axes().items():
        values = [getattr(b, name) for b in batches]
        out[name] = None if values[0] is None else jax.tree.map(lambda *xs, a=axis: np.concatenate(xs, a), *values)
    return Batch(**out)


@pytest.fixture(scope="module")
def tokenizer():
    return tk.load_tokenizer()


def _datasets(records, tokenizer, packed: bool, count: int):
    """(the processes' datasets, their sources): `count` processes of GLOBAL_ROWS / count rows each."""
    config = proc.ProcessorConfig(
        image_size=None if packed else (32, 32), min_pixels=32 * 32, max_pixels=64 * 64, max_length=SEQ_LEN
    )
    processor = proc.Processor(DEPTH_CFG, config, tokenizer)
    out = []
    for index in range(count):
        source = CountingSource(records)
        kwargs = dict(batch_size=GLOBAL_ROWS // count, seq_len=SEQ_LEN, seed=3, shard_index=index, shard_count=count)
        if packed:
            ds = iter(pipeline.make_packed_dataset(source, processor, patches_per_row=64, **kwargs))
        else:
            ds = pipeline.make_dataset(source, processor, **kwargs)
        out.append((ds, source))
    return out


@pytest.mark.parametrize("packed", [False, True], ids=["padded", "packed"])
def test_process_rows_concatenate_to_the_one_process_global_batch(records, tokenizer, packed):
    """Processes p of 2 and of 4 each get their block of rows of every global batch, across an epoch boundary (the
    reshuffle), with the depth tower's inputs; unpacked, each process reads only its own records."""
    steps = 4 if packed else 5  # 12 records: 3 global batches of 4 samples per epoch unpacked, ~2 packed
    take = (lambda ds, s: next(ds)) if packed else (lambda ds, s: ds[s])
    [(alone, _)] = _datasets(records, tokenizer, packed, 1)
    want = [take(alone, s) for s in range(steps)]
    for count in (2, 4):
        shards = _datasets(records, tokenizer, packed, count)
        for s in range(steps):
            got = concat_rows([take(ds, s) for ds, _ in shards])
            assert jax.tree.structure(got) == jax.tree.structure(want[s])
            for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want[s]), strict=True):
                np.testing.assert_array_equal(x, y, err_msg=f"{count} processes, step {s}{jax.tree_util.keystr(path)}")
        if not packed:  # each record of the first epoch (3 global batches) is read by exactly one process
            shards = _datasets(records, tokenizer, packed, count)
            for ds, _ in shards:
                [ds[s] for s in range(N_RECORDS // GLOBAL_ROWS)]
            reads = [source.read for _, source in shards]
            assert sum(len(r) for r in reads) == len(set().union(*reads)) == N_RECORDS


# --------------------------------------------------------------------------------- sp-jax train in 2 processes

STEPS = 6  # checkpoints at 3 and 6 (ckpt_every=3, the mini config keeps 2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(workdir: Path, data_path: str, processes: int) -> list[subprocess.Popen]:
    """`sp-jax train` of the mini config in `processes` processes of 8 / processes CPU devices (one job)."""
    args = [sys.executable, "-m", "sp_jax.cli", "train", "--config", "configs/mini.py:rgb_only", "--workdir", workdir]
    args += [f"--config.data.path={data_path}", "--config.train.stage=2", f"--config.stage2.num_steps={STEPS}"]
    args += ["--config.train.ckpt_every=3", "--config.train.log_every=1"]
    base = dict(
        os.environ,
        XLA_FLAGS=f"--xla_force_host_platform_device_count={8 // processes} --xla_backend_optimization_level=0",
        JAX_PLATFORMS="cpu",
        # the relaunched job reuses the first launch's compiled programs (minutes each on a busy 2-core machine)
        JAX_COMPILATION_CACHE_DIR=str(workdir.parent / f"jax_cache_{processes}"),
    )
    if processes > 1:
        base.update(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{_free_port()}", JAX_NUM_PROCESSES=str(processes))
    run = lambda env: subprocess.Popen(
        [str(a) for a in args], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    return [run(dict(base, JAX_PROCESS_ID=str(i)) if processes > 1 else base) for i in range(processes)]


def _finish(procs: list[subprocess.Popen], returncode: int = 0) -> list[str]:
    """Wait for every process of a job; their outputs (a failure shows each process's)."""
    try:
        outputs = [p.communicate(timeout=1500)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for i, (p, out) in enumerate(zip(procs, outputs, strict=True)):
        assert p.returncode == returncode, f"process {i} of {len(procs)}: exit {p.returncode}\n{out}"
    return outputs


def _rows(workdir: Path) -> dict[int, dict]:
    """step -> the latest metrics row of that step (a resumed run rewrites the steps after its checkpoint)."""
    log = workdir / "metrics.jsonl"
    return {r["step"]: r for r in map(json.loads, log.read_text().splitlines())} if log.exists() else {}


def _params(workdir: Path, step: int):
    cfg = common.model_config_from(mini.get_config("rgb_only"))
    target = nn.unbox(jax.eval_shape(lambda: model_lib.init_params(cfg, jax.random.key(0))))
    return jax.tree.map(np.asarray, checkpoint.restore_params(workdir / "checkpoints", target, step=step))


# 3 `sp-jax train` launches, each compiling the mini train step: 352 s in all on the 2-core machine at load 1.3
# (passed, 2026-12-15), 7 min for the 1-process launch alone at load 15-19.
@pytest.mark.slow
def test_two_processes_train_preempt_resume_and_export_like_one(tmp_path):
    """1 process x 8 devices, then 2 processes x 4 devices: SIGTERM to process 1 alone stops both at the same step
    (saved as one checkpoint), the relaunched job resumes it, and every step's loss and the final parameters equal
    the 1-process run's (<= 1e-5: gloo sums in another order); process 0 exports the final parameters."""
    data = [sample(i) for i in range(16)]
    data_path = str(tfds_builder.write_dataset(tmp_path / "data", {"train": tfds_builder.samples_source(data)}))
    one, two = tmp_path / "one", tmp_path / "two"
    _finish(_launch(one, data_path, processes=1))

    procs = _launch(two, data_path, processes=2)
    while not _rows(two):  # process 0 logs a step only once both processes have run it
        assert all(p.poll() is None for p in procs), _finish(procs)
        time.sleep(0.02)
    procs[1].send_signal(signal.SIGTERM)
    _finish(procs, returncode=143)  # both stopped, after saving
    reached = max(_rows(two))
    assert 1 <= reached < STEPS and checkpoint.Checkpointer(two / "checkpoints").latest_step() == reached
    assert sorted(p.name for p in (two / "checkpoints" / str(reached) / "data").glob("*.json")) == [
        "process_0-of-2.json",
        "process_1-of-2.json",
    ]  # each process's data position, in the job's one checkpoint

    outputs = _finish(_launch(two, data_path, processes=2))
    assert "done at step 6" in outputs[0] and "done at step" not in outputs[1]  # process 0 reports
    a, b = _rows(one), _rows(two)
    assert sorted(a) == sorted(b) == list(range(1, STEPS + 1))
    np.testing.assert_allclose([b[s]["loss"] for s in sorted(b)], [a[s]["loss"] for s in sorted(a)], rtol=1e-5)
    pa, pb = _params(one, STEPS), _params(two, STEPS)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(y, x, rtol=1e-5, atol=1e-5), pa, pb)
    _, exported = load_sp_jax_folder(two / "model")  # gathered from both processes, written by process 0
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), y), exported, pb)
