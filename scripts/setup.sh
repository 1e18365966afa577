#!/usr/bin/env bash
# One idempotent set-up for a fresh Debian machine, shared by `make serve` and `make test`:
# system packages (apt-get, only when missing), .venv, the project and its dependencies,
# database migrations. A second run with everything present takes seconds.
#   scripts/setup.sh          # what the service needs
#   scripts/setup.sh --test   # plus the test tools and the browser for browser tests
#   scripts/setup.sh [--test] --print-system-packages   # print the Debian packages, do nothing
# The Debian packages are listed in scripts/system-packages.txt (the service's shared
# libraries; docker/Dockerfile installs the same list) and scripts/system-packages-test.txt.
set -euo pipefail
cd "$(dirname "$0")/.."

want_test=0 print_only=0
for arg in "$@"; do
  case "$arg" in
    --test) want_test=1 ;;
    --print-system-packages) print_only=1 ;;
    *) echo "usage: scripts/setup.sh [--test] [--print-system-packages]" >&2; exit 2 ;;
  esac
done

say() { printf '[setup] %s\n' "$*"; }
# package names of a list file: one a line, `#` starts a comment
read_list() { sed -e 's/#.*//' "$1" | awk 'NF { print $1 }'; }

# --- system packages -----------------------------------------------------------------
mapfile -t pkgs < <(read_list scripts/system-packages.txt)
(( want_test )) && mapfile -t -O "${#pkgs[@]}" pkgs < <(read_list scripts/system-packages-test.txt)
if (( print_only )); then printf '%s\n' "${pkgs[@]}"; exit 0; fi

# Python: a bare Debian has no python3, or one without venv/ensurepip (python3-venv)
PY=${PYTHON:-python3}
if [[ -z "${PYTHON:-}" ]] && ! python3 -c 'import ensurepip, venv' >/dev/null 2>&1; then
  pkgs+=(python3 python3-venv)
fi
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if (( ${#missing[@]} )); then
  say "installing system packages: ${missing[*]}"
  if [[ $(id -u) -ne 0 ]]; then SUDO=sudo; else SUDO=; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# --- Python ------------------------------------------------------------------------------
"$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
  || { echo "matacq needs Python >= 3.11 (found $("$PY" --version 2>&1))" >&2; exit 1; }
if [[ ! -x .venv/bin/python ]]; then
  say "creating .venv"
  "$PY" -m venv .venv
fi

extras=""
(( want_test )) && extras="[test]"
env_hash=$( { cat pyproject.toml; .venv/bin/python --version; } | sha256sum | cut -c1-16)
stamp_file=.venv/.matacq-setup-stamp
have=$(cat "$stamp_file" 2>/dev/null || true)
# "<hash> <extras>": a test install also satisfies a plain one
if [[ "$have" == "$env_hash [test]" || "$have" == "$env_hash $extras" ]]; then
  say "python environment up to date"
else
  say "installing matacq$extras into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".$extras"
  echo "$env_hash $extras" > "$stamp_file"
fi

# --- test tools: the Khronos glTF validator (npm, pinned by tools/gltf-validator's lock) ------
# The GLB export tests run it with node; without node they skip (say so here).
if (( want_test )); then
  gv=tools/gltf-validator
  if ! command -v node >/dev/null 2>&1 || ! command -v npm >/dev/null 2>&1; then
    say "node/npm not found: the GLB validator tests will be skipped"
  elif cmp -s "$gv/package-lock.json" "$gv/node_modules/.matacq-lock.json" 2>/dev/null; then
    say "gltf-validator up to date"
  else
    say "installing gltf-validator into $gv (npm ci)"
    npm ci --prefix "$gv" --no-audit --no-fund --loglevel=error >/dev/null
    cp "$gv/package-lock.json" "$gv/node_modules/.matacq-lock.json"  # what is installed
  fi
fi

# --- database ----------------------------------------------------------------------------
.venv/bin/matacq db upgrade >/dev/null
say "ready"
