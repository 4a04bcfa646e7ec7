"""Input-pipeline throughput against the train step's consumption (docs/performance.md). Prints one JSON object.

Builds a synthetic TFDS data set with the data engine, then times the grain pipeline at the demo config's sizes
(image_size, seq_len, batch size, depth encoding) with 0, 1 and 2 worker processes: steady-state samples/s after the
first batch (worker start-up is reported separately). Its peer is the demo train step on the same batch size, timed
through the real trainer on a batch held in memory, so the ratio `pipeline / train step` says whether the host keeps
the step fed (> 1) or the step waits for data (< 1).

    python bench/input_pipeline.py [--config demo] [--scenes 12] [--batches 12] [--workers 0,1,2] [--train-steps 6]
    python bench/input_pipeline.py --tiny --allow-busy   # the mini config, 2 scenes, no workers (smoke test)

Refuses to run when the 1-minute load at start is above 1 (`--allow-busy` runs anyway and flags the JSON busy). No
roofline: the pipeline is host-side decoding and resizing, not a FLOP- or bandwidth-bound kernel; its figure of merit
is the ratio to the train step it feeds.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

from sp_jax import cli  # noqa: E402


def pipeline_rate(config, model_cfg, workers: int, batches: int) -> dict[str, float]:
    from sp_jax.input_pipeline import pipeline  # noqa: PLC0415

    config.data.num_workers = workers
    it, _ = pipeline.make_iterator(config.data, model_cfg, batch_size=config.train.batch_size)
    start = time.perf_counter()
    next(it)
    first = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(batches):
        next(it)
    rate = batches * config.train.batch_size / (time.perf_counter() - start)
    if hasattr(it, "close"):
        it.close()
    return {"samples_per_s": round(rate, 2), "first_batch_s": round(first, 2)}


def train_step_rate(config, model_cfg, stage: int, steps: int, workdir: Path, init_from: Path | None) -> float:
    """samples/s of the demo train step, from the trainer's own step times (median, compile step excluded).

    Stage 2 of a SpatialPoint model starts from a stage-1 workdir (`init_from`), as the trainer requires."""
    import grain  # noqa: PLC0415

    from sp_jax.input_pipeline import pipeline  # noqa: PLC0415
    from sp_jax.train import trainer  # noqa: PLC0415

    config.data.num_workers = 0
    it, n = pipeline.make_iterator(config.data, model_cfg, batch_size=config.train.batch_size)
    batch = next(it)
    cached = iter(grain.MapDataset.source([batch]).repeat(None).to_iter_dataset())  # no input cost in the loop
    config.train.update(stage=stage, log_every=1, ckpt_every=10**9, async_checkpoint=False)
    config.train.init_from = str(init_from) if init_from is not None else ""
    config[f"stage{stage}"].num_steps = steps + 1
    result = trainer.train(config, workdir, data=trainer.Data(iterator=cached, num_records=n))
    times = [h["step_time"] for h in result.history if h["step"] > 1]  # step 1 includes compilation
    return config.train.batch_size / statistics.median(times)


# --tiny: the mini config's sizes, two scenes, two batches in the main process, one timed step per stage.
TINY = {"config": "mini", "scenes": 2, "batches": 2, "workers": "0", "train_steps": 1}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tiny", action="store_true", help="microscopic data set and peer (smoke test)")
    parser.add_argument("--config", default="demo", help="configs/<name>.py whose data/train sizes to use")
    parser.add_argument("--scenes", type=int, default=12, help="synthetic scenes in the benchmark data set")
    parser.add_argument("--size", default="256,256", help="H,W of the synthetic frames (resized to image_size)")
    parser.add_argument("--batches", type=int, default=12, help="timed batches per worker count")
    parser.add_argument("--workers", default="0,1,2")
    parser.add_argument("--train-steps", type=int, default=6, help="timed train steps per stage (0: skip the peer)")
    common.add_common_args(parser)
    args = common.parse_args(parser, argv, TINY)
    bench = common.BenchRun("input_pipeline", args.allow_busy)
    # TFDS and the trainer print progress to stdout; keep stdout for the one JSON object.
    with contextlib.redirect_stdout(sys.stderr):
        out = run(args)
    bench.finish(out)


def run(args: argparse.Namespace) -> dict:
    import importlib  # noqa: PLC0415

    from sp_jax.configs.common import model_config_from  # noqa: PLC0415
    from sp_jax.data_engine import samples  # noqa: PLC0415
    from sp_jax.input_pipeline import tfds_builder  # noqa: PLC0415

    config = importlib.import_module(f"sp_jax.configs.{args.config}").get_config()
    model_cfg = model_config_from(config)
    size = tuple(int(s) for s in args.size.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        records = [s for seed in range(args.scenes) for s in samples.scene_samples(seed, size)]
        config.data.path = str(tfds_builder.write_dataset(Path(tmp), {"train": tfds_builder.samples_source(records)}))
        out = {
            "config": args.config,
            "records": len(records),
            "frame_size": list(size),
            "image_size": config.data.image_size,
            "seq_len": config.data.seq_len,
            "batch_size": config.train.batch_size,
            "depth_input": model_cfg.depth.input,
            "pipeline": {},
        }
        for w in (int(x) for x in args.workers.split(",")):
            out["pipeline"][f"workers_{w}"] = pipeline_rate(config, model_cfg, w, args.batches)
        if args.train_steps > 0:
            best = max(v["samples_per_s"] for v in out["pipeline"].values())
            # Stage 1 (depth tower only) exists for SpatialPoint models; stage 2 then starts from its parameters.
            stages = (1, 2) if model_cfg.depth.enabled else (2,)
            for stage in stages:
                init_from = Path(tmp) / "train1" if stage == 2 and model_cfg.depth.enabled else None
                try:
                    rate = train_step_rate(
                        config, model_cfg, stage, args.train_steps, Path(tmp) / f"train{stage}", init_from
                    )
                except NotImplementedError as e:  # a model feature this config needs has not landed yet
                    out["train_step_unavailable"] = str(e)
                    break
                out[f"train_step_stage{stage}_samples_per_s"] = round(rate, 2)
                out[f"ratio_best_pipeline_to_stage{stage}"] = round(best / rate, 2)
    return out


if __name__ == "__main__":
    cli.rerun_with_huge_pages()  # as `sp-jax` runs: both frameworks share this process and its allocator
    main()
