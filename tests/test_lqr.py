"""Exact LQR analysis against independent computations: finite differences of J, Monte-Carlo returns and score
outer products from simulated paths, the Riccati optimum, and long-horizon limits of the discounted Lyapunov forms."""

import math

import gymnasium
import numpy as np
import pytest
from helpers import central_difference

import covariant  # noqa: F401  (registers covariant/LQR-v0)
from covariant.lqr import (
    LQRProblem,
    analyze_lqr,
    best_linear_gain,
    kakade_lqr,
    lqr_gradient,
    lqr_metric,
    lqr_value,
    mushroom_lqr,
    optimal_control,
)
from covariant.lqr.env import LQREnv, LQRVectorEnv
from covariant.policies import LinearGaussianPolicy


def random_problem(seed, horizon, discount):
    rng = np.random.default_rng(seed)
    n, m = 3, 2
    A = 0.4 * rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    L = rng.standard_normal((n, n))
    return LQRProblem(A=A, B=B, Q=L @ L.T / n + 0.1 * np.eye(n), R=0.5 * np.eye(m), noise_cov=0.2 * np.eye(n),
                      start_mean=rng.standard_normal(n), start_cov=0.3 * np.eye(n), horizon=horizon,
                      discount=discount)


CASES = {"finite": (12, 1.0), "finite-discounted": (15, 0.9), "infinite": (None, 0.9)}


@pytest.fixture(params=sorted(CASES))
def problem(request):
    return random_problem(1, *CASES[request.param])


def scaled_policy():
    return LinearGaussianPolicy(3, 2, mean_scale=0.7, log_std_scale=1.3)


def some_theta(policy, seed=2):
    return 0.2 * np.random.default_rng(seed).standard_normal(policy.n_params)


def simulate(problem, policy, theta, n_paths, rng):
    """Paths by direct simulation of x' = Ax + Bu + w (independent of the library's env and analysis)."""
    n = problem.state_dim
    T = problem.horizon
    x = problem.start_mean + rng.standard_normal((n_paths, n)) @ np.linalg.cholesky(problem.start_cov).T
    W = np.linalg.cholesky(problem.noise_cov)
    xs, us, rs = [], [], []
    for _ in range(T):
        u = policy.sample(theta, x, rng)
        rs.append(-(np.einsum("ei,ij,ej->e", x, problem.Q, x) + np.einsum("ei,ij,ej->e", u, problem.R, u)))
        xs.append(x)
        us.append(u)
        x = x @ problem.A.T + u @ problem.B.T + rng.standard_normal((n_paths, n)) @ W.T
    return np.stack(xs, 1), np.stack(us, 1), np.stack(rs, 1)


def test_gradient_matches_finite_differences(problem):
    policy = scaled_policy()
    theta = some_theta(policy)
    fd = central_difference(lambda th: lqr_value(problem, policy, th), theta, h=1e-6)
    np.testing.assert_allclose(lqr_gradient(problem, policy, theta), fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_fixed_std_gradient_matches_finite_differences():
    problem = mushroom_lqr()
    policy = LinearGaussianPolicy(2, 2, learn_std=False, fixed_log_std=math.log(0.5))
    theta = np.array([-0.5, 0.1, 0.05, -0.2])
    fd = central_difference(lambda th: lqr_value(problem, policy, th), theta, h=1e-6)
    np.testing.assert_allclose(lqr_gradient(problem, policy, theta), fd, rtol=1e-6)


@pytest.mark.parametrize("case", ["finite", "finite-discounted"])
def test_value_matches_monte_carlo(case):
    problem = random_problem(3, *CASES[case])
    policy = scaled_policy()
    theta = some_theta(policy, 4)
    _, _, r = simulate(problem, policy, theta, 40_000, np.random.default_rng(0))
    returns = r @ problem.discount ** np.arange(problem.horizon)
    se = returns.std(ddof=1) / math.sqrt(returns.size)
    assert abs(returns.mean() - lqr_value(problem, policy, theta)) < 4 * se


@pytest.mark.parametrize("weighting", ["path", "discounted"])
def test_metric_matches_monte_carlo(weighting):
    """Algorithm 1: G_T = E[z zᵀ], z = Σ_t √w_t ∇log π(u_t|x_t), from 40 000 simulated paths (5 % of the scale)."""
    problem = random_problem(5, 10, 0.8)
    policy = scaled_policy()
    theta = some_theta(policy, 6)
    rng = np.random.default_rng(1)
    x, u, _ = simulate(problem, policy, theta, 40_000, rng)
    w = np.ones(10) if weighting == "path" else (1 - 0.8) * 0.8 ** np.arange(10)
    # the per-step scores (checked against finite differences of log π in test_gaussian.py)
    scores = policy.score(theta, x, u)
    z = np.einsum("t,itn->in", np.sqrt(w), scores)
    G_mc = z.T @ z / z.shape[0]
    G = lqr_metric(problem, policy, theta, weighting=weighting).to_dense()
    np.testing.assert_allclose(G_mc, G, atol=0.05 * np.abs(G).max())


def test_infinite_horizon_is_the_long_horizon_limit():
    """The Lyapunov solutions (T = ∞) against the forward/backward recursions truncated at T = 400."""
    inf = random_problem(7, None, 0.9)
    long = random_problem(7, 400, 0.9)
    policy = scaled_policy()
    theta = some_theta(policy, 8)
    a, b = analyze_lqr(inf, policy, theta), analyze_lqr(long, policy, theta)
    np.testing.assert_allclose(a.J, b.J, rtol=1e-10)
    np.testing.assert_allclose(a.gradient, b.gradient, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(a.metric.to_dense(), b.metric.to_dense(), rtol=1e-8, atol=1e-10)


def test_unstable_infinite_horizon_is_refused():
    problem = LQRProblem(A=[[1.2]], B=[[1.0]], Q=[[1.0]], R=[[1.0]], noise_cov=[[1.0]], start_mean=[0.0],
                         start_cov=[[1.0]], horizon=None, discount=0.99)
    with pytest.raises(ValueError, match="theta: the closed loop"):
        lqr_value(problem, LinearGaussianPolicy(1, 1), np.zeros(2))


def test_kakade_optimum():
    """x' = 0.7x + u + ε, cost x², x₀ ~ N(0, 1), T = 20: u = −0.7x leaves E[x_t²] = 1, so the optimum is 20."""
    gains, J = optimal_control(kakade_lqr())
    assert J == pytest.approx(-20.0, rel=1e-12)
    np.testing.assert_allclose(gains[:-1], -0.7)
    policy = LinearGaussianPolicy(1, 1)
    # the Gaussian policy approaches it as σ → 0: cost 20 + 19σ² at the optimal gain
    assert lqr_value(kakade_lqr(), policy, [-0.7, math.log(0.1)]) == pytest.approx(-(20 + 19 * 0.01), rel=1e-12)


def test_finite_riccati_optimum_beats_every_stationary_gain():
    problem = random_problem(9, 10, 0.95)
    gains, J_star = optimal_control(problem)
    policy = LinearGaussianPolicy(3, 2, learn_std=False, fixed_log_std=-30.0)  # σ ≈ 1e-13: deterministic
    # the time-varying optimum's cost by direct simulation of the means
    second = problem.start_cov + np.outer(problem.start_mean, problem.start_mean)
    cost = 0.0
    for t in range(10):
        M = problem.Q + gains[t].T @ problem.R @ gains[t]
        cost += problem.discount ** t * np.trace(M @ second)
        AG = problem.A + problem.B @ gains[t]
        second = AG @ second @ AG.T + problem.noise_cov
    assert J_star == pytest.approx(-cost, rel=1e-10)
    gain, J_lin = best_linear_gain(problem, policy)
    assert J_lin <= J_star + 1e-9
    rng = np.random.default_rng(0)
    for _ in range(5):
        other = gain + 0.01 * rng.standard_normal(gain.shape)
        assert lqr_value(problem, policy, policy.theta_from(other)) < J_lin
    np.testing.assert_allclose(lqr_gradient(problem, policy, policy.theta_from(gain)), 0.0, atol=1e-6 * abs(J_lin))


def test_infinite_riccati_matches_the_lyapunov_value():
    problem = random_problem(10, None, 0.9)
    gain, J_star = optimal_control(problem)
    policy = LinearGaussianPolicy(3, 2, learn_std=False, fixed_log_std=-30.0)
    assert lqr_value(problem, policy, policy.theta_from(gain)) == pytest.approx(J_star, rel=1e-9)
    np.testing.assert_allclose(lqr_gradient(problem, policy, policy.theta_from(gain)), 0.0, atol=1e-8 * abs(J_star))


def test_natural_gradient_is_covariant_under_the_scales():
    """Kakade's rescalings (s₁, s₂): the exact natural direction moves the controller the same way."""
    problem = kakade_lqr()
    base = LinearGaussianPolicy(1, 1)
    t0 = np.array([-0.8, -0.8])
    ref = analyze_lqr(problem, base, t0)
    for s1, s2 in ((0.1, 1.0), (10.0, 1.0), (3.0, 0.2)):
        policy = LinearGaussianPolicy(1, 1, mean_scale=s1, log_std_scale=s2)
        theta = policy.theta_from([[-0.8]], [-0.8])
        res = analyze_lqr(problem, policy, theta)
        assert res.J == pytest.approx(ref.J, rel=1e-12)
        s = np.array([s1, s2])
        np.testing.assert_allclose(s * res.natural_gradient, ref.natural_gradient, rtol=1e-10)
        np.testing.assert_allclose(res.gradient, s * ref.gradient, rtol=1e-10)


def test_mushroom_problem_matches_its_definition():
    p = mushroom_lqr()
    np.testing.assert_allclose(p.Q, np.diag([0.9, 0.1]))
    np.testing.assert_allclose(p.R, np.diag([0.1, 0.9]))
    np.testing.assert_allclose(p.A, np.eye(2))
    np.testing.assert_allclose(p.start_mean, [10.0, 10.0])
    assert (p.horizon, p.discount) == (100, 0.99)
    # deterministic dynamics, zero gain, σ → 0: x stays at 10·1, reward −(0.9 + 0.1)·100 each step
    policy = LinearGaussianPolicy(2, 2, learn_std=False, fixed_log_std=-30.0)
    assert lqr_value(p, policy, np.zeros(4)) == pytest.approx(-100.0 * sum(0.99 ** t for t in range(100)))


@pytest.mark.parametrize("field, kwargs, match", [
    ("A", {"A": [[1.0, 0.0]]}, "A: must be square"),
    ("B", {"B": [[1.0], [1.0]]}, "B: expected 1 rows"),
    ("Q", {"Q": [[-1.0]]}, "Q: must be positive semi-definite"),
    ("noise", {"noise_cov": [[float("nan")]]}, "noise_cov: contains non-finite"),
    ("horizon", {"horizon": 0}, "horizon"),
    ("discount", {"discount": 1.5}, "discount"),
    ("infinite", {"horizon": None, "discount": 1.0}, "discount: an infinite horizon"),
    ("start", {"start_mean": [0.0, 1.0]}, "start_mean"),
])
def test_bad_problems(field, kwargs, match):
    base = dict(A=[[0.7]], B=[[1.0]], Q=[[1.0]], R=[[0.0]], noise_cov=[[1.0]], start_mean=[0.0],
                start_cov=[[1.0]], horizon=20, discount=1.0)
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        LQRProblem(**base)


def test_policy_size_is_checked():
    with pytest.raises(ValueError, match="policy: expected features"):
        lqr_value(kakade_lqr(), LinearGaussianPolicy(2, 1), np.zeros(3))


# ------------------------------------------------------------------------------------------------ environments

def test_registered_env_is_kakades_problem():
    env = gymnasium.make("covariant/LQR-v0", disable_env_checker=True)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (1,)
    total, steps, done = 0.0, 0, False
    while not done:
        x = obs.copy()
        obs, r, term, trunc, _ = env.step(np.array([0.0]))
        assert r == pytest.approx(-float(x[0] ** 2))
        total += r
        steps += 1
        done = term or trunc
        assert not term
    assert steps == 20
    env.close()


def test_env_returns_match_the_exact_value():
    """LQREnv and LQRVectorEnv simulate the problem: mean return over many episodes ≈ exact J (4 s.e.)."""
    problem = random_problem(11, 8, 0.95)
    policy = scaled_policy()
    theta = some_theta(policy, 12)
    exact = lqr_value(problem, policy, theta)
    rng = np.random.default_rng(2)
    venv = LQRVectorEnv(20_000, problem)
    obs, _ = venv.reset(seed=5)
    returns = np.zeros(20_000)
    for t in range(8):
        obs, r, term, trunc, _ = venv.step(policy.sample(theta, obs, rng))
        returns += 0.95 ** t * r
        assert not term.any() and trunc.all() == (t == 7)
    se = returns.std(ddof=1) / math.sqrt(returns.size)
    assert abs(returns.mean() - exact) < 4 * se
    env = LQREnv(problem)
    single = []
    for ep in range(2000):
        obs, _ = env.reset(seed=ep)
        total, t, done = 0.0, 0, False
        while not done:
            obs, r, _, done, _ = env.step(policy.sample(theta, obs, rng))
            total += 0.95 ** t * r
            t += 1
        single.append(total)
    single = np.array(single)
    assert abs(single.mean() - exact) < 4 * single.std(ddof=1) / math.sqrt(single.size)


def test_vector_env_autoresets_on_the_next_step():
    """NEXT_STEP (the default): the step after a truncation resets the copy — action ignored, reward 0 — into a
    new episode (another start state than the first episode's), which then runs its own horizon."""
    venv = LQRVectorEnv(3, kakade_lqr(horizon=2))
    first, _ = venv.reset(seed=0)
    venv.step(np.zeros((3, 1)))
    _, _, _, trunc, _ = venv.step(np.zeros((3, 1)))
    assert trunc.all()
    obs, r, _, trunc, _ = venv.step(np.full((3, 1), 100.0))  # the reset step: action ignored, reward 0
    np.testing.assert_array_equal(r, 0.0)
    assert not trunc.any()
    assert np.all(obs != first) and np.all(np.abs(obs) < 10)  # a fresh start, not 100 pushed through B
    _, r, _, trunc, _ = venv.step(np.zeros((3, 1)))
    np.testing.assert_allclose(r, -obs[:, 0] ** 2)
    assert not trunc.any()
    _, _, _, trunc, _ = venv.step(np.zeros((3, 1)))
    assert trunc.all()


def run_copies(venv, actions):
    """Step ``venv`` with the per-step actions (T, num_envs, m); the observations and rewards (T, num_envs, …)."""
    obs, rewards = [], []
    for u in actions:
        o, r, term, _, _ = venv.step(u)
        assert not term.any()
        obs.append(o)
        rewards.append(r)
    return np.stack(obs), np.stack(rewards)


def test_vector_env_copies_depend_only_on_their_seeds():
    """Autoreset disabled: a copy's episode (start state and noise) is a function of its seed alone — the same
    trajectory for the same seed and actions whatever the other copies are seeded with or do, and a copy reset
    alone through reset_mask starts the episode a fresh copy with that seed would, the others carrying on."""
    from gymnasium.vector import AutoresetMode

    problem = random_problem(13, 6, 1.0)
    rng = np.random.default_rng(3)
    acts = rng.standard_normal((6, 3, 2))
    a = LQRVectorEnv(3, problem, autoreset_mode=AutoresetMode.DISABLED)
    b = LQRVectorEnv(2, problem, autoreset_mode=AutoresetMode.DISABLED)
    obs_a, _ = a.reset(seed=[10, 20, 30])
    obs_b, _ = b.reset(seed=[20, 99])
    np.testing.assert_array_equal(obs_a[1], obs_b[0])
    assert not np.array_equal(obs_a[0], obs_a[1])
    other = rng.standard_normal((6, 2, 2))
    other[:, 0] = acts[:, 1]  # copy 1 of a and copy 0 of b get the same actions, the rest differ
    xa, ra = run_copies(a, acts)
    xb, rb = run_copies(b, other)
    np.testing.assert_array_equal(xa[:, 1], xb[:, 0])
    np.testing.assert_array_equal(ra[:, 1], rb[:, 0])
    # the trajectory follows x' = Ax + Bu + w with the copy's own noise w: recover w, then replay it with other
    # actions in a single copy with the same seed — the same noise, so x' − Ax − Bu is unchanged
    x0 = obs_a[1]
    states = np.vstack([x0[None], xa[:, 1]])
    noise = states[1:] - states[:-1] @ problem.A.T - acts[:, 1] @ problem.B.T
    single = LQRVectorEnv(1, problem, autoreset_mode=AutoresetMode.DISABLED)
    s0, _ = single.reset(seed=[20])
    np.testing.assert_array_equal(s0[0], x0)
    new_acts = rng.standard_normal((6, 1, 2))
    xs, _ = run_copies(single, new_acts)
    states = np.vstack([s0, xs[:, 0]])
    np.testing.assert_allclose(states[1:] - states[:-1] @ problem.A.T - new_acts[:, 0] @ problem.B.T, noise,
                               rtol=1e-9, atol=1e-12)
    # reset copy 0 of a alone (the None seeds of the copies left alone are ignored); copies 1 and 2 carry on
    c = LQRVectorEnv(3, problem, autoreset_mode=AutoresetMode.DISABLED)
    c.reset(seed=[10, 20, 30])
    run_copies(c, acts[:3])
    obs_c, _ = c.reset(seed=[77, None, None], options={"reset_mask": np.array([True, False, False])})
    np.testing.assert_array_equal(obs_c[1:], xa[2, 1:])
    fresh = LQRVectorEnv(1, problem, autoreset_mode=AutoresetMode.DISABLED)
    f0, _ = fresh.reset(seed=[77])
    np.testing.assert_array_equal(obs_c[0], f0[0])
    rest = np.concatenate([acts[3:], acts[:3]])  # steps 3..5 of the old copies, then 3 more
    xc, rc = run_copies(c, rest)
    np.testing.assert_array_equal(xc[:3, 1:], xa[3:, 1:])
    xf, rf = run_copies(fresh, rest[:, :1])
    np.testing.assert_array_equal(xc[:, 0], xf[:, 0])
    np.testing.assert_array_equal(rc[:, 0], rf[:, 0])


def test_vector_env_without_autoreset_runs_on_past_the_horizon():
    from gymnasium.vector import AutoresetMode

    venv = LQRVectorEnv(2, kakade_lqr(horizon=2), autoreset_mode=AutoresetMode.DISABLED)
    obs, _ = venv.reset(seed=4)
    for _ in range(2):
        obs, _, _, trunc, _ = venv.step(np.zeros((2, 1)))
    assert trunc.all()
    nxt, r, _, trunc, _ = venv.step(np.zeros((2, 1)))  # no reset: the step is a real one
    np.testing.assert_allclose(r, -obs[:, 0] ** 2)
    assert trunc.all()
    with pytest.raises(ValueError, match="reset_mask: expected shape"):
        venv.reset(seed=0, options={"reset_mask": np.array([True])})
    with pytest.raises(ValueError, match="seed: expected 2 seeds"):
        venv.reset(seed=[1, 2, 3])


# ------------------------------------------------------------------------------------------------ exact oracle

def test_oracle_evidence_is_the_exact_analysis(problem):
    from covariant.exact.oracles import LQROracle

    policy = scaled_policy()
    theta = some_theta(policy, 14)
    ev = LQROracle(problem).evidence(policy, theta, 0)
    ref = analyze_lqr(problem, policy, theta)
    assert ev.J == ref.J and ev.J_stderr is None and not ev.cheap_trial
    np.testing.assert_array_equal(ev.gradient, ref.gradient)
    np.testing.assert_array_equal(ev.metric.to_dense(), ref.metric.to_dense())
    np.testing.assert_array_equal(ev.critic("enac").natural, ref.natural_gradient)


def test_oracle_trial_kl_is_the_quadratic_form_for_small_steps(problem):
    """§3: the path KL of θ → θ + εd has second-order term ½ε²dᵀGd (the metric of the same weighting); the
    error is O(ε³), so ε = 10⁻³ agrees to 10⁻² relative and 10× smaller steps agree 10× better."""
    from covariant.exact.oracles import LQROracle

    policy = scaled_policy()
    theta = some_theta(policy, 15)
    ev = LQROracle(problem).evidence(policy, theta, 0)
    G = ev.metric.to_dense()
    d = np.random.default_rng(16).standard_normal(policy.n_params)
    errors = []
    for eps in (1e-2, 1e-3):
        quad = 0.5 * eps ** 2 * d @ G @ d
        kl = ev.trial(eps * d).kl
        errors.append(abs(kl - quad) / quad)
    assert errors[1] < 1e-2 and errors[1] < errors[0] / 5


def test_oracle_trial_kl_matches_monte_carlo():
    """The exact path KL Σ_t E_{x_t~θ}[KL(π_θ(·|x_t) ‖ π_θ'(·|x_t))] (finite horizon, w_t = 1) against its average
    over simulated states, for a step that is not small (4 s.e.)."""
    from covariant.exact.oracles import LQROracle

    problem = random_problem(17, 10, 1.0)
    policy = scaled_policy()
    theta = some_theta(policy, 18)
    new = theta + 0.3 * np.random.default_rng(19).standard_normal(policy.n_params)
    x, _, _ = simulate(problem, policy, theta, 20_000, np.random.default_rng(20))
    per_path = policy.kl(theta, new, x).sum(axis=1)
    kl = LQROracle(problem).evidence(policy, theta, 0).trial(new - theta).kl
    assert abs(per_path.mean() - kl) < 4 * per_path.std(ddof=1) / math.sqrt(per_path.size)


def test_oracle_surrogate_is_the_exact_change_of_J(problem):
    """The oracle's surrogate is J(θ + Δ) − J(θ) exactly (to first order gᵀΔ); an unstable step reports −∞
    with an infinite KL, and evidence at an unstable θ ends the run."""
    from covariant.exact.oracles import LQROracle
    from covariant.loop import Diverged

    policy = scaled_policy()
    theta = some_theta(policy, 21)
    oracle = LQROracle(problem)
    ev = oracle.evidence(policy, theta, 0)
    d = np.random.default_rng(22).standard_normal(policy.n_params)
    for delta in (0.3 * d, 1e-5 * d):
        gain = ev.trial(delta).surrogate_improvement
        assert gain == pytest.approx(lqr_value(problem, policy, theta + delta) - lqr_value(problem, policy, theta),
                                     rel=1e-9, abs=1e-12 * abs(ev.J))
    first = ev.trial(1e-5 * d).surrogate_improvement
    assert first == pytest.approx(1e-5 * ev.gradient @ d, rel=1e-3)
    if problem.horizon is None:  # a gain that makes the closed loop unstable
        gain = policy.gain(theta).copy()
        big = policy.theta_from(gain + 50.0, policy.log_std(theta))
        outcome = ev.trial(big - theta)
        assert outcome.kl == math.inf and outcome.surrogate_improvement == -math.inf
        with pytest.raises(Diverged, match="diverged"):
            oracle.evidence(policy, big, 1)
