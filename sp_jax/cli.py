"""The `sp-jax` command: one sub-command per area, each implemented by a module's `main(argv) -> int`.

Bad input ends in one line, `sp-jax COMMAND: error: MESSAGE`, and exit status 2: a `UserError` (sp_jax.errors) names
the file, record, field or flag, and an OSError (a missing file, a folder without write permission) its path.
`sp-jax --debug COMMAND ...` or `SP_JAX_DEBUG=1` shows the traceback instead. Warnings are printed as one line each.

On glibc the command first re-runs itself once with `GLIBC_TUNABLES=glibc.malloc.hugetlb=1` (`huge_page_env`);
`GLIBC_TUNABLES=glibc.malloc.hugetlb=0` opts out.
"""

from __future__ import annotations

import importlib
import os
import platform
import sys
import warnings

from sp_jax.errors import UserError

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
    lines = ["usage: sp-jax [--debug] COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<9} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "--debug (or SP_JAX_DEBUG=1): show the traceback of an input error instead of one line"]
    return "\n".join(lines)


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text or type(e).__name__


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ARG001
    print(f"sp-jax: warning: {message}", file=sys.stderr if file is None else file)


HUGE_PAGES = "glibc.malloc.hugetlb"


def huge_page_env(environ: dict[str, str]) -> dict[str, str] | None:
    """`environ` with glibc's huge-page tunable added, or None when it already names one (set by the user, or by
    this re-run).

    Why: XLA:CPU allocates each execution's temporaries afresh, one block that glibc maps from the kernel, and every
    step then page-faults each 4 KB page it touches (the demo's train step: 144k faults, ~20% of its CPU). With
    transparent huge pages in `madvise` mode (the usual default), the tunable gives such blocks 2 MB pages: 38x fewer
    faults (docs/performance.md). Accelerator runs are unaffected."""
    tunables = environ.get("GLIBC_TUNABLES", "")
    if HUGE_PAGES in tunables:
        return None
    return {**environ, "GLIBC_TUNABLES": ":".join(filter(None, (tunables, f"{HUGE_PAGES}=1")))}


def rerun_with_huge_pages() -> None:
    """Replace this process by the same command with `huge_page_env`'s tunable (glibc reads tunables at start only);
    nothing when it is set already or the C library is not glibc. For process entry points (`sp-jax`, bench/)."""
    if platform.libc_ver()[0] == "glibc" and (env := huge_page_env(dict(os.environ))) is not None:
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        rerun_with_huge_pages()
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("SP_JAX_DEBUG", "") not in ("", "0")
    while argv and argv[0] == "--debug":
        debug, argv = True, argv[1:]
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"sp-jax: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    previous = warnings.showwarning
    warnings.showwarning = _show_warning
    try:
        return int(module.main(rest) or 0)
    except (UserError, OSError) as e:
        if debug:
            raise
        print(f"sp-jax {name}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    finally:
        warnings.showwarning = previous


if __name__ == "__main__":
    sys.exit(main())
