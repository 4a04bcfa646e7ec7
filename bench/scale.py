"""Scale on paper: the 4B SpatialPoint train step lowered and compiled (never run) on 8 simulated CPU devices, per
mesh and remat policy. Prints one JSON object.

    python bench/scale.py                                   # 3 meshes x remat none/full/dots (9 compiles)
    python bench/scale.py --meshes fsdp8 --remat full       # one cell
    python bench/scale.py --tiny                            # the bench's tiny config (smoke test)

The model is `configs/spatialpoint_4b.py` (Qwen3-VL-4B-Instruct from ../shared/reference/qwen3vl_4b_instruct + the
dual depth tower, bf16 compute, f32 master weights, scan over layers) and its batch: `train.batch_size` 64 in
`grad_accum` 2 micro-batches of 32 x `seq_len` 1024, one 448x448 RGB and one depth image per sample. Nothing is
materialised: the state and the batch are `jax.ShapeDtypeStruct`s with their shardings (`jax.eval_shape` for the
state), and `jit(...).lower(...).compile()` gives XLA's `memory_analysis` per device:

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

FOUR_B_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../shared/reference/qwen3vl_4b_instruct")
MESHES = {
    "fsdp8": {"data": 1, "fsdp": 8, "tensor": 1},
    "fsdp4_tensor2": {"data": 1, "fsdp": 4, "tensor": 2},
    "data2_fsdp4": {"data": 2, "fsdp": 4, "tensor": 1},
}
REMAT = ("none", "full", "dots")
GIB = 2**30
BUDGETS_GIB = (16, 32, 80)


def abstract_batch(cfg, accum: int, micro: int, seq_len: int, image_size: int):
    """ShapeDtypeStructs of the `[A, ...]` stacked `Batch`: `accum` micro-batches of `micro` samples, one image (and
    one depth image when depth is on) of `image_size`² per sample."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    from sp_jax.models.batch import Batch  # noqa: PLC0415

    s = jax.ShapeDtypeStruct
    patches = micro * (image_size // cfg.vision.patch_size) ** 2

    def images() -> dict:
        return {
            "pixel_values": s((accum, patches, cfg.vision.patch_dim), jnp.float32),
            "positions": s((accum, patches, 2), jnp.int32),
            "pos_embed_index": s((accum, patches, 4), jnp.int32),
            "pos_embed_weight": s((accum, patches, 4), jnp.float32),
            "segment_ids": s((accum, patches), jnp.int32),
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


def compiled_step(cfg, optim_cfg, mesh_sizes: dict, batch, logits_chunk: int) -> dict:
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
    compiled = step.lower(layout.target, jax.tree.map(with_sh, batch, batch_sh)).compile()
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
    from sp_jax.models.config import ModelConfig  # noqa: PLC0415
    from sp_jax.models.model import init_params  # noqa: PLC0415
    from sp_jax.train import metrics  # noqa: PLC0415

    if jax.device_count() < 8:
        raise SystemExit(f"needs 8 devices, got {jax.device_count()} (XLA_FLAGS was set after jax was imported?)")
    c = spatialpoint_4b.get_config()
    if args.tiny:
        cfg = common.baseline_config(tiny=True).replace(runtime={"dtype": "bfloat16"})
        accum, micro, seq_len, image_size, answer = 1, 8, 32, 32, 8
    else:
        four_b = ModelConfig.from_json(FOUR_B_DIR)
        cfg = model_config_from(c)
        # The 4B architecture from the reference config.json, the runtime and depth switches from the recipe.
        cfg = four_b.replace(runtime=cfg.runtime, depth=cfg.depth)
        accum = c.train.grad_accum
        micro, seq_len = c.train.batch_size // accum, c.data.seq_len
        image_size, answer = c.data.image_size, c.data.max_answer_tokens
    batch = abstract_batch(cfg, accum, micro, seq_len, image_size)
    patches = (image_size // cfg.vision.patch_size) ** 2
    tokens = accum * micro * seq_len
    images = accum * micro * (2 if cfg.depth.enabled else 1)  # one RGB (+ one depth) image per sample
    flops = metrics.train_flops_per_step(cfg, accum * micro, seq_len, accum * micro * answer, [patches] * images)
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
            "image_size": image_size,
            "patches_per_image": patches,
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
                **compiled_step(cell_cfg, dict(c.optim), MESHES[mesh_name], batch, c.train.logits_chunk),
            }
    run.finish(result)


if __name__ == "__main__":
    main()
