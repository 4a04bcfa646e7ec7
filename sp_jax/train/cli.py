"""`sp-jax train --config configs/X.py[:variant,...] --workdir DIR [--config.a.b=value ...]`.

The config file defines `get_config(arg)`; the text after `:` is passed as `arg` (big_vision style). Every
`--config.a.b=value` must name an existing key; values are parsed as Python literals and must keep the key's type
(strings may be given bare).
"""

from __future__ import annotations

import argparse
import ast
import functools
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ml_collections


def load_config_file(spec: str) -> ml_collections.ConfigDict:
    """`path/to/config.py[:arg]` → `get_config(arg)`."""
    path, _, arg = spec.partition(":")
    if not Path(path).is_file():
        raise FileNotFoundError(f"--config {path}: no such file")
    module_spec = importlib.util.spec_from_file_location(f"_sp_jax_config_{Path(path).stem}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"--config {path}: defines no get_config(arg)")
    return module.get_config(arg or None)


def _parse_value(raw: str, current: object) -> object:
    if isinstance(current, str):
        return raw
    if isinstance(current, bool) and raw.lower() in ("true", "false"):
        return raw.lower() == "true"
    try:
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return raw  # a bare string; the type check below rejects it for non-string keys


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[str]) -> ml_collections.ConfigDict:
    """Apply `config.a.b=value` strings (without the leading `--`). Unknown keys and wrong types raise ValueError."""
    for item in overrides:
        key, eq, raw = item.partition("=")
        if not eq or not key.startswith("config."):
            raise ValueError(f"--{item}: expected --config.<key>=<value>")
        *parents, leaf = key.removeprefix("config.").split(".")
        section = config
        for i, name in enumerate(parents):
            if not isinstance(section, ml_collections.ConfigDict) or name not in section:
                raise ValueError(f"--{key}: unknown config key {'.'.join(['config', *parents[: i + 1]])!r}")
            section = section[name]
        if not isinstance(section, ml_collections.ConfigDict) or leaf not in section:
            known = sorted(section.keys()) if isinstance(section, ml_collections.ConfigDict) else []
            raise ValueError(f"--{key}: unknown config key {key!r}; that section has {known}")
        current = section[leaf]
        if isinstance(current, ml_collections.ConfigDict):
            raise ValueError(f"--{key}: is a section, not a value; set one of {sorted(current.keys())}")
        value = _parse_value(raw, current)
        try:
            section[leaf] = value
        except TypeError as e:
            raise ValueError(f"--{key}={raw}: {e}") from e
    return config


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sp-jax train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="config file, optionally :variant (e.g. configs/mini.py:xyz)")
    parser.add_argument("--workdir", required=True, help="checkpoints, metrics.jsonl, TensorBoard events")
    args, rest = parser.parse_known_args(argv)
    bad = [a for a in rest if not a.startswith("--config.")]
    if bad:
        parser.error(f"unrecognised arguments: {' '.join(bad)}")
    try:
        config = apply_overrides(load_config_file(args.config), [a.removeprefix("--") for a in rest])
    except (ValueError, FileNotFoundError) as e:
        print(f"sp-jax train: {e}", file=sys.stderr)
        return 2
    from sp_jax.train.trainer import train  # noqa: PLC0415  (jax import only once the arguments are valid)

    hooks = []
    if config.train.eval_every and config.train.eval_bench:
        from sp_jax.configs.common import model_config_from  # noqa: PLC0415
        from sp_jax.eval.run import periodic_eval_hook  # noqa: PLC0415

        hooks.append(periodic_eval_hook(config, model_config_from(config), args.workdir))
    result = train(config, args.workdir, hooks=hooks)
    if result.preempted:
        print(f"stage {config.train.stage} stopped at step {int(result.state.step)} (SIGTERM); saved, rerun to resume")
        return 143
    last = result.history[-1] if result.history else {}
    print(
        f"stage {config.train.stage} done at step {int(result.state.step)}: loss {last.get('loss', float('nan')):.6f}"
    )
    model_dir = export_model(config, result.state.params, Path(args.workdir) / "model")
    print(f"model: {model_dir} (an sp-jax folder: `sp-jax convert {model_dir} OUT --to hf`, `sp-jax predict`)")
    return 0


def export_model(config: ml_collections.ConfigDict, params: Any, path: Path) -> Path:
    """The finished stage's parameters as an sp-jax folder (config.json, orbax params, tokenizer/processor files)."""
    from sp_jax import tokenizer  # noqa: PLC0415
    from sp_jax.configs.common import model_config_from  # noqa: PLC0415
    from sp_jax.hf.checkpoint import save_sp_jax_folder  # noqa: PLC0415
    from sp_jax.input_pipeline import pipeline  # noqa: PLC0415

    model_cfg = model_config_from(config)
    # The folder records the preprocessing the model trained with (native min/max pixels, or the fixed size).
    preprocessor = pipeline.processor_config(config.data).to_hf_preprocessor_config(model_cfg.vision)
    write = functools.partial(tokenizer.save_tokenizer_files, preprocessor_config=preprocessor)
    return save_sp_jax_folder(model_cfg, params, path, write_extra=write)
