"""Model configuration: a frozen mirror of HF's `Qwen3VLConfig` plus SpatialPoint's depth switches.

`ModelConfig.from_hf_dict` reads an HF `config.json` (transformers 4.57 or 5.x spelling); `to_hf_dict` writes one
that stock transformers loads. Runtime choices that do not change the parameters (scan, remat, compute dtype) live in
`RuntimeConfig` so a checkpoint's layout never depends on them.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Literal, get_args

from sp_jax.errors import UserError
from sp_jax.tokenizer import DEPTH_TOKENS

SUPPORTED_MODEL_TYPES = ("qwen3_vl",)

DepthInput = Literal["none", "spatialbot", "depth3ch", "xyz"]
DepthTower = Literal["dual", "shared"]
DepthMarkers = Literal["special", "vision"]
DepthPositions = Literal["sequential", "aligned"]
RematPolicy = Literal["none", "full", "dots", "dots_with_no_batch_dims"]
VisionPositionInit = Literal["normal", "sincos"]


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    """`Qwen3VLVisionConfig`. Shapes: D = hidden_size, Iv = intermediate_size, O = out_hidden_size."""

    depth: int = 24
    hidden_size: int = 1024
    num_heads: int = 16
    intermediate_size: int = 4096
    out_hidden_size: int = 2560
    num_position_embeddings: int = 2304
    deepstack_visual_indexes: tuple[int, ...] = (5, 11, 17)
    patch_size: int = 16
    temporal_patch_size: int = 2
    spatial_merge_size: int = 2
    in_channels: int = 3
    rope_theta: float = 10000.0
    hidden_act: str = "gelu_pytorch_tanh"
    layer_norm_eps: float = 1e-6

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @property
    def patch_dim(self) -> int:
        """Length of one pixel_values row: C * Tp * p * p (1536 for Qwen3-VL)."""
        return self.in_channels * self.temporal_patch_size * self.patch_size**2

    @property
    def merge_unit(self) -> int:
        """Patches per merged (LLM) token: m * m."""
        return self.spatial_merge_size**2

    def __post_init__(self) -> None:
        if self.hidden_size % self.num_heads:
            raise UserError(
                f"vision_config: hidden_size {self.hidden_size} not divisible by num_heads {self.num_heads}"
            )
        ds = self.deepstack_visual_indexes
        if [i for i in ds if not 0 <= i < self.depth]:
            raise UserError(f"vision_config.deepstack_visual_indexes = {ds}: outside [0, depth={self.depth})")
        if list(ds) != sorted(set(ds)):
            raise UserError(f"vision_config.deepstack_visual_indexes = {ds}: must be strictly increasing")
        if self.head_dim % 4:
            raise UserError(f"vision head_dim = {self.head_dim}: the 2D rope needs a multiple of 4")
        if math.isqrt(self.num_position_embeddings) ** 2 != self.num_position_embeddings:
            raise UserError(f"vision_config.num_position_embeddings = {self.num_position_embeddings} is not a square")


@dataclasses.dataclass(frozen=True)
class TextConfig:
    """`Qwen3VLTextConfig`. Shapes: H = hidden_size, I = intermediate_size, nh/nkv heads, hd = head_dim."""

    vocab_size: int = 151936
    hidden_size: int = 2560
    intermediate_size: int = 9728
    num_hidden_layers: int = 36
    num_attention_heads: int = 32
    num_key_value_heads: int = 8
    head_dim: int = 128
    rms_norm_eps: float = 1e-6
    rope_theta: float = 5_000_000.0
    mrope_section: tuple[int, int, int] = (24, 20, 20)
    max_position_embeddings: int = 262144
    bos_token_id: int = 151643
    eos_token_id: int = 151645

    def __post_init__(self) -> None:
        if self.num_attention_heads % self.num_key_value_heads:
            raise UserError(
                f"text_config: num_attention_heads {self.num_attention_heads} not a multiple of "
                f"num_key_value_heads {self.num_key_value_heads}"
            )
        if sum(self.mrope_section) != self.head_dim // 2:
            raise UserError(
                f"text_config: mrope_section {self.mrope_section} must sum to head_dim/2 = {self.head_dim // 2}"
            )


@dataclasses.dataclass(frozen=True)
class DepthConfig:
    """SpatialPoint's switches (docs/spatialpoint.md). `input="none"` is plain Qwen3-VL (RGB only)."""

    input: DepthInput = "spatialbot"
    tower: DepthTower = "dual"
    markers: DepthMarkers = "special"
    deepstack: bool = True
    positions: DepthPositions = "sequential"
    start_token_id: int = DEPTH_TOKENS["<dpt_start>"]  # the ids `sp_jax.tokenizer` adds the depth tokens at
    end_token_id: int = DEPTH_TOKENS["<dpt_end>"]
    pad_token_id: int = DEPTH_TOKENS["<dpt_pad>"]

    def __post_init__(self) -> None:
        for field, allowed in (
            ("input", ("none", "spatialbot", "depth3ch", "xyz")),
            ("tower", ("dual", "shared")),
            ("markers", ("special", "vision")),
            ("positions", ("sequential", "aligned")),
        ):
            if getattr(self, field) not in allowed:
                raise UserError(f"depth.{field} = {getattr(self, field)!r}; expected one of {allowed}")

    @property
    def enabled(self) -> bool:
        return self.input != "none"


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """How the forward runs and how a from-scratch init draws; never changes the parameter tree."""

    scan_layers: bool = True
    remat_policy: RematPolicy = "none"
    dtype: str = "float32"  # compute dtype; parameters stay float32 (master weights)
    param_dtype: str = "float32"
    # Slots per block of the segment-aware attention (models/block_attention.py) in the vision tower and in the
    # decoder without a KV cache: blocks of different segments are skipped, so packed rows cost about their samples.
    attention_block: int = 64
    # The vision towers' position table at a random init: "normal" draws it from N(0, 0.02) as HF does; "sincos"
    # writes a 2D sine-cosine table (row, column) into it, so every patch starts knowing where it is (models/vision.py).
    # Loaded weights replace it either way.
    vision_position_init: VisionPositionInit = "normal"

    def __post_init__(self) -> None:
        if self.vision_position_init not in get_args(VisionPositionInit):
            raise UserError(
                f"runtime.vision_position_init = {self.vision_position_init!r}: "
                f"use one of {get_args(VisionPositionInit)}"
            )


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    vision: VisionConfig = VisionConfig()
    text: TextConfig = TextConfig()
    depth: DepthConfig = DepthConfig(input="none")
    runtime: RuntimeConfig = RuntimeConfig()
    tie_word_embeddings: bool = True
    image_token_id: int = 151655
    video_token_id: int = 151656
    vision_start_token_id: int = 151652
    vision_end_token_id: int = 151653

    def replace(self, **changes: Any) -> ModelConfig:
        """`dataclasses.replace` that also accepts nested dicts, e.g. `replace(depth={"input": "xyz"})`."""
        nested = {}
        for key, value in changes.items():
            if isinstance(value, dict):
                value = dataclasses.replace(getattr(self, key), **value)
            nested[key] = value
        return dataclasses.replace(self, **nested)

    # --- HF config.json --------------------------------------------------------------------------------------------

    @classmethod
    def from_hf_dict(cls, d: dict[str, Any], source: str = "config") -> ModelConfig:
        model_type = d.get("model_type")
        if model_type not in SUPPORTED_MODEL_TYPES:
            raise UserError(f"{source}: model_type {model_type!r} is not a Qwen3-VL config (expected 'qwen3_vl')")
        if "text_config" not in d or "vision_config" not in d:
            raise UserError(f"{source}: missing 'text_config' or 'vision_config'")
        t, v = d["text_config"], d["vision_config"]
        rope = t.get("rope_parameters") or t.get("rope_scaling") or {}
        rope_theta = rope.get("rope_theta", t.get("rope_theta", TextConfig.rope_theta))
        if rope.get("rope_type", "default") != "default":
            raise UserError(f"{source}: text rope_type {rope.get('rope_type')!r} is not supported (only 'default')")
        if rope and not rope.get("mrope_interleaved", True):
            raise UserError(f"{source}: mrope_interleaved=false is Qwen2-VL style and not supported")
        vrope = v.get("rope_parameters") or {}
        tie = bool(d.get("tie_word_embeddings", t.get("tie_word_embeddings", False)))

        def pick(cfg_cls, src: dict[str, Any]) -> dict[str, Any]:
            names = {f.name for f in dataclasses.fields(cfg_cls)}
            return {k: src[k] for k in names if k in src}

        vision = VisionConfig(
            **{
                **pick(VisionConfig, v),
                "deepstack_visual_indexes": tuple(v.get("deepstack_visual_indexes", ())),
                "rope_theta": float(vrope.get("rope_theta", VisionConfig.rope_theta)),
            }
        )
        eos = t.get("eos_token_id", TextConfig.eos_token_id)
        text = TextConfig(
            **{
                **pick(TextConfig, t),
                "rope_theta": float(rope_theta),
                "mrope_section": tuple(rope.get("mrope_section", TextConfig.mrope_section)),
                "eos_token_id": eos[0] if isinstance(eos, list) else eos,
                "head_dim": t.get("head_dim", t["hidden_size"] // t["num_attention_heads"]),
            }
        )
        depth = DepthConfig(**d["spatialpoint"]) if "spatialpoint" in d else DepthConfig(input="none")
        top = {
            k: d[k]
            for k in ("image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id")
            if k in d
        }
        return cls(vision=vision, text=text, depth=depth, tie_word_embeddings=tie, **top)

    @classmethod
    def from_json(cls, path: str | Path) -> ModelConfig:
        path = Path(path)
        if path.is_dir():
            path = path / "config.json"
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise UserError(f"{path}: cannot read config: {e}") from e
        return cls.from_hf_dict(d, source=str(path))

    def to_hf_dict(self) -> dict[str, Any]:
        """A `config.json` for transformers 5.x. The `spatialpoint` key is present only when depth is enabled."""
        v, t = self.vision, self.text
        vision = {
            f.name: getattr(v, f.name) for f in dataclasses.fields(v) if f.name not in ("rope_theta", "layer_norm_eps")
        }
        vision["deepstack_visual_indexes"] = list(v.deepstack_visual_indexes)
        vision["model_type"] = "qwen3_vl"
        text = {
            f.name: getattr(t, f.name) for f in dataclasses.fields(t) if f.name not in ("rope_theta", "mrope_section")
        }
        text.update(
            model_type="qwen3_vl_text",
            hidden_act="silu",
            attention_bias=False,
            attention_dropout=0.0,
            tie_word_embeddings=self.tie_word_embeddings,
            rope_parameters={
                "rope_type": "default",
                "rope_theta": t.rope_theta,
                "mrope_section": list(t.mrope_section),
                "mrope_interleaved": True,
            },
        )
        d: dict[str, Any] = {
            "architectures": ["Qwen3VLForConditionalGeneration"],
            "model_type": "qwen3_vl",
            "text_config": text,
            "vision_config": vision,
            "tie_word_embeddings": self.tie_word_embeddings,
            "image_token_id": self.image_token_id,
            "video_token_id": self.video_token_id,
            "vision_start_token_id": self.vision_start_token_id,
            "vision_end_token_id": self.vision_end_token_id,
        }
        if self.depth.enabled:
            # Stock transformers must not load a SpatialPoint folder as a plain Qwen3-VL (it would drop the depth
            # tower silently); `sp_jax.hf.torch_spatialpoint` provides this architecture.
            d["architectures"] = ["SpatialPointForConditionalGeneration"]
            d["spatialpoint"] = dataclasses.asdict(self.depth)
        return d
