"""Shared bench helpers: the load gate, the roofline (measured matmul peak + memory read bandwidth, per-phase
floors), threads, machine info, timing, the small baseline config, the HF twin with identical weights,
SpatialPoint-shaped batches, and the one-JSON-object output.

Every bench prints exactly one JSON object on stdout (progress goes to stderr). Timings are the median of several runs
after untimed warm-ups. `BenchRun` records the 1-minute load average before and after: a bench refuses to run when the
load at start is above `BUSY_LOAD` (a shared machine gives meaningless ratios) unless `--allow-busy` is passed, and
then the JSON says `"busy": true`. The roofline (docs/performance.md) is measured in the same process: every bench
reports `roofline_fraction` = floor time / measured time, the floor being the sum over phases of
max(FLOPs / matmul peak, bytes that must move / read bandwidth).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np

TORCH_THREADS = 2
# `--tiny` smoke runs compile their step at XLA's backend optimisation level 0 (no LLVM optimisation of the generated
# code): about half the compile time; nothing a tiny run times is a measurement.
TINY_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}

# Qwen chat-template ids (4B tokenizer).
IM_START, IM_END, NEWLINE, USER, ASSISTANT = 151644, 151645, 198, 872, 77091


def log(*args: Any) -> None:
    print(*args, file=sys.stderr, flush=True)


def loadavg() -> list[float]:
    try:
        return [float(x) for x in open("/proc/loadavg").read().split()[:3]]
    except OSError:
        return []


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def machine_info() -> dict[str, Any]:
    import jax  # noqa: PLC0415

    info = {
        "nproc": os.cpu_count(),
        "cpu": cpu_model(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": jax.device_count(),
        "device_kind": jax.devices()[0].device_kind,
        "python": platform.python_version(),
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
    }
    try:
        import torch  # noqa: PLC0415
        import transformers  # noqa: PLC0415

        info.update(
            torch=torch.__version__, transformers=transformers.__version__, torch_threads=torch.get_num_threads()
        )
    except ImportError:
        pass
    return info


def set_torch_threads(n: int = TORCH_THREADS) -> None:
    import torch  # noqa: PLC0415

    torch.set_num_threads(n)


def run_times(fns: dict[str, Callable[[], Any]], warmup: int, repeats: int) -> dict[str, list[float]]:
    """Wall times in seconds of `repeats` calls of each of `fns` (each must block until its work is done), after
    `warmup` untimed calls each; the timed runs are interleaved (a, b, a, b, ...) so that a load change on a shared
    machine hits all of them alike. The one timing loop of the benches."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return times


def timeit_interleaved(fns: dict[str, Callable[[], Any]], warmup: int, repeats: int) -> dict[str, dict[str, Any]]:
    """`run_times` summarised per function: `median_s` and every run `runs_s` (full precision: `paired_ratio` reads
    them)."""
    return {
        name: {"median_s": statistics.median(t), "runs_s": t} for name, t in run_times(fns, warmup, repeats).items()
    }


def paired_ratio(slow: dict[str, Any], fast: dict[str, Any]) -> float:
    """Median over the interleaved runs of `slow_i / fast_i` (robust to load drift between pairs)."""
    return statistics.median(a / b for a, b in zip(slow["runs_s"], fast["runs_s"], strict=True))


# --- the load gate ----------------------------------------------------------------------------------------------------

BUSY_LOAD = 1.0  # 1-minute load average above which a timing on this 2-core machine is not a measurement


def add_common_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--allow-busy",
        action="store_true",
        help=f"run even when the 1-min load at start is > {BUSY_LOAD}; the JSON is then flagged busy (not a result)",
    )


def parse_args(parser: argparse.ArgumentParser, argv: list[str] | None, tiny: dict[str, Any]) -> argparse.Namespace:
    """`parser.parse_args(argv)`; with `--tiny`, the values in `tiny` replace the defaults, and flags given on the
    command line still win (`--tiny --repeats 3` repeats 3 times)."""
    args = parser.parse_args(argv)
    if args.tiny:  # argparse leaves a namespace's values where no flag is given
        args = parser.parse_args(argv, namespace=argparse.Namespace(**tiny))
    return args


class BenchRun:
    """One bench invocation: the load gate at start, the load and machine info at the end.

    `BenchRun(name, allow_busy)` reads the 1-minute load average and raises `SystemExit` when it is above `BUSY_LOAD`
    unless `allow_busy`; `finish(result)` adds the load before/after, the busy flag and the machine, then prints.
    `timed=False` (a bench that only counts bytes, e.g. from `jax.eval_shape`) records the load but never refuses.
    """

    def __init__(self, name: str, allow_busy: bool, timed: bool = True):
        self.name = name
        self.allow_busy = allow_busy
        self.load_before = loadavg()
        self.busy = timed and bool(self.load_before) and self.load_before[0] > BUSY_LOAD
        if self.busy and not allow_busy:
            raise SystemExit(
                f"{name}: 1-minute load average {self.load_before[0]:.2f} > {BUSY_LOAD} at start: the machine is "
                "busy and the timings would not be a measurement. Rerun on a quiet machine, or pass --allow-busy "
                "(the JSON is then flagged busy)."
            )
        if self.busy:
            log(f"{name}: load {self.load_before[0]:.2f} > {BUSY_LOAD}: running anyway (--allow-busy); flagged busy")

    def finish(self, result: dict[str, Any]) -> dict[str, Any]:
        load_after = loadavg()
        result = {
            "bench": self.name,
            **result,
            "busy": self.busy,
            "load": {
                "before": self.load_before,
                "after": load_after,
                "threshold": BUSY_LOAD,
                "busy_at_end": bool(load_after) and load_after[0] > BUSY_LOAD,
                "allow_busy": self.allow_busy,
            },
            "machine": machine_info(),
        }
        if self.busy:
            result["warning"] = "BUSY MACHINE (--allow-busy): these timings and ratios are not measurements"
        emit(result)
        return result


# --- the roofline -----------------------------------------------------------------------------------------------------


def best_time(fn: Callable[[], Any], repeats: int) -> float:
    """Fastest of `repeats` blocking calls of `fn` (after one untimed call)."""
    return min(run_times({"fn": fn}, warmup=1, repeats=repeats)["fn"])


def matmul_fn(n: int = 2048) -> tuple[Callable[[], Any], float]:
    """A blocking call of a jitted f32 `[n, n] @ [n, n]` (compiled here) and its FLOPs."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    f(a, b).block_until_ready()
    return (lambda: f(a, b).block_until_ready()), 2.0 * n**3


def read_fns(nbytes: int) -> dict[str, Callable[[], Any]]:
    """Blocking jitted kernels that read an f32 buffer of `nbytes` once: a sum, and a matrix-vector product over a
    `[nbytes / 2048, 512]` matrix (the shape of a decode step's LM head)."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    rows = max(nbytes // (4 * 512), 1)
    w = jnp.ones((rows, 512), jnp.float32) * 0.5
    x = jnp.ones((512,), jnp.float32)
    total = jax.jit(jnp.sum)
    matvec = jax.jit(lambda a, b: a @ b)
    return {
        "sum": lambda: total(w).block_until_ready(),
        "matvec": lambda: matvec(w, x).block_until_ready(),
    }


class Roofline:
    """The machine's measured roofline: attainable f32 matmul FLOP/s and memory read bytes/s, in this process.

    Both are the best over every `sample()` call (a bench samples between its timed runs and at the end): the floor
    is computed from the fastest the machine was seen to do, so a loaded moment can lower a fraction, never raise it.
    """

    def __init__(self, matmul_n: int = 2048, read_bytes: int = 256 * 2**20):
        self._matmul, self._matmul_flops = matmul_fn(matmul_n)
        self._reads = read_fns(read_bytes)
        self._read_bytes = (max(read_bytes // 2048, 1)) * 2048
        self.matmul_n = matmul_n
        self.matmul_s: list[float] = []
        self.read_s: dict[str, list[float]] = {k: [] for k in self._reads}

    def sample(self, repeats: int = 3) -> None:
        self.matmul_s.append(best_time(self._matmul, repeats))
        for name, fn in self._reads.items():
            self.read_s[name].append(best_time(fn, repeats))

    @property
    def peak_flops(self) -> float:
        return self._matmul_flops / min(self.matmul_s)

    @property
    def bandwidth(self) -> float:
        return self._read_bytes / min(min(t) for t in self.read_s.values())

    def summary(self) -> dict[str, Any]:
        return {
            "matmul_peak_flops_per_s": self.peak_flops,
            "read_bandwidth_bytes_per_s": self.bandwidth,
            "matmul": f"jitted f32 [{self.matmul_n}]^2 @ [{self.matmul_n}]^2, best of {len(self.matmul_s)} samples",
            "read": f"jitted sum and [rows, 512] @ [512] over {self._read_bytes} B f32, best",
            "read_bandwidth_by_kernel": {k: self._read_bytes / min(v) for k, v in self.read_s.items()},
            "samples": len(self.matmul_s),
        }

    def fraction(self, phases: dict[str, tuple[float, float]], measured_s: float) -> dict[str, Any]:
        """`phases`: name -> (FLOPs, bytes that must move). Floor = sum over phases of max(FLOPs / peak, bytes /
        bandwidth); returns the per-phase floors, the floor, and `roofline_fraction` = floor / `measured_s`."""
        out: dict[str, Any] = {}
        floor = 0.0
        for name, (flops, nbytes) in phases.items():
            compute, memory = flops / self.peak_flops, nbytes / self.bandwidth
            floor += max(compute, memory)
            out[name] = {
                "flops": flops,
                "bytes": nbytes,
                "compute_s": compute,
                "memory_s": memory,
                "bound": "compute" if compute >= memory else "memory",
            }
        return {"phases": out, "floor_s": floor, "measured_s": measured_s, "roofline_fraction": floor / measured_s}


def param_bytes(params: Any) -> dict[str, int]:
    """Bytes of a Qwen3-VL parameter tree by part: `embedding` (the token table, = the tied LM head), `decoder` (the
    decoder layers and final norm), `lm_head` (untied head, else 0), `vision` (towers) and `total`."""
    import jax  # noqa: PLC0415

    parts = {"embedding": 0, "decoder": 0, "lm_head": 0, "vision": 0}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        keys = [getattr(k, "key", str(k)) for k in path]
        if keys[0] == "language_model":
            part = "embedding" if keys[1] == "embed_tokens" else "decoder"
        else:
            part = "lm_head" if keys[0] == "lm_head" else "vision"
        parts[part] += int(np.prod(leaf.shape)) * np.dtype(leaf.dtype).itemsize
    return {**parts, "total": sum(parts.values())}


def emit(result: dict[str, Any]) -> None:
    """Print the one JSON object (floats rounded to 6 significant digits)."""

    def clean(x: Any) -> Any:
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [clean(v) for v in x]
        if isinstance(x, float | np.floating):
            return float(f"{float(x):.6g}") if math.isfinite(x) else None
        if isinstance(x, np.integer):
            return int(x)
        return x

    print(json.dumps(clean(result)), flush=True)


# --- model and data ---------------------------------------------------------------------------------------------------


def baseline_config(tiny: bool = False):
    """The small baseline (docs/performance.md; 100.0M parameters, RGB-only, tied) or, `tiny`, a microscopic one.

    Scan over layers (the project default), no remat, f32 compute and parameters.
    """
    from sp_jax.configs.common import tiny_model  # noqa: PLC0415
    from sp_jax.models.config import ModelConfig  # noqa: PLC0415

    runtime = {"scan_layers": True, "remat_policy": "none", "dtype": "float32", "param_dtype": "float32"}
    if tiny:
        shapes = tiny_model(width=32, vision_layers=2, text_layers=2, deepstack=(0, 1))
        return ModelConfig().replace(**shapes, depth={"input": "none"}, runtime=runtime, tie_word_embeddings=True)
    return ModelConfig().replace(
        vision=dict(
            depth=4,
            hidden_size=256,
            num_heads=4,
            intermediate_size=1024,
            out_hidden_size=512,
            num_position_embeddings=2304,
            deepstack_visual_indexes=(0, 1, 2),
        ),
        text=dict(
            vocab_size=151936,
            hidden_size=512,
            intermediate_size=1408,
            num_hidden_layers=4,
            num_attention_heads=8,
            num_key_value_heads=4,
            head_dim=64,
            mrope_section=(12, 10, 10),
        ),
        depth={"input": "none"},
        runtime=runtime,
        tie_word_embeddings=True,
    )


def hf_and_params(config, seed: int = 0, attn: str = "sdpa"):
    """A randomly initialised HF `Qwen3VLForConditionalGeneration` (f32, `attn` attention) and the same weights as an
    sp-jax parameter tree, converted by the project loader (`save_pretrained` → `sp_jax.hf.checkpoint.load_hf_folder`).
    """
    import torch  # noqa: PLC0415
    import transformers  # noqa: PLC0415

    from sp_jax.hf import checkpoint  # noqa: PLC0415

    hf_config = transformers.Qwen3VLConfig(**config.to_hf_dict())
    for c in (hf_config, hf_config.vision_config, hf_config.text_config):
        c._attn_implementation = attn
    torch.manual_seed(seed)
    model = transformers.Qwen3VLForConditionalGeneration(hf_config).float()
    with tempfile.TemporaryDirectory(prefix="sp_jax_bench_") as folder:
        model.save_pretrained(folder)
        loaded_cfg, params = checkpoint.load_hf_folder(folder)
    loaded_cfg = loaded_cfg.replace(runtime=config.runtime, depth=config.depth)
    return model, params, loaded_cfg


def spatialpoint_batch(
    config,
    batch: int,
    image_size: int,
    instruction_tokens: int,
    answer_tokens: int,
    seed: int = 0,
    with_answer: bool = True,
) -> dict[str, np.ndarray]:
    """A SpatialPoint-shaped batch in HF processor form (numpy), every row the same length, no padding:

        <|im_start|>user\\n<|vision_start|> [image pads] <|vision_end|> [instruction] <|im_end|>\\n
        <|im_start|>assistant\\n [answer] <|im_end|>

    Instruction and answer are random ordinary token ids; pixel values uniform in [-1, 1]. `labels` (HF) are -100
    except the answer tokens and the closing <|im_end|>. With `with_answer=False` the prompt stops after
    `assistant\\n` (a generation prompt).
    """
    rng = np.random.default_rng(seed)
    v = config.vision
    side = image_size // v.patch_size
    grid = np.array([[1, side, side]] * batch, np.int64)
    n_img = side * side // v.spatial_merge_size**2
    rows, labels = [], []
    for _ in range(batch):
        instr = rng.integers(1000, 100000, instruction_tokens).tolist()
        prompt = (
            [IM_START, USER, NEWLINE, config.vision_start_token_id]
            + [config.image_token_id] * n_img
            + [config.vision_end_token_id]
            + instr
            + [IM_END, NEWLINE, IM_START, ASSISTANT, NEWLINE]
        )
        answer = rng.integers(1000, 100000, answer_tokens).tolist() + [IM_END] if with_answer else []
        rows.append(prompt + answer)
        labels.append([-100] * len(prompt) + answer)
    ids = np.array(rows, np.int64)
    types = (ids == config.image_token_id).astype(np.int64)
    pixels = rng.uniform(-1, 1, (batch * side * side, v.patch_dim)).astype(np.float32)
    return {
        "input_ids": ids,
        "attention_mask": np.ones_like(ids),
        "mm_token_type_ids": types,
        "pixel_values": pixels,
        "image_grid_thw": grid,
        "labels": np.array(labels, np.int64),
    }


def sp_jax_train_batch(config, hf_batch: dict[str, np.ndarray]):
    """The sp-jax `Batch` for the same samples, with loss_mask / targets from `labels`
    (loss_mask[t] = 1 where token t+1 is supervised, targets[t] = input_ids[t+1])."""
    from sp_jax.input_pipeline.positions import rope_index  # noqa: PLC0415
    from sp_jax.models.batch import Batch  # noqa: PLC0415
    from sp_jax.models.vision_layout import vision_inputs  # noqa: PLC0415

    ids = hf_batch["input_ids"]
    positions, _ = rope_index(
        ids,
        hf_batch["mm_token_type_ids"],
        image_grid_thw=hf_batch["image_grid_thw"],
        attention_mask=hf_batch["attention_mask"],
        spatial_merge_size=config.vision.spatial_merge_size,
    )
    labels = hf_batch["labels"]
    targets = np.zeros_like(ids)
    targets[:, :-1] = ids[:, 1:]
    loss_mask = np.zeros(ids.shape, np.float32)
    loss_mask[:, :-1] = (labels[:, 1:] != -100).astype(np.float32)
    return Batch(
        input_ids=ids.astype(np.int32),
        attention_mask=hf_batch["attention_mask"].astype(np.int32),
        positions=positions.astype(np.int32),
        rgb=vision_inputs(hf_batch["image_grid_thw"], config.vision, pixel_values=hf_batch["pixel_values"]),
        loss_mask=loss_mask,
        targets=targets.astype(np.int32),
    )


def torch_inputs(hf_batch: dict[str, np.ndarray], keys: tuple[str, ...]) -> dict[str, Any]:
    import torch  # noqa: PLC0415

    return {k: torch.from_numpy(np.ascontiguousarray(hf_batch[k])) for k in keys}
