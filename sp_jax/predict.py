"""`sp-jax predict`: one instruction on one RGB-D frame → the generated answer, its (u, v, Z) points and their
camera-frame XYZ in metres.

    sp-jax predict --model DIR --image RGB.png --depth DEPTH.png --depth-scale 0.2 \\
        --intrinsics 525,525,319.5,239.5 --instruction "Point to a free spot 10 cm left of the mug." \\
        [--json OUT.json] [--viz OUT.png] [--sample] [--max-new-tokens 128]

`--depth-scale` is millimetres per depth-PNG unit (1 for uint16 mm; 0.2 for TUM's 1/5000 m). The Python equivalent is
`Sampler.from_folder(DIR).predict(rgb, depth_mm, instruction, intrinsics)` (`sp_jax.sampler`; also
`hf.from_pretrained(DIR).predict`). The answer is parsed by `sp_jax.points.parse`, which never raises, so an answer
without a usable point is reported as such (`Prediction.points == []`, the reasons in `dropped`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from sp_jax import depth as depth_lib
from sp_jax import image_files
from sp_jax.errors import UserError
from sp_jax.points import Prediction
from sp_jax.sampler import DEFAULT_MAX_NEW_TOKENS, Sampler

# --- files -------------------------------------------------------------------------------------------------------


def load_rgb(path: str | Path) -> np.ndarray:
    """An image file → uint8 [H, W, 3] (alpha dropped, grayscale expanded)."""
    try:
        return image_files.read_rgb(path)
    except image_files.ImageFileError as e:
        raise UserError(f"--image: {e}") from e


def load_depth(path: str | Path) -> np.ndarray:
    """A single-channel 16-bit depth image → its integer values [H, W], unscaled (`--depth-scale` applies after;
    8-bit images are refused: they cannot hold millimetres; a map with almost no valid pixel warns)."""
    try:
        return image_files.read_depth(path, scale_hint="--depth-scale")
    except image_files.ImageFileError as e:
        raise UserError(f"--depth: {e}") from e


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
    # Sampler.predict names its Python arguments; on the command line the flags are the arguments.
    rename = {"depth_mm": "--depth", "depth_scale_mm": "--depth-scale", "intrinsics": "--intrinsics"}
    rename |= {"instruction": "--instruction", "max_new_tokens": "--max-new-tokens", "rgb": "--image"}
    try:
        # Inputs (and where the outputs go) first, so a bad flag fails before the (slow) model load.
        for flag, out in (("--json", args.json), ("--viz", args.viz)):
            if out is not None and not Path(out).absolute().parent.is_dir():
                raise ValueError(f"{flag}: folder {Path(out).absolute().parent} does not exist (create it first)")
        rgb = load_rgb(args.image)
        depth_mm = None
        if args.depth is not None:
            depth_mm = depth_lib.units_to_mm(load_depth(args.depth), args.depth_scale, "depth_mm")
        intrinsics = depth_lib.check_intrinsics(args.intrinsics, "intrinsics")
        sampler = Sampler.from_folder(args.model)  # with its folder's tokenizer and preprocessor config
        prediction = sampler.predict(
            rgb,
            depth_mm,
            args.instruction,
            intrinsics,
            max_new_tokens=args.max_new_tokens,
            do_sample=args.sample,
            seed=args.seed,
        )
    except ValueError as e:
        message = str(e)
        for name, flag in rename.items():
            if message.startswith(name + ":"):
                message = flag + message[len(name) :]
        raise UserError(message) from e
    print(prediction.summary())
    if args.json:
        Path(args.json).write_text(json.dumps(prediction.to_json(), indent=2) + "\n")
    if args.viz:
        draw(rgb, prediction, args.viz)
    return 0


if __name__ == "__main__":
    sys.exit(main())
