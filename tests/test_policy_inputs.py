"""``policy-inputs normalised``: an mlp policy's steps taken in the coordinates θ̃ of its network on standardised
inputs (covariant.policies.neural.FirstLayerCoordinates, covariant.metric.PulledBackMetric,
covariant.loop.in_coordinates). Checked against independent computations: the network evaluated on (x − m)/s, a
finite-difference chain rule, the metric of the network on standardised rows, the undamped step's invariance, and a
whole run against the same run on ``identity:std`` features (the network given the standardised rows themselves)."""

import numpy as np
import pytest

pytest.importorskip("torch")

from covariant.cli import main  # noqa: E402
from covariant.loop import SampledSource, run  # noqa: E402
from covariant.metric import DenseMetric, PulledBackMetric, symmetric_pinv_solve  # noqa: E402
from covariant.policies.neural import make_mlp_policy  # noqa: E402
from covariant.problems import build_run  # noqa: E402
from covariant.solvers import solve  # noqa: E402
from covariant.training import settings_from, train  # noqa: E402
from covariant.value import INPUT_VARIANCE_FLOOR, merge_moments  # noqa: E402
from history_records import assert_ray_matches, assert_resume_matches  # noqa: E402

PENDULUM = dict(env="Pendulum-v1", policy="mlp:8", horizon=40, episodes=3, num_envs=3, seed=3, damping=0.1,
                step="backtracking:0.1", metric_scale="step", tol=1e-10)


def _network(k=3, hidden=(6, 5), seed=2):
    rng = np.random.default_rng(seed)
    policy, theta = make_mlp_policy(k, False, 2, hidden, seed=seed)
    theta = theta + 0.3 * rng.standard_normal(theta.size)  # away from the initialization's zero biases
    mean, std = rng.normal(size=k) * 3.0, rng.uniform(0.05, 4.0, size=k)
    x = rng.standard_normal((60, k)) * std + mean
    return policy, theta, policy.input_coordinates(mean, std), mean, std, x, rng


def _dense(coordinates):
    eye = np.eye(coordinates.dim)
    return np.column_stack([coordinates.forward(eye[:, j]) for j in range(coordinates.dim)])


def test_the_coordinates_map_the_network_on_standardised_inputs_to_the_same_network_on_raw_ones():
    policy, theta_t, A, mean, std, x, rng = _network()
    a = rng.standard_normal((x.shape[0], 2))
    np.testing.assert_allclose(policy.log_prob(A.forward(theta_t), x, a),
                               policy.log_prob(theta_t, (x - mean) / std, a), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(A.inverse(A.forward(theta_t)), theta_t, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(A.forward(A.inverse(theta_t)), theta_t, rtol=1e-12, atol=1e-12)
    # only the first layer moves: the other layers and log σ are their own coordinates
    moved = np.flatnonzero(_dense(A) - np.eye(A.dim))
    assert moved.size and np.all(np.unique(moved // A.dim) < 3 * 6 + 6)


def test_the_adjoint_is_the_chain_rule_by_finite_differences():
    policy, theta_t, A, _, _, x, rng = _network()
    a = rng.standard_normal((x.shape[0], 2))

    def f(eta):  # J of the raw network at θ = Aη
        return float(policy.log_prob(A.forward(eta), x, a).sum())

    g_eta = A.adjoint(policy.score(A.forward(theta_t), x, a).sum(axis=0))
    h = 1e-6
    for _ in range(5):
        v = rng.standard_normal(theta_t.size)
        fd = (f(theta_t + h * v) - f(theta_t - h * v)) / (2 * h)
        assert g_eta @ v == pytest.approx(fd, rel=1e-6, abs=1e-6)
    u, v = rng.standard_normal((2, theta_t.size))
    assert u @ A.forward(v) == pytest.approx(A.adjoint(u) @ v, rel=1e-12)


def test_the_pulled_back_metric_is_the_metric_of_the_network_on_standardised_rows():
    policy, theta_t, A, mean, std, x, rng = _network()
    weights = rng.uniform(0.5, 1.5, x.shape[0])
    pulled = PulledBackMetric(policy.fisher_metric(A.forward(theta_t), x, weights), A)
    own = policy.fisher_metric(theta_t, (x - mean) / std, weights).to_dense()
    np.testing.assert_allclose(pulled.to_dense(), own, rtol=1e-9, atol=1e-9 * np.abs(own).max())
    np.testing.assert_allclose(pulled.scaled(2.5).to_dense(), 2.5 * own, rtol=1e-9, atol=1e-9 * np.abs(own).max())
    congruent = DenseMetric(policy.fisher_metric(A.forward(theta_t), x, weights).to_dense()).congruent(_dense(A))
    np.testing.assert_allclose(pulled.to_dense(), congruent.to_dense(), rtol=1e-9, atol=1e-9 * np.abs(own).max())
    v = rng.standard_normal(A.dim)
    assert pulled.quadratic(v) == pytest.approx(v @ own @ v, rel=1e-9)
    assert pulled.matrix_free
    # a damped CG solve in θ̃ is the standardised network's own damped solve
    g = rng.standard_normal(A.dim)
    mine = solve(pulled, g, method="cg", damping=0.1, tol=1e-12).x
    np.testing.assert_allclose(mine, np.linalg.solve(own + 0.1 * np.eye(A.dim), g), rtol=1e-7, atol=1e-9)


def test_an_undamped_natural_step_is_the_same_in_either_coordinates():
    """A(AᵀGA)⁻¹Aᵀg = G⁻¹g for invertible G (§2.1): only the damping and CG's iterates see the
    coordinates."""
    policy, theta_t, A, _, _, x, rng = _network(k=2, hidden=(4,))
    theta = A.forward(theta_t)
    G = policy.fisher_metric(theta, np.repeat(x, 4, axis=0), np.ones(4 * x.shape[0])).to_dense()
    assert np.linalg.matrix_rank(G) == A.dim
    g = G @ rng.standard_normal(A.dim)
    M = _dense(A)
    step = M @ symmetric_pinv_solve(M.T @ G @ M, M.T @ g)
    np.testing.assert_allclose(step, symmetric_pinv_solve(G, g), rtol=1e-6, atol=1e-6 * np.abs(step).max())
    damped = M @ symmetric_pinv_solve(M.T @ G @ M, M.T @ g, damping=0.1)
    assert not np.allclose(damped, symmetric_pinv_solve(G, g, damping=0.1), rtol=1e-3)


def _fixed_moments(source, count=10**12):
    """The source's moments scaled to ``count`` rows (so a batch hardly moves them) with m2 chosen so that the
    standardising deviation is the pilot's own, without the variance floor."""
    n, mean, m2 = source.input_moments
    std = np.sqrt(m2 / n)
    return count, mean, (std ** 2 - INPUT_VARIANCE_FLOOR) * count, std


def test_a_run_steps_as_the_same_network_given_the_standardised_rows_themselves():
    """policy-inputs normalised with moments too heavy for a batch to move, against the run on identity:std
    features with the same pilot and initialization: the same batches, and θ = Aθ̃ after every step."""
    ours = build_run(settings_from(dict(PENDULUM, policy_inputs="normalised")))
    theirs = build_run(settings_from(dict(PENDULUM, features="identity:std")))
    count, mean, m2, std = _fixed_moments(ours.source)
    np.testing.assert_allclose(theirs.extra["features"].centres, mean, rtol=1e-12)
    np.testing.assert_allclose(theirs.extra["features"].scales, std, rtol=1e-12)
    ours.source.input_moments = (count, mean, m2)
    A0 = ours.policy.input_coordinates(*ours.source.input_scale())
    theta0 = A0.forward(theirs.theta0)
    mine = run(ours.source, ours.policy, theta0, ours.update, 3, seed=3)
    reference = run(theirs.source, theirs.policy, theirs.theta0, theirs.update, 3, seed=3)
    A = ours.policy.input_coordinates(*ours.source.input_scale())
    np.testing.assert_allclose(mine.theta, A.forward(reference.theta), rtol=1e-6, atol=1e-8)
    assert not np.allclose(mine.theta, theirs.theta0)
    for a, b in zip(mine.history, reference.history):
        assert a["accepted"] and b["accepted"]
        for key in ("J", "kl", "natural_sq", "step_metric_length", "steps"):
            assert a[key] == pytest.approx(b[key], rel=1e-6), key
    ours.close(), theirs.close()


def test_the_moments_merge_every_batch_from_the_pilot():
    parts = build_run(settings_from(dict(PENDULUM, policy_inputs="normalised")))
    start = parts.source.input_moments
    assert start[0] == 2000
    # θ₀: the initialization on standardised inputs
    raw = build_run(settings_from(PENDULUM))
    np.testing.assert_allclose(parts.theta0, parts.policy.input_coordinates(*parts.source.input_scale())
                               .forward(raw.theta0), rtol=1e-12)
    run(parts.source, parts.policy, parts.theta0, parts.update, 1, seed=3)
    batch = parts.source.sampler.sample(parts.policy, parts.theta0, 3, _key(3, 0))
    want = merge_moments(*start, batch.observations[batch.mask])
    assert parts.source.input_moments[0] == want[0] == 2000 + batch.n_steps
    np.testing.assert_allclose(parts.source.input_moments[1], want[1], rtol=1e-12)
    np.testing.assert_allclose(parts.source.input_moments[2], want[2], rtol=1e-12)
    parts.close(), raw.close()


def _key(seed, iteration):
    from covariant.samplers.streams import StreamKey
    return StreamKey.for_iteration(seed, iteration)


def test_a_run_with_normalised_policy_inputs_resumes_bit_identical(tmp_path):
    options = dict(PENDULUM, iterations=3, policy_inputs="normalised")
    local = train(**options)
    assert not np.allclose(local.theta, train(**dict(PENDULUM, iterations=3)).theta)
    assert_resume_matches(options, local, tmp_path / "run")


def test_a_run_with_normalised_policy_inputs_gives_the_same_numbers_on_ray_workers():
    """The moments are the driver's (the source's); the workers sample θ as they do for any run. Pendulum's Gaussian
    network on two workers of three episodes (copies 2 and 1) is the local run of three copies to the bit: a row's
    draw does not depend on the rows computed with it (``MLP.array_forward``)."""
    pytest.importorskip("ray")
    options = dict(PENDULUM, iterations=3, policy_inputs="normalised")
    assert_ray_matches(options, train(**options))


def test_the_agent_saves_the_moments_beside_the_network(tmp_path):
    from covariant.agent import Agent
    options = {k: v for k, v in PENDULUM.items() if k not in ("env", "policy", "seed")}
    agent = Agent("Pendulum-v1", policy="mlp:8", seed=3, policy_inputs="normalised", **options).learn(200)
    loaded = Agent.load(agent.save(tmp_path / "agent"))
    for mine, theirs in zip(loaded._parts.source.input_moments, agent._parts.source.input_moments):
        np.testing.assert_array_equal(mine, theirs)
    assert loaded._parts.source.input_moments[0] > 2000
    obs = np.array([[0.5, -0.8, 1.0]])
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0])


def test_a_checkpoint_without_the_moments_is_refused():
    parts = build_run(settings_from(dict(PENDULUM, policy_inputs="normalised")))
    with pytest.raises(ValueError, match="no policy input moments"):
        parts.source.load_state_arrays({})
    with pytest.raises(ValueError, match="policy_inputs.moments has shape"):
        parts.source.load_state_arrays({"policy_inputs.moments": np.zeros(4)})
    raw = build_run(settings_from(PENDULUM))
    with pytest.raises(ValueError, match="this run has none"):
        raw.source.load_state_arrays(parts.source.state_arrays())
    with pytest.raises(ValueError, match="count must be an integer >= 1"):
        SampledSource(parts.source.sampler, parts.source.reduction, 3, 0, input_moments=(0, np.zeros(3), np.zeros(3)))
    parts.close(), raw.close()


@pytest.mark.parametrize("extra, message", [
    (["--policy", "linear"], "policy-inputs: 'normalised' standardises an mlp policy's first layer"),
    (["--policy", "mlp:4", "--features", "polynomial:2"], "needs features 'identity' without bias"),
    (["--policy", "mlp:4", "--bias"], "needs features 'identity' without bias, got 'identity' with bias"),
    (["--policy", "mlp:4", "--method", "enac"], "method 'enac' gives its direction in the policy's own"),
    (["--policy", "mlp:4", "--metric", "algorithm1", "--gather", "statistics"], "reads each batch's observations"),
    (["--policy", "mlp:4", "--policy-inputs", "whitened"], "policy-inputs"),
])
def test_cli_errors(tmp_path, capsys, extra, message):
    argv = ["train", "--env", "Pendulum-v1", "--policy-inputs", "normalised", *extra, "--iterations", "1",
            "--episodes", "2", "--out", str(tmp_path / "x")]
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()
