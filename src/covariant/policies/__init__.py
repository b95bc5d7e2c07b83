"""Policies: the protocol, softmax classes and reparameterizations."""

from covariant.policies.base import Policy
from covariant.policies.gaussian import LinearGaussianPolicy
from covariant.policies.reparam import LinearReparameterizedPolicy, ReparameterizedPolicy, ScaledPolicy
from covariant.policies.softmax import LinearSoftmaxPolicy, TabularSoftmaxPolicy

__all__ = [
    "LinearGaussianPolicy",
    "LinearReparameterizedPolicy",
    "LinearSoftmaxPolicy",
    "Policy",
    "ReparameterizedPolicy",
    "ScaledPolicy",
    "TabularSoftmaxPolicy",
]
