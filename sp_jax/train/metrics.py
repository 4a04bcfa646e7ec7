"""Training FLOPs (docs/qwen3vl.md) for MFU, the device peak FLOP/s, per-group gradient / update norms, the metrics
writer (JSONL + TensorBoard)."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig, VisionConfig
from sp_jax.train.optim import path_str

# Dense bf16 peak per chip (vendor data sheets); used when the config gives no `train.peak_flops`.
PEAK_FLOPS: dict[str, float] = {
    "NVIDIA H100 80GB HBM3": 989e12,
    "NVIDIA H200": 989e12,
    "NVIDIA A100-SXM4-80GB": 312e12,
    "NVIDIA A100-SXM4-40GB": 312e12,
    "TPU v4": 275e12,
    "TPU v5 lite": 197e12,
    "TPU v5": 459e12,
    "TPU v6 lite": 918e12,
}


# Diagnostic parameter groups (first match wins): where the gradient goes and how far each step moves each part.
NORM_GROUPS: tuple[tuple[str, str], ...] = (
    ("rgb_tower", r"visual/(patch_embed|pos_embed|blocks)/.*"),
    ("rgb_merger", r"visual/merger/.*"),
    ("rgb_deepstack", r"visual/deepstack_mergers/.*"),
    ("depth_tower", r"depth_visual/(patch_embed|pos_embed|blocks)/.*"),
    ("depth_merger", r"depth_visual/merger/.*"),
    ("depth_deepstack", r"depth_visual/deepstack_mergers/.*"),
    ("embedding", r"language_model/embed_tokens/.*"),
    ("lm_head", r"lm_head/.*"),
    ("lm_layers", r"language_model/.*"),
)


def is_logged(step: Any, log_every: int, total: int) -> Any:
    """Whether the trainer logs step `step` (1-based): every `log_every`-th and the last. Works on Python ints and on
    traced step counters alike."""
    return (step % log_every == 0) | (step == total)


def group_norms(prefix: str, tree: Any) -> dict[str, jax.Array]:
    """`{prefix/group: L2 norm}` over the `NORM_GROUPS` a tree of parameter shape holds (traceable)."""
    squares: dict[str, list[jax.Array]] = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = path_str(path)
        group = next((g for g, regex in NORM_GROUPS if re.fullmatch(regex, name)), "other")
        squares.setdefault(group, []).append(jnp.sum(jnp.square(leaf.astype(jnp.float32))))
    return {f"{prefix}/{g}": jnp.sqrt(sum(parts)) for g, parts in squares.items()}


def vision_forward_flops(v: VisionConfig, patches: int) -> float:
    """Forward FLOPs of one tower on one image of `patches` patches (docs/qwen3vl.md; attention within the image)."""
    d, merged = v.hidden_size, 4 * v.hidden_size
    per_patch = 2 * (v.depth * (4 * d * d + 2 * d * v.intermediate_size) + v.patch_dim * d)
    per_patch += 2 * (1 + len(v.deepstack_visual_indexes)) * (merged * merged + merged * v.out_hidden_size) / 4
    per_patch += 4 * v.depth * d * patches
    return per_patch * patches


def text_forward_flops(cfg: ModelConfig, tokens_per_sample: int, head_positions: float) -> dict[str, float]:
    """Forward FLOPs of the decoder on one sample (docs/qwen3vl.md): matmuls over `tokens_per_sample`, causal attention
    (S/2 keys on average) and the LM head at `head_positions` positions."""
    t = cfg.text
    nh, nkv, hd, h = t.num_attention_heads, t.num_key_value_heads, t.head_dim, t.hidden_size
    layer = h * nh * hd + 2 * h * nkv * hd + nh * hd * h + 3 * h * t.intermediate_size
    s = tokens_per_sample
    return {
        "layers": s * 2 * t.num_hidden_layers * layer,
        "attention": s * 4 * t.num_hidden_layers * nh * hd * (s / 2),
        "lm_head": head_positions * 2 * t.vocab_size * h,
    }


def train_flops_per_step(
    cfg: ModelConfig,
    batch_size: int,
    seq_len: int,
    supervised_tokens: float,
    image_patches: Sequence[int],
    segment_lengths: Sequence[int] | None = None,
) -> float:
    """Model FLOPs of one optimiser step (forward + backward = 3x forward) on `batch_size` rows of `seq_len`.

    Counts what the step computes: the decoder's matmuls over all `seq_len` positions of every row, its causal
    attention within each sample (`segment_lengths`: the token count of every sample of the step, a packed row's
    samples each attending only to itself, L²/2 query-key pairs per sample; None: every row one sample of `seq_len`),
    the LM head at the step's `supervised_tokens` (all samples together; padding chunks are skipped), and every real
    image (RGB and depth, `image_patches` patches each) through its tower, attending within the image. Frozen stage-1
    weights are counted like trainable ones (the usual MFU convention), so stage-1 MFU is an upper bound on work done.
    """
    lm = batch_size * text_forward_flops(cfg, seq_len, head_positions=0)["layers"]
    lengths = [seq_len] * batch_size if segment_lengths is None else segment_lengths
    lm += sum(text_forward_flops(cfg, n, head_positions=0)["attention"] for n in lengths)
    head = text_forward_flops(cfg, 0, supervised_tokens)["lm_head"]
    vision = sum(vision_forward_flops(cfg.vision, n) for n in image_patches)
    return 3.0 * (lm + vision + head)


def segment_lengths(batch: Batch) -> list[int]:
    """Token count of every sample of a host batch: the segments of `attention_mask` (ids > 0) in each row (a packed
    row holds several; padding, id 0, is none)."""
    mask = np.asarray(batch.attention_mask)
    counts: list[int] = []
    for row in mask.reshape(-1, mask.shape[-1]):
        per_id = np.bincount(row)[1:]
        counts += per_id[per_id > 0].tolist()
    return counts


def image_patches(batch: Batch) -> list[int]:
    """Patch count of every real image (RGB and depth) of a host batch: its vision segments, per row when the patch
    arrays have a row axis (packed `[..., R, P]`), over the whole patch list otherwise (`[..., N]`)."""
    counts: list[int] = []
    for images in (batch.rgb, batch.depth):
        if images is None:
            continue
        segments = np.asarray(images["segment_ids"])
        rows = segments.reshape(-1, segments.shape[-1])
        for row in rows:
            counts += np.bincount(row)[1:][np.bincount(row)[1:] > 0].tolist()
    return counts


def utilisation(batch: Batch) -> dict[str, float]:
    """Slot utilisation of a host batch: real tokens / token slots, real patches / patch slots (RGB and depth
    towers together; 0 without images)."""
    mask = np.asarray(batch.attention_mask)
    segments = [np.asarray(images["segment_ids"]) for images in (batch.rgb, batch.depth) if images is not None]
    slots = sum(s.size for s in segments)
    patches = sum(int((s != 0).sum()) for s in segments)
    return {
        "token_utilisation": float((mask != 0).sum() / mask.size),
        "patch_utilisation": patches / slots if slots else 0.0,
    }


def measure_matmul_flops(n: int = 1024, repeats: int = 20) -> float:
    """Achieved FLOP/s of a jitted fp32 `n x n` matmul on the default device (best of `repeats`)."""
    x = jnp.ones((n, n), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    f(x).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(x).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def device_peak_flops(configured: float = 0.0) -> float:
    """Peak FLOP/s of one device: the configured value, the data-sheet table, or (CPU, unknown chips) measured."""
    if configured > 0:
        return configured
    kind = jax.devices()[0].device_kind
    for name, flops in PEAK_FLOPS.items():
        if kind.startswith(name):
            return flops
    # Simulated CPU devices share the host's cores: the measured matmul rate is the whole host's, split evenly.
    return measure_matmul_flops() / jax.device_count()


def to_host(metrics: dict[str, Any]) -> dict[str, float]:
    return {k: float(np.asarray(v)) for k, v in metrics.items()}


class MetricsWriter:
    """One JSON line per logged step in `workdir/metrics.jsonl` (floats at full precision) and TensorBoard scalars."""

    def __init__(self, workdir: str | Path, enabled: bool = True):
        from tensorboardX import SummaryWriter  # heavy import, only on the logging process

        self.enabled = enabled
        self.path = Path(workdir) / "metrics.jsonl"
        self._tb = SummaryWriter(str(Path(workdir) / "tensorboard")) if enabled else None
        self._file = self.path.open("a") if enabled else None

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        self._file.write(json.dumps({"step": step, **metrics}) + "\n")  # json writes floats with repr: exact
        self._file.flush()
        for key, value in metrics.items():
            self._tb.add_scalar(key, value, step)

    def close(self) -> None:
        if self.enabled:
            self._file.close()
            self._tb.close()
