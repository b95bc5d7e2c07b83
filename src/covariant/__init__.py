"""covariant — covariant (natural) policy search after Bagnell & Schneider, *Covariant Policy Search* (IJCAI 2003).

One pipeline for every problem: objectives, policies, samplers, batches, estimators, updates and the one loop
(:mod:`covariant.loop`); exact analysis (:mod:`covariant.exact`); training from settings (:mod:`covariant.training`).
The flow and the protocols are in docs/architecture.md.
"""

from covariant.envs import register_envs
from covariant.estimators import EstimatorSettings, Reduction, estimate
from covariant.exact import ExactAnalysis, analyze, objective_value
from covariant.metric import BlockDiagonalMetric, DenseMetric, Metric, natural_gradient
from covariant.models import FiniteModel, load_model, random_model, two_state_mdp
from covariant.objectives import AverageReward, Discounted, FiniteHorizon, Objective
from covariant.batch import PathSums, StepBatch
from covariant.samplers import FiniteModelSampler, StreamKey
from covariant.solvers import SolveResult, solve
from covariant.policies import (FinitePolicy, LinearGaussianPolicy, LinearReparameterizedPolicy,
                                LinearSoftmaxFeaturePolicy, LinearSoftmaxPolicy, Policy, ReparameterizedPolicy,
                                ScaledPolicy, TabularSoftmaxPolicy)

__version__ = "0.1.0"

register_envs()

__all__ = ["AverageReward", "BlockDiagonalMetric", "DenseMetric", "Discounted", "EstimatorSettings", "ExactAnalysis",
           "FiniteHorizon", "FiniteModel", "FiniteModelSampler", "FinitePolicy", "LinearGaussianPolicy",
           "LinearReparameterizedPolicy", "LinearSoftmaxFeaturePolicy", "LinearSoftmaxPolicy", "Metric", "Objective",
           "PathSums", "Policy", "Reduction", "ReparameterizedPolicy", "ScaledPolicy", "SolveResult", "StepBatch",
           "StreamKey", "TabularSoftmaxPolicy", "__version__", "analyze", "estimate", "load_model", "natural_gradient",
           "objective_value", "random_model", "solve", "two_state_mdp"]
