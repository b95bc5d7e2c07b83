"""The Gibbs policy's closed forms, and the sampled gradient and metric against an exact solution on a tiny board.

On a 4-wide, 4-high board every reachable board can be enumerated, so the expected rows cleared per game J(θ) is
the solution of one linear system; its finite-difference gradient and the exact visit-weighted Fisher are the
independent references for the estimators the Tetris run uses: the per-game sums of
:class:`~covariant.samplers.tetris.TetrisSampler` reduced by :func:`covariant.estimators.estimate` (GPOMDP with the
'constant' baseline, the per-step metric normalised per decision step, ``metric_scale`` 'step').
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg

from covariant.estimators import EstimatorSettings, Reduction, estimate
from covariant.objectives import make_objective
from covariant.samplers.streams import StreamKey, path_words
from covariant.samplers.tetris import TetrisSampler
from covariant.tetris.board import Board
from covariant.tetris.policy import (
    GibbsPolicy,
    gibbs_fisher,
    gibbs_log_probs,
    gibbs_probs,
    gibbs_score,
    greedy_action,
)
from covariant.tetris.simulator import learning_sums


def tetris_reduction(baseline="constant", beta=None):
    """What a Tetris run reduces its games with (the defaults of `covariant tetris train`)."""
    return Reduction(make_objective("finite", None, episodic=True),
                     EstimatorSettings("gpomdp", baseline, "per-step", beta, "step"))


def sampled(theta, n, key, board, baseline="constant", features="dellacherie"):
    """(per-game sums, their estimate, the policy, the reduction) for n games keyed by ``key``."""
    sampler = TetrisSampler(features, board)
    policy = GibbsPolicy(sampler.n_params)
    reduction = tetris_reduction(baseline)
    sums = sampler.sample_sums(policy, theta, n, key, reduction)
    return sums, estimate(policy, theta, sums, reduction), policy, reduction


def _random_case(seed=0, n=9, d=5):
    rng = np.random.default_rng(seed)
    return rng.normal(size=d), rng.normal(size=(n, d)) * 3


def test_score_is_the_gradient_of_log_pi():
    theta, phi = _random_case()
    h = 1e-6
    for a in range(phi.shape[0]):
        fd = np.array([(gibbs_log_probs(theta + h * e, phi)[a] - gibbs_log_probs(theta - h * e, phi)[a]) / (2 * h)
                       for e in np.eye(theta.size)])
        np.testing.assert_allclose(gibbs_score(theta, phi, a), fd, atol=1e-6)


def test_fisher_is_the_hessian_of_the_log_partition():
    # For π ∝ exp(θᵀφ), Cov_π[φ] = ∇² log Σ_a exp(θᵀφ_a); second differences of log Z are independent of F's formula.
    theta, phi = _random_case(1)

    def log_z(t):
        s = phi @ t
        return s.max() + np.log(np.exp(s - s.max()).sum())

    h = 1e-4
    E = np.eye(theta.size)
    hess = np.array([[(log_z(theta + h * E[i] + h * E[j]) - log_z(theta + h * E[i] - h * E[j])
                       - log_z(theta - h * E[i] + h * E[j]) + log_z(theta - h * E[i] - h * E[j])) / (4 * h * h)
                      for j in range(theta.size)] for i in range(theta.size)])
    np.testing.assert_allclose(gibbs_fisher(theta, phi), hess, atol=1e-5)
    p = gibbs_probs(theta, phi)
    mc = sum(p[a] * np.outer(gibbs_score(theta, phi, a), gibbs_score(theta, phi, a)) for a in range(len(p)))
    np.testing.assert_allclose(gibbs_fisher(theta, phi), mc, atol=1e-12)


def test_losing_placements_are_excluded_unless_forced():
    theta, phi = _random_case(2, n=4)
    over = np.array([False, True, False, True])
    p = gibbs_probs(theta, phi, over)
    assert p[1] == 0 and p[3] == 0 and p.sum() == pytest.approx(1)
    assert gibbs_probs(theta, phi, np.ones(4, bool)).sum() == pytest.approx(1)
    big = 1e6 * phi  # no overflow for large scores
    assert np.isfinite(gibbs_probs(theta, big)).all()
    s = phi @ theta
    s[over] = -np.inf
    assert greedy_action(theta, phi, over) == int(np.argmax(s))


# ---------------------------------------------------------------------------------------------------------------
# Exact J(θ), ∇J and the per-step metric on a 4×4 board
# ---------------------------------------------------------------------------------------------------------------

W, H, FS = 4, 4, "dellacherie"


def _enumerate():
    """Every board reachable from the empty one; per decision (board, piece with a non-losing placement) its
    placements' features, rows cleared and successor boards (flattened, with a decision id per placement)."""
    def key(b):
        return tuple(int(v) for v in b.rows[:H])

    start = Board(W, H)
    index, boards = {key(start): 0}, [start]
    feats, lines, nxt, owner, state_of = [], [], [], [], []
    i = 0
    while i < len(boards):
        for piece in range(7):
            a = boards[i].afterstates(piece, FS)
            if a.game_over.all():
                continue  # the game ends here
            decision = len(state_of)
            state_of.append(i)
            for j in np.flatnonzero(~a.game_over):
                b = boards[i].copy()
                b.place(piece, int(a.orientation[j]), int(a.column[j]))
                k = key(b)
                if k not in index:
                    index[k] = len(boards)
                    boards.append(b)
                feats.append(a.features[j])
                lines.append(a.rows_cleared[j])
                nxt.append(index[k])
                owner.append(decision)
        i += 1
    return (len(boards), np.array(feats), np.array(lines, float), np.array(nxt), np.array(owner),
            np.array(state_of))


TABLE = None


def _exact(theta):
    """(J, expected decisions per game, Σ_s n(s) Σ_p F(s, p)/7) from the linear systems of the game's chain."""
    global TABLE
    if TABLE is None:
        TABLE = _enumerate()
    n, feats, lines, nxt, owner, state_of = TABLE
    m = len(state_of)
    s = feats @ theta
    top = np.full(m, -np.inf)
    np.maximum.at(top, owner, s)
    w = np.exp(s - top[owner])
    z = np.bincount(owner, weights=w, minlength=m)
    p = w / z[owner]  # π(a | board, piece), per decision
    mu = np.zeros((m, feats.shape[1]))
    np.add.at(mu, owner, p[:, None] * feats)
    c = feats - mu[owner]
    fisher_dec = np.zeros((m, feats.shape[1], feats.shape[1]))
    np.add.at(fisher_dec, owner, p[:, None, None] * c[:, :, None] * c[:, None, :])
    reward = np.bincount(state_of[owner], weights=p * lines / 7, minlength=n)
    decide = np.bincount(state_of, minlength=n) / 7
    P = scipy.sparse.csr_matrix((p / 7, (state_of[owner], nxt)), shape=(n, n))
    A = (scipy.sparse.identity(n) - P).tocsc()
    V = scipy.sparse.linalg.spsolve(A, reward)
    e0 = np.zeros(n)
    e0[0] = 1
    visits = scipy.sparse.linalg.spsolve(A.T.tocsc(), e0)  # expected visits of each board per game
    return V[0], visits @ decide, np.einsum("d,dij->ij", visits[state_of], fisher_dec) / 7


THETA = np.array([-0.3, 0.6, -0.2, -0.25, -0.5, -0.15])


def test_training_reduces_tetris_games_with_these_estimators():
    from covariant.problems import build_run
    from covariant.training import settings_from

    parts = build_run(settings_from({"problem": "tetris", "features": FS, "board": "4x4", "iterations": 1,
                                     "episodes": 2}))
    try:
        assert parts.source.reduction == tetris_reduction() and parts.source.gather == "statistics"
    finally:
        parts.close()


def test_estimate_is_gpomdp_with_a_constant_baseline_and_the_per_step_metric():
    # The formulas of the Tetris learner by their definitions, on the per-game sums of the very same games:
    # g = (1/N) Σ_i (Σ_t ψ_t R_t − b Σ_t ψ_t) with b = Σ_i Σ_t R_t / Σ_i T_i, its standard errors over games, and
    # G = Σ_i Σ_t Cov_π[φ(s_t, ·)] / Σ_i T_i.
    key = StreamKey(9, (2,))
    sums, est, _, _ = sampled(THETA, 300, key, (6, 8))
    games = learning_sums(THETA, FS, path_words(key, 0, 300), board=(6, 8))
    steps = games.steps.sum()
    b = games.return_sums.sum() / steps
    per_game = games.trace_sums - b * games.score_sums
    g = est.gradient
    assert g.baseline_value == pytest.approx(b, rel=1e-12) and b > 0
    np.testing.assert_allclose(g.gradient, per_game.mean(axis=0), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(g.stderr, per_game.std(axis=0, ddof=1) / np.sqrt(300), rtol=1e-10)
    np.testing.assert_allclose(est.metric.to_dense(), games.fisher_sums.sum(axis=0) / steps, rtol=1e-12)
    assert g.value == pytest.approx(games.lines.mean()) and est.metric_factor == 1.0 / steps
    assert sums.lengths.tolist() == games.steps.tolist() and sums.summary["pieces"] == games.pieces.sum()
    _, plain, _, _ = sampled(THETA, 300, key, (6, 8), baseline="none")
    assert plain.gradient.baseline_value == 0
    np.testing.assert_allclose(plain.gradient.gradient, games.trace_sums.mean(axis=0), rtol=1e-12)


def test_sampled_gradient_and_metric_match_the_exact_ones():
    J, steps, fisher_total = _exact(THETA)
    h = 1e-5
    grad = np.array([(_exact(THETA + h * e)[0] - _exact(THETA - h * e)[0]) / (2 * h) for e in np.eye(6)])
    sums, est, policy, _ = sampled(THETA, 40_000, StreamKey(0), (W, H))
    # J and the expected number of decisions per game, within 4 standard errors of their Monte-Carlo means
    lines = sums.values
    assert abs(lines.mean() - J) < 4 * lines.std() / np.sqrt(lines.size)
    assert abs(sums.lengths.mean() - steps) < 4 * sums.lengths.std() / np.sqrt(sums.lengths.size)
    assert est.gradient.value == lines.mean()
    g, se = est.gradient.gradient, est.gradient.stderr
    assert np.all(np.abs(g - grad) < 4 * se + 1e-3 * np.abs(grad)), (g, grad, se)
    no_baseline = estimate(policy, THETA, sums, tetris_reduction("none")).gradient
    g0, se0 = no_baseline.gradient, no_baseline.stderr
    assert no_baseline.baseline_value == 0 and np.all(np.abs(g0 - grad) < 4 * se0)
    assert np.all(se <= se0 * 1.05)  # the constant baseline does not hurt here
    G = est.metric.to_dense()
    np.testing.assert_allclose(G, fisher_total / steps, rtol=0.05, atol=0.02 * np.abs(fisher_total / steps).max())
    assert grad @ g > 0


def test_natural_direction_is_covariant_under_feature_rescaling():
    # Rescaling the features φ → Cφ with θ → C⁻¹θ leaves the policy and hence the games unchanged; the per-game
    # sums then transform as z → Cz, y → Cy, F → CFC. The natural step must transform as Δθ → C⁻¹Δθ (the same
    # policy change), the vanilla one does not.
    from dataclasses import replace

    from covariant.solvers import solve
    from covariant.updates import metric_length_step

    sums, _, policy, reduction = sampled(THETA, 400, StreamKey(3), (6, 8))
    C = np.diag([2.0, 0.1, 5.0, 1.0, 0.3, 7.0])
    vectors = ("signal_scores", "unit_scores", "scores", "metric_scores", "critic_scores")
    scaled = replace(sums, **{name: getattr(sums, name) @ C for name in vectors},
                     fisher=np.einsum("ij,njk,kl->nil", C, sums.fisher, C))
    steps = []
    for s in (sums, scaled):
        est = estimate(policy, THETA, s, reduction)
        g, G = est.gradient.gradient, est.metric
        nat = metric_length_step(solve(G, g).x, G, 0.1).delta
        van = metric_length_step(g, G, 0.1).delta
        steps.append((nat, van))
    (nat, van), (nat_s, van_s) = steps
    np.testing.assert_allclose(C @ nat_s, nat, rtol=1e-6, atol=1e-10)
    assert np.linalg.norm(C @ van_s - van) > 0.1 * np.linalg.norm(van)
