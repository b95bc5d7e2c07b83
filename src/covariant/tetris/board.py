"""A Tetris board as a bitboard (one integer per row), its text format, and its afterstates.

Text format (``covariant tetris afterstates --board FILE``): one line per row, the top row first, ``#`` for a
filled cell and ``.`` for an empty one; every line has the board's width. Blank lines at the end are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from covariant.tetris import _kernels as K
from covariant.tetris.features import feature_code, feature_names
from covariant.tetris.pieces import N_ORIENT, OR_WIDTH, ORIENT_OFFSET, PIECE_NAMES, piece_index

__all__ = ["MAX_WIDTH", "MIN_SIZE", "Afterstates", "Board", "parse_board_size"]

MIN_SIZE = 4
MAX_WIDTH = 30
MAX_HEIGHT = 1000


def _check_size(width: int, height: int, field: str = "board") -> None:
    if not (MIN_SIZE <= width <= MAX_WIDTH):
        raise ValueError(f"{field}: width must be between {MIN_SIZE} and {MAX_WIDTH}, got {width}")
    if not (MIN_SIZE <= height <= MAX_HEIGHT):
        raise ValueError(f"{field}: height must be between {MIN_SIZE} and {MAX_HEIGHT}, got {height}")


def parse_board_size(text: str, field: str = "board") -> tuple[int, int]:
    """``"10x20"`` → (10, 20) (width × height); a ValueError naming ``field`` otherwise."""
    parts = str(text).lower().replace("×", "x").split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"{field}: expected WIDTHxHEIGHT like 10x20, got '{text}'")
    width, height = int(parts[0]), int(parts[1])
    _check_size(width, height, field)
    return width, height


@dataclass(frozen=True, eq=False)
class Afterstates:
    """Every placement of one piece on one board.

    ``orientation`` (index among the piece's distinct orientations), ``column`` (leftmost column the piece
    occupies, 0-based), ``rows_cleared``, ``game_over`` (the piece sticks out above the top row) and
    ``features`` (one row per placement, in the order of ``feature_names``)."""

    piece: str
    orientation: NDArray[np.int64]
    column: NDArray[np.int64]
    rows_cleared: NDArray[np.int64]
    game_over: NDArray[np.bool_]
    features: NDArray[np.float64]
    feature_names: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.orientation.shape[0])

    def to_dict(self) -> dict:
        """The JSON form ``{"placements": [{"orientation", "column", "rows_cleared", "game_over", "features"}]}``."""
        return {"piece": self.piece, "feature_names": list(self.feature_names),
                "placements": [{"orientation": int(o), "column": int(c), "rows_cleared": int(r),
                                "game_over": bool(g), "features": [float(v) for v in f]}
                               for o, c, r, g, f in zip(self.orientation, self.column, self.rows_cleared,
                                                        self.game_over, self.features)]}


class Board:
    """A mutable W × H board: bit c of ``rows[r]`` is the cell in column c, row r (row 0 at the bottom)."""

    def __init__(self, width: int = 10, height: int = 20) -> None:
        _check_size(width, height)
        self.width, self.height = int(width), int(height)
        self.rows = np.zeros(height + K.EXTRA_ROWS, dtype=np.int64)
        self.heights = np.zeros(width, dtype=np.int64)
        self.filled = 0
        self._srows = np.zeros_like(self.rows)
        self._sheights = np.zeros_like(self.heights)
        self._scols = np.zeros_like(self.heights)

    @classmethod
    def from_cells(cls, cells: NDArray[np.bool_] | list[list[bool]], source: str = "board") -> Board:
        """A board from a boolean array ``cells[i, c]`` with row i = 0 the **top** row (as the text format)."""
        grid = np.asarray(cells, dtype=bool)
        if grid.ndim != 2:
            raise ValueError(f"{source}: expected a 2-D grid of cells, got shape {grid.shape}")
        height, width = grid.shape
        _check_size(width, height, source)
        board = cls(width, height)
        for i in range(height):
            if grid[i].all():
                raise ValueError(f"{source}: line {i + 1} is a full row (full rows are always cleared)")
            board.rows[height - 1 - i] = int(sum(1 << c for c in range(width) if grid[i, c]))
        board.filled = int(grid.sum())
        K.recompute_heights(board.rows, height, width, board.heights)
        return board

    @classmethod
    def from_text(cls, text: str, source: str = "board") -> Board:
        """Parse the text format (top row first, ``#`` filled, ``.`` empty)."""
        lines = text.splitlines()
        while lines and not lines[-1].strip():
            lines.pop()
        if not lines:
            raise ValueError(f"{source}: is empty (expected one line per row, '#' filled and '.' empty)")
        width = len(lines[0].strip())
        grid = []
        for i, raw in enumerate(lines, start=1):
            line = raw.strip()
            bad = set(line) - {"#", "."}
            if bad:
                raise ValueError(f"{source}: line {i} has {min(bad)!r}; use '#' (filled) and '.' (empty)")
            if len(line) != width:
                raise ValueError(f"{source}: line {i} has {len(line)} cells, line 1 has {width}")
            grid.append([ch == "#" for ch in line])
        return cls.from_cells(grid, source)

    @classmethod
    def from_file(cls, path: str | Path) -> Board:
        """Read a board file in the text format."""
        from covariant.io import read_input
        try:
            text = read_input(path, "board").decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"board: '{path}' is not UTF-8 text ({exc.reason})") from None
        return cls.from_text(text, source=f"board '{path}'")

    def cells(self) -> NDArray[np.bool_]:
        """The board as booleans, row 0 the top row (rows above the top are not shown)."""
        return np.array([[(int(self.rows[r]) >> c) & 1 == 1 for c in range(self.width)]
                         for r in range(self.height - 1, -1, -1)], dtype=bool)

    def to_text(self) -> str:
        return "\n".join("".join("#" if v else "." for v in row) for row in self.cells()) + "\n"

    def copy(self) -> Board:
        other = Board(self.width, self.height)
        other.rows[:] = self.rows
        other.heights[:] = self.heights
        other.filled = self.filled
        return other

    @property
    def game_over(self) -> bool:
        """Whether a placed piece sticks out above the top row (no further placement is possible)."""
        return bool(self.heights.max() > self.height)

    def _check_live(self) -> None:
        if self.game_over:
            raise ValueError("board: the game is over (a piece sticks out above the top row); start a new board")

    def afterstates(self, piece: str | int, features: str = "bt22") -> Afterstates:
        """Every placement of ``piece`` (a letter or 0–6) with its rows cleared and features."""
        self._check_live()
        p = piece if isinstance(piece, (int, np.integer)) else piece_index(piece)
        if not 0 <= int(p) < len(PIECE_NAMES):
            raise ValueError(f"piece: index must be 0–6, got {p}")
        code = feature_code(features)
        n_max = int(K.max_placements(self.width))
        feats = np.zeros((n_max, int(K.n_features(code, self.width))))
        info = np.zeros((n_max, 4), dtype=np.int64)
        n = K.afterstates(code, self.rows, self.heights, self.filled, self.width, self.height, int(p),
                          self._srows, self._sheights, self._scols, feats, info)
        return Afterstates(piece=PIECE_NAMES[int(p)], orientation=info[:n, 0].copy(), column=info[:n, 1].copy(),
                           rows_cleared=info[:n, 2].copy(), game_over=info[:n, 3].astype(bool),
                           features=feats[:n].copy(), feature_names=feature_names(features, self.width))

    def place(self, piece: str | int, orientation: int, column: int) -> tuple[int, bool]:
        """Drop a piece (in place); returns (rows cleared, game over). The placement must exist."""
        self._check_live()
        p = piece if isinstance(piece, (int, np.integer)) else piece_index(piece)
        if not 0 <= p < len(PIECE_NAMES):
            raise ValueError(f"piece: must be 0–{len(PIECE_NAMES) - 1} or one of {', '.join(PIECE_NAMES)}, got {piece}")
        if not 0 <= orientation < int(N_ORIENT[p]):
            raise ValueError(f"orientation: piece {PIECE_NAMES[p]} has orientations 0–{int(N_ORIENT[p]) - 1}, "
                             f"got {orientation}")
        w = int(OR_WIDTH[int(ORIENT_OFFSET[p]) + orientation])
        if not 0 <= column <= self.width - w:
            raise ValueError(f"column: must be 0–{self.width - w} for this orientation, got {column}")
        lines, over, filled = K.place(self.rows, self.heights, self.filled, self.width, self.height, int(p),
                                      int(orientation), int(column))
        self.filled = int(filled)
        return int(lines), bool(over)
