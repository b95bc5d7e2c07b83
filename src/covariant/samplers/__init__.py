"""Samplers: draw batches of paths (:class:`covariant.paths.PathBatch`) from a model under a policy."""

from covariant.samplers.finite import FiniteModelSampler, uniforms_needed

__all__ = ["FiniteModelSampler", "uniforms_needed"]
