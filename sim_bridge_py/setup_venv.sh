#!/usr/bin/env bash
# Create <repo>/.venv with the pinned simulator-bridge environment.
# Usage: sim_bridge_py/setup_venv.sh [--force]
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"
venv="$repo/.venv"
python="${PYTHON:-python3}"

if [[ "${1:-}" == "--force" ]]; then rm -rf "$venv"; fi
if [[ ! -x "$venv/bin/python" ]]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --upgrade "pip>=23"
"$venv/bin/python" -m pip install --quiet -r "$here/requirements.lock"
"$venv/bin/python" -m pip install --quiet --no-deps -e "$here"
"$venv/bin/python" -c "import sim_bridge_py, cyclonedds, gym_pusht, robosuite, zarr, h5py; print('sim_bridge_py venv ready:', '$venv')"
