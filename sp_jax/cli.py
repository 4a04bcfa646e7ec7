"""The `sp-jax` command: one sub-command per area, each implemented by a module's `main(argv) -> int`."""

from __future__ import annotations

import importlib
import sys

# Sub-command -> (module implementing `main(argv: list[str]) -> int`, one-line help).
COMMANDS: dict[str, tuple[str, str]] = {
    "convert": ("sp_jax.hf.cli", "convert between HF Qwen3-VL / SpatialPoint folders and sp-jax params"),
    "predict": ("sp_jax.predict", "answer one instruction on one RGB-D frame with (u, v, Z) points"),
    "data": ("sp_jax.data_engine.cli", "build data sets: `synth` (procedural RGB-D scenes) or `build` (external)"),
    "eval": ("sp_jax.eval.cli", "`score` predictions against a bench, or `run` a model on a bench"),
    "bench": ("sp_jax.eval.roboafford", "convert a public benchmark to a bench file: `roboafford`"),
    "train": ("sp_jax.train.cli", "train a model from a config file"),
    "demo": ("sp_jax.demo", "the main job: synthetic data, two-stage training, evaluation and a report"),
}


def _usage() -> str:
    lines = ["usage: sp-jax COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<9} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"sp-jax: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
