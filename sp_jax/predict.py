"""`sp-jax predict`: one instruction on one RGB-D frame → the generated answer, its (u, v, Z) points and their
camera-frame XYZ in metres.

    sp-jax predict --model DIR --image RGB.png --depth DEPTH.png --depth-scale 0.2 \\
        --intrinsics 525,525,319.5,239.5 --instruction "Point to a free spot 10 cm left of the mug." \\
        [--json OUT.json] [--viz OUT.png] [--sample] [--max-new-tokens 128]

`--depth-scale` is millimetres per depth-PNG unit (1 for uint16 mm; 0.2 for TUM's 1/5000 m). The Python equivalent is
`predict(model, rgb, depth_mm, instruction, intrinsics)` with any object that has `.config` (`ModelConfig`) and an
HF-style `.generate(input_ids, attention_mask, pixel_values, image_grid_thw, depth_pixel_values, depth_grid_thw, ...)`
(`sp_jax.hf.from_pretrained`'s model). The answer is parsed by `sp_jax.points.parse`, which never raises, so an answer
without a usable point is reported as such (`Prediction.points == []`, the reasons in `dropped`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from sp_jax import depth as depth_lib
from sp_jax import generate as generate_lib
from sp_jax import hf
from sp_jax import points as points_lib
from sp_jax import tokenizer as tokenizer_lib
from sp_jax.input_pipeline.processor import Processor, processor_config_from_folder

DEFAULT_MAX_NEW_TOKENS = 128


@dataclasses.dataclass(frozen=True)
class Prediction:
    """One answer. `points[i]` is `(u, v, Z mm)` (Z None for a 2-tuple); `xyz_m[i]` its camera-frame point in metres
    (OpenCV axes; NaN where Z is missing); `dropped` the `(fragment, reason)` pairs the parser refused."""

    text: str
    points: list[points_lib.Point]
    xyz_m: np.ndarray  # [N, 3] float64
    dropped: list[tuple[str, str]]
    image_size: tuple[int, int]  # (W, H) of the input image

    def pixels(self) -> np.ndarray:
        """[N, 2] (x, y) pixel coordinates of the points in the input image."""
        if not self.points:
            return np.zeros((0, 2))
        uv = np.asarray([p[:2] for p in self.points], np.float64)
        return np.stack(points_lib.from_uv(uv[:, 0], uv[:, 1], *self.image_size), axis=-1)

    def to_json(self) -> dict[str, Any]:
        return {
            "text": self.text,
            "points": [list(p) for p in self.points],
            "xyz_m": [[None if math.isnan(c) else float(c) for c in row] for row in self.xyz_m],
            "dropped": [{"fragment": f, "reason": r} for f, r in self.dropped],
            "image_size": list(self.image_size),
        }

    def summary(self) -> str:
        lines = [f"answer: {self.text!r}"]
        if not self.points:
            lines.append("no parsable point in the answer")
        for i, (p, xyz) in enumerate(zip(self.points, self.xyz_m, strict=True)):
            where = "no Z (2-tuple)" if p[2] is None else f"XYZ = ({xyz[0]:+.3f}, {xyz[1]:+.3f}, {xyz[2]:.3f}) m"
            lines.append(f"point {i}: (u, v, Z) = {p}  ->  {where}")
        lines += [f"dropped {f!r}: {r}" for f, r in self.dropped]
        return "\n".join(lines)


def _depth_to_mm(depth: np.ndarray, depth_scale_mm: float, name: str) -> np.ndarray:
    """Depth in sensor units → uint16 mm. Scale 1 demands uint16 mm already; otherwise integer units × scale."""
    if not (isinstance(depth_scale_mm, int | float) and math.isfinite(depth_scale_mm) and depth_scale_mm > 0):
        raise ValueError(f"depth_scale_mm: must be a positive number of millimetres per unit, got {depth_scale_mm!r}")
    is_units = isinstance(depth, np.ndarray) and depth.ndim == 2 and np.issubdtype(depth.dtype, np.integer)
    if depth_scale_mm == 1 or not is_units or depth.min(initial=0) < 0:
        return depth_lib.check_depth_mm(depth, name)  # uint16 mm already, or an error naming what is wrong
    mm = np.rint(depth.astype(np.float64) * depth_scale_mm)
    if mm.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError(f"{name}: {mm.max():.0f} mm after depth_scale_mm={depth_scale_mm} does not fit uint16 mm")
    return mm.astype(np.uint16)


def predict(
    model: Any,
    rgb: np.ndarray,
    depth_mm: np.ndarray | None,
    instruction: str,
    intrinsics: Sequence[float],
    *,
    depth_scale_mm: float = 1.0,
    processor: Processor | None = None,
    max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS,
    do_sample: bool = False,
    seed: int = 0,
) -> Prediction:
    """Answer `instruction` on the frame `rgb` uint8 [H, W, 3] + `depth_mm` [H, W] (uint16 mm, or integer sensor
    units with `depth_scale_mm` mm per unit) seen by a camera with `intrinsics` (fx, fy, cx, cy) in pixels.

    Greedy by default; `do_sample=True` uses the paper's sampling (`sp_jax.generate.PAPER_SAMPLING`, seeded by
    `seed`). An RGB-only
    model (depth.input = "none") is given the RGB image only; the depth map is then optional (validated if given).
    `processor` defaults to `Processor(model.config)` (the packaged tokenizer and Qwen3-VL-4B preprocessing).
    Raises ValueError naming the argument for bad input; never for an answer without points.
    """
    config = model.config
    k = depth_lib.check_intrinsics(intrinsics, "intrinsics")
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        got = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise ValueError(f"rgb: expected a uint8 [H, W, 3] image, got {got}")
    if depth_mm is not None:
        depth_mm = _depth_to_mm(depth_mm, depth_scale_mm, "depth_mm")
        if depth_mm.shape != rgb.shape[:2]:
            raise ValueError(f"depth_mm: size {depth_mm.shape} (H, W) differs from the rgb image's {rgb.shape[:2]}")
    if config.depth.enabled and depth_mm is None:
        raise ValueError(f"depth_mm: required by this model (depth.input = {config.depth.input!r})")
    if max_new_tokens < 1:
        raise ValueError(f"max_new_tokens: must be >= 1, got {max_new_tokens}")
    processor = processor if processor is not None else Processor(config)
    example = processor(rgb, depth_mm if config.depth.enabled else None, instruction, intrinsics=k)

    inputs = {
        "input_ids": example["input_ids"][None],
        "attention_mask": np.ones((1, len(example["input_ids"])), np.int32),
        "pixel_values": example["rgb"]["pixel_values"],
        "image_grid_thw": example["rgb"]["grid_thw"],
    }
    if config.depth.enabled:
        inputs |= {
            "depth_pixel_values": example["depth"]["pixel_values"],
            "depth_grid_thw": example["depth"]["grid_thw"],
        }
    paper = generate_lib.PAPER_SAMPLING
    sampling = dict(temperature=paper.temperature, top_k=paper.top_k, top_p=paper.top_p) if do_sample else {}
    ids = model.generate(**inputs, max_new_tokens=max_new_tokens, do_sample=do_sample, seed=seed, **sampling)
    new = np.asarray(ids)[0, inputs["input_ids"].shape[1] :]
    text = processor.tokenizer.decode(new.tolist(), skip_special_tokens=True).strip()
    return answer_to_prediction(text, (rgb.shape[1], rgb.shape[0]), k)


def answer_to_prediction(text: str, image_size: tuple[int, int], intrinsics: Sequence[float]) -> Prediction:
    """Parse `text` and back-project its points for an image of `image_size` (W, H) with `intrinsics`."""
    parsed = points_lib.parse(text)
    xyz = np.full((len(parsed.points), 3), np.nan)
    with_z = [i for i, p in enumerate(parsed.points) if p[2] is not None]
    if with_z:
        xyz[with_z] = points_lib.to_camera([parsed.points[i] for i in with_z], image_size, intrinsics)
    return Prediction(text, parsed.points, xyz, parsed.dropped, tuple(image_size))


# --- files -------------------------------------------------------------------------------------------------------


def load_rgb(path: str | Path) -> np.ndarray:
    """An image file → uint8 [H, W, 3] (alpha dropped, grayscale expanded)."""
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except OSError as e:
        raise ValueError(f"--image: cannot read {path}: {e}") from e


def load_depth(path: str | Path) -> np.ndarray:
    """A single-channel depth image (16-bit or 8-bit PNG, ...) → its integer values [H, W], unscaled."""
    try:
        with Image.open(path) as im:
            if im.mode not in ("I;16", "I;16B", "I;16L", "I", "L"):
                raise ValueError(
                    f"--depth: {path} has image mode {im.mode!r}; expected a single-channel integer depth image "
                    "(e.g. a 16-bit PNG)"
                )
            values = np.asarray(im)
    except OSError as e:
        raise ValueError(f"--depth: cannot read {path}: {e}") from e
    if values.dtype == np.uint16:
        return values
    if values.min(initial=0) < 0 or values.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError(f"--depth: {path} values lie outside the uint16 range")
    return values.astype(np.uint16)


def load_processor(folder: str | Path, config: Any) -> Processor:
    """The processor of a model folder: its tokenizer and the preprocessing it was trained with
    (`processor_config_from_folder`), else the Qwen3-VL defaults."""
    folder = Path(folder)
    has_tokenizer = (folder / "tokenizer.json").is_file() or (folder / "tokenizer_config.json").is_file()
    tokenizer = tokenizer_lib.load_tokenizer(folder if has_tokenizer else None)
    return Processor(config, processor_config_from_folder(folder), tokenizer)


def draw(rgb: np.ndarray, prediction: Prediction, path: str | Path) -> None:
    """Save `rgb` with every point drawn as a ring and labelled with its index and Z."""
    image = Image.fromarray(rgb)
    canvas = ImageDraw.Draw(image)
    r = max(3, round(min(image.size) / 80))
    for i, ((x, y), p) in enumerate(zip(prediction.pixels(), prediction.points, strict=True)):
        canvas.ellipse([x - r, y - r, x + r, y + r], outline=(255, 255, 255), width=max(1, r // 2) + 2)
        canvas.ellipse([x - r, y - r, x + r, y + r], outline=(255, 0, 0), width=max(1, r // 2))
        label = f"{i}" if p[2] is None else f"{i}: {p[2]} mm"
        canvas.text((x + r + 2, y - r), label, fill=(255, 255, 0), stroke_width=1, stroke_fill=(0, 0, 0))
    image.save(path)


# --- CLI ---------------------------------------------------------------------------------------------------------


def _intrinsics_arg(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected fx,fy,cx,cy (4 comma-separated numbers), got {text!r}")
    return values


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sp-jax predict", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="HF (Qwen3-VL / SpatialPoint) or sp-jax model folder")
    p.add_argument("--image", required=True, help="RGB image file")
    p.add_argument("--depth", help="depth image (single channel, integer); required by depth models")
    p.add_argument("--depth-scale", type=float, default=1.0, help="millimetres per depth unit (default 1: uint16 mm)")
    p.add_argument("--intrinsics", required=True, type=_intrinsics_arg, help="fx,fy,cx,cy in pixels")
    p.add_argument("--instruction", required=True)
    p.add_argument("--max-new-tokens", type=int, default=DEFAULT_MAX_NEW_TOKENS)
    p.add_argument("--sample", action="store_true", help="the paper's sampling (T=0.1, top-k 50, top-p 0.9)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the prediction as JSON here")
    p.add_argument("--viz", help="write the image with the points drawn here (PNG)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    # predict() names its Python arguments; on the command line the flags are the arguments.
    rename = {"depth_mm": "--depth", "depth_scale_mm": "--depth-scale", "intrinsics": "--intrinsics"}
    rename |= {"instruction": "--instruction", "max_new_tokens": "--max-new-tokens", "rgb": "--image"}
    try:
        # Inputs first, so a bad flag fails before the (slow) model load.
        rgb = load_rgb(args.image)
        depth_mm = None if args.depth is None else _depth_to_mm(load_depth(args.depth), args.depth_scale, "depth_mm")
        intrinsics = depth_lib.check_intrinsics(args.intrinsics, "intrinsics")
        model = hf.from_pretrained(args.model)  # its folder's tokenizer and preprocessor config serve `predict`
        prediction = model.predict(
            rgb,
            depth_mm,
            args.instruction,
            intrinsics,
            max_new_tokens=args.max_new_tokens,
            do_sample=args.sample,
            seed=args.seed,
        )
    except (ValueError, FileNotFoundError) as e:
        message = str(e)
        for name, flag in rename.items():
            if message.startswith(name + ":"):
                message = flag + message[len(name) :]
        print(f"sp-jax predict: error: {message}", file=sys.stderr)
        return 2
    print(prediction.summary())
    if args.json:
        Path(args.json).write_text(json.dumps(prediction.to_json(), indent=2) + "\n")
    if args.viz:
        draw(rgb, prediction, args.viz)
    return 0


if __name__ == "__main__":
    sys.exit(main())
