"""Sampling on a Ray cluster: the paths of one batch split over tasks, the same numbers however they are split.

A keyed batch (:class:`~covariant.samplers.finite.StreamKey`) gives path i its own uniforms, positions
[i·L, (i+1)·L) of the key's stream, so a task that samples paths [a, b) needs only (key, a, b), the model and the
policy's action table. Per iteration the driver

1. broadcasts the (Ω, A) table π(a|o; θ) once with ``ray.put`` (the model went once, when the sampler was made);
2. launches one task per contiguous range of paths; each samples its range with the local kernel (numpy or
   numba) and returns the paths compactly — states, observations and actions in the smallest integer type that
   holds them, and the lengths; rewards are not sent, the driver looks them up as R[s, a];
3. gathers the ranges in path order into one :class:`~covariant.paths.PathBatch`, bit-identical to the local
   sampler's batch for the same key.

A task whose worker process dies is re-run by Ray (``max_retries``) on a fresh worker: it re-samples the same
range from the same streams, so the iteration completes with exactly the same numbers.

What :meth:`RaySampler.sample` sends back is the paths rather than per-path statistics: the default estimators
subtract per-time-step baselines taken over the whole batch and the step checks re-weight every step, so they need
every step's (observation, action). At 3 bytes a step (small models) this is an eighth of the local batch's
memory. Where the estimator needs only per-path sums — eNAC's regression (:func:`covariant.critics.
enac_from_statistics`) — :meth:`RaySampler.sample_statistics` has each worker reduce its paths to
:class:`~covariant.critics.PathStatistics` (n + 4 numbers a path, whatever its length) and the driver only
concatenates them; :func:`sample_statistics` is the same computation in this process, with identical numbers.
"""

from __future__ import annotations

import math
import re
import socket
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.critics import PathStatistics, path_statistics
from covariant.models import FiniteModel
from covariant.paths import PathBatch
from covariant.policies.base import Policy, check_theta
from covariant.samplers.finite import SAMPLER_BACKENDS, FiniteModelSampler, StreamKey, check_action_probs

__all__ = ["RaySampler", "connect_ray", "sample_statistics", "split_paths"]


def split_paths(n_paths: int, n_parts: int) -> list[tuple[int, int]]:
    """Contiguous ranges [a, b) covering 0..n_paths−1 in ``n_parts`` near-equal pieces (no empty piece)."""
    n_parts = max(1, min(int(n_parts), int(n_paths)))
    edges = [(k * n_paths) // n_parts for k in range(n_parts + 1)]
    return [(edges[k], edges[k + 1]) for k in range(n_parts)]


def _smallest_int(values: NDArray[np.int64], bound: int) -> NDArray[np.integer]:
    for dtype in (np.int8, np.int16, np.int32):
        if bound <= np.iinfo(dtype).max:
            return values.astype(dtype)
    return values


def _sample_range(model: FiniteModel, kernel: str, probs: NDArray[np.float64], key: StreamKey, first: int,
                  count: int, horizon: int, continue_prob: float | None) -> dict[str, Any]:
    """Worker side: paths [first, first + count) of the keyed batch, in compact form (narrowed, then masked)."""
    states, observations, actions, _, lengths, alive = FiniteModelSampler(model, backend=kernel).sample_arrays(
        probs, count, horizon, key, continue_prob, first_path=first)
    mask = np.arange(states.shape[1])[None, :] < lengths[:, None]
    out = {}
    for name, x, bound in (("states", states, model.n_states), ("observations", observations, model.n_observations),
                           ("actions", actions, model.n_actions)):
        narrow = _smallest_int(x, bound)
        out[name] = np.where(mask, narrow, narrow.dtype.type(0))
    terminated = ~alive if continue_prob is not None else np.zeros(lengths.size, bool)
    return {**out, "lengths": lengths, "terminated": terminated}


def _statistics_range(model: FiniteModel, kernel: str, policy: Policy, theta: NDArray[np.float64], key: StreamKey,
                      first: int, count: int, horizon: int, continue_prob: float | None,
                      discount: float | None) -> PathStatistics:
    """Paths [first, first + count) of the keyed batch reduced to their per-path statistics (worker side)."""
    batch = FiniteModelSampler(model, backend=kernel).sample(policy, theta, count, horizon, key, continue_prob,
                                                             first_path=first)
    return path_statistics(policy, theta, batch, discount)


def sample_statistics(model: FiniteModel, policy: Policy, theta: ArrayLike, n_paths: int, horizon: int,
                      key: StreamKey, continue_prob: float | None = None, discount: float | None = None,
                      kernel: str = "numpy") -> PathStatistics:
    """The per-path statistics of a keyed batch computed in this process — the same numbers as
    :meth:`RaySampler.sample_statistics` for any number of workers (each path's sums are its own)."""
    if not isinstance(key, StreamKey):
        raise ValueError("rng: per-path statistics are defined for a StreamKey batch, not a Generator")
    theta = check_theta(theta, policy.n_params)
    return _statistics_range(model, kernel, policy, theta, key, 0, int(n_paths), int(horizon), continue_prob,
                             discount)


def _assemble(model: FiniteModel, parts: list[dict[str, Any]]) -> PathBatch:
    """Driver side: the ranges in path order as one batch, padded to the longest path, rewards looked up."""
    lengths = np.concatenate([p["lengths"] for p in parts]).astype(np.int64)
    terminated = np.concatenate([p["terminated"] for p in parts]).astype(bool)
    T_used = int(lengths.max())

    def stack(name: str) -> NDArray[np.int64]:
        if all(p[name].shape[1] == T_used for p in parts):  # the common case: one pass, widened once
            return np.concatenate([p[name] for p in parts], dtype=np.int64)
        out = np.zeros((lengths.size, T_used), dtype=np.int64)
        row = 0
        for p in parts:
            x = p[name]
            out[row:row + x.shape[0], :x.shape[1]] = x
            row += x.shape[0]
        return out

    states, observations, actions = stack("states"), stack("observations"), stack("actions")
    mask = np.arange(T_used)[None, :] < lengths[:, None]
    rewards = np.where(mask, np.take(model.rewards.ravel(), states * model.n_actions + actions), 0.0)
    return PathBatch(states=states, observations=observations, actions=actions, rewards=rewards, lengths=lengths,
                     terminated=terminated)


_PROBE_TIMEOUT_S = 5.0


def _probe(address: str) -> None:
    """Fail fast on a ``host:port`` (or ``ray://host:port``) nobody listens on — ``ray.init`` would retry for
    minutes. ``auto`` and other forms are left to Ray."""
    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit() or not host:
        if address != "auto":
            raise ValueError(f"ray-address: expected 'auto', HOST:PORT or ray://HOST:PORT, got '{address}'")
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=_PROBE_TIMEOUT_S):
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
        if address is not None:
            _probe(address)
        kwargs: dict[str, Any] = {"include_dashboard": False, "logging_level": "WARNING", "log_to_driver": True}
        if address is not None:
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
    """Samples a keyed batch with Ray tasks; same interface and same paths as :class:`FiniteModelSampler`.

    ``kernel`` is the workers' local backend (``numpy`` or ``numba``); ``workers`` the number of tasks a batch is
    split into (default: the cluster's CPU count); ``address`` an existing cluster to join (default: the running
    Ray instance, or a new local one); ``max_retries`` how often a task whose worker died is re-run.
    """

    def __init__(self, model: FiniteModel, kernel: str = "numpy", workers: int | None = None,
                 address: str | None = None, max_retries: int = 3) -> None:
        if kernel not in SAMPLER_BACKENDS:
            raise ValueError(f"kernel: unknown '{kernel}' (choose from {', '.join(SAMPLER_BACKENDS)})")
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer))
                                    or workers < 1):
            raise ValueError(f"workers: must be an integer >= 1, got {workers!r}")
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries: must be an integer >= 0, got {max_retries!r}")
        self._ray = connect_ray(address)
        self.model = model
        self.kernel = kernel
        self.backend = "ray"
        cpus = self._ray.cluster_resources().get("CPU", 1.0)
        self.workers = int(workers) if workers is not None else max(1, math.floor(cpus))
        self._model_ref = self._ray.put(model)
        self._task = self._ray.remote(num_cpus=1, max_retries=max_retries)(_sample_range)
        self._statistics_task = self._ray.remote(num_cpus=1, max_retries=max_retries)(_statistics_range)

    def sample(self, policy: Policy, theta: ArrayLike, n_paths: int, horizon: int, rng: StreamKey,
               continue_prob: float | None = None) -> PathBatch:
        """As :meth:`FiniteModelSampler.sample`; ``rng`` must be a :class:`StreamKey` (a generator cannot be split)."""
        model = self.model
        model.check_policy_shape(policy.n_observations, policy.n_actions)
        theta = check_theta(theta, policy.n_params)
        return self.sample_with_probs(policy.probs(theta), n_paths, horizon, rng, continue_prob)

    def sample_with_probs(self, probs: ArrayLike, n_paths: int, horizon: int, rng: StreamKey,
                          continue_prob: float | None = None) -> PathBatch:
        """:meth:`sample` given π(a|o) as an (Ω, A) table — the one object broadcast per call."""
        if not isinstance(rng, StreamKey):
            raise ValueError("rng: the ray backend needs a StreamKey (per-path streams), not a Generator")
        if isinstance(n_paths, bool) or not isinstance(n_paths, (int, np.integer)) or n_paths < 1:
            raise ValueError(f"episodes: must be an integer >= 1, got {n_paths}")
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon: must be an integer >= 1, got {horizon}")
        if continue_prob is not None and not 0.0 <= continue_prob < 1.0:
            raise ValueError(f"discount: the continuation probability must be in [0, 1), got {continue_prob}")
        p = check_action_probs(probs, self.model.n_observations, self.model.n_actions)
        probs_ref = self._ray.put(p)
        futures = [self._task.remote(self._model_ref, self.kernel, probs_ref, rng, a, b - a, int(horizon),
                                     continue_prob) for a, b in split_paths(int(n_paths), self.workers)]
        return _assemble(self.model, self._gather(futures))

    def sample_statistics(self, policy: Policy, theta: ArrayLike, n_paths: int, horizon: int, rng: StreamKey,
                          continue_prob: float | None = None, discount: float | None = None) -> PathStatistics:
        """Each worker samples its range of the keyed batch and returns only Σ_t cᵗψ_t, Σ_t cᵗr_t, o_0, the
        length and the termination flag of each path (c = ``discount``, or 1); the policy and θ are broadcast
        once. Identical to :func:`sample_statistics` in this process."""
        if not isinstance(rng, StreamKey):
            raise ValueError("rng: the ray backend needs a StreamKey (per-path streams), not a Generator")
        model = self.model
        model.check_policy_shape(policy.n_observations, policy.n_actions)
        theta = check_theta(theta, policy.n_params)
        for name, value in (("episodes", n_paths), ("horizon", horizon)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {value}")
        policy_ref, theta_ref = self._ray.put(policy), self._ray.put(theta)
        futures = [self._statistics_task.remote(self._model_ref, self.kernel, policy_ref, theta_ref, rng, a, b - a,
                                                int(horizon), continue_prob, discount)
                   for a, b in split_paths(int(n_paths), self.workers)]
        return PathStatistics.concatenate(self._gather(futures))

    def _gather(self, futures: list[Any]) -> list[Any]:
        try:
            return self._ray.get(futures)
        except self._ray.exceptions.RayError as exc:  # retries exhausted, cluster lost, covariant missing on a node
            cause = getattr(exc, "cause", None) or exc
            detail = re.sub(r"\x1b\[[0-9;]*m", "", " ".join(str(cause).split()))[:300]
            raise ValueError(f"backend: the Ray sampling tasks failed ({type(cause).__name__}: {detail})") from None
