#!/usr/bin/env bash
# Creates benchmarks/.venv-mushroom with MushroomRL 1.10.x for the peer
# benchmark (benchmarks/peers/mushroom_gpomdp.py). The peer is never a
# dependency of the project itself. Idempotent: does nothing when the venv
# already imports mushroom_rl 1.10.x.
#
# Order matters: torch is installed first, pinned, so that nothing later pulls
# a different (CUDA, multi-GB) build. mushroom-rl is then installed with
# --no-deps, plus only what its import path actually needs
# (mushroom_rl.environments imports pygame, cv2 and sklearn at import time);
# matplotlib and pytest (listed in its requirements.txt) are not needed, and
# the headless OpenCV build replaces opencv-python (no libGL needed).
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${MUSHROOM_VENV:-$(dirname "$HERE")/.venv-mushroom}"
PYTHON="${PYTHON:-python3}"
MUSHROOM_VERSION="${MUSHROOM_VERSION:-1.10.1}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"

check() {
    PYGAME_HIDE_SUPPORT_PROMPT=1 "$VENV/bin/python" - <<'EOF' 2>/dev/null
import mushroom_rl, mushroom_rl.environments, mushroom_rl.core
import mushroom_rl.algorithms.policy_search
assert mushroom_rl.__version__.startswith("1.10."), mushroom_rl.__version__
EOF
}

if [ -x "$VENV/bin/python" ] && check; then
    echo "mushroom-rl venv already set up at $VENV"
    exit 0
fi

start=$(date +%s)
"$PYTHON" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip install --quiet)

"${PIP[@]}" "torch==$TORCH_VERSION"
# pip then warns that matplotlib, opencv-python and pytest are "not installed"
# (a resolver notice on stderr, exit status 0): expected with --no-deps.
"${PIP[@]}" --no-deps "mushroom-rl==$MUSHROOM_VERSION"
"${PIP[@]}" \
    numpy==2.4.6 scipy==1.17.1 tqdm==4.70.1 joblib==1.6.0 \
    scikit-learn==1.9.1 pygame==2.6.1 opencv-python-headless==5.1.0.95

check || { echo "mushroom-rl import check failed in $VENV" >&2; exit 1; }
"$VENV/bin/python" -c 'import mushroom_rl, torch, numpy; print("mushroom-rl", mushroom_rl.__version__, "torch", torch.__version__, "numpy", numpy.__version__)'
echo "set up $VENV in $(( $(date +%s) - start ))s"
