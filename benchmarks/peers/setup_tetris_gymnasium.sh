#!/usr/bin/env bash
# Creates benchmarks/.venv-tetris-gymnasium with the PyPI package tetris-gymnasium 0.3.1 for the side-by-side
# speed benchmark (benchmarks/peers/tetris_gymnasium_bench.py, run by benchmarks/bench_tetris.py). The peer is
# never a dependency of covariant. Idempotent: does nothing when the venv already imports version 0.3.1.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${TETRIS_GYMNASIUM_VENV:-$(dirname "$HERE")/.venv-tetris-gymnasium}"
PYTHON="${PYTHON:-python3}"
VERSION="${TETRIS_GYMNASIUM_VERSION:-0.3.1}"

check() {
    "$VENV/bin/python" -c "import importlib.metadata as m, tetris_gymnasium.wrappers.grouped; \
assert m.version('tetris-gymnasium') == '$VERSION'" 2>/dev/null
}

if [ -x "$VENV/bin/python" ] && check; then
    echo "tetris-gymnasium venv already set up at $VENV"
    exit 0
fi
start=$(date +%s)
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet "tetris-gymnasium==$VERSION"
check || { echo "tetris-gymnasium import check failed in $VENV" >&2; exit 1; }
"$VENV/bin/python" -c 'import importlib.metadata as m; print("tetris-gymnasium", m.version("tetris-gymnasium"), "gymnasium", m.version("gymnasium"), "numpy", m.version("numpy"))'
echo "set up $VENV in $(( $(date +%s) - start ))s"
