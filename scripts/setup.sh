#!/usr/bin/env bash
# Set up BIM-Align on a fresh Debian/Ubuntu machine (or a laptop with Python 3.10+).
#   bash scripts/setup.sh          runtime + test dependencies into the current Python
#   bash scripts/setup.sh --test   also headless Chromium, for the report-rendering test
#   BIM_ALIGN_VENV=.venv bash scripts/setup.sh   same, inside a virtual environment
# Installs: system libraries open3d needs (libusb; BIM_ALIGN_SKIP_APT=1 skips them), torch when none
# is present, then this package with its extras. torch is the CPU build unless CUDA is asked for
# (BIM_ALIGN_CUDA=1) or an NVIDIA GPU is seen (nvidia-smi; BIM_ALIGN_CUDA=0 still says CPU): a local
# CPU wheel when pip's find-links has one (our build machines), else on Linux, where PyPI's default
# torch is a multi-GB CUDA build, the CPU build from download.pytorch.org/whl/cpu.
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
if [ ${#need_apt[@]} -gt 0 ] && [ "${BIM_ALIGN_SKIP_APT:-0}" != 1 ] && command -v apt-get >/dev/null; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

TORCH_SPEC=${BIM_ALIGN_TORCH:-"torch>=2.2,<2.15"}
TORCH_CPU_INDEX=https://download.pytorch.org/whl/cpu
wants_cuda() {
  case "${BIM_ALIGN_CUDA:-}" in
    1|yes|true) return 0 ;;
    0|no|false) return 1 ;;
  esac
  command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1
}
if ! $PY -c "import torch" 2>/dev/null; then
  if wants_cuda; then
    echo "setup.sh: CUDA asked for or an NVIDIA GPU found: installing PyPI's default (CUDA) torch" >&2
    $PY -m pip install -q "$TORCH_SPEC"
  elif $PY -m pip install -q --no-index --no-deps "torch==2.13.0" 2>/dev/null; then
    # the local CPU wheel (pip's find-links on our build machines); then its dependencies from the index
    $PY -m pip install -q "torch==2.13.0"
  elif [ "$(uname -s)" = Linux ]; then
    $PY -m pip install -q --index-url "$TORCH_CPU_INDEX" "$TORCH_SPEC"
  else
    $PY -m pip install -q "$TORCH_SPEC"  # macOS and Windows wheels on PyPI are CPU builds
  fi
fi

if [ "$WITH_TEST_TOOLS" = 1 ] && command -v apt-get >/dev/null; then
  bash scripts/install-browser.sh >/dev/null || echo "setup.sh: chromium not installed; the browser test will be skipped" >&2
fi

EXTRAS=${BIM_ALIGN_EXTRAS:-dev}
$PY -m pip install -q -e ".[${EXTRAS}]"
$PY -c "import bim_align, torch, open3d, pycolmap, prefect; print('bim-align ready: torch', torch.__version__, '| pycolmap', pycolmap.__version__, '| prefect', prefect.__version__)"
