"""Greedy generation of 32 new tokens: sp-jax (`hf.from_pretrained`-style `Model.generate`, i.e. the jitted prefill +
`while_loop` decode of `sp_jax.generate`) vs HF transformers `generate` with its KV cache, same weights, same prompts,
batch 1, 4 and 16 (an evaluation-sized batch). Prints one JSON object `{"batch_1": {...}, "batch_4": {...}, ...}`.

    python bench/decode.py          # small baseline (docs/performance.md): 224x224 image + 33-token instruction
    python bench/decode.py --tiny --allow-busy   # microscopic smoke run

Refuses to run when the 1-minute load at start is above 1 (`--allow-busy` runs anyway and flags the JSON busy).

Tokens/s = batch x 32 / wall time of one whole `generate` call (prefill included), median after warm-ups. Exactly 32
tokens are forced on both sides: HF `min_new_tokens=32`, sp-jax `eos_token_id=-1` (an id that never occurs). sp-jax is
timed twice: `sp_jax_tokens_per_s` through `Model.generate` (numpy in, numpy out, host-side M-RoPE / patch layout and
shape bucketing included, like HF `generate`), and `sp_jax_jit_tokens_per_s` calling the compiled `generate_jit` on a
device-resident batch (the loop alone). f32; PyTorch with 2 threads, SDPA attention.

Roofline (docs/performance.md): `roofline_fraction` = floor / measured time of one `Model.generate` call, the floor
being prefill + 31 decode steps, each phase max(FLOPs / matmul peak, bytes / read bandwidth) with the peak and the
bandwidth measured in this process. The prefill must read every weight once; a decode step must read the decoder
layers, the whole tied embedding (the LM head) and the KV cache up to its current length. `jit_roofline_fraction` is
the same floor over the compiled loop's time, `hf_roofline_fraction` over HF's.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

from sp_jax import cli  # noqa: E402

NEW_TOKENS = 32


def decode_phases(config, parts: dict[str, int], batch: int, prompt: int, patches: int) -> dict[str, tuple]:
    """(FLOPs, bytes that must move) of one greedy `generate` call: the prefill of `batch` prompts of `prompt` tokens
    (one image of `patches` patches each) and the `NEW_TOKENS - 1` decode steps (the last new token is never fed)."""
    from sp_jax.train import metrics  # noqa: PLC0415  (jax only after the arguments are parsed)

    t = config.text
    text = metrics.text_forward_flops(config, prompt, 1)
    prefill_flops = batch * (sum(text.values()) + metrics.vision_forward_flops(config.vision, patches))
    kv_bytes_per_slot = 2 * t.num_hidden_layers * t.num_key_value_heads * t.head_dim * 4  # f32 keys + values
    step_flops = step_bytes = 0.0
    for n in range(1, NEW_TOKENS):
        cache_len = prompt + n
        one = metrics.text_forward_flops(config, 1, 1)
        attention = 4 * t.num_hidden_layers * t.num_attention_heads * t.head_dim * cache_len
        step_flops += batch * (one["layers"] + one["lm_head"] + attention)
        step_bytes += parts["decoder"] + parts["embedding"] + batch * cache_len * kv_bytes_per_slot
    return {"prefill": (prefill_flops, float(parts["total"])), "decode": (step_flops, step_bytes)}


# --tiny: small images and short prompts, two timed calls per batch size, a small roofline.
TINY = {"image_size": 64, "instruction_tokens": 8, "repeats": 2, "matmul_n": 256, "read_mib": 8}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tiny", action="store_true", help="microscopic config (smoke test)")
    p.add_argument("--batches", default="1,4,16")
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--instruction-tokens", type=int, default=33)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--matmul-n", type=int, default=2048, help="side of the roofline's square matmul")
    p.add_argument("--read-mib", type=int, default=256, help="size of the roofline's read buffer")
    common.add_common_args(p)
    args = common.parse_args(p, argv, TINY)
    run = common.BenchRun("decode", args.allow_busy)
    tiny, image_size, instr, repeats = args.tiny, args.image_size, args.instruction_tokens, args.repeats

    common.set_torch_threads()
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415
    import torch  # noqa: PLC0415

    from sp_jax import generate as gen  # noqa: PLC0415
    from sp_jax.hf.api import Model  # noqa: PLC0415

    config = common.baseline_config(tiny)
    common.log("building HF model and converting its weights ...")
    hf_model, params, config = common.hf_and_params(config)
    hf_model.eval()
    model = Model(config, jax.device_put(params))
    parts = common.param_bytes(params)
    roof = common.Roofline(args.matmul_n, args.read_mib * 2**20)
    roof.sample()
    result: dict = {}

    def run_batch(b: int) -> dict:
        hf_batch = common.spatialpoint_batch(config, b, image_size, instr, 0, seed=b, with_answer=False)
        keys = ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw")
        np_inputs = {k: hf_batch[k] for k in keys}
        out = {}

        def sp_generate():
            out["sp"] = model.generate(**np_inputs, max_new_tokens=NEW_TOKENS, eos_token_id=-1, pad_token_id=0)

        # The compiled loop alone, on a device-resident batch prepared once.
        batch, _ = model._prepare(
            *(np_inputs[k] for k in keys[:2]),
            np_inputs["pixel_values"],
            np_inputs["image_grid_thw"],
            np_inputs["mm_token_type_ids"],
            "left",
        )
        dev_deltas, key = jnp.asarray(batch.rope_deltas), jax.random.key(0)
        dev_batch = jax.device_put(batch.replace(rope_deltas=None))

        def sp_jit():
            toks, n = gen.generate_jit(
                model.params,
                dev_batch,
                dev_deltas,
                key,
                config=config,
                max_new_tokens=NEW_TOKENS,
                eos_ids=(-1,),
                pad_id=0,
                sampling=gen.SamplingConfig(),
                # The same static arguments as `Model.generate` passes (its mesh, no log-probs): the same compiled
                # program, looked up, not compiled a second time.
                mesh=model.sampler.mesh,
                log_probs=False,
            )
            jax.block_until_ready(toks)
            assert int(n) == NEW_TOKENS

        t_inputs = common.torch_inputs(hf_batch, keys)

        def hf_generate():
            with torch.no_grad():
                out["hf"] = hf_model.generate(
                    **t_inputs,
                    max_new_tokens=NEW_TOKENS,
                    min_new_tokens=NEW_TOKENS,
                    do_sample=False,
                    pad_token_id=0,
                )

        common.log(f"batch {b}: sp-jax, sp-jax jit and HF, interleaved (and the roofline kernels) ...")
        fns = {"sp": sp_generate, "jit": sp_jit, "hf": hf_generate, "roofline": roof.sample}
        t = common.timeit_interleaved(fns, args.warmup, repeats)
        sp_t, jit_t, hf_t = t["sp"], t["jit"], t["hf"]
        n_prompt = hf_batch["input_ids"].shape[1]
        sp_new, hf_new = out["sp"][:, n_prompt:], out["hf"][:, n_prompt:].numpy()
        assert sp_new.shape == (b, NEW_TOKENS) and hf_new.shape == (b, NEW_TOKENS), (sp_new.shape, hf_new.shape)
        n_tok = b * NEW_TOKENS
        patches = int(hf_batch["image_grid_thw"].prod(axis=1)[0])
        phases = decode_phases(config, parts, b, n_prompt, patches)
        return {
            "roofline_fraction": None,  # filled in main() from the roofline sampled over all batches
            "jit_roofline_fraction": None,
            "hf_roofline_fraction": None,
            "phases": phases,
            "sp_jax_tokens_per_s": n_tok / sp_t["median_s"],
            "hf_tokens_per_s": n_tok / hf_t["median_s"],
            "ratio": hf_t["median_s"] / sp_t["median_s"],
            "sp_jax_jit_tokens_per_s": n_tok / jit_t["median_s"],
            "jit_ratio": hf_t["median_s"] / jit_t["median_s"],
            "sp_jax_generate_s": sp_t,
            "sp_jax_jit_generate_s": jit_t,
            "hf_generate_s": hf_t,
            "ratio_paired_median": common.paired_ratio(hf_t, sp_t),
            "prompt_tokens": n_prompt,
            "new_tokens": NEW_TOKENS,
            "greedy_tokens_equal_fraction": float(np.mean(sp_new == hf_new)),
        }

    for b in (int(x) for x in args.batches.split(",")):
        result[f"batch_{b}"] = run_batch(b)
    roof.sample()
    for r in result.values():
        phases = r.pop("phases")
        for key, timing in (
            ("roofline_fraction", "sp_jax_generate_s"),
            ("jit_roofline_fraction", "sp_jax_jit_generate_s"),
            ("hf_roofline_fraction", "hf_generate_s"),
        ):
            r[key] = roof.fraction(phases, r[timing]["median_s"])["roofline_fraction"]
        r["roofline"] = roof.fraction(phases, r["sp_jax_generate_s"]["median_s"])
    result.update(
        config={
            "tiny": tiny,
            "image_size": image_size,
            "instruction_tokens": instr,
            "vision": {"depth": config.vision.depth, "hidden": config.vision.hidden_size},
            "text": {
                "layers": config.text.num_hidden_layers,
                "hidden": config.text.hidden_size,
                "vocab": config.text.vocab_size,
            },
            "dtype": "float32",
            "hf_attention": "sdpa",
            "warmup": args.warmup,
            "repeats": repeats,
            "param_bytes": parts,
        },
        roofline=roof.summary(),
    )
    run.finish(result)


if __name__ == "__main__":
    cli.rerun_with_huge_pages()  # as `sp-jax` runs: both frameworks share this process and its allocator
    main()
