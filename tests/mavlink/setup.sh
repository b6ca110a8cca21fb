#!/usr/bin/env bash
# Installs pymavlink (PyPI, pinned) into a virtual environment for tests/server_mavlink.rs:
# `tests/mavlink/setup.sh DIR` creates DIR (a venv) when it has no working pymavlink and prints
# the venv's python. Needs python3 with the venv module (Debian: python3-venv).
set -euo pipefail
venv="${1:?usage: setup.sh VENV_DIR}"
# Tests run in parallel: one creates the venv, the others wait for it.
mkdir -p "$(dirname "$venv")"
exec 9>"$venv.lock"
flock 9
if ! "$venv/bin/python" -c 'import pymavlink' 2>/dev/null; then
  python3 -m venv "$venv" >&2
  "$venv/bin/pip" install --quiet --disable-pip-version-check 'pymavlink==2.4.50' >&2
fi
"$venv/bin/python" -c 'import pymavlink' >&2
echo "$venv/bin/python"
