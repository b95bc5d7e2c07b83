"""Many games at once: greedy or Gibbs-policy play, and the per-game sums the learner needs.

All randomness comes from the caller's ``numpy.random.Generator``: one 63-bit seed per game is drawn from it and
each game runs its own SplitMix64 stream in compiled code, so a seed gives the same games on any number of
threads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.tetris import _kernels as K
from covariant.tetris.board import _check_size, parse_board_size
from covariant.tetris.features import feature_code, n_features

__all__ = ["GameBatch", "LearningBatch", "game_seeds", "play_games", "sample_learning_batch", "set_threads"]


@dataclass(frozen=True, eq=False)
class GameBatch:
    """Per-game outcomes: rows cleared, pieces placed, afterstates evaluated, whether cut at ``max_pieces``."""

    lines: NDArray[np.int64]
    pieces: NDArray[np.int64]
    afterstates: NDArray[np.int64]
    truncated: NDArray[np.bool_]

    @property
    def n_games(self) -> int:
        return int(self.lines.shape[0])

    def summary(self) -> dict[str, float | int]:
        """Mean, standard error, median, min and max lines; pieces and afterstates in total."""
        lines = self.lines.astype(np.float64)
        n = lines.size
        se = float(lines.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
        return {"games": n, "mean_lines": float(lines.mean()), "stderr_lines": se,
                "median_lines": float(np.median(lines)), "min_lines": int(self.lines.min()),
                "max_lines": int(self.lines.max()), "pieces": int(self.pieces.sum()),
                "afterstates": int(self.afterstates.sum()), "truncated_games": int(self.truncated.sum())}


@dataclass(frozen=True, eq=False)
class LearningBatch(GameBatch):
    """A :class:`GameBatch` plus, per game i, the sums over its decision steps t (see
    :func:`covariant.tetris._kernels.play_game`): ``score_sums[i] = Σ_t ψ_t``, ``trace_sums[i] = Σ_t ψ_t R^β_t``
    with R^β_t = Σ_{t'≥t} β^{t'−t} r_{t'}, ``fisher_sums[i] = Σ_t Cov_π[φ(s_t, ·)]``, ``return_sums[i] = Σ_t R^β_t``
    and ``steps[i]`` the number of decision steps."""

    score_sums: NDArray[np.float64] = None  # type: ignore[assignment]
    trace_sums: NDArray[np.float64] = None  # type: ignore[assignment]
    fisher_sums: NDArray[np.float64] = None  # type: ignore[assignment]
    return_sums: NDArray[np.float64] = None  # type: ignore[assignment]
    steps: NDArray[np.int64] = None  # type: ignore[assignment]


def game_seeds(rng: np.random.Generator, n_games: int) -> NDArray[np.uint64]:
    """One 63-bit seed per game from the run's generator."""
    return rng.integers(0, 2 ** 63 - 1, size=n_games, dtype=np.int64).astype(np.uint64)


def _check_common(theta: ArrayLike, features: str, n_games: int, width: int, height: int,
                  max_pieces: int) -> tuple[NDArray[np.float64], int]:
    code = feature_code(features)
    _check_size(width, height)
    d = n_features(features, width)
    th = np.ascontiguousarray(theta, dtype=np.float64)
    if th.shape != (d,):
        raise ValueError(f"weights: the {features} features on a {width}-wide board need {d} weights, "
                         f"got shape {th.shape}")
    if not np.all(np.isfinite(th)):
        raise ValueError("weights: contain non-finite values")
    if isinstance(n_games, bool) or int(n_games) != n_games or n_games < 1:
        raise ValueError(f"games: must be an integer >= 1, got {n_games!r}")
    if isinstance(max_pieces, bool) or int(max_pieces) != max_pieces or max_pieces < 0:
        raise ValueError(f"max_pieces: must be an integer >= 0 (0: no limit), got {max_pieces!r}")
    return th, code


def _run(theta, code, width, height, seeds, greedy, max_pieces, learn, beta, parallel):
    d = theta.shape[0]
    n = seeds.shape[0]
    dz = d if learn else 1
    z = np.zeros((n, dz))
    y = np.zeros((n, dz))
    f = np.zeros((n, dz, dz))
    stats = np.zeros((n, K.N_STATS))
    threads = numba.get_num_threads()
    if not parallel:
        numba.set_num_threads(1)
    try:
        # Game lengths vary by orders of magnitude: hand out games one at a time instead of in equal blocks.
        with numba.parallel_chunksize(1):
            K.play_games(theta, code, width, height, seeds, greedy, max_pieces, learn, beta, z, y, f, stats)
    finally:
        numba.set_num_threads(threads)
    return z, y, f, stats


def play_games(theta: ArrayLike, features: str, n_games: int, rng: np.random.Generator,
               board: str | tuple[int, int] = (10, 20), greedy: bool = True, max_pieces: int = 0,
               parallel: bool = True) -> GameBatch:
    """Play ``n_games`` games with weights θ: the greedy policy argmax_a θᵀφ(s, a) (``greedy``) or the Gibbs
    policy π(a|s) ∝ exp(θᵀφ(s, a)); ``max_pieces`` > 0 stops a game after that many pieces."""
    width, height = parse_board_size(board) if isinstance(board, str) else board
    th, code = _check_common(theta, features, n_games, width, height, max_pieces)
    _, _, _, stats = _run(th, code, width, height, game_seeds(rng, n_games), bool(greedy), int(max_pieces),
                          False, 1.0, parallel)
    return GameBatch(lines=stats[:, K.ST_LINES].astype(np.int64), pieces=stats[:, K.ST_PIECES].astype(np.int64),
                     afterstates=stats[:, K.ST_AFTERSTATES].astype(np.int64),
                     truncated=stats[:, K.ST_TRUNCATED] > 0)


def sample_learning_batch(theta: ArrayLike, features: str, n_games: int, rng: np.random.Generator,
                          board: str | tuple[int, int] = (10, 20), beta: float = 1.0, max_pieces: int = 0,
                          parallel: bool = True) -> LearningBatch:
    """Games under the Gibbs policy with the per-game score, return-weighted score and Fisher sums."""
    width, height = parse_board_size(board) if isinstance(board, str) else board
    th, code = _check_common(theta, features, n_games, width, height, max_pieces)
    if not (isinstance(beta, (int, float)) and 0.0 < beta <= 1.0):
        raise ValueError(f"beta: must be in (0, 1], got {beta!r}")
    z, y, f, stats = _run(th, code, width, height, game_seeds(rng, n_games), False, int(max_pieces), True,
                          float(beta), parallel)
    return LearningBatch(lines=stats[:, K.ST_LINES].astype(np.int64), pieces=stats[:, K.ST_PIECES].astype(np.int64),
                         afterstates=stats[:, K.ST_AFTERSTATES].astype(np.int64),
                         truncated=stats[:, K.ST_TRUNCATED] > 0, score_sums=z, trace_sums=y, fisher_sums=f,
                         return_sums=stats[:, K.ST_BASELINE_SUM].copy(),
                         steps=stats[:, K.ST_LEARN_STEPS].astype(np.int64))


def set_threads(n: int | None) -> int:
    """Use ``n`` numba threads (None: all available); returns the number in use."""
    top = numba.config.NUMBA_NUM_THREADS
    numba.set_num_threads(top if n is None else max(1, min(int(n), top)))
    return numba.get_num_threads()
