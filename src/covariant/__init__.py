"""covariant — covariant (natural) policy search after Bagnell & Schneider, *Covariant Policy Search* (IJCAI 2003).

One pipeline for every problem (docs/architecture.md):

* :mod:`covariant.objectives` — the finite-horizon, average-reward and discounted objectives as values;
* :mod:`covariant.policies` — the one policy protocol: softmax, linear Gaussian, reparameterizations;
* :mod:`covariant.samplers` — keyed batches from finite models, Gymnasium environments and Tetris, on Ray too;
* :mod:`covariant.batch`, :mod:`covariant.estimators`, :mod:`covariant.critics` — per-step paths and per-path
  sums; J, ∇J and the path metric (Algorithm 1, Theorems 1–2); compatible critics (§5);
* :mod:`covariant.metric`, :mod:`covariant.solvers`, :mod:`covariant.updates` — the natural direction G⁺∇J and
  the step rules;
* :mod:`covariant.loop` — the one training loop; :mod:`covariant.exact` — exact analysis and exact oracles;
* :mod:`covariant.training` — training from settings, as the ``covariant`` command does.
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
