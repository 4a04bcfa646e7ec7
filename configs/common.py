"""Pieces shared by the experiment configs: the base ConfigDict, the paper's ablations, `model_config_from`.

A config file defines `get_config(arg: str | None = None) -> ConfigDict` (big_vision style); `arg` is a comma-separated
list of ablation variants (`"rgb_only"`, `"xyz,shared"`). Sections:

  model   fields of `ModelConfig` to set (`vision`, `text`, `depth`, `runtime`, ...), on top of `hf_dir`'s config.json
          when that is set, else on top of `ModelConfig()` (which is Qwen3-VL-4B-Instruct).
  data    what the grain pipeline reads and how it pads.
  mesh    device mesh sizes (`data=-1` takes the devices left over by fsdp and tensor).
  optim   AdamW hyper-parameters shared by both stages.
  stage1, stage2
          parameter groups (regex → settings or None = frozen, see `sp_jax/train/optim.py`) and length of each stage.
  train   which stage runs, where stage 2's parameters come from, batch, logging, checkpoints.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import ml_collections

from sp_jax.models.config import DepthConfig, ModelConfig, RuntimeConfig, TextConfig, VisionConfig

# The paper's ablations (Tables 3-4) plus the two remaining depth switches, each as a ModelConfig.depth change.
VARIANTS: dict[str, dict[str, Any]] = {
    "rgb_only": {"input": "none"},
    "shared": {"tower": "shared"},
    "no_special_tokens": {"markers": "vision"},
    "depth3ch": {"input": "depth3ch"},
    "xyz": {"input": "xyz"},
    "no_depth_deepstack": {"deepstack": False},
    "aligned": {"positions": "aligned"},
}

# Stage 1 (paper §4.1): only the duplicated depth tower trains, at 10x the base learning rate; the rest is frozen.
STAGE1_DUAL = (("depth_visual/.*", {"lr_mult": 10.0, "name": "depth_tower"}), ("(?!depth_visual/).*", None))
# With a shared tower there is no separate depth tower: stage 1 adapts the one vision tower instead.
STAGE1_SHARED = (("visual/.*", {"lr_mult": 10.0, "name": "vision_tower"}), ("(?!visual/).*", None))
# Stage 2: everything at the base learning rate, cosine decay.
STAGE2 = ((".*", {"lr_mult": 1.0, "name": "all"}),)


def tiny_model(
    width: int = 32, vision_layers: int = 2, text_layers: int = 2, deepstack: tuple[int, ...] = (0,)
) -> dict[str, dict[str, Any]]:
    """The one family of small Qwen3-VL shapes (the `vision` / `text` sections of `ModelConfig`), for the tests
    (`mini.py`, tests/hf_reference.py), the CPU demo (`demo.py`, width 64) and the benches' smoke size.

    Vision: D = width, 2 heads, MLP 2D, output 2D, a (width/4)² position table. Text: H = 2·width, MLP 4·width,
    4 query / 2 KV heads of width/2, M-RoPE sections (T, H, W) = (width/8, width/16, width/16).
    """
    if width % 16:
        raise ValueError(f"tiny_model: width {width} must be a multiple of 16 (the M-RoPE sections)")
    vision = {
        "depth": vision_layers,
        "hidden_size": width,
        "num_heads": 2,
        "intermediate_size": 2 * width,
        "out_hidden_size": 2 * width,
        "num_position_embeddings": (width // 4) ** 2,
        "deepstack_visual_indexes": tuple(deepstack),
    }
    text = {
        "hidden_size": 2 * width,
        "intermediate_size": 4 * width,
        "num_hidden_layers": text_layers,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "head_dim": width // 2,
        "mrope_section": (width // 8, width // 16, width // 16),
    }
    return {"vision": vision, "text": text}


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.model = ml_collections.ConfigDict(
        {
            "hf_dir": "",  # a Qwen3-VL / SpatialPoint HF folder whose config.json is the starting point
            "init": "",  # HF folder to import weights from (empty: random init); stage 2 uses train.init_from
            "vision": {},
            "text": {},
            "depth": dataclasses.asdict(DepthConfig()),
            "runtime": dataclasses.asdict(RuntimeConfig()),
            # None keeps the base config's value (4B: tied; an hf_dir's config.json: whatever it says)
            "tie_word_embeddings": ml_collections.config_dict.placeholder(bool),
        }
    )
    c.data = ml_collections.ConfigDict(
        {
            "path": "",  # data set folder (TFDS ArrayRecord, written by `sp-jax data`)
            "split": "train",
            "seq_len": 512,  # static token length per row; a longer sample is an error, never truncated
            "max_answer_tokens": 64,  # longest answer a sample may supervise (and eval may generate), in tokens
            "image_size": 256,  # fixed square side in pixels; 0 = native resolution (Qwen's smart-resize)
            "min_pixels": 65536,  # native resolution: image area bounds (the Qwen3-VL-4B preprocessor's)
            "max_pixels": 16777216,
            "packing": False,  # several whole samples per row of seq_len tokens (docs/architecture.md)
            "patches_per_row": 0,  # packing: patch budget of each row, per tower (a multiple of merge_size²)
            "packing_bins": 0,  # packing: open rows first fit picks from (0 = 4 x the global micro-batch)
            "shuffle_seed": 0,
            "num_workers": 0,
            "prefetch": 2,  # batches processed ahead of the step by background threads (each one held in memory)
            "cache_examples": False,  # keep each processed example in memory after its first epoch (RAM: all of them)
        }
    )
    c.mesh = ml_collections.ConfigDict({"data": -1, "fsdp": 1, "tensor": 1})
    c.optim = ml_collections.ConfigDict(
        {
            # The paper does not state its base learning rate or AdamW settings; these are common Qwen-VL SFT values.
            "lr": 1e-5,
            "warmup_frac": 0.03,
            "end_lr_frac": 0.0,
            "b1": 0.9,
            "b2": 0.999,
            "eps": 1e-8,
            "weight_decay": 0.0,
            "clip_norm": 1.0,
        }
    )
    c.stage1 = ml_collections.ConfigDict({"groups": STAGE1_DUAL, "num_steps": -1, "epochs": 1.0})
    c.stage2 = ml_collections.ConfigDict({"groups": STAGE2, "num_steps": -1, "epochs": 1.0})
    c.train = ml_collections.ConfigDict(
        {
            "stage": 1,
            "init_from": "",  # stage 2: a stage-1 workdir; only its parameters are taken (fresh optimiser)
            "batch_size": 8,  # global rows per optimiser step (micro-batch x grad_accum); packed rows hold several
            "grad_accum": 1,
            "logits_chunk": 64,  # LM-head rows computed at once per batch shard (memory: chunk x vocab floats)
            "seed": 0,
            "log_every": 10,
            "ckpt_every": 500,
            "keep": 3,
            "async_checkpoint": True,
            "eval_every": 0,  # 0 = no periodic bench evaluation
            "eval_bench": "",
            "peak_flops": 0.0,  # per device, for MFU; 0 = look the device up (or measure it on CPU)
            # True: the LM-head rows of token ids the training data contains train on their own; all others are tied
            # to one shared row (the exact full-vocabulary loss of that model, at N + 1 instead of V head rows).
            "vocab_rows": False,
        }
    )
    return c


def apply_variants(c: ml_collections.ConfigDict, arg: str | None) -> ml_collections.ConfigDict:
    """Apply a comma-separated list of `VARIANTS` to `c.model.depth` (and stage 1's groups for a shared tower)."""
    for name in filter(None, (arg or "").split(",")):
        if name not in VARIANTS:
            raise ValueError(f"unknown config variant {name!r}; expected some of {sorted(VARIANTS)}")
        c.model.depth.update(VARIANTS[name])
    if c.model.depth.tower == "shared":
        c.stage1.groups = STAGE1_SHARED
    return c


def model_config_from(c: ml_collections.ConfigDict) -> ModelConfig:
    """The `ModelConfig` a config describes: `model.hf_dir`'s config.json (or 4B defaults) with `model.*` applied."""
    m = c.model
    base = ModelConfig.from_json(m.hf_dir) if m.hf_dir else ModelConfig()
    sections = {"vision": VisionConfig, "text": TextConfig, "depth": DepthConfig, "runtime": RuntimeConfig}
    changes: dict[str, Any] = {}
    for key, cls in sections.items():
        fields = {f.name for f in dataclasses.fields(cls)}
        given = dict(m[key])
        unknown = set(given) - fields
        if unknown:
            raise ValueError(
                f"config.model.{key}: unknown field(s) {sorted(unknown)}; expected some of {sorted(fields)}"
            )
        # ConfigDict turns tuples into lists on the command line; the dataclasses hash tuples.
        changes[key] = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
    if m.tie_word_embeddings is not None:
        changes["tie_word_embeddings"] = m.tie_word_embeddings
    return base.replace(**changes)
