"""Shared test helper: tiny random HF Qwen3-VL models as the numerical reference.

`tiny_config()` is a `ModelConfig` small enough for 2 CPU cores; `tiny_hf_model(config)` builds the matching
`transformers.Qwen3VLForConditionalGeneration` in fp32 with eager attention and EVERY parameter randomised (weights,
biases, norm scales, embeddings), so a parity test cannot pass by accident on default-initialised ones or zeros.
`hf_vision_to_params` maps the HF vision tower onto the `visual/` subtree of docs/architecture.md (test-only; the real
loader lives in `sp_jax/hf/`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import transformers

from sp_jax.configs.common import tiny_model
from sp_jax.models.config import ModelConfig

# Small ids for the special tokens so the tiny vocabulary can hold them.
_TINY_TOKEN_IDS = dict(image_token_id=500, video_token_id=501, vision_start_token_id=502, vision_end_token_id=503)


def tiny_config(**overrides: Any) -> ModelConfig:
    """A tiny Qwen3-VL config (vision D=32, 3 blocks, DeepStack after blocks 0 and 2; text H=64, 3 layers, GQA 4/2).

    `overrides` go through `ModelConfig.replace`, so nested dicts work: `tiny_config(vision={"depth": 4})`.
    """
    # An 8x8 learned position grid: images both smaller and larger than it get resampled.
    shapes = tiny_model(width=32, vision_layers=3, text_layers=3, deepstack=(0, 2))
    shapes["text"] |= dict(vocab_size=512, max_position_embeddings=4096, bos_token_id=504, eos_token_id=505)
    config = ModelConfig().replace(
        **shapes, depth=dict(start_token_id=506, end_token_id=507, pad_token_id=508), **_TINY_TOKEN_IDS
    )
    return config.replace(**overrides)


def tiny_hf_model(config: ModelConfig, seed: int = 0) -> transformers.Qwen3VLForConditionalGeneration:
    """The HF model for `config` (fp32, eager attention, eval mode) with every parameter drawn at random.

    Matrices ~ N(0, 1/fan_in), biases ~ N(0, 0.1^2), norm scales ~ U(0.5, 1.5), embeddings ~ N(0, 1).
    """
    hf_config = transformers.Qwen3VLConfig(**config.to_hf_dict())
    hf_config._attn_implementation = "eager"
    hf_config.vision_config._attn_implementation = "eager"
    hf_config.text_config._attn_implementation = "eager"
    torch.manual_seed(seed)
    model = transformers.Qwen3VLForConditionalGeneration(hf_config).float().eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():  # tied weights appear once
            if "norm" in name and name.endswith("weight"):
                p.copy_(torch.rand(p.shape, generator=gen) + 0.5)
            elif name.endswith("bias"):
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
            elif "embed_tokens" in name or "pos_embed" in name:
                p.copy_(torch.randn(p.shape, generator=gen))
            else:
                fan_in = math.prod(p.shape[1:])
                p.copy_(torch.randn(p.shape, generator=gen) / math.sqrt(fan_in))
    return model


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().float().numpy().copy()


def _merger_params(sd: dict[str, torch.Tensor], prefix: str) -> dict[str, Any]:
    return {
        "norm": {"scale": _np(sd[f"{prefix}.norm.weight"]), "bias": _np(sd[f"{prefix}.norm.bias"])},
        "fc1": {"kernel": _np(sd[f"{prefix}.linear_fc1.weight"]).T, "bias": _np(sd[f"{prefix}.linear_fc1.bias"])},
        "fc2": {"kernel": _np(sd[f"{prefix}.linear_fc2.weight"]).T, "bias": _np(sd[f"{prefix}.linear_fc2.bias"])},
    }


def _stack(trees: list[dict[str, Any]]) -> dict[str, Any]:
    if isinstance(trees[0], dict):
        return {k: _stack([t[k] for t in trees]) for k in trees[0]}
    return np.stack(trees)


def hf_vision_to_params(
    hf_model: transformers.Qwen3VLForConditionalGeneration, config: ModelConfig, prefix: str = "model.visual"
) -> dict[str, Any]:
    """HF `model.visual.*` → the `visual/` subtree of docs/architecture.md (numpy fp32, Linear weights transposed)."""
    v = config.vision
    d, nv, dv = v.hidden_size, v.num_heads, v.head_dim
    sd = {k[len(prefix) + 1 :]: t for k, t in hf_model.state_dict().items() if k.startswith(prefix + ".")}

    def block(i: int) -> dict[str, Any]:
        b = f"blocks.{i}"
        return {
            "norm1": {"scale": _np(sd[f"{b}.norm1.weight"]), "bias": _np(sd[f"{b}.norm1.bias"])},
            "norm2": {"scale": _np(sd[f"{b}.norm2.weight"]), "bias": _np(sd[f"{b}.norm2.bias"])},
            "attn": {
                "qkv": {
                    "kernel": _np(sd[f"{b}.attn.qkv.weight"]).T.reshape(d, 3, nv, dv),
                    "bias": _np(sd[f"{b}.attn.qkv.bias"]).reshape(3, nv, dv),
                },
                "proj": {
                    "kernel": _np(sd[f"{b}.attn.proj.weight"]).T.reshape(nv, dv, d),
                    "bias": _np(sd[f"{b}.attn.proj.bias"]),
                },
            },
            "mlp": {
                "fc1": {"kernel": _np(sd[f"{b}.mlp.linear_fc1.weight"]).T, "bias": _np(sd[f"{b}.mlp.linear_fc1.bias"])},
                "fc2": {"kernel": _np(sd[f"{b}.mlp.linear_fc2.weight"]).T, "bias": _np(sd[f"{b}.mlp.linear_fc2.bias"])},
            },
        }

    k = len(v.deepstack_visual_indexes)
    return {
        "patch_embed": {
            "kernel": _np(sd["patch_embed.proj.weight"]).reshape(d, v.patch_dim).T,
            "bias": _np(sd["patch_embed.proj.bias"]),
        },
        "pos_embed": {"embedding": _np(sd["pos_embed.weight"])},
        "blocks": _stack([block(i) for i in range(v.depth)]),
        "merger": _merger_params(sd, "merger"),
        "deepstack_mergers": _stack([_merger_params(sd, f"deepstack_merger_list.{j}") for j in range(k)]),
    }


def hf_vision_forward(
    hf_model: transformers.Qwen3VLForConditionalGeneration, pixel_values: np.ndarray, grid_thw: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """HF `model.model.visual` → (last hidden state [N, D], merged [N/4, O], DeepStack features K x [N/4, O])."""
    with torch.no_grad():
        out = hf_model.model.visual(torch.from_numpy(pixel_values), grid_thw=torch.from_numpy(grid_thw))
    return _np(out.last_hidden_state), _np(out.pooler_output), [_np(f) for f in out.deepstack_features]
