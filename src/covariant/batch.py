"""The two batch types every sampler returns (docs/architecture.md): per-step paths and per-path sums.

Paths ξ = (o_0, a_0, r_0, o_1, …) are drawn from p(ξ; θ) (paper §1.1). A :class:`StepBatch` keeps every step,
padded to the longest path: entry [i, t] is meaningful when t < lengths[i]. A :class:`PathSums` keeps, per path,
only the sums the estimators need (:func:`covariant.estimators.reduce_steps` makes one from a StepBatch; the
Tetris kernel makes one in place). Both concatenate in path order, so a batch split over workers and joined again
is the batch sampled in one piece.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import Any

import numpy as np
import scipy.signal
from numpy.typing import NDArray

__all__ = ["PathSums", "StepBatch", "TrialSums", "discounted_suffix_sums", "row_sums"]


def discounted_suffix_sums(values: NDArray[np.float64], factor: float) -> NDArray[np.float64]:
    """c[i, t] = Σ_{u ≥ t} factor^{u − t} values[i, u] along axis 1 (a reversed first-order IIR filter)."""
    if factor == 0.0:
        return np.array(values, dtype=np.float64)
    return scipy.signal.lfilter([1.0], [1.0, -factor], values[:, ::-1], axis=1)[:, ::-1]


def row_sums(values: NDArray[Any]) -> NDArray[np.float64]:
    """Σ_t values[i, t] per row of an (N, T) array, added left to right (docs/distributed.md, "Per-path arithmetic").

    numpy's ``sum(axis=1)`` adds pairwise in blocks whose layout depends on the padded width T, so a path padded to
    a longer batch would round differently; a left-to-right sum is the same for any T (trailing zeros add
    exactly) and any number of rows, which makes per-path sums independent of how paths are split or gathered."""
    x = np.asarray(values, dtype=np.float64)
    if x.shape[1] == 0:
        return np.zeros(x.shape[0])
    return np.cumsum(x, axis=1)[:, -1] + 0.0  # + 0.0: a sum of −0.0 reads 0.0, as it would with padding


def _added_summaries(parts: list[Any]) -> dict[str, Any]:
    """The parts' summary figures added up key by key (a ValueError when there are no parts)."""
    if not parts:
        raise ValueError("parts: need at least one range")
    summary: dict[str, Any] = {}
    for p in parts:
        for key, value in p.summary.items():
            summary[key] = summary.get(key, 0) + value
    return summary


def _pad_concatenate(arrays: list[NDArray[Any]], width: int) -> NDArray[Any]:
    """Rows of (n_i, T_i, …) arrays stacked and zero-padded to T = ``width``."""
    if all(a.shape[1] == width for a in arrays):
        return np.concatenate(arrays)
    first = arrays[0]
    out = np.zeros((sum(a.shape[0] for a in arrays), width) + first.shape[2:], dtype=first.dtype)
    row = 0
    for a in arrays:
        out[row:row + a.shape[0], :a.shape[1]] = a
        row += a.shape[0]
    return out


class _Counts:
    """The two counts every batch has."""

    lengths: NDArray[np.int64]

    @property
    def n_paths(self) -> int:
        """N."""
        return int(self.lengths.shape[0])

    @property
    def n_steps(self) -> int:
        """Σ_i lengths[i], the steps these paths cost."""
        return int(self.lengths.sum())


@dataclass(frozen=True, eq=False)
class StepBatch(_Counts):
    """N sampled paths padded to the longest one.

    Attributes:
        observations: (N, T) observation indices (finite models) or (N, T, k) feature rows (environments).
        actions: (N, T) action indices or (N, T, m) continuous actions (as sampled, before any clipping).
        rewards: (N, T), 0 on padding.
        lengths: (N,) valid steps per path.
        terminated: (N,) whether a path ended by itself (the 1 − γ termination of §4.2, an episode's end) rather
            than at the horizon.
        states: (N, T) hidden states of a finite model, or None.
        final_observations: (N, k) the feature row of each path's last observation, the one its final step led
            to (environments), or None. A path cut at the horizon continues from it: ``truncation = bootstrap``
            reads V there (:func:`covariant.estimators.gae_weights`).
        summary: figures for the iteration record that only the sampler knows (e.g. truncated episodes).
    """

    observations: NDArray[Any]
    actions: NDArray[Any]
    rewards: NDArray[np.float64]
    lengths: NDArray[np.int64]
    terminated: NDArray[np.bool_]
    states: NDArray[np.int64] | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    final_observations: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        shape = self.rewards.shape
        if len(shape) != 2:
            raise ValueError(f"rewards: expected (N, T), got shape {shape}")
        for name in ("observations", "actions", "states"):
            value = getattr(self, name)
            if value is not None and value.shape[:2] != shape:
                raise ValueError(f"{name}: shape {value.shape} does not start with the rewards' (N, T) = {shape}")
        if self.lengths.shape != (shape[0],) or self.terminated.shape != (shape[0],):
            raise ValueError(f"lengths/terminated: expected shape ({shape[0]},)")
        final = self.final_observations
        if final is not None and (final.ndim != 2 or final.shape[0] != shape[0]
                                  or (self.observations.ndim == 3 and final.shape[1] != self.observations.shape[2])):
            raise ValueError(f"final_observations: expected one feature row per path, shape ({shape[0]}, k), got "
                             f"{final.shape}")
        if np.any(self.lengths < 0) or np.any(self.lengths > shape[1]):
            raise ValueError(f"lengths: must lie in [0, {shape[1]}]")

    @property
    def horizon(self) -> int:
        """The padded length T."""
        return int(self.rewards.shape[1])

    @cached_property
    def mask(self) -> NDArray[np.bool_]:
        """(N, T): True where a step is valid (made once per batch, read-only: an iteration reads it a dozen times)."""
        mask = np.arange(self.horizon)[None, :] < self.lengths[:, None]
        mask.setflags(write=False)
        return mask

    def returns(self, discount: float | None = None) -> NDArray[np.float64]:
        """Σ_t γᵗ r_t per path (γ = 1 when ``discount`` is None)."""
        return self.rewards.sum(axis=1) if discount is None else self.rewards @ (discount ** np.arange(self.horizon))

    def head(self, n_paths: int) -> StepBatch:
        """The first ``n_paths`` paths, padded to the longest of them; the summary (the sampler's figures of all the
        paths) is kept as it is."""
        n = int(n_paths)
        if not 1 <= n <= self.n_paths:
            raise ValueError(f"n_paths: must lie in [1, {self.n_paths}], got {n_paths!r}")
        width = max(1, int(self.lengths[:n].max()))

        def cut(value: NDArray[Any] | None) -> NDArray[Any] | None:
            return None if value is None else value[:n, :width]

        return StepBatch(observations=cut(self.observations), actions=cut(self.actions), rewards=cut(self.rewards),
                         lengths=self.lengths[:n], terminated=self.terminated[:n], states=cut(self.states),
                         summary=dict(self.summary),
                         final_observations=None if self.final_observations is None else self.final_observations[:n])

    def first_steps(self, n_steps: int) -> StepBatch:
        """The batch's first ``n_steps`` steps, paths in order: the paths before the one that reaches ``n_steps``
        whole, that one cut after its step ``n_steps − (steps before it) − 1``. A path cut short of its end is not
        terminated, and its final observation is the one its last kept step led to (row ``[i, kept]`` of the
        observations), so ``truncation = bootstrap`` continues it by V there, as a path cut at the time limit. A
        ValueError unless the batch has at least ``n_steps`` steps and final observations."""
        n = int(n_steps)
        total = self.n_steps
        if not 1 <= n <= total:
            raise ValueError(f"n_steps: must lie in [1, {total}] (the batch's steps), got {n_steps!r}")
        if self.final_observations is None:
            raise ValueError("final_observations: cutting a path needs the observation it is cut at")
        before = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])
        last = int(np.flatnonzero(before + self.lengths >= n)[0])
        kept = n - int(before[last])
        head = self.head(last + 1)
        if kept == int(self.lengths[last]):
            return head
        lengths, terminated = head.lengths.copy(), head.terminated.copy()
        lengths[last], terminated[last] = kept, False
        final = head.final_observations.copy()  # type: ignore[union-attr]  # checked above
        final[last] = self.observations[last, kept]
        width = max(1, int(lengths.max()))
        valid = np.arange(width)[None, :] < lengths[:, None]

        def trim(value: NDArray[Any] | None) -> NDArray[Any] | None:
            if value is None:
                return None
            out = np.array(value[:, :width])
            out[~valid] = 0
            return out

        return StepBatch(observations=trim(head.observations), actions=trim(head.actions), rewards=trim(head.rewards),
                         lengths=lengths, terminated=terminated, states=trim(head.states), summary=dict(self.summary),
                         final_observations=final)

    @staticmethod
    def concatenate(parts: list[StepBatch]) -> StepBatch:
        """Consecutive ranges of one batch as one batch, padded to the longest path of all."""
        summary = _added_summaries(parts)
        lengths = np.concatenate([p.lengths for p in parts]).astype(np.int64)
        width = max(1, int(lengths.max()))

        def join(name: str) -> NDArray[Any] | None:
            arrays = [getattr(p, name) for p in parts]
            return None if arrays[0] is None else _pad_concatenate(arrays, width)

        return StepBatch(observations=join("observations"), actions=join("actions"), rewards=join("rewards"),
                         lengths=lengths, terminated=np.concatenate([p.terminated for p in parts]).astype(bool),
                         states=join("states"), summary=summary,
                         final_observations=None if any(p.final_observations is None for p in parts)
                         else np.concatenate([p.final_observations for p in parts]))


@dataclass(frozen=True, eq=False)
class PathSums(_Counts):
    """Per-path sums of a batch: everything the estimators and critics read, n + a few numbers a path.

    ``values``, ``lengths`` and ``terminated`` are always present; the others only when the estimate asked for
    them (:class:`covariant.estimators.Reduction`). With ψ_t = ∇θ log π(a_t|o_t) and the per-step weights of
    :class:`~covariant.objectives.GradientTerms`:

    Attributes:
        values: (N,) per-path samples of J.
        lengths, terminated: as in :class:`StepBatch`.
        signal_scores: (N, n) Σ_t signal_t ψ_t (a per-time baseline, when one is used, already subtracted).
        unit_scores: (N, n) Σ_t unit_t ψ_t, and ``baseline_total``, ``baseline_count`` (N,): the parts of a
            constant baseline b = Σ total / Σ count, applied by the estimator as signal − b·unit.
        scores, returns: (N, n) Σ_t ψ_t and (N,) the return, for REINFORCE's per-component baseline.
        metric_scores: (N, n) Σ_t √w_t ψ_t, the rows of Algorithm 1's metric.
        fisher: (N, …) per-path Σ_t w_t F(o_t) in the policy's statistic (:meth:`Policy.fisher_rows`).
        metric_weight: (N,) Σ_t w_t (the metric's total weight per path).
        critic_scores, critic_returns: (N, n) Σ_t cᵗψ_t and (N,) Σ_t cᵗr_t for the episodic critic (§5).
        first_observations: (N,) o_0 (finite observations only).
        lstdq_matrix, lstdq_vector, lstdq_rows: per-path terms of LSTD-Q(λ)'s A, b and transition count.
        summary: figures for the iteration record (added up over parts).
    """

    values: NDArray[np.float64]
    lengths: NDArray[np.int64]
    terminated: NDArray[np.bool_]
    signal_scores: NDArray[np.float64] | None = None
    unit_scores: NDArray[np.float64] | None = None
    baseline_total: NDArray[np.float64] | None = None
    baseline_count: NDArray[np.float64] | None = None
    scores: NDArray[np.float64] | None = None
    returns: NDArray[np.float64] | None = None
    metric_scores: NDArray[np.float64] | None = None
    fisher: NDArray[np.float64] | None = None
    metric_weight: NDArray[np.float64] | None = None
    critic_scores: NDArray[np.float64] | None = None
    critic_returns: NDArray[np.float64] | None = None
    first_observations: NDArray[np.int64] | None = None
    lstdq_matrix: NDArray[np.float64] | None = None
    lstdq_vector: NDArray[np.float64] | None = None
    lstdq_rows: NDArray[np.int64] | None = None
    summary: dict[str, Any] = field(default_factory=dict)

    def require(self, name: str, purpose: str) -> NDArray[Any]:
        """The array ``name``, or a ValueError saying that ``purpose`` needs it."""
        value = getattr(self, name)
        if value is None:
            raise ValueError(f"gather: {purpose} needs per-path '{name}', which this batch does not carry")
        return value

    @staticmethod
    def concatenate(parts: list[PathSums]) -> PathSums:
        """The sums of consecutive ranges of one batch, as one (rows in order; figures added up)."""
        summary = _added_summaries(parts)
        names = [f.name for f in fields(PathSums) if f.name != "summary"]
        out = {k: None if getattr(parts[0], k) is None else np.concatenate([getattr(q, k) for q in parts])
               for k in names}
        return PathSums(**out, summary=summary)


@dataclass(frozen=True, eq=False)
class TrialSums:
    """Per-path sums that check K candidate steps θ_k = θ + Δ_k on the paths of a batch (replayed from their
    streams): ``kl`` (N, K) Σ_t w_t KL(π_θ(·|o_t) ‖ π_θk(·|o_t)) with the metric's weights, and ``signal``,
    ``unit`` (N, K) Σ_t (ρ_t − 1)·signal_t and Σ_t (ρ_t − 1)·unit_t with ρ_t = π_θk(a_t|o_t)/π_θ(a_t|o_t), the
    parts of the importance-sampled surrogate change (1/N) Σ_i (signal − b·unit) for a constant baseline b."""

    kl: NDArray[np.float64]
    signal: NDArray[np.float64]
    unit: NDArray[np.float64]

    @staticmethod
    def concatenate(parts: list[TrialSums]) -> TrialSums:
        """The trial sums of consecutive ranges of one batch, as one."""
        return TrialSums(*(np.concatenate([getattr(p, name) for p in parts]) for name in ("kl", "signal", "unit")))
