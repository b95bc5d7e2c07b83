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

__all__ = ["Sampler", "SamplerBase", "no_continuing_episodes"]


def no_continuing_episodes(sampler: Any) -> str:
    """The one-line refusal of ``batch-end continue`` for a sampler whose environments do not run on between
    batches (no ``sample_continuing``): the loop's up-front check and a direct library call to
    :meth:`~covariant.samplers.distributed.RaySampler.sample_continuing` say it alike."""
    inner = getattr(sampler, "inner", sampler)
    return (f"batch-end: continue needs environments that run on between batches; the sampler "
            f"{type(inner).__name__} has none")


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
    (:func:`~covariant.estimators.reduce_steps`, :func:`~covariant.estimators.trial_terms`). The paths of the last
    ``sample_sums`` are kept (one batch), so the step checks of that batch (``trial_sums`` with the same policy
    object, θ, key and range) read them instead of re-sampling; any other call re-samples, with the same result.
    ``pack``/``unpack`` let a worker send its range compactly (identity here)."""

    check_policy: Callable[[Any], None]
    sample: Callable[..., StepBatch]
    keeps_paths: bool = True
    """Whether ``trial_sums`` after ``sample_sums`` reads kept paths (cheap) rather than re-sampling."""
    _kept: tuple[Any, ...] | None = None

    def sample_sums(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, reduction: Reduction,
                    first_path: int = 0) -> PathSums:
        batch = self.sample(policy, theta, n_paths, rng, first_path)
        self._kept = (policy, np.asarray(theta, dtype=np.float64).tobytes(), n_paths, rng, first_path, batch)
        return reduce_steps(policy, theta, batch, reduction)[0]

    def _kept_batch(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey,
                    first_path: int) -> StepBatch | None:
        """The kept paths if they are exactly these (same policy object, θ, count, key and first path)."""
        if self._kept is None:
            return None
        kept_policy, kept_theta, kept_n, kept_rng, kept_first, batch = self._kept
        same = (kept_policy is policy and kept_theta == np.asarray(theta, dtype=np.float64).tobytes()
                and kept_n == n_paths and kept_first == first_path and isinstance(rng, StreamKey) and kept_rng == rng)
        return batch if same else None

    def trial_sums(self, policy: Any, theta: ArrayLike, trials: NDArray[np.float64], n_paths: int,
                   rng: StreamKey, reduction: Reduction, first_path: int = 0) -> TrialSums:
        batch = self._kept_batch(policy, theta, n_paths, rng, first_path)
        if batch is None:
            batch = self.sample(policy, theta, n_paths, rng, first_path)
        return trial_terms(policy, theta, trials, batch, reduction)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_kept": None}  # kept paths stay where they were sampled

    def sample_packed(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, first_path: int = 0,
                      max_length: int | None = None) -> Any:
        """What a worker sends back for a range of paths (:meth:`unpack` restores the batch); ``max_length`` as the
        sampler's ``sample`` takes it (given only when set: not every sampler stops paths early)."""
        if max_length is None:
            return self.sample(policy, theta, n_paths, rng, first_path)
        return self.sample(policy, theta, n_paths, rng, first_path, max_length=max_length)

    def unpack(self, packed: Any) -> StepBatch:
        return packed  # type: ignore[no-any-return]

    def close(self) -> None:
        """Release what the sampler holds (environments, kept paths); it can be used again afterwards."""
        self._kept = None

    def __enter__(self) -> SamplerBase:  # noqa: PYI034
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
