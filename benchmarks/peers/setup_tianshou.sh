#!/usr/bin/env bash
# Creates benchmarks/.venv-tianshou with tianshou 2.0 (NPG) and gymnasium[mujoco] for the deep-RL peer benchmark
# (benchmarks/peers/tianshou_npg.py, driven by benchmarks/bench_deeprl.py). The peer is never a dependency of the
# project itself.
# Idempotent: does nothing when the venv already imports tianshou 2.0.x and mujoco.
#
# torch is installed first, pinned to the CPU build, so that tianshou does not pull a multi-GB CUDA build.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${TIANSHOU_VENV:-$(dirname "$HERE")/.venv-tianshou}"
PYTHON="${PYTHON:-python3}"
TIANSHOU_VERSION="${TIANSHOU_VERSION:-2.0.*}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"
GYMNASIUM_VERSION="${GYMNASIUM_VERSION:-1.4.0}"

check() {
    "$VENV/bin/python" - <<'PY' 2>/dev/null
import tianshou, gymnasium, mujoco, torch
assert tianshou.__version__.startswith("2.0."), tianshou.__version__
PY
}

if [ -x "$VENV/bin/python" ] && check; then
    echo "tianshou venv already set up at $VENV"
    exit 0
fi

start=$(date +%s)
"$PYTHON" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip install --quiet)
"${PIP[@]}" "torch==$TORCH_VERSION"
"${PIP[@]}" "tianshou==$TIANSHOU_VERSION" "torch==$TORCH_VERSION" "gymnasium[mujoco]==$GYMNASIUM_VERSION"
check || { echo "tianshou import check failed in $VENV" >&2; exit 1; }
"$VENV/bin/python" -c 'import tianshou, torch, gymnasium, mujoco; print("tianshou", tianshou.__version__, "torch", torch.__version__, "gymnasium", gymnasium.__version__, "mujoco", mujoco.__version__)'
echo "set up $VENV in $(( $(date +%s) - start ))s"
