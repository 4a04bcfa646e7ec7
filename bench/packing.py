"""Packed native-resolution batches vs today's fixed-size padding, in the same run. Prints one JSON object.

Data: synthetic scenes (the data engine) rendered at 640x480, 480x640 and 1280x720 and at every distinct frame size
of the real RGB-D frames in ../shared/data/rgbd (read at run time), all scaled by `--scale` for CPU (the pixel bounds
of smart-resize scale with its square), `--scenes` scenes per size, every QA sample of each.

Modes (same samples, same model, same shuffle):
  padded  today's batches: every image squashed to a fixed `--image-size` square (the 4B config's former 448 px,
          scaled), one sample per row padded to `--padded-seq-len` (default: the longest sample, rounded up to 64,
          the smallest length no sample fails), all patches of a batch padded to batch x patches per image.
  packed  native resolution (Qwen's smart-resize), rows of `--seq-len` tokens and a per-row patch budget
          `patches_per_row` = seq_len x (patches / tokens of the whole data set), first-fit packed.

Keys: `token_utilisation` = real tokens / token slots, `patch_utilisation` = real patches / patch slots (RGB and depth
together), both over the first `--batches` batches; `real_tokens_per_s` = real (non-padding) tokens of those batches
over the median time of one pass of the jitted train step's gradient computation (`sp_jax.train.step.
accumulated_grads`: forward, backward and the chunked loss; the optimiser update is the same in both modes) over
them; `samples_per_s` likewise; `ratio_real_tokens_per_s` = packed / padded, paired over interleaved runs. The model
is the mini config (`configs/mini.py`, SpatialPoint with a dual depth tower). The load gate is the other benches'
(`common.BenchRun`): it refuses to time when the 1-minute load at start is above 1 unless `--allow-busy` (the JSON
is then flagged `busy`), and records the load before and after.

    python bench/packing.py                      # a few minutes on 2 CPU cores
    python bench/packing.py --scale 0.5 --scenes 2
    python bench/packing.py --allow-busy         # on a busy machine: flagged, not a measurement
    python bench/packing.py --tiny --allow-busy  # microscopic smoke run (its step at XLA level 0; not a measurement)
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402
import numpy as np  # noqa: E402

from sp_jax import cli  # noqa: E402

SYNTHETIC_SIZES = ((480, 640), (640, 480), (720, 1280))  # (H, W): 640x480, 480x640, 1280x720 frames
RGBD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "rgbd")


def real_frame_sizes(root: str) -> list[tuple[int, int]]:
    """Distinct (H, W) of the colour frames under `root` (empty when the folder is absent)."""
    from PIL import Image  # noqa: PLC0415

    sizes = set()
    for path in glob.glob(os.path.join(root, "**", "*"), recursive=True):
        name = os.path.basename(path).lower()
        if "color" in name and name.endswith((".png", ".jpg")):
            with Image.open(path) as im:
                sizes.add((im.height, im.width))
    return sorted(sizes)


def records_for(sizes: list[tuple[int, int]], scenes: int) -> list[dict]:
    from sp_jax.data_engine import samples  # noqa: PLC0415

    out = []
    for k, size in enumerate(sizes):
        for seed in range(scenes):
            out += samples.scene_samples(1000 * k + seed, size)
    return [dict(r, index=i, intrinsics=np.float32(r["intrinsics"])) for i, r in enumerate(out)]


def first_batches(ds, n: int) -> list[dict]:
    it = iter(ds)
    return [next(it) for _ in range(n)]


def run(args: argparse.Namespace) -> dict:
    import jax  # noqa: PLC0415
    from flax import linen as nn  # noqa: PLC0415

    from sp_jax.configs import common as config_common  # noqa: PLC0415
    from sp_jax.configs import mini  # noqa: PLC0415
    from sp_jax.input_pipeline import pipeline  # noqa: PLC0415
    from sp_jax.input_pipeline import processor as proc  # noqa: PLC0415
    from sp_jax.models import adapter  # noqa: PLC0415
    from sp_jax.models import batch as batch_lib  # noqa: PLC0415
    from sp_jax.train import metrics  # noqa: PLC0415
    from sp_jax.train import step as st  # noqa: PLC0415

    real = real_frame_sizes(args.rgbd)
    scaled = lambda hw: (max(32, round(hw[0] * args.scale)), max(32, round(hw[1] * args.scale)))
    sizes = sorted({scaled(s) for s in (*SYNTHETIC_SIZES, *real)})
    records = records_for(sizes, args.scenes)
    common.log(f"{len(records)} records at sizes {sizes}")
    cfg = config_common.model_config_from(mini.get_config())
    if args.attention_block:
        cfg = cfg.replace(runtime={"attention_block": args.attention_block})
    factor = cfg.vision.patch_size * cfg.vision.spatial_merge_size
    side = max(factor, round(args.image_size * args.scale / factor) * factor)
    area = args.scale**2
    native = proc.ProcessorConfig(
        min_pixels=int(65536 * area), max_pixels=int(16777216 * area), max_length=args.seq_len
    )
    fixed = proc.ProcessorConfig(image_size=(side, side), max_length=args.seq_len)
    tok = proc.tokenizer_lib.load_tokenizer()
    native_p, fixed_p = proc.Processor(cfg, native, tok), proc.Processor(cfg, fixed, tok)

    # Budgets from the data: the padded length no sample fails, and the packed rows' patches per token.
    fixed_lengths = [len(pipeline.ProcessRecord(fixed_p).map(r)["input_ids"]) for r in records]
    padded_len = args.padded_seq_len or 64 * math.ceil(max(fixed_lengths) / 64)
    ex = [pipeline.ProcessRecord(native_p).map(r) for r in records]
    tokens, patches = sum(len(e["input_ids"]) for e in ex), sum(len(e["rgb"]["pixel_values"]) for e in ex)
    m2 = cfg.vision.merge_unit
    patches_per_row = max(
        max(len(e["rgb"]["pixel_values"]) for e in ex), m2 * round(args.seq_len * patches / tokens / m2)
    )

    padded_p = proc.Processor(cfg, proc.ProcessorConfig(image_size=(side, side), max_length=padded_len), tok)
    padded = first_batches(
        pipeline.make_dataset(records, padded_p, batch_size=args.batch, seq_len=padded_len, seed=0), args.batches
    )
    packed = first_batches(
        pipeline.make_packed_dataset(
            records, native_p, batch_size=args.rows, seq_len=args.seq_len, patches_per_row=patches_per_row, seed=0
        ),
        args.batches,
    )

    fns = adapter.build_model(cfg)
    params = jax.jit(lambda: nn.unbox(fns.init(jax.random.key(0))))()
    grads = jax.jit(
        st.accumulated_grads(fns, jax.tree.map(lambda _: True, params), chunk=args.logits_chunk),
        compiler_options=common.TINY_COMPILER_OPTIONS if args.tiny else None,
    )
    stacked = {
        name: [jax.device_put(batch_lib.stack([b])) for b in batches]
        for name, batches in (("padded", padded), ("packed", packed))
    }

    def pass_over(name):
        def f():
            out = None
            for b in stacked[name]:
                out = grads(params, b)
            jax.block_until_ready(out)

        return f

    times = common.timeit_interleaved({n: pass_over(n) for n in stacked}, warmup=1, repeats=args.repeats)
    out = {
        "tiny": args.tiny,
        "records": len(records),
        "frame_sizes_hw": [list(s) for s in sizes],
        "real_frame_sizes_hw": [list(s) for s in real],
        "scale": args.scale,
        "model": "configs/mini.py (SpatialPoint, dual depth tower), float32",
        "attention_block": cfg.runtime.attention_block,
        "modes": {},
    }
    modes = {"padded": padded, "packed": packed}
    real_tokens = {n: sum(int((np.asarray(b.attention_mask) != 0).sum()) for b in bs) for n, bs in modes.items()}
    for name, batches in modes.items():
        u = [metrics.utilisation(b) for b in batches]
        samples = sum(len(metrics.segment_lengths(b)) for b in batches)
        t = times[name]["median_s"]
        out["modes"][name] = {
            "token_utilisation": sum(x["token_utilisation"] for x in u) / len(u),
            "patch_utilisation": sum(x["patch_utilisation"] for x in u) / len(u),
            "real_tokens_per_s": real_tokens[name] / t,
            "samples_per_s": samples / t,
            "samples_per_batch": samples / len(batches),
            "batch_shape": list(np.shape(batches[0].input_ids)),
            "patch_slots_per_batch": int(np.size(batches[0].rgb["segment_ids"])),
            "step_pass_s": times[name],
        }
    out["modes"]["padded"].update(image_size=side, seq_len=padded_len)
    out["modes"]["packed"].update(seq_len=args.seq_len, patches_per_row=patches_per_row)
    out["ratio_real_tokens_per_s"] = (
        common.paired_ratio(times["padded"], times["packed"]) * real_tokens["packed"] / real_tokens["padded"]
    )
    out["targets"] = {"utilisation": 0.9, "ratio_real_tokens_per_s": 1.5}
    return out


# --tiny: frames of 32-72 px, one scene per size, one short batch per mode, one timed pass.
TINY = {"scale": 0.1, "scenes": 1, "seq_len": 256, "batch": 4, "batches": 1, "repeats": 1}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tiny", action="store_true", help="microscopic data and batches (smoke test)")
    parser.add_argument("--scale", type=float, default=0.25, help="frame sizes (and pixel bounds) scaled for CPU")
    parser.add_argument("--scenes", type=int, default=2, help="synthetic scenes per frame size")
    parser.add_argument("--rgbd", default=RGBD, help="real RGB-D frames whose sizes join the mix")
    parser.add_argument("--image-size", type=int, default=448, help="padded mode: the fixed square side, unscaled")
    parser.add_argument("--padded-seq-len", type=int, default=0, help="padded mode: row length (0 = the longest)")
    parser.add_argument("--batch", type=int, default=8, help="padded mode: samples per batch")
    parser.add_argument("--seq-len", type=int, default=1024, help="packed mode: tokens per row")
    parser.add_argument("--rows", type=int, default=2, help="packed mode: rows per batch")
    parser.add_argument("--batches", type=int, default=4, help="batches per mode (utilisation and timing)")
    parser.add_argument("--repeats", type=int, default=5, help="timed passes per mode (interleaved)")
    parser.add_argument("--logits-chunk", type=int, default=64)
    parser.add_argument("--attention-block", type=int, default=0, help="model.runtime.attention_block (0: default)")
    common.add_common_args(parser)
    args = common.parse_args(parser, argv, TINY)
    bench = common.BenchRun("packing", args.allow_busy)
    with contextlib.redirect_stdout(sys.stderr):  # TFDS / grain progress goes to stderr
        out = run(args)
    bench.finish(out)


if __name__ == "__main__":
    cli.rerun_with_huge_pages()  # as `sp-jax` runs: both frameworks share this process and its allocator
    main()
