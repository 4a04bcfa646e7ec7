#!/usr/bin/env bash
# The README's test command: installs sp-jax with its test extra, then runs the suite (slow cases excluded).
# pytest's exit code 5 (no tests collected) is a failure here, never a silent pass.
set -uo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install -q -e ".[test]" || exit 1
# glibc's huge pages for XLA's per-execution temporaries, as the `sp-jax` command sets for itself
# (sp_jax/cli.py `huge_page_env`: page faults took about a fifth of a train step's CPU without them).
case "${GLIBC_TUNABLES:-}" in
  *glibc.malloc.hugetlb*) ;;
  *) export GLIBC_TUNABLES="${GLIBC_TUNABLES:+$GLIBC_TUNABLES:}glibc.malloc.hugetlb=1" ;;
esac
# Two workers, one test file each at a time (module-scoped compiled fixtures stay shared within a file), in collection
# order: tests/conftest.py collects the longest files first, so neither worker is left with one at the end.
python3 -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder "$@"
rc=$?
if [ "$rc" -eq 5 ]; then echo "tests/run.sh: pytest collected no tests" >&2; exit 1; fi
exit "$rc"
