"""PyTorch SpatialPoint: transformers' Qwen3-VL plus a depth tower, so an exported sp-jax checkpoint runs in PyTorch.

`SpatialPointForConditionalGeneration.from_pretrained(folder)` loads an `sp-jax convert --to hf` folder. What differs
from `Qwen3VLForConditionalGeneration` (everything else is inherited unchanged):

* `model.depth_visual`: a second `Qwen3VLVisionModel` (same config as `model.visual`, its own weights, created as a
  copy of the RGB tower). With `spatialpoint.tower = "shared"` there is none and `model.visual` encodes depth too.
* `forward(..., depth_pixel_values, depth_grid_thw)`: the depth tower's merged features replace the `<dpt_pad>`
  embeddings in order, like image features replace `<|image_pad|>`; with `spatialpoint.deepstack` its DeepStack
  features are added to the outputs of LM layers 0..K-1 at the depth positions, alongside the RGB ones.
* `get_rope_index`: M-RoPE positions with the depth token type, computed by the same numpy function as the sp-jax
  host pipeline (`input_pipeline.positions.rope_index`, sequential or aligned depth positions).

The `spatialpoint` dict of `config.json` (`models.config.DepthConfig`) drives all of it; without it the module is
plain Qwen3-VL. Importing this module needs torch and transformers, not jax.
"""

from __future__ import annotations

import functools
import operator
from typing import Any

import numpy as np
import torch
from torch import nn
from transformers import AutoModel
from transformers.models.qwen3_vl import modeling_qwen3_vl as hf

from sp_jax.input_pipeline.positions import rope_index, token_types
from sp_jax.models.config import ModelConfig

__all__ = ["SpatialPointForConditionalGeneration", "SpatialPointBaseModel"]

_DEPTH_INPUTS = ("depth_pixel_values", "depth_grid_thw")


def _numpy(t: torch.Tensor | None) -> np.ndarray | None:
    return None if t is None else t.detach().cpu().numpy()


class SpatialPointBaseModel(hf.Qwen3VLModel):
    """`Qwen3VLModel` with the depth tower, the depth-token merge and depth-aware M-RoPE (see the module docstring)."""

    def __init__(self, config: hf.Qwen3VLConfig):
        super().__init__(config)
        self.sp_config = ModelConfig.from_hf_dict(config.to_dict(), source="SpatialPointBaseModel config")
        depth = self.sp_config.depth
        if depth.enabled and depth.tower == "dual":
            self.depth_visual = AutoModel.from_config(config.vision_config)
            # The paper's depth backbone starts as a duplicate of the RGB backbone.
            self.depth_visual.load_state_dict(self.visual.state_dict())

    @property
    def depth_tower(self) -> hf.Qwen3VLVisionModel:
        return self.depth_visual if self.sp_config.depth.tower == "dual" else self.visual

    def get_depth_features(
        self, depth_pixel_values: torch.Tensor, depth_grid_thw: torch.Tensor, **kwargs: Any
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Depth tower on `depth_pixel_values` [Np, patch_dim] → (merged [Np/4, O], DeepStack K x [Np/4, O])."""
        if not self.sp_config.depth.enabled:
            raise ValueError("depth_pixel_values given, but the config has no spatialpoint depth input (input='none')")
        if depth_grid_thw is None:
            raise ValueError("depth_pixel_values given without depth_grid_thw")
        tower = self.depth_tower
        out = tower(depth_pixel_values.type(tower.dtype), grid_thw=depth_grid_thw, return_dict=True, **kwargs)
        return out.pooler_output, list(out.deepstack_features)

    def get_rope_index(
        self,
        input_ids: torch.LongTensor,
        mm_token_type_ids: torch.IntTensor | None = None,
        image_grid_thw: torch.LongTensor | None = None,
        video_grid_thw: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        depth_grid_thw: torch.LongTensor | None = None,
        **kwargs: Any,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Position ids [3, B, S] and rope deltas [B, 1], exactly as the sp-jax host pipeline computes them.

        Token types come from `input_ids` (`input_pipeline.positions.token_types`, which also types `<dpt_pad>`);
        `mm_token_type_ids` is accepted for the HF call signature: for images and videos the HF processor derives it
        from the same ids, and it knows nothing about depth.
        """
        del mm_token_type_ids, kwargs
        ids = _numpy(input_ids)
        positions, deltas = rope_index(
            ids,
            token_types(ids, self.sp_config),
            image_grid_thw=_numpy(image_grid_thw),
            video_grid_thw=_numpy(video_grid_thw),
            attention_mask=_numpy(attention_mask),
            spatial_merge_size=self.config.vision_config.spatial_merge_size,
            depth_grid_thw=_numpy(depth_grid_thw),
            depth_positions=self.sp_config.depth.positions,
        )
        device = input_ids.device
        return torch.from_numpy(positions).to(device, input_ids.dtype), torch.from_numpy(deltas).to(device, torch.long)

    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache: Any = None,
        inputs_embeds: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        pixel_values_videos: torch.Tensor | None = None,
        image_grid_thw: torch.LongTensor | None = None,
        video_grid_thw: torch.LongTensor | None = None,
        mm_token_type_ids: torch.IntTensor | None = None,
        mm_encoder_outputs: dict[str, Any] | None = None,
        depth_pixel_values: torch.Tensor | None = None,
        depth_grid_thw: torch.LongTensor | None = None,
        **kwargs: Any,
    ) -> hf.MultimodalBaseModelOutputWithPast:
        if (input_ids is None) ^ (inputs_embeds is not None):
            raise ValueError("You must specify exactly one of input_ids or inputs_embeds")
        if inputs_embeds is None:
            inputs_embeds = self.get_input_embeddings()(input_ids)

        encoded = dict(mm_encoder_outputs or {})
        if pixel_values is not None:
            encoded["image"] = self.get_image_features(pixel_values, image_grid_thw, return_dict=True, **kwargs)
        if pixel_values_videos is not None:
            encoded["video"] = self.get_video_features(pixel_values_videos, video_grid_thw, return_dict=True, **kwargs)

        # One (name, placeholder id, merged features [n, O], DeepStack features K x [n, O] or None) per modality.
        segments = []
        for name, token_id in (("image", self.config.image_token_id), ("video", self.config.video_token_id)):
            if (out := encoded.get(name)) is not None:
                segments.append(
                    (name, token_id, torch.cat(out.pooler_output), [torch.cat(f) for f in out.deepstack_features])
                )
        if depth_pixel_values is not None:
            merged, deepstack = self.get_depth_features(depth_pixel_values, depth_grid_thw, **kwargs)
            depth = self.sp_config.depth
            segments.append(("depth", depth.pad_token_id, merged, deepstack if depth.deepstack else None))
        if segments and input_ids is None:
            raise ValueError("SpatialPoint locates image/video/depth placeholders by input_ids; pass input_ids")

        stacked = []  # (mask, DeepStack features) of the modalities that add them
        for name, token_id, merged, deepstack in segments:
            mask = input_ids == token_id
            if int(mask.sum()) != merged.shape[0]:
                raise ValueError(
                    f"{name} features and {name} placeholder tokens do not match: "
                    f"tokens {int(mask.sum())}, features {merged.shape[0]}"
                )
            inputs_embeds = inputs_embeds.masked_scatter(mask[..., None], merged.to(inputs_embeds))
            if deepstack is not None:
                stacked.append((mask, deepstack))

        # DeepStack: every contributing modality adds its features at its own rows of one joint [n_visual, H].
        visual_pos_masks = deepstack_visual_embeds = None
        if stacked:
            visual_pos_masks = functools.reduce(operator.or_, [mask for mask, _ in stacked])
            deepstack_visual_embeds = []
            for layer in range(len(stacked[0][1])):
                joint = inputs_embeds.new_zeros(int(visual_pos_masks.sum()), inputs_embeds.shape[-1])
                for mask, feats in stacked:
                    joint[mask[visual_pos_masks]] = feats[layer].to(joint)
                deepstack_visual_embeds.append(joint)

        if position_ids is None:
            grids = (image_grid_thw, video_grid_thw, depth_grid_thw)
            prefill = cache is None or cache.get_seq_length() == 0
            if input_ids is not None and prefill and any(g is not None for g in grids):
                position_ids, self.rope_deltas = self.get_rope_index(
                    input_ids,
                    image_grid_thw=image_grid_thw,
                    video_grid_thw=video_grid_thw,
                    attention_mask=attention_mask,
                    depth_grid_thw=depth_grid_thw,
                )
            else:  # text only, or a decode step: text positions shifted by the cached rope deltas
                position_ids = self.compute_3d_position_ids(
                    input_ids=input_ids,
                    inputs_embeds=inputs_embeds,
                    attention_mask=attention_mask,
                    cache=cache,
                )

        outputs = self.language_model(
            input_ids=None,
            position_ids=position_ids,
            attention_mask=attention_mask,
            cache=cache,
            inputs_embeds=inputs_embeds,
            visual_pos_masks=visual_pos_masks,
            deepstack_visual_embeds=deepstack_visual_embeds,
            **kwargs,
        )
        return hf.MultimodalBaseModelOutputWithPast(
            **outputs, image_outputs=encoded.get("image"), video_outputs=encoded.get("video")
        )


class SpatialPointForConditionalGeneration(hf.Qwen3VLForConditionalGeneration):
    """`Qwen3VLForConditionalGeneration` on a `SpatialPointBaseModel`; `forward` / `generate` also take
    `depth_pixel_values` [Np, patch_dim] and `depth_grid_thw` [n, 3] (passed through to its `forward`).
    """

    def __init__(self, config: hf.Qwen3VLConfig):
        # Not super().__init__: that would first build a plain Qwen3VLModel only to replace it.
        hf.Qwen3VLPreTrainedModel.__init__(self, config)
        self.model = SpatialPointBaseModel(config)
        self.lm_head = nn.Linear(config.text_config.hidden_size, config.text_config.vocab_size, bias=False)
        self.post_init()

    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache: Any = None,
        inputs_embeds: torch.Tensor | None = None,
        labels: torch.LongTensor | None = None,
        pixel_values: torch.Tensor | None = None,
        pixel_values_videos: torch.Tensor | None = None,
        image_grid_thw: torch.LongTensor | None = None,
        video_grid_thw: torch.LongTensor | None = None,
        mm_token_type_ids: torch.IntTensor | None = None,
        logits_to_keep: int | torch.Tensor = 0,
        mm_encoder_outputs: dict[str, Any] | None = None,
        depth_pixel_values: torch.Tensor | None = None,
        depth_grid_thw: torch.LongTensor | None = None,
        **kwargs: Any,
    ) -> hf.MultimodalCausalLMOutputWithPast:
        # Spelled out (not **kwargs) so `generate` accepts the depth inputs as model inputs.
        return super().forward(
            input_ids=input_ids,
            attention_mask=attention_mask,
            position_ids=position_ids,
            cache=cache,
            inputs_embeds=inputs_embeds,
            labels=labels,
            pixel_values=pixel_values,
            pixel_values_videos=pixel_values_videos,
            image_grid_thw=image_grid_thw,
            video_grid_thw=video_grid_thw,
            mm_token_type_ids=mm_token_type_ids,
            logits_to_keep=logits_to_keep,
            mm_encoder_outputs=mm_encoder_outputs,
            depth_pixel_values=depth_pixel_values,
            depth_grid_thw=depth_grid_thw,
            **kwargs,
        )

    def _prepare_position_ids_for_generation(self, inputs_tensor: torch.Tensor, model_kwargs: dict[str, Any]):
        # Stock Qwen3-VL falls back to 1D text positions when `mm_token_type_ids` is missing; the types are a
        # function of the ids here (and the sp-jax processor does not produce them), so fill them in.
        ids = model_kwargs.get("input_ids", inputs_tensor)
        if model_kwargs.get("mm_token_type_ids") is None and ids.ndim == 2 and not ids.is_floating_point():
            types = token_types(_numpy(ids), self.model.sp_config)
            model_kwargs["mm_token_type_ids"] = torch.from_numpy(types).to(ids.device)
        return super()._prepare_position_ids_for_generation(inputs_tensor, model_kwargs)

    def prepare_inputs_for_generation(self, *args: Any, is_first_iteration: bool | None = False, **kwargs: Any):
        inputs = super().prepare_inputs_for_generation(*args, is_first_iteration=is_first_iteration, **kwargs)
        # Like pixel_values: the depth segment is encoded once, at prefill; decode steps only see new text tokens.
        if not is_first_iteration and kwargs.get("use_cache", True):
            for key in _DEPTH_INPUTS:
                inputs.pop(key, None)
        return inputs
