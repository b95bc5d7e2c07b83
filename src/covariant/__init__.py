"""covariant — covariant (natural) policy search after Bagnell & Schneider, *Covariant Policy Search* (IJCAI 2003).

The main entry points:

* :mod:`covariant.models` — finite MDPs/POMDPs (:class:`FiniteModel`, :func:`load_model`);
* :mod:`covariant.policies` — the :class:`Policy` protocol, softmax policies and reparameterizations;
* :mod:`covariant.exact` — exact J, ∇J, path metrics and natural gradients (:func:`analyze`);
* :mod:`covariant.metric` — metric representations and the natural gradient G⁺∇J;
* :mod:`covariant.steps` and :mod:`covariant.algorithms` — step rules and exact ascent.
"""

from covariant.exact import ExactAnalysis, analyze, objective_value
from covariant.metric import BlockDiagonalMetric, DenseMetric, Metric, natural_gradient
from covariant.models import FiniteModel, load_model, random_model, two_state_mdp
from covariant.objectives import Objective
from covariant.policies import (
    LinearReparameterizedPolicy,
    LinearSoftmaxPolicy,
    Policy,
    ReparameterizedPolicy,
    ScaledPolicy,
    TabularSoftmaxPolicy,
)

__version__ = "0.1.0"

__all__ = [
    "BlockDiagonalMetric",
    "DenseMetric",
    "ExactAnalysis",
    "FiniteModel",
    "LinearReparameterizedPolicy",
    "LinearSoftmaxPolicy",
    "Metric",
    "Objective",
    "Policy",
    "ReparameterizedPolicy",
    "ScaledPolicy",
    "TabularSoftmaxPolicy",
    "__version__",
    "analyze",
    "load_model",
    "natural_gradient",
    "objective_value",
    "random_model",
    "two_state_mdp",
]
