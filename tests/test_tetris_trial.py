"""Explicit per-game seeds and the trial sums of candidate steps on a replay of a learning batch.

``trial_sums`` replays the games of ``learning_sums`` (same pieces, same actions drawn from π_θ) and sums, per game
and candidate θ_k = θ + Δ_k, the KL of the Gibbs policies on the visited states and the importance ratios of the
actions taken. The tests check the replay, the exact zero at θ_k = θ, every sum against a pure-Python replay with
the reference policy formulas, and the first- and second-order agreement with the batch's gradient and Fisher.
"""

from __future__ import annotations

import numpy as np
import pytest

from covariant.tetris import _kernels as K
from covariant.tetris.board import Board
from covariant.tetris.features import feature_code, n_features
from covariant.tetris.policy import gibbs_log_probs
from covariant.tetris.simulator import (
    TrialSums,
    game_seeds,
    learning_sums,
    play_games,
    sample_learning_batch,
    trial_sums,
)

MASK64 = (1 << 64) - 1
DELL = np.array([-0.3, 0.6, -0.2, -0.25, -0.5, -0.15])  # a Gibbs policy that clears rows on small boards


def py_splitmix(state):
    state = (state + 0x9E3779B97F4A7C15) & MASK64
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return state, z ^ (z >> 31)


def py_trial(theta, trials, fs, W, H, seed, beta, max_pieces=0):
    """One game replayed in Python (Board afterstates, numpy policy formulas) with the three trial sums by their
    definitions: Σ_t Σ_a π(a)(log π(a) − log π_k(a)), Σ_t (ρ_t − 1) Σ_{t'≥t} β^{t'−t} r_{t'} (summed directly over
    the future rewards, not by a trace) and Σ_t (ρ_t − 1)."""
    board = Board(W, H)
    state = int(seed)
    nk = len(trials)
    kl, ratio_sum = np.zeros(nk), np.zeros(nk)
    excess, rewards = [], []
    lines = steps = pieces = 0
    while not (max_pieces and pieces >= max_pieces):
        state, bits = py_splitmix(state)
        a = board.afterstates(int(((bits >> 32) * 7) >> 32), fs)
        pieces += 1
        if a.game_over.all():
            break
        lp = gibbs_log_probs(theta, a.features, a.game_over)
        p = np.exp(lp)
        state, bits = py_splitmix(state)
        u = (bits >> 11) / 2.0 ** 53
        cum = np.cumsum(p)
        chosen = int(np.flatnonzero(cum > u)[0]) if (cum > u).any() else int(np.flatnonzero(p)[-1])
        ok = ~a.game_over
        row = np.zeros(nk)
        for k, tk in enumerate(trials):
            lq = gibbs_log_probs(tk, a.features, a.game_over)
            kl[k] += max(float(np.sum(p[ok] * (lp[ok] - lq[ok]))), 0.0)
            row[k] = np.exp(min(lq[chosen] - lp[chosen], 700.0)) - 1.0
        ratio_sum += row
        excess.append(row)
        steps += 1
        r, _ = board.place(a.piece, int(a.orientation[chosen]), int(a.column[chosen]))
        lines += r
        rewards.append(r)
    ratio_trace = np.zeros(nk)
    for t in range(steps):
        ret = sum(beta ** (u - t) * rewards[u] for u in range(t, steps))
        ratio_trace += excess[t] * ret
    return {"kl": kl, "ratio_trace": ratio_trace, "ratio_sum": ratio_sum, "steps": steps, "lines": lines}


def seeds_of(n, seed=0):
    return game_seeds(np.random.default_rng(seed), n)


# ---------------------------------------------------------------------------------------------------------------
# Explicit seeds
# ---------------------------------------------------------------------------------------------------------------

def test_sample_learning_batch_is_learning_sums_of_drawn_seeds():
    a = sample_learning_batch(DELL, "dellacherie", 6, np.random.default_rng(4), board=(6, 8), beta=0.9)
    b = learning_sums(DELL, "dellacherie", seeds_of(6, 4), board=(6, 8), beta=0.9)
    for field in ("lines", "pieces", "afterstates", "steps", "score_sums", "trace_sums", "fisher_sums",
                  "return_sums"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert a.lines.sum() > 0


def test_play_games_with_explicit_seeds():
    theta = np.array([-1.0, 1, -1, -1, -4, -1])
    seeds = seeds_of(5, 9)
    for greedy in (True, False):
        a = play_games(theta, "dellacherie", 5, np.random.default_rng(9), board=(8, 8), greedy=greedy)
        b = play_games(theta, "dellacherie", seeds=seeds, board=(8, 8), greedy=greedy)
        c = play_games(theta, "dellacherie", 5, seeds=seeds, board=(8, 8), greedy=greedy, parallel=False)
        assert a.pieces.tolist() == b.pieces.tolist() == c.pieces.tolist()
        assert a.lines.tolist() == b.lines.tolist() == c.lines.tolist()
    # a game depends only on its own seed
    one = play_games(theta, "dellacherie", seeds=seeds[3:4], board=(8, 8), greedy=False)
    assert one.pieces[0] == b.pieces[3]
    with pytest.raises(ValueError, match="games: 4 games but 5 seeds"):
        play_games(theta, "dellacherie", 4, seeds=seeds, board=(8, 8))
    with pytest.raises(ValueError, match="rng: give either"):
        play_games(theta, "dellacherie", 5, np.random.default_rng(0), board=(8, 8), seeds=seeds)
    with pytest.raises(ValueError, match="rng: give a numpy Generator"):
        play_games(theta, "dellacherie", 5, board=(8, 8))
    with pytest.raises(ValueError, match="games: must be an integer"):
        play_games(theta, "dellacherie", 0, np.random.default_rng(0), board=(8, 8))


def test_seed_and_trial_validation():
    seeds = seeds_of(3)
    for bad, msg in ((np.zeros((2, 2), dtype=np.uint64), "seeds: expected a 1-D"),
                     (np.array([], dtype=np.uint64), "seeds: expected a 1-D"),
                     (np.array([1.5, 2.0]), "seeds: expected unsigned"),
                     (np.array([3, -1]), "seeds: must be non-negative")):
        with pytest.raises(ValueError, match=msg):
            learning_sums(DELL, "dellacherie", bad, board=(6, 8))
        with pytest.raises(ValueError, match=msg):
            trial_sums(DELL, DELL[None], "dellacherie", bad, board=(6, 8))
    for bad in (DELL, np.zeros((0, 6)), np.zeros((2, 5)), np.zeros((1, 2, 6))):
        with pytest.raises(ValueError, match=r"trials: expected shape \(K, d\) with K >= 1 and d = 6"):
            trial_sums(DELL, bad, "dellacherie", seeds, board=(6, 8))
    with pytest.raises(ValueError, match="trials: contain non-finite"):
        trial_sums(DELL, np.full((1, 6), np.nan), "dellacherie", seeds, board=(6, 8))
    with pytest.raises(ValueError, match="beta: must be in"):
        trial_sums(DELL, DELL[None], "dellacherie", seeds, board=(6, 8), beta=0.0)
    with pytest.raises(ValueError, match="need 6 weights"):
        trial_sums(DELL[:5], DELL[None], "dellacherie", seeds, board=(6, 8))
    assert learning_sums(DELL, "dellacherie", [1, 2, 3], board=(6, 8)).steps.shape == (3,)


# ---------------------------------------------------------------------------------------------------------------
# Trial sums
# ---------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fs,size,max_pieces", [("dellacherie", (6, 8), 0), ("bt22", (6, 10), 0),
                                                ("bcts", (10, 20), 300), ("dellacherie", (4, 4), 0)])
def test_trial_replays_the_learning_games(fs, size, max_pieces):
    d = n_features(fs, size[0])
    rng = np.random.default_rng(2)
    theta = DELL if fs == "dellacherie" else -np.abs(rng.normal(scale=0.3, size=d))
    if fs == "bcts":
        theta = np.array([-1.0, 1, -1, -1, -4, -1, -0.5, -0.5]) * 0.5
    seeds = seeds_of(12, 5)
    batch = learning_sums(theta, fs, seeds, board=size, beta=0.95, max_pieces=max_pieces)
    trials = theta + rng.normal(scale=0.2, size=(3, d))
    tr = trial_sums(theta, trials, fs, seeds, board=size, beta=0.95, max_pieces=max_pieces)
    assert isinstance(tr, TrialSums) and tr.kl.shape == tr.ratio_trace.shape == tr.ratio_sum.shape == (12, 3)
    assert tr.steps.tolist() == batch.steps.tolist() and tr.lines.tolist() == batch.lines.tolist()
    assert batch.steps.sum() > 0 and np.all(tr.kl >= 0) and np.all(np.isfinite(tr.ratio_trace))
    serial = trial_sums(theta, trials, fs, seeds, board=size, beta=0.95, max_pieces=max_pieces, parallel=False)
    np.testing.assert_array_equal(serial.kl, tr.kl)
    np.testing.assert_array_equal(serial.ratio_trace, tr.ratio_trace)
    # each candidate's column does not depend on the others
    alone = trial_sums(theta, trials[1:2], fs, seeds, board=size, beta=0.95, max_pieces=max_pieces)
    np.testing.assert_array_equal(alone.ratio_sum[:, 0], tr.ratio_sum[:, 1])
    if max_pieces:
        assert batch.truncated.any()


def test_unchanged_policy_gives_zero():
    seeds = seeds_of(10, 1)
    tr = trial_sums(DELL, np.stack([DELL, DELL]), "dellacherie", seeds, board=(6, 8), beta=0.9)
    assert tr.steps.sum() > 0 and tr.lines.sum() > 0
    for field in (tr.kl, tr.ratio_trace, tr.ratio_sum):
        assert np.all(field == 0.0)
    # bt22's last feature is the constant 1: shifting its weight leaves the policy unchanged
    W = 6
    theta = -np.abs(np.random.default_rng(0).normal(scale=0.3, size=2 * W + 2))
    shifted = theta.copy()
    shifted[-1] += 3.7
    tr = trial_sums(theta, np.stack([theta, shifted]), "bt22", seeds, board=(W, 10))
    assert np.all(tr.kl[:, 0] == 0) and np.all(tr.ratio_sum[:, 0] == 0) and np.all(tr.ratio_trace[:, 0] == 0)
    for field in (tr.kl, tr.ratio_trace, tr.ratio_sum):
        assert np.abs(field[:, 1]).max() < 1e-12
    assert (tr.n_games, tr.n_trials) == (10, 2)


@pytest.mark.parametrize("fs,beta", [("dellacherie", 0.9), ("bt22", 1.0), ("bcts", 0.8)])
def test_trial_sums_match_python_replay(fs, beta):
    W, H = 6, 10
    d = n_features(fs, W)
    rng = np.random.default_rng(3)
    theta = -np.abs(rng.normal(scale=0.4, size=d))
    if fs != "bt22":
        theta[1] = 0.8  # reward eroded cells, so that rows are cleared
    direction = rng.normal(size=(3, d))
    # a small, a moderate and a huge step (scores change by hundreds: a naive exp would overflow)
    trials = theta + np.array([1e-3, 0.2, 60.0])[:, None] * direction
    seeds = seeds_of(4, 8)
    tr = trial_sums(theta, trials, fs, seeds, board=(W, H), beta=beta)
    assert tr.lines.sum() > 0
    for i in range(4):
        ref = py_trial(theta, trials, fs, W, H, int(seeds[i]), beta)
        assert (tr.steps[i], tr.lines[i]) == (ref["steps"], ref["lines"])
        for field in ("kl", "ratio_trace", "ratio_sum"):
            got = getattr(tr, field)[i]
            want = ref[field]
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(want).max()),
                                       err_msg=f"{field} game {i}")
    assert np.all(np.isfinite(tr.kl)) and tr.kl[:, 2].min() > 1.0


def test_truncated_replay_matches_python():
    theta = np.array([-1.0, 1, -1, -1, -4, -1, -0.5, -0.5]) * 0.5
    trials = theta + 0.1 * np.random.default_rng(1).normal(size=(2, 8))
    seeds = seeds_of(2, 3)
    tr = trial_sums(theta, trials, "bcts", seeds, board=(10, 20), beta=0.99, max_pieces=60)
    for i in range(2):
        ref = py_trial(theta, trials, "bcts", 10, 20, int(seeds[i]), 0.99, max_pieces=60)
        assert (tr.steps[i], tr.lines[i]) == (ref["steps"], ref["lines"]) == (60, tr.lines[i])
        np.testing.assert_allclose(tr.ratio_trace[i], ref["ratio_trace"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(tr.kl[i], ref["kl"], rtol=1e-9)


def test_one_kernel_loop_serves_learning_and_trials():
    # learn and trials in the same compiled run: the learning sums are those of a plain learning run and the
    # trial sums those of trial_sums, so trial mode changes neither the games nor the learning arithmetic.
    W, H, fs = 6, 8, "dellacherie"
    seeds = seeds_of(6, 2)
    trials = DELL + 0.1 * np.random.default_rng(0).normal(size=(2, 6))
    batch = learning_sums(DELL, fs, seeds, board=(W, H), beta=0.9)
    tr = trial_sums(DELL, trials, fs, seeds, board=(W, H), beta=0.9)
    n, d = 6, 6
    z, y, f = np.zeros((n, d)), np.zeros((n, d)), np.zeros((n, d, d))
    out, stats = np.zeros((n, 2, K.N_TRIAL)), np.zeros((n, K.N_STATS))
    K.play_games(DELL, feature_code(fs), W, H, seeds, False, 0, True, 0.9, trials, z, y, f, out, stats)
    np.testing.assert_array_equal(z, batch.score_sums)
    np.testing.assert_array_equal(y, batch.trace_sums)
    np.testing.assert_array_equal(f, batch.fisher_sums)
    np.testing.assert_array_equal(out[:, :, K.TR_KL], tr.kl)
    np.testing.assert_array_equal(out[:, :, K.TR_RATIO_TRACE], tr.ratio_trace)
    np.testing.assert_array_equal(stats[:, K.ST_LEARN_STEPS], batch.steps)


@pytest.mark.parametrize("size", [(4, 4), (6, 6)])
def test_surrogate_and_kl_match_gradient_and_fisher_for_small_steps(size):
    # ρ_t − 1 = Δᵀψ_t + O(|Δ|²) and KL(π_θ ‖ π_θ+Δ)(s) = ½ΔᵀF(s)Δ + O(|Δ|³) hold state by state, so on the very
    # games of the batch the surrogate is gᵀΔ up to a relative O(|Δ|) and the sampled KL is ½ΔᵀGΔ up to O(|Δ|).
    seeds = seeds_of(300, 6)
    batch = learning_sums(DELL, "dellacherie", seeds, board=size)
    b = batch.return_sums.sum() / batch.steps.sum()
    g = (batch.trace_sums - b * batch.score_sums).mean(axis=0)
    G = batch.fisher_sums.sum(axis=0) / batch.steps.sum()
    unit = g / np.sqrt(g @ G @ g)  # a step along the gradient of unit metric length
    eps = np.array([1e-2, 2.5e-3])
    tr = trial_sums(DELL, DELL + eps[:, None] * unit, "dellacherie", seeds, board=size)
    assert tr.steps.tolist() == batch.steps.tolist()
    lin = eps * (g @ unit)
    quad = 0.5 * eps ** 2
    surr = tr.surrogate(b)
    kl = tr.mean_kl()
    np.testing.assert_allclose(surr, (tr.ratio_trace - b * tr.ratio_sum).mean(axis=0))
    rel_surr = np.abs(surr - lin) / np.abs(lin)
    rel_kl = np.abs(kl - quad) / quad
    assert np.all(rel_surr < 0.02) and np.all(rel_kl < 0.05), (rel_surr, rel_kl)
    # the remainders shrink with the step (first-order agreement, not a coincidence at one size)
    assert rel_surr[1] < 0.5 * rel_surr[0] and rel_kl[1] < 0.5 * rel_kl[0], (rel_surr, rel_kl)
    # a random direction as well, at a 5 % relative tolerance
    delta = np.random.default_rng(1).normal(size=6)
    delta *= 0.01 / np.sqrt(delta @ G @ delta)
    tr = trial_sums(DELL, (DELL + delta)[None], "dellacherie", seeds, board=size)
    assert abs(tr.surrogate(b)[0] - g @ delta) < 0.05 * abs(g @ delta)
    assert abs(tr.mean_kl()[0] - 0.5 * delta @ G @ delta) < 0.05 * 0.5 * delta @ G @ delta
