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
# Print a requirements file and, recursively, every file it includes with
# -r/--requirement (relative to its own directory, as pip reads them).
req_files() {
  local file="$1" dir line inc
  dir="$(dirname "$file")"
  echo "$file"
  while IFS= read -r line || [ -n "$line" ]; do
    case "$line" in
      -r\ *|--requirement\ *|--requirement=*)
        inc="${line#-r }"; inc="${inc#--requirement }"; inc="${inc#--requirement=}"
        inc="${inc%%#*}"; inc="${inc%"${inc##*[![:space:]]}"}"
        case "$inc" in /*) ;; *) inc="$dir/$inc" ;; esac
        req_files "$inc" ;;
    esac
  done < "$file"
}
# the marker holds a hash of the requirement files that were installed: the
# given file and everything it includes, so that a change to any of them
# re-installs
stamp="$venv/.installed-$(basename "$req")"
mapfile -t files < <(req_files "$req")
hash="$(cat "${files[@]}" | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$hash" ]; then
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req"
  echo "$hash" > "$stamp"
fi
