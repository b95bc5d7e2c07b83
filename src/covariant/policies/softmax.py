"""Softmax (Boltzmann) policies: tabular with a scale λ (paper §2.2) and linear in features φ(o, a)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import BlockDiagonalMetric, DenseMetric
from covariant.policies.base import (
    FeaturePolicyBase,
    PolicyBase,
    check_indices,
    check_obs_actions,
    check_path_weights,
    check_theta,
    sample_from_probs,
)

MAX_SCALE = 1e150
"""The largest |λ|: the metric carries λ², which must stay a float64."""

__all__ = ["LinearSoftmaxPolicy", "TabularSoftmaxPolicy", "softmax_fisher_blocks"]


def softmax_fisher_blocks(probs: NDArray[np.float64]) -> NDArray[np.float64]:
    """diag(π(·|o)) − π(·|o)π(·|o)ᵀ for each row o of ``probs``: the Fisher matrix of a categorical distribution in its
    logits, shape (Ω, A, A). The diagonal π_a(1 − π_a) is formed as π_a Σ_{b≠a} π_b, with the sum for each row's most
    likely action taken over the other entries directly, so every entry keeps full relative accuracy even for a nearly
    deterministic policy (where 1 − π_a would cancel catastrophically)."""
    rows, top = np.arange(probs.shape[0]), probs.argmax(axis=1)
    others = _sum_last(probs)[:, None] - probs
    without_top = probs.copy()
    without_top[rows, top] = 0.0
    others[rows, top] = _sum_last(without_top)
    blocks = -probs[:, :, None] * probs[:, None, :]
    diag = np.arange(probs.shape[1])
    blocks[:, diag, diag] = probs * others
    return blocks


def _sum_last(values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Σ over the last axis. Under 8 terms numpy's sum adds them left to right, so a column-by-column sum is the same
    bits without numpy's slow reductions over a short last axis (a pass per row)."""
    A = values.shape[-1]
    if not 0 < A < 8:
        return values.sum(axis=-1)
    total = values[..., 0].copy()
    for a in range(1, A):
        total += values[..., a]
    return total


def _log_softmax(logits: NDArray[np.float64]) -> NDArray[np.float64]:
    """log π over the last axis by log-sum-exp (finite for any finite logits); the max taken column by column (the
    same values as ``max(axis=-1)``, without a short-axis reduction)."""
    if logits.ndim == 0 or logits.shape[-1] == 0:
        shifted = logits - logits.max(axis=-1, keepdims=True)
        return shifted - np.log(np.exp(shifted).sum(axis=-1, keepdims=True))
    top = logits[..., 0].copy()
    for a in range(1, logits.shape[-1]):
        np.maximum(top, logits[..., a], out=top)
    shifted = logits - top[..., None]
    return shifted - np.log(_sum_last(np.exp(shifted)))[..., None]


def _check_obs_weights(weights: ArrayLike, n_observations: int) -> NDArray[np.float64]:
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (n_observations,):
        raise ValueError(f"obs_weights: expected shape ({n_observations},), got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("obs_weights: must be finite and non-negative")
    return w


def _check_action_weights(weights: ArrayLike, shape: tuple[int, int]) -> NDArray[np.float64]:
    W = np.asarray(weights, dtype=np.float64)
    if W.shape != shape:
        raise ValueError(f"weights: expected shape {shape}, got {W.shape}")
    return W


class _SoftmaxPolicyBase(PolicyBase):
    """Shared machinery of softmax policies over finite observations: log-sum-exp normalisation, a one-entry cache of
    π(·|·; θ), and the per-observation parts of the protocol read off the table. The cache holds the read-only
    probabilities of the most recent θ, since exact analysis and the estimators ask for π several times at the same θ
    (gradient, metric, value, KL)."""

    exact_path_sums: bool = True  # table lookups, and sums by bincount (in step order per path)
    _cache_key: bytes | None = None
    _cache_log_probs: NDArray[np.float64] | None = None
    _cache_probs: NDArray[np.float64] | None = None
    _dims: tuple[int, int, int]  # (Ω, A, n_params)
    logits: Callable[[ArrayLike], NDArray[np.float64]]  # the (Ω, A) logits at θ
    observation_metric: Callable[[ArrayLike, ArrayLike], BlockDiagonalMetric | DenseMetric]

    @property
    def n_params(self) -> int:
        return self._dims[2]

    @property
    def n_observations(self) -> int:
        return self._dims[0]

    @property
    def n_actions(self) -> int:
        return self._dims[1]

    def _log_and_probs(self, theta: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        checked = isinstance(theta, np.ndarray) and theta.dtype == np.float64 and theta.shape == (self.n_params,)
        key = theta.tobytes() if checked else None
        if key is None or key != self._cache_key:  # the bytes of a θ already checked need no re-check
            theta = check_theta(theta, self.n_params)
            key = theta.tobytes() if key is None else key
        if key != self._cache_key or self._cache_probs is None or self._cache_log_probs is None:
            log_p = _log_softmax(self.logits(theta))
            probs = np.exp(log_p)
            log_p.setflags(write=False)
            probs.setflags(write=False)
            self._cache_key, self._cache_log_probs, self._cache_probs = key, log_p, probs
        return self._cache_log_probs, self._cache_probs

    def log_probs(self, theta: ArrayLike) -> NDArray[np.float64]:
        """log π(a|o; θ), shape (Ω, A), by log-sum-exp (finite for any finite θ)."""
        return self._log_and_probs(theta)[0]

    def probs(self, theta: ArrayLike) -> NDArray[np.float64]:
        """π(a|o; θ), shape (Ω, A); read-only."""
        return self._log_and_probs(theta)[1]

    def _check_obs(self, obs: int) -> int:
        if isinstance(obs, bool) or not 0 <= int(obs) < self.n_observations or int(obs) != obs:
            raise ValueError(f"obs: expected an integer in [0, {self.n_observations}), got {obs}")
        return int(obs)

    def _obs_index(self, obs: ArrayLike) -> NDArray[np.int64]:
        return check_indices(obs, self.n_observations, "obs")

    def actions_from_uniforms(self, theta: ArrayLike, obs: ArrayLike, uniforms: ArrayLike) -> NDArray[np.int64]:
        """Inverse-CDF draws from π(·|o), one uniform per observation (shape obs.shape + (1,))."""
        o = self._obs_index(obs)
        return sample_from_probs(self.probs(theta)[o], np.asarray(uniforms, dtype=np.float64)[..., 0])

    def mode(self, theta: ArrayLike, obs: ArrayLike) -> NDArray[np.int64]:
        return self.log_probs(theta)[self._obs_index(obs)].argmax(axis=-1).astype(np.int64)

    def log_prob(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        o, a = check_obs_actions(obs, actions, self.n_observations, self.n_actions)
        return self.log_probs(theta)[o, a]

    def kl_table(self, theta: ArrayLike, theta_new: ArrayLike) -> NDArray[np.float64]:
        """KL(π_θ(·|o) ‖ π_θ'(·|o)) for every observation, shape (Ω,)."""
        logp, p = self._log_and_probs(theta)
        logq = self.log_probs(theta_new)
        return np.maximum(np.where(p > 0, p * (logp - logq), 0.0).sum(axis=1), 0.0)

    def kl(self, theta: ArrayLike, theta_new: ArrayLike, obs: ArrayLike) -> NDArray[np.float64]:
        return self.kl_table(theta, theta_new)[self._obs_index(obs)]

    def fisher_metric(self, theta: ArrayLike, obs: ArrayLike, weights: ArrayLike):  # type: ignore[override]
        """Σ_i w_i F(o_i) = Σ_o v(o) F(o) with v the weighted visit counts."""
        o = self._obs_index(obs).reshape(-1)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != o.shape:
            raise ValueError(f"weights: expected {o.size} weights like the observations, got shape {w.shape}")
        return self.observation_metric(theta, np.bincount(o, weights=w, minlength=self.n_observations))

    def fisher_rows(self, theta: ArrayLike, obs: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        """Per-path weighted visit counts (N, Ω): F(o) depends on θ alone, so these are the whole statistic."""
        o = self._obs_index(obs)
        w = check_path_weights(o.shape, weights)
        N, n_obs = o.shape[0], self.n_observations
        rows = np.broadcast_to(np.arange(N)[:, None], o.shape)
        return np.bincount((rows * n_obs + o).ravel(), weights=w.ravel(), minlength=N * n_obs).reshape(N, n_obs)

    def fisher_from_rows(self, theta: ArrayLike, total: ArrayLike):  # type: ignore[override]
        return self.observation_metric(theta, total)


class TabularSoftmaxPolicy(_SoftmaxPolicyBase):
    """π(a|o) = exp(λ θ[o·A + a]) / Σ_b exp(λ θ[o·A + b]) (paper §2.2, DESIGN.md indexing). The score is
    ∇θ log π(a|o) = λ (e_{o,a} − π(·|o)) on the block of observation o and zero elsewhere, so every metric
    Σ_o w(o) F(o) is block-diagonal with blocks λ² w(o) (diag π(·|o) − π(·|o)π(·|o)ᵀ)."""

    def __init__(self, n_observations: int, n_actions: int, scale: float = 1.0) -> None:
        for name, value in (("n_observations", n_observations), ("n_actions", n_actions)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")
        if isinstance(scale, bool) or not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale != 0):
            raise ValueError(f"scale: must be finite and non-zero, got {scale!r}")
        if abs(scale) > MAX_SCALE:
            raise ValueError(f"scale: |λ| must be <= {MAX_SCALE:g} (λ² scales the metric), got {scale!r}")
        self._n_obs, self._n_actions, self._scale = int(n_observations), int(n_actions), float(scale)
        self._dims = (self._n_obs, self._n_actions, self._n_obs * self._n_actions)

    @property
    def scale(self) -> float:
        """The scale λ of the logits (fixed at construction)."""
        return self._scale

    def logits(self, theta: ArrayLike) -> NDArray[np.float64]:
        """λ θ reshaped to (Ω, A)."""
        return self.scale * check_theta(theta, self.n_params).reshape(self._n_obs, self._n_actions)

    def theta_from_logits(self, logits: ArrayLike) -> NDArray[np.float64]:
        """The θ whose logits are ``logits`` (Ω, A): θ = logits / λ, flattened."""
        logits = np.asarray(logits, dtype=np.float64)
        if logits.shape != (self._n_obs, self._n_actions):
            raise ValueError(f"logits: expected shape ({self._n_obs}, {self._n_actions}), got {logits.shape}")
        return (logits / self.scale).reshape(-1)

    def score(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        obs, actions = check_obs_actions(obs, actions, self._n_obs, self._n_actions)
        out = np.zeros(obs.shape + (self._n_obs, self._n_actions))
        flat = out.reshape(-1, self._n_obs, self._n_actions)
        o, a, rows = obs.reshape(-1), actions.reshape(-1), np.arange(obs.size)
        flat[rows, o, :] = -self.probs(theta)[o]
        flat[rows, o, a] += 1.0
        return self.scale * out.reshape(obs.shape + (self.n_params,))

    def weighted_score_sum(self, theta: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        W = _check_action_weights(weights, (self._n_obs, self._n_actions))
        return (self.scale * (W - self.probs(theta) * W.sum(axis=1, keepdims=True))).reshape(-1)

    def path_score_sums(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike,
                        weights: ArrayLike) -> NDArray[np.float64]:
        """Σ_t w_{i,t} λ (e_{o_t, a_t} − π(·|o_t)) per path, by scatter-adds: O(N·T + N·Ω·A), no (N, T, n)."""
        obs, actions = check_obs_actions(obs, actions, self._n_obs, self._n_actions)
        w = check_path_weights(obs.shape, weights)
        N, n_obs, n_act = obs.shape[0], self._n_obs, self._n_actions
        rows = np.broadcast_to(np.arange(N)[:, None], obs.shape)
        chosen = np.bincount((rows * self.n_params + obs * n_act + actions).ravel(), weights=w.ravel(),
                             minlength=N * self.n_params).reshape(N, n_obs, n_act)
        visits = np.bincount((rows * n_obs + obs).ravel(), weights=w.ravel(), minlength=N * n_obs).reshape(N, n_obs)
        return (self._scale * (chosen - visits[:, :, None] * self.probs(theta)[None])).reshape(N, -1)

    def fisher(self, theta: ArrayLike, obs: int) -> NDArray[np.float64]:
        """F(o) at one observation, dense."""
        w = np.zeros(self._n_obs)
        w[self._check_obs(obs)] = 1.0
        return self.observation_metric(theta, w).to_dense()

    def observation_metric(self, theta: ArrayLike, obs_weights: ArrayLike) -> BlockDiagonalMetric:
        w = _check_obs_weights(obs_weights, self._n_obs)
        return BlockDiagonalMetric((self.scale ** 2) * w[:, None, None] * softmax_fisher_blocks(self.probs(theta)))

    def __repr__(self) -> str:
        return f"TabularSoftmaxPolicy(observations={self._n_obs}, actions={self._n_actions}, scale={self.scale:g})"


class LinearSoftmaxPolicy(_SoftmaxPolicyBase):
    """π(a|o) ∝ exp(φ(o, a)ᵀ θ) over given features ``features[o, a, :]`` (shape (Ω, A, n)). The score is
    φ(o, a) − Σ_b π(b|o) φ(o, b), and F(o) = Σ_a π(a|o) (φ(o,a) − φ̄(o))(φ(o,a) − φ̄(o))ᵀ."""

    def __init__(self, features: ArrayLike) -> None:
        phi = np.array(features, dtype=np.float64)
        if phi.ndim != 3 or 0 in phi.shape:
            raise ValueError(f"features: expected a non-empty array of shape (Ω, A, n), got {phi.shape}")
        if not np.all(np.isfinite(phi)):
            raise ValueError("features: contain non-finite values")
        phi.setflags(write=False)
        self.features = phi
        self._dims = (int(phi.shape[0]), int(phi.shape[1]), int(phi.shape[2]))

    def logits(self, theta: ArrayLike) -> NDArray[np.float64]:
        """φ(o, a)ᵀθ, shape (Ω, A)."""
        return self.features @ check_theta(theta, self.n_params)

    def _centred_features(self, theta: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        pi = self.probs(theta)
        return pi, self.features - np.einsum("oa,oan->on", pi, self.features)[:, None, :]

    def score(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        obs, actions = check_obs_actions(obs, actions, self.n_observations, self.n_actions)
        return self._centred_features(theta)[1][obs, actions]

    def weighted_score_sum(self, theta: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        W = _check_action_weights(weights, (self.n_observations, self.n_actions))
        return np.einsum("oa,oan->n", W, self._centred_features(theta)[1])

    def fisher(self, theta: ArrayLike, obs: int) -> NDArray[np.float64]:
        """F(o) at one observation."""
        o = self._check_obs(obs)
        pi, centred = self._centred_features(theta)
        return (centred[o] * pi[o][:, None]).T @ centred[o]

    def observation_metric(self, theta: ArrayLike, obs_weights: ArrayLike) -> DenseMetric:
        w = _check_obs_weights(obs_weights, self.n_observations)
        pi, centred = self._centred_features(theta)
        weighted = (w[:, None] * pi)[:, :, None] * centred
        return DenseMetric(weighted.reshape(-1, self.n_params).T @ centred.reshape(-1, self.n_params))

    def __repr__(self) -> str:
        return (f"LinearSoftmaxPolicy(observations={self.n_observations}, actions={self.n_actions}, "
                f"params={self.n_params})")


class LinearSoftmaxFeaturePolicy(FeaturePolicyBase):
    """π(a|x) = exp(λ w_aᵀφ) / Σ_b exp(λ w_bᵀφ) over feature rows φ(x) (k,), with θ = vec(W), W (A, k) row by row.
    Score: λ (e_a − π(·|x)) ⊗ φ(x). Fisher: F(x) = λ² (diag π − ππᵀ) ⊗ φφᵀ (paper §2.2's softmax Fisher with state
    features; Sutton et al. 1999's compatible form). At θ = 0 the policy is uniform."""

    discrete = True  # actions are integers

    def __init__(self, n_features: int, n_actions: int, scale: float = 1.0) -> None:
        for name, value, least in (("n_features", n_features, 1), ("n_actions", n_actions, 2)):
            if isinstance(value, bool) or int(value) != value or value < least:
                raise ValueError(f"{name}: must be an integer >= {least}, got {value!r}")
        if isinstance(scale, bool) or not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale != 0):
            raise ValueError(f"scale: must be finite and non-zero, got {scale!r}")
        if abs(scale) > MAX_SCALE:
            raise ValueError(f"scale: |λ| must be <= {MAX_SCALE:g} (λ² scales the metric), got {scale!r}")
        self._k, self.n_actions, self.scale = int(n_features), int(n_actions), float(scale)

    @property
    def n_params(self) -> int:
        return self.n_actions * self._k

    def _actions(self, u: ArrayLike, shape: tuple[int, ...]) -> NDArray[np.int64]:
        a = np.asarray(u)
        if a.shape != shape:
            raise ValueError(f"actions: expected shape {shape}, got {a.shape}")
        return check_indices(a, self.n_actions, "actions")

    _rows_cache: tuple[NDArray[np.float64], bytes, NDArray[np.float64]] | None = None

    def log_probs(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """log π(·|x) for every action, shape (…, A), by log-sum-exp. For feature rows that cannot change — a
        read-only array owning its data, as :class:`~covariant.samplers.cartpole.CartPoleSampler` returns — the
        result of the last θ is kept (read-only): the estimate and the step check ask for it at the same θ."""
        W = check_theta(theta, self.n_params).reshape(self.n_actions, self._k)
        phi = self._features(x)
        frozen = phi.base is None and not phi.flags.writeable
        cache = self._rows_cache
        if frozen and cache is not None and cache[0] is phi and cache[1] == W.tobytes():
            return cache[2]
        out = _log_softmax(self.scale * (phi @ W.T))
        if frozen:
            out.setflags(write=False)
            self._rows_cache = (phi, W.tobytes(), out)
        return out

    def __getstate__(self) -> dict[str, object]:
        return {k: v for k, v in self.__dict__.items() if k != "_rows_cache"}  # the cache does not travel

    def probs(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """π(·|x), shape (…, A)."""
        return np.exp(self.log_probs(theta, x))

    def log_prob(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        lp = self.log_probs(theta, x)
        return np.take_along_axis(lp, self._actions(u, lp.shape[:-1])[..., None], axis=-1)[..., 0]

    def _centred(self, theta: ArrayLike, phi: NDArray[np.float64], u: ArrayLike) -> NDArray[np.float64]:
        """e_a − π(·|x), shape (…, A)."""
        pi = self.probs(theta, phi)
        a = self._actions(u, pi.shape[:-1])
        out = -pi
        np.put_along_axis(out, a[..., None], np.take_along_axis(out, a[..., None], axis=-1) + 1.0, axis=-1)
        return out

    def score(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        phi = self._features(x)
        c = self._centred(theta, phi, u)
        return self.scale * (c[..., :, None] * phi[..., None, :]).reshape(phi.shape[:-1] + (self.n_params,))

    def path_score_sums(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        phi = self._features(x)
        w = check_path_weights(phi.shape, weights)
        c = self._centred(theta, phi, u) * w[..., None]
        return self.scale * np.einsum("ita,itl->ial", c, phi).reshape(phi.shape[0], -1)

    def fisher_metric(self, theta: ArrayLike, x: ArrayLike, weights: ArrayLike) -> DenseMetric:
        """Σ_i w_i λ² (diag π_i − π_iπ_iᵀ) ⊗ φ_iφ_iᵀ: block (a, b) is λ² Φᵀ diag(w F_i[a, b]) Φ."""
        phi, w = self._weighted_rows(x, weights)
        keep = w > 0
        phi, w = phi[keep], w[keep]
        F = softmax_fisher_blocks(self.probs(theta, phi)) * w[:, None, None]  # (M, A, A)
        A, k = self.n_actions, self._k
        G = np.empty((A, k, A, k))
        for a in range(A):
            for b in range(a, A):
                block = (phi * F[:, a, b][:, None]).T @ phi
                G[a, :, b, :], G[b, :, a, :] = block, block.T
        return DenseMetric(self.scale ** 2 * G.reshape(A * k, A * k))

    def kl(self, theta: ArrayLike, theta_new: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        return self._kl(self.log_probs(theta, x), self.log_probs(theta_new, x))

    @staticmethod
    def _kl(lp: NDArray[np.float64], lq: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.maximum(_sum_last(np.exp(lp) * (lp - lq)), 0.0)

    def kl_and_log_ratio(self, theta: ArrayLike, theta_new: ArrayLike, x: ArrayLike,
                         u: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`kl` and log π_θ'(u|x) − log π_θ(u|x) together, from one log-softmax per θ (what a step trial
        needs; the same values as the two computed apart)."""
        lp, lq = self.log_probs(theta, x), self.log_probs(theta_new, x)
        a = self._actions(u, lp.shape[:-1])[..., None]
        return self._kl(lp, lq), np.take_along_axis(lq, a, axis=-1)[..., 0] - np.take_along_axis(lp, a, axis=-1)[..., 0]

    def actions_from_uniforms(self, theta: ArrayLike, x: ArrayLike, uniforms: ArrayLike) -> NDArray[np.int64]:
        """Inverse-CDF draws, one uniform per row."""
        return sample_from_probs(self.probs(theta, x), np.asarray(uniforms, dtype=np.float64)[..., 0])

    def mode(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.int64]:
        return self.log_probs(theta, x).argmax(axis=-1).astype(np.int64)

    def __repr__(self) -> str:
        return f"LinearSoftmaxFeaturePolicy(features={self._k}, actions={self.n_actions}, scale={self.scale:g})"
