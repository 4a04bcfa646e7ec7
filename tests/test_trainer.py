"""The trainer end to end on the grain pipeline: metrics files, resume, NaN and cross-stage errors, SIGKILL resume,
the mini config overfitting and both stages on the real SpatialPoint model."""

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tiny_lm

from sp_jax.configs import common, mini
from sp_jax.errors import UserError
from sp_jax.eval import run as eval_run
from sp_jax.input_pipeline import tfds_builder
from sp_jax.models.adapter import build_model
from sp_jax.train import checkpoint, trainer
from sp_jax.train.state import state_layout

N_RECORDS = 8


def sample(i: int) -> dict:
    rng = np.random.default_rng(i)
    return {
        "id": f"s{i}",
        "rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "depth_mm": rng.integers(300, 5000, (32, 32), dtype=np.uint16),
        "intrinsics": [30.0, 30.0, 16.0, 16.0],
        "kind": "touchable",
        "subtype": "object pointing",
        "question": f"Point at object {i}.",
        "answer": f"[({100 * i + 7}, {50 * i + 3}, {1000 + i})]",
        "points": [[100 * i + 7, 50 * i + 3, 1000 + i]],
        "meta": {},
    }


@pytest.fixture(scope="module")
def data_path(tmp_path_factory):
    samples = tfds_builder.samples_source([sample(i) for i in range(N_RECORDS)])
    return str(tfds_builder.write_dataset(tmp_path_factory.mktemp("data"), {"train": samples}))


def config(data_path, **train):
    c = mini.get_config("rgb_only")
    c.data.path = data_path
    c.train.update({"stage": 2, **train})
    return c


def read_jsonl(path):
    last = {}
    for line in path.read_text().splitlines():
        row = json.loads(line)
        last[row["step"]] = row  # a resumed run rewrites the steps after its checkpoint: keep the latest
    return last


def test_metrics_files_and_resume_from_workdir(data_path, tmp_path):
    c = config(data_path, ckpt_every=2, log_every=1)
    c.stage2.num_steps = 3
    result = trainer.train(c, tmp_path, model=tiny_lm())
    rows = read_jsonl(tmp_path / "metrics.jsonl")
    assert sorted(rows) == [1, 2, 3]
    keys = ("loss", "token_accuracy", "grad_norm", "lr", "step_time", "tokens_per_s", "mfu", "batch_crc32")
    for key in (*keys, "token_utilisation", "patch_utilisation"):
        assert key in rows[3], key
    assert [rows[s]["loss"] for s in (1, 2, 3)] == [h["loss"] for h in result.history]  # full float precision
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert checkpoint.Checkpointer(tmp_path / "checkpoints").latest_step() == 3

    c.stage2.num_steps = 5  # a longer run in the same workdir continues at step 4
    result = trainer.train(c, tmp_path, model=tiny_lm())
    assert [h["step"] for h in result.history] == [4, 5] and int(result.state.step) == 5


def test_nan_loss_names_the_step_and_saves_nothing(data_path, tmp_path):
    c = config(data_path, ckpt_every=1)
    c.stage2.num_steps = 3
    with pytest.raises(FloatingPointError, match="step 1: non-finite loss"):
        trainer.train(c, tmp_path, model=tiny_lm(poison=True))
    assert checkpoint.Checkpointer(tmp_path / "checkpoints").latest_step() is None


def test_resume_refuses_to_cross_stages_and_stage_errors(data_path, tmp_path):
    c = config(data_path)
    c.stage2.num_steps = 1
    trainer.train(c, tmp_path, model=tiny_lm())
    spatial = mini.get_config()  # a SpatialPoint stage 1 on top of that stage-2 workdir
    spatial.data.path = data_path
    with pytest.raises(ValueError, match="holds a stage-2 checkpoint .* cannot cross stages"):
        trainer.train(spatial, tmp_path, model=tiny_lm())
    with pytest.raises(ValueError, match="RGB-only"):
        trainer.train(config(data_path, stage=1), tmp_path / "s1", model=tiny_lm())
    spatial.train.stage = 2
    with pytest.raises(ValueError, match="stage 2 needs config.train.init_from"):
        trainer.train(spatial, tmp_path / "s2", model=tiny_lm())
    too_long = config(data_path)
    too_long.data.max_answer_tokens = 4
    # Caught when the pipeline starts, naming the record, not at the step that meets it; a UserError, so the command
    # line prints it in one line (the demo on data seed 1 once died of it with a traceback).
    with pytest.raises(UserError, match=r"record '.*': its answer is \d+ tokens .*max_answer_tokens = 4"):
        trainer.train(too_long, tmp_path / "long", model=tiny_lm())


def test_stage_steps_from_epochs_or_num_steps(data_path):
    c = config(data_path, batch_size=4)
    c.stage2.update(num_steps=-1, epochs=1.5)
    assert trainer.stage_steps(c, 8) == 3  # 1.5 epochs x 8 records / 4 per step
    assert trainer.stage_steps(c, 9) == 4  # a partial last step counts (13.5 records)
    c.stage2.epochs = 0.01
    assert trainer.stage_steps(c, 8) == 1  # at least one step
    c.stage2.num_steps = 5
    assert trainer.stage_steps(c, 8) == 5  # an explicit step count wins over epochs
    c.train.stage = 1  # each stage reads its own section
    c.stage1.update(num_steps=-1, epochs=2.0)
    assert trainer.stage_steps(c, 8) == 4


class Interrupted(Exception):
    pass


def interrupt_at(step: int) -> trainer.Hook:
    """A hook that stops the run in process after `step` (its state is not saved: the last checkpoint is older)."""

    def hook(s, state):
        if s == step:
            raise Interrupted(s)

    return hook


def test_interrupted_run_resumes_bitwise_exact(data_path, tmp_path):
    """Interrupted in process at step 5 (checkpoint at 3), resumed in the same workdir: every step's batch CRC and loss
    and the final parameters and optimiser state equal the uninterrupted run's bit for bit. grad_accum 2 on a
    data x tensor mesh, 3 epochs of 8 records (reshuffled each epoch), the stage's length from `epochs`."""
    c = config(data_path, batch_size=4, grad_accum=2, ckpt_every=3, log_every=1, eval_every=1)
    c.mesh.update(data=2, fsdp=1, tensor=4)
    c.stage2.update(num_steps=-1, epochs=3.0)
    c.optim.warmup_frac = 0.0
    reference = trainer.train(c, tmp_path / "ref", model=tiny_lm(), hooks=[interrupt_at(-1)])
    assert [h["step"] for h in reference.history] == [1, 2, 3, 4, 5, 6]
    # The cosine schedule spans exactly the stage's 6 steps (no warmup, end lr 0): step s runs at lr(s - 1).
    expected = [c.optim.lr * 0.5 * (1 + np.cos(np.pi * s / 6)) for s in range(6)]
    np.testing.assert_allclose([h["lr"] for h in reference.history], expected, rtol=1e-6)

    with pytest.raises(Interrupted):
        trainer.train(c, tmp_path / "run", model=tiny_lm(), hooks=[interrupt_at(5)])
    assert checkpoint.Checkpointer(tmp_path / "run" / "checkpoints").latest_step() == 3
    resumed = trainer.train(c, tmp_path / "run", model=tiny_lm(), hooks=[interrupt_at(-1)])
    assert [h["step"] for h in resumed.history] == [4, 5, 6]

    a, b = read_jsonl(tmp_path / "ref" / "metrics.jsonl"), read_jsonl(tmp_path / "run" / "metrics.jsonl")
    assert sorted(a) == sorted(b) == [1, 2, 3, 4, 5, 6]
    assert len({a[s]["batch_crc32"] for s in a}) == 6  # distinct batches, so a skipped or repeated one shows
    for key in ("batch_crc32", "loss", "grad_norm", "token_accuracy", "lr"):
        assert [a[s][key] for s in a] == [b[s][key] for s in a], key
    for want, got in zip(jax.tree.leaves(reference.state), jax.tree.leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(np.asarray(want), np.asarray(got))


STEPS = 7  # checkpoints at 3, 6 and 7 (ckpt_every=3)


def _cli(workdir, data_path, steps=STEPS):
    flags = "--xla_force_host_platform_device_count=1 --xla_backend_optimization_level=0"  # the suite's level
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    args = [
        sys.executable,
        "-m",
        "sp_jax.cli",
        "train",
        "--config",
        "configs/mini.py:rgb_only",
        "--workdir",
        str(workdir),
    ]
    args += [f"--config.data.path={data_path}", "--config.train.stage=2", f"--config.stage2.num_steps={steps}"]
    args += ["--config.train.ckpt_every=3", "--config.train.log_every=1"]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(proc, returncode: int = 0) -> str:
    out, _ = proc.communicate(timeout=900)
    assert proc.returncode == returncode, out
    return out


def _source_digest() -> str:
    """Hash of the code the CLI runs. The checkout is shared: an edit to the model code between the reference run and
    a resumed one changes the last bits of the trajectory (seen: steps 1-6 under the old `models/` code, step 7 under
    the new gave loss 10.340324 instead of 10.340326), which must not be reported as a resume bug."""
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for f in sorted(f for d in ("sp_jax", "models", "input_pipeline", "configs") for f in (root / d).rglob("*.py")):
        digest.update(f.read_bytes())
    return digest.hexdigest()


@pytest.fixture(scope="module")
def uninterrupted(data_path, tmp_path_factory):
    """An uninterrupted CLI run of STEPS steps: the reference for the interrupted ones (and the code it ran)."""
    workdir = tmp_path_factory.mktemp("full")
    digest = _source_digest()
    _finish(_cli(workdir, data_path))
    # A finished `sp-jax train` exports its parameters as an sp-jax folder equal to the last checkpoint's.
    from sp_jax.hf.checkpoint import load_sp_jax_folder

    target = jax.eval_shape(lambda: jax.tree.map(jnp.zeros_like, _mini_params(config(data_path))))
    _, exported = load_sp_jax_folder(workdir / "model")
    saved = checkpoint.restore_params(workdir / "checkpoints", target, step=STEPS)
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), exported, saved)
    assert (workdir / "model" / "tokenizer.json").is_file()
    return workdir, digest


def _rows(log) -> list[dict]:
    return [json.loads(x) for x in log.read_text().splitlines()] if log.exists() else []


def _wait_until(proc, ready) -> None:
    while not ready():
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.02)


def _assert_same_run(uninterrupted, workdir, data_path):
    """Same batches, same losses at full precision, bitwise equal final parameters."""
    reference, digest = uninterrupted
    if _source_digest() != digest:
        pytest.fail("the source tree changed during the test (shared checkout); the runs are not comparable, rerun")
    a, b = read_jsonl(reference / "metrics.jsonl"), read_jsonl(workdir / "metrics.jsonl")
    steps = range(1, STEPS + 1)
    assert [a[s]["batch_crc32"] for s in steps] == [b[s]["batch_crc32"] for s in steps]
    assert [a[s]["loss"] for s in steps] == [b[s]["loss"] for s in steps]
    target = jax.eval_shape(lambda: jax.tree.map(jnp.zeros_like, _mini_params(config(data_path))))
    pa = checkpoint.restore_params(reference / "checkpoints", target, step=STEPS)
    pb = checkpoint.restore_params(workdir / "checkpoints", target, step=STEPS)
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), pa, pb)


@pytest.mark.slow
def test_sigkill_resume_is_bitwise_exact(data_path, tmp_path, uninterrupted):
    """SIGKILL at three moments in one workdir, each followed by a restart: mid-training (after a checkpoint), while
    the step-6 checkpoint is being written, and right after it is complete. The final run equals the uninterrupted."""
    log, ckpts = tmp_path / "metrics.jsonl", tmp_path / "checkpoints"
    kill_points = [
        ("mid-training", lambda: any(r["step"] >= 4 for r in _rows(log))),
        # Step 6's row is written just before its save starts; the save has not finished (no finalised folder).
        ("during save", lambda: (ckpts / "6").exists() or any(r["step"] == 6 for r in _rows(log))),
        ("after save", lambda: (ckpts / "6").is_dir()),
    ]
    resumed_from = []
    for _, ready in kill_points:
        proc = _cli(tmp_path, data_path)
        _wait_until(proc, ready)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert STEPS not in read_jsonl(log)
        resumed_from.append(checkpoint.Checkpointer(ckpts).latest_step())
    assert resumed_from[0] == 3 and resumed_from[-1] == 6, resumed_from
    _finish(_cli(tmp_path, data_path))
    _assert_same_run(uninterrupted, tmp_path, data_path)


@pytest.mark.slow
def test_sigterm_saves_the_step_reached_and_resumes(data_path, tmp_path, uninterrupted):
    log = tmp_path / "metrics.jsonl"
    proc = _cli(tmp_path, data_path)
    _wait_until(proc, lambda: any(r["step"] >= 1 for r in _rows(log)))
    proc.send_signal(signal.SIGTERM)
    _finish(proc, returncode=143)  # a clean exit, after saving
    reached = max(r["step"] for r in _rows(log))
    assert 1 < reached < STEPS  # stopped early, after the step it was in
    assert checkpoint.Checkpointer(tmp_path / "checkpoints").latest_step() == reached
    before = len(_rows(log))
    _finish(_cli(tmp_path, data_path))
    assert [r["step"] for r in _rows(log)[before:]] == list(range(reached + 1, STEPS + 1))  # resumed from it
    _assert_same_run(uninterrupted, tmp_path, data_path)


def _mini_params(c):
    from sp_jax.models import model as model_lib

    return nn.unbox(jax.eval_shape(lambda: model_lib.init_params(common.model_config_from(c), jax.random.key(0))))


@pytest.mark.slow
def test_mini_config_overfits_a_small_synthetic_set(data_path, tmp_path):
    c = config(data_path, log_every=5, ckpt_every=1000)
    c.stage2.num_steps = 60
    result = trainer.train(c, tmp_path)
    first, last = result.history[0], result.history[-1]
    assert last["loss"] < 0.3 * first["loss"], (first["loss"], last["loss"])
    assert last["token_accuracy"] > 0.6  # measured 0.76 after 60 steps


@pytest.mark.slow
def test_two_stages_on_the_real_spatialpoint_model(data_path, tmp_path):
    from sp_jax.models import model as model_lib

    c1 = mini.get_config()  # SpatialPoint: dual depth tower, spatialbot depth
    c1.data.path = data_path
    c1.stage1.num_steps = 2
    # jitted like the trainer's init (eager and jitted random init may differ in the last bit)
    init = jax.jit(
        lambda: nn.unbox(model_lib.init_params(common.model_config_from(c1), jax.random.key(c1.train.seed)))
    )()
    s1 = trainer.train(c1, tmp_path / "stage1")
    after1 = jax.tree.map(np.asarray, s1.state.params)
    assert not np.array_equal(
        init["depth_visual"]["patch_embed"]["kernel"], after1["depth_visual"]["patch_embed"]["kernel"]
    )
    for path, a in jax.tree_util.tree_flatten_with_path(after1)[0]:
        name = "/".join(k.key for k in path)
        if not name.startswith("depth_visual/"):
            ref = init
            for k in path:
                ref = ref[k.key]
            assert np.array_equal(np.asarray(ref), a), name

    c2 = mini.get_config()
    c2.data.path = data_path
    c2.train.update({"stage": 2, "init_from": str(tmp_path / "stage1")})
    c2.stage2.num_steps = 1
    s2 = trainer.train(c2, tmp_path / "stage2")
    assert int(s2.state.step) == 1 and s2.history[0]["lr/all"] > 0
    moved = jax.tree.map(lambda a, b: not np.array_equal(a, np.asarray(b)), after1, s2.state.params)
    assert all(jax.tree.leaves(moved))


def _stage1_init(hf_dir, mesh_shape):
    """The trainer's initial parameters for stage 1 of a SpatialPoint config over `hf_dir`, on `mesh_shape`."""
    from sp_jax import sharding

    c = common.base_config()
    c.model.hf_dir = c.model.init = str(hf_dir)
    # The tiny model's vocabulary (512) holds its own depth token ids; the Qwen ids would grow it.
    c.model.depth.update(start_token_id=506, end_token_id=507, pad_token_id=508)
    c.mesh.update(mesh_shape)
    model_cfg = common.model_config_from(c)
    model = build_model(model_cfg)
    layout = state_layout(model.init, sharding.make_mesh(**c.mesh), c.optim, c.stage1.groups, total_steps=1)
    return model_cfg, trainer.initial_params(c, model, layout), layout.param_shardings


def test_stage1_starts_from_a_hf_qwen3vl_checkpoint(tmp_path):
    import hf_reference

    from sp_jax.hf import checkpoint as hf_checkpoint

    hf = hf_reference.tiny_hf_model(hf_reference.tiny_config())
    hf.save_pretrained(tmp_path / "hf")
    model_cfg, params, param_sh = _stage1_init(tmp_path / "hf", {"data": 2, "fsdp": 2, "tensor": 2})
    assert model_cfg.depth.enabled and model_cfg.depth.tower == "dual"
    for leaf, want in zip(jax.tree.leaves(params), jax.tree.leaves(param_sh), strict=True):
        assert leaf.sharding == want, (leaf.sharding, want)  # loaded straight into the target shardings
    _, plain = hf_checkpoint.load_hf_folder(tmp_path / "hf")  # the checkpoint as it is, unsharded
    got = jax.tree.map(np.asarray, params)
    depth = got.pop("depth_visual")
    jax.tree.map(np.testing.assert_array_equal, depth, got["visual"])  # the depth tower starts as the RGB tower
    emb = got["language_model"]["embed_tokens"].pop("embedding")
    want_emb = np.asarray(plain["language_model"]["embed_tokens"].pop("embedding"))
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, np.asarray(b)), got, plain)
    # Independently of the loader: the embedding is the torch model's, except <dpt_*> = the mean of rows 0..505.
    torch_emb = hf.model.language_model.embed_tokens.weight.detach().numpy()
    np.testing.assert_array_equal(want_emb, torch_emb)
    np.testing.assert_array_equal(emb[:506], torch_emb[:506])
    np.testing.assert_array_equal(emb[509:], torch_emb[509:])
    np.testing.assert_allclose(emb[506:509], np.broadcast_to(torch_emb[:506].mean(0), (3, 64)), rtol=1e-6, atol=1e-7)

    # An sp-jax folder of those parameters starts the same model with the same parameters, on another mesh.
    hf_checkpoint.save_sp_jax_folder(model_cfg, params, tmp_path / "sp")
    _, again, _ = _stage1_init(tmp_path / "sp", {"data": 1, "fsdp": 4, "tensor": 2})
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), params, again)


def _tensorboard_scalars(workdir) -> dict[str, dict[int, float]]:
    """tag -> {step: value} from the TFRecord event files (length, crc, Event proto, crc per record)."""
    from tensorboardX.proto import event_pb2

    scalars: dict[str, dict[int, float]] = {}
    for path in (workdir / "tensorboard").glob("events.out.tfevents.*"):
        data, pos = path.read_bytes(), 0
        while pos < len(data):
            n = int.from_bytes(data[pos : pos + 8], "little")
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + n])
            pos += 16 + n
            for v in event.summary.value:
                scalars.setdefault(v.tag, {})[event.step] = v.simple_value
    return scalars


@pytest.mark.slow
def test_periodic_bench_evaluation_lands_in_metrics(data_path, tmp_path):
    from PIL import Image

    from sp_jax.eval import bench

    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(tmp_path / "rgb.png")
    mask = np.zeros((48, 64), bool)
    mask[10:30, 20:50] = True
    bench.save_mask(tmp_path / "mask.png", mask)
    touch = {"kind": "touchable", "image": "rgb.png", "image_size": [64, 48], "mask": "mask.png", "depth_ref": None}
    records = [{"id": f"t{i}", "category": "OAP", "question": "Point at it.", "answer": "[(400, 300, 800)]", **touch}
               for i in range(2)]  # fmt: skip
    bench.write_bench(tmp_path / "bench.jsonl", records)
    c = config(data_path, eval_every=2, eval_bench=str(tmp_path / "bench.jsonl"), ckpt_every=1000)
    c.stage2.num_steps = 3
    hook = eval_run.periodic_eval_hook(c, common.model_config_from(c), tmp_path / "w")
    result = trainer.train(c, tmp_path / "w", hooks=[hook])

    rows = read_jsonl(tmp_path / "w" / "metrics.jsonl")
    evals = {s: {k: v for k, v in r.items() if k.startswith("eval/")} for s, r in rows.items()}
    assert [s for s, e in evals.items() if e] == [2]  # every eval_every steps, not at the other steps
    ev = evals[2]
    assert {h["step"] for h in result.history if "eval/touchable/overall" in h} == {2}
    saved = (tmp_path / "w" / "eval" / "step_2" / "predictions.jsonl").read_text().splitlines()
    predictions = [json.loads(x) for x in saved]
    assert sorted(p["id"] for p in predictions) == ["t0", "t1"] and ev["eval/missing/n"] == 0, ev

    # The logged score is the saved answers' score, by hand: each query scores the fraction of its well-formed
    # in-range (u, v[, Z]) tuples that land in the mask (row floor(v·48/1000), column floor(u·64/1000)), 0 without one.
    def by_hand(text):
        tuples = [tuple(map(int, t)) for t in re.findall(r"\((\d+),\s*(\d+)(?:,\s*\d+)?\)", text)]
        return np.mean([u < 1000 and v < 1000 and mask[v * 48 // 1000, u * 64 // 1000] for u, v in tuples] or [0])

    assert ev["eval/touchable/overall"] == pytest.approx(np.mean([by_hand(p["text"]) for p in predictions]))
    tb = _tensorboard_scalars(tmp_path / "w")
    assert tb["eval/touchable/overall"] == {2: pytest.approx(ev["eval/touchable/overall"])}
    assert sorted(tb["loss"]) == [1, 2, 3]
