"""Compatible actor-critic estimates of the natural gradient (paper §5; Kakade 2002; Peters & Schaal 2008).

§5 of the paper: the weights w of a linear advantage approximator f_w(o, a) = wᵀψ(o, a) with the *compatible*
features ψ = ∇θ log π(a|o), fitted by least squares under the state-action distribution, satisfy Gw = ∇J —
the best policy improvement direction an actor-critic can take is the natural gradient. Two sampled ways to fit w:

* :func:`enac_fit` — episodic natural actor-critic (Peters & Schaal 2008, "Natural Actor-Critic", §3.3). Summing
  the Bellman identity A(s_t, a_t) = r_t + γV(s_{t+1}) − V(s_t) along a path telescopes to
  Σ_t γᵗ r_t = (Σ_t γᵗ ψ_t)ᵀ w + V(s_0) + noise, so one regression of path returns on [Σ_t γᵗ ψ_t, 1] (or on
  the start observation's indicator in place of 1) gives w. Its normal matrix is Algorithm 1's metric, so for
  the finite horizon the population solution is exactly G_T⁺∇J_T, for any model and policy class.
* :func:`lstdq_fit` — step-based natural actor-critic (Peters, Vijayakumar & Schaal 2005): LSTD-Q(λ) (Boyan 2002)
  over the features [φ(o), ψ(o, a)] with φ the observation indicator, and [φ(o'), 0] for the successor (the
  advantage part has mean zero under π, so V(s') needs no ψ). Consistent whenever the critic can represent
  Q = V + A, as it can for a tabular softmax policy on an MDP.

Both return the estimate of the natural gradient *in the convention of* :mod:`covariant.exact`: w itself for
the finite-horizon and average objectives, w / (1 − γ) for the discounted one (J_γ is a sum of γᵗ-discounted
rewards while Theorem 2's metric averages over the normalised d_γ; see
:func:`covariant.exact.compatible_critic_weights`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from covariant.estimators import TERMINATIONS
from covariant.objectives import Objective
from covariant.paths import PathBatch
from covariant.policies.base import Policy, check_theta

__all__ = ["ENAC_START_FEATURES", "CriticFit", "PathStatistics", "enac_fit", "enac_from_statistics", "lstdq_fit",
           "path_statistics"]

ENAC_START_FEATURES: tuple[str, ...] = ("constant", "start-state")

_CHUNK_FLOATS = 1 << 24  # per-step feature arrays are built a few paths at a time (128 MB of float64)


@dataclass(frozen=True)
class CriticFit:
    """A compatible critic fitted to one batch of paths.

    Attributes:
        natural: the natural-gradient estimate (w, or w / (1 − γ) for the discounted objective).
        advantage_weights: w, with ψ(o, a)ᵀw the fitted advantage.
        critic: the other coefficients — the baseline J (``constant``) or start-observation values (eNAC); the
            observation values V(o) (LSTD-Q; for the average objective V(o_0) = 0 fixes the gauge and the last
            entry is the average reward ρ).
        residual: ‖Mᵀ(Mc − y)‖ / ‖Mᵀy‖ for eNAC's design M, ‖Ac − b‖ / ‖b‖ for LSTD-Q: how exactly the
            linear system was solved (the minimum-norm least-squares solution is used either way).
        rank: the numerical rank of the system.
        n_rows: paths (eNAC) or transitions (LSTD-Q) used.
    """

    natural: NDArray[np.float64]
    advantage_weights: NDArray[np.float64]
    critic: NDArray[np.float64]
    residual: float
    rank: int
    n_rows: int


def _natural_scale(objective: Objective) -> float:
    """1 / (1 − γ) for the discounted objective, 1 otherwise (see the module docstring)."""
    if objective.kind == "discounted":
        return 1.0 / (1.0 - float(objective.discount))  # type: ignore[arg-type]
    return 1.0


def _lstsq(matrix: NDArray[np.float64], rhs: NDArray[np.float64]) -> tuple[NDArray[np.float64], int]:
    """Minimum-norm least-squares solution and numerical rank (LAPACK gelsd, default cutoff)."""
    solution, _, rank, _ = np.linalg.lstsq(matrix, rhs, rcond=None)
    return solution, int(rank)


def _relative(num: float, den: float) -> float:
    return float(num / den) if den > 0 else float(num)


def _check_termination(objective: Objective, termination: str) -> bool:
    """Whether paths end by the 1 − γ termination of §4.2 (only meaningful for the discounted objective)."""
    if termination not in TERMINATIONS:
        raise ValueError(f"termination: unknown '{termination}' (choose from {', '.join(TERMINATIONS)})")
    return objective.kind == "discounted" and termination == "geometric"


@dataclass(frozen=True)
class PathStatistics:
    """Per-path sufficient statistics of a batch for the episodic regression: what a Ray worker sends back in
    place of its paths (:meth:`covariant.samplers.distributed.RaySampler.sample_statistics`).

    Attributes:
        score_sums: (N, n) Σ_t cᵗ ∇θ log π(a_t|o_t) per path.
        returns: (N,) Σ_t cᵗ r_t per path (summed left to right, so a path's value does not depend on which other
            paths share its batch).
        first_observations: (N,) o_0 of each path.
        lengths, terminated: as in :class:`~covariant.paths.PathBatch`.
        discount: c, or None for 1.
    """

    score_sums: NDArray[np.float64]
    returns: NDArray[np.float64]
    first_observations: NDArray[np.int64]
    lengths: NDArray[np.int64]
    terminated: NDArray[np.bool_]
    discount: float | None

    @property
    def n_paths(self) -> int:
        """N."""
        return int(self.returns.shape[0])

    @property
    def n_steps(self) -> int:
        """Σ_i lengths[i]."""
        return int(self.lengths.sum())

    @staticmethod
    def concatenate(parts: list[PathStatistics]) -> PathStatistics:
        """The statistics of consecutive ranges of one batch, as one (rows in order)."""
        if not parts:
            raise ValueError("parts: need at least one range")
        return PathStatistics(score_sums=np.concatenate([p.score_sums for p in parts]),
                              returns=np.concatenate([p.returns for p in parts]),
                              first_observations=np.concatenate([p.first_observations for p in parts]),
                              lengths=np.concatenate([p.lengths for p in parts]),
                              terminated=np.concatenate([p.terminated for p in parts]), discount=parts[0].discount)


def path_statistics(policy: Policy, theta: ArrayLike, batch: PathBatch, discount: float | None) -> PathStatistics:
    """Σ_t cᵗ ψ_t and Σ_t cᵗ r_t for each path of ``batch`` (c = ``discount``, or 1 when None)."""
    theta = check_theta(theta, policy.n_params)
    weights = batch.step_discounts(discount)
    return PathStatistics(score_sums=policy.path_score_sums(theta, batch.observations, batch.actions, weights),
                          returns=np.cumsum(batch.rewards * weights, axis=1)[:, -1],
                          first_observations=batch.observations[:, 0].astype(np.int64),
                          lengths=batch.lengths.astype(np.int64), terminated=batch.terminated.astype(bool),
                          discount=discount)


def enac_discount(objective: Objective, termination: str = "horizon") -> float | None:
    """The c of eNAC's sums: γ for the discounted objective truncated at a horizon, None (1) otherwise."""
    geometric = _check_termination(objective, termination)
    return objective.discount if (objective.kind == "discounted" and not geometric) else None


def enac_from_statistics(stats: PathStatistics, n_observations: int, objective: Objective,
                         start_features: str = "constant") -> CriticFit:
    """eNAC's regression (see :func:`enac_fit`) from per-path statistics alone."""
    if start_features not in ENAC_START_FEATURES:
        raise ValueError(f"start_features: unknown '{start_features}' (choose from "
                         f"{', '.join(ENAC_START_FEATURES)})")
    N, n = stats.score_sums.shape
    if start_features == "constant":
        critic_columns = np.ones((N, 1))
    else:
        critic_columns = np.zeros((N, n_observations))
        critic_columns[np.arange(N), stats.first_observations] = 1.0
    design = np.hstack([stats.score_sums, critic_columns])
    coef, rank = _lstsq(design, stats.returns)
    residual = _relative(float(np.linalg.norm(design.T @ (design @ coef - stats.returns))),
                         float(np.linalg.norm(design.T @ stats.returns)))
    w = coef[:n]
    return CriticFit(natural=w * _natural_scale(objective), advantage_weights=w, critic=coef[n:],
                     residual=residual, rank=rank, n_rows=N)


def enac_fit(policy: Policy, theta: ArrayLike, batch: PathBatch, objective: Objective,
             termination: str = "horizon", start_features: str = "constant") -> CriticFit:
    """Episodic natural actor-critic: regress each path's return on [Σ_t γᵗ ψ_t, c(o_0)] (Peters & Schaal 2008).

    Here c(o_0) is 1 (``start_features="constant"``, the critic is the scalar J) or the indicator of the path's
    first observation (``"start-state"``, the critic is V(o_0)). γ is the objective's discount when paths are
    truncated at a horizon, and 1 for the finite and average objectives and for paths ended by the 1 − γ
    termination (which then carries the discount). For the average objective the regression is the finite-horizon
    one over the sampled length T: G_T⁺∇J_T, which tends to the average-reward natural gradient as T grows.

    The minimum-norm least-squares solution is used, so a singular design (a tabular softmax policy's score has
    a constant null direction per observation; fewer paths than parameters) gives the minimum-norm w.
    """
    stats = path_statistics(policy, theta, batch, enac_discount(objective, termination))
    return enac_from_statistics(stats, policy.n_observations, objective, start_features)


def _trace(features: NDArray[np.float64], decay: float) -> NDArray[np.float64]:
    """z_t = Σ_{k ≤ t} decay^{t − k} x_k along axis 1 of an (N, T, m) array (a first-order IIR filter)."""
    if decay == 0.0:
        return features
    return scipy.signal.lfilter([1.0], [1.0, -decay], features, axis=1)


def lstdq_fit(policy: Policy, theta: ArrayLike, batch: PathBatch, objective: Objective, lam: float = 0.0,
              termination: str = "horizon") -> CriticFit:
    """Step-based natural actor-critic: LSTD-Q(λ) with compatible features (Peters, Vijayakumar & Schaal 2005).

    With x_t = [φ(o_t), ψ(o_t, a_t)] (plus a constant 1 for the average objective, whose coefficient is the
    average reward ρ) and x̂_{t+1} = [φ(o_{t+1}), 0], the fit solves Σ z_t (x_t − c x̂_{t+1})ᵀ θ = Σ z_t r_t with
    the trace z_t = Σ_{k≤t} (cλ)^{t−k} x_k (Boyan 2002), where c is γ for the discounted objective truncated at a
    horizon and 1 for the average objective and for paths ended by the 1 − γ termination. A transition whose
    successor was not sampled (the last step of a path cut by the horizon) is left out; a path's last step under
    the termination has successor value 0. For the average objective φ drops observation 0 (V(o_0) = 0 fixes the
    additive gauge of differential values).

    The finite-horizon objective is refused: its values depend on the time step, which φ(o) cannot represent —
    use :func:`enac_fit`.
    """
    theta = check_theta(theta, policy.n_params)
    if objective.kind == "finite":
        raise ValueError("method: the step-based critic (nac) needs a stationary value function; the finite-horizon "
                         "objective has time-dependent values — use 'enac'")
    if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not 0.0 <= lam <= 1.0:
        raise ValueError(f"critic_lambda: must be in [0, 1], got {lam!r}")
    geometric = _check_termination(objective, termination)
    average = objective.kind == "average"
    bellman = 1.0 if (average or geometric) else float(objective.discount)  # type: ignore[arg-type]
    n_obs, n = policy.n_observations, policy.n_params
    first_value = 1 if average else 0  # average: drop φ(o = 0)
    n_value = n_obs - first_value
    m = n_value + n + (1 if average else 0)
    T = batch.horizon
    A = np.zeros((m, m))
    b = np.zeros(m)
    n_rows = 0
    chunk = max(1, _CHUNK_FLOATS // max(1, T * m))
    steps = np.arange(T)[None, :]
    for start in range(0, batch.n_paths, chunk):
        rows = slice(start, start + chunk)
        obs, actions, rewards = batch.observations[rows], batch.actions[rows], batch.rewards[rows]
        lengths, terminated = batch.lengths[rows], batch.terminated[rows]
        k = obs.shape[0]
        valid = steps < lengths[:, None]
        value_part = np.zeros((k, T, n_value))
        idx_paths, idx_steps = np.nonzero(valid & (obs >= first_value))
        value_part[idx_paths, idx_steps, obs[idx_paths, idx_steps] - first_value] = 1.0
        x = np.concatenate([value_part, policy.score(theta, obs, actions) * valid[..., None]]
                           + ([valid[..., None].astype(np.float64)] if average else []), axis=2)
        successor = np.zeros_like(x)
        successor[:, :-1, :n_value] = value_part[:, 1:]
        has_successor = steps < (lengths[:, None] - 1)
        used = has_successor | ((steps == lengths[:, None] - 1) & terminated[:, None])
        z = _trace(x, bellman * lam)
        diff = (x - bellman * successor)[used]
        z_used = z[used]
        A += z_used.T @ diff
        b += z_used.T @ rewards[used]
        n_rows += int(used.sum())
    if n_rows == 0:
        raise ValueError("batch: no transition with a sampled successor (paths of length 1); LSTD-Q needs some")
    coef, rank = _lstsq(A, b)
    residual = _relative(float(np.linalg.norm(A @ coef - b)), float(np.linalg.norm(b)))
    w = coef[n_value:n_value + n]
    critic = np.concatenate([coef[:n_value], coef[n_value + n:]])
    return CriticFit(natural=w * _natural_scale(objective), advantage_weights=w, critic=critic,
                     residual=residual, rank=rank, n_rows=n_rows)
