"""Shared test helpers: the `sp-jax` entry point run in process, and a toy language model for trainer tests.

`run_cli(argv, capsys)` runs `sp-jax ARGV` as the console script would (argparse's usage errors included) and returns
its exit status and stderr. `tiny_lm()` is a `ModelFns` that compiles in about a second: an embedding plus one RGB
patch feature, so the trainer runs on real batches without the cost of the real model. `mini_batch()` is one real
batch of the SpatialPoint mini model (configs/mini.py).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from sp_jax import cli
from sp_jax import tokenizer as tokenizer_lib
from sp_jax.configs import common, mini
from sp_jax.input_pipeline import processor as processor_lib
from sp_jax.models.adapter import ModelFns
from sp_jax.models.batch import Batch, stack

VOCAB, PATCH, WIDTH = 151936, 1536, 8  # the Qwen vocabulary (real token ids), mini's patch length, a tiny width


# XLA:CPU's own backend optimisation level (`XLA_FLAGS=--help`), which the suite lowers to 0 (tests/conftest.py): for
# a program that a test compares with what XLA compiles by default.
XLA_DEFAULT_LEVEL = {"xla_backend_optimization_level": 3}


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    """`sp-jax ARGV` in process → (exit status, stderr)."""
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse's own usage errors
        rc = e.code
    return rc, capsys.readouterr().err


class TinyLM(nn.Module):
    """Embedding + the mean of the RGB patches' features: each row's own patches when packed (`[B, P, C]` pixel
    values), all the batch's patches when not (`[N, C]`). `poison` makes every hidden state NaN."""

    poison: bool = False

    @nn.compact
    def __call__(self, batch: Batch) -> jnp.ndarray:
        normal = nn.initializers.normal(0.1)
        emb = self.param("embedding", nn.with_logical_partitioning(normal, ("vocab", "embed")), (VOCAB, WIDTH))
        w = self.param("kernel", nn.with_logical_partitioning(normal, ("vit_patch", "vit_embed")), (PATCH, WIDTH))
        features = jnp.tanh(batch.rgb["pixel_values"] @ w)
        feature = features.mean(1)[:, None] if features.ndim == 3 else features.mean(0)  # [B, 1, W] or [W]
        h = emb[batch.input_ids] + feature  # [B, T, W]
        return h * jnp.nan if self.poison else h

    def vocab_major_logits(self, h: jnp.ndarray) -> jnp.ndarray:  # [C, D] -> [V, C]
        return self.variables["params"]["embedding"] @ h.T


def tiny_lm(poison: bool = False) -> ModelFns:
    """`TinyLM` as the trainer's model functions (parameters under `language_model/`, the head is the embedding)."""
    m = TinyLM(poison)
    ids = np.zeros((1, 4), np.int32)
    example = Batch(ids, ids, np.zeros((3, 1, 4), np.int32), rgb={"pixel_values": np.zeros((4, PATCH), np.float32)})
    return ModelFns(
        init=lambda rng: {"language_model": m.init(rng, example)["params"]},
        hidden=lambda p, b: m.apply({"params": p["language_model"]}, b),
        head=lambda p: {"embedding": p["language_model"]["embedding"]},
        vocab_major_logits=lambda head, h: m.apply({"params": head}, h, method="vocab_major_logits"),
    )


def mini_batch() -> Batch:
    """Two samples (RGB, depth, one and two answer points) through the processor and collate at the mini config's
    static sizes, as a one-micro-batch stack `[1, ...]`."""
    c = mini.get_config()
    cfg = common.model_config_from(c)
    size = c.data.image_size
    proc = processor_lib.Processor(
        cfg,
        processor_lib.ProcessorConfig(image_size=(size, size), max_length=c.data.seq_len),
        tokenizer_lib.load_tokenizer(),
    )
    rng = np.random.default_rng(0)
    examples = [
        proc(
            rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            rng.integers(300, 5000, (size, size), dtype=np.uint16),
            f"Point at object {i}.",
            answer,
        )
        for i, answer in enumerate(["[(107, 53, 1000)]", "[(207, 103, 1001), (12, 900, 4000)]"])
    ]
    patches = sum(e["rgb"]["pixel_values"].shape[0] for e in examples)
    return stack([processor_lib.collate(examples, cfg.vision, c.data.seq_len, patches)])
