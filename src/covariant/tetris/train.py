"""Vanilla and natural policy gradient for the Gibbs policy over Tetris afterstates.

Each iteration (Kakade 2002, §4; Bagnell & Schneider 2003, §2.4 and Theorem 1):

    N games under π_θ → per-game sums (compiled) → g (GPOMDP with a mean baseline)
      → G = mean over visited states of Cov_π[φ] → direction g or G⁺g (covariant.solvers.solve)
      → Δθ by a step rule of covariant.steps (constant or fixed metric length).

The gradient estimate is g = (1/N) Σ_i Σ_t ψ_{i,t} (R^β_{i,t} − b), with ψ the score φ(s, a) − E_π[φ],
R^β_t = Σ_{t'≥t} β^{t'−t} r_{t'} the (optionally β-discounted) rows cleared from step t on, and b the mean of R^β
over all visited steps (a constant baseline, so the estimate stays unbiased for β = 1: the gradient of the mean
rows cleared per game). Games start from an empty board and end at game over (or after ``max_pieces``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import DenseMetric
from covariant.solvers import SOLVER_METHODS, solve
from covariant.steps import Step, constant_step, metric_length_step
from covariant.tetris.board import parse_board_size
from covariant.tetris.features import FEATURE_SETS, feature_names, n_features
from covariant.tetris.simulator import LearningBatch, play_games, sample_learning_batch

__all__ = ["TETRIS_METHODS", "TETRIS_STEP_RULES", "TetrisTrainConfig", "TetrisTrainResult",
           "gradient_estimate", "per_step_metric", "train_tetris"]

TETRIS_METHODS: tuple[str, ...] = ("vanilla", "natural")
TETRIS_STEP_RULES: tuple[str, ...] = ("constant", "metric-length")


@dataclass(frozen=True)
class TetrisTrainConfig:
    """Every setting of a Tetris training run.

    Attributes:
        features: ``bt22``, ``dellacherie`` or ``bcts``.
        method: ``natural`` (step along G⁺g) or ``vanilla`` (along g).
        iterations: number of steps.
        games: games sampled per iteration.
        board: training board as (width, height).
        step_rule: ``metric-length`` (Δθ = ε d/√(dᵀGd), every step the same length in the metric) or
            ``constant`` (Δθ = α d).
        step_size: ε or α.
        beta: discount of the rows cleared after a decision in the gradient (1: undiscounted, unbiased).
        baseline: ``mean`` (b = mean R^β over visited steps) or ``none``.
        solver, damping: see :func:`covariant.solvers.solve`.
        max_pieces: stop each training game after this many pieces (0: play to the end).
        eval_every, eval_games, eval_board, eval_max_pieces: every ``eval_every`` iterations (0: never) play
            ``eval_games`` greedy games on ``eval_board`` (default: the training board).
        seed: seeds the one ``numpy.random.Generator`` of the run.
    """

    features: str = "bcts"
    method: str = "natural"
    iterations: int = 50
    games: int = 100
    board: tuple[int, int] = (10, 20)
    step_rule: str = "metric-length"
    step_size: float = 0.2
    beta: float = 1.0
    baseline: str = "mean"
    solver: str = "auto"
    damping: float = 0.0
    max_pieces: int = 0
    eval_every: int = 0
    eval_games: int = 10
    eval_board: tuple[int, int] | None = None
    eval_max_pieces: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        def integer(name: str, minimum: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
                raise ValueError(f"{name}: must be an integer >= {minimum}, got {v!r}")

        if self.features not in FEATURE_SETS:
            raise ValueError(f"features: unknown '{self.features}' (choose from {', '.join(FEATURE_SETS)})")
        if self.method not in TETRIS_METHODS:
            raise ValueError(f"method: unknown '{self.method}' (choose from {', '.join(TETRIS_METHODS)})")
        if self.step_rule not in TETRIS_STEP_RULES:
            raise ValueError(f"step_rule: '{self.step_rule}' is not available for Tetris (choose from "
                             f"{', '.join(TETRIS_STEP_RULES)})")
        if self.solver not in SOLVER_METHODS:
            raise ValueError(f"solver: unknown '{self.solver}' (choose from {', '.join(SOLVER_METHODS)})")
        if self.baseline not in ("mean", "none"):
            raise ValueError(f"baseline: must be 'mean' or 'none', got {self.baseline!r}")
        integer("iterations", 0)
        integer("games", 2)
        integer("max_pieces", 0)
        integer("eval_every", 0)
        integer("eval_games", 1)
        integer("eval_max_pieces", 0)
        integer("seed", 0)
        for name in ("board", "eval_board"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, str):
                object.__setattr__(self, name, parse_board_size(value, name))
            else:
                object.__setattr__(self, name, parse_board_size(f"{value[0]}x{value[1]}", name))
        if not (isinstance(self.step_size, (int, float)) and math.isfinite(self.step_size) and self.step_size > 0):
            raise ValueError(f"step_size: must be a finite number > 0, got {self.step_size!r}")
        if not (isinstance(self.beta, (int, float)) and 0.0 < self.beta <= 1.0):
            raise ValueError(f"beta: must be in (0, 1], got {self.beta!r}")
        if not (isinstance(self.damping, (int, float)) and math.isfinite(self.damping) and self.damping >= 0):
            raise ValueError(f"damping: must be a finite number >= 0, got {self.damping!r}")

    @property
    def n_params(self) -> int:
        return n_features(self.features, self.board[0])

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            out[f.name] = f"{v[0]}x{v[1]}" if f.name in ("board", "eval_board") else v
        return out


@dataclass(frozen=True)
class TetrisTrainResult:
    theta: NDArray[np.float64]
    history: tuple[dict[str, Any], ...]
    config: TetrisTrainConfig
    wall_time: float


def gradient_estimate(batch: LearningBatch, baseline: str = "mean") -> tuple[NDArray[np.float64],
                                                                            NDArray[np.float64], float]:
    """(g, its standard errors, b): g = (1/N) Σ_i (Σ_t ψ_t R^β_t − b Σ_t ψ_t), b = Σ_i Σ_t R^β_t / Σ_i T_i
    (GPOMDP, Baxter & Bartlett 2001, with a constant baseline; Williams 1992 for its unbiasedness)."""
    steps = float(batch.steps.sum())
    b = float(batch.return_sums.sum() / steps) if (baseline == "mean" and steps > 0) else 0.0
    per_game = batch.trace_sums - b * batch.score_sums
    n = per_game.shape[0]
    return per_game.mean(axis=0), per_game.std(axis=0, ddof=1) / math.sqrt(n), b


def per_step_metric(batch: LearningBatch) -> DenseMetric:
    """G = Σ_i Σ_t Cov_π[φ(s_{i,t}, ·)] / Σ_i T_i: the per-step average-reward metric (Theorem 1: Σ_s d(s) F(s)
    with d the visit frequencies)."""
    steps = max(int(batch.steps.sum()), 1)
    return DenseMetric(batch.fisher_sums.sum(axis=0) / steps)


def _step(config: TetrisTrainConfig, direction: NDArray[np.float64], metric: DenseMetric) -> Step:
    if config.step_rule == "constant":
        return constant_step(direction, config.step_size, metric)
    return metric_length_step(direction, metric, config.step_size)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def train_tetris(config: TetrisTrainConfig, theta0: ArrayLike | None = None, rng: np.random.Generator | None = None,
                 on_iteration: Callable[[dict[str, Any]], None] | None = None) -> TetrisTrainResult:
    """Run ``config.iterations`` steps from θ₀ (default 0, the uniform policy) and return θ and the history.

    Each record: ``iteration``, ``mean_lines`` ± ``stderr_lines`` (stochastic policy at θ before the step),
    ``median_lines``, ``max_lines``, ``pieces``, ``steps``, ``baseline``, ``grad_norm``, ``natural_sq``
    (gᵀG⁺g), ``step_metric_length``, ``expected_improvement`` (gᵀΔθ), ``solver``, ``solver_residual``,
    ``accepted``, ``reason``, ``theta_norm``, ``total_games``, ``total_pieces``, ``wall_time`` (cumulative), and
    every ``eval_every`` iterations ``greedy_mean_lines`` ± ``greedy_stderr_lines`` (evaluated after the step).
    """
    rng = np.random.default_rng(config.seed) if rng is None else rng
    d = config.n_params
    theta = np.zeros(d) if theta0 is None else np.array(theta0, dtype=np.float64)
    if theta.shape != (d,):
        raise ValueError(f"theta: expected {d} weights, got shape {theta.shape}")
    history: list[dict[str, Any]] = []
    total_games = 0
    total_pieces = 0
    started = time.perf_counter()
    for k in range(config.iterations):
        batch = sample_learning_batch(theta, config.features, config.games, rng, board=config.board,
                                      beta=config.beta, max_pieces=config.max_pieces)
        total_games += batch.n_games
        total_pieces += int(batch.pieces.sum())
        g, g_se, b = gradient_estimate(batch, config.baseline)
        metric = per_step_metric(batch)
        solved = solve(metric, g, method=config.solver, damping=config.damping)
        if config.method == "natural":
            step = (_step(config, solved.x, metric) if solved.converged else
                    Step(delta=np.zeros(d), accepted=False,
                         reason=f"solver {solved.method}: {solved.message or 'did not converge'}"))
        else:
            step = _step(config, g, metric)
        summary = batch.summary()
        if step.accepted:
            theta = theta + step.delta
        record: dict[str, Any] = {
            "iteration": k,
            "mean_lines": summary["mean_lines"],
            "stderr_lines": _finite(summary["stderr_lines"]),
            "median_lines": summary["median_lines"],
            "max_lines": summary["max_lines"],
            "pieces": int(batch.pieces.sum()),
            "steps": int(batch.steps.sum()),
            "truncated_games": summary["truncated_games"],
            "baseline": b,
            "grad_norm": float(np.linalg.norm(g)),
            "grad_stderr_norm": float(np.linalg.norm(g_se)),
            "natural_sq": _finite(float(g @ solved.x)),
            "step_metric_length": _finite(step.metric_length) if step.accepted else 0.0,
            "expected_improvement": float(g @ step.delta),
            "solver": solved.method,
            "solver_residual": _finite(solved.residual),
            "accepted": bool(step.accepted),
            "reason": step.reason,
            "theta_norm": float(np.linalg.norm(theta)),
            "total_games": total_games,
            "total_pieces": total_pieces,
        }
        if config.eval_every and ((k + 1) % config.eval_every == 0 or k + 1 == config.iterations):
            ev = play_games(theta, config.features, config.eval_games, rng,
                            board=config.eval_board or config.board, greedy=True,
                            max_pieces=config.eval_max_pieces).summary()
            record["greedy_mean_lines"] = ev["mean_lines"]
            record["greedy_stderr_lines"] = _finite(ev["stderr_lines"])
        record["wall_time"] = time.perf_counter() - started
        history.append(record)
        if on_iteration is not None:
            on_iteration(record)
    return TetrisTrainResult(theta=theta, history=tuple(history), config=config,
                             wall_time=time.perf_counter() - started)


def weights_document(result: TetrisTrainResult, **extra: Any) -> dict[str, Any]:
    """The JSON form of learned weights: features, board, names, θ and how they were obtained."""
    cfg = result.config
    last = result.history[-1] if result.history else {}
    return {"features": cfg.features, "train_board": f"{cfg.board[0]}x{cfg.board[1]}",
            "feature_names": list(feature_names(cfg.features, cfg.board[0])), "weights": result.theta.tolist(),
            "method": cfg.method, "iterations": len(result.history), "games_per_iteration": cfg.games,
            "total_games": last.get("total_games", 0), "total_pieces": last.get("total_pieces", 0),
            "wall_time_s": round(result.wall_time, 3), "seed": cfg.seed, "config": cfg.to_dict(), **extra}
