"""Linear-quadratic problems: exact J, ∇J and path metric under linear Gaussian policies, and the Gymnasium envs."""

from covariant.lqr.analysis import (
    METRIC_WEIGHTINGS,
    LQRAnalysis,
    LQRProblem,
    analyze_lqr,
    best_linear_gain,
    kakade_lqr,
    lqr_cost,
    lqr_gradient,
    lqr_metric,
    lqr_value,
    mushroom_lqr,
    optimal_control,
    state_moments,
)

__all__ = [
    "METRIC_WEIGHTINGS",
    "LQRAnalysis",
    "LQRProblem",
    "analyze_lqr",
    "best_linear_gain",
    "kakade_lqr",
    "lqr_cost",
    "lqr_gradient",
    "lqr_metric",
    "lqr_value",
    "mushroom_lqr",
    "optimal_control",
    "state_moments",
]
