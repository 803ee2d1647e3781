#!/usr/bin/env bash
# Install headless Chromium (Debian's `chromium` package) for the report rendering test
# (tests/test_report_browser.py, marked `browser`; it skips with a reason when /usr/bin/chromium is absent).
#   bash scripts/install-browser.sh
set -euo pipefail
if [ -x /usr/bin/chromium ]; then
  /usr/bin/chromium --version
  exit 0
fi
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
# Fonts so text in screenshots is not tofu; chromium pulls its own libraries.
$SUDO apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
/usr/bin/chromium --version
