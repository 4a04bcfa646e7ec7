"""`sp-jax eval score | run`: score predictions against a bench, or run a model on a bench and report."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sp_jax.errors import UserError
from sp_jax.eval import bench as bench_lib
from sp_jax.eval import metrics, report


def _add_rules(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("air-point rules (supplement §A)")
    g.add_argument("--cone-deg", type=float, default=30.0, help="direction cone half-angle (default 30)")
    g.add_argument("--corridor-cm", type=float, default=10.0, help="between corridor radius (default 10)")
    g.add_argument("--free-margin-cm", type=float, default=2.0, help="inflation of non-referenced boxes (default 2)")
    g.add_argument("--no-free-space", action="store_true", help="skip the free-space (occupancy) test")
    g.add_argument("--distance-tol-cm", type=float, default=5.0, help="MetPt / FullPt distance tolerance (default 5)")


def _rules(args: argparse.Namespace) -> metrics.AirRules:
    return metrics.AirRules(
        cone_deg=args.cone_deg,
        corridor_m=args.corridor_cm / 100,
        free_space=not args.no_free_space,
        free_margin_m=args.free_margin_cm / 100,
        distance_tol_m=args.distance_tol_cm / 100,
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sp-jax eval", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("score", help="score a predictions JSONL against a bench JSONL")
    s.add_argument("--bench", required=True, type=Path)
    s.add_argument("--pred", required=True, type=Path, help='JSONL of {"id", "text"}')
    s.add_argument("--out", type=Path, help="metrics JSON to write")
    _add_rules(s)
    r = sub.add_parser("run", help="generate with a model on a bench, score, and write a report")
    r.add_argument("--model", required=True, type=Path, help="model folder (hf.from_pretrained)")
    r.add_argument("--bench", required=True, type=Path)
    r.add_argument("--out", type=Path, default=Path("eval_out"), help="output folder (default eval_out)")
    r.add_argument("--greedy", action="store_true", help="greedy decoding instead of the paper's p=0.9, k=50, T=0.1")
    r.add_argument("--batch-size", type=int, default=8)
    r.add_argument("--max-new-tokens", type=int, default=128)
    r.add_argument("--seed", type=int, default=0)
    _add_rules(r)
    return parser


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    if args.command == "score":
        if args.out is not None and args.out.is_dir():
            raise UserError(f"--out {args.out}: is a folder; expected the metrics JSON file to write")
        queries = bench_lib.load_bench(args.bench)
        scores = metrics.score(queries, bench_lib.load_predictions(args.pred, queries), _rules(args))
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(scores.metrics, indent=2) + "\n")
    else:
        if args.out.exists() and not args.out.is_dir():
            raise UserError(f"--out {args.out}: exists and is not a folder")
        bench_lib.load_bench(args.bench)  # a bad bench fails before the (slow) model load
        from sp_jax.eval import run  # imports tqdm and, for the model, jax
        from sp_jax.generate import PAPER_SAMPLING, SamplingConfig

        sampling = SamplingConfig(do_sample=False) if args.greedy else PAPER_SAMPLING
        generate_fn = run.model_generate_fn(args.model, sampling, args.max_new_tokens, args.seed)
        scores = run.run(args.bench, generate_fn, args.out, args.batch_size, _rules(args))
        print(f"wrote {args.out / 'predictions.jsonl'}, {args.out / 'metrics.json'}, {args.out / 'report.md'}")
    print(report.format_tables(scores.metrics))
    return 0
