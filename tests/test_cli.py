"""The `sp-jax` entry point: its one re-run with glibc's huge-page tunable (`cli.huge_page_env`)."""

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from sp_jax import cli


def test_huge_page_env_adds_the_tunable_unless_one_is_set():
    assert cli.huge_page_env({"A": "1"}) == {"A": "1", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    kept = cli.huge_page_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"})
    assert kept == {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"}
    assert cli.huge_page_env({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}) is None  # the user's opt-out


def _run_help(tunables: str | None) -> subprocess.CompletedProcess:
    """`sp-jax --help` as a process (the console script's call, `main()` without argv), printing the tunables it ran
    with after the usage."""
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    if tunables is not None:
        env["GLIBC_TUNABLES"] = tunables
    code = (
        "import os, sys; sys.argv = ['sp-jax', '--help']; from sp_jax import cli; cli.main(); "
        "print('tunables:', os.environ.get('GLIBC_TUNABLES'))"
    )
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the tunable is glibc's")
def test_the_command_reruns_itself_once_with_huge_pages():
    out = _run_help(None)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("usage: sp-jax") == 1  # the first process was replaced before it printed anything
    assert out.stdout.strip().endswith("tunables: glibc.malloc.hugetlb=1")
    opted_out = _run_help("glibc.malloc.hugetlb=0")
    assert opted_out.stdout.strip().endswith("tunables: glibc.malloc.hugetlb=0")


BENCHES = sorted(p.name for p in (Path(__file__).resolve().parents[1] / "bench").glob("*.py") if p.name != "common.py")


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the tunable is glibc's")
@pytest.mark.parametrize("script", BENCHES)
def test_every_bench_script_reruns_itself_with_huge_pages(script):
    # As a script (`python bench/X.py --help`), printing at exit the tunables the last process ran with.
    path = Path(__file__).resolve().parents[1] / "bench" / script
    code = (
        "import atexit, os, runpy, sys; atexit.register(lambda: print('tunables:', os.environ.get('GLIBC_TUNABLES')));"
        f" sys.argv = [{str(path)!r}, '--help']; runpy.run_path({str(path)!r}, run_name='__main__')"
    )
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("usage:") == 1 and out.stdout.strip().endswith("tunables: glibc.malloc.hugetlb=1")
