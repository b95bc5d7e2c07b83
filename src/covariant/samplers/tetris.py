"""Tetris games as a sampler: the compiled simulator plays the games of a keyed batch and reduces each in place.

Game i of the batch keyed by (seed, key) is seeded by the i-th 64-bit word of the key's stream
(:func:`~covariant.samplers.streams.path_words`) and runs its own SplitMix64 stream in compiled code
(:mod:`covariant.tetris.simulator`), so any split of a batch over threads or workers plays the same games. The kernel
keeps no steps: it returns per-game sums (:class:`~covariant.batch.PathSums`) — Σ_t ψ_t, Σ_t ψ_t R^β_t,
Σ_t Cov_π[φ(s_t, ·)], Σ_t R^β_t, the lines and the decision steps — and checks candidate steps by replaying the same
games (:meth:`TetrisSampler.trial_sums`). The objective is the episodic mean of rows cleared per game."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.batch import PathSums, StepBatch, TrialSums
from covariant.estimators import Reduction
from covariant.policies.base import check_theta
from covariant.samplers.base import SamplerBase
from covariant.samplers.streams import StreamKey, check_count, path_words
from covariant.tetris.board import parse_board_size
from covariant.tetris.features import feature_code, n_features

__all__ = ["TetrisSampler"]


class TetrisSampler(SamplerBase):
    """Games of Tetris on a ``board`` (width, height) with the ``features`` set, cut after ``max_pieces`` pieces
    when > 0, under a :class:`~covariant.tetris.policy.GibbsPolicy`."""

    keeps_paths = False  # a step check replays the games in the kernel

    def __init__(self, features: str = "bcts", board: tuple[int, int] | str = (10, 20), max_pieces: int = 0) -> None:
        feature_code(features)
        self.features = features
        self.board = parse_board_size(board if isinstance(board, str) else f"{board[0]}x{board[1]}", "board")
        self.max_pieces = check_count(max_pieces, "max_pieces", 0)
        self.n_params = n_features(features, self.board[0])

    def check_policy(self, policy: Any) -> None:
        """The policy must be a Gibbs policy over this feature set's vectors."""
        from covariant.tetris.policy import GibbsPolicy
        if not isinstance(policy, GibbsPolicy) or policy.n_params != self.n_params:
            raise ValueError(f"policy: Tetris with the {self.features} features on a {self.board[0]}-wide board needs "
                             f"a GibbsPolicy over {self.n_params} features, got {policy!r}")

    def sample(self, policy: Any, theta: ArrayLike, n_paths: int, rng: np.random.Generator | StreamKey,
               first_path: int = 0) -> StepBatch:
        raise ValueError("gather: Tetris games are reduced to per-game sums in compiled code; they keep no steps "
                         "(use gather 'statistics')")

    def _seeds(self, n_paths: int, rng: Any, first_path: int) -> NDArray[np.uint64]:
        if not isinstance(rng, StreamKey):
            raise ValueError("rng: Tetris games are seeded from a StreamKey")
        return path_words(rng, check_count(first_path, "first_path", 0), check_count(n_paths, "episodes"))

    def sample_sums(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, reduction: Reduction,
                    first_path: int = 0) -> PathSums:
        from covariant.tetris.simulator import learning_sums
        self.check_policy(policy)
        if reduction.critic == "nac" or reduction.start_features != "constant":
            raise ValueError("method: Tetris has no finite observations for a state-value critic; use 'enac' with "
                             "constant start features")
        reduction.check_sums()
        theta = check_theta(theta, self.n_params)
        games = learning_sums(theta, self.features, self._seeds(n_paths, rng, first_path), board=self.board,
                              beta=reduction.settings.trace(reduction.objective), max_pieces=self.max_pieces)
        lines, steps, z = games.lines.astype(np.float64), games.steps.astype(np.int64), games.score_sums
        if reduction.settings.estimator == "reinforce":
            signal, unit, total, count = lines[:, None] * z, z, lines, np.ones_like(lines)
        else:
            signal, unit, total, count = games.trace_sums, z, games.return_sums, steps.astype(np.float64)
        constant = reduction.settings.baseline != "none"
        return PathSums(values=lines, lengths=steps, terminated=~games.truncated, signal_scores=signal,
                        unit_scores=unit if constant else None, baseline_total=total if constant else None,
                        baseline_count=count if constant else None, scores=z, returns=lines, metric_scores=z,
                        fisher=games.fisher_sums, metric_weight=steps.astype(np.float64), critic_scores=z,
                        critic_returns=lines,
                        summary={"pieces": int(games.pieces.sum()), "truncated_games": int(games.truncated.sum()),
                                 "afterstates": int(games.afterstates.sum())})

    def trial_sums(self, policy: Any, theta: ArrayLike, trials: NDArray[np.float64], n_paths: int,
                   rng: StreamKey, reduction: Reduction, first_path: int = 0) -> TrialSums:
        from covariant.tetris.simulator import trial_sums
        self.check_policy(policy)
        replay = trial_sums(check_theta(theta, self.n_params), np.asarray(trials, dtype=np.float64), self.features,
                            self._seeds(n_paths, rng, first_path), board=self.board,
                            beta=reduction.settings.trace(reduction.objective), max_pieces=self.max_pieces)
        if reduction.settings.estimator == "reinforce":
            lines = replay.lines.astype(np.float64)[:, None]
            return TrialSums(kl=replay.kl, signal=lines * replay.ratio_sum, unit=replay.ratio_sum)
        return TrialSums(kl=replay.kl, signal=replay.ratio_trace, unit=replay.ratio_sum)

    def play(self, theta: ArrayLike, n_games: int, key: StreamKey, board: tuple[int, int] | None = None,
             greedy: bool = True, max_pieces: int | None = None) -> dict[str, Any]:
        """The summary of ``n_games`` games seeded from ``key`` (greedy by default), e.g. for evaluations."""
        from covariant.tetris.simulator import play_games
        return play_games(check_theta(theta, self.n_params), self.features, None, None, board=board or self.board,
                          greedy=greedy, max_pieces=self.max_pieces if max_pieces is None else max_pieces,
                          seeds=path_words(key, 0, check_count(n_games, "games"))).summary()
