#!/usr/bin/env bash
# Installs everything and starts the app on the simulated scene: ./run.sh [--host H] [--port P]
set -euo pipefail
cd "$(dirname "$0")"
scripts/setup.sh
exec .venv/bin/python -m app "$@"
