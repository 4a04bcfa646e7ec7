"""One optimiser step: sp-jax's real train step (`sp_jax.train.step.make_train_step`) vs HF transformers
`Qwen3VLForConditionalGeneration` + `torch.optim.AdamW`, same weights, same SpatialPoint-shaped batch. Prints one JSON
object.

    python bench/train_step.py            # small baseline (docs/performance.md): B=4, 224x224, T=113, 21 answer tokens
    python bench/train_step.py --tiny --allow-busy   # microscopic smoke run (seconds; its step at XLA level 0)

Refuses to run when the 1-minute load at start is above 1 (`--allow-busy` runs anyway and flags the JSON busy).

Both sides do the same optimiser step: loss on the answer tokens only (mean over them), global-norm clipping at 1.0,
AdamW (lr 1e-5, b=(0.9, 0.999), eps 1e-8, no weight decay), f32, RGB-only Qwen3-VL (`depth.input='none'`). PyTorch
runs with `torch.set_num_threads(2)`; XLA:CPU with its defaults (one device, its own thread pool over all cores).

FLOPs (docs/qwen3vl.md, multiply-add = 2, training = 3x forward) count what each side computes: sp-jax applies the
151936-wide LM head only at the supervised positions (in `--logits-chunk` row chunks, the last one padded), HF at
every position. `achieved_flops_per_s`
is sp-jax's counted FLOPs per step over its median step time; `matmul_peak_flops_per_s` is the best rate of a large
jitted f32 matmul in the same process (sampled between the timed steps and once more at the end); `fraction_of_peak`
is their ratio. The sp-jax and HF steps are timed interleaved (one each, repeated) so that load changes on a shared
machine hit both alike.

Roofline (docs/performance.md): `roofline_fraction` = floor / sp-jax's median step time (`hf_roofline_fraction`: over
HF's), with two phases: `gradients` (the useful training FLOPs, LM head at the supervised positions only; it must read
every weight and write every gradient once) and `optimizer` (clip + AdamW: read gradient, parameter, mu, nu and write
parameter, mu, nu once each: 7 x 4 bytes per trainable parameter), each max(FLOPs / matmul peak, bytes / read
bandwidth), the peak and bandwidth measured in this process between the timed steps.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

from sp_jax import cli  # noqa: E402


def flops_per_sample(config, seq_len: int, head_positions: float, patches: int) -> dict[str, float]:
    from sp_jax.train import metrics  # noqa: PLC0415  (jax only after the arguments are parsed)

    text = metrics.text_forward_flops(config, seq_len, head_positions)
    vision = metrics.vision_forward_flops(config.vision, patches)
    forward = sum(text.values()) + vision
    return {
        "train": 3.0 * forward,
        "forward": forward,
        "forward_lm_head": text["lm_head"],
        "forward_decoder": text["layers"] + text["attention"],
        "forward_vision": vision,
    }


# --tiny: a batch of 2 small images and short prompts, one warm-up, two timed steps, a small roofline.
TINY = {
    "batch": 2,
    "image_size": 64,
    "instruction_tokens": 8,
    "warmup": 1,
    "repeats": 2,
    "matmul_n": 256,
    "read_mib": 8,
}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tiny", action="store_true", help="microscopic config and batch (smoke test)")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--instruction-tokens", type=int, default=33)
    p.add_argument("--answer-tokens", type=int, default=20)
    p.add_argument("--logits-chunk", type=int, default=32, help="sp-jax's LM-head rows per chunk (train.logits_chunk)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--matmul-n", type=int, default=2048, help="side of the roofline's square matmul")
    p.add_argument("--read-mib", type=int, default=256, help="size of the roofline's read buffer")
    p.add_argument("--remat", default="none", help="sp-jax runtime.remat_policy")
    p.add_argument("--no-scan", action="store_true", help="sp-jax runtime.scan_layers=False")
    p.add_argument("--skip-hf", action="store_true", help="sp-jax only (profiling); the ratio keys are null")
    p.add_argument("--profile-dir", default="", help="write a jax.profiler trace of 2 timed sp-jax steps here")
    common.add_common_args(p)
    args = common.parse_args(p, argv, TINY)
    run = common.BenchRun("train_step", args.allow_busy)

    tiny, batch, image_size, instr = args.tiny, args.batch, args.image_size, args.instruction_tokens
    warmup, repeats, matmul_n = args.warmup, args.repeats, args.matmul_n

    common.set_torch_threads()
    import jax  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415
    import torch  # noqa: PLC0415

    from sp_jax import sharding  # noqa: PLC0415
    from sp_jax.configs.common import STAGE2, base_config  # noqa: PLC0415
    from sp_jax.models.adapter import build_model  # noqa: PLC0415
    from sp_jax.models.batch import stack  # noqa: PLC0415
    from sp_jax.train.state import fresh_state, state_layout  # noqa: PLC0415
    from sp_jax.train.step import make_train_step  # noqa: PLC0415

    config = common.baseline_config(tiny)
    config = config.replace(runtime={"remat_policy": args.remat, "scan_layers": not args.no_scan})
    common.log("building HF model and converting its weights ...")
    hf_model, params, config = common.hf_and_params(config)
    hf_batch = common.spatialpoint_batch(config, batch, image_size, instr, args.answer_tokens)
    micro = common.sp_jax_train_batch(config, hf_batch)
    model = build_model(config)
    model.check_batch(micro)
    seq_len = micro.input_ids.shape[1]
    supervised = float(micro.loss_mask.sum()) / batch
    chunk = args.logits_chunk
    head_rows = -(-int(micro.loss_mask.sum()) // chunk) * chunk / batch  # computed per sample, padding included
    patches = (image_size // config.vision.patch_size) ** 2

    # --- sp-jax: the project's train step, single device ------------------------------------------------------------
    optim_cfg = dict(base_config().optim)
    optim_cfg.update(lr=1e-5, warmup_frac=0.0, weight_decay=0.0, clip_norm=1.0)
    mesh = sharding.make_mesh(data=1, fsdp=1, tensor=1, devices=jax.devices()[:1])
    layout = state_layout(model.init, mesh, optim_cfg, STAGE2, total_steps=10_000)
    state = fresh_state(layout, jax.device_put(params, layout.param_shardings))
    stacked = stack([micro])  # grad_accum = 1
    stacked_sh = sharding.batch_shardings(stacked, mesh, stacked=True)
    # The trainer's default logging cadence: every log_every-th step also computes the per-group norms.
    log_every = base_config().train.log_every
    step_fn = make_train_step(model, layout, stacked_sh, chunk, log_every)
    device_batch = jax.device_put(stacked, stacked_sh)
    if tiny:
        # The smoke run compiles the same step at XLA's backend optimisation level 0 (no LLVM optimisation of the
        # generated code): faster to compile, slower to run, and nothing --tiny times is a measurement.
        step_fn = step_fn.lower(state, device_batch).compile(common.TINY_COMPILER_OPTIONS)

    holder = {"state": state, "metrics": None}

    def sp_step():
        holder["state"], holder["metrics"] = step_fn(holder["state"], device_batch)
        jax.block_until_ready(holder["metrics"])

    common.log("sp-jax: compiling + first step ...")
    sp_step()
    sp_first_loss = float(holder["metrics"]["loss"])
    if args.profile_dir:
        with jax.profiler.trace(args.profile_dir):
            sp_step()
            sp_step()

    # --- HF transformers + torch AdamW ------------------------------------------------------------------------------
    roof = common.Roofline(matmul_n, args.read_mib * 2**20)
    hf_t, hf_first_loss = None, None
    fns = {"sp": sp_step, "roofline": roof.sample}
    if not args.skip_hf:
        hf_model.train()
        torch_opt = torch.optim.AdamW(hf_model.parameters(), lr=1e-5, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)
        inputs = common.torch_inputs(
            hf_batch, ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw", "labels")
        )
        losses = []

        def hf_step():
            out = hf_model(**inputs)
            out.loss.backward()
            torch.nn.utils.clip_grad_norm_(hf_model.parameters(), 1.0)
            torch_opt.step()
            torch_opt.zero_grad(set_to_none=True)
            losses.append(float(out.loss.detach()))

        common.log("HF: first step ...")
        hf_step()
        hf_first_loss = losses[0]
        fns["hf"] = hf_step
    common.log("sp-jax, HF and the roofline kernels: warm-up + timed runs, interleaved ...")
    t = common.timeit_interleaved(fns, warmup=max(warmup - 1, 0), repeats=repeats)
    sp_t, hf_t = t["sp"], t.get("hf")
    roof.sample()

    sp_flops = flops_per_sample(config, seq_len, head_rows, patches)
    hf_flops = flops_per_sample(config, seq_len, seq_len, patches)
    useful = flops_per_sample(config, seq_len, supervised, patches)
    sp_rate = batch / sp_t["median_s"]
    achieved = sp_flops["train"] * batch / sp_t["median_s"]
    trainable_bytes = sum(
        int(np.prod(x.shape)) * x.dtype.itemsize
        for x, t in zip(jax.tree.leaves(params), jax.tree.leaves(layout.opt.trainable), strict=True)
        if t
    )
    param_bytes = common.param_bytes(params)["total"]
    phases = {
        "gradients": (useful["train"] * batch, float(param_bytes + trainable_bytes)),
        "optimizer": (0.0, 7.0 * trainable_bytes),
    }
    roofline = roof.fraction(phases, sp_t["median_s"])
    result = {
        "roofline_fraction": roofline["roofline_fraction"],
        "hf_roofline_fraction": roof.fraction(phases, hf_t["median_s"])["roofline_fraction"] if hf_t else None,
        "sp_jax_samples_per_s": sp_rate,
        "hf_samples_per_s": batch / hf_t["median_s"] if hf_t else None,
        "ratio": sp_rate / (batch / hf_t["median_s"]) if hf_t else None,
        "achieved_flops_per_s": achieved,
        "matmul_peak_flops_per_s": roof.peak_flops,
        "fraction_of_peak": achieved / roof.peak_flops,
        "ratio_paired_median": common.paired_ratio(hf_t, sp_t) if hf_t else None,
        "sp_jax_step_s": sp_t,
        "hf_step_s": hf_t,
        "hf_achieved_flops_per_s": hf_flops["train"] * batch / hf_t["median_s"] if hf_t else None,
        "roofline": roofline,
        "machine_roofline": roof.summary(),
        "flops_counted": (
            "docs/qwen3vl.md (FLOPs): multiply-add=2, train=3x forward; decoder over all T tokens (causal attention "
            "S/2 keys), vision tower over all patches, LM head at sp-jax's supervised rows in logits_chunk chunks "
            "(sp_jax) or at all T positions (hf); useful = LM head at the supervised positions only"
        ),
        "flops_per_sample": {"sp_jax": sp_flops, "hf": hf_flops, "useful": useful},
        "initial_loss": {"sp_jax": sp_first_loss, "hf": hf_first_loss},
        "config": {
            "tiny": tiny,
            "batch": batch,
            "image_size": image_size,
            "patches_per_image": patches,
            "image_tokens": patches // config.vision.spatial_merge_size**2,
            "seq_len": seq_len,
            "supervised_tokens_per_sample": supervised,
            "logits_chunk": chunk,
            "log_every": log_every,
            "lm_head_rows_per_sample": head_rows,
            "params": int(sum(np.prod(x.shape) for x in jax.tree.leaves(params))),
            "vision": {"depth": config.vision.depth, "hidden": config.vision.hidden_size},
            "text": {
                "layers": config.text.num_hidden_layers,
                "hidden": config.text.hidden_size,
                "vocab": config.text.vocab_size,
                "tied": config.tie_word_embeddings,
            },
            "runtime": {"scan_layers": config.runtime.scan_layers, "remat": config.runtime.remat_policy},
            "dtype": "float32",
            "optimizer": "AdamW lr 1e-5, clip 1.0, wd 0",
            "hf_attention": "sdpa",
            "warmup": warmup,
            "repeats": repeats,
        },
    }
    run.finish(result)


if __name__ == "__main__":
    cli.rerun_with_huge_pages()  # as `sp-jax` runs: both frameworks share this process and its allocator
    main()
