"""The compiled episode loop of :class:`~covariant.samplers.lqr.LQRSampler` (imported only when it samples).

It repeats :class:`~covariant.lqr.env.LQRVectorEnv`'s arithmetic and :class:`~covariant.policies.gaussian.
LinearGaussianPolicy`'s draw one scalar at a time, in their order: a product by a matrix is either the elementwise
product by its diagonal or, per output entry, Σ_j x_j G[a, j] summed from j = 0 up
(:func:`~covariant.policies.gaussian.row_products`); a quadratic form is Σ_j (xM)_j x_j from j = 0 up
(``_row_dot``); the action is μ + σ z with μ = Σ_l φ_l gain[a, l]. Compiled without fastmath, so no sum is
reordered or fused and the episodes are those of stepping the vector env, to the bit."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def lqr_episodes(start_mean, state_normals, action_normals, gain, std, greedy, bias, noisy, S_is_diag, S_gain,
                 A_is_diag, A_gain, B_is_diag, B_gain, Q_is_diag, Q_gain, R_is_diag, R_gain, W_is_diag, W_gain,
                 observations, actions, rewards):  # pragma: no cover - compiled
    """Run n episodes of T steps, writing φ_t (n, T, k), u_t (n, T, m) and r_t (n, T).

    ``state_normals`` (n, T + 1, d) holds each episode's normals at counter 0 (its start state x₀ = start_mean +
    z₀ @ Sᵀ) and, read only when ``noisy``, at counters 1 … T (its noise); ``action_normals`` (n, T, m) the Φ⁻¹ of
    its action uniforms (read only unless ``greedy``). Each matrix the env multiplies by (the start root's and the
    noise root's transposes, Aᵀ, Bᵀ, Q, R) comes as (is_diag, gain) from
    :func:`~covariant.lqr.env._rows_times_parts`: x ↦ x @ MT is x_a·gain[a, a] when MT is diagonal, else
    Σ_j x_j gain[a, j] from j = 0 up."""

    def times(v, is_diag, g, out):  # x @ MT in _rows_times' order (closures are inlined: no call per step)
        if is_diag:
            for a in range(out.shape[0]):
                out[a] = v[a] * g[a, a]
        else:
            for a in range(out.shape[0]):
                acc = v[0] * g[a, 0]
                for j in range(1, v.shape[0]):
                    acc += v[j] * g[a, j]
                out[a] = acc

    def dot(p, q):  # _row_dot's order
        acc = p[0] * q[0]
        for j in range(1, p.shape[0]):
            acc = acc + p[j] * q[j]
        return acc

    n, d = state_normals.shape[0], state_normals.shape[2]
    T, m, k = rewards.shape[1], gain.shape[0], gain.shape[1]
    x, new, term = np.empty(d), np.empty(d), np.empty(d)
    phi, u, ru = np.empty(k), np.empty(m), np.empty(m)
    for i in range(n):
        times(state_normals[i, 0], S_is_diag, S_gain, term)
        for j in range(d):
            x[j] = start_mean[j] + term[j]
        for t in range(T):
            for j in range(d):
                phi[j] = x[j]
            if bias:
                phi[d] = 1.0
            for a in range(m):  # row_products' order, then μ + σ z
                mu = phi[0] * gain[a, 0]
                for j in range(1, k):
                    mu += phi[j] * gain[a, j]
                u[a] = mu if greedy else mu + std[a] * action_normals[i, t, a]
            for j in range(k):
                observations[i, t, j] = phi[j]
            for a in range(m):
                actions[i, t, a] = u[a]
            times(x, Q_is_diag, Q_gain, term)
            times(u, R_is_diag, R_gain, ru)
            rewards[i, t] = -(dot(term, x) + dot(ru, u))
            times(x, A_is_diag, A_gain, new)
            times(u, B_is_diag, B_gain, term)
            for j in range(d):
                new[j] = new[j] + term[j]
            if noisy:
                times(state_normals[i, t + 1], W_is_diag, W_gain, term)
                for j in range(d):
                    new[j] += term[j]
            for j in range(d):
                x[j] = new[j]
