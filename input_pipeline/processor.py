"""Host-side preprocessing: RGB (+ depth) image, instruction, answer → model inputs (HF Qwen3-VL processor parity).

`Processor.__call__` turns one sample into an *example* (unpadded numpy arrays); `collate` pads examples to static
shapes and packs them into a `models.batch.Batch`. The grain pipeline and inference share both.

RGB follows HF's `Qwen2VLImageProcessorPil` with the Qwen3-VL-4B preprocessor config exactly: smart-resize (or a
fixed target size) with PIL bicubic on uint8, `x·(1/255)` in float64 → float32, `(x − mean)/std` in float32, then
merge-block-major patches with the still image duplicated over the temporal patch axis (docs/architecture.md).
Depth is resized with nearest neighbour to the RGB target size, encoded to 3 channels (docs/spatialpoint.md) and then
goes through the same normalisation and patchify.

The resize a model was trained with travels in its folder's `preprocessor_config.json`
(`ProcessorConfig.to_hf_preprocessor_config`), and every inference path reads it back with
`processor_config_from_folder`, so train and inference agree (docs/data_formats.md).

Tokens (docs/spatialpoint.md): the user turn of the Qwen3-VL chat template holds
`<|vision_start|><|image_pad|>×N<|vision_end|>`, then `<dpt_start><dpt_pad>×N<dpt_end>` (or the vision start/end
tokens with `depth.markers="vision"`), then the instruction. The answer is the assistant turn; the loss covers the
answer tokens and their `<|im_end|>`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from PIL import Image

from sp_jax import depth as depth_lib
from sp_jax import tokenizer as tokenizer_lib
from sp_jax.input_pipeline import positions as positions_lib
from sp_jax.models import vision_layout
from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig, VisionConfig

if TYPE_CHECKING:
    from transformers import PreTrainedTokenizerBase

IM_END = "<|im_end|>"


@dataclasses.dataclass(frozen=True)
class ProcessorConfig:
    """Host preprocessing choices. The defaults are the Qwen3-VL-4B `preprocessor_config.json`.

    image_size: fixed (H, W) target, each a multiple of patch_size·merge_size; None = Qwen's smart-resize between
      min_pixels and max_pixels (pixel-area bounds; the 4B file calls them size.shortest_edge / longest_edge).
    max_length: the longest allowed example (prompt + answer tokens); longer samples raise rather than truncate.
    """

    image_size: tuple[int, int] | None = None
    min_pixels: int = 65536
    max_pixels: int = 16777216
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    max_length: int = 4096
    depth_range_mm: tuple[float, float] = depth_lib.DEFAULT_DEPTH_RANGE_MM
    xyz_range_m: tuple[tuple[float, float], ...] = depth_lib.DEFAULT_XYZ_RANGE_M

    @classmethod
    def from_hf(cls, preprocessor_config: dict[str, Any], **overrides: Any) -> ProcessorConfig:
        """From an HF `preprocessor_config.json` dict (its size/mean/std and sp-jax's `fixed_size`), plus overrides."""
        size = preprocessor_config.get("size", {})
        fixed = preprocessor_config.get("fixed_size")
        fields = dict(
            image_size=None if fixed is None else _fixed_size(fixed),
            min_pixels=size.get("shortest_edge", preprocessor_config.get("min_pixels", cls.min_pixels)),
            max_pixels=size.get("longest_edge", preprocessor_config.get("max_pixels", cls.max_pixels)),
            image_mean=tuple(preprocessor_config.get("image_mean", cls.image_mean)),
            image_std=tuple(preprocessor_config.get("image_std", cls.image_std)),
        )
        return cls(**{**fields, **overrides})

    @classmethod
    def for_training(cls, data_config: Any) -> ProcessorConfig:
        """The preprocessing `config.data` trains with: its fixed `image_size` (int or (H, W)), or `image_size` 0 =
        native resolution (smart-resize between `min_pixels` and `max_pixels`); `max_length` = `seq_len`. The
        exported model folder records it, and the periodic evaluation during training uses it."""
        size = data_config.image_size
        if not size:
            bounds = {k: data_config[k] for k in ("min_pixels", "max_pixels") if k in data_config}
            return cls(image_size=None, max_length=data_config.seq_len, **bounds)
        size = (size, size) if isinstance(size, int) else tuple(size)
        return cls(image_size=size, max_length=data_config.seq_len)

    def to_hf_preprocessor_config(self, vision: VisionConfig) -> dict[str, Any]:
        """The HF `preprocessor_config.json` that records this preprocessing.

        Smart-resize: Qwen's `size.shortest_edge` / `size.longest_edge` (= min_pixels / max_pixels). A fixed size:
        `"fixed_size": [H, W]`, which sp-jax honours and HF ignores (unknown keys are kept as attributes and unused);
        both pixel bounds are pinned to H·W so that HF's smart-resize keeps the same area.
        """
        d = json.loads(tokenizer_lib.asset_path("preprocessor_config.json").read_text())
        lo, hi = (
            (self.image_size[0] * self.image_size[1],) * 2 if self.image_size else (self.min_pixels, self.max_pixels)
        )
        d.update(
            size={"longest_edge": hi, "shortest_edge": lo},
            patch_size=vision.patch_size,
            temporal_patch_size=vision.temporal_patch_size,
            merge_size=vision.spatial_merge_size,
            image_mean=list(self.image_mean),
            image_std=list(self.image_std),
        )
        if self.image_size is not None:
            d["fixed_size"] = list(self.image_size)
        return d


def _fixed_size(value: Any) -> tuple[int, int]:
    if not (isinstance(value, list | tuple) and len(value) == 2 and all(type(v) is int and v > 0 for v in value)):
        raise ValueError(f"preprocessor_config.json: fixed_size must be [H, W] positive integers, got {value!r}")
    return value[0], value[1]


def processor_config_from_folder(folder: str | Path, **overrides: Any) -> ProcessorConfig:
    """The preprocessing a model folder was trained with: its `preprocessor_config.json` (`fixed_size`, or Qwen's
    min/max pixels for smart-resize), else the Qwen3-VL-4B defaults. Every inference path builds its config here."""
    path = Path(folder) / "preprocessor_config.json"
    if not path.is_file():
        return ProcessorConfig(**overrides)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    return ProcessorConfig.from_hf(data, **overrides)


def smart_resize(height: int, width: int, factor: int, min_pixels: int, max_pixels: int) -> tuple[int, int]:
    """Qwen's target size: both sides multiples of `factor`, area within [min_pixels, max_pixels], aspect kept.

    Same arithmetic as HF `smart_resize` (Python `round`, i.e. half to even, then floor/ceil rescaling).
    """
    if min(height, width) <= 0:
        raise ValueError(f"rgb: image size {height}x{width} is empty")
    if max(height, width) / min(height, width) > 200:
        raise ValueError(f"rgb: aspect ratio of {height}x{width} exceeds 200")
    h, w = round(height / factor) * factor, round(width / factor) * factor
    if h * w > max_pixels:
        beta = math.sqrt(height * width / max_pixels)
        h = max(factor, math.floor(height / beta / factor) * factor)
        w = max(factor, math.floor(width / beta / factor) * factor)
    elif h * w < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h, w = math.ceil(height * beta / factor) * factor, math.ceil(width * beta / factor) * factor
    return h, w


def check_rgb(rgb: np.ndarray) -> np.ndarray:
    """`rgb` if it is a uint8 [H, W, 3] image, else a ValueError naming what it is."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        got = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise ValueError(f"rgb: expected a uint8 [H, W, 3] image, got {got}")
    return rgb


class Processor:
    """Sample → example for one model config. Build once; calls are pure (safe to pickle into grain workers)."""

    def __init__(
        self,
        model_config: ModelConfig,
        config: ProcessorConfig = ProcessorConfig(),
        tokenizer: PreTrainedTokenizerBase | None = None,
    ):
        self.model_config, self.config = model_config, config
        self.tokenizer = tokenizer if tokenizer is not None else tokenizer_lib.load_tokenizer()
        v = model_config.vision
        self.factor = v.patch_size * v.spatial_merge_size
        if config.image_size is not None and any(s <= 0 or s % self.factor for s in config.image_size):
            raise ValueError(f"image_size {config.image_size}: both sides must be positive multiples of {self.factor}")
        self.depth_enabled = model_config.depth.enabled
        self._check_token_ids()
        self.pad_id = self.tokenizer.pad_token_id
        self.im_end_id = self.tokenizer.convert_tokens_to_ids(IM_END)
        self._newline_ids = self.tokenizer("\n").input_ids
        self._special = tokenizer_lib.special_tokens(self.tokenizer)
        mean, std = np.asarray(config.image_mean, np.float32), np.asarray(config.image_std, np.float32)
        self._mean, self._std = mean.reshape(3, 1, 1), std.reshape(3, 1, 1)

    @classmethod
    def from_folder(cls, folder: str | Path, model_config: ModelConfig) -> Processor:
        """The processor of a model folder: its tokenizer and the preprocessing it was trained with
        (`processor_config_from_folder`), else the packaged Qwen3-VL ones."""
        folder = Path(folder)
        has_tokenizer = (folder / "tokenizer.json").is_file() or (folder / "tokenizer_config.json").is_file()
        tokenizer = tokenizer_lib.load_tokenizer(folder if has_tokenizer else None)
        return cls(model_config, processor_config_from_folder(folder), tokenizer)

    def _check_token_ids(self) -> None:
        """The model config's special ids must be the tokenizer's, or the model would read the wrong tokens."""
        c, d = self.model_config, self.model_config.depth
        want = {"<|image_pad|>": c.image_token_id, "<|vision_start|>": c.vision_start_token_id}
        want |= {"<|vision_end|>": c.vision_end_token_id}
        if self.depth_enabled:
            want |= {"<dpt_start>": d.start_token_id, "<dpt_end>": d.end_token_id, "<dpt_pad>": d.pad_token_id}
        got = {t: self.tokenizer.convert_tokens_to_ids(t) for t in want}
        if got != want:
            raise ValueError(f"tokenizer: special token ids {got} differ from the model config's {want}")

    # ------------------------------------------------------------------------------------------------------ images

    def target_size(self, height: int, width: int) -> tuple[int, int]:
        """(H', W') the images of an `height`×`width` sample are resized to."""
        if self.config.image_size is not None:
            return tuple(self.config.image_size)
        return smart_resize(height, width, self.factor, self.config.min_pixels, self.config.max_pixels)

    def patchify(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """uint8 [H', W', 3] at the target size → (pixel_values [H'/p·W'/p, 3·Tp·p·p] float32, grid_thw [1, 3]).

        Normalisation in HF's float path: float64 rescale, cast to float32, then (x − mean)/std in float32.
        """
        v = self.model_config.vision
        p, m, tp = v.patch_size, v.spatial_merge_size, v.temporal_patch_size
        x = (np.moveaxis(image, -1, 0).astype(np.float64) * (1 / 255)).astype(np.float32)
        x = (x - self._mean) / self._std
        c, h, w = x.shape
        gh, gw = h // p, w // p
        x = x.reshape(c, gh // m, m, p, gw // m, m, p).transpose(1, 4, 2, 5, 0, 3, 6)  # (bh, bw, m, m, C, p, p)
        x = np.broadcast_to(x[:, :, :, :, :, None], (*x.shape[:5], tp, p, p))  # still image: duplicate over time
        return x.reshape(gh * gw, c * tp * p * p), np.array([[1, gh, gw]], np.int64)

    def resize_rgb(self, rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """PIL bicubic on uint8, as HF's PIL backend (an image already at `size` is returned unchanged)."""
        if rgb.shape[:2] == tuple(size):
            return rgb
        return np.asarray(Image.fromarray(rgb).resize((size[1], size[0]), Image.Resampling.BICUBIC))

    def encode_depth(
        self, depth_mm: np.ndarray, size: tuple[int, int], intrinsics: Sequence[float] | None
    ) -> np.ndarray:
        """uint16 [H, W] → nearest-resized to `size` → uint8 [H', W', 3] with the configured encoding."""
        resized = depth_lib.resize_depth_nearest(depth_mm, size)
        if intrinsics is not None:
            intrinsics = depth_lib.scale_intrinsics(intrinsics, depth_mm.shape, size)
        c = self.config
        return depth_lib.encode(
            resized,
            self.model_config.depth.input,
            intrinsics=intrinsics,
            depth_range_mm=c.depth_range_mm,
            xyz_range_m=c.xyz_range_m,
        )

    # ------------------------------------------------------------------------------------------------------ tokens

    def _check_text(self, text: str, name: str) -> None:
        if not isinstance(text, str):
            raise ValueError(f"{name}: expected a string, got {type(text).__name__}")
        found = tokenizer_lib.find_special_tokens(text, self._special)
        if found:
            raise ValueError(f"{name}: contains special tokens {found}; they would break the prompt structure")

    def media_content(self) -> list[dict[str, str]]:
        """The user turn's chat-template content items of the image and, with depth, its depth segment (one
        placeholder each)."""
        content: list[dict[str, str]] = [{"type": "image"}]
        if self.depth_enabled:
            vision = self.model_config.depth.markers == "vision"
            start, end = ("<|vision_start|>", "<|vision_end|>") if vision else ("<dpt_start>", "<dpt_end>")
            content.append({"type": "text", "text": f"{start}<dpt_pad>{end}"})
        return content

    def prompt_text(self, instruction: str) -> str:
        """The chat-template user turn + generation prompt: the image (and depth), then the instruction."""
        content = [*self.media_content(), {"type": "text", "text": instruction}]
        messages = [{"role": "user", "content": content}]
        return self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)

    def supervised_tokens(self, answers: Sequence[str]) -> list[int]:
        """Per answer, the tokens its example supervises: the answer's tokens and its `<|im_end|>`."""
        return [len(ids) + 1 for ids in self.tokenizer(list(answers)).input_ids] if answers else []

    def text_token_ids(self, instructions: Sequence[str], answers: Sequence[str]) -> np.ndarray:
        """Sorted token ids [N] that examples of these instructions and answers contain, images aside (their
        placeholder ids and the pad id are included), without processing any image: the same tokenizer calls as
        `__call__`."""
        ids = {self.pad_id, self.im_end_id, self.model_config.image_token_id, *self._newline_ids}
        if self.depth_enabled:
            ids.add(self.model_config.depth.pad_token_id)
        for seq in self.tokenizer([self.prompt_text(q) for q in sorted(set(instructions))]).input_ids:
            ids.update(seq)
        for seq in self.tokenizer(sorted(set(answers))).input_ids if answers else []:
            ids.update(seq)
        return np.asarray(sorted(ids), np.int64)

    def _expand(self, ids: list[int], token_id: int, count: int) -> list[int]:
        """Replace the single placeholder `token_id` in `ids` by `count` copies (as HF's processor does in text)."""
        at = ids.index(token_id)
        return ids[:at] + [token_id] * count + ids[at + 1 :]

    # ----------------------------------------------------------------------------------------------------- example

    def __call__(
        self,
        rgb: np.ndarray,
        depth_mm: np.ndarray | None,
        instruction: str,
        answer: str | None = None,
        intrinsics: Sequence[float] | None = None,
    ) -> dict[str, Any]:
        """One sample → example dict (unpadded):

        input_ids [L] int32, positions [3, L] int32 (M-RoPE), targets [L] int32 (next token; pad id at the end),
        loss_mask [L] float32 (1 where the next token is an answer token or its `<|im_end|>`), rope_delta int,
        rgb = {pixel_values [N, 1536] float32, grid_thw [1, 3] int64}, and depth (same keys) when depth is enabled.
        Without `answer` the example is a generation prompt ending in `<|im_start|>assistant\\n`.
        `intrinsics` (fx, fy, cx, cy) of the input image are needed by the `xyz` depth encoding only.
        """
        rgb = check_rgb(rgb)
        self._check_text(instruction, "instruction")
        if answer is not None:
            self._check_text(answer, "answer")
        size = self.target_size(*rgb.shape[:2])
        pixels, grid = self.patchify(self.resize_rgb(rgb, size))
        example: dict[str, Any] = {"rgb": {"pixel_values": pixels, "grid_thw": grid}}
        m2 = self.model_config.vision.merge_unit
        n_tokens = int(grid.prod()) // m2
        if self.depth_enabled:
            if depth_mm is None:
                raise ValueError(f"depth_mm: required when depth.input = {self.model_config.depth.input!r}")
            depth_lib.check_depth_mm(depth_mm)
            if depth_mm.shape != rgb.shape[:2]:
                raise ValueError(f"depth_mm: size {depth_mm.shape} differs from the rgb image's {rgb.shape[:2]}")
            d_pixels, d_grid = self.patchify(self.encode_depth(depth_mm, size, intrinsics))
            example["depth"] = {"pixel_values": d_pixels, "grid_thw": d_grid}
        elif depth_mm is not None:
            raise ValueError("depth_mm: given, but the model config has depth.input = 'none' (RGB only)")

        ids = self.tokenizer(self.prompt_text(instruction)).input_ids
        ids = self._expand(ids, self.model_config.image_token_id, n_tokens)
        if self.depth_enabled:
            ids = self._expand(ids, self.model_config.depth.pad_token_id, n_tokens)
        n_prompt = len(ids)
        if answer is not None:
            ids = ids + self.tokenizer(answer).input_ids + [self.im_end_id] + self._newline_ids
        if len(ids) > self.config.max_length:
            what = "instruction + answer" if answer is not None else "instruction"
            raise ValueError(
                f"{what}: the example is {len(ids)} tokens ({n_tokens} image tokens per segment), over "
                f"max_length = {self.config.max_length}"
            )
        input_ids = np.asarray(ids, np.int32)
        types = positions_lib.token_types(input_ids[None], self.model_config)
        pos, delta = positions_lib.rope_index(
            input_ids[None],
            types,
            image_grid_thw=grid,
            spatial_merge_size=self.model_config.vision.spatial_merge_size,
            depth_grid_thw=example["depth"]["grid_thw"] if self.depth_enabled else None,
            depth_positions=self.model_config.depth.positions,
        )
        targets = np.append(input_ids[1:], self.pad_id).astype(np.int32)
        loss_mask = np.zeros(len(ids), np.float32)
        if answer is not None:
            # targets[t] = ids[t + 1]: supervise predicting answer[0] (from the prompt's last token) up to <|im_end|>.
            loss_mask[n_prompt - 1 : len(ids) - 1 - len(self._newline_ids)] = 1
        example.update(input_ids=input_ids, positions=pos[:, 0], targets=targets, loss_mask=loss_mask)
        example["rope_delta"] = int(delta[0, 0])
        return example


def _pack_images(
    examples: Sequence[dict[str, Any]],
    key: str,
    vision: VisionConfig,
    pad_patches_to: int | None,
    patches_per_row: int | None,
) -> dict[str, np.ndarray]:
    """The `key` images of the batch (`vision_layout.vision_inputs` + pixel_values): one patch sequence `[N, ...]`
    padded to `pad_patches_to`, or with `patches_per_row` each example's images in its own row `[B, P, ...]`."""
    if patches_per_row is not None:
        rows = [_pack_images([e], key, vision, patches_per_row, None) for e in examples]
        return {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    grids = np.concatenate([e[key]["grid_thw"] for e in examples])
    pixels = np.concatenate([e[key]["pixel_values"] for e in examples])
    return vision_layout.vision_inputs(grids, vision, pad_patches_to=pad_patches_to, pixel_values=pixels)


def collate(
    examples: Sequence[dict[str, Any]],
    vision_config: VisionConfig,
    pad_to_length: int | None = None,
    pad_patches_to: int | None = None,
    padding_side: Literal["right", "left"] = "right",
    pad_token_id: int = 151643,
    patches_per_row: int | None = None,
) -> Batch:
    """Examples → a `models.batch.Batch` (static shapes when both pad sizes are given).

    Text arrays are padded to `pad_to_length` (default: the longest example) on `padding_side` (left for
    generation, so every prompt ends at the last column); padding has attention_mask 0, positions 0, loss_mask 0 and
    targets `pad_token_id`. Images (and depth images) of all examples are packed into one patch sequence padded to
    `pad_patches_to` (default: no padding), or, with `patches_per_row`, into one row of that many patches per example
    (`[B, P, ...]`, the packed batches' layout: the vision inputs then split along the batch like the tokens, which
    training on several devices and processes needs; docs/architecture.md).
    """
    if not examples:
        raise ValueError("examples: empty batch")
    if padding_side not in ("right", "left"):
        raise ValueError(f"padding_side = {padding_side!r}; expected 'right' or 'left'")
    lengths = [len(e["input_ids"]) for e in examples]
    length = max(lengths) if pad_to_length is None else pad_to_length
    too_long = [i for i, n in enumerate(lengths) if n > length]
    if too_long:
        raise ValueError(
            f"pad_to_length = {length}: examples {too_long} are longer ({[lengths[i] for i in too_long]} tokens)"
        )
    has_depth = ["depth" in e for e in examples]
    if any(has_depth) != all(has_depth):
        raise ValueError(f"examples: depth present in some examples only ({has_depth})")
    b = len(examples)
    input_ids = np.full((b, length), pad_token_id, np.int32)
    attention_mask = np.zeros((b, length), np.int32)
    positions = np.zeros((3, b, length), np.int32)
    loss_mask = np.zeros((b, length), np.float32)
    targets = np.full((b, length), pad_token_id, np.int32)
    for i, (e, n) in enumerate(zip(examples, lengths, strict=True)):
        cols = slice(0, n) if padding_side == "right" else slice(length - n, length)
        input_ids[i, cols] = e["input_ids"]
        attention_mask[i, cols] = 1
        positions[:, i, cols] = e["positions"]
        loss_mask[i, cols] = e["loss_mask"]
        targets[i, cols] = e["targets"]
    images = lambda key: _pack_images(examples, key, vision_config, pad_patches_to, patches_per_row)
    return Batch(
        input_ids=input_ids,
        attention_mask=attention_mask,
        positions=positions,
        rgb=images("rgb"),
        depth=images("depth") if all(has_depth) else None,
        loss_mask=loss_mask,
        targets=targets,
        rope_deltas=np.asarray([[e["rope_delta"]] for e in examples], np.int32),
    )
