"""Covariant policy search on Gymnasium environments: feature maps, linear policies over features, a vector-env
path sampler and the training loop."""

from covariant.gym.features import (
    FEATURE_KINDS,
    FeatureMap,
    IdentityFeatures,
    PolynomialFeatures,
    RandomFourierFeatures,
    make_features,
)
from covariant.gym.policies import FeaturePolicy, LinearSoftmaxFeaturePolicy, StepIndexedPolicy
from covariant.gym.sampler import EnvPaths, VectorEnvSampler, make_vector_env
from covariant.gym.train import ENV_METHODS, EnvTrainConfig, EnvTrainResult, build_policy, evaluate_policy, train_env

__all__ = [
    "ENV_METHODS",
    "FEATURE_KINDS",
    "EnvPaths",
    "EnvTrainConfig",
    "EnvTrainResult",
    "FeatureMap",
    "FeaturePolicy",
    "IdentityFeatures",
    "LinearSoftmaxFeaturePolicy",
    "PolynomialFeatures",
    "RandomFourierFeatures",
    "StepIndexedPolicy",
    "VectorEnvSampler",
    "build_policy",
    "evaluate_policy",
    "make_features",
    "make_vector_env",
    "train_env",
]
