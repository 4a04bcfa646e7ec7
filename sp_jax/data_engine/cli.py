"""`sp-jax data synth|build`: build SpatialPoint data sets (TFDS ArrayRecord + a bench file).

    sp-jax data synth --out DIR --scenes N [--size H,W] [--seed S] [--bench-scenes M] [--beam]
    sp-jax data build --source detections --input DET.json --out DIR [--seed S] [--beam]
    sp-jax data build --source roboafford-json --input DATA.json (--depth DIR | --depth-model DIR)
                      --intrinsics FILE [--depth-scale-mm X] [--coords abs|norm] --out DIR [--beam]

Output: `DIR/tfds/spatialpoint/1.0.0/` (read with `input_pipeline.tfds_builder.RecordSource`), `DIR/bench.jsonl` with
`DIR/{images,depth,masks}/` (synth: the bench scenes; detections: every air query), and `DIR/build_report.json`.
`sp-jax train --config.data.path=DIR` reads it. The folder is built under a temporary name and renamed into place when
complete; `--out` must be new, empty, or (with `--overwrite`, which rebuilds it entirely) an earlier data output, so
two builds never mix and nothing else is ever deleted. File names under DIR come from the frame / query ids made safe
(`samples.file_stem`); images and depth maps named in an input JSON are read from where it says (relative paths
resolve against the JSON file's folder).
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

from sp_jax import files
from sp_jax import tokenizer as tokenizer_lib
from sp_jax.data_engine import detections, lifting, samples
from sp_jax.data_engine import report as rep
from sp_jax.data_engine.frames import QA, Frame
from sp_jax.depth_estimation import DepthEstimator
from sp_jax.errors import UserError
from sp_jax.input_pipeline import tfds_builder

MIN_SIZE = 16  # smaller scenes leave too few pixels per object to lift any of them


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--size must be H,W (two integers), got {text!r}") from e
    if h < MIN_SIZE or w < MIN_SIZE:
        raise argparse.ArgumentTypeError(f"--size {text}: both sides must be at least {MIN_SIZE} pixels")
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
        p.add_argument("--overwrite", action="store_true", help="rebuild --out when it holds an earlier data output")
    return parser


def _runner(use_beam: bool):
    if not use_beam:
        return None
    import apache_beam as beam  # noqa: PLC0415  (optional extra: `pip install sp-jax[beam]`)

    return beam.runners.DirectRunner()


def is_data_output(path: Path) -> bool:
    """`path` holds what an earlier `sp-jax data synth|build` wrote."""
    return (path / "build_report.json").is_file() and (path / "tfds").is_dir()


def _bench_scenes(args: argparse.Namespace) -> int:
    if args.scenes < 1:
        raise UserError(f"--scenes must be >= 1, got {args.scenes}")
    if args.bench_scenes is None:
        return max(args.scenes // 10, 1) if args.scenes > 1 else 0
    if not 0 <= args.bench_scenes < args.scenes:
        raise UserError(
            f"--bench-scenes {args.bench_scenes}: must be in [0, --scenes {args.scenes}) so that at least one scene "
            "is left for training"
        )
    return args.bench_scenes


def synth(args: argparse.Namespace, out: Path) -> rep.BuildReport:
    n_bench = _bench_scenes(args)
    seeds = [args.seed * 1_000_000 + i for i in range(args.scenes)]
    train_seeds, bench_seeds = seeds[: len(seeds) - n_bench], seeds[len(seeds) - n_bench :]
    report = rep.BuildReport()
    writer = samples.BenchWriter(out)
    bench = []
    for s in bench_seeds:
        frame, qas = samples.scene_qas(s, args.size, report)
        writer.add(frame, qas)
        bench += [samples.to_sample(frame, qa) for qa in qas]
    sources = {"train": tfds_builder.SplitSource(train_seeds, functools.partial(samples.scene_samples, size=args.size))}
    if bench:
        sources["bench"] = tfds_builder.samples_source(bench)
        writer.close()
    path = tfds_builder.write_dataset(out / "tfds", sources, beam_runner=_runner(args.beam))
    report.keep("scenes", args.scenes)
    report.keep("bench queries", len(writer.records))
    report.keep("train queries", len(tfds_builder.RecordSource(path, "train")))
    return report


def _without_special_tokens(
    frame: Frame, qas: list[QA], special: frozenset[str], where: str, report: rep.BuildReport
) -> list[QA]:
    """Drop (and count) queries whose text holds a tokenizer control token (from a caption or instruction): the
    training prompt would break on it."""
    kept = []
    for qa in qas:
        found = tokenizer_lib.find_special_tokens(qa.question + qa.answer, special)
        if found:
            report.skip(
                rep.SPECIAL_TOKENS,
                f"{where}: frame {frame.id!r}: query {qa.id!r}: text contains {found}: {qa.question!r}",
            )
        else:
            kept.append(qa)
    return kept


def build(args: argparse.Namespace, out: Path) -> rep.BuildReport:
    report = rep.BuildReport()
    special = tokenizer_lib.special_tokens(tokenizer_lib.load_tokenizer())
    pairs = []
    writer = None
    if args.source == "detections":
        writer = samples.BenchWriter(out)
        for frame, dets in detections.read_frames(args.input, report):
            qas = detections.frame_qas(frame, dets, args.seed, report)
            qas = _without_special_tokens(frame, qas, special, str(args.input), report)
            if qas:
                writer.add(frame, qas)
            pairs += [(frame, qa) for qa in qas]
        report.kept["queries"] = len(pairs)
    else:
        if (args.depth is None) == (args.depth_model is None) or args.intrinsics is None:
            raise UserError(
                "--source roboafford-json needs --intrinsics FILE and one of --depth DIR (depth PNGs named like the "
                "images) or --depth-model DIR (a metric depth-estimation model, for RGB-only sources)"
            )
        estimate = DepthEstimator(args.depth_model) if args.depth_model is not None else None
        for frame, qa in lifting.read_records(
            args.input, args.depth, args.intrinsics, report, args.depth_scale_mm, args.coords, estimate
        ):
            pairs += [(frame, q) for q in _without_special_tokens(frame, [qa], special, str(args.input), report)]
        report.kept["queries"] = len(pairs)
    report.require("queries")
    if writer is not None:
        writer.close()
    sources = {"train": tfds_builder.samples_source([samples.to_sample(f, qa) for f, qa in pairs])}
    tfds_builder.write_dataset(out / "tfds", sources, beam_runner=_runner(args.beam))
    return report


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    inputs = (
        [] if args.command == "synth" else [p for p in (args.input, args.depth, args.depth_model, args.intrinsics) if p]
    )
    files.check_output_folder(args.out, "--out", "sp-jax data output", is_data_output, args.overwrite, inputs)
    if args.command == "synth":
        _bench_scenes(args)  # before the output folder is touched
    start = time.perf_counter()
    with files.atomic_folder(args.out) as tmp:
        report = synth(args, tmp) if args.command == "synth" else build(args, tmp)
        report.write(tmp / "build_report.json")
    print(report.summary())
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0
