#!/usr/bin/env bash
# Installs the test requirements (Debian's chromium included) and runs lint and the whole suite.
set -euo pipefail
cd "$(dirname "$0")"
scripts/setup.sh --test
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/python -m pytest "$@"
