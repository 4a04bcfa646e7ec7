"""`sp-jax data synth|build`: build SpatialPoint data sets (TFDS ArrayRecord + a bench file).

    sp-jax data synth --out DIR --scenes N [--size H,W] [--seed S] [--bench-scenes M] [--beam]
    sp-jax data build --source detections --input DET.json --out DIR [--seed S] [--beam]
    sp-jax data build --source roboafford-json --input DATA.json (--depth DIR | --depth-model DIR)
                      --intrinsics FILE [--depth-scale-mm X] [--coords abs|norm] --out DIR [--beam]

Output: `DIR/tfds/spatialpoint/1.0.0/` (read with `input_pipeline.tfds_builder.RecordSource`), `DIR/bench.jsonl` with
`DIR/{images,depth,masks}/` (synth: the bench scenes; detections: every air query), and `DIR/build_report.json`.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

from sp_jax.data_engine import detections, lifting, samples
from sp_jax.data_engine import report as rep
from sp_jax.data_engine.frames import InputError
from sp_jax.depth_estimation import DepthEstimationError, DepthEstimator
from sp_jax.input_pipeline import tfds_builder


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--size must be H,W (two integers), got {text!r}") from e
    return h, w


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sp-jax data", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    synth = sub.add_parser("synth", help="procedural tabletop RGB-D scenes with touchable and air QA")
    synth.add_argument("--out", required=True, type=Path)
    synth.add_argument("--scenes", required=True, type=int)
    synth.add_argument("--size", type=_size, default=(256, 256), help="H,W (default 256,256)")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--bench-scenes", type=int, default=None, help="scenes held out as the bench (default N/10)")
    build = sub.add_parser("build", help="QA from external data: detections JSON or RoboAfford-style JSON")
    build.add_argument("--source", required=True, choices=("detections", "roboafford-json"))
    build.add_argument("--input", required=True, type=Path)
    build.add_argument("--out", required=True, type=Path)
    build.add_argument("--seed", type=int, default=0)
    build.add_argument("--depth", type=Path, help="roboafford-json: folder of depth PNGs named like the images")
    build.add_argument(
        "--depth-model", type=Path, help="roboafford-json without depth maps: a metric depth-estimation model folder"
    )
    build.add_argument("--depth-scale-mm", type=float, default=1.0, help="millimetres per depth PNG unit")
    build.add_argument("--intrinsics", type=Path, help="roboafford-json: JSON with fx, fy, cx, cy")
    build.add_argument("--coords", choices=("abs", "norm"), default="abs", help="pixel or 0..1 point coordinates")
    for p in (synth, build):
        p.add_argument("--beam", action="store_true", help="generate with Apache Beam (DirectRunner)")
    return parser


def _runner(use_beam: bool):
    if not use_beam:
        return None
    import apache_beam as beam  # noqa: PLC0415  (optional extra: `pip install sp-jax[beam]`)

    return beam.runners.DirectRunner()


def synth(args: argparse.Namespace) -> rep.BuildReport:
    if args.scenes < 1:
        raise InputError(rep.BAD_FIELD, f"--scenes must be >= 1, got {args.scenes}")
    n_bench = args.bench_scenes if args.bench_scenes is not None else (args.scenes // 10 if args.scenes > 1 else 0)
    n_bench = max(n_bench, 1 if args.scenes > 1 else 0)
    seeds = [args.seed * 1_000_000 + i for i in range(args.scenes)]
    train_seeds, bench_seeds = seeds[: len(seeds) - n_bench], seeds[len(seeds) - n_bench :]
    report = rep.BuildReport()
    writer = samples.BenchWriter(args.out)
    bench = []
    for s in bench_seeds:
        frame, qas = samples.scene_qas(s, args.size, report)
        writer.add(frame, qas)
        bench += [samples.to_sample(frame, qa) for qa in qas]
    sources = {"train": tfds_builder.SplitSource(train_seeds, functools.partial(samples.scene_samples, size=args.size))}
    if bench:
        sources["bench"] = tfds_builder.samples_source(bench)
        writer.close()
    path = tfds_builder.write_dataset(args.out / "tfds", sources, beam_runner=_runner(args.beam))
    report.keep("scenes", args.scenes)
    report.keep("bench queries", len(writer.records))
    report.keep("train queries", len(tfds_builder.RecordSource(path, "train")))
    return report


def build(args: argparse.Namespace) -> rep.BuildReport:
    report = rep.BuildReport()
    pairs = []
    writer = None
    if args.source == "detections":
        writer = samples.BenchWriter(args.out)
        for frame, dets in detections.read_frames(args.input, report):
            qas = detections.frame_qas(frame, dets, args.seed, report)
            if qas:
                writer.add(frame, qas)
            pairs += [(frame, qa) for qa in qas]
    else:
        if (args.depth is None) == (args.depth_model is None) or args.intrinsics is None:
            raise InputError(
                rep.BAD_FIELD,
                "--source roboafford-json needs --intrinsics FILE and one of --depth DIR (depth PNGs named like the "
                "images) or --depth-model DIR (a metric depth-estimation model, for RGB-only sources)",
            )
        estimate = DepthEstimator(args.depth_model) if args.depth_model is not None else None
        pairs = list(
            lifting.read_records(
                args.input, args.depth, args.intrinsics, report, args.depth_scale_mm, args.coords, estimate
            )
        )
    report.require("queries")
    if writer is not None:
        writer.close()
    sources = {"train": tfds_builder.samples_source([samples.to_sample(f, qa) for f, qa in pairs])}
    tfds_builder.write_dataset(args.out / "tfds", sources, beam_runner=_runner(args.beam))
    return report


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    try:
        report = synth(args) if args.command == "synth" else build(args)
    except (InputError, rep.NothingValidError, tfds_builder.RecordError, DepthEstimationError) as e:
        print(f"sp-jax data {args.command}: error: {e}", file=sys.stderr)
        return 1
    report.write(args.out / "build_report.json")
    print(report.summary())
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0
