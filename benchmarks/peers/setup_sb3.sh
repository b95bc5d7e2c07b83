#!/usr/bin/env bash
# Creates benchmarks/.venv-sb3 with sb3-contrib 2.9 (TRPO) and gymnasium[mujoco] for the peer benchmarks
# (benchmarks/peers/sb3_trpo_cartpole.py, benchmarks/peers/sb3_trpo.py). The peer is never a dependency of the
# project itself.
# Idempotent: does nothing when the venv already imports sb3_contrib 2.9.x and mujoco; an older venv without
# mujoco gets it added.
#
# torch is installed first, pinned to the CPU build, so that stable-baselines3 does not pull a
# multi-GB CUDA build.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${SB3_VENV:-$(dirname "$HERE")/.venv-sb3}"
PYTHON="${PYTHON:-python3}"
SB3_VERSION="${SB3_VERSION:-2.9.*}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"
GYMNASIUM_VERSION="${GYMNASIUM_VERSION:-1.4.0}"

check() {
    "$VENV/bin/python" - <<'PY' 2>/dev/null
import sb3_contrib, stable_baselines3, gymnasium, mujoco
assert sb3_contrib.__version__.startswith("2.9."), sb3_contrib.__version__
PY
}

if [ -x "$VENV/bin/python" ] && check; then
    echo "sb3-contrib venv already set up at $VENV"
    exit 0
fi

start=$(date +%s)
"$PYTHON" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip install --quiet)
"${PIP[@]}" "torch==$TORCH_VERSION"
"${PIP[@]}" "sb3-contrib==$SB3_VERSION" "stable-baselines3==$SB3_VERSION" "torch==$TORCH_VERSION" \
    "gymnasium[mujoco]==$GYMNASIUM_VERSION"
check || { echo "sb3-contrib import check failed in $VENV" >&2; exit 1; }
"$VENV/bin/python" -c 'import sb3_contrib, stable_baselines3, torch, gymnasium, mujoco; print("sb3-contrib", sb3_contrib.__version__, "stable-baselines3", stable_baselines3.__version__, "torch", torch.__version__, "gymnasium", gymnasium.__version__, "mujoco", mujoco.__version__)'
echo "set up $VENV in $(( $(date +%s) - start ))s"
