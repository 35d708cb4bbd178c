#!/usr/bin/env bash
# Installs what the app (and with --test, its test suite) needs on Debian/Ubuntu with Python 3.11+:
# Debian packages through apt-get, then the package itself into ./.venv (non-editable).
set -euo pipefail
cd "$(dirname "$0")/.."

want_tests=0
[[ "${1:-}" == "--test" ]] && want_tests=1

# libgl1 and libgomp1 for open3d; libusb-1.0-0 too, though the wheel also ships a copy.
debs=(libgl1 libgomp1 libusb-1.0-0)
# Debian's Chromium for the Playwright browser tests (Playwright cannot download browsers here).
[[ $want_tests == 1 ]] && debs+=(chromium)

missing=()
for deb in "${debs[@]}"; do
  dpkg -s "$deb" >/dev/null 2>&1 || missing+=("$deb")
done
if [[ ${#missing[@]} -gt 0 ]]; then
  if command -v apt-get >/dev/null 2>&1; then
    sudo=""
    [[ $(id -u) -ne 0 ]] && sudo="sudo"
    echo "setup: installing Debian packages: ${missing[*]}"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
  else
    echo "setup: warning: no apt-get; make sure these are installed: ${missing[*]}" >&2
  fi
fi

python=${PYTHON:-python3}
if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "setup: error: Python 3.11 or newer is needed; $("$python" --version 2>&1) found" >&2
  exit 1
fi
[[ -x .venv/bin/python ]] || "$python" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if [[ $want_tests == 1 ]]; then
  .venv/bin/python -m pip install -q ".[test,dev]"
else
  .venv/bin/python -m pip install -q .
fi
