"""Sampling on a Ray cluster: any sampler's batch split over tasks, the same numbers however it is split.

:class:`RaySampler` wraps any :class:`~covariant.samplers.base.Sampler` (finite model, Gymnasium environment, Tetris). A
keyed batch (:class:`~covariant.samplers.streams.StreamKey`) gives path i its own block of the key's stream, so a worker
that samples paths [a, b) needs only (key, a, b), the sampler, the policy and θ. The driver keeps a pool of Ray actors
for the connection (made on first use, shared by every wrapper in the process, so a worker process starts — and
compiles its kernels — once); range j of every batch goes to actor j. Per call the driver

1. puts the policy in the object store when it is a new object (once per run; the wrapped sampler went once, when
   the wrapper was made) and θ once per distinct θ (an iteration's batch and its step checks share one copy, which
   matters for a network's θ); an actor fetches each sampler and policy once and keeps them;
2. calls each actor on its contiguous range of paths; each runs the wrapped sampler on its range and returns its
   paths (in the sampler's compact form, e.g. narrow integers without rewards for a finite model), its per-path
   sums (:class:`~covariant.batch.PathSums`) or its step-check sums (:class:`~covariant.batch.TrialSums`) — the
   last on the paths the actor kept from its ``sample_sums`` (:class:`~covariant.samplers.base.SamplerBase`), so a
   step check sends only K numbers a path back and re-samples nothing;
3. joins the ranges in path order — bit-identical to the wrapped sampler's own batch for the same key, since
   every per-path quantity is computed from that path alone, in a fixed order, and joined in order.

An actor whose process dies is restarted by Ray and its call re-run (``max_retries``): it re-samples the same range
from the same streams (its kept paths are gone), so the iteration completes with exactly the same numbers.

Episodes that run on across batches (``batch-end continue``, :meth:`RaySampler.sample_continuing`) split the copies
instead: actor j keeps its own environments for copies [a, b) of the wrapped sampler's (a sampler of b − a copies,
``share``), steps them from where its last batch left them, each copy on its block of the key's stream, and the driver
merges the shares in copy order (:meth:`~covariant.samplers.gym.ContinuedBatch.merge`): bit-identical to the wrapped
sampler stepping all its copies, for any number of workers: no copy's draw depends on how many rows are computed
with it (a network's forward pass takes each row by itself, ``MLP.array_forward``). Those episodes live in the actors'
processes; one that restarted has lost them, and its next batch is refused rather than begun afresh. A checkpoint
gathers them from the actors in copy order (:meth:`RaySampler.carry_state`) and a resumed run hands each actor its
share back (:meth:`RaySampler.restore_carry`)."""

from __future__ import annotations

import math
import re
import socket
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.batch import PathSums, StepBatch, TrialSums
from covariant.estimators import Reduction
from covariant.samplers.base import no_continuing_episodes
from covariant.samplers.streams import StreamKey, check_count

__all__ = ["RaySampler", "connect_ray", "split_paths"]


def split_paths(n_paths: int, n_parts: int) -> list[tuple[int, int]]:
    """Contiguous ranges [a, b) covering 0..n_paths−1 in ``n_parts`` near-equal pieces (no empty piece)."""
    n_parts = max(1, min(int(n_parts), int(n_paths)))
    edges = [(k * n_paths) // n_parts for k in range(n_parts + 1)]
    return [(edges[k], edges[k + 1]) for k in range(n_parts)]


_KEEP_OBJECTS = 8
"""Samplers and policies an actor keeps fetched (the most recently used; a sampler keeps its last range's paths)."""


class _RangeWorker:
    """Worker side (a Ray actor): the samplers and policies it was sent (fetched once per object reference, the
    most recent :data:`_KEEP_OBJECTS` kept), each sampler with the paths of its last range (kept by the sampler)."""

    def __init__(self) -> None:
        self._objects: dict[bytes, Any] = {}
        self._shares: dict[tuple[bytes, int, int], Any] = {}  # (sampler's ref, first copy, copies) → its share

    def _fetch(self, ref: Any) -> Any:
        import ray

        key = ref.binary()
        value = self._objects.pop(key) if key in self._objects else ray.get(ref)
        self._objects[key] = value  # most recent last
        while len(self._objects) > _KEEP_OBJECTS:
            del self._objects[next(iter(self._objects))]
        return value

    def run_range(self, method: str, refs: list[Any], theta: NDArray[np.float64], count: int, key: StreamKey,
                  first: int, options: dict[str, Any]) -> Any:
        """``sampler.<method>`` on paths [first, first + count) of the keyed batch. ``refs`` holds the sampler's
        and the policy's object references (boxed, so that Ray does not fetch them for every call)."""
        sampler, policy = self._fetch(refs[0]), self._fetch(refs[1])
        return getattr(sampler, method)(policy, theta, n_paths=count, rng=key, first_path=first, **options)

    def run_continuing(self, refs: list[Any], theta: NDArray[np.float64], steps_per_copy: int, key: StreamKey,
                       first_copy: int, n_copies: int, carried: bool) -> Any:
        """``steps_per_copy`` steps of copies [first_copy, first_copy + n_copies) of the sampler, on this actor's own
        environments for them, their episodes running on from its last call (``carried``: the driver's word that
        there was one; without it any episodes kept are dropped and new ones begun)."""
        sampler, policy = self._fetch(refs[0]), self._fetch(refs[1])
        slot = (refs[0].binary(), int(first_copy), int(n_copies))
        share = self._shares.get(slot)
        if share is None:
            if carried:
                raise ValueError(f"backend: the Ray worker of copies {first_copy}–{first_copy + n_copies - 1} has "
                                 "lost the episodes they ran on (its process restarted); batch-end continue cannot "
                                 "step them on")
            share = self._shares[slot] = sampler.share(n_copies)
        elif not carried:
            share.close()  # new episodes: its environments are made afresh on first use
        return share.sample_continuing(policy, theta, steps_per_copy, key, first_copy=first_copy)

    def carry_state(self, ref: Any, first_copy: int, n_copies: int) -> dict[str, NDArray[np.float64]]:
        """The episodes this actor's share of copies [first_copy, first_copy + n_copies) carries (the share's
        ``carry_state``; empty if it has none)."""
        share = self._shares.get((ref[0].binary(), int(first_copy), int(n_copies)))
        return {} if share is None else share.carry_state()

    def restore_carry(self, refs: list[Any], first_copy: int, n_copies: int,
                      arrays: dict[str, NDArray[np.float64]]) -> None:
        """Make this actor's share of those copies and put the saved episodes into it (``restore_carry``)."""
        sampler = self._fetch(refs[0])
        slot = (refs[0].binary(), int(first_copy), int(n_copies))
        share = self._shares.pop(slot, None) or sampler.share(n_copies)
        share.restore_carry(arrays)
        self._shares[slot] = share

    def forget(self, ref_ids: list[bytes]) -> None:
        """Drop these objects (a closed wrapper's sampler, with its kept paths, and its shares' environments)."""
        for key in ref_ids:
            self._objects.pop(key, None)
        for slot in [s for s in self._shares if s[0] in ref_ids]:
            self._shares.pop(slot).close()


_POOL: dict[str, Any] = {"connection": None, "actors": []}
"""The driver's actors, for the Ray connection named by ``connection``."""


def _actors(ray: Any, count: int, max_retries: int) -> list[Any]:
    """The first ``count`` actors of the pool of this Ray connection, made as needed."""
    context = ray.get_runtime_context()
    connection = f"{context.gcs_address}/{context.get_job_id()}"
    if _POOL["connection"] != connection:
        _POOL.update(connection=connection, actors=[])
    actors = _POOL["actors"]
    if len(actors) < count:
        cls = ray.remote(num_cpus=0, max_restarts=max_retries, max_task_retries=max_retries,
                         scheduling_strategy="SPREAD")(_RangeWorker)
        actors.extend(cls.remote() for _ in range(count - len(actors)))
    return actors[:count]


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
    """Samples a keyed batch with Ray actors: the wrapped sampler's interface and exactly its numbers. ``workers`` is
    the number of ranges (and actors) a batch is split into (default: the cluster's CPU count); ``address`` an
    existing cluster to join (default: the running Ray instance, or a new local one); ``max_retries`` how often an
    actor whose process died is restarted and its call re-run.

    The actors (module docstring) reserve no CPU (``num_cpus=0``, so that any number of workers can be asked for)
    and are spread over the cluster's nodes (``SPREAD``); they live as long as the connection. ``max_retries`` of
    the first wrapper that makes an actor holds for it."""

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
        self._max_retries = max_retries
        self._used: list[Any] = []  # the actors this wrapper has called
        self._policy: tuple[Any, Any] | None = None  # (policy object, its object reference)
        self._theta: tuple[bytes, Any] | None = None  # (θ's bytes, its object reference): the latest θ only
        self._carried = False  # whether the actors' shares hold episodes from a last sample_continuing

    @property
    def keeps_paths(self) -> bool:
        """Whether the workers keep their ranges' paths for the step checks (as the wrapped sampler does)."""
        return bool(getattr(self.inner, "keeps_paths", False))

    @property
    def horizon(self) -> int | None:
        """The wrapped sampler's episode cap (None when it has none)."""
        return getattr(self.inner, "horizon", None)

    @property
    def num_envs(self) -> int:
        """The wrapped sampler's copies (an AttributeError when it has none)."""
        return int(self.inner.num_envs)

    @property
    def continues_episodes(self) -> bool:
        """Whether the wrapped sampler can run episodes on across batches (:meth:`sample_continuing`)."""
        return hasattr(self.inner, "sample_continuing")

    def check_policy(self, policy: Any) -> None:
        self.inner.check_policy(policy)

    def _policy_ref(self, policy: Any) -> Any:
        """The policy's object reference, put once per policy object."""
        if self._policy is None or self._policy[0] is not policy:
            self._policy = (policy, self._ray.put(policy))
        return self._policy[1]

    def _theta_ref(self, theta: ArrayLike) -> Any:
        """θ's object reference, put once while its bytes are the same (Ray resolves it before the call)."""
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        if self._theta is None or self._theta[0] != theta.tobytes():
            self._theta = (theta.tobytes(), self._ray.put(theta))
        return self._theta[1]

    def _map(self, method: str, policy: Any, theta: ArrayLike, n_paths: int, rng: Any, first_path: int = 0,
             **options: Any) -> list[Any]:
        if not isinstance(rng, StreamKey):
            raise ValueError("rng: the ray backend needs a StreamKey (per-path streams), not a Generator")
        n = check_count(n_paths, "episodes")
        self.inner.check_policy(policy)
        ranges = split_paths(n, self.workers)
        actors = _actors(self._ray, len(ranges), self._max_retries)
        if len(actors) > len(self._used):
            self._used = actors
        refs, theta_ref = [self._inner_ref, self._policy_ref(policy)], self._theta_ref(theta)
        first = check_count(first_path, "first_path", 0)
        futures = [actor.run_range.remote(method, refs, theta_ref, b - a, rng, first + a, options)
                   for actor, (a, b) in zip(actors, ranges)]
        return self._get(futures)

    def _get(self, futures: list[Any]) -> list[Any]:
        try:
            return self._ray.get(futures)  # type: ignore[no-any-return]
        except self._ray.exceptions.RayError as exc:  # retries exhausted, cluster lost, covariant missing on a node
            cause = getattr(exc, "cause", None) or exc
            detail = re.sub(r"\x1b\[[0-9;]*m", "", " ".join(str(cause).split()))[:300]
            raise ValueError(f"backend: the Ray sampling tasks failed ({type(cause).__name__}: {detail})") from None

    def sample_continuing(self, policy: Any, theta: ArrayLike, steps_per_copy: int, key: StreamKey) -> Any:
        """As the wrapped sampler's ``sample_continuing``, its copies split over the workers, each stepping its
        share on environments it keeps between batches (module docstring): the same batch for any ``workers``."""
        from covariant.samplers.gym import ContinuedBatch

        if not self.continues_episodes:
            raise ValueError(no_continuing_episodes(self.inner))
        if not isinstance(key, StreamKey):
            raise ValueError("key: continuing episodes read a keyed stream (StreamKey)")
        self.inner.check_policy(policy)
        ranges = split_paths(self.num_envs, self.workers)
        actors = _actors(self._ray, len(ranges), self._max_retries)
        if len(actors) > len(self._used):
            self._used = actors
        refs, theta_ref = [self._inner_ref, self._policy_ref(policy)], self._theta_ref(theta)
        steps = check_count(steps_per_copy, "steps_per_copy")
        futures = [actor.run_continuing.remote(refs, theta_ref, steps, key, a, b - a, self._carried)
                   for actor, (a, b) in zip(actors, ranges)]
        shares = self._get(futures)
        self._carried = True
        return ContinuedBatch.merge(shares)

    def carry_state(self) -> dict[str, NDArray[np.float64]]:
        """The episodes the workers' shares carry into the next :meth:`sample_continuing`, joined in copy order as
        the wrapped sampler's ``carry_state`` gives them (empty before the first batch)."""
        if not self._carried:
            return {}
        ranges = split_paths(self.num_envs, self.workers)
        parts = self._get([actor.carry_state.remote([self._inner_ref], a, b - a)
                           for actor, (a, b) in zip(self._used, ranges)])
        if any(not p for p in parts):
            raise ValueError("backend: a Ray worker has lost the episodes its copies ran on (its process "
                             "restarted); they cannot be saved")
        return {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}

    def restore_carry(self, arrays: dict[str, NDArray[np.float64]]) -> None:
        """Give each worker its share of :meth:`carry_state`'s episodes (split in copy order), so that the next
        :meth:`sample_continuing` steps them on; the arrays are checked whole first, as the wrapped sampler's."""
        from covariant.samplers.gym import VectorEnvSampler

        if not isinstance(self.inner, VectorEnvSampler):
            raise ValueError(no_continuing_episodes(self.inner))
        ranges = split_paths(self.num_envs, self.workers)
        actors = _actors(self._ray, len(ranges), self._max_retries)
        self._used = actors if len(actors) > len(self._used) else self._used
        for name, value in arrays.items():
            if np.shape(value)[:1] != (self.num_envs,):
                raise ValueError(f"checkpoint: continuing episodes' {name} has shape {np.shape(value)}, and this "
                                 f"run has {self.num_envs} copies")
        self._get([actor.restore_carry.remote([self._inner_ref], a, b - a, {k: v[a:b] for k, v in arrays.items()})
                   for actor, (a, b) in zip(actors, ranges)])
        self._carried = True

    def check_carry_state(self) -> None:
        """The wrapped sampler's ``check_carry_state`` (on the driver: the workers' environments are the same)."""
        self.inner.check_carry_state()

    def sample(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, first_path: int = 0,
               max_length: int | None = None) -> StepBatch:
        """As the wrapped sampler's ``sample``; ``rng`` must be a :class:`StreamKey` (a generator cannot be split)."""
        options = {} if max_length is None else {"max_length": max_length}
        parts = self._map("sample_packed", policy, theta, n_paths, rng, first_path, **options)
        return StepBatch.concatenate([self.inner.unpack(p) for p in parts])

    def sample_sums(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey, reduction: Reduction,
                    first_path: int = 0) -> PathSums:
        """Each worker reduces its range to per-path sums; the driver only concatenates them."""
        reduction.check_sums()  # a settings error here, not a failed task on every worker
        return PathSums.concatenate(self._map("sample_sums", policy, theta, n_paths, rng, first_path,
                                              reduction=reduction))

    def trial_sums(self, policy: Any, theta: ArrayLike, trials: NDArray[np.float64], n_paths: int,
                   rng: StreamKey, reduction: Reduction, first_path: int = 0) -> TrialSums:
        """Each worker replays its range and measures the candidate steps."""
        return TrialSums.concatenate(self._map("trial_sums", policy, theta, n_paths, rng, first_path,
                                               reduction=reduction, trials=np.asarray(trials, dtype=np.float64)))

    def close(self) -> None:
        """Have the actors drop this wrapper's sampler (with the paths they keep) and policy; it can be used again."""
        ids = [self._inner_ref.binary()] + ([self._policy[1].binary()] if self._policy is not None else [])
        for actor in self._used:
            actor.forget.remote(ids)
        self._used, self._policy, self._carried = [], None, False
