#!/usr/bin/env bash
# Install what is missing: Debian packages (headless EGL on Mesa, LLVM 19 for Mitsuba's llvm_ad_rgb),
# the virtual environment .venv and the pinned Python dependencies. Quick when nothing is missing.
# `--test` adds what only the tests need: Debian's chromium (the demo page's 3D view checked in a headless browser).
set -euo pipefail
cd "$(dirname "$0")/.."

DEB_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libgl1 libllvm19"
if [ "${1:-}" = "--test" ]; then
  DEB_PACKAGES="$DEB_PACKAGES chromium"
fi
PYTHON=${PYTHON:-python3}

missing=()
for p in $DEB_PACKAGES; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -q "${missing[@]}" >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q "${missing[@]}" >/dev/null; }
  else
    echo "setup: missing Debian packages: ${missing[*]}" >&2
    echo "setup: as a non-root user, ask an administrator to run:  sudo apt-get install -y ${missing[*]}" >&2
    echo "setup: then run this command again." >&2
    exit 1
  fi
fi

stamp=.venv/.installed
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if ! { [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; }; then
  [ -x .venv/bin/python ] || { echo "setup: creating .venv"; "$PYTHON" -m venv .venv; }
  echo "setup: installing pinned Python dependencies (constraints.txt)"
  # --no-compile here, compileall below: pip compiles file by file (torch's thousands: 1 min 45 s against 53 s)
  .venv/bin/pip install -q --no-compile -c constraints.txt torch==2.13.0 2>&1 | { grep -v "^WARNING: Location" || true; }
  .venv/bin/pip install -q --no-compile -c constraints.txt -e ".[dev]" 2>&1 | { grep -v "^WARNING: Location" || true; }
  echo "$want" > "$stamp"
  rm -f .venv/.compiled
fi
# The installed packages' bytecode, compiled once on every core. Python would write it on first import, but not
# where PYTHONDONTWRITEBYTECODE is set (as on CI machines and in many containers): there every process compiled
# torch again, 2 s of each `import torch` (4.0 s against 2.0 s here), in every CLI call, worker and test
# subprocess. About 20 s on 2 cores.
if [ ! -f .venv/.compiled ]; then
  echo "setup: compiling the installed packages' bytecode"
  .venv/bin/python -m compileall -q -j 0 .venv/lib/python*/site-packages > /dev/null 2>&1 || true
  touch .venv/.compiled
fi
