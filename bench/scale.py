"""Scale on paper: the 4B SpatialPoint train step lowered and compiled (never run) on 8 simulated CPU devices, per
mesh and remat policy. Prints one JSON object.

    python bench/scale.py                                   # 3 meshes x remat none/full/dots (9 compiles)
    python bench/scale.py --meshes fsdp8 --remat full       # one cell
    python bench/scale.py --tiny                            # the bench's tiny config (smoke test)

`--tiny` compiles at XLA's backend optimisation level 0 (no LLVM optimisation of the generated code: about half the
compile time of the tiny step; XLA's memory analysis was the same to the byte): a smoke test of the table, not a
compile time.

The model is `configs/spatialpoint_4b.py` (Qwen3-VL-4B-Instruct from ../shared/reference/qwen3vl_4b_instruct + the
dual depth tower, bf16 compute, f32 master weights, scan over layers) and its batch: `train.batch_size` rows in
`grad_accum` micro-batches. Packed (the config's default): rows of `seq_len` tokens and `patches_per_row` patches per
tower at native resolution, costed as filled with 640x480 frames (1200 patches each: 5 samples per 4096-token row,
16 rows = 80 samples per step); with a fixed `data.image_size`: one sample and one square RGB + depth image per row.
Nothing is materialised: the state and the batch are `jax.ShapeDtypeStruct`s with their shardings (`jax.eval_shape`
for the state), and `jit(...).lower(...).compile()` gives XLA's `memory_analysis` per device:

- `params_bytes`, `opt_state_bytes`: the device-0 shards of the parameters and AdamW moments (exact, from the
  shardings; the same numbers as bench/sharding_memory.py);
- `temp_bytes`: XLA's temporaries of the step (activations kept for the backward, gradients, workspace): the
  activation memory the remat policy trades against recomputation;
- `peak_bytes` = arguments + temporaries + outputs not aliased to a donated argument: what the device must hold.

FLOPs per step are counted (docs/qwen3vl.md, `sp_jax.train.metrics.train_flops_per_step`, LM head at
`max_answer_tokens` per sample, an upper bound), not taken from XLA's cost analysis, which counts a while-loop body
once (the chunked loss is a while loop); XLA's per-device figure is reported beside it as `xla_flops_per_device`.
Memory depends on the mesh and remat policy, FLOPs only on the model and batch (remat adds recomputation on top:
`full` about one more forward, `dots` less).
"""

from __future__ import annotations

import os
import sys

if "--xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

from sp_jax import cli  # noqa: E402

FOUR_B_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../shared/reference/qwen3vl_4b_instruct")
MESHES = {
    "fsdp8": {"data": 1, "fsdp": 8, "tensor": 1},
    "fsdp4_tensor2": {"data": 1, "fsdp": 4, "tensor": 2},
    "data2_fsdp4": {"data": 2, "fsdp": 4, "tensor": 1},
}
REMAT = ("none", "full", "dots")
# Packed native resolution (`data.image_size` 0): the rows are costed as filled with 640x480 frames (smart-resized,
# 1200 patches per tower at the 4B preprocessor's bounds), the frame the 4B config sizes its patch budget by.
PACKED_FRAME_HW = (480, 640)
FACTOR = 32  # Qwen3-VL: patch_size 16 x spatial_merge_size 2, the multiple smart-resize rounds to
GIB = 2**30
BUDGETS_GIB = (16, 32, 80)


def abstract_batch(cfg, accum: int, micro: int, seq_len: int, patch_slots: tuple[int, ...]):
    """ShapeDtypeStructs of the `[A, ...]` stacked `Batch` of `accum` micro-batches of `micro` rows, with the patch
    slots of each tower (and of the depth tower when depth is on) `patch_slots`: `(N,)` for an unpacked batch (all
    images of the micro-batch in one list), `(micro, P)` for packed rows of P patches each."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    from sp_jax.models.batch import Batch  # noqa: PLC0415

    s = jax.ShapeDtypeStruct

    def images() -> dict:
        return {
            "pixel_values": s((accum, *patch_slots, cfg.vision.patch_dim), jnp.float32),
            "positions": s((accum, *patch_slots, 2), jnp.int32),
            "pos_embed_index": s((accum, *patch_slots, 4), jnp.int32),
            "pos_embed_weight": s((accum, *patch_slots, 4), jnp.float32),
            "segment_ids": s((accum, *patch_slots), jnp.int32),
        }

    tokens = (accum, micro, seq_len)
    return Batch(
        input_ids=s(tokens, jnp.int32),
        attention_mask=s(tokens, jnp.int32),
        positions=s((accum, 3, micro, seq_len), jnp.int32),
        rgb=images(),
        depth=images() if cfg.depth.enabled else None,
        loss_mask=s(tokens, jnp.float32),
        targets=s(tokens, jnp.int32),
    )


def compiled_step(
    cfg, optim_cfg, mesh_sizes: dict, batch, logits_chunk: int, compiler_options: dict | None = None
) -> dict:
    """Lower + compile the train step on the abstract state and batch; XLA's per-device memory and cost."""
    import jax  # noqa: PLC0415
    from jax.sharding import NamedSharding  # noqa: PLC0415

    from sp_jax import sharding  # noqa: PLC0415
    from sp_jax.configs.common import STAGE2  # noqa: PLC0415
    from sp_jax.models.adapter import build_model  # noqa: PLC0415
    from sp_jax.train.state import state_layout  # noqa: PLC0415
    from sp_jax.train.step import make_train_step  # noqa: PLC0415

    mesh = sharding.make_mesh(**mesh_sizes)
    model = build_model(cfg)
    layout = state_layout(model.init, mesh, optim_cfg, STAGE2, total_steps=1000)
    batch_sh = sharding.batch_shardings(batch, mesh, stacked=True)
    step = make_train_step(model, layout, batch_sh, logits_chunk)
    with_sh = lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s)
    t0 = time.perf_counter()
    lowered = step.lower(layout.target, jax.tree.map(with_sh, batch, batch_sh))
    compiled = lowered.compile(compiler_options=compiler_options)
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost

    def device0_bytes(tree, shardings) -> int:
        leaves = jax.tree.leaves(tree)
        shards = jax.tree.leaves(shardings, is_leaf=lambda x: isinstance(x, NamedSharding))
        return sum(math.prod(s.shard_shape(x.shape)) * x.dtype.itemsize for x, s in zip(leaves, shards, strict=True))

    args, temp = int(mem.argument_size_in_bytes), int(mem.temp_size_in_bytes)
    out, alias = int(mem.output_size_in_bytes), int(mem.alias_size_in_bytes)
    peak = args + temp + out - alias
    return {
        "params_bytes": device0_bytes(layout.abstract.params, layout.shardings.params),
        "opt_state_bytes": device0_bytes(layout.abstract.opt_state, layout.shardings.opt_state),
        "batch_bytes": device0_bytes(batch, batch_sh),
        "argument_bytes": args,
        "temp_bytes": temp,
        "output_bytes": out,
        "alias_bytes": alias,
        "peak_bytes": peak,
        "peak_gib": peak / GIB,
        "fits_gib": {str(b): peak <= b * GIB for b in BUDGETS_GIB},
        "xla_flops_per_device": float(cost.get("flops", 0.0)) if cost else None,
        "compile_s": compile_s,
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tiny", action="store_true", help="the bench's tiny config and batch (smoke test)")
    p.add_argument("--meshes", default=",".join(MESHES), help=f"comma-separated subset of {list(MESHES)}")
    p.add_argument("--remat", default=",".join(REMAT), help="comma-separated remat policies")
    common.add_common_args(p)
    args = p.parse_args(argv)
    run = common.BenchRun("scale", args.allow_busy, timed=False)

    import jax  # noqa: PLC0415

    from sp_jax.configs import spatialpoint_4b  # noqa: PLC0415
    from sp_jax.configs.common import model_config_from  # noqa: PLC0415
    from sp_jax.input_pipeline.processor import smart_resize  # noqa: PLC0415
    from sp_jax.models.config import ModelConfig  # noqa: PLC0415
    from sp_jax.models.model import init_params  # noqa: PLC0415
    from sp_jax.train import metrics  # noqa: PLC0415

    if jax.device_count() < 8:
        raise SystemExit(f"needs 8 devices, got {jax.device_count()} (XLA_FLAGS was set after jax was imported?)")
    c = spatialpoint_4b.get_config()
    compiler_options = common.TINY_COMPILER_OPTIONS if args.tiny else None
    if args.tiny:
        cfg = common.baseline_config(tiny=True).replace(runtime={"dtype": "bfloat16"})
        accum, micro, seq_len, answer = 1, 8, 32, 8
        packed, image_hw, patches_per_row = False, (32, 32), 0
    else:
        if not os.path.isdir(FOUR_B_DIR):
            raise SystemExit(f"needs the Qwen3-VL-4B reference config at {os.path.normpath(FOUR_B_DIR)} (absent)")
        four_b = ModelConfig.from_json(FOUR_B_DIR)
        cfg = model_config_from(c)
        # The 4B architecture from the reference config.json, the runtime and depth switches from the recipe.
        cfg = four_b.replace(runtime=cfg.runtime, depth=cfg.depth)
        accum = c.train.grad_accum
        micro, seq_len, answer = c.train.batch_size // accum, c.data.seq_len, c.data.max_answer_tokens
        packed, patches_per_row = bool(c.data.packing), c.data.patches_per_row
        size = c.data.image_size
        image_hw = (
            (size, size) if size else smart_resize(*PACKED_FRAME_HW, FACTOR, c.data.min_pixels, c.data.max_pixels)
        )
    patches = (image_hw[0] // cfg.vision.patch_size) * (image_hw[1] // cfg.vision.patch_size)
    if packed:
        # Rows of `seq_len` tokens and `patches_per_row` patches per tower, filled with frames of PACKED_FRAME_HW
        # (native resolution) as far as the patch budget goes; unpacked: one fixed-size image per sample.
        samples_per_row = patches_per_row // patches
        if samples_per_row < 1:
            raise SystemExit(f"data.patches_per_row = {patches_per_row} holds no {image_hw} image ({patches} patches)")
        slots, samples = (micro, patches_per_row), accum * micro * samples_per_row
    else:
        samples_per_row, slots, samples = 1, (micro * patches,), accum * micro
    batch = abstract_batch(cfg, accum, micro, seq_len, slots)
    tokens = accum * micro * seq_len
    images = samples * (2 if cfg.depth.enabled else 1)  # one RGB (+ one depth) image per sample
    flops = metrics.train_flops_per_step(cfg, accum * micro, seq_len, samples * answer, [patches] * images)
    result: dict = {
        "model": "tiny" if args.tiny else "spatialpoint_4b (configs/spatialpoint_4b.py)",
        "param_count": sum(
            math.prod(x.shape) for x in jax.tree.leaves(jax.eval_shape(lambda: init_params(cfg, jax.random.key(0))))
        ),
        "dtype": {"compute": cfg.runtime.dtype, "params": cfg.runtime.param_dtype},
        "batch": {
            "global_batch": accum * micro,
            "grad_accum": accum,
            "micro_batch": micro,
            "seq_len": seq_len,
            "packing": packed,
            "image_hw": list(image_hw),
            "patches_per_image": patches,
            "patches_per_row": patches_per_row if packed else None,
            "samples_per_row": samples_per_row,
            "samples": samples,
            "images_per_sample": 2 if cfg.depth.enabled else 1,
        },
        "tokens_per_step": tokens,
        "flops_per_step": flops,
        "flops_per_token": flops / tokens,
        "cells": {},
    }
    for mesh_name in args.meshes.split(","):
        for policy in args.remat.split(","):
            common.log(f"{mesh_name} remat={policy}: lowering + compiling ...")
            cell_cfg = cfg.replace(runtime={"remat_policy": policy})
            result["cells"][f"{mesh_name}/{policy}"] = {
                "mesh": MESHES[mesh_name],
                "remat": policy,
                **compiled_step(
                    cell_cfg, dict(c.optim), MESHES[mesh_name], batch, c.train.logits_chunk, compiler_options
                ),
            }
    run.finish(result)


if __name__ == "__main__":
    cli.rerun_with_huge_pages()  # as `sp-jax` runs: both frameworks share this process and its allocator
    main()
