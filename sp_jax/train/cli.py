"""`sp-jax train --config configs/X.py[:variant,...] --workdir DIR [--config.a.b=value ...]`.

The config file defines `get_config(arg)`; the text after `:` is passed as `arg` (big_vision style). Overrides are
ml_collections `config_flags` (absl flags): every `--config.a.b=value` must name an existing key and parse as that
key's type (an int key refuses `True` and `2.5`; strings may be given bare; tuples as `--config.x='(1, 2)'`).
`--config.data.path` may be the folder `sp-jax data synth|build --out D` wrote, or the TFDS folder inside it.

Before anything is built the config is checked (`trainer.check_config`: stage, batch sizes against grad_accum and
the mesh), then the data set and the workdir; each problem is a `UserError` naming the key or flag.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import ml_collections
from absl import flags
from jax.experimental import multihost_utils
from ml_collections import config_flags

from sp_jax.configs.common import model_config_from
from sp_jax.errors import UserError
from sp_jax.eval.run import periodic_eval_hook
from sp_jax.input_pipeline import tfds_builder
from sp_jax.train.trainer import check_config, maybe_initialize_distributed, train


def _unknown_key(config: ml_collections.ConfigDict, override: str) -> str | None:
    """The first component of `config.a.b` that `config` lacks, as a message; None when the key exists."""
    section: Any = config
    parts = override.split(".")
    for i, name in enumerate(parts):
        if not isinstance(section, ml_collections.ConfigDict) or name not in section:
            known = sorted(section.keys()) if isinstance(section, ml_collections.ConfigDict) else []
            key = ".".join(["config", *parts[: i + 1]])
            return f"--config.{override}: unknown config key {key!r}" + (f"; that section has {known}" if known else "")
        section = section[name]
    return None


def load_config(spec: str, overrides: Sequence[str] = ()) -> ml_collections.ConfigDict:
    """`path/to/config.py[:arg]` → `get_config(arg)` with `--config.a.b=value` overrides applied by config_flags.

    A fresh absl FlagValues per call, so the same process can load several configs (tests, the demo's variants).
    """
    path = spec.partition(":")[0]
    if not Path(path).is_file():
        raise UserError(f"--config {path}: no such file")
    bad = [o for o in overrides if not o.startswith("--config.")]
    if bad:
        raise UserError(f"unrecognised arguments: {' '.join(bad)} (config overrides are --config.<key>=<value>)")
    argv = ["sp-jax", f"--config={spec}", *overrides]
    values = flags.FlagValues()
    config_flags.DEFINE_config_file("config", None, "experiment config file", flag_values=values, sys_argv=argv)
    try:
        values(argv)
    except flags.Error as e:
        raise UserError(str(e)) from e
    except (AttributeError, KeyError) as e:  # config_flags' way of saying a key does not exist
        base = _base_config(values, spec)
        names = [o.removeprefix("--config.").split("=", 1)[0] for o in overrides]
        message = next((m for n in names if (m := _unknown_key(base, n))), None)
        raise UserError(message or f"--config: {e}") from e
    return values.config


def _base_config(values: flags.FlagValues, spec: str) -> ml_collections.ConfigDict:
    """The config file's own config (no overrides), to name an unknown override key."""
    fresh = flags.FlagValues()
    argv = ["sp-jax", f"--config={spec}"]
    config_flags.DEFINE_config_file("config", None, "experiment config file", flag_values=fresh, sys_argv=argv)
    fresh(argv)
    return fresh.config


def check_workdir(workdir: Path) -> None:
    """The workdir must be (or become) a writable folder."""
    if workdir.exists() and not workdir.is_dir():
        raise UserError(f"--workdir {workdir}: exists and is not a folder")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        probe = workdir / f".sp_jax_write_test.{os.getpid()}"  # one per process: a multi-process job shares it
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UserError(f"--workdir {workdir}: not a writable folder ({e.strerror or e})") from e


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sp-jax train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="config file, optionally :variant (e.g. configs/mini.py:xyz)")
    parser.add_argument("--workdir", required=True, type=Path, help="checkpoints, metrics.jsonl, TensorBoard events")
    args, rest = parser.parse_known_args(argv)
    config = load_config(args.config, rest)
    maybe_initialize_distributed()  # before anything asks jax about its devices
    check_config(config)
    config.data.path = str(tfds_builder.dataset_folder(config.data.path, "config.data.path"))
    check_workdir(args.workdir)
    hooks = []
    if config.train.eval_every and config.train.eval_bench:
        hooks.append(periodic_eval_hook(config, model_config_from(config), args.workdir))
    result = train(config, args.workdir, hooks=hooks)
    if result.preempted:
        print(f"stage {config.train.stage} stopped at step {int(result.state.step)} (SIGTERM); saved, rerun to resume")
        return 143
    last = result.history[-1] if result.history else {}
    model_dir = args.workdir / "model"
    if jax.process_count() > 1:
        # Every process takes part in gathering the (possibly sharded) parameters; process 0 alone writes the folder.
        params = multihost_utils.process_allgather(result.state.params, tiled=True)
        if jax.process_index() == 0:
            export_model(config, params, model_dir)
        multihost_utils.sync_global_devices("sp-jax train: model exported")
    else:
        export_model(config, result.state.params, model_dir)
    if jax.process_index() == 0:
        loss = last.get("loss", float("nan"))
        print(f"stage {config.train.stage} done at step {int(result.state.step)}: loss {loss:.6f}")
        print(f"model: {model_dir} (an sp-jax folder: `sp-jax convert {model_dir} OUT --to hf`, `sp-jax predict`)")
    return 0


def export_model(config: ml_collections.ConfigDict, params: Any, path: Path) -> Path:
    """The finished stage's parameters as an sp-jax folder (config.json, orbax params, tokenizer/processor files);
    its `preprocessor_config.json` records the image resize the model was trained with, for every inference path."""
    from sp_jax import tokenizer  # noqa: PLC0415
    from sp_jax.configs.common import model_config_from  # noqa: PLC0415
    from sp_jax.hf.checkpoint import save_sp_jax_folder  # noqa: PLC0415
    from sp_jax.input_pipeline.processor import ProcessorConfig  # noqa: PLC0415

    model_config = model_config_from(config)
    preprocessor = ProcessorConfig.for_training(config.data).to_hf_preprocessor_config(model_config.vision)
    return save_sp_jax_folder(
        model_config,
        params,
        path,
        write_extra=lambda folder: tokenizer.save_tokenizer_files(folder, preprocessor_config=preprocessor),
    )
