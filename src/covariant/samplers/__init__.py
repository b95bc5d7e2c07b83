"""Samplers: draw batches of paths (:class:`covariant.paths.PathBatch`) from a model under a policy."""

from covariant.samplers.finite import SAMPLER_BACKENDS, FiniteModelSampler, uniforms_needed

__all__ = ["SAMPLER_BACKENDS", "FiniteModelSampler", "uniforms_needed"]
