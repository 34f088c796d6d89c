#!/usr/bin/env bash
# Second set-up command: install what is needed (first run) and run the whole test suite.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
venv=$(bash "$root/scripts/bootstrap.sh")
cd "$root"
export AMENT_PREFIX_PATH="$venv"
exec "$venv/bin/python" -m pytest "$@"
