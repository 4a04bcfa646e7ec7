"""The training loop: one stage of the two-stage recipe, resumable, on the configured mesh.

`train(config, workdir)` runs `config.train.stage` to its last step and returns the final state and metrics. A workdir
that already holds a checkpoint resumes exactly (state, optimiser, data position); a checkpoint of the other stage is
refused. Stage 2 in a fresh workdir takes only the parameters of `config.train.init_from` (a stage-1 workdir).

The host never waits on the step it just dispatched: metrics of step s are fetched after step s+1 is queued, so the
device stays busy while the previous step is logged. Checkpoints are only written after their step's loss has been
checked, so a NaN never reaches disk.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import signal
import threading
import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from sp_jax import sharding
from sp_jax.configs.common import model_config_from
from sp_jax.train import checkpoint, metrics, optim
from sp_jax.train.step import Batch, ModelFns, TrainState, init_state, make_train_step, state_shardings

Hook = Callable[[int, TrainState], dict[str, float] | None]
PROBE_BATCHES = 4  # packed data: batches read to measure samples per row (the length of an epoch in steps)


@dataclasses.dataclass(frozen=True)
class Model:
    """What the trainer needs from a model: a boxed init (logical axis names on every parameter) and the step fns."""

    init: Callable[[jax.Array], Any]  # rng -> boxed parameter tree (flax `Partitioned` leaves)
    fns: ModelFns
    check_batch: Callable[[Batch], None] = lambda batch: None  # host-side consistency check of one micro-batch


@dataclasses.dataclass
class Data:
    """A checkpointable grain iterator of host micro-batches (this process's share) and the data set's size."""

    iterator: Iterator[Batch]
    num_records: int
    samples_per_row: float = 1.0  # packed batches: mean samples per row (an epoch is num_records / this rows)


@dataclasses.dataclass
class TrainResult:
    state: TrainState
    history: list[dict[str, float]]  # every logged step's metrics (as in metrics.jsonl), this invocation only
    preempted: bool = False  # stopped early by SIGTERM (after saving)


def maybe_initialize_distributed() -> None:
    """`jax.distributed.initialize` when the environment describes a multi-process job (explicitly or via SLURM)."""
    if jax.distributed.is_initialized():
        return
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
            process_id=int(os.environ["JAX_PROCESS_ID"]),
        )
    elif int(os.environ.get("SLURM_NTASKS", "1")) > 1:
        jax.distributed.initialize()  # cluster auto-detection


def build_model(model_cfg: Any) -> Model:
    from sp_jax.models import model as model_lib  # noqa: PLC0415  (heavy; only when training)

    module = model_lib.SpatialPointModel(model_cfg)
    fns = ModelFns(
        hidden=lambda p, b: module.apply({"params": p}, b),
        head=lambda p: model_lib.lm_head_params(model_cfg, p),
        logits=lambda head, h: module.apply({"params": head}, h, method="logits"),
    )
    return Model(
        init=lambda rng: model_lib.init_params(model_cfg, rng),
        fns=fns,
        check_batch=lambda b: model_lib.check_batch(b, model_cfg),
    )


def build_data(config: ml_collections.ConfigDict, model_cfg: Any, micro_batch: int) -> Data:
    from sp_jax.input_pipeline import pipeline  # noqa: PLC0415

    it, n = pipeline.make_iterator(config.data, model_cfg, batch_size=micro_batch)
    if not config.data.packing:
        return Data(iterator=it, num_records=n)
    # Packed: how many samples a row holds, measured on the first batches of a separate iterator (same seed: the same
    # estimate on every run and resume), gives the length of an epoch in steps.
    probe_config = config.data.copy_and_resolve_references()
    probe_config.num_workers = 0
    probe, _ = pipeline.make_iterator(probe_config, model_cfg, batch_size=micro_batch)
    probe_batches = [next(probe) for _ in range(PROBE_BATCHES)]
    rows = sum(b["input_ids"].shape[0] for b in probe_batches)
    samples = sum(metrics.sample_count(b) for b in probe_batches)
    return Data(iterator=it, num_records=n, samples_per_row=samples / rows)


def bench_hook(config: ml_collections.ConfigDict, model_cfg: Any, workdir: Path) -> Hook:
    """Generation on `train.eval_bench` with the current parameters (paper sampling), scored by `sp_jax.eval`;
    predictions and reports go to `workdir/eval/step_N/`, the numeric metrics to metrics.jsonl as `eval/...`."""
    from sp_jax import tokenizer  # noqa: PLC0415  (the eval stack is only needed when evaluating)
    from sp_jax.eval import run as eval_run  # noqa: PLC0415
    from sp_jax.generate import PAPER_SAMPLING  # noqa: PLC0415
    from sp_jax.hf.api import Model as HFModel  # noqa: PLC0415

    tok = tokenizer.load_tokenizer()

    def flatten(prefix: str, tree: Any) -> dict[str, float]:
        if isinstance(tree, dict):
            return {k: v for key, sub in tree.items() for k, v in flatten(f"{prefix}/{key}", sub).items()}
        return {prefix: float(tree)} if isinstance(tree, int | float) and not isinstance(tree, bool) else {}

    def hook(step: int, state: TrainState) -> dict[str, float]:
        generate = eval_run.generate_fn_for(
            HFModel(model_cfg, state.params), tok, PAPER_SAMPLING, config.data.max_answer_tokens, config.train.seed
        )
        scores = eval_run.run(config.train.eval_bench, generate, workdir / "eval" / f"step_{step}")
        return flatten("eval", scores.metrics)

    return hook


def stage_steps(config: ml_collections.ConfigDict, num_records: int, samples_per_row: float = 1.0) -> int:
    s = config[f"stage{config.train.stage}"]
    if s.num_steps > 0:
        return int(s.num_steps)
    return max(1, math.ceil(s.epochs * num_records / (config.train.batch_size * samples_per_row)))


def _stacked_shardings(micro: Batch, mesh: jax.sharding.Mesh) -> Batch:
    """Shardings of the `[A, ...]` accumulation stack: the micro-batch's sharding behind a replicated leading axis."""
    return jax.tree.map(
        lambda s: NamedSharding(mesh, PartitionSpec(None, *s.spec)), sharding.batch_shardings(micro, mesh)
    )


def check_batch(micro: Batch, config: ml_collections.ConfigDict, step: int) -> None:
    """Host-side checks the jitted step cannot make: static length and supervised positions per sample (per
    segment of a row: a packed row holds several samples)."""
    seq_len, k = config.data.seq_len, config.data.max_answer_tokens
    if micro["input_ids"].shape[1] != seq_len:
        raise ValueError(
            f"step {step}: batch sequence length {micro['input_ids'].shape[1]} != config.data.seq_len {seq_len}"
        )
    segments = np.asarray(micro["attention_mask"])
    supervised = np.asarray(micro["loss_mask"]) > 0
    for row in range(segments.shape[0]):
        counts = np.bincount(segments[row][supervised[row]], minlength=1)
        if counts.max() > k:
            raise ValueError(
                f"step {step}: row {row} has {int(counts.max())} supervised tokens > config.data.max_answer_tokens "
                f"{k} (its sample {int(counts.argmax())})"
            )


class _Preemption:
    """SIGTERM sets a flag the loop checks after each step (save, then return); the old handler is restored."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, lambda *_: setattr(self, "requested", True))
        return self

    def __exit__(self, *_):
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


def train(
    config: ml_collections.ConfigDict,
    workdir: str | Path,
    *,
    model: Model | None = None,
    data: Data | None = None,
    hooks: Sequence[Hook] = (),
) -> TrainResult:
    """Run stage `config.train.stage` in `workdir`. `model` / `data` default to the project's model and pipeline."""
    maybe_initialize_distributed()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    stage, tc = config.train.stage, config.train
    if stage not in (1, 2):
        raise ValueError(f"config.train.stage = {stage!r}; expected 1 or 2")
    if stage == 1 and model_config_from(config).depth.input == "none":
        raise ValueError("stage 1 trains only the depth tower, and this config is RGB-only (model.depth.input='none')")
    if tc.batch_size % tc.grad_accum:
        raise ValueError(f"config.train.batch_size {tc.batch_size} not divisible by grad_accum {tc.grad_accum}")
    micro = tc.batch_size // tc.grad_accum
    if micro % jax.process_count():
        raise ValueError(f"micro-batch {micro} not divisible by {jax.process_count()} processes")
    ckpt = checkpoint.Checkpointer(workdir / "checkpoints", keep=tc.keep, async_save=tc.async_checkpoint)
    saved_step = ckpt.latest_step()
    if saved_step is not None:
        saved_stage = ckpt.saved_config(saved_step)["train"]["stage"]
        if saved_stage != stage:
            raise ValueError(
                f"{workdir}: holds a stage-{saved_stage} checkpoint (step {saved_step}); a resume cannot cross stages. "
                f"Start stage {stage} in a new workdir with --config.train.init_from={workdir}"
            )
    model_cfg = model_config_from(config)
    model = model or build_model(model_cfg)
    data = data or build_data(config, model_cfg, micro // jax.process_count())
    if tc.eval_every and tc.eval_bench:
        hooks = (*hooks, bench_hook(config, model_cfg, workdir))
    total = stage_steps(config, data.num_records, data.samples_per_row)
    mesh = sharding.make_mesh(**config.mesh)
    lead = jax.process_index() == 0

    # Abstract init → shardings; nothing is materialised unsharded.
    boxed = jax.eval_shape(model.init, jax.random.key(tc.seed))
    param_sh = sharding.param_shardings(boxed, mesh)
    abstract_params = sharding.unbox(boxed)
    opt = optim.make_optimizer(abstract_params, config.optim, config[f"stage{stage}"].groups, total)
    if lead:
        print(f"stage {stage}: {total} steps, parameter groups:\n{opt.table(abstract_params)}")
    abstract_state = jax.eval_shape(lambda p: init_state(p, opt), abstract_params)
    state_sh = state_shardings(abstract_state, param_sh, opt, mesh)
    target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract_state, state_sh)

    data_source_iter = data.iterator
    if saved_step is not None:
        state = ckpt.restore(target, data_source_iter, saved_step)
    else:
        params = initial_params(config, model, param_sh, target.params)
        state = jax.jit(lambda p: init_state(p, opt), out_shardings=state_sh, donate_argnums=0)(params)

    stacked_sh = None
    step_fn = None
    flops = None
    peak = metrics.device_peak_flops(tc.peak_flops) * jax.device_count()
    writer = metrics.MetricsWriter(workdir, enabled=lead)
    history: list[dict[str, float]] = []
    start = int(state.step)
    pending: tuple[int, dict, dict] | None = None  # (step, device metrics, host stats) of the last dispatched step
    last_done = time.perf_counter()
    config_json = config.to_dict()

    def flush(p) -> None:
        nonlocal last_done
        step, device_metrics, host = p
        m = metrics.to_host(device_metrics)  # blocks until that step finished
        now = time.perf_counter()
        if not math.isfinite(m["loss"]):
            raise FloatingPointError(
                f"step {step}: non-finite loss {m['loss']}; stopping without saving (last checkpoint: "
                f"{ckpt.latest_step()})"
            )
        dt = now - last_done
        last_done = now
        m.update(
            step_time=dt,
            tokens_per_s=host["tokens"] / dt,
            mfu=flops(m["tokens"], host["image_patches"]) / dt / peak,
            batch_crc32=host["crc32"],
            token_utilisation=host["token_utilisation"],
            patch_utilisation=host["patch_utilisation"],
        )
        m["lr"] = next(v for k, v in m.items() if k.startswith("lr/"))
        if step % tc.log_every == 0 or step == total:
            writer.write(step, m)
            history.append({"step": step, **m})
            bar.set_postfix(loss=f"{m['loss']:.4f}", acc=f"{m['token_accuracy']:.3f}")

    from tqdm import tqdm  # noqa: PLC0415

    bar = tqdm(total=total, initial=start, disable=not lead, desc=f"stage {stage}", dynamic_ncols=True)
    preempted = False
    try:
        with _Preemption() as preemption:
            for step in range(start + 1, total + 1):
                micros = [next(data_source_iter) for _ in range(tc.grad_accum)]
                for mb in micros:
                    check_batch(mb, config, step)
                    try:
                        model.check_batch(mb)
                    except ValueError as e:
                        raise ValueError(f"step {step}: {e}") from e
                batch = jax.tree.map(lambda *xs: np.stack(xs), *micros)
                if step_fn is None:
                    stacked_sh = _stacked_shardings(micros[0], mesh)
                    step_fn = make_train_step(model.fns, opt, state_sh, stacked_sh, tc.logits_chunk)
                    seq_len = config.data.seq_len
                    flops = functools.partial(metrics.train_flops_per_step, model_cfg, tc.batch_size, seq_len)
                global_batch = jax.tree.map(
                    lambda x, s: jax.make_array_from_process_local_data(s, x), batch, stacked_sh
                )
                host = {
                    "tokens": float((batch["attention_mask"] != 0).sum()) * jax.process_count(),
                    "crc32": zlib.crc32(np.ascontiguousarray(batch["input_ids"]).tobytes()),
                    # every process's share is taken to look like this one's (list repetition)
                    "image_patches": metrics.image_patches(batch) * jax.process_count(),
                    **metrics.utilisation(batch),
                }
                state, device_metrics = step_fn(state, global_batch)
                if pending is not None:
                    flush(pending)
                pending = (step, device_metrics, host)
                bar.update(1)
                if hooks and tc.eval_every and step % tc.eval_every == 0:
                    flush(pending)
                    pending = None
                    for hook in hooks:
                        if result := hook(step, state):
                            writer.write(step, result)
                            history.append({"step": step, **result})
                if step % tc.ckpt_every == 0 or step == total or preemption.requested:
                    if pending is not None:
                        flush(pending)  # the loss of the step being saved must be finite
                        pending = None
                    ckpt.save(step, state, data_source_iter, config_json)
                if preemption.requested:
                    preempted = True
                    break
            if pending is not None:
                flush(pending)
    finally:
        ckpt.wait()
        ckpt.close()
        writer.close()
        bar.close()
    return TrainResult(state=state, history=history, preempted=preempted)


def initial_params(config: ml_collections.ConfigDict, model: Model, param_sh: Any, target_params: Any) -> Any:
    """Fresh parameters, placed straight into their shardings: stage-1 weights for stage 2, a pretrained folder
    (`model.init`), else random init."""
    tc = config.train
    if tc.stage == 2 and tc.init_from:
        return checkpoint.restore_params(Path(tc.init_from) / "checkpoints", target_params)
    if tc.stage == 2 and model_config_from(config).depth.enabled:
        # An RGB-only model has no stage 1; a SpatialPoint model's stage 2 must not silently start untrained.
        raise ValueError("stage 2 needs config.train.init_from = a stage-1 workdir (its parameters start stage 2)")
    if config.model.init:
        return pretrained_params(config.model.init, model_config_from(config), param_sh, target_params)
    init = jax.jit(lambda rng: sharding.unbox(model.init(rng)), out_shardings=param_sh)
    return init(jax.random.key(tc.seed))


def pretrained_params(path: str | Path, model_cfg: Any, param_sh: Any, target_params: Any) -> Any:
    """Parameters of an HF or sp-jax folder for the model `model_cfg`, each leaf loaded into its target sharding.

    A plain Qwen3-VL source for a SpatialPoint model is converted the way the paper initialises SpatialPoint
    (`models.model.spatialpoint_from_qwen3vl`: the depth tower a copy of the RGB tower, the `<dpt_*>` embedding rows
    the mean of the trained rows). Shapes that do not match the config are an error naming the parameters.
    """
    from sp_jax.hf import checkpoint as hf_checkpoint  # noqa: PLC0415  (HF interop only when importing weights)
    from sp_jax.models import model as model_lib  # noqa: PLC0415
    from sp_jax.models.config import ModelConfig  # noqa: PLC0415

    source_cfg = ModelConfig.from_json(path)
    # A plain source for a SpatialPoint model: load it as the plain model it is, then convert.
    convert = model_cfg.depth.enabled and not source_cfg.depth.enabled
    load_cfg = (
        model_cfg.replace(depth={"input": "none"}, text={"vocab_size": source_cfg.text.vocab_size})
        if convert
        else model_cfg
    )
    if source_cfg.depth.enabled and not model_cfg.depth.enabled:
        raise ValueError(f"{path}: a SpatialPoint checkpoint cannot start this config's RGB-only model")
    if hf_checkpoint.is_sp_jax_folder(path):
        _, params = hf_checkpoint.load_sp_jax_folder(path, shardings=param_sh)
    else:
        _, params = hf_checkpoint.load_hf_folder(path, config=load_cfg, shardings=param_sh)
    if convert:
        # Eager (the conversion reads its token ids as Python ints), on the sharded leaves; the few new arrays (the
        # depth tower copy, the edited embedding) are then moved onto their target shardings.
        params = model_lib.spatialpoint_from_qwen3vl(load_cfg, params, model_cfg.depth)[1]
        checkpoint.check_param_shapes(params, target_params, str(path))
        return jax.device_put(params, param_sh, donate=True)
    checkpoint.check_param_shapes(params, target_params, str(path))
    return params
