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
from jax.experimental import multihost_utils
from tqdm import tqdm

from sp_jax import sharding
from sp_jax.configs.common import model_config_from
from sp_jax.errors import UserError
from sp_jax.hf import checkpoint as hf_checkpoint
from sp_jax.input_pipeline import pipeline
from sp_jax.models import model as model_lib
from sp_jax.models.adapter import ModelFns, build_model
from sp_jax.models.batch import VISION_FIELDS, Batch, stack, vision_per_row
from sp_jax.models.config import ModelConfig
from sp_jax.train import checkpoint, metrics
from sp_jax.train.state import StateLayout, TrainState, fresh_state, random_params, state_layout
from sp_jax.train.step import make_train_step

# Called every `train.eval_every` steps with the state just updated; returns metrics to log (or None). The periodic
# bench evaluation is one (`sp_jax.eval.run.periodic_eval_hook`): the caller passes it, the trainer knows no evaluation.
Hook = Callable[[int, TrainState], dict[str, float] | None]
PROBE_BATCHES = 4  # packed data: batches read to measure samples per row (the length of an epoch in steps)


@dataclasses.dataclass
class Data:
    """A checkpointable grain iterator of host micro-batches (this process's share) and the data set's size."""

    iterator: Iterator[Batch]
    num_records: int
    samples_per_row: float = 1.0  # packed batches: mean samples per row (an epoch is num_records / this rows)
    vocab: np.ndarray | None = None  # `train.vocab_rows`: the token ids the split's examples contain [N]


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


def pipeline_data(config: ml_collections.ConfigDict, model_cfg: ModelConfig, micro_batch: int) -> Data:
    """The grain pipeline of `config.data` for this process (`micro_batch` sequences per host batch)."""
    it, n = pipeline.make_iterator(config.data, model_cfg, batch_size=micro_batch)
    vocab = pipeline.data_vocabulary(config.data, model_cfg) if config.train.get("vocab_rows", False) else None
    if not config.data.get("packing", False):
        return Data(iterator=it, num_records=n, vocab=vocab)
    # Packed: how many samples a row holds, measured on the first global batches of a separate iterator (same seed: the
    # same estimate on every run, resume and process), gives the length of an epoch in steps.
    probe_config = config.data.copy_and_resolve_references()
    probe_config.num_workers = 0
    probe, _ = pipeline.make_iterator(
        probe_config, model_cfg, batch_size=micro_batch * jax.process_count(), shard_index=0, shard_count=1
    )
    probe_batches = [next(probe) for _ in range(PROBE_BATCHES)]
    rows = sum(b.input_ids.shape[0] for b in probe_batches)
    samples = sum(len(metrics.segment_lengths(b)) for b in probe_batches)
    return Data(iterator=it, num_records=n, samples_per_row=samples / rows, vocab=vocab)


def stage_steps(config: ml_collections.ConfigDict, num_records: int, samples_per_row: float = 1.0) -> int:
    s = config[f"stage{config.train.stage}"]
    if s.num_steps > 0:
        return int(s.num_steps)
    return max(1, math.ceil(s.epochs * num_records / (config.train.batch_size * samples_per_row)))


def check_lengths(micro: Batch, config: ml_collections.ConfigDict) -> None:
    """Host-side checks the jitted step cannot make: static length and supervised positions per sample (per segment
    of a row: a packed row holds several samples)."""
    seq_len, k = config.data.seq_len, config.data.max_answer_tokens
    if micro.input_ids.shape[1] != seq_len:
        raise UserError(f"batch sequence length {micro.input_ids.shape[1]} != config.data.seq_len {seq_len}")
    segments, supervised = np.asarray(micro.attention_mask), np.asarray(micro.loss_mask) > 0
    for row in range(segments.shape[0]):
        counts = np.bincount(segments[row][supervised[row]], minlength=1)
        if counts.max() > k:
            raise UserError(
                f"row {row} has {int(counts.max())} supervised tokens > config.data.max_answer_tokens {k} "
                f"(its sample {int(counts.argmax())}; raise --config.data.max_answer_tokens)"
            )


def _positive_int(config: ml_collections.ConfigDict, key: str) -> int:
    section, _, leaf = key.rpartition(".")
    value = config[section][leaf]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise UserError(f"config.{key} = {value!r}: expected a positive integer")
    return value


def check_config(config: ml_collections.ConfigDict) -> int:
    """Refuse a stage the config cannot run, before anything is built; returns the per-process micro-batch size."""
    stage = config.train.stage
    if stage not in (1, 2):
        raise UserError(f"config.train.stage = {stage!r}; expected 1 or 2")
    if stage == 1 and model_config_from(config).depth.input == "none":
        raise UserError("stage 1 trains only the depth tower, and this config is RGB-only (model.depth.input='none')")
    batch, accum = _positive_int(config, "train.batch_size"), _positive_int(config, "train.grad_accum")
    for key in ("data.seq_len", "data.max_answer_tokens", "train.log_every", "train.ckpt_every"):
        _positive_int(config, key)
    if batch % accum:
        raise UserError(f"config.train.batch_size = {batch} is not divisible by config.train.grad_accum = {accum}")
    try:
        mesh = sharding.make_mesh(**config.mesh)
    except ValueError as e:
        raise UserError(f"config.mesh: {e}") from e
    micro, batch_devices, processes = batch // accum, sharding.batch_shard_count(mesh), jax.process_count()
    if micro % processes or micro % batch_devices:
        raise UserError(
            f"config.train.batch_size / grad_accum = {micro} (the micro-batch) must be divisible by the "
            f"{batch_devices} devices of the mesh's data x fsdp axes and by {processes} process(es)"
        )
    if batch_devices % processes:
        # Each process loads only its block of rows, so the batch axis must be split at least once per process.
        raise UserError(
            f"config.mesh: the data x fsdp axes ({batch_devices} devices) must be a multiple of the {processes} "
            "processes (each process holds its own rows of every batch)"
        )
    if processes > 1 and config.train.eval_every and config.train.eval_bench:
        raise UserError("config.train.eval_every: the periodic bench evaluation runs in single-process jobs only")
    return micro // processes


class _Preemption:
    """SIGTERM sets a flag the loop checks after each step (save, then return); the old handler is restored.

    In a multi-process job the processes agree after every step (any process signalled stops all, at the same step),
    since saving is collective and one process leaving alone would leave the others waiting."""

    def __init__(self):
        self.signalled = False
        self._previous = None

    @property
    def requested(self) -> bool:
        if jax.process_count() == 1:
            return self.signalled
        return bool(multihost_utils.process_allgather(np.asarray(self.signalled)).any())

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, lambda *_: setattr(self, "signalled", True))
        return self

    def __exit__(self, *_):
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


class _StepLog:
    """Metrics of the step dispatched last, fetched only after the next one is queued (the device never waits on the
    host); a non-finite loss stops the run before anything of that step is saved."""

    def __init__(self, config: ml_collections.ConfigDict, flops_cfg: ModelConfig, total: int, writer, bar, ckpt):
        tc = config.train
        self.log_every, self.total, self.writer, self.bar, self.ckpt = tc.log_every, total, writer, bar, ckpt
        self.peak = metrics.device_peak_flops(tc.peak_flops) * jax.device_count()
        self.flops = functools.partial(metrics.train_flops_per_step, flops_cfg, tc.batch_size, config.data.seq_len)
        self.history: list[dict[str, float]] = []
        self.pending: tuple[int, dict, dict] | None = None  # (step, device metrics, host stats)
        self.last_done = time.perf_counter()

    def dispatched(self, step: int, device_metrics: dict, host: dict) -> None:
        self.flush()
        self.pending = (step, device_metrics, host)

    def write(self, step: int, m: dict[str, float]) -> None:
        self.writer.write(step, m)
        self.history.append({"step": step, **m})

    def flush(self) -> None:
        if self.pending is None:
            return
        (step, device_metrics, host), self.pending = self.pending, None
        m = metrics.to_host(device_metrics)  # blocks until that step finished
        now = time.perf_counter()
        if not math.isfinite(m["loss"]):
            raise FloatingPointError(
                f"step {step}: non-finite loss {m['loss']}; stopping without saving (last checkpoint: "
                f"{self.ckpt.latest_step()})"
            )
        dt, self.last_done = now - self.last_done, now
        m.update(
            step_time=dt,
            tokens_per_s=host["tokens"] / dt,
            mfu=self.flops(m["tokens"], host["image_patches"], host["segment_lengths"]) / dt / self.peak,
            batch_crc32=host["crc32"],
            token_utilisation=host["token_utilisation"],
            patch_utilisation=host["patch_utilisation"],
        )
        m["lr"] = next(v for k, v in m.items() if k.startswith("lr/"))
        if metrics.is_logged(step, self.log_every, self.total):
            self.write(step, m)
            self.bar.set_postfix(loss=f"{m['loss']:.4f}", acc=f"{m['token_accuracy']:.3f}")


def _checked_micro_batches(data: Data, model: ModelFns, config: ml_collections.ConfigDict, step: int) -> list[Batch]:
    micros = [next(data.iterator) for _ in range(config.train.grad_accum)]
    for mb in micros:
        try:
            check_lengths(mb, config)
            model.check_batch(mb)
        except ValueError as e:
            raise UserError(f"step {step}: {e}") from e
    return micros


def _check_process_local(batch: Batch) -> None:
    """A multi-process job assembles each global batch from the processes' rows: every field must have a batch axis."""
    if jax.process_count() == 1:
        return
    for name in VISION_FIELDS:
        images = getattr(batch, name)
        if images is not None and not vision_per_row(images, stacked=True):
            raise UserError(
                f"batch.{name}: one patch list for the whole batch cannot be split over {jax.process_count()} "
                "processes; multi-process training needs per-row vision inputs [B, P, ...] (the grain pipeline's)"
            )


def train(
    config: ml_collections.ConfigDict,
    workdir: str | Path,
    *,
    model: ModelFns | None = None,
    data: Data | None = None,
    hooks: Sequence[Hook] = (),
) -> TrainResult:
    """Run stage `config.train.stage` in `workdir`. `model` / `data` default to the project's model and pipeline;
    `hooks` run every `train.eval_every` steps."""
    # --- setup: checks, data, state layout, the state (resumed or fresh)
    maybe_initialize_distributed()
    micro = check_config(config)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    tc, stage = config.train, config.train.stage
    ckpt = checkpoint.Checkpointer(workdir / "checkpoints", keep=tc.keep, async_save=tc.async_checkpoint)
    saved_step = ckpt.latest_step()
    if saved_step is not None and (saved_stage := ckpt.saved_config(saved_step)["train"]["stage"]) != stage:
        raise UserError(
            f"{workdir}: holds a stage-{saved_stage} checkpoint (step {saved_step}); a resume cannot cross stages. "
            f"Start stage {stage} in a new workdir with --config.train.init_from={workdir}"
        )
    model_cfg = model_config_from(config)
    data = data or pipeline_data(config, model_cfg, micro)
    if model is None:
        model = build_model(model_cfg, data.vocab)
    elif data.vocab is not None:
        raise UserError("config.train.vocab_rows cuts the project's model's head; it cannot cut a model passed in")
    total = stage_steps(config, data.num_records, data.samples_per_row)
    mesh = sharding.make_mesh(**config.mesh)
    layout = state_layout(model.init, mesh, config.optim, config[f"stage{stage}"].groups, total, tc.seed)
    lead = jax.process_index() == 0
    if lead:
        print(f"stage {stage}: {total} steps, parameter groups:\n{layout.opt.table(layout.abstract_params)}")
    if lead and model.vocab is not None:
        print(
            f"train.vocab_rows: the LM head trains the {len(model.vocab.ids)} token ids of the data; the other "
            f"{model.vocab.absent} rows are tied to row {model.vocab.shared}"
        )
    if saved_step is not None:
        state = ckpt.restore(layout.target, data.iterator, saved_step)
    else:
        params = initial_params(config, model, layout)
        if model.vocab is not None:
            params = jax.jit(model.keep_vocab, out_shardings=layout.param_shardings, donate_argnums=0)(params)
        state = fresh_state(layout, params)
    writer = metrics.MetricsWriter(workdir, enabled=lead)
    bar = tqdm(total=total, initial=int(state.step), disable=not lead, desc=f"stage {stage}", dynamic_ncols=True)
    # MFU counts the head the step computes: under train.vocab_rows, the cut head's N + 1 columns, not V.
    flops_cfg = model_cfg if model.vocab is None else model_cfg.replace(text={"vocab_size": len(model.vocab.columns)})
    log = _StepLog(config, flops_cfg, total, writer, bar, ckpt)
    config_json = config.to_dict()
    step_fn = batch_sh = None
    preempted = False
    try:
        # --- loop: one optimiser step per iteration; hooks, checkpoints and SIGTERM after it
        with _Preemption() as preemption:
            for step in range(int(state.step) + 1, total + 1):
                batch = stack(_checked_micro_batches(data, model, config, step))
                if step_fn is None:
                    _check_process_local(batch)
                    batch_sh = sharding.batch_shardings(batch, mesh, stacked=True)
                    step_fn = make_train_step(model, layout, batch_sh, tc.logits_chunk, tc.log_every, total)
                global_batch = jax.tree.map(jax.make_array_from_process_local_data, batch_sh, batch)
                host = {
                    "tokens": float((batch.attention_mask != 0).sum()) * jax.process_count(),
                    "crc32": zlib.crc32(np.ascontiguousarray(batch.input_ids).tobytes()),
                    # every process's share is taken to look like this one's (list repetition)
                    "image_patches": metrics.image_patches(batch) * jax.process_count(),
                    "segment_lengths": metrics.segment_lengths(batch) * jax.process_count(),
                    **metrics.utilisation(batch),
                }
                state, device_metrics = step_fn(state, global_batch)
                log.dispatched(step, device_metrics, host)
                bar.update(1)
                if hooks and tc.eval_every and step % tc.eval_every == 0:
                    log.flush()
                    for hook in hooks:
                        if result := hook(step, state):
                            log.write(step, result)
                stop = preemption.requested
                if step % tc.ckpt_every == 0 or step == total or stop:
                    log.flush()  # the loss of the step being saved must be finite
                    ckpt.save(step, state, data.iterator, config_json)
                if stop:
                    preempted = True
                    break
            log.flush()
    finally:
        # --- teardown
        ckpt.wait()
        ckpt.close()
        writer.close()
        bar.close()
    return TrainResult(state=state, history=log.history, preempted=preempted)


def initial_params(config: ml_collections.ConfigDict, model: ModelFns, layout: StateLayout) -> Any:
    """Fresh parameters, placed straight into their shardings: stage-1 weights for stage 2, a pretrained folder
    (`model.init`), else random init."""
    tc = config.train
    target_params = layout.target.params
    if tc.stage == 2 and tc.init_from:
        return checkpoint.restore_params(Path(tc.init_from) / "checkpoints", target_params)
    if tc.stage == 2 and model_config_from(config).depth.enabled:
        # An RGB-only model has no stage 1; a SpatialPoint model's stage 2 must not silently start untrained.
        raise UserError("stage 2 needs config.train.init_from = a stage-1 workdir (its parameters start stage 2)")
    if config.model.init:
        return pretrained_params(config.model.init, model_config_from(config), layout.param_shardings, target_params)
    return random_params(layout, model.init, tc.seed)


def pretrained_params(path: str | Path, model_cfg: ModelConfig, param_sh: Any, target_params: Any) -> Any:
    """Parameters of an HF or sp-jax folder for the model `model_cfg`, each leaf loaded into its target sharding.

    A plain Qwen3-VL source for a SpatialPoint model is converted the way the paper initialises SpatialPoint
    (`models.model.spatialpoint_from_qwen3vl`: the depth tower a copy of the RGB tower, the `<dpt_*>` embedding rows
    the mean of the trained rows). Shapes that do not match the config are an error naming the parameters.
    """
    source_cfg = ModelConfig.from_json(path)
    # A plain source for a SpatialPoint model: load it as the plain model it is, then convert.
    convert = model_cfg.depth.enabled and not source_cfg.depth.enabled
    load_cfg = (
        model_cfg.replace(depth={"input": "none"}, text={"vocab_size": source_cfg.text.vocab_size})
        if convert
        else model_cfg
    )
    if source_cfg.depth.enabled and not model_cfg.depth.enabled:
        raise UserError(f"{path}: a SpatialPoint checkpoint cannot start this config's RGB-only model")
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
