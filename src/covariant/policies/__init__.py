"""Policies: the protocol (:mod:`covariant.policies.base`), softmax and Gaussian classes, reparameterizations."""

from covariant.policies.base import FinitePolicy, Policy
from covariant.policies.gaussian import LinearGaussianPolicy
from covariant.policies.reparam import LinearReparameterizedPolicy, ReparameterizedPolicy, ScaledPolicy
from covariant.policies.softmax import LinearSoftmaxFeaturePolicy, LinearSoftmaxPolicy, TabularSoftmaxPolicy

__all__ = ["FinitePolicy", "LinearGaussianPolicy", "LinearReparameterizedPolicy", "LinearSoftmaxFeaturePolicy",
           "LinearSoftmaxPolicy", "Policy", "ReparameterizedPolicy", "ScaledPolicy", "TabularSoftmaxPolicy"]
