"""Samplers: draw batches of paths (:class:`covariant.paths.PathBatch`) from a model under a policy.

:class:`FiniteModelSampler` runs in this process (numpy or numba kernel); :class:`~covariant.samplers.distributed.
RaySampler` (``covariant.samplers.distributed``, needs the ``ray`` extra) spreads a batch over a Ray cluster with
the same per-path streams, so both return the same paths for the same :class:`StreamKey`.
"""

from covariant.samplers.finite import (
    SAMPLER_BACKENDS,
    FiniteModelSampler,
    StreamKey,
    uniforms_needed,
    uniforms_per_path,
)

BACKENDS: tuple[str, ...] = ("local", "ray")
"""Where a batch is sampled: in this process, or spread over a Ray cluster."""

__all__ = ["BACKENDS", "SAMPLER_BACKENDS", "FiniteModelSampler", "StreamKey", "uniforms_needed", "uniforms_per_path"]
