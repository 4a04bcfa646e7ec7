"""`sp-jax eval run`: batched generation over a bench, then scoring and the report.

Generation is a `GenerateFn(queries) -> texts`, so the loop, the files and the scoring do not depend on the model; the
model side is `sampler_generate_fn`, bench queries → `sp_jax.sampler.Request`s → the model's `Sampler`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
from tqdm import tqdm

from sp_jax.eval import bench as bench_lib
from sp_jax.eval import metrics, report
from sp_jax.eval.bench import Query
from sp_jax.generate import PAPER_SAMPLING, SamplingConfig
from sp_jax.input_pipeline.processor import Processor, ProcessorConfig
from sp_jax.models.config import ModelConfig
from sp_jax.sampler import GrowingShapes, Request, Sampler

GenerateFn = Callable[[Sequence[Query]], list[str]]


def model_input(q: Query, with_answer: bool = False) -> Request:
    """The query as a model request: its image, its depth (the `depth` field, else touchable `depth_ref`), its
    question and intrinsics, and (`with_answer`, for teacher forcing) its reference answer."""
    field = "depth" if q.depth is not None else "depth_ref"
    depth = bench_lib.load_depth(q, field) if q.model_depth is not None else None
    return Request(bench_lib.load_image(q), depth, q.question, q.intrinsics, q.answer if with_answer else None)


def missing_depth_message(q: Query, depth_input: str) -> str:
    """What to do when a depth model meets a query without depth (RoboAfford-Eval ships none)."""
    return (
        f"{q.where}: query {q.id!r} has no depth map, and this model reads depth (depth.input = {depth_input!r}). "
        "Give the bench depth: a 'depth' field per line (16-bit PNG in mm), e.g. `sp-jax bench roboafford --src SRC "
        "--out DIR --depth DEPTH_DIR` (DEPTH_DIR/<image stem>.png, mm) or `--depth-model MODEL_DIR` (a metric "
        "depth-estimation model, e.g. Depth-Anything-V2-Metric); or evaluate an RGB-only model"
    )


def sampler_generate_fn(sampler: Sampler, sampling: SamplingConfig, max_new_tokens: int, seed: int = 0) -> GenerateFn:
    """A GenerateFn over `sampler`: each call is one left-padded batch of the queries' requests, decoded with the
    model's tokenizer (special tokens skipped); a fresh sampling key per call, reproducible from `seed`. A batch is
    padded at least to the largest before it (`GrowingShapes`): one compiled program per bench, not one per prompt
    bucket, and left padding does not change an answer."""
    key = [jax.random.key(seed)]
    shapes = GrowingShapes()

    def generate(queries: Sequence[Query]) -> list[str]:
        if sampler.config.depth.enabled:
            for q in queries:
                if q.model_depth is None:
                    raise bench_lib.BenchError(missing_depth_message(q, sampler.config.depth.input))
        key[0], sub = jax.random.split(key[0])
        batch = sampler.batch([model_input(q) for q in queries], grow=shapes)
        return sampler.decode(sampler.generate(batch, max_new_tokens, sampling, sub))

    return generate


def model_generate_fn(
    model_dir: str | Path,
    sampling: SamplingConfig,
    max_new_tokens: int,
    seed: int = 0,
    processor_config: ProcessorConfig | None = None,
) -> GenerateFn:
    """`sampler_generate_fn` for the model of an HF / sp-jax folder; `processor_config` replaces the folder's
    preprocessing (its tokenizer stays)."""
    sampler = Sampler.from_folder(model_dir)
    if processor_config is not None:
        sampler = sampler.with_processor(Processor(sampler.config, processor_config, sampler.processor.tokenizer))
    return sampler_generate_fn(sampler, sampling, max_new_tokens, seed)


def filled(rows: Sequence[Any], size: int) -> list[Any]:
    """A last partial batch's `rows` followed by copies of its last row up to `size`: the batch gets the full batches'
    shape, so their compiled program is reused instead of a second one compiled for the rest (on an accelerator,
    minutes for a large model). Whoever fills a batch drops the copies' results."""
    return list(rows) + [rows[-1]] * (size - len(rows))


def generate_predictions(queries: Sequence[Query], generate_fn: GenerateFn, batch_size: int) -> dict[str, str]:
    """`{id: text}` for every query, `batch_size` queries per call, with a progress bar.

    A last partial batch after full ones is `filled` with copies of its last query (their answers are dropped).
    Greedy answers do not depend on the batch's other rows."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    out: dict[str, str] = {}
    with tqdm(total=len(queries), desc="generate", unit="query") as bar:
        for start in range(0, len(queries), batch_size):
            batch = list(queries[start : start + batch_size])
            padded = filled(batch, batch_size) if start else batch
            texts = generate_fn(padded)
            if len(texts) != len(padded) or not all(isinstance(t, str) for t in texts):
                raise RuntimeError(f"generate_fn returned {len(texts)} values for {len(padded)} queries (need strings)")
            out.update((q.id, t) for q, t in zip(batch, texts[: len(batch)], strict=True))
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


def periodic_eval_hook(
    config: Any, model_config: ModelConfig, workdir: str | Path
) -> Callable[[int, Any], dict[str, float]]:
    """The trainer's periodic evaluation (`train(..., hooks=[...])`): generation on `config.train.eval_bench` with
    the current parameters (paper sampling), scored; predictions and reports go to `workdir/eval/step_N/`, the
    numeric metrics to metrics.jsonl as `eval/...`. The images are preprocessed as training does
    (`ProcessorConfig.for_training`, which the exported model folder records)."""
    processor = Processor(model_config, ProcessorConfig.for_training(config.data))

    def flatten(prefix: str, tree: Any) -> dict[str, float]:
        if isinstance(tree, dict):
            return {k: v for key, sub in tree.items() for k, v in flatten(f"{prefix}/{key}", sub).items()}
        return {prefix: float(tree)} if isinstance(tree, int | float) and not isinstance(tree, bool) else {}

    def hook(step: int, state: Any) -> dict[str, float]:
        sampler = Sampler(model_config, state.params, processor)
        generate = sampler_generate_fn(sampler, PAPER_SAMPLING, config.data.max_answer_tokens, config.train.seed)
        scores = run(config.train.eval_bench, generate, Path(workdir) / "eval" / f"step_{step}")
        return flatten("eval", scores.metrics)

    return hook
