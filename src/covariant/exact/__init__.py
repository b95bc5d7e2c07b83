"""Exact analysis: finite models (:mod:`covariant.exact.finite`), linear-quadratic problems
(:mod:`covariant.exact.lqr`), and exact oracles that feed the training loop (:mod:`covariant.exact.oracles`)."""

from covariant.exact.finite import (ExactAnalysis, ObjectiveSolution, analyze, closed_classes,
                                    compatible_critic_weights, compatible_regression_problem, discounted_occupancy,
                                    finite_horizon_state_distributions, objective_value, policy_reward,
                                    policy_transition, solve_objective, state_policy, stationary_distribution)

__all__ = ["ExactAnalysis", "ObjectiveSolution", "analyze", "closed_classes", "compatible_critic_weights",
           "compatible_regression_problem", "discounted_occupancy", "finite_horizon_state_distributions",
           "objective_value", "policy_reward", "policy_transition", "solve_objective", "state_policy",
           "stationary_distribution"]
