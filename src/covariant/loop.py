"""The one training loop (docs/architecture.md): every problem, every method, every step rule, exact or sampled.

Each iteration k:

    source.evidence(policy, θ, k)   — a sampled batch's estimates (the batch keyed (seed, (k,))), or exact ones
      → update(evidence)            — direction ∘ step rule (:mod:`covariant.updates`) → Δθ, or a refusal
      → θ ← θ + Δθ, one record, callbacks (evaluation, progress, checkpoints; any may stop the run)

The only randomness is the keyed streams, so the iteration number and θ are the whole state — with what the source
learns between iterations, when it learns anything (a learned value function's weights, the policy's input moments,
:meth:`SampledSource.state_arrays`): a run resumed from a checkpoint after iteration k
(:class:`~covariant.checkpoint.TrainState`) ends bit-identical to an unbroken one.

Records (one per iteration, :func:`record_of`): ``iteration``; ``J`` and ``J_stderr`` (at θ before the step;
the exact J when the source is exact); ``exact_J`` when an exact value is known; ``grad_norm``,
``grad_stderr_norm``; ``natural_sq`` (gᵀG⁺g); ``step_metric_length``; ``kl`` and ``surrogate_improvement`` (of
the accepted step, None where not measured); ``expected_improvement`` (gᵀΔθ); ``solver``, ``solver_residual``,
``solver_iterations``, ``solver_converged``, ``solver_damping`` (the δ solved with); ``accepted``, ``reason``,
``backtracks``; ``episodes``, ``steps``, ``total_steps`` (every env-step sampled so far, those of episodes a
batch measured in steps left out included), ``mean_length``, ``discarded_steps`` (such a batch only),
``complete_episodes`` (a batch cut at its steps only: its whole episodes, over which J is taken);
``wall_time_iteration`` and ``wall_time_total`` (seconds, the total since the run began, resumed segments
included); the sampler's own figures (e.g. Tetris' ``pieces``, an environment's ``truncated_episodes``: these
count every path the sampler ran, so in a batch measured in steps the left-out ones too); and what callbacks add
(evaluations: ``eval_return``…). A diverged iteration has ``diverged`` true and ends the run.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.batch import PathSums, StepBatch
from covariant.critics import CriticFit, enac_from_sums, lstdq_fit, lstdq_from_terms
from covariant.estimators import (Estimate, Reduction, estimate, exact_fisher_rows, standard_errors, step_trial,
                                  trial_outcomes, trial_terms)
from covariant.metric import LinearCoordinates, Metric, PulledBackMetric
from covariant.policies.base import check_theta
from covariant.samplers.base import no_continuing_episodes
from covariant.samplers.streams import VALUE_FIT, StreamKey
from covariant.updates import Step, TrialOutcome, Update
from covariant.value import merge_moments, moments_scale

__all__ = ["BATCH_ENDS", "GATHERS", "Diverged", "Evidence", "LoopState", "RunResult",
           "SampledSource", "Source", "TrainState", "in_coordinates", "record_of", "resolve_gather", "run",
           "steps_prefix"]

GATHERS: tuple[str, ...] = ("auto", "paths", "statistics")


class Diverged(Exception):
    """Raised by a source when θ leaves the region where J is finite (an unstable controller); ends the run."""


@dataclass
class Evidence:
    """What one iteration knows at θ: J, ∇J, the metric, and how to check a step and fit a critic there.

    ``trial(Δ)`` measures θ + Δ on the same paths (or exactly); it may have ``prefetch(deltas)``. ``cheap_trial``
    says whether measuring an accepted step afterwards is cheap (no re-sampling)."""

    J: float
    J_stderr: float | None
    gradient: NDArray[np.float64]
    gradient_stderr: NDArray[np.float64] | None
    metric: Metric
    n_paths: int
    n_steps: int
    trial: Callable[[NDArray[np.float64]], TrialOutcome]
    critic: Callable[[str], CriticFit]
    cheap_trial: bool = True
    figures: dict[str, Any] = field(default_factory=dict)
    discarded_steps: int = 0
    """Env-steps sampled for this iteration but not in its batch (episodes begun beyond a batch measured in steps)."""
    coordinates: LinearCoordinates | None = None
    """When set, the gradient, metric and trials are in coordinates θ̃ of θ, θ = Aθ̃ (:func:`in_coordinates`), and
    :func:`run` moves θ by A·Δθ̃."""


class _MappedTrial:
    """A trial of steps Δθ̃ in other coordinates: the trial of AΔθ̃ in θ (with its prefetch, when it has one)."""

    def __init__(self, trial: Callable[[NDArray[np.float64]], TrialOutcome], coordinates: LinearCoordinates) -> None:
        self._trial, self._coordinates = trial, coordinates
        if hasattr(trial, "prefetch"):
            self.prefetch = self._prefetch

    def _prefetch(self, deltas: Sequence[NDArray[np.float64]]) -> None:
        self._trial.prefetch([self._coordinates.forward(d) for d in deltas])  # type: ignore[attr-defined]

    def __call__(self, delta: NDArray[np.float64]) -> TrialOutcome:
        return self._trial(self._coordinates.forward(delta))


def in_coordinates(evidence: Evidence, coordinates: LinearCoordinates) -> Evidence:
    """The same evidence in coordinates θ̃ with θ = Aθ̃ (§2.1): the gradient Aᵀg, the metric AᵀGA
    (:class:`~covariant.metric.PulledBackMetric`), a trial of Δθ̃ that of AΔθ̃. Every update then works in θ̃
    unchanged and :func:`run` maps its step back. An undamped natural step is the same in either; a damped one, CG's
    iterates and a vanilla step are those of θ̃. The per-entry standard errors of g do not carry over (Aᵀ mixes
    entries): they are dropped. A critic's direction is in θ's own coordinates, so it is refused here."""

    def critic(kind: str) -> CriticFit:
        raise ValueError(f"method: the {kind} critic's direction is in the policy's own coordinates; it cannot be "
                         "used with policy-inputs normalised")

    return dataclasses.replace(evidence, gradient=coordinates.adjoint(evidence.gradient), gradient_stderr=None,
                               metric=PulledBackMetric(evidence.metric, coordinates),
                               trial=_MappedTrial(evidence.trial, coordinates), critic=critic,
                               coordinates=coordinates)


class Source(Protocol):
    """Where evidence comes from: a sampler with estimators, or an exact oracle (:mod:`covariant.exact.oracles`)."""

    def evidence(self, policy: Any, theta: NDArray[np.float64], iteration: int) -> Evidence: ...


def resolve_gather(gather: str, reduction: Reduction, policy: Any, episodes: int) -> str:
    """``paths`` or ``statistics`` for the setting ``gather``: ``auto`` is ``statistics`` where per-path sums carry
    the whole estimate and give exactly the path gather's numbers — a policy whose per-path sums are exact
    (:attr:`~covariant.policies.base.PolicyBase.exact_path_sums`: the finite-observation softmax policies), no
    per-time baseline, the per-step metric's and NAC's per-path terms within their memory limits — and ``paths``
    otherwise. The choice is one
    of cost only: statistics send O(n) numbers per path instead of every step (docs/distributed.md)."""
    if gather != "auto":
        return gather
    if reduction.per_time_baseline or not getattr(policy, "exact_path_sums", False):
        return "paths"
    if reduction.settings.metric == "per-step" and not exact_fisher_rows(policy, episodes):
        return "paths"  # so many visit counts that a whole batch uses its flat metric instead
    if reduction.critic == "nac":
        from covariant.critics import lstdq_per_path_fits

        if not hasattr(policy, "n_observations") or not lstdq_per_path_fits(policy, episodes, reduction.objective):
            return "paths"
    return "statistics"


class _SumsTrial:
    """The step check of per-path sums: the candidates are measured on the batch's paths by the sampler
    (``sampler.trial_sums``: on the paths it kept, or by replaying them from their streams) and combined by
    :func:`~covariant.estimators.trial_outcomes`, as the path gather combines its own trial sums."""

    def __init__(self, sampler: Any, policy: Any, theta: NDArray[np.float64], n_paths: int, key: StreamKey,
                 reduction: Reduction, est: Estimate) -> None:
        self._args, self._est = (sampler, policy, theta, n_paths, key, reduction), est
        self._cache: dict[bytes, TrialOutcome] = {}

    def _measure(self, deltas: Sequence[NDArray[np.float64]]) -> None:
        sampler, policy, theta, n_paths, key, reduction = self._args
        if not (todo := [d for d in deltas if d.tobytes() not in self._cache]):
            return
        sums = sampler.trial_sums(policy, theta, theta[None, :] + np.stack(todo), n_paths, key, reduction)
        for d, outcome in zip(todo, trial_outcomes(sums, self._est)):
            self._cache[d.tobytes()] = TrialOutcome(*outcome)

    def __call__(self, delta: NDArray[np.float64]) -> TrialOutcome:
        if delta.tobytes() not in self._cache:
            self._measure([delta])
        return self._cache[delta.tobytes()]


class _ReplayTrial(_SumsTrial):
    """A :class:`_SumsTrial` whose sampler re-samples for every check: all candidates in one replay when the rule
    prefetches them."""

    def prefetch(self, deltas: Sequence[NDArray[np.float64]]) -> None:
        self._measure(deltas)


def steps_prefix(lengths: NDArray[np.int64], min_steps: int, min_paths: int = 2) -> int | None:
    """How many of the first paths make a batch of at least ``min_steps`` steps (and ``min_paths`` paths): the
    fewest, in order; None while ``lengths`` (the first paths' lengths, in order) are not enough."""
    reached = np.flatnonzero(np.cumsum(lengths) >= min_steps)
    if reached.size == 0 or lengths.size < min_paths:
        return None
    return max(int(reached[0]) + 1, int(min_paths))


BATCH_ENDS: tuple[str, ...] = ("whole", "cut", "continue")
"""Where a batch measured in steps (``batch-steps``) ends: after the episode that reaches the count, exactly at it
with that episode cut, or exactly at it with every copy's episode running on into the next batch
(:class:`SampledSource`)."""



CONTINUING = "continuing."
"""The prefix of a checkpoint's arrays that hold the episodes ``batch-end continue`` carries into the next batch
(:meth:`SampledSource.state_arrays`; the sampler's ``carry_state``)."""


@dataclass
class SampledSource:
    """Evidence from a sampler: ``episodes`` paths per iteration from the stream (seed, (k,)), every step gathered
    (``paths``), each path reduced where it was sampled (``statistics``), or the latter wherever it applies
    (``auto``, :func:`resolve_gather`).

    With ``batch_steps`` (and ``batch_end = "whole"``, the default) the batch is instead the fewest of the stream's
    paths 0, 1, 2, …, in order, with at least that many steps in all (and at least 2 paths; :func:`steps_prefix`):
    which paths those are depends on the seed, the key and θ alone, as every path does, so not on how many are
    sampled at once. They are sampled in pieces
    (``sampler.sample(…, first_path=…)``): two paths, then as many as their mean length says still fit; the steps
    of paths sampled beyond the batch are counted (:attr:`Evidence.discarded_steps`) but not used. Such batches
    keep their paths (the ``paths`` gather).

    With ``batch_end = "cut"``, the batch is exactly the first ``batch_steps`` steps of those paths
    (:meth:`StepBatch.first_steps`), as TRPO's fixed rollouts of 2048 steps are: the path that reaches the count
    is cut there, not terminated, and continues by V at the observation it is cut at (so it needs ``truncation =
    bootstrap``). Its pieces are as many paths as twice the longest so far says fit in what is missing, each
    stopped at the steps still missing (``max_length``), so the rest of a cut path is not stepped; what a piece
    did step beyond the cut (paths longer than any before them) is counted as discarded. Every batch then costs ``batch_steps`` env-steps, where whole episodes overshoot by half an episode on average. J is
    the mean return of the batch's whole episodes (figure ``complete_episodes``), the cut path's partial return
    left out; ``horizon`` is the sampler's episode cap, which tells a path cut by the batch from one ended by the
    time limit.

    With ``batch_end = "continue"``, the copies' episodes run on across batches, as TRPO's and PPO's rollouts do:
    each batch is exactly ``batch_steps`` env-steps, ``batch_steps / num_envs`` of every copy
    (:meth:`covariant.samplers.gym.VectorEnvSampler.sample_continuing`), its paths the pieces of episodes they
    stepped: the rest of an episode an earlier batch cut, whole episodes, and the piece the batch's end cuts, which
    continues by V at the observation it is cut at (``truncation = bootstrap``) and runs on in the next batch. Each
    copy's share must reach the horizon, so every batch ends an episode on every copy; J is the mean return of the
    episodes that end in the batch, their steps in earlier batches included (figure ``complete_episodes``). The
    carried episodes live in the sampler's environments (on the Ray backend in the workers', each keeping its share
    of the copies: :class:`~covariant.samplers.distributed.RaySampler`, the same numbers for any worker count), and
    checkpoints save them (each copy's environment state, :func:`covariant.samplers.gym.environment_state`: MuJoCo
    and classic-control environments), so a resumed run steps them on to the bit; the numbers depend on
    ``num_envs``, as any rollout over copies does.

    With ``input_moments`` (the count, mean and sum of squared deviations of the policy's input rows so far: the
    pilot's at the start; ``policy-inputs normalised``) each batch's visited rows are merged into them before its
    estimate (:func:`covariant.value.merge_moments`), and the evidence is given in the coordinates θ̃ of the network
    on inputs standardised by them (``policy.input_coordinates``, :func:`in_coordinates`). That is sb3's VecNormalize
    for the policy, its first layer rescaled at each merge so that π does not change, with θ itself kept in the raw
    inputs' coordinates: a saved network needs no statistics beside it. The moments are what the source learns
    between iterations (:meth:`state_arrays`)."""

    sampler: Any
    reduction: Reduction
    episodes: int
    seed: int
    gather: str = "auto"
    batch_steps: int | None = None
    batch_end: str = "whole"
    input_moments: tuple[int, NDArray[np.float64], NDArray[np.float64]] | None = None

    _resolved: list[tuple[Any, str]] = field(default_factory=list, init=False, repr=False, compare=False)

    def _gather_for(self, policy: Any) -> str:
        """:func:`resolve_gather` for ``policy``, resolved once per run (settings, policy and episodes are fixed)."""
        for known, gather in self._resolved:
            if known is policy:
                return gather
        gather = "paths" if self.batch_steps is not None else resolve_gather(self.gather, self.reduction, policy,
                                                                             self.episodes)
        self._resolved.append((policy, gather))
        return gather

    def __post_init__(self) -> None:
        if self.gather not in GATHERS:
            raise ValueError(f"gather: unknown '{self.gather}' (choose from {', '.join(GATHERS)})")
        if self.batch_steps is not None:
            if isinstance(self.batch_steps, bool) or not isinstance(self.batch_steps, (int, np.integer)) \
                    or self.batch_steps < 2:
                raise ValueError(f"batch-steps: must be an integer >= 2, got {self.batch_steps!r}")
            if self.gather == "statistics":
                raise ValueError("gather: a batch measured in steps (batch-steps) keeps its paths; use 'paths' or "
                                 "'auto'")
        if self.batch_end not in BATCH_ENDS:
            raise ValueError(f"batch-end: unknown {self.batch_end!r} (choose from {', '.join(BATCH_ENDS)})")
        if self.batch_end == "cut":
            if self.batch_steps is None:
                raise ValueError("batch-end: cut ends a batch measured in steps; give batch-steps")
            if self.reduction.settings.truncation != "bootstrap":
                raise ValueError("batch-end: cut continues the cut path by V at the observation it is cut at; needs "
                                 "truncation 'bootstrap'")
            horizon = getattr(self.sampler, "horizon", None)
            if horizon is None:
                raise ValueError("batch-end: cut needs a sampler with an episode cap (horizon)")
            if self.batch_steps <= horizon:
                raise ValueError(f"batch-end: cut needs batch-steps ({self.batch_steps}) above the horizon "
                                 f"({horizon}), so that every batch holds a whole episode")
        if self.batch_end == "continue":
            self._check_continuing()
        if self.gather == "statistics":
            self.reduction.check_sums()
        if self.input_moments is not None:
            if self.gather == "statistics":
                raise ValueError("policy-inputs: normalised reads each batch's observations; gather 'paths' or 'auto'")
            self.input_moments = _checked_moments(self.input_moments)

    def _check_continuing(self) -> None:
        """``batch_end = "continue"``'s refusals, each naming what stops it (class docstring)."""
        if self.batch_steps is None:
            raise ValueError("batch-end: continue runs episodes on across batches of a number of steps; give "
                             "batch-steps")
        if self.reduction.settings.truncation != "bootstrap":
            raise ValueError("batch-end: continue cuts an episode at each batch's end, which continues by V at the "
                             "observation it is cut at; needs truncation 'bootstrap'")
        if self.reduction.settings.metric == "algorithm1":
            raise ValueError("batch-end: continue makes batches of pieces of episodes, and the path metric (metric "
                             "algorithm1) sums scores over whole episodes; use metric per-step")
        if not getattr(self.sampler, "continues_episodes", hasattr(self.sampler, "sample_continuing")):
            raise ValueError(no_continuing_episodes(self.sampler))
        copies = int(self.sampler.num_envs)
        if self.batch_steps % copies:
            raise ValueError(f"batch-end: continue needs batch-steps ({self.batch_steps}) a multiple of num-envs "
                             f"({copies}): every copy steps its share")
        if self.batch_steps // copies < self.sampler.horizon:
            raise ValueError(f"batch-end: continue needs batch-steps / num-envs ({self.batch_steps // copies}) to "
                             f"reach the horizon ({self.sampler.horizon}), so that every batch ends an episode on "
                             "every copy")

    def input_scale(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(m, s) the policy's inputs are standardised by now (:func:`covariant.value.moments_scale`)."""
        assert self.input_moments is not None
        return moments_scale(*self.input_moments)

    def _input_coordinates(self, policy: Any, batch: StepBatch | PathSums) -> LinearCoordinates:
        """Merge the batch's visited rows into the input moments; the policy's coordinates on inputs standardised by
        them."""
        if not isinstance(batch, StepBatch):
            raise ValueError("policy-inputs: normalised reads each batch's observations; gather 'paths'")
        assert self.input_moments is not None
        self.input_moments = merge_moments(*self.input_moments, batch.observations[batch.mask].astype(np.float64))
        return policy.input_coordinates(*self.input_scale())  # type: ignore[no-any-return]

    def _sample_steps(self, policy: Any, theta: NDArray[np.float64], key: StreamKey) -> tuple[StepBatch, int]:
        """The batch of at least ``batch_steps`` steps (exactly that many with ``batch_end = "cut"``; class
        docstring) and the steps sampled beyond it."""
        assert self.batch_steps is not None
        parts: list[StepBatch] = []
        lengths = np.zeros(0, dtype=np.int64)

        def enough() -> bool:
            if self.batch_end == "cut":
                return int(lengths.sum()) >= self.batch_steps
            return steps_prefix(lengths, self.batch_steps) is not None

        while not enough():
            # first two paths, then as many as their mean length says fit in what is missing (the last piece is
            # then mostly one path): the pieces, like the paths, depend on this iteration alone, so a resumed run
            # discards the same steps. A cut batch sizes its pieces by twice the longest path so far, so that a piece
            # seldom steps paths beyond the cut: the last piece is one path, stopped where the batch ends.
            missing = self.batch_steps - int(lengths.sum())
            per_path = float(2 * lengths.max() if self.batch_end == "cut" else lengths.mean()) if lengths.size else 1.0
            need = 2 if not lengths.size else math.floor(missing / max(per_path, 1.0))
            options = {"max_length": missing} if self.batch_end == "cut" else {}
            part = self.sampler.sample(policy, theta, max(need, 1), key, first_path=lengths.size, **options)
            parts.append(part)
            lengths = np.concatenate([lengths, part.lengths.astype(np.int64)])
        whole = parts[0] if len(parts) == 1 else StepBatch.concatenate(parts)
        if self.batch_end == "cut":
            batch = whole.first_steps(self.batch_steps)
            return batch, int(lengths.sum()) - batch.n_steps
        keep = steps_prefix(lengths, self.batch_steps)
        assert keep is not None
        batch = whole if keep == whole.n_paths else whole.head(keep)
        return batch, int(lengths[keep:].sum())

    def _complete(self, batch: StepBatch) -> NDArray[np.bool_]:
        """(N,) which paths of a cut batch are whole episodes: all but a last one that stopped before both its
        termination and the horizon (the one the batch cut)."""
        complete = np.ones(batch.n_paths, dtype=bool)
        last = batch.n_paths - 1
        complete[last] = bool(batch.terminated[last]) or int(batch.lengths[last]) >= int(self.sampler.horizon)
        return complete

    def evidence(self, policy: Any, theta: NDArray[np.float64], iteration: int) -> Evidence:
        key = StreamKey.for_iteration(self.seed, iteration)
        reduction, discarded = self.reduction, 0
        continued = None
        batch: StepBatch | PathSums
        if self.batch_end == "continue":
            assert self.batch_steps is not None
            continued = self.sampler.sample_continuing(policy, theta, self.batch_steps // self.sampler.num_envs, key)
            batch = continued.batch
        elif self.batch_steps is not None:
            batch, discarded = self._sample_steps(policy, theta, key)
        elif self._gather_for(policy) == "paths":
            batch = self.sampler.sample(policy, theta, self.episodes, key)
        else:
            batch = self.sampler.sample_sums(policy, theta, self.episodes, key, reduction)
        figures: dict[str, Any] = {"mean_length": float(batch.lengths.mean()), **batch.summary}
        if self.batch_steps is not None:
            figures["discarded_steps"] = discarded
        if continued is not None:  # the episodes that ended, whole: their length, not the pieces'
            figures["mean_length"] = float(continued.episode_lengths.mean())
            figures["complete_episodes"] = int(continued.episode_returns.size)
        complete = self._complete(batch) if self.batch_end == "cut" and isinstance(batch, StepBatch) else None
        if complete is not None:
            figures["complete_episodes"] = int(complete.sum())
        values = batch.rewards if isinstance(batch, StepBatch) else batch.values
        if not np.all(np.isfinite(values)) or (isinstance(batch, StepBatch) and batch.observations.dtype.kind == "f"
                                                and not np.all(np.isfinite(batch.observations))):
            raise Diverged("sampled rewards or observations are not finite: the controller diverged")
        coordinates = None if self.input_moments is None else self._input_coordinates(policy, batch)
        est = estimate(policy, theta, batch, reduction)
        if reduction.value_function is not None and isinstance(batch, StepBatch):
            figures.update(self._fit_value(batch, est, iteration))
        g = est.gradient
        keeps = isinstance(batch, StepBatch) or bool(getattr(self.sampler, "keeps_paths", False))
        if isinstance(batch, StepBatch):
            step_batch = batch

            def trial(delta: NDArray[np.float64]) -> TrialOutcome:
                if reduction.per_time_baseline:  # weights over the whole batch: no per-path trial sums
                    return TrialOutcome(*step_trial(policy, theta, theta + delta, step_batch, est))
                sums = trial_terms(policy, theta, (theta + delta)[None, :], step_batch, reduction)
                return TrialOutcome(*trial_outcomes(sums, est)[0])
        else:
            trial = (_SumsTrial if keeps else _ReplayTrial)(self.sampler, policy, theta, self.episodes, key,
                                                            reduction, est)

        def critic(kind: str) -> CriticFit:
            if kind == "enac":
                return enac_from_sums(est.sums, reduction.objective, reduction.start_features,
                                      getattr(policy, "n_observations", None))
            if est.sums.lstdq_matrix is None:  # paths beyond the per-path terms' memory limit
                return lstdq_fit(policy, theta, batch, reduction.objective, reduction.critic_lambda)
            matrix, vector, rows = (est.sums.require(k, "nac") for k in ("lstdq_matrix", "lstdq_vector", "lstdq_rows"))
            return lstdq_from_terms(matrix.sum(axis=0), vector.sum(axis=0), int(rows.sum()), policy.n_params,
                                    reduction.objective)

        J, J_stderr = g.value, _finite(g.value_stderr)
        if continued is not None:  # the pieces' returns are parts of episodes: J over those that ended, whole
            ended = continued.episode_returns
            J = float(ended.mean())
            J_stderr = _finite(float(standard_errors(ended[:, None])[0])) if ended.size > 1 else None
        if complete is not None:  # the cut path's return is a part of one: J over the whole episodes
            whole = est.sums.values[complete]
            J = float(whole.mean())
            J_stderr = _finite(float(standard_errors(whole[:, None])[0])) if whole.size > 1 else None
        evidence = Evidence(J=J, J_stderr=J_stderr, gradient=g.gradient, gradient_stderr=g.stderr,
                            metric=est.metric, n_paths=batch.n_paths, n_steps=batch.n_steps, trial=trial,
                            critic=critic, cheap_trial=keeps, figures=figures, discarded_steps=discarded)
        return evidence if coordinates is None else in_coordinates(evidence, coordinates)

    def _fit_value(self, batch: StepBatch, est: Estimate, iteration: int) -> dict[str, Any]:
        """Fit the learned V (:mod:`covariant.value`) on this batch's λ-returns V + A, after the estimate used the V
        of the earlier batches; the minibatch orders come from the stream (seed, (k, VALUE_FIT)). Its figures:
        ``value_explained_variance`` of the V used (before the fit: out of sample) and the fit's ``value_loss``."""
        from covariant.value import explained_variance

        value, mask = self.reduction.value_function, batch.mask
        V, targets = est.values, est.value_targets
        assert V is not None and targets is not None  # the value baseline's estimate carries both
        rng = np.random.Generator(StreamKey(self.seed, (iteration, VALUE_FIT)).bit_generator())
        return {"value_explained_variance": explained_variance(V[mask], targets[mask]),
                **value.fit(batch.observations, targets, mask, rng)}

    def state_arrays(self) -> dict[str, NDArray[np.float64]]:
        """What the source learns or carries between iterations (a learned V's weights, the policy's input moments,
        the episodes ``batch-end continue`` runs on into the next batch), for checkpoints; empty otherwise."""
        value = self.reduction.value_function
        arrays = {} if value is None else {f"value.{k}": v for k, v in value.state_arrays().items()}
        if self.input_moments is not None:
            count, mean, m2 = self.input_moments
            arrays["policy_inputs.moments"] = np.concatenate([[float(count)], mean, m2])
        if self.batch_end == "continue":  # "carried" 0: no batch yet, so no episodes to carry
            carried = self.sampler.carry_state()
            arrays.update({f"{CONTINUING}{k}": v for k, v in carried.items()})
            arrays[f"{CONTINUING}carried"] = np.array([float(bool(carried))])
        return arrays

    def load_state_arrays(self, arrays: dict[str, NDArray[np.float64]]) -> None:
        """Restore :meth:`state_arrays` (from a checkpoint); a ValueError if they do not belong to this source."""
        arrays = dict(arrays)
        carried = {k.removeprefix(CONTINUING): arrays.pop(k) for k in [k for k in arrays if k.startswith(CONTINUING)]}
        if self.batch_end == "continue":
            if "carried" not in carried:
                raise ValueError("checkpoint: it holds no episodes running on across batches, and this run's "
                                 "batch-end is continue (checkpoints of such runs before 2026-12-25 did not save "
                                 "them); start a new run")
            if np.asarray(carried.pop("carried")).ravel()[:1].tolist() == [1.0]:
                self.sampler.restore_carry(carried)
            else:
                self.sampler.close()  # no batch before the save: the next begins new episodes
        elif carried:
            raise ValueError("checkpoint: it holds episodes running on across batches (batch-end continue), and "
                             f"this run's batch-end is {self.batch_end}")
        moments = arrays.pop("policy_inputs.moments", None)
        if (moments is None) != (self.input_moments is None):
            raise ValueError("checkpoint: " + ("it has no policy input moments, and this run normalises the policy's "
                                               "inputs (policy-inputs normalised)" if moments is None else
                                               "it holds policy input moments (policy-inputs normalised), and this "
                                               "run has none"))
        if moments is not None:
            assert self.input_moments is not None
            k = self.input_moments[1].size
            moments = np.asarray(moments, dtype=np.float64)
            if moments.shape != (1 + 2 * k,):
                raise ValueError(f"checkpoint: policy_inputs.moments has shape {moments.shape}; expected the count, "
                                 f"{k} means and {k} sums of squared deviations")
            self.input_moments = _checked_moments((moments[0], moments[1:1 + k], moments[1 + k:]))
        value = self.reduction.value_function
        if value is None:
            if arrays:
                raise ValueError(f"checkpoint: arrays {sorted(arrays)} belong to a learned value function, which "
                                 "this run has none of")
            return
        mine = {k.removeprefix("value."): v for k, v in arrays.items() if k.startswith("value.")}
        if not mine:
            raise ValueError("checkpoint: no arrays of the learned value function (value-function) in it")
        value.load_state_arrays(mine)


def _checked_moments(moments: tuple[Any, Any, Any]) -> tuple[int, NDArray[np.float64], NDArray[np.float64]]:
    """(count, mean, sum of squared deviations) checked: a count >= 1 and finite vectors of one length, m2 >= 0."""
    count, mean, m2 = moments
    mean, m2 = np.array(mean, dtype=np.float64), np.array(m2, dtype=np.float64)
    if not (float(count).is_integer() and count >= 1):
        raise ValueError(f"policy-inputs: the input moments' count must be an integer >= 1, got {count!r}")
    if mean.ndim != 1 or m2.shape != mean.shape or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(m2))) \
            or np.any(m2 < 0):
        raise ValueError("policy-inputs: the input moments must be a finite mean and sums of squared deviations "
                         f">= 0 of one length, got shapes {mean.shape} and {m2.shape}")
    return int(count), mean, m2


@dataclass(frozen=True)
class TrainState:
    """Where a run stands after ``iteration`` iterations (completed; the next one to run): everything a resume
    needs — θ, one record per completed iteration, the steps sampled so far, the seed of the per-iteration random
    streams and the step rule's state (JSON values; empty for the stateless rules of :mod:`covariant.updates`)."""

    iteration: int
    theta: NDArray[np.float64]
    history: tuple[dict[str, Any], ...]
    total_steps: int
    stream_seed: int
    step_state: dict[str, Any] = field(default_factory=dict)
    source_arrays: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    """What the source learned (:meth:`SampledSource.state_arrays`: a learned V's weights, the policy's input
    moments), by name."""


@dataclass
class LoopState:
    """What callbacks see after iteration ``iteration``: its record (which they may add to), θ after the step, the
    history so far (this record last), the steps so far, and whether the run ends here — ``last`` (the final
    iteration, or a divergence) or ``stop`` (set by a callback, e.g. once a target return is reached; the
    callbacks after it see it)."""

    iteration: int
    record: dict[str, Any]
    theta: NDArray[np.float64]
    history: list[dict[str, Any]]
    total_steps: int
    stream_seed: int
    last: bool
    stop: bool = False
    source_arrays: Callable[[], dict[str, NDArray[np.float64]]] | None = None

    @property
    def finished(self) -> bool:
        """Whether the run ends after this iteration."""
        return self.last or self.stop

    def train_state(self) -> TrainState:
        """The state to checkpoint."""
        return TrainState(self.iteration + 1, self.theta.copy(), tuple(self.history), self.total_steps,
                          self.stream_seed, source_arrays=self.source_arrays() if self.source_arrays else {})


Callback = Callable[[LoopState], None]
"""Called after each iteration, in order; may add to the record and set ``state.stop``."""


@dataclass(frozen=True)
class RunResult:
    """The final parameters, one record per iteration, and the exact J at the final θ when known."""

    theta: NDArray[np.float64]
    history: tuple[dict[str, Any], ...]
    final_exact_J: float | None = None
    stopped_early: bool = False


def _finite(x: float | None) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def record_of(iteration: int, evidence: Evidence, solved: Any, step: Step, kl: float, surrogate: float,
              total_steps: int) -> dict[str, Any]:
    """The per-iteration record (module docstring for the keys; wall times and extras are added by :func:`run`)."""
    g, stderr, accepted = evidence.gradient, evidence.gradient_stderr, step.accepted
    return {"iteration": iteration, "J": float(evidence.J), "J_stderr": evidence.J_stderr,
            "grad_norm": float(np.linalg.norm(g)),
            "grad_stderr_norm": None if stderr is None else _finite(float(np.linalg.norm(stderr))),
            "natural_sq": _finite(float(g @ solved.x)),
            "step_metric_length": _finite(step.metric_length) if accepted else 0.0,
            "kl": _finite(kl) if accepted else 0.0, "surrogate_improvement": _finite(surrogate) if accepted else 0.0,
            "expected_improvement": float(g @ step.delta), "solver": solved.method,
            "solver_residual": _finite(solved.residual), "solver_iterations": solved.iterations,
            "solver_converged": bool(solved.converged), "solver_damping": float(getattr(solved, "damping", 0.0)),
            "accepted": bool(accepted), "reason": step.reason,
            "backtracks": step.backtracks, "episodes": evidence.n_paths, "steps": evidence.n_steps,
            "total_steps": total_steps, **evidence.figures}


def run(source: Source, policy: Any, theta0: ArrayLike, update: Update, iterations: int, seed: int = 0,
        callbacks: Iterable[Callback] = (), start: TrainState | None = None,
        exact_value: Callable[[NDArray[np.float64]], float | None] | None = None) -> RunResult:
    """Run ``iterations`` iterations of ``update`` on ``source``'s evidence from θ₀ (or from ``start``).

    ``seed`` is the stream seed (ignored when resuming: the checkpoint's is used). ``exact_value(θ)``, when
    given, adds ``exact_J`` (at θ before the step) to each record and gives the result's ``final_exact_J``; it
    returns None where J is undefined. Tracking never stops a run."""
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise ValueError(f"iterations: must be an integer >= 0, got {iterations!r}")
    theta = check_theta(theta0, policy.n_params).copy()
    history: list[dict[str, Any]] = []
    total_steps, first, stream_seed, offset = 0, 0, int(seed), 0.0
    if start is not None:
        theta = check_theta(start.theta, policy.n_params).copy()
        history, total_steps, first, stream_seed = list(start.history), start.total_steps, start.iteration, \
            start.stream_seed
        offset = float(history[-1].get("wall_time_total") or 0.0) if history else 0.0
        if start.source_arrays:
            load = getattr(source, "load_state_arrays", None)
            if load is None:
                raise ValueError("checkpoint: it holds learned arrays (a value function), which this source cannot "
                                 "take")
            load(dict(start.source_arrays))
    callbacks, began, stopped = tuple(callbacks), time.perf_counter(), False
    for k in range(first, int(iterations)):
        started = time.perf_counter()
        exact_J = _finite(exact_value(theta)) if exact_value is not None else None
        try:
            evidence = source.evidence(policy, theta, k)
        except Diverged as exc:
            record: dict[str, Any] = {"iteration": k, "J": None, "accepted": False, "diverged": True,
                                      "reason": str(exc), "total_steps": total_steps}
            evidence = None
        if evidence is not None:
            total_steps += evidence.n_steps + evidence.discarded_steps
            step, solved, kl, surrogate = update(evidence)
            record = record_of(k, evidence, solved, step, kl, surrogate, total_steps)
            if step.accepted:
                delta = step.delta if evidence.coordinates is None else evidence.coordinates.forward(step.delta)
                theta = theta + delta
        if exact_value is not None:
            record["exact_J"] = exact_J
        now = time.perf_counter()
        record.update(wall_time_iteration=now - started, wall_time_total=offset + (now - began))
        history.append(record)
        state = LoopState(k, record, theta, history, total_steps, stream_seed,
                          last=k + 1 == iterations or evidence is None,
                          source_arrays=getattr(source, "state_arrays", None))
        for callback in callbacks:
            callback(state)
        if state.finished:
            stopped = k + 1 < iterations
            break
    final = _finite(exact_value(theta)) if exact_value is not None else None
    return RunResult(theta=theta, history=tuple(history), final_exact_J=final, stopped_early=stopped)
