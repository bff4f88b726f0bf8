#!/usr/bin/env bash
# Sets up everything lifd needs, idempotently and quickly when run again:
#   1. the Debian packages MuJoCo's offscreen rendering needs (EGL, Mesa),
#   2. a virtual environment at .venv with the pinned dependencies of requirements.txt,
#   3. the native core (rust/lifd-py) built in release mode and installed into .venv.
# Called by `make setup`, which every other make target runs first.
set -euo pipefail
cd "$(dirname "$0")/.."

say() { printf '[setup] %s\n' "$*"; }

# 1. System packages, only when missing (needs root or sudo to install).
packages=(libegl1 libegl-mesa0 libgl1-mesa-dri)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  if [ "$(id -u)" = 0 ]; then sudo=(); elif command -v sudo >/dev/null; then sudo=(sudo); else sudo=(false); fi
  say "installing ${missing[*]} (MuJoCo offscreen rendering)"
  if ! { "${sudo[@]}" apt-get update -qq && DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -qq "${missing[@]}" >/dev/null; }; then
    say "warning: could not install ${missing[*]}; rendering tests will be skipped"
  fi
fi

# 2. Virtual environment and pinned Python dependencies.
python=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$python" -c 'import sys; sys.exit(sys.version_info < (3, 10))' \
    || { echo "[setup] error: $python is older than Python 3.10" >&2; exit 1; }
  say "creating .venv with $("$python" --version)"
  "$python" -m venv .venv
fi
stamp=".venv/.requirements-$(cat requirements.txt requirements-nodeps.txt | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  # The first install unpacks about 7 GB (torch's CUDA wheels alone are 5 GB) from about 3 GB of
  # downloads; say so plainly instead of failing halfway with "No space left on device".
  need_gb=10
  free_gb=$(df -Pk .venv | awk 'NR == 2 {print int($4 / 1048576)}')
  if [ -n "$free_gb" ] && [ "$free_gb" -lt "$need_gb" ]; then
    echo "[setup] error: installing the dependencies needs about $need_gb GB free on the disk" \
      "holding $PWD/.venv; only $free_gb GB is free" >&2
    exit 1
  fi
  say "installing pinned dependencies (requirements.txt; the first run downloads torch)"
  # No pip cache: it would keep a second copy of the downloads that nothing here reuses.
  pip=(.venv/bin/python -m pip install -q --no-cache-dir)
  "${pip[@]}" --upgrade pip
  "${pip[@]}" -r requirements.txt
  # Packages whose own pins conflict with ours (metaworld pins an old mujoco): no resolution.
  "${pip[@]}" --no-deps -r requirements-nodeps.txt
  rm -f .venv/.requirements-*
  touch "$stamp"
fi

# 3. The native core; cargo rebuilds only what changed.
command -v cargo >/dev/null || { echo "[setup] error: cargo (Rust) is required" >&2; exit 1; }
say "building the native core (release)"
log=.venv/.native-build.log
if ! VIRTUAL_ENV="$PWD/.venv" .venv/bin/maturin develop --release >"$log" 2>&1; then
  cat "$log" >&2
  echo "[setup] error: building the native core failed (log above, also in $log)" >&2
  exit 1
fi
.venv/bin/python -c 'import lifd._core' \
  || { echo "[setup] error: lifd._core did not build" >&2; exit 1; }
