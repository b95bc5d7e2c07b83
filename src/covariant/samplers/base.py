"""The sampler protocol (docs/architecture.md): keyed batches of paths, or their per-path sums, for any problem.

A sampler draws path i of a keyed batch from its own block of the key's stream (:mod:`covariant.samplers.streams`), so
``sample(…, n, key, first_path=a)`` returns exactly rows a … a + n − 1 of the whole batch. That one property makes a
batch splittable over workers (:class:`~covariant.samplers.distributed.RaySampler` wraps any sampler), resumable after
a crash, and checkable by replay: the step check of a batch that was reduced to sums re-samples the same paths and
measures candidate steps on them (:meth:`trial_sums`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.batch import PathSums, StepBatch, TrialSums
from covariant.estimators import Reduction, reduce_steps, trial_terms
from covariant.samplers.streams import StreamKey

__all__ = ["Sampler", "SamplerBase"]


@runtime_checkable
class Sampler(Protocol):
    """Draws keyed batches under a policy."""

    def check_policy(self, policy: Any) -> None:
        """A ValueError naming ``policy`` unless it can act in this sampler's problem."""

    def sample(self, policy: Any, theta: ArrayLike, n_paths: int, rng: np.random.Generator | StreamKey,
               first_path: int = 0) -> StepBatch:
        """Paths first_path … first_path + n_paths − 1 of the batch keyed by ``rng``, every step kept."""

    def sample_sums(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, reduction: Reduction,
                    first_path: int = 0) -> PathSums:
        """The same paths reduced to the per-path sums ``reduction`` asks for."""

    def trial_sums(self, policy: Any, theta: ArrayLike, trials: NDArray[np.float64], n_paths: int,
                   rng: StreamKey, reduction: Reduction, first_path: int = 0) -> TrialSums:
        """The same paths, replayed under θ, measuring the candidate parameters ``trials`` (K, n)."""


class SamplerBase:
    """``sample_sums`` and ``trial_sums`` for samplers that keep steps: sample, then reduce
    (:func:`~covariant.estimators.reduce_steps`, :func:`~covariant.estimators.trial_terms`). ``pack``/``unpack``
    let a worker send its range compactly (identity here)."""

    check_policy: Callable[[Any], None]
    sample: Callable[..., StepBatch]

    def sample_sums(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, reduction: Reduction,
                    first_path: int = 0) -> PathSums:
        return reduce_steps(policy, theta, self.sample(policy, theta, n_paths, rng, first_path), reduction)[0]

    def trial_sums(self, policy: Any, theta: ArrayLike, trials: NDArray[np.float64], n_paths: int,
                   rng: StreamKey, reduction: Reduction, first_path: int = 0) -> TrialSums:
        return trial_terms(policy, theta, trials, self.sample(policy, theta, n_paths, rng, first_path), reduction)

    def sample_packed(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, first_path: int = 0) -> Any:
        """What a worker sends back for a range of paths (:meth:`unpack` restores the batch)."""
        return self.sample(policy, theta, n_paths, rng, first_path)

    def unpack(self, packed: Any) -> StepBatch:
        return packed  # type: ignore[no-any-return]

    def close(self) -> None:
        """Release what the sampler holds (environments); it can be used again afterwards."""

    def __enter__(self) -> SamplerBase:  # noqa: PYI034
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
