#!/usr/bin/env bash
# First set-up command: install what is needed (first run) and run the main job on the embedded
# default (no hardware needed). Extra arguments are passed to the job.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
venv=$(bash "$root/scripts/bootstrap.sh")
cd "$root"
export AMENT_PREFIX_PATH="$venv"
exec "$venv/bin/python" -m kf_board_ros.lab.cli "$@"
