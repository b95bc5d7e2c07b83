"""Linear-quadratic problems: exact J, ∇J and path metric under linear Gaussian policies (:mod:`covariant.exact.lqr`),
and the Gymnasium envs (:mod:`covariant.lqr.env`)."""

from covariant.exact.lqr import (METRIC_WEIGHTINGS, LQRAnalysis, LQRProblem, analyze_lqr, best_linear_gain, kakade_lqr,
                                 lqr_cost, lqr_gradient, lqr_kl, lqr_metric, lqr_value, mushroom_lqr, optimal_control,
                                 state_moments)

__all__ = ["METRIC_WEIGHTINGS", "LQRAnalysis", "LQRProblem", "analyze_lqr", "best_linear_gain", "kakade_lqr",
           "lqr_cost", "lqr_gradient", "lqr_kl", "lqr_metric", "lqr_value", "mushroom_lqr", "optimal_control",
           "state_moments"]
