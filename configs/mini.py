"""Tiny SpatialPoint for tests: compiles and steps in seconds on CPU. Real Qwen vocabulary (token ids up to 151671)."""

from __future__ import annotations

import ml_collections

from sp_jax.configs import common


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = common.base_config()
    c.model.update(common.tiny_model(width=32, vision_layers=2, text_layers=2, deepstack=(0,)))
    c.model.tie_word_embeddings = True
    # `sp-jax data synth` answers hold up to 4 points (66 supervised tokens); its prompts reach ~95 tokens at this image
    # size, so the config a user tries first trains on the data the project makes (tests/test_bad_inputs.py checks).
    c.data.update(seq_len=128, max_answer_tokens=80, image_size=32)
    c.mesh.update(data=-1, fsdp=1, tensor=1)
    c.optim.update(lr=3e-3, warmup_frac=0.05, clip_norm=1.0)
    c.stage1.update(num_steps=20)
    c.stage2.update(num_steps=20)
    c.train.update(batch_size=8, grad_accum=1, log_every=1, ckpt_every=10, keep=2, async_checkpoint=False)
    return common.apply_variants(c, arg)
