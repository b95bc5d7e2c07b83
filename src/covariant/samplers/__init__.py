"""Samplers: keyed batches of paths (:class:`~covariant.batch.StepBatch`) or their per-path sums for any problem.

:class:`FiniteModelSampler` (finite models, numpy or numba kernel), :class:`~covariant.samplers.gym.VectorEnvSampler`
(Gymnasium environments), :class:`~covariant.samplers.tetris.TetrisSampler` (compiled Tetris);
:class:`~covariant.samplers.distributed.RaySampler` (the ``ray`` extra) wraps any of them and returns the same numbers
for the same :class:`StreamKey`, however the batch is split."""

from covariant.samplers.base import Sampler, SamplerBase
from covariant.samplers.finite import KERNELS, FiniteModelSampler, uniforms_needed, uniforms_per_path
from covariant.samplers.streams import StreamKey

BACKENDS: tuple[str, ...] = ("local", "ray")
"""Where a batch is sampled: in this process, or spread over a Ray cluster."""

__all__ = ["BACKENDS", "KERNELS", "FiniteModelSampler", "Sampler", "SamplerBase", "StreamKey", "uniforms_needed",
           "uniforms_per_path"]
