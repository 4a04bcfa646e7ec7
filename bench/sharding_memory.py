"""Per-device parameter + optimiser-state bytes on 8 simulated devices: FSDP 8 (`mesh data=1, fsdp=8, tensor=1`) vs
unsharded, for the 4B config (the Qwen3-VL-4B-Instruct config.json) and the demo config. Prints one JSON object.

    python bench/sharding_memory.py           # 4B + demo, abstract (jax.eval_shape: nothing is allocated)
    python bench/sharding_memory.py --tiny    # tiny config only (smoke test)
    python bench/sharding_memory.py --compile-demo   # also compile the demo train step on the mesh and read XLA's
                                                      # memory analysis (real argument + temp bytes per device)

The state is the trainer's: `sp_jax.train.state.state_layout` (the one setup the trainer uses) with the stage-2
optimiser (every parameter trainable: AdamW mu + nu, so the heaviest stage), sharded by `sp_jax.sharding`'s rules.
Per-device bytes are the sum over leaves of the shard shape's bytes on device 0 (the shardings are even, so every
device holds the same). The target is `per_device / (total / 8) <= 1.1`.

Configs: the 4B and demo models RGB-only (`depth.input='none'`) and as SpatialPoint (`*_spatialpoint`: the dual-tower
model, a second copy of the vision tower under the same rules).
"""

from __future__ import annotations

import os
import sys

if "--xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

from sp_jax import cli  # noqa: E402

# ../shared beside the repository (read-only reference files; never copied into the repo).
FOUR_B_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../shared/reference/qwen3vl_4b_instruct")


def leaf_bytes(shape, dtype) -> int:
    import numpy as np  # noqa: PLC0415

    return int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize


def state_memory(config, mesh_sizes: dict[str, int]) -> dict:
    """Abstract TrainState of `config` on a mesh of `mesh_sizes`: total and device-0 bytes of params / opt state."""
    import jax  # noqa: PLC0415
    from jax.sharding import NamedSharding  # noqa: PLC0415

    from sp_jax import sharding  # noqa: PLC0415
    from sp_jax.configs.common import STAGE2, base_config  # noqa: PLC0415
    from sp_jax.models.adapter import build_model  # noqa: PLC0415
    from sp_jax.train.state import state_layout  # noqa: PLC0415

    mesh = sharding.make_mesh(**mesh_sizes)
    layout = state_layout(build_model(config).init, mesh, dict(base_config().optim), STAGE2, total_steps=1000)
    abstract_state, state_sh, abstract_params = layout.abstract, layout.shardings, layout.abstract_params
    is_sh = lambda x: isinstance(x, NamedSharding)

    def sums(tree, shardings):
        leaves = jax.tree.leaves(tree)
        shards = jax.tree.leaves(shardings, is_leaf=is_sh)
        assert len(leaves) == len(shards), (len(leaves), len(shards))
        total = per_device = replicated = 0
        worst = []
        for leaf, s in zip(leaves, shards, strict=True):
            full = leaf_bytes(leaf.shape, leaf.dtype)
            local = leaf_bytes(s.shard_shape(leaf.shape), leaf.dtype)
            total += full
            per_device += local
            if s.is_fully_replicated and mesh.size > 1:
                replicated += full
                worst.append((full, str(leaf.shape)))
        return {
            "total_bytes": total,
            "per_device_bytes": per_device,
            "replicated_bytes": replicated,
            "largest_replicated": [f"{shape}: {b} B" for b, shape in sorted(worst, reverse=True)[:3]],
        }

    params = sums(abstract_state.params, state_sh.params)
    opt_state = sums(abstract_state.opt_state, state_sh.opt_state)
    total = params["total_bytes"] + opt_state["total_bytes"]
    per_device = params["per_device_bytes"] + opt_state["per_device_bytes"]
    n = mesh.size
    return {
        "mesh": mesh_sizes,
        "param_count": sum(int(x.size) for x in jax.tree.leaves(abstract_params)),
        "params": params,
        "opt_state": opt_state,
        "total_bytes": total,
        "per_device_bytes": per_device,
        "per_device_gib": per_device / 2**30,
        "ratio_to_total_over_devices": per_device / (total / n) if n > 1 else 1.0,
    }


def compiled_demo_memory(config_name: str = "demo") -> dict:
    """Compile the demo train step on the fsdp-8 mesh and read XLA's per-device memory analysis."""
    import jax  # noqa: PLC0415
    from jax.sharding import NamedSharding  # noqa: PLC0415

    from sp_jax import sharding  # noqa: PLC0415
    from sp_jax.configs import demo  # noqa: PLC0415
    from sp_jax.configs.common import STAGE2, model_config_from  # noqa: PLC0415
    from sp_jax.models.adapter import build_model  # noqa: PLC0415
    from sp_jax.models.batch import stack  # noqa: PLC0415
    from sp_jax.train.state import state_layout  # noqa: PLC0415
    from sp_jax.train.step import make_train_step  # noqa: PLC0415

    c = demo.get_config("rgb_only")
    cfg = model_config_from(c)
    b = c.train.batch_size
    mesh = sharding.make_mesh(data=1, fsdp=8, tensor=1)
    model = build_model(cfg)
    layout = state_layout(model.init, mesh, dict(c.optim), STAGE2, total_steps=1000)
    hf_batch = common.spatialpoint_batch(cfg, b, c.data.image_size, 20, 20)
    micro = common.sp_jax_train_batch(cfg, hf_batch)
    stacked = stack([micro])
    stacked_sh = sharding.batch_shardings(stacked, mesh, stacked=True)
    step = make_train_step(model, layout, stacked_sh, c.train.logits_chunk)
    state_arg = layout.target
    batch_arg = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), stacked, stacked_sh)
    mem = step.lower(state_arg, batch_arg).compile().memory_analysis()
    batch_shards = jax.tree.leaves(stacked_sh, is_leaf=lambda x: isinstance(x, NamedSharding))
    batch_bytes = sum(
        leaf_bytes(s.shard_shape(x.shape), x.dtype) for x, s in zip(jax.tree.leaves(stacked), batch_shards, strict=True)
    )
    return {
        "batch": b,
        "seq_len": int(micro.input_ids.shape[1]),
        "argument_bytes": int(mem.argument_size_in_bytes),
        "argument_bytes_minus_batch": int(mem.argument_size_in_bytes) - batch_bytes,
        "output_bytes": int(mem.output_size_in_bytes),
        "temp_bytes": int(mem.temp_size_in_bytes),
        "alias_bytes": int(mem.alias_size_in_bytes),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tiny", action="store_true", help="the bench's tiny config only (smoke test)")
    p.add_argument("--compile-demo", action="store_true")
    common.add_common_args(p)
    args = p.parse_args(argv)
    run = common.BenchRun("sharding_memory", args.allow_busy, timed=False)

    import jax  # noqa: PLC0415

    from sp_jax.configs import demo  # noqa: PLC0415
    from sp_jax.configs.common import model_config_from  # noqa: PLC0415
    from sp_jax.models.config import ModelConfig  # noqa: PLC0415

    if jax.device_count() < 8:
        raise SystemExit(f"needs 8 devices, got {jax.device_count()} (XLA_FLAGS was set after jax was imported?)")
    configs = {}
    if args.tiny:
        configs["tiny"] = common.baseline_config(tiny=True)
    else:
        four_b = ModelConfig.from_json(FOUR_B_DIR)
        configs["4b"] = four_b.replace(depth={"input": "none"})
        configs["4b_spatialpoint"] = four_b.replace(depth={"input": "spatialbot"})  # + the depth tower (dual)
        configs["demo"] = model_config_from(demo.get_config("rgb_only"))
        configs["demo_spatialpoint"] = model_config_from(demo.get_config())
    result: dict = {"devices": jax.device_count(), "state": "params + AdamW (stage 2)"}
    for name, cfg in configs.items():
        common.log(f"{name}: abstract state ...")
        fsdp = state_memory(cfg, {"data": 1, "fsdp": 8, "tensor": 1})
        single = state_memory(cfg.replace(), {"data": 1, "fsdp": 1, "tensor": 1, "devices": jax.devices()[:1]})
        result[name] = {
            "param_count": fsdp["param_count"],
            "total_bytes": fsdp["total_bytes"],
            "unsharded_per_device_bytes": single["per_device_bytes"],
            "fsdp8_per_device_bytes": fsdp["per_device_bytes"],
            "fsdp8_per_device_gib": fsdp["per_device_gib"],
            "unsharded_per_device_gib": single["per_device_gib"],
            "ratio_to_total_over_8": fsdp["ratio_to_total_over_devices"],
            "fsdp8_params_per_device_bytes": fsdp["params"]["per_device_bytes"],
            "fsdp8_opt_state_per_device_bytes": fsdp["opt_state"]["per_device_bytes"],
            "fsdp8_replicated_bytes": fsdp["params"]["replicated_bytes"] + fsdp["opt_state"]["replicated_bytes"],
            "fsdp8_largest_replicated_params": fsdp["params"]["largest_replicated"],
        }
    if args.compile_demo and not args.tiny:
        common.log("demo: compiling the fsdp-8 train step for XLA's memory analysis ...")
        result["demo_compiled_fsdp8"] = compiled_demo_memory()
    run.finish(result)


if __name__ == "__main__":
    cli.rerun_with_huge_pages()  # as `sp-jax` runs: both frameworks share this process and its allocator
    main()
