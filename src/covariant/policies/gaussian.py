"""Linear Gaussian policies u ~ N(s₁ K φ(x), diag σ²) with log σ = s₂ ψ, over continuous observations.

These are the controllers of Kakade's LQR experiment (Kakade 2002, §5) and of Peters' robot-control work, the continuous
counterpart of the softmax policies of paper §2.2. Their observation input is a *feature vector* φ(x) ∈ ℝᵏ
(:class:`~covariant.policies.base.Policy` over feature rows).

Parameters are one flat vector θ = [vec(K), ψ]: K is m×k stored row by row (K[j, l] at index j·k + l) and ψ has one
entry per action dimension (absent when the standard deviation is fixed). The scales s₁ (``mean_scale``) and
s₂ (``log_std_scale``) are the reparameterization of the experiment — like the softmax scale λ they change the
coordinates but not the family of controllers, so a covariant rule must move the policy the same way for every choice.

Closed forms (with μ = s₁ K φ, D = diag σ², r = u − μ):

* log π(u|x) = −½ Σ_j (r_j/σ_j)² − Σ_j log σ_j − (m/2) log 2π;
* ∂ log π/∂K[j, l] = s₁ r_j φ_l / σ_j²,  ∂ log π/∂ψ_j = s₂ (r_j²/σ_j² − 1);
* F(x) = E[score scoreᵀ]: block j of K is s₁² φφᵀ/σ_j², the ψ block is 2 s₂² I, and the cross terms vanish
  (odd moments of a centred Gaussian)."""

from __future__ import annotations

import math

import numpy as np
import scipy.special
from numpy.typing import ArrayLike, NDArray

from covariant.metric import DenseMetric, KroneckerBlockMetric
from covariant.policies.base import Draw, FeaturePolicyBase, check_path_weights, check_theta

__all__ = ["LinearGaussianPolicy", "row_products"]

_LOG_2PI = math.log(2.0 * math.pi)
STRUCTURED_METRIC_MIN_PARAMS = 512
"""From this many parameters on, the per-step metric is held as its blocks (:class:`KroneckerBlockMetric`: one
eigen-solve of the k×k moment matrix for all m gain blocks); below it, dense (an eigen-solve of a few milliseconds)."""


def row_products(phi: ArrayLike, gain: NDArray[np.float64]) -> NDArray[np.float64]:
    """φ @ gainᵀ summed in a fixed order per row, column by column for a few features (BLAS rounds one row unlike
    several, and an episode's actions must not depend on how many copies are stepped with it)."""
    x = np.asarray(phi, dtype=np.float64)
    if x.shape[-1] > 16:
        return np.einsum("...k,mk->...m", x, gain)
    out = x[..., 0, None] * gain[:, 0]
    for j in range(1, x.shape[-1]):
        out += x[..., j, None] * gain[:, j]
    return out


class LinearGaussianPolicy(FeaturePolicyBase):
    """u ~ N(s₁ K φ(x), diag σ²), log σ = s₂ ψ, with θ = [vec(K), ψ] (module docstring for the formulas). ``n_features``
    is k, the length of φ(x); ``n_actions`` m, the action dimension; ``mean_scale`` s₁ and ``log_std_scale`` s₂ are
    non-zero. With ``learn_std`` False, σ is fixed to ``exp(fixed_log_std)`` (a scalar or one value per action
    dimension) and θ = vec(K) only."""

    discrete = False  # actions are real vectors

    def __init__(self, n_features: int, n_actions: int, mean_scale: float = 1.0, log_std_scale: float = 1.0,
                 learn_std: bool = True, fixed_log_std: ArrayLike = 0.0) -> None:
        for name, value in (("n_features", n_features), ("n_actions", n_actions)):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")
        for name, value in (("mean_scale", mean_scale), ("log_std_scale", log_std_scale)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value != 0):
                raise ValueError(f"{name}: must be finite and non-zero, got {value!r}")
        self._k, self._m = int(n_features), int(n_actions)
        self.mean_scale, self.log_std_scale, self.learn_std = float(mean_scale), float(log_std_scale), bool(learn_std)
        fixed = np.broadcast_to(np.asarray(fixed_log_std, dtype=np.float64), (self._m,)).copy()
        if not np.all(np.isfinite(fixed)):
            raise ValueError("fixed_log_std: must be finite")
        fixed.setflags(write=False)
        self.fixed_log_std = fixed

    @property
    def action_dim(self) -> int:
        """m, the action dimension."""
        return self._m

    @property
    def n_mean_params(self) -> int:
        """m·k, the entries of K."""
        return self._m * self._k

    @property
    def n_params(self) -> int:
        """m·k (+ m when σ is learned)."""
        return self.n_mean_params + (self._m if self.learn_std else 0)

    @property
    def uniforms_per_step(self) -> int:
        """m: one uniform per action dimension (u = μ + σΦ⁻¹(U))."""
        return self._m

    def gain(self, theta: ArrayLike) -> NDArray[np.float64]:
        """The effective gain s₁K, shape (m, k): the mean is gain @ φ(x)."""
        return self.mean_scale * check_theta(theta, self.n_params)[:self.n_mean_params].reshape(self._m, self._k)

    def log_std(self, theta: ArrayLike) -> NDArray[np.float64]:
        """log σ = s₂ψ (or the fixed value), shape (m,)."""
        theta = check_theta(theta, self.n_params)
        return self.log_std_scale * theta[self.n_mean_params:] if self.learn_std else self.fixed_log_std.copy()

    def std(self, theta: ArrayLike) -> NDArray[np.float64]:
        """σ, shape (m,)."""
        return np.exp(self.log_std(theta))

    def theta_from(self, gain: ArrayLike, log_std: ArrayLike | None = None) -> NDArray[np.float64]:
        """The θ whose effective gain is ``gain`` (m, k) and whose log σ is ``log_std`` (m,) — the same controller
        in this policy's coordinates (θ = [gain/s₁, log σ/s₂])."""
        G = np.asarray(gain, dtype=np.float64)
        if G.shape != (self._m, self._k):
            raise ValueError(f"gain: expected shape ({self._m}, {self._k}), got {G.shape}")
        parts = [G.reshape(-1) / self.mean_scale]
        if self.learn_std:
            if log_std is None:
                raise ValueError("log_std: this policy learns σ, so give log σ for each action dimension")
            parts.append(np.broadcast_to(np.asarray(log_std, dtype=np.float64), (self._m,)) / self.log_std_scale)
        elif log_std is not None:
            raise ValueError("log_std: this policy's σ is fixed (learn_std=False)")
        return check_theta(np.concatenate(parts), self.n_params)

    def _actions(self, u: ArrayLike, batch_shape: tuple[int, ...]) -> NDArray[np.float64]:
        a = np.asarray(u, dtype=np.float64)
        if a.shape != batch_shape + (self._m,):
            raise ValueError(f"actions: expected shape {batch_shape + (self._m,)}, got {a.shape}")
        return a

    def mean(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """μ(x) = s₁ K φ(x), shape (..., m)."""
        return row_products(self._features(x), self.gain(theta))

    def mode(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """The most likely action, μ(x) (for greedy evaluation)."""
        return self.mean(theta, x)

    def actions_from_uniforms(self, theta: ArrayLike, x: ArrayLike, uniforms: ArrayLike) -> NDArray[np.float64]:
        """u = μ(x) + σ Φ⁻¹(U), U uniform of shape (..., m)."""
        return self.mean(theta, x) + self.std(theta) * scipy.special.ndtri(np.asarray(uniforms, dtype=np.float64))

    def bind_sampler(self, theta: ArrayLike, greedy: bool = False) -> Draw:
        """``draw(x, uniforms)``: :meth:`actions_from_uniforms` (or :meth:`mode`) at a fixed θ, with θ checked and
        the gain and σ computed once — the same numbers, for samplers that draw at every time step."""
        gain, std = np.ascontiguousarray(self.gain(theta)), self.std(theta)

        def draw(x: NDArray[np.float64], uniforms: NDArray[np.float64]) -> NDArray[np.float64]:
            mu = row_products(x, gain)
            return mu if greedy else mu + std * scipy.special.ndtri(uniforms)

        return draw

    def log_prob(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """log π(u | x), shape (...)."""
        phi = self._features(x)
        mu = phi @ self.gain(theta).T
        r = self._actions(u, phi.shape[:-1]) - mu
        ls = self.log_std(theta)
        z = r * np.exp(-ls)
        return -0.5 * (z * z).sum(axis=-1) - ls.sum() - 0.5 * self._m * _LOG_2PI

    def kl(self, theta: ArrayLike, theta_new: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """KL(π_θ(·|x) ‖ π_θ'(·|x)) for each x, shape (...):
        Σ_j [log σ'_j − log σ_j + (σ_j² + (μ_j − μ'_j)²)/(2σ'_j²) − ½]."""
        dmu = self._features(x) @ (self.gain(theta) - self.gain(theta_new)).T
        ls, ls_new = self.log_std(theta), self.log_std(theta_new)
        const = (ls_new - ls + 0.5 * np.exp(2.0 * (ls - ls_new)) - 0.5).sum()
        return const + 0.5 * (dmu * dmu * np.exp(-2.0 * ls_new)).sum(axis=-1)

    def _score_factors(self, theta: ArrayLike, phi: NDArray[np.float64],
                       u: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(s₁ r/σ², s₂ (r²/σ² − 1)) per step, each (..., m)."""
        mu = phi @ self.gain(theta).T
        r = self._actions(u, phi.shape[:-1]) - mu
        inv_var = np.exp(-2.0 * self.log_std(theta))
        return self.mean_scale * r * inv_var, self.log_std_scale * (r * r * inv_var - 1.0)

    def score(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """∇θ log π(u|x), shape (..., n_params)."""
        phi = self._features(x)
        mean_factor, std_factor = self._score_factors(theta, phi, u)
        parts = [(mean_factor[..., :, None] * phi[..., None, :]).reshape(phi.shape[:-1] + (self.n_mean_params,))]
        if self.learn_std:
            parts.append(std_factor)
        return np.concatenate(parts, axis=-1)

    def path_score_sums(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        """Σ_t w[i, t] ∇θ log π(u_{i,t} | x_{i,t}) for each path i, shape (N, n_params), without forming the
        per-step score array: the K block is Σ_t (w_t s₁ r_t/σ²) φ_tᵀ, one (m × T)·(T × k) product per path."""
        phi = self._features(x)
        w = np.asarray(weights, dtype=np.float64)
        if phi.ndim != 3 or w.shape != phi.shape[:2]:
            raise ValueError(f"weights: expected shape {phi.shape[:2]} like the paths (N, T), got {w.shape}")
        mean_factor, std_factor = self._score_factors(theta, phi, u)
        K_part = np.einsum("itj,itl->ijl", mean_factor * w[..., None], phi).reshape(phi.shape[0], -1)
        return np.concatenate([K_part, np.einsum("it,itj->ij", w, std_factor)], axis=1) if self.learn_std else K_part

    def fisher(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """F(x) = E_u[score scoreᵀ] at one feature vector x (k,), shape (n_params, n_params)."""
        phi = self._features(x)
        if phi.ndim != 1:
            raise ValueError(f"features: expected one feature vector of shape ({self._k},), got {phi.shape}")
        return self.fisher_metric(theta, phi[None, :], np.ones(1)).to_dense()

    def fisher_metric(self, theta: ArrayLike, x: ArrayLike, weights: ArrayLike) -> DenseMetric | KroneckerBlockMetric:
        """Σ_i w_i F(x_i) for feature rows x (M, k) and weights (M,) (Theorems 1–2 over visited states):
        K block j = s₁² C/σ_j² with C = Σ_i w_i φ_i φ_iᵀ, ψ block = 2 s₂² (Σ_i w_i) I (:meth:`metric_from_moments`)."""
        phi, w = self._weighted_rows(x, weights)
        return self.metric_from_moments(theta, (phi * w[:, None]).T @ phi, float(w.sum()))

    def metric_from_moments(self, theta: ArrayLike, second_moment: ArrayLike,
                            total_weight: float) -> DenseMetric | KroneckerBlockMetric:
        """:meth:`fisher_from_moments` as a metric: held as its blocks, (diag(s₁²/σ²) ⊗ C) ⊕ 2 s₂² (Σ w) I
        (:class:`KroneckerBlockMetric`), from :data:`STRUCTURED_METRIC_MIN_PARAMS` parameters on; dense below."""
        if self.n_params < STRUCTURED_METRIC_MIN_PARAMS:
            return DenseMetric(self.fisher_from_moments(theta, second_moment, total_weight))
        C = np.asarray(second_moment, dtype=np.float64)
        if C.shape != (self._k, self._k):
            raise ValueError(f"second_moment: expected shape ({self._k}, {self._k}), got {C.shape}")
        tail = np.full(self._m, 2.0 * self.log_std_scale ** 2 * float(total_weight)) if self.learn_std else ()
        return KroneckerBlockMetric(C, self.mean_scale ** 2 * np.exp(-2.0 * self.log_std(theta)), tail)

    def fisher_rows(self, theta: ArrayLike, x: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        """Per path, [vec(Σ_t w_t φ_tφ_tᵀ), Σ_t w_t] (N, k² + 1): the metric depends on the states only through
        these moments (:meth:`fisher_from_moments`)."""
        phi = self._features(x)
        w = check_path_weights(phi.shape, weights)
        moments = np.einsum("it,itk,itl->ikl", w, phi, phi).reshape(w.shape[0], -1)
        return np.concatenate([moments, w.sum(axis=1)[:, None]], axis=1)

    def fisher_from_rows(self, theta: ArrayLike, total: ArrayLike) -> DenseMetric | KroneckerBlockMetric:
        t = np.asarray(total, dtype=np.float64)
        return self.metric_from_moments(theta, t[:-1].reshape(self._k, self._k), float(t[-1]))

    def kl_from_moments(self, theta: ArrayLike, theta_new: ArrayLike, second_moment: ArrayLike,
                        total_weight: float) -> float:
        """Σ_i w_i KL(π_θ(·|x_i) ‖ π_θ'(·|x_i)) from C = Σ w φφᵀ and Σ w: the KL depends on x only through
        ½ Σ_j (ΔG_j x)²/σ'_j², whose weighted sum is ½ Σ_j ΔG_j C ΔG_jᵀ/σ'_j² (ΔG = gain(θ) − gain(θ'))."""
        C = np.asarray(second_moment, dtype=np.float64)
        dG = self.gain(theta) - self.gain(theta_new)
        ls, ls_new = self.log_std(theta), self.log_std(theta_new)
        const = float((ls_new - ls + 0.5 * np.exp(2.0 * (ls - ls_new)) - 0.5).sum())
        quad = np.einsum("jk,kl,jl->j", dG, C, dG)
        return const * float(total_weight) + 0.5 * float((quad * np.exp(-2.0 * ls_new)).sum())

    def fisher_from_moments(self, theta: ArrayLike, second_moment: ArrayLike, total_weight: float
                            ) -> NDArray[np.float64]:
        """The metric E_w[F(x)] from the weighted second moment C = Σ w φφᵀ (k, k) and the total weight Σ w. The Fisher
        matrix of a linear Gaussian depends on the states only through C, which is how the exact LQR analysis
        (:mod:`covariant.lqr`) gets the path metric from the state covariances."""
        C = np.asarray(second_moment, dtype=np.float64)
        if C.shape != (self._k, self._k):
            raise ValueError(f"second_moment: expected shape ({self._k}, {self._k}), got {C.shape}")
        inv_var = np.exp(-2.0 * self.log_std(theta))
        G, k = np.zeros((self.n_params, self.n_params)), self._k
        for j in range(self._m):
            G[j * k:(j + 1) * k, j * k:(j + 1) * k] = self.mean_scale ** 2 * inv_var[j] * C
        if self.learn_std:
            idx = np.arange(self.n_mean_params, self.n_params)
            G[idx, idx] = 2.0 * self.log_std_scale ** 2 * total_weight
        return G

    def __repr__(self) -> str:
        return (f"LinearGaussianPolicy(features={self._k}, actions={self._m}, mean_scale={self.mean_scale:g}, "
                f"log_std_scale={self.log_std_scale:g}, learn_std={self.learn_std})")
