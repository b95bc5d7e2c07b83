"""Gymnasium environments: feature maps φ(x) of continuous observations (the sampler is
:class:`covariant.samplers.gym.VectorEnvSampler`; training is ``covariant train --env ID``)."""

from covariant.gym.features import (FEATURE_KINDS, FeatureMap, IdentityFeatures, PolynomialFeatures,
                                    RandomFourierFeatures, StandardisedFeatures, make_features)

__all__ = ["FEATURE_KINDS", "FeatureMap", "IdentityFeatures", "PolynomialFeatures", "RandomFourierFeatures",
           "StandardisedFeatures", "make_features"]
