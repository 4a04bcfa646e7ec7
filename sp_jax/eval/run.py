"""`sp-jax eval run`: batched generation over a bench, then scoring and the report.

Generation is a `GenerateFn(queries) -> texts`, so the loop, the files and the scoring do not depend on the model; the
model side is `model_generate_fn`, a small adapter from an `hf.from_pretrained` model to that signature.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sp_jax.eval import bench as bench_lib
from sp_jax.eval import metrics, report
from sp_jax.eval.bench import Query

GenerateFn = Callable[[Sequence[Query]], list[str]]


@dataclass(frozen=True)
class ModelInput:
    """What a model needs for one query: RGB uint8 `[H, W, 3]`, depth uint16 mm `[H, W]` or None, the instruction."""

    rgb: np.ndarray
    depth_mm: np.ndarray | None
    instruction: str
    intrinsics: tuple[float, float, float, float] | None


def model_input(q: Query) -> ModelInput:
    """The query's model input: its image, its depth (the `depth` field, else touchable `depth_ref`), its question."""
    field = "depth" if q.depth is not None else "depth_ref"
    depth = bench_lib.load_depth(q, field) if q.model_depth is not None else None
    return ModelInput(bench_lib.load_image(q), depth, q.question, q.intrinsics)


def model_generate_fn(model_dir: str | Path, sampling: Any, max_new_tokens: int, seed: int = 0) -> GenerateFn:
    """Adapter: `hf.from_pretrained(model_dir)` -> GenerateFn.

    It calls `model.generate_batch(inputs: list[ModelInput], sampling=SamplingConfig, max_new_tokens=int, seed=int)
    -> list[str]` (the decoded answers, special tokens stripped), the batched counterpart of `model.predict`.
    """
    from sp_jax import hf  # the model stack is only needed here, not for scoring

    model = hf.from_pretrained(model_dir)
    if not hasattr(model, "generate_batch"):
        raise RuntimeError(f"{type(model).__name__} from {model_dir} has no generate_batch(inputs, sampling=...)")
    state = {"seed": seed}

    def generate(queries: Sequence[Query]) -> list[str]:
        texts = model.generate_batch(
            [model_input(q) for q in queries], sampling=sampling, max_new_tokens=max_new_tokens, seed=state["seed"]
        )
        state["seed"] += 1  # a fresh sampling key per batch, reproducible from `seed`
        return list(texts)

    return generate


def generate_predictions(queries: Sequence[Query], generate_fn: GenerateFn, batch_size: int) -> dict[str, str]:
    """`{id: text}` for every query, `batch_size` queries per call, with a progress bar."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    out: dict[str, str] = {}
    with tqdm(total=len(queries), desc="generate", unit="query") as bar:
        for start in range(0, len(queries), batch_size):
            batch = queries[start : start + batch_size]
            texts = generate_fn(batch)
            if len(texts) != len(batch) or not all(isinstance(t, str) for t in texts):
                raise RuntimeError(f"generate_fn returned {len(texts)} values for {len(batch)} queries (need strings)")
            out.update((q.id, t) for q, t in zip(batch, texts, strict=True))
            bar.update(len(batch))
    return out


def run(
    bench_path: str | Path,
    generate_fn: GenerateFn,
    out_dir: str | Path,
    batch_size: int = 8,
    rules: metrics.AirRules = metrics.PAPER_RULES,
) -> metrics.Scores:
    """Generate for every query, write `predictions.jsonl`, score, and write `metrics.json` + `report.md` + figures."""
    queries = bench_lib.load_bench(bench_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    predictions = generate_predictions(queries, generate_fn, batch_size)
    bench_lib.write_jsonl(out / "predictions.jsonl", ({"id": q.id, "text": predictions[q.id]} for q in queries))
    scores = metrics.score(queries, predictions, rules)
    report.write_report(scores, out)
    return scores
