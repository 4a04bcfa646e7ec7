"""`sp-jax convert IN_DIR OUT_DIR --to hf|sp-jax`: between HF Qwen3-VL folders and sp-jax folders.

Formats (the input's is detected):
  * hf:     `config.json` + safetensors shards (+ index) + `generation_config.json`, as transformers writes them.
  * sp-jax: `config.json` (the same HF config) + `params/`, an orbax checkpoint of the canonical parameter tree
            (docs/architecture.md), restorable onto any mesh with target shardings.
OUT must be new, empty, or an earlier output of the same format (then `--overwrite` replaces it atomically); it is
never the input, a folder holding it, or a folder inside it, and a folder with anything else in it is refused, so a
convert never deletes what it did not write. Every other file of the input folder (tokenizer, chat template,
processor configs, `generation_config.json`) is copied to the output unchanged, so a round trip HF → sp-jax → HF gives
back the same folder. `--add-tokenizer` writes the packaged Qwen3-VL tokenizer and processor files when the input has
none. Tensors are converted one at a time; the output folder appears only once complete.

SpatialPoint from a plain Qwen3-VL: `--depth spatialbot|depth3ch|xyz` (with `--depth-tower`, `--depth-markers`,
`--depth-positions`, `--no-depth-deepstack`) writes a SpatialPoint model whose depth tower is a copy of the RGB tower
and whose `<dpt_start>`/`<dpt_end>`/`<dpt_pad>` embedding (and untied head) rows are the mean of the trained rows
(`models.model.spatialpoint_from_qwen3vl`; the vocabulary grows if it cannot hold the depth ids).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp

from sp_jax import files
from sp_jax.errors import UserError
from sp_jax.hf import checkpoint
from sp_jax.models.config import DepthConfig
from sp_jax.models.model import spatialpoint_from_qwen3vl

# Files each format writes itself; everything else in the input folder is carried over.
_OWN = re.compile(r"^(config\.json|params|model\.safetensors\.index\.json|.*\.safetensors)$")


def _size(text: str) -> int:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*([KMG]?)B?", text.strip().upper())
    if not m:
        raise argparse.ArgumentTypeError(f"--max-shard-size {text!r}: expected e.g. 5GB, 500MB, 200KB")
    return int(float(m.group(1)) * {"": 1, "K": 2**10, "M": 2**20, "G": 2**30}[m.group(2)])


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sp-jax convert", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("in_dir", type=Path, help="an HF Qwen3-VL folder or an sp-jax folder")
    p.add_argument("out_dir", type=Path, help="the folder to write: new, empty, or an earlier output (--overwrite)")
    p.add_argument("--to", required=True, choices=("hf", "sp-jax"), help="output format")
    p.add_argument("--overwrite", action="store_true", help="replace OUT when it holds an earlier output of --to")
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"), help="dtype of the written tensors")
    p.add_argument("--max-shard-size", type=_size, default="5GB", help="hf output: largest safetensors shard")
    p.add_argument("--add-tokenizer", action="store_true", help="write the packaged Qwen3-VL tokenizer/processor files")
    p.add_argument("--depth", choices=("spatialbot", "depth3ch", "xyz"), help="make SpatialPoint from a plain Qwen3-VL")
    p.add_argument("--depth-tower", choices=("dual", "shared"), default="dual", help="with --depth")
    p.add_argument("--depth-markers", choices=("special", "vision"), default="special", help="with --depth")
    p.add_argument("--depth-positions", choices=("sequential", "aligned"), default="sequential", help="with --depth")
    p.add_argument("--no-depth-deepstack", action="store_true", help="with --depth: no DeepStack from the depth tower")
    return p


def _depth_config(args: argparse.Namespace, parser: argparse.ArgumentParser) -> DepthConfig | None:
    switches = dict(
        tower=args.depth_tower,
        markers=args.depth_markers,
        positions=args.depth_positions,
        deepstack=not args.no_depth_deepstack,
    )
    if args.depth is None:
        if switches != dict(tower="dual", markers="special", positions="sequential", deepstack=True):
            parser.error("--depth-tower/--depth-markers/--depth-positions/--no-depth-deepstack need --depth")
        return None
    return DepthConfig(input=args.depth, **switches)


def _side_files(folder: Path, exclude: tuple[str, ...] = ()) -> list[Path]:
    return sorted(
        p for p in folder.iterdir() if not _OWN.match(p.name) and not p.name.startswith(".") and p.name not in exclude
    )


def convert(
    in_dir: Path,
    out_dir: Path,
    to: str,
    dtype: str = "float32",
    max_shard_bytes: int = 5 * 2**30,
    add_tokenizer: bool = False,
    depth: DepthConfig | None = None,
    overwrite: bool = False,
) -> Path:
    """Convert `in_dir` (either format) into `out_dir` in format `to` ('hf' or 'sp-jax'); with `depth`, a plain
    Qwen3-VL input becomes SpatialPoint with those switches. `out_dir` follows `files.check_output_folder`: new,
    empty, or (with `overwrite`) an earlier output of format `to`; never the input, a parent of it or inside it."""
    if not in_dir.is_dir():
        raise UserError(f"{in_dir}: not a folder")
    earlier = checkpoint.is_hf_folder if to == "hf" else checkpoint.is_sp_jax_folder
    files.check_output_folder(out_dir, "OUT", f"{to} model folder", earlier, overwrite, inputs=[in_dir])
    target = jnp.dtype(dtype)
    if checkpoint.is_sp_jax_folder(in_dir):
        config, params = checkpoint.load_sp_jax_folder(in_dir)
        params = jax.tree.map(lambda x: x.astype(target), params)
    else:
        config, params = checkpoint.load_hf_folder(in_dir, dtype=target)
    if depth is not None:
        config, params = spatialpoint_from_qwen3vl(config, params, depth)
    # The HF writer renders generation_config.json itself (from the input's, when there is one).
    gen_file = in_dir / "generation_config.json"
    side = _side_files(in_dir, exclude=("generation_config.json",) if to == "hf" else ())

    def write_extra(dst: Path) -> None:
        if add_tokenizer:
            from sp_jax import tokenizer

            tokenizer.save_tokenizer_files(dst)
        for f in side:
            (shutil.copytree if f.is_dir() else shutil.copyfile)(f, dst / f.name)

    if to == "hf":
        gen = json.loads(gen_file.read_text()) if gen_file.exists() else None
        return checkpoint.save_hf_folder(
            config, params, out_dir, max_shard_bytes, generation_config=gen, write_extra=write_extra
        )
    return checkpoint.save_sp_jax_folder(config, params, out_dir, write_extra=write_extra)


def main(argv: list[str]) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    depth = _depth_config(args, parser)
    out = convert(
        args.in_dir, args.out_dir, args.to, args.dtype, args.max_shard_size, args.add_tokenizer, depth, args.overwrite
    )
    print(f"wrote {args.to} folder {out}")
    return 0
