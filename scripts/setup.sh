#!/usr/bin/env bash
# One idempotent set-up for a fresh Debian machine, shared by `make serve` and `make test`:
# system packages (apt-get, only when missing), .venv, the project and its dependencies,
# database migrations. A second run with everything present takes seconds.
#   scripts/setup.sh          # what the service needs
#   scripts/setup.sh --test   # plus the test tools and the browser for browser tests
set -euo pipefail
cd "$(dirname "$0")/.."

want_test=0
[[ "${1:-}" == "--test" ]] && want_test=1

say() { printf '[setup] %s\n' "$*"; }

# --- system packages -----------------------------------------------------------------
pkgs=(libusb-1.0-0 libgomp1)            # Open3D needs libusb at import time
(( want_test )) && pkgs+=(chromium)     # headless browser tests (Debian's build, no download)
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
PY=${PYTHON:-python3}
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

# --- database ----------------------------------------------------------------------------
.venv/bin/matacq db upgrade >/dev/null
say "ready"
