"""Tetris: a compiled bitboard simulator, the classic feature sets, the Gibbs policy over afterstates, and the
learned weights committed in ``weights/`` (docs/tetris.md)."""

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
"""Where the committed learned weights live (one JSON document each)."""


def committed_weights() -> dict[str, Path]:
    """Name → file of every committed weights document (``bt22``, ``bcts``, …)."""
    return {p.stem: p for p in sorted(WEIGHTS_DIR.glob("*.json"))}
