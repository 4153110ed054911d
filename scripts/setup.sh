#!/usr/bin/env bash
# One-shot, idempotent set-up of a fresh Debian machine for BREATH-VL navigator:
#   1. Debian packages: Mesa's offscreen OpenGL (EGL + OSMesa), redis-server,
#      docker-compose (to validate the compose file; no Docker engine needed).
#   2. A virtual environment in .venv with the pinned Python packages.
# Re-running it does nothing when nothing changed (stamp files in .venv/).
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
# Mesa's offscreen OpenGL for the renderer; redis-server for the stack (make up,
# the integration tests); docker-compose (v1) only to validate docker-compose.yml.
DEB_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 redis-server docker-compose)

missing=()
for pkg in "${DEB_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PYTHON" -m venv .venv
fi

stamp=.venv/.breathvl-setup
want=$(cat pyproject.toml clients/python/pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing Python packages into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  # the train extra (torch, CPU) too: the tests train and export a tiny model
  .venv/bin/python -m pip install -q -e ".[dev,train]"
  # pyrender pins PyOpenGL 3.1.0, which breaks OSMesa; its other dependencies are in
  # pyproject.toml, so install it alone.
  .venv/bin/python -m pip install -q --no-deps "pyrender==0.1.45"
  # the Python client (breathvl-client), which uses the library's wire contract
  .venv/bin/python -m pip install -q --no-deps -e clients/python
  echo "$want" > "$stamp"
fi
echo "setup: ready (.venv)"
