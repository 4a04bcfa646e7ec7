"""Monocular metric depth for RGB-only sources (the paper lifts RoboAfford with estimated depth, §3.1).

`DepthEstimator(model_dir)` wraps a transformers depth-estimation model (`AutoModelForDepthEstimation`, e.g. the Depth
Anything V2 *metric* family) with its own preprocessing (`AutoImageProcessor` from the same folder) and its own
post-processing (`post_process_depth_estimation`, resized back to the input image). It turns an RGB image uint8
`[H, W, 3]` into depth uint16 millimetres `[H, W]` (0 = invalid), the project's depth format. `sp-jax bench roboafford
--depth-model DIR` and `sp-jax data build --source roboafford-json --depth-model DIR` use it when no depth maps are
given. Nothing is downloaded: `model_dir` is a local folder (`save_pretrained` output or a downloaded checkpoint).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sp_jax.errors import UserError

# Model types whose output is metric depth in metres. Depth Anything says so in its config (`depth_estimation_type`);
# relative-depth models (disparity up to scale, e.g. DPT/MiDaS, Depth Anything "relative") cannot give millimetres.
METRIC_MODEL_TYPES = ("zoedepth", "depth_pro", "prompt_depth_anything")


class DepthEstimationError(UserError):
    """A folder that is not a usable metric depth-estimation model; the message says what to supply instead."""


def is_metric(config: Any) -> bool:
    """Whether a transformers model config describes a metric (metres) depth model."""
    kind = getattr(config, "depth_estimation_type", None)
    return kind == "metric" if kind is not None else config.model_type in METRIC_MODEL_TYPES


class DepthEstimator:
    """RGB uint8 `[H, W, 3]` -> metric depth uint16 mm `[H, W]` with a local transformers depth-estimation model."""

    def __init__(self, model_dir: str | Path):
        # torch / transformers are heavy and only needed when depth is estimated, so they are imported here.
        import torch  # noqa: PLC0415
        from transformers import AutoConfig, AutoImageProcessor, AutoModelForDepthEstimation  # noqa: PLC0415

        folder = Path(model_dir)
        if not (folder / "config.json").is_file():
            raise DepthEstimationError(
                f"--depth-model {folder}: no config.json (a depth-estimation model folder, e.g. a downloaded "
                "Depth-Anything-V2-Metric checkpoint, is needed)"
            )
        config = AutoConfig.from_pretrained(str(folder))
        if not is_metric(config):
            raise DepthEstimationError(
                f"--depth-model {folder}: {config.model_type!r} predicts relative depth, not metric depth in metres; "
                "use a metric model (e.g. Depth-Anything-V2-Metric-*, ZoeDepth) or give depth maps (--depth DIR)"
            )
        self._torch = torch
        self.processor = AutoImageProcessor.from_pretrained(str(folder))
        self.model = AutoModelForDepthEstimation.from_pretrained(str(folder)).eval()

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """Depth uint16 mm `[H, W]` of `rgb` uint8 `[H, W, 3]`: metres x 1000, rounded; non-finite or <= 0 -> 0."""
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            got = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
            raise ValueError(f"rgb: expected a uint8 [H, W, 3] image, got {got}")
        h, w = rgb.shape[:2]
        inputs = self.processor(images=rgb, return_tensors="pt")
        with self._torch.no_grad():
            outputs = self.model(**inputs)
        [result] = self.processor.post_process_depth_estimation(outputs, target_sizes=[(h, w)])
        metres = result["predicted_depth"].float().numpy().astype(np.float64)
        mm = np.where(np.isfinite(metres) & (metres > 0), np.rint(metres * 1000.0), 0.0)
        return np.clip(mm, 0, np.iinfo(np.uint16).max).astype(np.uint16)
