"""``covariant/Tetris-v0``: the bitboard simulator as a Gymnasium environment with placement actions.

An action is an index into the current piece's placements, in the simulator's order (orientation-major, then
leftmost column); indices beyond the piece's placements are invalid and masked in ``info["action_mask"]``;
taking one ends the episode like a losing placement (terminated, reward 0, ``info["invalid_action"]`` True).
Observation: ``{"board": (H, W) int8 cells, top row first, "piece": 0–6}`` (I, O, T, S, Z, L, J). The reward is
the number of rows cleared; the episode terminates when the chosen piece sticks out above the top row.
``info`` also carries every placement's afterstate features (``afterstate_features``, zero rows past the valid
ones), ``rows_cleared`` and ``game_over`` per placement, and ``placements`` ((orientation, column) pairs), so
a learner can score afterstates without its own simulator. Pieces come from the environment's ``np_random``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from covariant.tetris import _kernels as K
from covariant.tetris.board import Afterstates, Board
from covariant.tetris.features import feature_code, n_features
from covariant.tetris.pieces import PIECE_NAMES

__all__ = ["TetrisEnv"]


class TetrisEnv(gym.Env):
    """Tetris with placement actions, an action mask and afterstate features (see the module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi"]}

    def __init__(self, width: int = 10, height: int = 20, features: str = "bcts", render_mode: str | None = None,
                 max_pieces: int | None = None) -> None:
        feature_code(features)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: must be one of {self.metadata['render_modes']} or None, "
                             f"got {render_mode!r}")
        self.board = Board(width, height)
        self.features = features
        self.render_mode = render_mode
        self.max_pieces = max_pieces
        self.n_max = int(K.max_placements(width))
        self.n_features = n_features(features, width)
        self.action_space = spaces.Discrete(self.n_max)
        self.observation_space = spaces.Dict({"board": spaces.Box(0, 1, shape=(height, width), dtype=np.int8),
                                              "piece": spaces.Discrete(len(PIECE_NAMES))})
        self.piece = self.pieces = self.lines = 0
        self._after: Afterstates | None = None

    def _draw(self) -> None:
        self.piece = int(self.np_random.integers(len(PIECE_NAMES)))
        self._after = self.board.afterstates(self.piece, self.features)

    def _obs(self) -> dict[str, Any]:
        return {"board": self.board.cells().astype(np.int8), "piece": self.piece}

    def _info(self) -> dict[str, Any]:
        a = self._after
        assert a is not None
        n, size = len(a), self.n_max
        mask, feats = np.zeros(size, dtype=np.int8), np.zeros((size, self.n_features))
        mask[:n], feats[:n] = 1, a.features
        placements = np.full((size, 2), -1, dtype=np.int64)
        placements[:n, 0], placements[:n, 1] = a.orientation, a.column
        cleared, over = np.zeros(size, dtype=np.int64), np.zeros(size, dtype=bool)
        cleared[:n], over[:n] = a.rows_cleared, a.game_over
        return {"action_mask": mask, "afterstate_features": feats, "placements": placements, "rows_cleared": cleared,
                "game_over": over, "piece_name": PIECE_NAMES[self.piece], "lines": self.lines, "pieces": self.pieces,
                "invalid_action": False}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.board = Board(self.board.width, self.board.height)
        self.pieces = self.lines = 0
        self._draw()
        return self._obs(), self._info()

    def step(self, action: int):
        a = self._after
        if a is None:
            raise RuntimeError("step: call reset() first")
        if self.board.game_over:
            raise RuntimeError("step: the game is over; call reset()")
        action = int(action)
        if not 0 <= action < len(a):
            return self._obs(), 0.0, True, False, {**self._info(), "invalid_action": True}
        lines, over = self.board.place(self.piece, int(a.orientation[action]), int(a.column[action]))
        self.pieces += 1
        self.lines += lines
        truncated = self.max_pieces is not None and self.pieces >= self.max_pieces and not over
        if over:  # nothing can be placed any more: keep the last afterstates for the final info
            return self._obs(), float(lines), True, False, self._info()
        self._draw()
        return self._obs(), float(lines), False, bool(truncated), self._info()

    def render(self) -> str | None:
        return self.board.to_text() if self.render_mode == "ansi" else None
