"""`sp-jax demo`: the main job on the embedded default — synthetic RGB-D data, two-stage training, evaluation, report.

    sp-jax demo [--workdir DIR] [--config FILE[:variants]] [--compare] [--scenes N] [--bench-scenes M]
                [--config.a.b=value ...]

1. `sp-jax data synth` writes train + bench scenes to `DIR/data` (at the config's image size, so nothing is resized).
2. Stage 1 trains only the depth tower (10x lr) in `DIR/<variant>/stage1`; stage 2 trains everything in
   `DIR/<variant>/stage2`, starting from the stage-1 parameters with a fresh optimiser. An RGB-only variant
   (`--config.model.depth.input=none`) has no depth tower, hence no stage 1: it runs stage 2 from the random init.
3. The final parameters are exported to `DIR/<variant>/model` (an sp-jax folder `sp-jax predict` can load) and run
   on the bench with batched greedy decoding (`DIR/<variant>/eval`: predictions, metrics, per-variant report).
4. A trivial baseline (every answer = the image centre at the median valid depth of the query's input depth) is
   scored by the same scorer (`DIR/baseline`); `DIR/report.md` + `DIR/figures/` + `DIR/metrics.json` put the model(s)
   and the baseline side by side on the headline metrics.

`--compare` runs the depth variant and its RGB-only twin (same config otherwise) and reports both. Re-running with the
same workdir resumes: finished data, stages and evaluations are reused (the trainer resumes unfinished stages).
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ml_collections
import numpy as np
from PIL import Image, ImageDraw

from sp_jax.errors import UserError
from sp_jax.eval import bench as bench_lib
from sp_jax.eval import metrics as metrics_lib
from sp_jax.eval import report as report_lib
from sp_jax.eval.bench import Query
from sp_jax.eval.grounding import summary as grounding_summary
from sp_jax.train.cli import load_config

# (section, key path, label, higher is better): the numbers the trained model must beat the baseline on.
HEADLINE: tuple[tuple[str, str, str, bool], ...] = (
    ("touchable", "overall", "touchable Acc2D (overall)", True),
    ("touchable", "mae_z_mm.all", "touchable MAE_Z all (mm)", False),
    ("air", "DirPt", "air DirPt", True),
    ("air", "MetPt@5cm", "air MetPt@5cm", True),
    ("air", "FullPt", "air FullPt", True),
    ("air", "MeanErr_cm", "air MeanErr (cm)", False),
)
_COLORS = ((40, 110, 255), (230, 90, 20), (40, 170, 60), (160, 60, 200))


def default_config_path() -> str:
    return importlib.util.find_spec("sp_jax.configs.demo").origin


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sp-jax demo", description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, default=Path("sp_jax_demo"), help="output folder (default ./sp_jax_demo)")
    p.add_argument("--config", default=None, help="config file[:variants] (default: the bundled configs/demo.py)")
    p.add_argument("--compare", action="store_true", help="also train the RGB-only twin and report both")
    p.add_argument("--scenes", type=int, default=530, help="synthetic scenes in all (train + bench)")
    # 30 scenes = 300 queries: with 10 (100 queries) a baseline metric could rest on a single point.
    p.add_argument("--bench-scenes", type=int, default=30, help="scenes held out as the bench")
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--eval-batch-size", type=int, default=8)
    p.add_argument("--examples", type=int, default=2, help="drawn bench queries per category in the report")
    return p


# ----------------------------------------------------------------------------------------------------------------------
# Steps.


def build_data(args: argparse.Namespace, image_size: int, out: Path) -> Path:
    """`sp-jax data synth` into `out` (skipped when `out` already holds the same build); returns the TFDS folder."""
    from sp_jax.data_engine import cli as data_cli  # noqa: PLC0415

    spec = {"scenes": args.scenes, "bench_scenes": args.bench_scenes, "seed": args.data_seed, "size": image_size}
    marker = out / "demo_data.json"
    if marker.exists():
        done = json.loads(marker.read_text())
        if done != spec:
            raise UserError(f"{out} holds a different data set ({done}, asked {spec}); use a new --workdir")
        print(f"data: reusing {out}")
    else:
        argv = ["synth", "--out", str(out), "--scenes", str(args.scenes), "--bench-scenes", str(args.bench_scenes)]
        argv += ["--seed", str(args.data_seed), "--size", f"{image_size},{image_size}"]
        if data_cli.main(argv) != 0:
            raise RuntimeError("sp-jax data synth failed (see above)")
        marker.write_text(json.dumps(spec) + "\n")
    return out / "tfds" / "spatialpoint" / "1.0.0"


def stage_config(config: ml_collections.ConfigDict, stage: int, init_from: Path | None) -> ml_collections.ConfigDict:
    c = copy.deepcopy(config)
    c.train.stage = stage
    c.train.init_from = str(init_from) if init_from else ""
    return c


def train_variant(config: ml_collections.ConfigDict, vdir: Path) -> tuple[Any, int]:
    """Stage 1 (depth variants only) then stage 2; returns (final params, final step of stage 2)."""
    from sp_jax.configs.common import model_config_from  # noqa: PLC0415
    from sp_jax.train.trainer import train  # noqa: PLC0415

    init_from = None
    if model_config_from(config).depth.enabled:
        print(f"== {vdir.name}: stage 1 (depth tower only)", flush=True)
        _check_preempted(train(stage_config(config, 1, None), vdir / "stage1"))
        init_from = vdir / "stage1"
    print(f"== {vdir.name}: stage 2 (everything)", flush=True)
    result = _check_preempted(train(stage_config(config, 2, init_from), vdir / "stage2"))
    return result.state.params, int(result.state.step)


class Preempted(Exception):
    """SIGTERM during a stage: the trainer saved and returned; the demo stops too (the same command resumes)."""


def _check_preempted(result: Any) -> Any:
    if result.preempted:
        raise Preempted(f"stopped by SIGTERM at step {int(result.state.step)} (saved); re-run the command to resume")
    return result


def evaluate_variant(config: ml_collections.ConfigDict, params: Any, step: int, vdir: Path, bench: Path, args) -> None:
    """Export the model, then generate (greedy, batched) on the bench unless this step's predictions exist."""
    from sp_jax.configs.common import model_config_from  # noqa: PLC0415
    from sp_jax.eval import run as run_lib  # noqa: PLC0415
    from sp_jax.generate import SamplingConfig  # noqa: PLC0415
    from sp_jax.hf import checkpoint  # noqa: PLC0415

    marker = vdir / "eval" / "done.json"
    if marker.exists() and json.loads(marker.read_text()).get("step") == step:
        print(f"== {vdir.name}: reusing the evaluation of step {step}")
        return
    model_dir = checkpoint.save_sp_jax_folder(model_config_from(config), params, vdir / "model")
    generate_fn = run_lib.model_generate_fn(
        model_dir,
        SamplingConfig(),  # greedy
        max_new_tokens=config.data.max_answer_tokens,
        processor_config=processor_config(config),
    )
    print(f"== {vdir.name}: evaluating step {step} on {bench}", flush=True)
    run_lib.run(bench, generate_fn, vdir / "eval", batch_size=args.eval_batch_size)
    marker.write_text(json.dumps({"step": step}) + "\n")


def processor_config(config: ml_collections.ConfigDict) -> Any:
    """The bench images at the training size and length (the synthetic data is rendered at it: nothing is resized)."""
    from sp_jax.input_pipeline.processor import ProcessorConfig  # noqa: PLC0415

    size = config.data.image_size
    return ProcessorConfig(image_size=(size, size), max_length=config.data.seq_len)


def image_dependence_of(
    config: ml_collections.ConfigDict, params: Any, step: int, vdir: Path, queries: Sequence[Query]
) -> dict:
    """`sp_jax.eval.grounding.image_dependence` on the bench (cached per step in `vdir/eval/image_dependence.json`)."""
    from sp_jax.configs.common import model_config_from  # noqa: PLC0415
    from sp_jax.eval import grounding  # noqa: PLC0415

    path = vdir / "eval" / "image_dependence.json"
    if path.exists() and (done := json.loads(path.read_text())).get("step") == step:
        return done["result"]
    result = grounding.image_dependence(
        model_config_from(config),
        params,
        queries,
        processor_config(config),
        logits_chunk=config.train.logits_chunk,
    )
    path.write_text(json.dumps({"step": step, "result": result}) + "\n")
    return result


def baseline_text(q: Query) -> str:
    """The trivial answer: the image centre at the median of the query's valid input depth pixels."""
    from sp_jax.eval.run import model_input  # noqa: PLC0415

    depth = model_input(q).depth_mm
    valid = depth[depth > 0] if depth is not None else np.zeros(0)
    z = int(round(float(np.median(valid)))) if valid.size else 0
    return f"[(500, 500, {z})]"


def score_dir(queries: Sequence[Query], predictions_file: Path) -> metrics_lib.Scores:
    return metrics_lib.score(queries, bench_lib.load_predictions(predictions_file, queries))


# ----------------------------------------------------------------------------------------------------------------------
# Report.


def _get(metrics: dict[str, Any], section: str, key: str) -> float | None:
    value: Any = metrics.get(section, {})
    for part in key.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return None if value is None or not math.isfinite(value) else float(value)


@dataclass(frozen=True)
class Delta:
    model: float | None
    base: float | None
    higher_better: bool

    @property
    def abs(self) -> float | None:
        return None if self.model is None or self.base is None else self.model - self.base

    @property
    def rel(self) -> float | None:
        return None if self.abs is None or self.base == 0 else self.abs / abs(self.base)

    @property
    def better(self) -> bool:
        if self.abs is None:
            return False
        return self.abs > 0 if self.higher_better else self.abs < 0


def headline(model: dict[str, Any], base: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out = {}
    for section, key, label, higher in HEADLINE:
        d = Delta(_get(model, section, key), _get(base, section, key), higher)
        out[label] = {"model": d.model, "baseline": d.base, "abs": d.abs, "rel": d.rel, "better": d.better}
    return out


def _f(x: float | None, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def headline_table(heads: dict[str, dict[str, dict[str, Any]]]) -> str:
    """One row per headline metric: the baseline, then per variant its value, the change and whether it is better."""
    names = list(heads)
    header = ["metric", "baseline"] + [f"{n} {c}" for n in names for c in ("value", "vs baseline", "better")]
    rows = []
    for label in next(iter(heads.values())):
        row = [label, _f(next(iter(heads.values()))[label]["baseline"])]
        for n in names:
            h = heads[n][label]
            rel = "" if h["rel"] is None else f" ({100 * h['rel']:+.1f}%)"
            change = "-" if h["abs"] is None else f"{h['abs']:+.4f}{rel}"
            row += [_f(h["model"]), change, "yes" if h["better"] else "**no**"]
        rows.append(row)
    return report_lib._table(header, rows)


def side_by_side(metrics: dict[str, dict[str, Any]]) -> str:
    """Depth variant vs RGB-only on the headline metrics (the paper's central claim at CPU scale)."""
    (na, a), (nb, b) = metrics.items()
    rows = []
    for section, key, label, higher in HEADLINE:
        d = Delta(_get(a, section, key), _get(b, section, key), higher)
        rows.append([label, _f(d.model), _f(d.base), "-" if d.abs is None else f"{d.abs:+.4f}", na if d.better else nb])
    return report_lib._table(["metric", na, nb, f"{na} - {nb}", "better"], rows)


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def loss_curves(vdir: Path) -> dict[str, list[tuple[float, float]]]:
    """Per stage, (global step, loss) from the trainer's metrics.jsonl; stage 2 is drawn after stage 1's steps."""
    curves, offset = {}, 0
    for stage in ("stage1", "stage2"):
        rows = {r["step"]: r["loss"] for r in _read_jsonl(vdir / stage / "metrics.jsonl") if "loss" in r}
        if rows:  # a resumed stage appends; the last line per step wins
            curves[f"{vdir.name} {stage}"] = [(offset + s, rows[s]) for s in sorted(rows)]
            offset += max(rows)
    return curves


def plot_lines(series: dict[str, list[tuple[float, float]]], path: Path, title: str, size=(720, 400)) -> None:
    """A PIL line chart with a log-scale y axis (losses span decades), ticks and a legend."""
    w, h = size
    left, right, top, bottom = 60, w - 20, 30, h - 40
    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    xs = [x for pts in series.values() for x, _ in pts] or [0.0, 1.0]
    ys = [math.log10(max(y, 1e-6)) for pts in series.values() for _, y in pts] or [0.0, 1.0]
    x0, x1 = min(xs), max(max(xs), min(xs) + 1)
    y0, y1 = math.floor(min(ys) * 2) / 2, math.ceil(max(ys) * 2) / 2 + (0.5 if min(ys) == max(ys) else 0)

    def px(x: float, y: float) -> tuple[float, float]:
        ly = math.log10(max(y, 1e-6))
        return left + (right - left) * (x - x0) / (x1 - x0), bottom - (bottom - top) * (ly - y0) / (y1 - y0)

    for i in range(int(round((y1 - y0) / 0.5)) + 1):  # grid line every half decade
        ly = y0 + 0.5 * i
        yy = bottom - (bottom - top) * (ly - y0) / (y1 - y0)
        draw.line([(left, yy), (right, yy)], fill=(225, 225, 225))
        draw.text((4, yy - 6), f"{10**ly:.3g}", fill="black")
    for i in range(6):
        xx = left + (right - left) * i / 5
        draw.text((xx - 10, bottom + 6), f"{x0 + (x1 - x0) * i / 5:.3g}", fill="black")
    draw.rectangle([left, top, right, bottom], outline="black")
    for i, (name, pts) in enumerate(series.items()):
        color = _COLORS[i % len(_COLORS)]
        if len(pts) > 1:
            draw.line([px(x, y) for x, y in pts], fill=color, width=2)
        ly = top + 12 + 14 * i
        draw.line([(right - 200, ly), (right - 180, ly)], fill=color, width=2)  # PIL's default font has no dash
        draw.text((right - 175, ly - 6), name, fill=color)
    draw.text((left, 8), title, fill="black")
    draw.text(((left + right) // 2 - 20, h - 18), "step", fill="black")
    img.save(path)


def draw_examples(scores: dict[str, metrics_lib.Scores], fig_dir: Path, per_category: int) -> list[str]:
    """The same bench queries drawn for every scored entry (model variants and the baseline), as markdown lines."""
    first = next(iter(scores.values())).results
    chosen: dict[str, list[int]] = {}
    for i, r in enumerate(first):
        key = f"{r.query.kind}-{r.query.category}"
        if len(chosen.setdefault(key, [])) < per_category:
            chosen[key].append(i)
    lines = []
    for key, indices in chosen.items():
        lines.append(f"\n### {key}\n")
        for i in indices:
            q = first[i].query
            lines.append(f"`{q.id}`: {q.question}  \nexpected: `{q.answer}`\n")
            cells = []
            for name, s in scores.items():
                r = s.results[i]
                file = f"{name}-{q.id}.png".replace("/", "_")
                report_lib.draw_query(r, fig_dir / file)
                text = "(none)" if r.text is None else r.text.replace("\n", " ")[:120]
                lines.append(f"- {name} (score {r.score:.2f}): `{text}`")
                cells.append(f"![{name}](figures/{file})")
            lines.append("\n" + " ".join(cells) + "\n")
    return lines


def write_demo_report(
    workdir: Path,
    config: ml_collections.ConfigDict,
    scores: dict[str, metrics_lib.Scores],
    dependence: dict[str, dict[str, float]],
    timings: dict[str, float],
    args: argparse.Namespace,
) -> dict[str, Any]:
    fig_dir = workdir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    variants = [n for n in scores if n != "baseline"]
    metrics = {n: s.metrics for n, s in scores.items()}
    heads = {n: headline(metrics[n], metrics["baseline"]) for n in variants}
    curves = {k: v for n in variants for k, v in loss_curves(workdir / n).items()}
    plot_lines(curves, fig_dir / "loss.png", "training loss (log scale); stage 2 continues after stage 1")
    load = os.getloadavg()
    wins = {n: sum(h["better"] for h in hs.values()) for n, hs in heads.items()}
    verdict = "; ".join(f"{n}: {k} of {len(HEADLINE)} headline metrics beat the baseline" for n, k in wins.items())
    lines = [
        "# sp-jax demo report\n",
        f"Config `{args.config or default_config_path()}`; data: {args.scenes} synthetic scenes "
        f"({args.bench_scenes} held out as the bench), {config.data.image_size}px. Decoding: greedy, batch "
        f"{args.eval_batch_size}. Wall time of this invocation (reused phases take ~0 s) "
        f"{timings['total']:.0f} s on {os.cpu_count()} CPUs "
        f"(load average at the end {load[0]:.1f}); per phase: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items() if k != "total")
        + ".\n",
        "## Headline: trained model vs the trivial baseline\n",
        "Baseline: every answer is the image centre `(500, 500)` at the median valid depth of the query's input "
        "depth, scored by the same scorer. `vs baseline`: absolute change (relative change).\n",
        headline_table(heads),
        "\n" + verdict + ".\n",
    ]
    if len(variants) == 2:
        lines += [
            "## Depth vs RGB-only (same config, same data, same steps of stage 2)\n",
            side_by_side({n: metrics[n] for n in variants}),
            "",
        ]
    lines += [
        "## Does the model use the image?\n",
        "Teacher-forced cross-entropy of the bench's reference answers (the training loss), with each query's own "
        "image and depth vs those of a query on another scene. A model that reads the image does better with its own; "
        "one that learned only the answer format and the data set's priors does equally well with either (gap ≈ 0).\n",
        *[f"- {n}: {grounding_summary(r)}" for n, r in dependence.items()],
        "",
        "## Loss curves\n",
        "![loss](figures/loss.png)\n",
    ]
    for n, s in scores.items():
        link = f" (full per-variant report: [{n}/eval/report.md]({n}/eval/report.md))" if n != "baseline" else ""
        lines += [f"## Metrics: {n}{link}\n", report_lib.format_tables(s.metrics)]
    lines += ["## Predictions on bench images (green: correct, red: wrong; blue: target; yellow: anchors)"]
    lines += draw_examples(scores, fig_dir, args.examples)
    (workdir / "report.md").write_text("\n".join(lines) + "\n")
    out = {
        "metrics": metrics,
        "headline": heads,
        "image_dependence": dependence,
        "timings_s": timings,
        "cpus": os.cpu_count(),
        "load_avg": load,
    }
    (workdir / "metrics.json").write_text(json.dumps(out, indent=2) + "\n")
    return out


# ----------------------------------------------------------------------------------------------------------------------
# Entry point.


def variant_configs(config: ml_collections.ConfigDict, compare: bool) -> dict[str, ml_collections.ConfigDict]:
    """`{workdir sub-folder: config}`: the config as given, plus its RGB-only twin with --compare."""
    name = "rgb_only" if config.model.depth.input == "none" else "depth"
    if not compare:
        return {name: config}
    if name == "rgb_only":
        raise UserError("--compare pairs a depth config with its RGB-only twin; this config is already RGB-only")
    twin = copy.deepcopy(config)
    twin.model.depth.input = "none"
    return {"depth": config, "rgb_only": twin}


def main(argv: list[str]) -> int:
    parser = _parser()
    args, rest = parser.parse_known_args(argv)
    config = load_config(args.config or default_config_path(), rest)
    configs = variant_configs(config, args.compare)
    workdir = args.workdir.absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    dependence: dict[str, dict[str, float]] = {}
    start = t = time.perf_counter()
    data_dir = build_data(args, config.data.image_size, workdir / "data")
    bench = workdir / "data" / "bench.jsonl"
    queries = bench_lib.load_bench(bench)
    timings["data"], t = time.perf_counter() - t, time.perf_counter()
    for name, c in configs.items():
        c.data.path = str(data_dir)
        try:
            params, step = train_variant(c, workdir / name)
        except Preempted as e:
            print(f"sp-jax demo: {e}", file=sys.stderr)
            return 143  # 128 + SIGTERM, as if the signal had ended the process
        timings[f"{name} train"], t = time.perf_counter() - t, time.perf_counter()
        evaluate_variant(c, params, step, workdir / name, bench, args)
        dependence[name] = image_dependence_of(c, params, step, workdir / name, queries)
        timings[f"{name} eval"], t = time.perf_counter() - t, time.perf_counter()
    base_dir = workdir / "baseline"
    base_dir.mkdir(exist_ok=True)
    bench_lib.write_jsonl(base_dir / "predictions.jsonl", ({"id": q.id, "text": baseline_text(q)} for q in queries))
    scores = {n: score_dir(queries, workdir / n / "eval" / "predictions.jsonl") for n in configs}
    scores["baseline"] = score_dir(queries, base_dir / "predictions.jsonl")
    report_lib.write_report(scores["baseline"], base_dir)
    timings["total"] = time.perf_counter() - start
    out = write_demo_report(workdir, config, scores, dependence, timings, args)
    print(f"report: {workdir / 'report.md'}")
    for n, hs in out["headline"].items():
        for label, h in hs.items():
            print(f"{n:>9} {label:<28} {_f(h['model'])} vs baseline {_f(h['baseline'])}  better: {h['better']}")
    for n, r in dependence.items():
        print(f"{n:>9} image dependence: {grounding_summary(r)}")
    return 0
