"""`sp-jax train --config configs/X.py[:variant,...] --workdir DIR [--config.a.b=value ...]`.

The config file defines `get_config(arg)`; the text after `:` is passed as `arg` (big_vision style). Overrides are
ml_collections `config_flags` (absl flags): every `--config.a.b=value` must name an existing key and parse as that
key's type (an int key refuses `True` and `2.5`; strings may be given bare; tuples as `--config.x='(1, 2)'`).
`--config.data.path` may be the folder `sp-jax data synth|build --out D` wrote, or the TFDS folder inside it.

Before anything is compiled the config is checked: batch sizes, the data set, the workdir, stage 2's starting point;
each problem is a `UserError` naming the key.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import ml_collections
from absl import flags
from ml_collections import config_flags

from sp_jax import sharding
from sp_jax.errors import UserError
from sp_jax.input_pipeline import tfds_builder
from sp_jax.train.trainer import maybe_initialize_distributed, train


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


def _positive_int(config: ml_collections.ConfigDict, key: str) -> int:
    section, _, leaf = key.rpartition(".")
    value = config[section][leaf]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise UserError(f"config.{key} = {value!r}: expected a positive integer")
    return value


def check_config(config: ml_collections.ConfigDict) -> None:
    """The checks `train` would otherwise fail late on (or not at all), each naming its key."""
    tc = config.train
    if tc.stage not in (1, 2):
        raise UserError(f"config.train.stage = {tc.stage!r}: expected 1 or 2")
    batch, accum = _positive_int(config, "train.batch_size"), _positive_int(config, "train.grad_accum")
    for key in ("data.seq_len", "data.max_answer_tokens", "train.log_every", "train.ckpt_every"):
        _positive_int(config, key)
    if batch % accum:
        raise UserError(f"config.train.batch_size = {batch} is not divisible by config.train.grad_accum = {accum}")
    try:
        mesh = sharding.make_mesh(**config.mesh)
    except ValueError as e:
        raise UserError(f"config.mesh: {e}") from e
    micro, batch_devices = batch // accum, mesh.shape["data"] * mesh.shape["fsdp"]
    if micro % jax.process_count() or micro % batch_devices:
        raise UserError(
            f"config.train.batch_size / grad_accum = {micro} (the micro-batch) must be divisible by the "
            f"{batch_devices} devices of the mesh's data x fsdp axes and by {jax.process_count()} process(es)"
        )
    if tc.stage == 2 and config.model.depth.input != "none" and not tc.init_from:
        raise UserError(
            "config.train.init_from: stage 2 of a depth model starts from a stage-1 workdir "
            "(--config.train.init_from=W/stage1); stage 1 trains the depth tower first"
        )
    if tc.stage == 1 and config.model.depth.input == "none":
        raise UserError("config.train.stage = 1 trains only the depth tower, and this config is RGB-only")
    if tc.init_from and not (Path(tc.init_from) / "checkpoints").is_dir():
        raise UserError(f"config.train.init_from = {tc.init_from!r}: not a training workdir (no checkpoints/ in it)")


def check_workdir(workdir: Path) -> None:
    """The workdir must be (or become) a writable folder."""
    if workdir.exists() and not workdir.is_dir():
        raise UserError(f"--workdir {workdir}: exists and is not a folder")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        probe = workdir / ".sp_jax_write_test"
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
    result = train(config, args.workdir)
    if result.preempted:
        print(f"stage {config.train.stage} stopped at step {int(result.state.step)} (SIGTERM); saved, rerun to resume")
        return 143
    last = result.history[-1] if result.history else {}
    print(
        f"stage {config.train.stage} done at step {int(result.state.step)}: loss {last.get('loss', float('nan')):.6f}"
    )
    model_dir = export_model(config, result.state.params, args.workdir / "model")
    print(f"model: {model_dir} (an sp-jax folder: `sp-jax convert {model_dir} OUT --to hf`, `sp-jax predict`)")
    return 0


def export_model(config: ml_collections.ConfigDict, params: Any, path: Path) -> Path:
    """The finished stage's parameters as an sp-jax folder (config.json, orbax params, tokenizer/processor files)."""
    from sp_jax import tokenizer  # noqa: PLC0415
    from sp_jax.configs.common import model_config_from  # noqa: PLC0415
    from sp_jax.hf.checkpoint import save_sp_jax_folder  # noqa: PLC0415

    return save_sp_jax_folder(model_config_from(config), params, path, write_extra=tokenizer.save_tokenizer_files)
