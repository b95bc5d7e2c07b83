"""Sampling on a Ray cluster: any sampler's batch split over tasks, the same numbers however it is split.

:class:`RaySampler` wraps any :class:`~covariant.samplers.base.Sampler` (finite model, Gymnasium environment, Tetris). A
keyed batch (:class:`~covariant.samplers.streams.StreamKey`) gives path i its own block of the key's stream, so a task
that samples paths [a, b) needs only (key, a, b), the sampler, the policy and θ. Per call the driver

1. broadcasts the policy and θ with ``ray.put`` — the policy (a network's modules) once while it is the same object,
   θ once per distinct θ, so an iteration's batch and its backtracking trials share one copy of each (the wrapped
   sampler went once, when the wrapper was made);
2. launches one task per contiguous range of paths; each runs the wrapped sampler on its range and returns its
   paths (in the sampler's compact form, e.g. narrow integers without rewards for a finite model), its per-path
   sums (:class:`~covariant.batch.PathSums`) or its step-check sums (:class:`~covariant.batch.TrialSums`);
3. joins the ranges in path order — bit-identical to the wrapped sampler's own batch for the same key, since
   every per-path quantity is computed from that path alone and joined in order.

A task whose worker process dies is re-run by Ray (``max_retries``) on a fresh worker: it re-samples the same range from
the same streams, so the iteration completes with exactly the same numbers."""

from __future__ import annotations

import math
import re
import socket
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.batch import PathSums, StepBatch, TrialSums
from covariant.estimators import Reduction
from covariant.samplers.streams import StreamKey, check_count

__all__ = ["RaySampler", "connect_ray", "split_paths"]


def split_paths(n_paths: int, n_parts: int) -> list[tuple[int, int]]:
    """Contiguous ranges [a, b) covering 0..n_paths−1 in ``n_parts`` near-equal pieces (no empty piece)."""
    n_parts = max(1, min(int(n_parts), int(n_paths)))
    edges = [(k * n_paths) // n_parts for k in range(n_parts + 1)]
    return [(edges[k], edges[k + 1]) for k in range(n_parts)]


def _run_range(sampler: Any, method: str, policy: Any, theta: NDArray[np.float64], count: int, key: StreamKey,
               first: int, options: dict[str, Any]) -> Any:
    """Worker side: ``sampler.<method>`` on paths [first, first + count) of the keyed batch."""
    return getattr(sampler, method)(policy, theta, n_paths=count, rng=key, first_path=first, **options)


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast on a ``host:port`` (or ``ray://host:port``) nobody listens on — ``ray.init`` would retry for
    minutes. ``auto`` and other forms are left to Ray."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit() or not host:
        if address != "auto":
            raise ValueError(f"ray-address: expected 'auto', HOST:PORT or ray://HOST:PORT, got '{address}'")
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except (OSError, ValueError) as exc:
        raise ValueError(f"ray-address: nothing answers at {host}:{port} ({exc})") from None


def connect_ray(address: str | None = None, num_cpus: int | None = None) -> Any:
    """Import ray and connect: to ``address`` (an existing cluster, e.g. ``ray://head:10001`` or ``auto``) or to a
    new local instance. If Ray is already initialized in this process, that connection is used as it is. A
    ValueError with the reason when connecting is impossible."""
    try:
        import ray
    except ImportError as exc:
        raise ValueError(f"backend: 'ray' needs the ray package (pip install 'covariant[ray]'): {exc}") from None
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "logging_level": "WARNING", "log_to_driver": True}
        if address is not None:
            _probe(address)
            kwargs["address"] = address
        elif num_cpus is not None:
            kwargs["num_cpus"] = num_cpus
        try:
            ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"the cluster at '{address}'" if address else "a local Ray instance"
            raise ValueError(f"ray-address: cannot connect to {where} ({' '.join(str(exc).split())})") from None
    return ray


class RaySampler:
    """Samples a keyed batch with Ray tasks: the wrapped sampler's interface and exactly its numbers. ``workers`` is the
    number of tasks a batch is split into (default: the cluster's CPU count); ``address`` an existing cluster to join
    (default: the running Ray instance, or a new local one); ``max_retries`` how often a task whose worker died is
    re-run."""

    def __init__(self, inner: Any, workers: int | None = None, address: str | None = None,
                 max_retries: int = 3) -> None:
        if workers is not None:
            check_count(workers, "workers")
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries: must be an integer >= 0, got {max_retries!r}")
        self._ray = connect_ray(address)
        self.inner = inner
        cpus = self._ray.cluster_resources().get("CPU", 1.0)
        self.workers = int(workers) if workers is not None else max(1, math.floor(cpus))
        self._inner_ref = self._ray.put(inner)
        self._task = self._ray.remote(num_cpus=1, max_retries=max_retries)(_run_range)
        self._policy_ref: tuple[Any, Any] | None = None  # (policy, its object ref): put once while it is the same
        self._theta_ref: tuple[bytes, Any] | None = None  # (θ's bytes, its object ref): put once per distinct θ

    def _refs(self, policy: Any, theta: ArrayLike) -> tuple[Any, Any]:
        """The object refs of the policy and θ, each ``ray.put`` once: the policy while it is the same object, θ
        while its bytes are the same (an iteration's batch and all its step trials share one θ). Only the latest of
        each is held, so the object store keeps one copy."""
        if self._policy_ref is None or self._policy_ref[0] is not policy:
            self._policy_ref = (policy, self._ray.put(policy))
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        if self._theta_ref is None or self._theta_ref[0] != theta.tobytes():
            self._theta_ref = (theta.tobytes(), self._ray.put(theta))
        return self._policy_ref[1], self._theta_ref[1]

    def check_policy(self, policy: Any) -> None:
        self.inner.check_policy(policy)

    def _map(self, method: str, policy: Any, theta: ArrayLike, n_paths: int, rng: Any, **options: Any) -> list[Any]:
        if not isinstance(rng, StreamKey):
            raise ValueError("rng: the ray backend needs a StreamKey (per-path streams), not a Generator")
        n = check_count(n_paths, "episodes")
        self.inner.check_policy(policy)
        policy_ref, theta_ref = self._refs(policy, theta)
        futures = [self._task.remote(self._inner_ref, method, policy_ref, theta_ref, b - a, rng, a, options)
                   for a, b in split_paths(n, self.workers)]
        try:
            return self._ray.get(futures)
        except self._ray.exceptions.RayError as exc:  # retries exhausted, cluster lost, covariant missing on a node
            cause = getattr(exc, "cause", None) or exc
            detail = re.sub(r"\x1b\[[0-9;]*m", "", " ".join(str(cause).split()))[:300]
            raise ValueError(f"backend: the Ray sampling tasks failed ({type(cause).__name__}: {detail})") from None

    def sample(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, first_path: int = 0) -> StepBatch:
        """As the wrapped sampler's ``sample``; ``rng`` must be a :class:`StreamKey` (a generator cannot be split)."""
        if first_path:
            raise ValueError("first_path: the Ray backend samples whole batches")
        parts = self._map("sample_packed", policy, theta, n_paths, rng)
        return StepBatch.concatenate([self.inner.unpack(p) for p in parts])

    def sample_sums(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, reduction: Reduction,
                    first_path: int = 0) -> PathSums:
        """Each worker reduces its range to per-path sums; the driver only concatenates them."""
        reduction.check_sums()  # a settings error here, not a failed task on every worker
        return PathSums.concatenate(self._map("sample_sums", policy, theta, n_paths, rng, reduction=reduction))

    def trial_sums(self, policy: Any, theta: ArrayLike, trials: NDArray[np.float64], n_paths: int,
                   rng: StreamKey, reduction: Reduction, first_path: int = 0) -> TrialSums:
        """Each worker replays its range and measures the candidate steps."""
        return TrialSums.concatenate(self._map("trial_sums", policy, theta, n_paths, rng, reduction=reduction,
                                               trials=np.asarray(trials, dtype=np.float64)))

    def close(self) -> None:
        """Nothing to release on the driver (the workers' samplers are theirs)."""
