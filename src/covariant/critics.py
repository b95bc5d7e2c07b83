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
:func:`covariant.exact.compatible_critic_weights`). Both are computed from sums over paths
(:class:`~covariant.batch.PathSums`, or LSTD's matrices), so a sampler's workers can send sums instead of paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from covariant.batch import PathSums, StepBatch
from covariant.objectives import Objective
from covariant.policies.base import Policy, check_theta

__all__ = ["ENAC_START_FEATURES", "CriticFit", "enac_fit", "enac_from_sums", "lstdq_fit", "lstdq_from_terms",
           "lstdq_per_path_fits", "lstdq_terms"]

ENAC_START_FEATURES: tuple[str, ...] = ("constant", "start-state")

_CHUNK_FLOATS = 1 << 24  # per-step feature arrays are built a few paths at a time (128 MB of float64)
_PER_PATH_LIMIT = 1 << 26  # floats of per-path LSTD matrices a worker may send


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


def _lstsq(matrix: NDArray[np.float64], rhs: NDArray[np.float64], project: NDArray[np.float64] | None = None
           ) -> tuple[NDArray[np.float64], int, float]:
    """The minimum-norm least-squares solution c of M c = y (LAPACK gelsd, default cutoff), its numerical rank, and
    the relative residual ‖P(Mc − y)‖ / ‖Py‖ (P = ``project``, or the identity)."""
    solution, _, rank, _ = np.linalg.lstsq(matrix, rhs, rcond=None)
    r, y = matrix @ solution - rhs, rhs
    if project is not None:
        r, y = project @ r, project @ y
    num, den = float(np.linalg.norm(r)), float(np.linalg.norm(y))
    return solution, int(rank), float(num / den) if den > 0 else float(num)


def enac_from_sums(sums: PathSums, objective: Objective, start_features: str = "constant",
                   n_observations: int | None = None) -> CriticFit:
    """eNAC's regression of Σ_t cᵗr_t on [Σ_t cᵗψ_t, c(o_0)] from per-path sums (see :func:`enac_fit`)."""
    if start_features not in ENAC_START_FEATURES:
        raise ValueError(f"start_features: unknown '{start_features}' (choose from {', '.join(ENAC_START_FEATURES)})")
    scores = sums.require("critic_scores", "the episodic critic")
    returns = sums.require("critic_returns", "the episodic critic")
    N, n = scores.shape
    if start_features == "constant":
        critic_columns = np.ones((N, 1))
    else:
        first = sums.require("first_observations", "the start-state critic")
        width = int(first.max()) + 1 if n_observations is None else int(n_observations)
        critic_columns = np.zeros((N, width))
        critic_columns[np.arange(N), first] = 1.0
    design = np.hstack([scores, critic_columns])
    coef, rank, residual = _lstsq(design, returns, project=design.T)
    w = coef[:n]
    return CriticFit(natural=w * objective.natural_scale(), advantage_weights=w, critic=coef[n:],
                     residual=residual, rank=rank, n_rows=N)


def enac_fit(policy: Policy, theta: ArrayLike, batch: StepBatch, objective: Objective,
             start_features: str = "constant") -> CriticFit:
    """Episodic natural actor-critic: regress each path's return on [Σ_t cᵗ ψ_t, c(o_0)] (Peters & Schaal 2008).

    Here c(o_0) is 1 (``start_features="constant"``, the critic is the scalar J) or the indicator of the path's
    first observation (``"start-state"``, the critic is V(o_0)); c is the objective's discount when paths are
    truncated at a horizon, and 1 for the finite and average objectives and for paths ended by the 1 − γ
    termination (which then carries the discount). For the average objective the regression is the finite-horizon
    one over the sampled length T: G_T⁺∇J_T, which tends to the average-reward natural gradient as T grows.

    The minimum-norm least-squares solution is used, so a singular design (a tabular softmax policy's score has
    a constant null direction per observation; fewer paths than parameters) gives the minimum-norm w.
    """
    from covariant.estimators import EstimatorSettings, Reduction, reduce_steps
    reduction = Reduction(objective, EstimatorSettings(baseline="none", metric="algorithm1"), critic="enac",
                          start_features=start_features)
    sums = reduce_steps(policy, check_theta(theta, policy.n_params), batch, reduction)[0]
    return enac_from_sums(sums, objective, start_features, getattr(policy, "n_observations", None))


def _lstdq_width(policy: Policy, objective: Objective) -> int:
    """m, the length of LSTD-Q's feature rows x_t = [φ(o_t), ψ_t(, 1)] (see :func:`lstdq_fit`)."""
    first_value = 1 if objective.differential else 0
    return policy.n_observations - first_value + policy.n_params + first_value  # type: ignore[attr-defined]


def lstdq_per_path_fits(policy: Policy, n_paths: int, objective: Objective) -> bool:
    """Whether per-path LSTD-Q terms (N, m, m) for ``n_paths`` paths stay within the memory limit."""
    m = _lstdq_width(policy, objective)
    return n_paths * m * m <= _PER_PATH_LIMIT


def lstdq_terms(policy: Policy, theta: ArrayLike, batch: StepBatch, objective: Objective, lam: float = 0.0,
                per_path: bool = False) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """LSTD-Q(λ)'s A = Σ z_t (x_t − c x̂_{t+1})ᵀ, b = Σ z_t r_t and the number of transitions used, summed over the
    batch, or (``per_path``) one row per path (see :func:`lstdq_fit` for the features)."""
    theta = check_theta(theta, policy.n_params)
    if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not 0.0 <= lam <= 1.0:
        raise ValueError(f"critic_lambda: must be in [0, 1], got {lam!r}")
    bellman = objective.bellman_factor()
    first_value = 1 if objective.differential else 0  # average reward: V(o = 0) = 0 fixes the gauge
    n, n_value = policy.n_params, policy.n_observations - first_value  # type: ignore[attr-defined]
    extra = first_value  # the average objective's constant column (its coefficient is ρ)
    m = n_value + n + extra
    N, T = batch.rewards.shape
    if per_path and N * m * m > _PER_PATH_LIMIT:
        raise ValueError(f"gather: per-path LSTD-Q matrices for {N} paths would need {N * m * m * 8 / 1e9:.1f} GB; "
                         "gather paths for 'nac'")
    A, b = np.zeros((N, m, m) if per_path else (m, m)), np.zeros((N, m) if per_path else m)
    rows_used = np.zeros(N, dtype=np.int64)
    chunk = max(1, _CHUNK_FLOATS // max(1, T * m))
    steps = np.arange(T)[None, :]
    for start in range(0, N, chunk):
        rows = slice(start, start + chunk)
        obs, actions, rewards = batch.observations[rows], batch.actions[rows], batch.rewards[rows]
        lengths, terminated = batch.lengths[rows], batch.terminated[rows]
        valid = steps < lengths[:, None]
        value_part = np.zeros((obs.shape[0], T, n_value))
        idx_paths, idx_steps = np.nonzero(valid & (obs >= first_value))
        value_part[idx_paths, idx_steps, obs[idx_paths, idx_steps] - first_value] = 1.0
        x = np.concatenate([value_part, policy.score(theta, obs, actions) * valid[..., None]]
                           + ([valid[..., None].astype(np.float64)] if extra else []), axis=2)
        successor = np.zeros_like(x)
        successor[:, :-1, :n_value] = value_part[:, 1:]
        used = (steps < (lengths[:, None] - 1)) | ((steps == lengths[:, None] - 1) & terminated[:, None])
        # the trace z_t = Σ_{k ≤ t} (cλ)^{t − k} x_k along the steps (a first-order IIR filter)
        z = x if bellman * lam == 0.0 else scipy.signal.lfilter([1.0], [1.0, -bellman * lam], x, axis=1)
        diff = (x - bellman * successor) * used[..., None]
        if per_path:
            A[rows] = np.einsum("itm,itk->imk", z * used[..., None], diff)
            b[rows] = np.einsum("itm,it->im", z * used[..., None], rewards)
        else:
            A += z[used].T @ diff[used]
            b += z[used].T @ rewards[used]
        rows_used[rows] = used.sum(axis=1)
    return A, b, (rows_used if per_path else np.array([rows_used.sum()]))


def lstdq_from_terms(A: NDArray[np.float64], b: NDArray[np.float64], n_rows: int, n_params: int,
                     objective: Objective) -> CriticFit:
    """The LSTD-Q(λ) solution of A c = b (minimum-norm least squares) as a compatible critic."""
    if n_rows == 0:
        raise ValueError("batch: no transition with a sampled successor (paths of length 1); LSTD-Q needs some")
    extra = 1 if objective.differential else 0
    n_value = A.shape[0] - n_params - extra
    coef, rank, residual = _lstsq(A, b)
    w = coef[n_value:n_value + n_params]
    critic = np.concatenate([coef[:n_value], coef[n_value + n_params:]])
    return CriticFit(natural=w * objective.natural_scale(), advantage_weights=w, critic=critic,
                     residual=residual, rank=rank, n_rows=int(n_rows))


def lstdq_fit(policy: Policy, theta: ArrayLike, batch: StepBatch, objective: Objective, lam: float = 0.0) -> CriticFit:
    """Step-based natural actor-critic: LSTD-Q(λ) with compatible features (Peters, Vijayakumar & Schaal 2005).

    With x_t = [φ(o_t), ψ(o_t, a_t)] (plus a constant 1 for the average objective, whose coefficient is the
    average reward ρ) and x̂_{t+1} = [φ(o_{t+1}), 0], the fit solves Σ z_t (x_t − c x̂_{t+1})ᵀ θ = Σ z_t r_t with
    the trace z_t = Σ_{k≤t} (cλ)^{t−k} x_k (Boyan 2002), where c is γ for the discounted objective truncated at a
    horizon and 1 for the average objective and for paths ended by the 1 − γ termination. A transition whose
    successor was not sampled (the last step of a path cut by the horizon) is left out; a path's last step under
    the termination has successor value 0. For the average objective φ drops observation 0 (V(o_0) = 0 fixes the
    additive gauge of differential values). The finite-horizon objective is refused: its values depend on the time
    step, which φ(o) cannot represent — use :func:`enac_fit`.
    """
    A, b, rows = lstdq_terms(policy, theta, batch, objective, lam)
    return lstdq_from_terms(A, b, int(rows[0]), policy.n_params, objective)
