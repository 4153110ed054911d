#!/usr/bin/env bash
# One-shot, idempotent set-up of a fresh Debian machine for BREATH-VL navigator:
#   1. Debian packages: Mesa's offscreen OpenGL (EGL + OSMesa), redis-server,
#      docker-compose (to validate the compose file; no Docker engine needed),
#      chromium and chromium-driver (the viewer's browser test).
#   2. A virtual environment in .venv with the pinned Python packages.
# Re-running it does nothing when nothing changed (stamp files in .venv/).
#
# It prints one line per step that has work to do and the warnings that matter;
# everything apt-get and pip print goes to .venv/setup.log (rewritten by each run
# that installs something). A failing step prints the log's tail and its path.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
# Mesa's offscreen OpenGL for the renderer; redis-server for the stack (make up,
# the integration tests); docker-compose (v1) only to validate docker-compose.yml;
# chromium and chromium-driver for the live viewer's browser test (selenium drives
# them; nothing downloads a browser).
DEB_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 redis-server docker-compose
              chromium chromium-driver)

LOG=.venv/setup.log
log_started=""
# pip's notice, once per package, that an index this machine's pip configuration
# names does not exist: noise, left out of what is shown
NOISE="^WARNING: Location '.*' is ignored"

# step DESCRIPTION COMMAND...: run COMMAND (with errexit) with its output in $LOG and
# print "setup: DESCRIPTION ... ok (N s)"; on failure print the log's tail, its path,
# and exit with the command's status.
step() {
  local what=$1 rc t0=$SECONDS
  shift
  mkdir -p "$(dirname "$LOG")"
  if [ -z "$log_started" ]; then : >"$LOG"; log_started=1; fi
  echo "== $what ($(date -u '+%Y-%m-%dT%H:%M:%SZ'))" >>"$LOG"
  printf 'setup: %s ... ' "$what"
  set +e
  ( set -e; "$@" ) >>"$LOG" 2>&1 </dev/null
  rc=$?
  set -e
  if [ "$rc" -ne 0 ]; then
    echo "FAILED (exit $rc)"
    echo "---- the last 40 lines of $LOG (without pip's \"Location ... is ignored\") ----" >&2
    grep -vE "$NOISE" "$LOG" | tail -n 40 >&2 || true
    echo "setup: $what failed (exit $rc); its whole output is in $LOG" >&2
    exit "$rc"
  fi
  echo "ok ($((SECONDS - t0)) s)"
}

# The warnings that matter, once each: apt-get's and pip's errors and warnings,
# dependency conflicts, build back-end deprecations. Left out: $NOISE, and
# setuptools' notice that an editable install is editable.
show_warnings() {
  grep -E '^(ERROR|WARNING|E|W):|Warning: |, but you have |which is not installed' "$LOG" \
    | grep -vE "$NOISE|BuildBackendWarning: Editable installation" \
    | sed -E 's/^ *[^ ]*\.py:[0-9]+: ([A-Za-z]*Warning): /\1: /' \
    | awk '!seen[$0]++' \
    | sed 's/^/setup:   warning: /' || true
}

debian_packages() {
  local sudo=""
  if [ "$(id -u)" -ne 0 ]; then sudo="sudo"; fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "$@"
}

python_packages() {
  .venv/bin/python -m pip install -q --upgrade pip
  # the wire package (protos/python: the gRPC stubs and their conversions), which the
  # library, the services and the client depend on; it is on no index, so first
  .venv/bin/python -m pip install -q -e protos/python
  # the train extra (torch, CPU) too: the tests train and export a tiny model; and
  # the vlm extra (transformers, its `serve` engine): the tests train a tiny VLM and
  # serve the shipped one
  .venv/bin/python -m pip install -q -e ".[dev,train,services,vlm]"
  # pyrender pins PyOpenGL 3.1.0, which breaks OSMesa; its other dependencies are in
  # pyproject.toml, so install it alone.
  .venv/bin/python -m pip install -q --no-deps "pyrender==0.1.45"
  # the Python client (breathvl-client), without its dependencies: they are pinned in
  # pyproject.toml's lists (clients/python/setup.py names them for a machine of its own)
  .venv/bin/python -m pip install -q --no-deps -e clients/python
}

missing=()
for pkg in "${DEB_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  # sudo asks for its password up front, not with its prompt hidden in the log
  if [ "$(id -u)" -ne 0 ]; then sudo -v; fi
  step "Debian packages (${missing[*]})" debian_packages "${missing[@]}"
fi

if [ ! -x .venv/bin/python ]; then
  step "virtual environment .venv ($PYTHON)" "$PYTHON" -m venv .venv
fi

stamp=.venv/.breathvl-setup
want=$(cat pyproject.toml protos/python/pyproject.toml clients/python/pyproject.toml \
  clients/python/setup.py scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  step "Python packages into .venv" python_packages
  echo "$want" > "$stamp"
fi
if [ -n "$log_started" ]; then
  show_warnings
  echo "setup: ready (.venv; what apt-get and pip printed: $LOG)"
else
  echo "setup: ready (.venv)"
fi
