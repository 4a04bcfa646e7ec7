"""Shared bench helpers: threads, machine info, timing, the matmul peak, the spec §8.3 baseline config, the HF twin
with identical weights, SpatialPoint-shaped batches, and the one-JSON-object output.

Every bench prints exactly one JSON object on stdout (progress goes to stderr). Timings are the median of several runs
after untimed warm-ups; the 1-minute load average is recorded before and after, because the machine these numbers
come from is a 2-core box shared with other jobs.
"""

from __future__ import annotations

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


def timeit(fn: Callable[[], Any], warmup: int, repeats: int) -> dict[str, Any]:
    """Median wall time of `fn()` (which must block until its work is done) after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "runs_s": [round(t, 4) for t in times]}


def timeit_interleaved(fns: dict[str, Callable[[], Any]], warmup: int, repeats: int) -> dict[str, dict[str, Any]]:
    """`timeit` for several functions, their timed runs interleaved (a, b, a, b, ...) so that a load change on a
    shared machine hits all of them alike; each gets `warmup` untimed calls first."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: {"median_s": statistics.median(t), "runs_s": [round(x, 4) for x in t]} for name, t in times.items()}


def paired_ratio(slow: dict[str, Any], fast: dict[str, Any]) -> float:
    """Median over the interleaved runs of `slow_i / fast_i` (robust to load drift between pairs)."""
    return statistics.median(a / b for a, b in zip(slow["runs_s"], fast["runs_s"], strict=True))


def matmul_fn(n: int = 2048) -> tuple[Callable[[], Any], float]:
    """A blocking call of a jitted f32 `[n, n] @ [n, n]` (compiled here) and its FLOPs."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    f(a, b).block_until_ready()
    return (lambda: f(a, b).block_until_ready()), 2.0 * n**3


def matmul_peak(n: int = 2048, repeats: int = 7) -> dict[str, Any]:
    """Achieved FLOP/s of a jitted f32 `[n, n] @ [n, n]` on the default JAX device: best and median of `repeats`
    (after 2 warm-ups). The best is the machine's attainable matmul peak (what `fraction_of_peak` divides by)."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    t = timeit(lambda: f(a, b).block_until_ready(), warmup=2, repeats=repeats)
    flops = 2.0 * n**3
    return {
        "n": n,
        "best_flops_per_s": flops / min(t["runs_s"]),
        "median_flops_per_s": flops / t["median_s"],
    }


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
    """The spec §8.3 small baseline (100.0M parameters, RGB-only Qwen3-VL, tied) or, `tiny`, a microscopic one.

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
