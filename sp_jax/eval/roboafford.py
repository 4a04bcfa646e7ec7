"""`sp-jax bench roboafford --src DIR --out DIR [--depth DIR | --depth-model DIR]`: RoboAfford-Eval -> a touchable
bench (`DIR/bench.jsonl`).

Follows the benchmark's PROVENANCE.md: 338 queries in three categories (object affordance -> OAP, object reference
-> OAR, spatial affordance -> SAL); the ground truth is the `mask` (the `answer` outlines are never scored); a mask
pixel is valid when value / 255 > 0.5 (spatial masks are lossy JPEGs, so the threshold matters). Masks are written
thresholded as {0, 255} PNGs and images copied, so the output folder is a self-contained bench. Every query is scored
by the official pixel rule (`"pixel_rule": "roboafford"`, docs/evaluation.md). The benchmark ships no depth: there is
no reference depth (`depth_ref: null`, only Acc2D is scored), and a depth model's input depth comes from `--depth DIR`
(16-bit PNG in mm per image name, `DIR/<image stem>.png`) or is estimated with `--depth-model DIR` (a metric
depth-estimation model, `sp_jax.depth_estimation`); either is written to `out/depth/` and named by each line's
`"depth"` field. The question keeps the instruction and drops the benchmark's answer-format sentence (it asks for
normalised 2-tuples; our models answer in the (u, v, Z) format of docs/data_formats.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from sp_jax.depth_estimation import DepthEstimator
from sp_jax.eval import bench as bench_lib

CATEGORIES = {"object affordance": "OAP", "object reference": "OAR", "spatial affordance": "SAL"}
ANNOTATIONS = "annotations_normxy.json"
FORMAT_SENTENCE = " Your answer should be formatted"  # start of the benchmark's answer-format instructions


def official_mask(path: str | Path) -> np.ndarray:
    """bool `[H, W]`: value / 255 > 0.5 of the mask's first channel (the official rule, for PNG and JPG alike)."""
    with Image.open(path) as im:
        values = np.asarray(im, dtype=np.float64) / 255.0
    return (values[..., 0] if values.ndim > 2 else values) > 0.5


def instruction(question: str) -> str:
    """The question without the benchmark's answer-format sentence."""
    cut = question.find(FORMAT_SENTENCE)
    return (question if cut < 0 else question[:cut]).strip()


def _entry(src: Path, i: int, e: Any) -> tuple[str, Path, Path, str]:
    where = f"{src / ANNOTATIONS}[{i}]"
    if not isinstance(e, dict):
        raise bench_lib.BenchError(f"{where}: expected an object, got {type(e).__name__}")
    for field in ("category", "question", "img", "mask"):
        if not isinstance(e.get(field), str):
            raise bench_lib.BenchError(f"{where}: missing or non-string field {field!r}")
    if e["category"] not in CATEGORIES:
        raise bench_lib.BenchError(f"{where}: field 'category': unknown {e['category']!r}, expected {list(CATEGORIES)}")
    image, mask = src / "images" / e["img"], src / "masks" / e["mask"]
    for field, path in (("img", image), ("mask", mask)):
        if not path.is_file():
            raise bench_lib.BenchError(f"{where}: field {field!r}: file not found: {path}")
    return CATEGORIES[e["category"]], image, mask, e["question"]


def read_depth_png(path: Path, size: tuple[int, int]) -> np.ndarray:
    """uint16 `[H, W]` mm from a 16-bit single-channel PNG of the image's size; BenchError naming the file otherwise."""
    if not path.is_file():
        raise bench_lib.BenchError(f"--depth: {path}: not found (one 16-bit PNG in mm per image, named like it)")
    with Image.open(path) as im:
        mode, depth = im.mode, np.asarray(im)
    if depth.ndim != 2 or mode not in ("I;16", "I;16B", "I;16L", "I") or depth.min(initial=0) < 0:
        raise bench_lib.BenchError(f"--depth: {path}: expected a single-channel 16-bit PNG in mm, got mode {mode}")
    if depth.max(initial=0) > 65535:
        raise bench_lib.BenchError(f"--depth: {path}: values above 65535 mm")
    if depth.shape[::-1] != tuple(size):
        raise bench_lib.BenchError(
            f"--depth: {path} is {depth.shape[1]}x{depth.shape[0]}, the image is {size[0]}x{size[1]}"
        )
    return depth.astype(np.uint16)


def convert(
    src: str | Path,
    out: str | Path,
    depth_dir: str | Path | None = None,
    estimate_depth: Callable[[np.ndarray], np.ndarray] | None = None,
) -> list[bench_lib.Query]:
    """Writes `out/bench.jsonl`, `out/images/`, `out/masks/` (and `out/depth/` when depth maps come from `depth_dir`
    or `estimate_depth`, RGB uint8 [H, W, 3] -> uint16 mm [H, W]); returns the validated queries."""
    if depth_dir is not None and estimate_depth is not None:
        raise ValueError("give depth maps or a depth estimator, not both")
    src, out = Path(src), Path(out)
    ann_path = src / ANNOTATIONS
    if not ann_path.is_file():
        raise bench_lib.BenchError(f"{ann_path}: not found (is --src the roboafford_eval folder?)")
    entries = json.loads(ann_path.read_text())
    if not isinstance(entries, list):
        raise bench_lib.BenchError(f"{ann_path}: expected a JSON list of queries")
    with_depth = depth_dir is not None or estimate_depth is not None
    for folder in ("images", "masks") + (("depth",) if with_depth else ()):
        (out / folder).mkdir(parents=True, exist_ok=True)
    records, sizes = [], {}
    for i, e in enumerate(entries):
        category, image, mask_path, question = _entry(src, i, e)
        depth_name = f"depth/{image.stem}.png"
        if image.name not in sizes:
            with Image.open(image) as im:
                sizes[image.name] = im.size
                rgb = np.asarray(im.convert("RGB")) if estimate_depth is not None else None
            shutil.copyfile(image, out / "images" / image.name)
            if depth_dir is not None:
                depth = read_depth_png(Path(depth_dir) / f"{image.stem}.png", sizes[image.name])
                bench_lib.save_depth(out / depth_name, depth)
            elif estimate_depth is not None:
                bench_lib.save_depth(out / depth_name, estimate_depth(rgb))
        w, h = sizes[image.name]
        mask = official_mask(mask_path)
        if mask.shape != (h, w):
            raise bench_lib.BenchError(
                f"{ann_path}[{i}]: field 'mask': {mask_path} is {mask.shape[1]}x{mask.shape[0]}, image is {w}x{h}"
            )
        mask_name = Path(e["mask"]).stem + ".png"
        bench_lib.save_mask(out / "masks" / mask_name, mask)
        records.append(
            {
                "id": f"roboafford-{i:03d}",
                "kind": "touchable",
                "category": category,
                "image": f"images/{image.name}",
                "image_size": [w, h],
                "mask": f"masks/{mask_name}",
                "depth_ref": None,
                "pixel_rule": "roboafford",
                "question": instruction(question),
                "source_mask": e["mask"],
            }
            | ({"depth": depth_name} if with_depth else {})
        )
    return bench_lib.write_bench(out / "bench.jsonl", records)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sp-jax bench", description="convert a public benchmark to a bench file")
    sub = parser.add_subparsers(dest="benchmark", required=True)
    r = sub.add_parser("roboafford", help="RoboAfford-Eval (touchable points) -> DIR/bench.jsonl")
    r.add_argument("--src", required=True, type=Path, help="the roboafford_eval folder (images/, masks/, annotations)")
    r.add_argument("--out", required=True, type=Path)
    depth = r.add_mutually_exclusive_group()
    depth.add_argument("--depth", type=Path, help="folder of 16-bit depth PNGs in mm, DIR/<image stem>.png")
    depth.add_argument("--depth-model", type=Path, help="a metric depth-estimation model folder to estimate depth")
    args = parser.parse_args(argv)
    try:
        estimate = DepthEstimator(args.depth_model) if args.depth_model is not None else None
        queries = convert(args.src, args.out, args.depth, estimate)
    except (bench_lib.BenchError, ValueError) as e:
        print(f"sp-jax bench: {e}", file=sys.stderr)
        return 2
    counts = {c: sum(q.category == c for q in queries) for c in CATEGORIES.values()}
    print(
        f"wrote {args.out / 'bench.jsonl'}: {len(queries)} queries " + ", ".join(f"{c} {n}" for c, n in counts.items())
    )
    return 0
