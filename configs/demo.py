"""The CPU main job: a small SpatialPoint whose two stages (40 + 1300 steps of 32 samples) and evaluation on 300 bench
queries are sized for about 20 minutes on 2 cores (README: the measured run). The vocabulary stays Qwen's (151936
rows: real token ids are used), but the LM head trains only the 130 token ids the synthetic data contains, the other
rows tied to one (`train.vocab_rows`, exact; docs/architecture.md): the full head was about 60% of each step."""

from __future__ import annotations

import ml_collections

from sp_jax.configs import common


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = common.base_config()
    c.model.update(common.tiny_model(width=64, vision_layers=2, text_layers=4, deepstack=(0, 1)))
    c.model.tie_word_embeddings = True
    # The layers unrolled, not scanned: the same parameter tree, and a tiny model's step is small-op bound, so XLA's
    # fusion across layer boundaries pays (0.41 -> 0.33 s per step of 8, RGB-only, measured with other jobs at nice 19).
    c.model.runtime.scan_layers = False
    # Synthetic answers reach 91 supervised tokens (data seed 1: 6 points + <|im_end|>); 80 refused that data set.
    c.data.update(seq_len=176, max_answer_tokens=96, image_size=128)
    # 1300 steps run 8.4 epochs of the 4941 training records: each processed once and kept (about 3.8 GB) instead of
    # decoded, resized, patchified and tokenised again every epoch (0.74 -> 0.63 s per step on 2 idle cores).
    c.data.cache_examples = True
    # lr 1e-3, not the grounding test's 3e-3: every synthetic query names its object by colour, size and shape, and
    # experiments/grounding_lab/ measured that binding a named object is not learnt at 3e-3 (gap <= 0.014 in 720-2000
    # steps) but is at 1e-3 - 1e-4 (0.10-0.21 in 720 steps). On the demo data (RGB-only, batch 32) lr 3e-3 stays on the
    # answer-prior plateau (held-out CE 1.31); lr 1e-3 leaves it (CE 1.24 at 500 steps; 1.17 and gap +0.007 at step 500
    # of a 1500-step run). Batch 32 over 16: the same progress per sample, and both cost about the same per sample.
    c.optim.update(lr=1e-3, warmup_frac=0.05, clip_norm=1.0, weight_decay=0.0, b2=0.999)
    # Stage 1 moves the loss little while the LM is a frozen random init, so the time budget goes to stage 2. Its 10x
    # lr is the paper's multiplier on a fine-tuning lr (~1e-5); on this from-scratch 2e-3 it blew the depth tower's
    # features up from rms 0.7 to 88, so the demo's stage 1 trains the tower at the base lr.
    c.stage1.groups = (("depth_visual/.*", {"lr_mult": 1.0, "name": "depth_tower"}), ("(?!depth_visual/).*", None))
    # Step counts, not epochs: the budget is wall time whatever --scenes is.
    c.stage1.update(num_steps=40)
    c.stage2.update(num_steps=1300)
    # Stage 2 trains the towers, mergers and DeepStack mergers at 3x the base lr: from scratch, the image features
    # are what must be learnt first (data seed 0, 1000 steps: gap 0.037 -> 0.045, Acc2D 0.047 -> 0.061, MAE_Z 150 ->
    # 97 mm, DirPt 0.205 -> 0.224, every headline metric better; README).
    c.stage2.groups = (
        ("(depth_)?visual/.*", {"lr_mult": 3.0, "name": "towers"}),
        ("(?!(depth_)?visual/).*", {"lr_mult": 1.0, "name": "lm"}),
    )
    # eval_every: the demo's held-out learning curves (answer CE own / other image, token accuracy, feature rms).
    c.train.update(batch_size=32, grad_accum=1, logits_chunk=32, log_every=5, ckpt_every=100, keep=2, eval_every=100)
    c.train.vocab_rows = True
    return common.apply_variants(c, arg)
