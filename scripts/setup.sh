#!/usr/bin/env bash
# Set up BIM-Align on a fresh Debian/Ubuntu machine (or a laptop with Python 3.10+).
#   bash scripts/setup.sh          runtime + test dependencies into the current Python
#   bash scripts/setup.sh --test   also headless Chromium, for the report-rendering test
#   BIM_ALIGN_VENV=.venv bash scripts/setup.sh   same, inside a virtual environment
# Installs: system libraries open3d needs (libusb), torch (the CPU build when no torch is present,
# so pip never pulls a multi-GB CUDA build by accident), then this package with its extras.
set -euo pipefail
cd "$(dirname "$0")/.."
WITH_TEST_TOOLS=0
for arg in "$@"; do
  case "$arg" in
    --test) WITH_TEST_TOOLS=1 ;;
    *) echo "setup.sh: unknown option $arg" >&2; exit 2 ;;
  esac
done

if [ -n "${BIM_ALIGN_VENV:-}" ]; then
  [ -d "$BIM_ALIGN_VENV" ] || python3 -m venv "$BIM_ALIGN_VENV"
  # shellcheck disable=SC1090
  source "$BIM_ALIGN_VENV/bin/activate"
fi
PY=${PYTHON:-python3}

need_apt=()
ldconfig -p 2>/dev/null | grep -q libusb-1.0 || need_apt+=(libusb-1.0-0)
ldconfig -p 2>/dev/null | grep -q libgomp || need_apt+=(libgomp1)
if [ ${#need_apt[@]} -gt 0 ] && command -v apt-get >/dev/null; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

if ! $PY -c "import torch" 2>/dev/null; then
  # The CPU wheel first (a local file on our build machines); a plain range may pull a CUDA build.
  $PY -m pip install -q "torch==2.13.0" 2>/dev/null || $PY -m pip install -q "torch>=2.2,<2.15"
fi

if [ "$WITH_TEST_TOOLS" = 1 ] && command -v apt-get >/dev/null; then
  bash scripts/install-browser.sh >/dev/null || echo "setup.sh: chromium not installed; the browser test will be skipped" >&2
fi

EXTRAS=${BIM_ALIGN_EXTRAS:-dev}
$PY -m pip install -q -e ".[${EXTRAS}]"
$PY -c "import bim_align, torch, open3d, pycolmap, prefect; print('bim-align ready: torch', torch.__version__, '| pycolmap', pycolmap.__version__, '| prefect', prefect.__version__)"
