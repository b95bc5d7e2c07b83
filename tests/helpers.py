"""Independent reference computations used by the tests (no code shared with the library's exact analysis)."""

from __future__ import annotations

import itertools

import numpy as np

from covariant.models import FiniteModel
from covariant.policies.base import Policy


def enumerate_paths(model: FiniteModel, policy: Policy, theta: np.ndarray, horizon: int):
    """Every path (s_0, o_0, a_0, …, s_{T-1}, o_{T-1}, a_{T-1}) with positive probability under the model.

    Returns (log_probs, returns, paths): log p_θ(path), Σ_t R(s_t, a_t), and a :class:`Paths` record that
    :func:`path_log_probs` re-scores under other parameters.
    """
    O = model.observation_matrix
    S, Om, A = model.n_states, model.n_observations, model.n_actions
    rows_fixed, rows_obs, rows_act, rows_ret = [], [], [], []
    for steps in itertools.product(itertools.product(range(S), range(Om), range(A)), repeat=horizon):
        states = [x[0] for x in steps]
        obs = [x[1] for x in steps]
        acts = [x[2] for x in steps]
        p = model.start[states[0]]
        for t in range(horizon):
            p *= O[states[t], obs[t]]
            if t + 1 < horizon:
                p *= model.transitions[states[t], acts[t], states[t + 1]]
        if p == 0.0:
            continue
        rows_fixed.append(np.log(p))
        rows_obs.append(obs)
        rows_act.append(acts)
        rows_ret.append(sum(model.rewards[states[t], acts[t]] for t in range(horizon)))
    paths = (np.array(rows_fixed), np.array(rows_obs), np.array(rows_act))
    return path_log_probs(policy, theta, paths), np.array(rows_ret), paths


def path_log_probs(policy: Policy, theta: np.ndarray, paths) -> np.ndarray:
    """log p_θ(path) = log(model part) + Σ_t log π_θ(a_t | o_t) for the paths of :func:`enumerate_paths`."""
    fixed, obs, acts = paths
    return fixed + policy.log_probs(theta)[obs, acts].sum(axis=1)


def _draw(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One categorical draw per row of ``probs`` via ``Generator.choice``-equivalent inverse CDF."""
    u = rng.random(probs.shape[0])
    return np.minimum((u[:, None] > np.cumsum(probs, axis=1)).sum(axis=1), probs.shape[1] - 1)


def sample_score_sums(model: FiniteModel, policy: Policy, theta: np.ndarray, horizon: int, n_paths: int,
                      rng: np.random.Generator) -> np.ndarray:
    """z = Σ_{t<T} ∇log π(a_t|o_t) for ``n_paths`` sampled paths (a plain simulator, for Algorithm 1)."""
    O = model.observation_matrix
    pi = policy.probs(theta)
    s = _draw(np.tile(model.start, (n_paths, 1)), rng)
    z = np.zeros((n_paths, policy.n_params))
    for _ in range(horizon):
        o = _draw(O[s], rng)
        a = _draw(pi[o], rng)
        z += policy.score(theta, o, a)
        s = _draw(model.transitions[s, a], rng)
    return z


def duplicate_state(model: FiniteModel, state: int, split: float) -> FiniteModel:
    """A congruent embedding (§3, Chentsov): state ``state`` becomes two copies that share its incoming
    probability in the ratio split : 1 − split, keep its outgoing transitions and rewards, and emit its
    observation, so a policy over observations acts on the new model exactly as on the old."""
    S = model.n_states
    P = np.zeros((S + 1, model.n_actions, S + 1))
    P[:S, :, :S] = model.transitions
    P[:S, :, state] = split * model.transitions[:, :, state]
    P[:S, :, S] = (1.0 - split) * model.transitions[:, :, state]
    P[S] = P[state]
    R = np.vstack([model.rewards, model.rewards[state]])
    mu0 = np.append(model.start, (1.0 - split) * model.start[state])
    mu0[state] = split * model.start[state]
    O = np.vstack([model.observation_matrix, model.observation_matrix[state]])
    return FiniteModel(P, R, mu0, O, name=model.name + "-embedded")


def central_difference(f, x: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """∇f(x) by central differences."""
    g = np.empty_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        g[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g
