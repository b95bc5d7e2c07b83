"""Neural policies through the one loop: ``covariant train --env ID --policy mlp:H1,H2`` with the grammar's directions,
step rules, metrics, gathers, Ray and resume; the network saved as npz + JSON; one-line errors."""

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from covariant.cli import main  # noqa: E402
from covariant.policies.neural import TorchPolicy, load_policy  # noqa: E402
from covariant.training import train  # noqa: E402
from history_records import assert_resume_matches, comparable  # noqa: E402

CARTPOLE = dict(env="CartPole-v1", policy="mlp:8,8", horizon=30, episodes=4, num_envs=2, seed=5)
SIZES = {"constant": 0.05, "metric-length": 0.1, "backtracking": 0.1}


@pytest.mark.parametrize("rule", sorted(SIZES))
@pytest.mark.parametrize("method", ["vanilla", "natural", "enac"])
def test_every_direction_and_step_rule_trains_an_mlp(method, rule):
    options = dict(CARTPOLE, method=method, step=f"{rule}:{SIZES[rule]}", iterations=2, metric="algorithm1")
    result = train(**options)
    assert isinstance(result.parts.policy, TorchPolicy) and result.theta.size == 4 * 8 + 8 + 8 * 8 + 8 + 8 * 2 + 2
    assert all(np.isfinite(h["J"]) for h in result.history)
    assert any(h["accepted"] for h in result.history), [h["reason"] for h in result.history]
    assert not np.array_equal(result.theta, train(**{**options, "iterations": 0}).theta)
    if method == "natural":
        assert all(h["solver"] == "woodbury" and h["solver_converged"] for h in result.history)
    again = train(**options)
    assert again.theta.tobytes() == result.theta.tobytes()  # the same seed, the same run


def test_the_per_step_metric_is_solved_by_cg_and_recorded():
    result = train(**CARTPOLE, iterations=2, damping=0.1, tol=1e-8)
    for h in result.history:
        assert h["solver"] == "cg" and h["solver_converged"] and h["solver_residual"] <= 1e-7
        assert h["solver_iterations"] >= 1
    short = train(**CARTPOLE, iterations=1, damping=1e-3, max_iter=1)
    undamped = train(**CARTPOLE, iterations=1, solver="cg", max_iter=3, relative_damping=0.0)  # runs, says it failed
    assert not undamped.history[0]["solver_converged"] and undamped.history[0]["solver_iterations"] == 3
    assert not short.history[0]["solver_converged"] and not short.history[0]["accepted"]
    assert "solver cg: CG did not converge in 1 iterations" in short.history[0]["reason"]


def test_ray_and_resume_give_the_local_numbers(tmp_path):
    ray = pytest.importorskip("ray")
    options = dict(CARTPOLE, iterations=3, metric="algorithm1", step="backtracking:0.1")
    local = train(**options)
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        remote = train(**options, backend="ray", workers=2, gather="paths")
        assert remote.theta.tobytes() == local.theta.tobytes()
        assert comparable(remote.history) == comparable(local.history)
        # per-path statistics (Algorithm 1's rows add up over workers) with a constant baseline
        sums = dict(options, baseline="constant")
        assert train(**sums, backend="ray", workers=2, gather="statistics").theta.tobytes() == \
            train(**sums).theta.tobytes()
        # a Gaussian network with the MuJoCo recipe's parts: a learned V, batches in steps, the bootstrap at the time
        # limit, steps on running-standardised inputs and truncated CG
        recipe = dict(env="Pendulum-v1", policy="mlp:8", num_envs=2, seed=3, iterations=3, metric="per-step",
                      metric_scale="step", damping=0.1, tol=1e-3, step="backtracking:0.1", baseline="value",
                      value_function="mlp:8", batch_steps=300, truncation="bootstrap", centre_advantages=True,
                      policy_inputs="normalised", max_iter=5, cg_truncated=True, max_kl=0.01, shrink=0.8)
        gaussian = train(**recipe)
        assert train(**recipe, backend="ray", workers=2).theta.tobytes() == gaussian.theta.tobytes()
    finally:
        ray.shutdown()
    out = tmp_path / "run"

    assert_resume_matches(options, local, out)


def test_cli_cartpole_writes_the_network_and_reproduces_from_config(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--env", "CartPole-v1", "--policy", "mlp:16", "--activation", "relu", "--iterations", "2",
            "--episodes", "4", "--num-envs", "2", "--metric", "algorithm1", "--eval-episodes", "2", "--out", str(out)]
    assert main(args + ["--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert {"policy", "policy_arrays"} <= set(first["files"])
    policy, theta = load_policy(out)
    assert theta.tolist() == first["theta"] and policy.spec()["module"]["activation"] == "relu"
    config = (out / "config.toml").read_text()
    assert 'policy = "mlp:16"' in config and 'activation = "relu"' in config
    again = tmp_path / "again"
    assert main(["train", "--config", str(out / "config.toml"), "--out", str(again), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["theta"] == first["theta"]
    # a saved network starts a new run
    onward = tmp_path / "onward"
    assert main(args[:-2] + ["--theta", str(out / "policy.json"), "--iterations", "0", "--out", str(onward),
                             "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["theta"] == first["theta"]


def test_cli_pendulum_gaussian_mlp(tmp_path, capsys):
    out = tmp_path / "pendulum"
    assert main(["train", "--env", "Pendulum-v1", "--policy", "mlp:8", "--horizon", "20", "--iterations", "2",
                 "--episodes", "3", "--num-envs", "3", "--damping", "0.1", "--tol", "1e-8", "--init-log-std", "-0.5",
                 "--out", str(out), "--json"]) == 0
    final = json.loads(capsys.readouterr().out)["final"]
    assert final["solver"] == "cg" and final["solver_converged"]
    policy, theta = load_policy(out)
    assert policy.spec()["head"] == "gaussian" and policy.n_params == 3 * 8 + 8 + 8 + 1 + 1
    assert json.loads((out / "policy.json").read_text())["init_log_std"] == -0.5


def test_a_gaussian_network_run_is_the_same_for_any_number_of_copies():
    """The copies stepped together (num-envs) do not change a run's episodes: with a Gaussian network head the
    draws are computed row by row to the same bits for 1, 2 and 3 copies (``MLP.array_forward``), so the estimates,
    the steps and θ repeat to the bit."""
    options = dict(env="Pendulum-v1", policy="mlp:16", horizon=30, episodes=3, seed=7, iterations=2,
                   step="backtracking:0.05")
    runs = [train(**options, num_envs=E) for E in (1, 2, 3)]
    for run in runs[1:]:
        assert run.theta.tobytes() == runs[0].theta.tobytes()
        assert comparable(run.history) == comparable(runs[0].history)


def test_a_float32_run_follows_the_float64_run_and_repeats_itself(tmp_path):
    """``network-dtype float32`` (policy and V): the first iteration — the same episodes, since the actions differ
    from float64's only by rounding — gives the float64 run's estimate and gradient to float32's precision; CG meets
    its float32 default tolerance; the same seed repeats the run to the bit; the saved network says float32, and its
    θ starts a float64 run."""
    options = dict(env="Pendulum-v1", policy="mlp:16,16", horizon=40, episodes=4, num_envs=2, seed=3,
                   baseline="value", value_function="mlp:16", gae_lambda=0.95, truncation="bootstrap",
                   step="backtracking:0.05", iterations=2)
    f64 = train(**options)
    f32 = train(**options, network_dtype="float32")
    first64, first32 = f64.history[0], f32.history[0]
    assert first32["J"] == pytest.approx(first64["J"], rel=1e-5)
    assert first32["grad_norm"] == pytest.approx(first64["grad_norm"], rel=1e-3)
    assert all(h["solver"] == "cg" and h["solver_converged"] and h["solver_residual"] <= 1e-3 for h in f32.history)
    assert all(h["accepted"] for h in f32.history), [h["reason"] for h in f32.history]
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in options.items()]
    assert main(["train", *flags, "--network-dtype", "float32", "--out", str(tmp_path / "f32")]) == 0
    history = [json.loads(line) for line in (tmp_path / "f32" / "history.jsonl").read_text().splitlines()]
    assert comparable(history) == comparable(f32.history)  # the same seed, the same run
    saved, theta = load_policy(tmp_path / "f32")
    assert saved.dtype == "float32" and theta.tobytes() == f32.theta.tobytes()
    onward = train(**{**options, "iterations": 0}, theta=str(tmp_path / "f32"))
    assert onward.parts.policy.dtype == "float64" and onward.theta.tobytes() == f32.theta.tobytes()


@pytest.mark.parametrize("extra,message", [
    (["--network-dtype", "float32"], "network-dtype: 'float32' sets the type of an mlp policy or value function; this "
     "run has neither"),
    (["--policy", "mlp:8", "--network-dtype", "float32", "--tol", "1e-8"], "tol: 1e-08 is below what CG reaches "
     "with float32 products"),
    (["--policy", "mlp:8", "--network-dtype", "float16"], "network-dtype"),
    (["--policy", "cnn:3"], "policy: unknown 'cnn:3'"),
    (["--policy", "mlp:8,0"], "policy: expected mlp:H1,H2,..."),
    (["--policy", "mlp:8", "--scale", "2"], "scale: scales the linear policy's parameters"),
    (["--policy", "mlp:8", "--gather", "statistics"], "metric: the per-step metric of 'mlp:8' is matrix-free"),
    (["--policy", "mlp:8", "--theta", "1,2", "--damping", "0.1"], "theta: expected 58 finite values"),
    (["--policy", "mlp:8", "--activation", "swish"], "activation"),
])
def test_cli_errors(tmp_path, capsys, extra, message):
    rc = main(["train", "--env", "CartPole-v1", *extra, "--iterations", "1", "--episodes", "2",
               "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_a_bad_policy_spec_is_reported_before_torch_is_imported():
    """The ``policy`` spec is read without torch (covariant.config.parse_model_spec), so a typo costs no torch import;
    checked in a fresh interpreter, where nothing has imported torch yet."""
    import subprocess
    import sys
    code = ("import sys\nfrom covariant.training import train\ntry:\n    train(env='CartPole-v1', policy='mlp:8,x', "
            "iterations=1)\nexcept ValueError as exc:\n    print(exc)\nprint('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert out == ["policy: expected mlp:H1,H2,... with widths >= 1 (e.g. mlp:64,64), got 'mlp:8,x'", "False"]


def test_undamped_cg_stalls_on_a_networks_per_step_metric_and_the_relative_damping_mends_it():
    """Why the default is ρ = 1e-4 (covariant.problems.NETWORK_RELATIVE_DAMPING): g lies in the range of the
    per-step metric (checked against a dense eigendecomposition), but the metric's spectrum spans many decades, so
    undamped CG stops far from tol; with δ = ρ·λ_max it converges to tol 1e-10 in a few dozen products, and the
    solved system is the dense (G + δI)⁻¹g."""
    from covariant.solvers import largest_eigenvalue, solve
    parts = train(env="CartPole-v1", policy="mlp:16,16", episodes=10, seed=0, iterations=0).parts
    ev = parts.source.evidence(parts.policy, parts.theta0, 0)
    G, g = ev.metric, ev.gradient
    dense = G.to_dense()
    w, V = np.linalg.eigh((dense + dense.T) / 2)
    null = w <= 1e-9 * w[-1]
    assert np.linalg.norm(V[:, null].T @ g) <= 1e-4 * np.linalg.norm(g)  # g (nearly) in the range of G
    assert w[~null].min() / w[-1] < 1e-8  # ... whose nonzero spectrum spans more than eight decades
    stalled = solve(G, g, method="cg", tol=1e-10)
    assert not stalled.converged and stalled.iterations == 1000 and stalled.residual > 1e-5
    lam = largest_eigenvalue(G, start=g)
    assert lam == pytest.approx(w[-1], rel=1e-3)
    damped = solve(G, g, method="cg", tol=1e-10, damping=1e-4 * lam)
    assert damped.converged and damped.iterations <= 60 and damped.damping == 1e-4 * lam
    exact = V @ ((V.T @ g) / (w + 1e-4 * lam))
    assert np.allclose(damped.x, exact, rtol=1e-6, atol=1e-8 * np.linalg.norm(exact))


def test_the_default_settings_train_an_mlp_on_cartpole_and_it_learns():
    """Every default (per-step metric, CG at tol 1e-10, the default relative damping, the backtracking step), only
    the budget cut to 8 iterations: each solve converges with δ = 1e-4·λ_max recorded, every step is accepted, and
    the final policy's mean return over 100 evaluation episodes beats the uniform random policy's (the start: the
    network's output layer starts at gain 0.01), estimated independently on Gymnasium's CartPole-v1, by over 4
    standard errors."""
    import gymnasium as gym
    result = train(env="CartPole-v1", policy="mlp:64,64", iterations=8, eval_episodes=100, seed=0)
    for h in result.history:
        assert h["solver"] == "cg" and h["solver_converged"] and h["solver_residual"] <= 1e-9 and h["accepted"]
        assert 0 < h["solver_damping"] < 1
    env, rng, random_returns = gym.make("CartPole-v1"), np.random.default_rng(1), []
    for episode in range(100):
        env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(int(rng.integers(2)))
            total, done = total + r, terminated or truncated
        random_returns.append(total)
    random_mean, random_se = np.mean(random_returns), np.std(random_returns, ddof=1) / 10
    final = result.evaluations[-1]
    assert final["mean_return"] > random_mean + 4 * np.hypot(random_se, final["stderr"]), (final, random_mean)


def test_cli_default_mlp_run_needs_no_damping(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--env", "CartPole-v1", "--policy", "mlp:64,64", "--iterations", "1", "--episodes", "5",
                 "--out", str(out), "--json"]) == 0
    final = json.loads(capsys.readouterr().out)["final"]
    assert final["solver"] == "cg" and final["solver_converged"] and final["solver_damping"] > 0
    assert main(["train", "--env", "CartPole-v1", "--policy", "mlp:64,64", "--iterations", "1", "--episodes", "5",
                 "--relative-damping", "0", "--damping", "0.5", "--out", str(tmp_path / "abs"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["final"]["solver_damping"] == 0.5


def test_enac_is_the_compatible_critic_of_a_network_through_its_score_sums():
    """eNAC with an MLP policy (§5's compatible critic, features ∇log π): its fit is the minimum-norm least squares
    of the returns on [z_i, 1], z_i = ∇_θ Σ_t log π(a_t|o_t) — here by central differences of the policy's
    log-probabilities — and with fewer paths than parameters it interpolates the returns."""
    from covariant.samplers.streams import StreamKey
    parts = train(**CARTPOLE, method="enac", iterations=0).parts
    source, policy, theta = parts.source, parts.policy, parts.theta0
    fit = source.evidence(policy, theta, 0).critic("enac")
    batch = source.sampler.sample(policy, theta, source.episodes, StreamKey.for_iteration(CARTPOLE["seed"], 0))

    def path_log_probs(th):
        return (policy.log_prob(th, batch.observations, batch.actions) * batch.mask).sum(axis=1)

    eps, n = 1e-6, policy.n_params
    Z = np.stack([(path_log_probs(theta + eps * e) - path_log_probs(theta - eps * e)) / (2 * eps)
                  for e in np.eye(n)], axis=1)
    design = np.hstack([Z, np.ones((Z.shape[0], 1))])
    coef = np.linalg.lstsq(design, batch.returns(), rcond=None)[0]
    np.testing.assert_allclose(fit.advantage_weights, coef[:n], rtol=1e-5, atol=1e-8 * np.abs(coef).max())
    assert fit.rank == Z.shape[0] and fit.residual < 1e-8
