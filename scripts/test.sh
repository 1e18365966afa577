#!/usr/bin/env bash
# The whole test suite: lint, types, then pytest (unit, integration, browser).
# Any failure, including pytest collecting no test (exit 5), fails the run.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
t0=$(date +%s)
.venv/bin/ruff check . || exit 1
.venv/bin/mypy || exit 1
.venv/bin/python -m pytest "$@"
rc=$?
echo "[test] pytest exit status $rc after $(( $(date +%s) - t0 )) s"
if (( rc == 5 )); then echo "[test] no tests were collected: failing" >&2; exit 1; fi
exit $rc
