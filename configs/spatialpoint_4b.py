"""The paper's run (§4.1): Qwen3-VL-4B-Instruct + a duplicated depth tower, 8 GPUs x per-device batch 4 x gradient
accumulation 2 (global batch 64), 1 epoch, images at Qwen's native resolution (here in packed rows: several whole
samples per 4096-token row, docs/architecture.md); stage 1 trains only the depth tower at 10x the base learning
rate, stage 2 everything with AdamW and cosine decay. bf16 compute, fp32 master weights, remat, FSDP over the 8 devices.

    sp-jax train --config configs/spatialpoint_4b.py --workdir W/stage1 \\
        --config.model.init=/ckpt/Qwen3-VL-4B-Instruct --config.data.path=/data/spatialpoint
    sp-jax train --config configs/spatialpoint_4b.py --workdir W/stage2 \\
        --config.train.stage=2 --config.train.init_from=W/stage1 --config.data.path=/data/spatialpoint

Ablations: `--config configs/spatialpoint_4b.py:rgb_only` (or shared, no_special_tokens, depth3ch, xyz).
"""

from __future__ import annotations

import ml_collections

from sp_jax.configs import common


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = common.base_config()  # model fields left unset: ModelConfig() is Qwen3-VL-4B-Instruct
    c.model.runtime.update(scan_layers=True, remat_policy="full", dtype="bfloat16", param_dtype="float32")
    # Answers are one token per digit: 10 points of (999, 999, 65535) take 171 supervised tokens; 192 holds 11.
    # Native resolution (Qwen's smart-resize within the 4B preprocessor's pixel bounds) with packed rows: a 640x480
    # frame is 300 image + 300 depth tokens and 1200 patches per tower, a 1280x720 one 880 + 880 tokens and 3520
    # patches, so a row of 4096 tokens gets 7168 patches (1.75 per token, between the two) and holds ~5 VGA samples.
    c.data.update(seq_len=4096, max_answer_tokens=192, image_size=0, packing=True, patches_per_row=7168, num_workers=8)
    c.mesh.update(data=1, fsdp=8, tensor=1)
    c.optim.update(lr=1e-5, warmup_frac=0.03, weight_decay=0.0, clip_norm=1.0)
    # The paper gives 1 epoch for training and does not state stage 1's length; it is one epoch here too.
    c.stage1.update(num_steps=-1, epochs=1.0)
    c.stage2.update(num_steps=-1, epochs=1.0)
    # 16 packed rows per step (one per device per micro-batch): ~64-90 samples, the paper's global batch of 64.
    c.train.update(batch_size=8 * 1 * 2, grad_accum=2, log_every=10, ckpt_every=1000, keep=3, eval_every=2000)
    return common.apply_variants(c, arg)
