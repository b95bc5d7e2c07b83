"""The seven tetrominoes and their distinct orientations, as bit masks for the bitboard simulator.

Cells are (column, row) with rows counted upward from the piece's lowest cell. Each piece's orientations are its
quarter-turn rotations with duplicates removed, normalized so that the leftmost column and the lowest row are 0:
I 2, O 1, T 4, S 2, Z 2, L 4, J 4 (19 in all), the research convention of Bertsekas & Tsitsiklis and MDPtetris.
The orientation index of a piece is the order in which rotating its base shape below first produces it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["N_ORIENT", "N_PIECES", "ORIENT_OFFSET", "OR_BOTTOM", "OR_HEIGHT", "OR_MASK", "OR_ROWCELLS", "OR_TOP",
           "OR_WIDTH", "PIECE_NAMES", "orientation_cells", "piece_index"]

PIECE_NAMES: tuple[str, ...] = ("I", "O", "T", "S", "Z", "L", "J")
N_PIECES = len(PIECE_NAMES)

# Base shapes, (column, row), row 0 at the bottom.
_BASE: dict[str, tuple[tuple[int, int], ...]] = {"I": ((0, 0), (1, 0), (2, 0), (3, 0)),   # ####
    "O": ((0, 0), (1, 0), (0, 1), (1, 1)),   # ## / ##
    "T": ((0, 1), (1, 1), (2, 1), (1, 0)),   # ### / .#.
    "S": ((0, 0), (1, 0), (1, 1), (2, 1)),   # .## / ##.
    "Z": ((1, 0), (2, 0), (0, 1), (1, 1)),   # ##. / .##
    "L": ((0, 0), (1, 0), (2, 0), (2, 1)),   # ..# / ###
    "J": ((0, 0), (1, 0), (2, 0), (0, 1)),   # #.. / ###
}


def _normalize(cells: list[tuple[int, int]]) -> tuple[tuple[int, int], ...]:
    mx, my = min(c for c, _ in cells), min(r for _, r in cells)
    return tuple(sorted((c - mx, r - my) for c, r in cells))


def _orientations(base: tuple[tuple[int, int], ...]) -> list[tuple[tuple[int, int], ...]]:
    out: list[tuple[tuple[int, int], ...]] = []
    cells = list(base)
    for _ in range(4):
        norm = _normalize(cells)
        if norm not in out:
            out.append(norm)
        cells = [(r, -c) for c, r in cells]  # a quarter turn clockwise
    return out


_ALL = [_orientations(_BASE[name]) for name in PIECE_NAMES]


def orientation_cells(piece: int, orientation: int) -> tuple[tuple[int, int], ...]:
    """The four (column, row) cells of one orientation of a piece (both 0-based)."""
    return _ALL[piece][orientation]


def piece_index(name: str) -> int:
    """The index 0–6 of a piece letter (I, O, T, S, Z, L, J); ValueError for anything else."""
    key = str(name).strip().upper()
    if key not in PIECE_NAMES:
        raise ValueError(f"piece: unknown '{name}' (choose from {', '.join(PIECE_NAMES)})")
    return PIECE_NAMES.index(key)


N_ORIENT = np.array([len(o) for o in _ALL], dtype=np.int64)
"""Distinct orientations per piece."""
ORIENT_OFFSET = np.concatenate([[0], np.cumsum(N_ORIENT)]).astype(np.int64)
"""Orientation k of piece p has the global index ORIENT_OFFSET[p] + k."""
_N = int(ORIENT_OFFSET[-1])
OR_WIDTH = np.zeros(_N, dtype=np.int64)
OR_HEIGHT = np.zeros(_N, dtype=np.int64)
OR_MASK = np.zeros((_N, 4), dtype=np.int64)       # bit c of row r: the cell (c, r) is filled
OR_BOTTOM = np.full((_N, 4), 99, dtype=np.int64)  # lowest filled row of each column of the piece
OR_TOP = np.zeros((_N, 4), dtype=np.int64)        # highest filled row + 1 of each column of the piece
OR_ROWCELLS = np.zeros((_N, 4), dtype=np.int64)   # cells of the piece in each of its rows
for _p, _orients in enumerate(_ALL):
    for _k, _cells in enumerate(_orients):
        _g = int(ORIENT_OFFSET[_p]) + _k
        OR_WIDTH[_g] = max(c for c, _ in _cells) + 1
        OR_HEIGHT[_g] = max(r for _, r in _cells) + 1
        for _c, _r in _cells:
            OR_MASK[_g, _r] |= 1 << _c
            OR_BOTTOM[_g, _c] = min(OR_BOTTOM[_g, _c], _r)
            OR_TOP[_g, _c] = max(OR_TOP[_g, _c], _r + 1)
            OR_ROWCELLS[_g, _r] += 1
for _a in (N_ORIENT, ORIENT_OFFSET, OR_WIDTH, OR_HEIGHT, OR_MASK, OR_BOTTOM, OR_TOP, OR_ROWCELLS):
    _a.setflags(write=False)
