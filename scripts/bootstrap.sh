#!/usr/bin/env bash
# Set up everything `make test` / `make demo` need on a fresh Debian machine, idempotently:
# the headless GL libraries (apt), a virtual environment, the CPU torch wheel first, then covpr editable.
set -euo pipefail
VENV="${VENV:-.venv}"
PYTHON="${PYTHON:-python3}"

need_apt=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib "libEGL.so.1" || need_apt+=(libegl1)
have_lib "libEGL_mesa.so.0" || need_apt+=(libegl-mesa0)
[ -e /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so ] || ls /usr/lib/*/dri/*swrast* >/dev/null 2>&1 || need_apt+=(libgl1-mesa-dri)
have_lib "libOSMesa.so" || need_apt+=(libosmesa6)
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "bootstrap: installing Debian packages: ${need_apt[*]}"
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "bootstrap: creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"
$PIP install -q --upgrade pip 2>/dev/null || true
# The CPU build first: an unpinned torch would pull a multi-GB CUDA build.
"$VENV/bin/python" -c "import torch" 2>/dev/null || $PIP install -q "torch==2.13.0"
# ray: the Ray executor of generation and of the benchmark (its tests run in CI, not skipped).
$PIP install -q -e ".[dev,ray]"
touch "$VENV/.installed"
echo "bootstrap: ready ($VENV)"
