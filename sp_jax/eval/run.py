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


def model_generate_fn(
    model_dir: str | Path, sampling: Any, max_new_tokens: int, seed: int = 0, processor_config: Any = None
) -> GenerateFn:
    """`hf.from_pretrained(model_dir)` with the folder's tokenizer (else the bundled Qwen3 one) and the preprocessing
    it was trained with (`processor_config_from_folder`, unless `processor_config` is given) -> `generate_fn_for`."""
    from sp_jax import hf, tokenizer  # the model stack is only needed here, not for scoring
    from sp_jax.input_pipeline import processor as proc

    model = hf.from_pretrained(model_dir)
    has_tokenizer = any((Path(model_dir) / f).is_file() for f in ("tokenizer.json", "tokenizer_config.json"))
    tok = tokenizer.load_tokenizer(model_dir if has_tokenizer else None)
    processor_config = processor_config or proc.processor_config_from_folder(model_dir)
    return generate_fn_for(model, tok, sampling, max_new_tokens, processor_config, seed)


def missing_depth_message(q: Query, depth_input: str) -> str:
    """What to do when a depth model meets a query without depth (RoboAfford-Eval ships none)."""
    return (
        f"{q.where}: query {q.id!r} has no depth map, and this model reads depth (depth.input = {depth_input!r}). "
        "Give the bench depth: a 'depth' field per line (16-bit PNG in mm), e.g. `sp-jax bench roboafford --src SRC "
        "--out DIR --depth DEPTH_DIR` (DEPTH_DIR/<image stem>.png, mm) or `--depth-model MODEL_DIR` (a metric "
        "depth-estimation model, e.g. Depth-Anything-V2-Metric); or evaluate an RGB-only model"
    )


def generate_fn_for(
    model: Any, tok: Any, sampling: Any, max_new_tokens: int, processor_config: Any, seed: int = 0
) -> GenerateFn:
    """Adapter from an `hf.Model` to a GenerateFn: the input pipeline's `Processor` + left-padded `collate` + the
    jitted decode loop (`generate.generate_jit`), decoded with `tok` (special tokens skipped).

    `processor_config` is the preprocessing the model was trained with (a folder's `processor_config_from_folder`,
    or the training config's `pipeline.processor_config`): there is no default, so train and inference agree.

    Depth goes to the model only when its config has a depth input; an RGB-only model ignores the bench's depth.
    Shapes are bucketed (`hf.api.bucket`) so batches reuse compiled programs.
    """
    import jax
    import jax.numpy as jnp

    from sp_jax import generate as gen
    from sp_jax.hf.api import bucket
    from sp_jax.input_pipeline import processor as proc

    processor = proc.Processor(model.config, processor_config, tok)
    eos = model.generation_config.get("eos_token_id", model.config.text.eos_token_id)
    eos_ids = tuple(int(e) for e in (eos if isinstance(eos, list | tuple) else [eos]))
    pad_id = int(model.generation_config.get("pad_token_id", processor.pad_id))
    key = [jax.random.key(seed)]

    def generate(queries: Sequence[Query]) -> list[str]:
        examples = []
        for q in queries:
            if processor.depth_enabled and q.model_depth is None:
                raise bench_lib.BenchError(missing_depth_message(q, model.config.depth.input))
            x = model_input(q)
            depth = x.depth_mm if processor.depth_enabled else None
            examples.append(processor(x.rgb, depth, x.instruction, intrinsics=x.intrinsics))
        n_patches = sum(len(e["rgb"]["pixel_values"]) for e in examples)
        batch = proc.collate(
            examples,
            model.config.vision,
            pad_to_length=bucket(max(len(e["input_ids"]) for e in examples)),
            pad_patches_to=bucket(n_patches),
            padding_side="left",
            pad_token_id=processor.pad_id,
        )
        batch = {k: batch[k] for k in ("input_ids", "attention_mask", "positions", "rgb", "depth") if k in batch}
        deltas = jnp.asarray([[e["rope_delta"]] for e in examples], jnp.int32)
        key[0], sub = jax.random.split(key[0])  # a fresh sampling key per batch, reproducible from `seed`
        tokens, length = gen.generate_jit(
            model.params,
            jax.device_put(batch),
            deltas,
            sub,
            config=model.config,
            max_new_tokens=max_new_tokens,
            eos_ids=eos_ids,
            pad_id=pad_id,
            sampling=sampling,
        )
        return tok.batch_decode(np.asarray(tokens)[:, : int(length)], skip_special_tokens=True)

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
