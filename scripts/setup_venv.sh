#!/usr/bin/env bash
# Create (or reuse) the virtual environment .venv and install a requirements
# file into it. Re-installs only when the requirements change.
# Usage: scripts/setup_venv.sh REQUIREMENTS_FILE
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
req="${1:?usage: setup_venv.sh REQUIREMENTS_FILE}"
venv="${QUAD_CBF_VENV:-$root/.venv}"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
# the marker holds a hash of the requirement files that were installed
stamp="$venv/.installed-$(basename "$req")"
hash="$(cat "$root/requirements.txt" "$root/requirements-test.txt" "$req" | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$hash" ]; then
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req"
  echo "$hash" > "$stamp"
fi
