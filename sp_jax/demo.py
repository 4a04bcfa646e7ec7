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
import functools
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

import jax
import ml_collections
import numpy as np

from sp_jax import sharding
from sp_jax.configs.common import model_config_from
from sp_jax.data_engine import cli as data_cli
from sp_jax.errors import UserError
from sp_jax.eval import bench as bench_lib
from sp_jax.eval import grounding
from sp_jax.eval import metrics as metrics_lib
from sp_jax.eval import report as report_lib
from sp_jax.eval import run as run_lib
from sp_jax.eval.bench import Query
from sp_jax.generate import SamplingConfig
from sp_jax.hf import checkpoint
from sp_jax.input_pipeline.processor import ProcessorConfig
from sp_jax.models import model as model_lib
from sp_jax.train.cli import load_config
from sp_jax.train.trainer import train

# (section, key path, label, higher is better): the numbers the trained model must beat the baseline on.
HEADLINE: tuple[tuple[str, str, str, bool], ...] = (
    ("touchable", "overall", "touchable Acc2D (overall)", True),
    ("touchable", "mae_z_mm.all", "touchable MAE_Z all (mm)", False),
    ("air", "DirPt", "air DirPt", True),
    ("air", "MetPt@5cm", "air MetPt@5cm", True),
    ("air", "FullPt", "air FullPt", True),
    ("air", "MeanErr_cm", "air MeanErr (cm)", False),
)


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
    p.add_argument("--curve-queries", type=int, default=32, help="bench queries of the held-out learning curves")
    p.add_argument("--examples", type=int, default=2, help="drawn bench queries per category in the report")
    return p


# ----------------------------------------------------------------------------------------------------------------------
# Steps.


def build_data(args: argparse.Namespace, image_size: int, out: Path) -> Path:
    """`sp-jax data synth` into `out` (skipped when `out` already holds the same build); returns the TFDS folder."""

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


def train_variant(config: ml_collections.ConfigDict, vdir: Path, queries: Sequence[Query]) -> tuple[Any, int]:
    """Stage 1 (depth variants only) then stage 2; returns (final params, final step of stage 2). Every
    `train.eval_every` steps the held-out curves (`curves_hook`) join the stage's metrics.jsonl."""

    hooks = (curves_hook(config, queries),) if config.train.eval_every else ()
    init_from = None
    if model_config_from(config).depth.enabled:
        print(f"== {vdir.name}: stage 1 (depth tower only)", flush=True)
        _check_preempted(train(stage_config(config, 1, None), vdir / "stage1", hooks=hooks))
        init_from = vdir / "stage1"
    print(f"== {vdir.name}: stage 2 (everything)", flush=True)
    result = _check_preempted(train(stage_config(config, 2, init_from), vdir / "stage2", hooks=hooks))
    return result.state.params, int(result.state.step)


def curve_queries(queries: Sequence[Query], n: int) -> list[Query]:
    """`n` bench queries evenly spread over the bench (so over scenes, kinds and categories)."""
    return [queries[i] for i in sorted(set(np.linspace(0, len(queries) - 1, n).round().astype(int).tolist()))]


def curves_hook(config: ml_collections.ConfigDict, queries: Sequence[Query]) -> Any:
    """A trainer hook: on `queries` (held out), the teacher-forced answer loss and token
    accuracy with their own images, the loss with another scene's (image dependence), and the rms of the image /
    depth features entering the LM vs the text embeddings (`sp_jax.eval.grounding`), as `heldout/...` and
    `features/...` metrics. The batches are built at the first call (a finished stage that is only reused never
    calls it), then each call is forward passes only."""

    model_config = model_config_from(config)

    @functools.cache
    def held_out() -> grounding.HeldOut:
        chunk = config.train.logits_chunk
        return grounding.HeldOut(model_config, queries, processor_config(config), logits_chunk=chunk)

    def hook(step: int, state: Any) -> dict[str, float]:
        out = {f"heldout/{k}": v for k, v in held_out()(state.params).items() if k != "tokens"}
        rms = grounding.feature_rms(model_config, state.params, held_out().pairs[0][0])
        return out | {f"features/{k}": v for k, v in rms.items()}

    return hook


def probe_of(config: ml_collections.ConfigDict, params: Any, step: int, vdir: Path, queries: Sequence[Query]) -> dict:
    """`sp_jax.eval.grounding.location_probe` on the bench images, at the random init and with the trained
    parameters (cached per step in `vdir/eval/probe.json`)."""

    path = vdir / "eval" / "probe.json"
    if path.exists() and (done := json.loads(path.read_text())).get("step") == step:
        return done["result"]
    model_config = model_config_from(config)
    # one query per bench image: the probe reads images only
    images = list({q.image: q for q in queries}.values())
    batches = [own for own, _ in grounding.paired_batches(model_config, images, processor_config(config))]
    # placed like the trained parameters, so that both share the probe's compiled tower programs
    placed = jax.tree.map(lambda a: a.sharding, params)
    init_fn = sharding.init_program(lambda r: model_lib.init_params(model_config, r), placed)
    init = init_fn(jax.random.key(config.train.seed))
    result = {
        "init": grounding.location_probe(model_config, init, batches),
        "trained": grounding.location_probe(model_config, params, batches),
    }
    path.write_text(json.dumps({"step": step, "result": result}) + "\n")
    return result


class Preempted(Exception):
    """SIGTERM during a stage: the trainer saved and returned; the demo stops too (the same command resumes)."""


def _check_preempted(result: Any) -> Any:
    if result.preempted:
        raise Preempted(f"stopped by SIGTERM at step {int(result.state.step)} (saved); re-run the command to resume")
    return result


def evaluate_variant(config: ml_collections.ConfigDict, params: Any, step: int, vdir: Path, bench: Path, args) -> None:
    """Export the model, then generate (greedy, batched) on the bench unless this step's predictions exist."""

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

    return ProcessorConfig.for_training(config.data)


def image_dependence_of(
    config: ml_collections.ConfigDict, params: Any, step: int, vdir: Path, queries: Sequence[Query]
) -> dict:
    """`sp_jax.eval.grounding.image_dependence` on the bench (cached per step in `vdir/eval/image_dependence.json`)."""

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

    depth = run_lib.model_input(q).depth_mm
    valid = depth[depth > 0] if depth is not None else np.zeros(0)
    z = int(round(float(np.median(valid)))) if valid.size else 0
    return f"[(500, 500, {z})]"


def resolution_bound(config: ml_collections.ConfigDict, queries: Sequence[Query]) -> dict[str, dict[str, float]]:
    """Touchable Acc2D of `grounding.cell_oracle_answers` with cells of the model's patch and merged token (the bench
    is rendered at the training size, so bench pixels are input pixels)."""

    vision = model_config_from(config).vision
    touchable = [q for q in queries if q.kind == "touchable"]
    out = {}
    for name, cell in (("patch", vision.patch_size), ("merged_token", vision.patch_size * vision.spatial_merge_size)):
        scores = metrics_lib.score(touchable, grounding.cell_oracle_answers(touchable, cell))
        out[name] = {"cell_px": cell, "acc2d": float(scores.metrics["touchable"]["overall"])}
    return out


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


def stage_rows(vdir: Path) -> list[tuple[str, int, list[dict[str, Any]]]]:
    """Per stage: (name, step offset, metrics.jsonl rows, last line per step winning): stage 2 is drawn after
    stage 1's steps."""
    out, offset = [], 0
    for stage in ("stage1", "stage2"):
        by_step: dict[int, dict[str, Any]] = {}
        for r in _read_jsonl(vdir / stage / "metrics.jsonl"):
            by_step.setdefault(r["step"], {}).update(r)  # a resumed stage appends; hooks log their own lines
        if by_step:
            out.append((stage, offset, [by_step[k] for k in sorted(by_step)]))
            offset += max(by_step)
    return out


def _series(rows: list[dict[str, Any]], key: str, offset: int) -> tuple[list[int], list[float]]:
    pts = [(offset + r["step"], r[key]) for r in rows if key in r]
    return [x for x, _ in pts], [y for _, y in pts]


def plot_curves(variants: Sequence[str], workdir: Path, fig_dir: Path) -> list[str]:
    """`loss.png` (training loss and held-out answer CE with own / other images), `accuracy.png` (token accuracy),
    `dependence.png` (the held-out image-dependence gap) and `norms.png` (per-group gradient norms); returns the
    file names written."""
    import matplotlib  # noqa: PLC0415  (heavy and only the report draws: loaded when a report is written)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    ce = [("loss", "train"), ("heldout/own_ce", "held-out, own image"), ("heldout/other_ce", "held-out, other image")]
    panels = {
        "loss.png": ("answer cross-entropy (nats/token)", ce, True),
        "accuracy.png": (
            "token accuracy",
            [("token_accuracy", "train"), ("heldout/token_accuracy", "held-out")],
            False,
        ),
        "dependence.png": ("image dependence: held-out CE(other) - CE(own)", [("heldout/gap", "gap")], False),
    }
    written = []
    runs = {n: stage_rows(workdir / n) for n in variants}
    for file, (title, keys, log) in panels.items():
        fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
        for n, stages in runs.items():
            for stage, offset, rows in stages:
                for key, label in keys:
                    xs, ys = _series(rows, key, offset)
                    if xs:
                        ax.plot(xs, ys, marker="." if len(xs) < 40 else None, label=f"{n} {stage} {label}")
        if not ax.lines:
            plt.close(fig)
            continue
        ax.set(title=title, xlabel="step (stage 2 continues after stage 1)")
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(fig_dir / file)
        plt.close(fig)
        written.append(file)
    fig, axes = plt.subplots(1, len(runs), figsize=(8 * len(runs), 4.5), dpi=100, squeeze=False)
    for ax, (n, stages) in zip(axes[0], runs.items(), strict=True):
        keys = sorted({k for _, _, rows in stages for r in rows for k in r if k.startswith("grad_norm/")})
        for key in keys:
            for stage, offset, rows in stages:
                xs, ys = _series(rows, key, offset)
                if any(ys):
                    ax.plot(xs, ys, label=f"{key.split('/')[1]} ({stage})")
        ax.set(title=f"{n}: gradient norm per parameter group", xlabel="step", yscale="log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(fig_dir / "norms.png")
    plt.close(fig)
    return [*written, "norms.png"]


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


def _localisation_text(r: dict[str, Any]) -> str:
    return (
        f"u corr {_f(r['u_corr'], 2)}, v corr {_f(r['v_corr'], 2)}, spread {_f(r['spread'], 2)}, "
        f"median {_f(r['median_px_to_mask'], 1)} px to the mask ({r['queries']} queries)"
    )


def _probe_text(r: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.2f}" for k, v in r.items())


def write_demo_report(
    workdir: Path,
    config: ml_collections.ConfigDict,
    scores: dict[str, metrics_lib.Scores],
    dependence: dict[str, dict[str, float]],
    probes: dict[str, dict[str, dict[str, float]]],
    bound: dict[str, dict[str, float]],
    timings: dict[str, float],
    args: argparse.Namespace,
) -> dict[str, Any]:

    fig_dir = workdir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    variants = [n for n in scores if n != "baseline"]
    metrics = {n: s.metrics for n, s in scores.items()}
    heads = {n: headline(metrics[n], metrics["baseline"]) for n in variants}
    places = {n: grounding.localisation(s.results) for n, s in scores.items()}
    plots = plot_curves(variants, workdir, fig_dir)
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
        *[f"- {n}: {grounding.summary(r)}" for n, r in dependence.items()],
        "",
        "Why (not): a ridge probe of each merged image token's column and row in the image (and, for depth, its "
        "depth value) from the tower's merged features, held-out R² (1 = linearly decodable), at the random init "
        "and after training:\n",
        *[f"- {n}: init {_probe_text(r['init'])}; trained {_probe_text(r['trained'])}" for n, r in probes.items()],
        "",
        "Resolution bound: an oracle that sees the image only as the model's merged tokens "
        f"({bound['merged_token']['cell_px']} px) and points at the centre of the one its target covers most scores "
        f"touchable Acc2D {bound['merged_token']['acc2d']:.3f} on this bench (as patches of "
        f"{bound['patch']['cell_px']} px: {bound['patch']['acc2d']:.3f}); above it, a model localises finer than its "
        "tokens.\n",
        "Where the touchable points land: per query the mean predicted (u, v) against the reference's, their "
        "correlation over the queries and spread (1: as wide as the targets, 0: one place for all), and each point's "
        "distance to its target mask in pixels (0 inside):\n",
        *[f"- {n}: {_localisation_text(r)}" for n, r in places.items()],
        "",
        "## Learning curves\n",
        f"Held-out: {args.curve_queries} bench queries spread over the bench, every {config.train.eval_every} steps.\n",
        *[f"![{f}](figures/{f})\n" for f in plots],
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
        "probe": probes,
        "resolution_bound": bound,
        "localisation": places,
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
    probes: dict[str, dict[str, dict[str, float]]] = {}
    start = t = time.perf_counter()
    data_dir = build_data(args, config.data.image_size, workdir / "data")
    bench = workdir / "data" / "bench.jsonl"
    queries = bench_lib.load_bench(bench)
    timings["data"], t = time.perf_counter() - t, time.perf_counter()
    for name, c in configs.items():
        c.data.path = str(data_dir)
        try:
            params, step = train_variant(c, workdir / name, curve_queries(queries, args.curve_queries))
        except Preempted as e:
            print(f"sp-jax demo: {e}", file=sys.stderr)
            return 143  # 128 + SIGTERM, as if the signal had ended the process
        timings[f"{name} train"], t = time.perf_counter() - t, time.perf_counter()
        evaluate_variant(c, params, step, workdir / name, bench, args)
        dependence[name] = image_dependence_of(c, params, step, workdir / name, queries)
        probes[name] = probe_of(c, params, step, workdir / name, queries)
        timings[f"{name} eval"], t = time.perf_counter() - t, time.perf_counter()
    base_dir = workdir / "baseline"
    base_dir.mkdir(exist_ok=True)
    bench_lib.write_jsonl(base_dir / "predictions.jsonl", ({"id": q.id, "text": baseline_text(q)} for q in queries))
    scores = {n: score_dir(queries, workdir / n / "eval" / "predictions.jsonl") for n in configs}
    scores["baseline"] = score_dir(queries, base_dir / "predictions.jsonl")
    report_lib.write_report(scores["baseline"], base_dir)
    timings["total"] = time.perf_counter() - start
    bound = resolution_bound(config, queries)
    out = write_demo_report(workdir, config, scores, dependence, probes, bound, timings, args)
    print(f"report: {workdir / 'report.md'}")
    for n, hs in out["headline"].items():
        for label, h in hs.items():
            print(f"{n:>9} {label:<28} {_f(h['model'])} vs baseline {_f(h['baseline'])}  better: {h['better']}")

    for n, r in dependence.items():
        print(f"{n:>9} image dependence: {grounding.summary(r)}")
    return 0
