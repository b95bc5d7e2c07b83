"""covariant — covariant (natural) policy search after Bagnell & Schneider, *Covariant Policy Search* (IJCAI 2003).

The main entry points:

* :mod:`covariant.models` — finite MDPs/POMDPs (:class:`FiniteModel`, :func:`load_model`);
* :mod:`covariant.policies` — the :class:`Policy` protocol, softmax policies and reparameterizations;
* :mod:`covariant.exact` — exact J, ∇J, path metrics and natural gradients (:func:`analyze`);
* :mod:`covariant.metric` — metric representations and the natural gradient G⁺∇J;
* :mod:`covariant.samplers`, :mod:`covariant.estimators`, :mod:`covariant.solvers` — sampled paths, gradient and
  metric estimators, linear solvers for the natural direction;
* :mod:`covariant.steps` and :mod:`covariant.algorithms` — step rules, exact ascent and the training loop
  (:func:`train` with a :class:`TrainConfig`).
"""

from covariant.envs import register_envs
from covariant.algorithms import TrainConfig, TrainResult, exact_ascent, train
from covariant.estimators import EstimatorSettings, estimate
from covariant.exact import ExactAnalysis, analyze, objective_value
from covariant.metric import BlockDiagonalMetric, DenseMetric, Metric, natural_gradient
from covariant.models import FiniteModel, load_model, random_model, two_state_mdp
from covariant.objectives import Objective
from covariant.paths import PathBatch
from covariant.samplers import FiniteModelSampler, StreamKey
from covariant.solvers import SolveResult, solve
from covariant.policies import (
    LinearGaussianPolicy,
    LinearReparameterizedPolicy,
    LinearSoftmaxPolicy,
    Policy,
    ReparameterizedPolicy,
    ScaledPolicy,
    TabularSoftmaxPolicy,
)

__version__ = "0.1.0"

register_envs()

__all__ = [
    "BlockDiagonalMetric",
    "DenseMetric",
    "EstimatorSettings",
    "ExactAnalysis",
    "FiniteModel",
    "FiniteModelSampler",
    "LinearGaussianPolicy",
    "LinearReparameterizedPolicy",
    "LinearSoftmaxPolicy",
    "Metric",
    "Objective",
    "PathBatch",
    "Policy",
    "ReparameterizedPolicy",
    "ScaledPolicy",
    "SolveResult",
    "StreamKey",
    "TabularSoftmaxPolicy",
    "TrainConfig",
    "TrainResult",
    "__version__",
    "analyze",
    "estimate",
    "exact_ascent",
    "load_model",
    "natural_gradient",
    "objective_value",
    "random_model",
    "solve",
    "train",
    "two_state_mdp",
]
