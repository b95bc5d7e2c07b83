import json

import numpy as np
import pytest

from covariant.batch import StepBatch
from covariant.cli import main
from covariant.estimators import EstimatorSettings, Reduction, estimate, step_trial
from covariant.exact import analyze
from covariant.metric import DenseMetric
from covariant.models import random_model
from covariant.objectives import Objective
from covariant.policies import TabularSoftmaxPolicy
from covariant.samplers import FiniteModelSampler
from covariant.training import train
from covariant.updates import TrialOutcome, backtracking_step
from history_records import comparable

START = np.log([[0.8, 0.2], [0.1, 0.9]])  # the paper's start policy on the two-state MDP
THETA0 = TabularSoftmaxPolicy(2, 2).theta_from_logits(START).tolist()


def two_state_run(method, iterations=150, episodes=10, seed=3, **kw):
    return train(model="two-state", method=method, objective="average", horizon=100, iterations=iterations,
                 episodes=episodes, seed=seed, theta=THETA0, **kw)


def first_reaching(result, level):
    exact = np.array([np.nan if h["exact_J"] is None else h["exact_J"] for h in result.history])
    hits = np.flatnonzero(exact >= level)
    return int(hits[0]) if hits.size else None


def test_sampled_natural_beats_vanilla_on_two_state():
    """Same samples per iteration, same constant step: natural reaches J ≥ 1.9 in tens of iterations."""
    natural = two_state_run("natural", step="constant:0.05")
    vanilla = two_state_run("vanilla", step="constant:0.05")
    n_hit = first_reaching(natural, 1.9)
    assert n_hit is not None and n_hit < 100
    assert first_reaching(vanilla, 1.9) is None  # not within the same 150 iterations (15 000 paths)
    assert natural.history[-1]["total_steps"] == vanilla.history[-1]["total_steps"]


@pytest.mark.parametrize("step", ["metric-length:0.05", "backtracking:0.1"])
def test_natural_with_trust_region_rules_learns(step):
    result = two_state_run("natural", step=step, iterations=80)
    assert first_reaching(result, 1.9) is not None and first_reaching(result, 1.9) < 60
    if step.startswith("backtracking"):  # the unchecked metric-length rule can jump away again
        assert result.final_exact_J > 1.9
        for h in result.history:
            if h["accepted"]:
                assert h["kl"] <= 0.1 ** 2 + 1e-15 and h["surrogate_improvement"] > 0


def test_same_seed_identical_history():
    a = two_state_run("natural", iterations=20, step="backtracking:0.1")
    b = two_state_run("natural", iterations=20, step="backtracking:0.1")
    assert comparable(a.history) == comparable(b.history)
    np.testing.assert_array_equal(a.theta, b.theta)
    c = two_state_run("natural", iterations=20, step="backtracking:0.1", seed=4)
    assert [h["J"] for h in c.history] != [h["J"] for h in a.history]


def test_history_fields():
    result = two_state_run("natural", iterations=3, step="constant:0.05")
    required = {"iteration", "J", "J_stderr", "grad_norm", "natural_sq", "step_metric_length", "kl",
                "solver_residual", "accepted", "reason", "wall_time_iteration", "wall_time_total", "episodes",
                "steps", "total_steps", "mean_length", "exact_J"}
    for h in result.history:
        assert required <= set(h)
        json.dumps(h, allow_nan=False)
    totals = [h["wall_time_total"] for h in result.history]
    assert totals == sorted(totals) and all(h["wall_time_iteration"] <= h["wall_time_total"] for h in result.history)


def test_rejected_step_leaves_theta_unchanged():
    # an impossible KL bound: every backtracking trial fails and θ must stay exactly where it was
    result = two_state_run("natural", iterations=5, step="backtracking:0.1", max_kl=1e-300, max_backtracks=3)
    np.testing.assert_array_equal(result.theta, THETA0)
    for h in result.history:
        assert not h["accepted"] and "sampled KL" in h["reason"] and h["expected_improvement"] == 0.0


def test_backtracking_shrinks_until_kl_bound_holds():
    metric = DenseMetric(np.eye(2))
    calls = []

    def evaluate(delta):
        calls.append(np.linalg.norm(delta))
        return TrialOutcome(kl=float(delta @ delta), surrogate_improvement=1.0)

    step = backtracking_step(np.array([3.0, 4.0]), metric, 1.0, evaluate, max_kl=0.1, shrink=0.5)
    assert step.accepted and step.backtracks == 2 and step.kl <= 0.1
    np.testing.assert_allclose(calls, [1.0, 0.5, 0.25])
    worse = backtracking_step(np.array([3.0, 4.0]), metric, 1.0, lambda d: TrialOutcome(0.0, -1.0))
    assert not worse.accepted and "surrogate" in worse.reason and np.all(worse.delta == 0)


def test_backtracking_prefetches_every_candidate_once():
    seen = []

    class Replay:
        def prefetch(self, deltas):
            seen.append([float(np.linalg.norm(d)) for d in deltas])

        def __call__(self, delta):
            return TrialOutcome(float(delta @ delta), 1.0)

    step = backtracking_step(np.array([3.0, 4.0]), DenseMetric(np.eye(2)), 1.0, Replay(), max_kl=0.1,
                             max_backtracks=3)
    assert step.accepted and seen == [[1.0, 0.5, 0.25, 0.125]]


def test_sampled_kl_and_surrogate_against_exact_quantities():
    rng = np.random.default_rng(5)
    model = random_model(3, 3, rng)
    policy = TabularSoftmaxPolicy(3, 3)
    theta = rng.standard_normal(9)
    delta = 0.01 * rng.standard_normal(9)
    objective = Objective.finite(4)
    exact = analyze(model, policy, theta, objective)
    batch = FiniteModelSampler(model, 4).sample(policy, theta, 40_000, np.random.default_rng(6))
    est = estimate(policy, theta, batch, Reduction(objective, EstimatorSettings(baseline="mean")))
    kl, surrogate = step_trial(policy, theta, theta + delta, batch, est)
    # the sampled KL has ½ δᵀĜδ as its second-order term, Ĝ the per-step metric from the same steps (§3)
    assert kl == pytest.approx(0.5 * est.metric.quadratic(delta), rel=0.05)
    assert kl == pytest.approx(0.5 * exact.metric.quadratic(delta), rel=0.05)
    # the surrogate's change tracks the estimated and the exact change of J to first order
    g = est.gradient
    assert surrogate == pytest.approx(float(g.gradient @ delta), rel=0.05)
    assert abs(surrogate - float(exact.gradient @ delta)) < 4 * float(np.linalg.norm(g.stderr * np.abs(delta)) * 3)


def test_train_settings_validation():
    with pytest.raises(ValueError, match="method: unknown 'newton'"):
        train(model="two-state", method="newton")
    with pytest.raises(ValueError, match="horizon: the finite objective needs"):
        train(model="two-state", objective="finite")
    with pytest.raises(ValueError, match="episodes: must be >= 2"):
        train(model="two-state", episodes=1)
    with pytest.raises(ValueError, match="step: the size must be a finite number > 0"):
        train(model="two-state", step="constant:0")
    with pytest.raises(ValueError, match="discount: must be < 1"):
        train(model="two-state", objective="discounted", discount=1.0)
    with pytest.raises(ValueError, match="flags: unknown setting 'stepsize'"):
        train(model="two-state", stepsize=1)
    with pytest.raises(ValueError, match="board: does not apply to a finite model"):
        train(model="two-state", board="10x10")


@pytest.mark.parametrize("kernel", ["numpy", "numba"])
def test_statistics_gather_agrees_with_the_path_gather(kernel):
    """Per-path sums (what workers send) give the path gather's steps to rounding, for every method."""
    base = dict(model="two-state", objective="finite", horizon=20, iterations=4, episodes=30, seed=2,
                baseline="constant", kernel=kernel)
    for method, step in (("natural", "backtracking:0.1"), ("vanilla", "metric-length:0.1"), ("enac", "constant:0.05"),
                         ("natural", "metric-length:0.1")):
        paths = train(**base, method=method, step=step)
        sums = train(**base, method=method, step=step, gather="statistics")
        np.testing.assert_allclose(sums.theta, paths.theta, rtol=1e-9, atol=1e-12)
        assert [h["accepted"] for h in sums.history] == [h["accepted"] for h in paths.history]
    with pytest.raises(ValueError, match="baseline: 'mean' is taken per time step"):
        train(**{**base, "baseline": "mean"}, gather="statistics")


def test_nac_and_average_statistics():
    base = dict(model="two-state", objective="average", horizon=60, iterations=3, episodes=12, seed=5,
                method="nac", critic_lambda=0.5, step="metric-length:0.05")
    paths = train(**base)
    sums = train(**base, gather="statistics")
    np.testing.assert_allclose(sums.theta, paths.theta, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="nac"):
        train(**{**base, "objective": "finite", "horizon": 5})


# --- CLI ---------------------------------------------------------------------------------------------------------

def test_cli_estimate_json(capsys):
    code = main(["estimate", "two-state", "--objective", "finite", "--horizon", "6", "--episodes", "4000",
                 "--seed", "3", "--theta=-0.5,1,0.2,0", "--exact", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    data = json.loads(out)
    for key in ("gradient", "gradient_stderr", "metric", "natural_gradient", "episodes", "steps"):
        assert key in data
    assert data["episodes"] == 4000 and data["steps"] == 24000
    z = (np.array(data["gradient"]) - np.array(data["exact"]["gradient"])) / np.array(data["gradient_stderr"])
    assert np.abs(z).max() < 4


def read_history(path):
    return comparable([json.loads(line) for line in path.read_text().splitlines()])


def test_cli_train_writes_outputs_and_config_round_trip(capsys, tmp_path):
    out = tmp_path / "run"
    code = main(["train", "two-state", "--method", "natural", "--objective", "average", "--horizon", "50",
                 "--iterations", "15", "--episodes", "8", "--step", "backtracking:0.1", "--seed", "7",
                 "--out", str(out)])
    _, err = capsys.readouterr()
    assert code == 0, err
    for name in ("history.jsonl", "theta.json", "config.toml", "learning.png"):
        assert (out / name).exists()
    assert len((out / "history.jsonl").read_text().splitlines()) == 15
    saved = (out / "config.toml").read_text()
    assert 'step = "backtracking:0.1"' in saved and 'problem = "model"' in saved and "max-backtracks = 10" in saved
    again = tmp_path / "again"
    assert main(["train", "--config", str(out / "config.toml"), "--out", str(again)]) == 0
    capsys.readouterr()
    assert read_history(out / "history.jsonl") == read_history(again / "history.jsonl")


def test_cli_train_flags_override_config_and_keys_are_option_names(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('model = "two-state"\niterations = 4\nepisodes = 5\nhorizon = 20\nmethod = "vanilla"\n'
                   'step = "metric-length:0.1"\nmax-backtracks = 3\nmax_kl = 0.5\n')
    out = tmp_path / "o"
    assert main(["train", "--config", str(cfg), "--iterations", "2", "--out", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["final"]["iteration"] == 1
    saved = (out / "config.toml").read_text()
    assert 'method = "vanilla"' in saved and "iterations = 2" in saved and 'step = "metric-length:0.1"' in saved
    assert "max-kl = 0.5" in saved


@pytest.mark.parametrize("args, message", [
    (["train", "two-state"], "out: give --out DIR"),
    (["train", "--out", "x"], "model: give MODEL"),
    (["train", "two-state", "--out", "x", "--step", "sideways"], "step: unknown rule 'sideways'"),
    (["train", "two-state", "--out", "x", "--step", "constant:fast"], "step: size 'fast' is not a number"),
    (["train", "two-state", "--out", "x", "--episodes", "1"], "episodes: must be >= 2"),
    (["train", "two-state", "--out", "x", "--config", "missing.toml"], "config: cannot read 'missing.toml'"),
    (["train", "two-state", "--out", "x", "--objective", "finite"], "horizon: the finite objective needs"),
    (["train", "two-state", "--out", "x", "--num-envs", "3"], "num-envs: does not apply to a finite model"),
    (["train", "--env", "CartPole-v1", "--out", "x", "--kernel", "numba"],
     "kernel: does not apply to a Gymnasium environment"),
    (["estimate", "two-state", "--episodes", "1"], "episodes: must be an integer >= 2"),
    (["estimate", "two-state", "--episodes", "5", "--baseline", "optimal"],
     "baseline: the average-reward estimator takes"),
])
def test_cli_train_estimate_bad_input(capsys, tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "x").exists()


def test_cli_train_bad_config_value(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('model = "two-state"\nstep = "leap"\n')
    code = main(["train", "--config", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "step: unknown rule 'leap'" in err
    cfg.write_text('model = "two-state"\nno-exact = "no"\n')
    assert main(["train", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "no-exact: expected true or false" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("iterations = [")
    assert main(["train", "two-state", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "config: " in capsys.readouterr().err
    cfg.write_text('problem = "bogus"\n')
    assert main(["train", "two-state", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "problem: unknown 'bogus' (choose from model, env, tetris)" in err, err
    assert not (tmp_path / "o").exists()


def test_kernels_give_the_same_history():
    a = two_state_run("natural", iterations=10, step="backtracking:0.1", kernel="numpy")
    b = two_state_run("natural", iterations=10, step="backtracking:0.1", kernel="numba")
    assert comparable(a.history) == comparable(b.history)
    np.testing.assert_array_equal(a.theta, b.theta)


def test_step_batch_concatenate_pads_to_the_longest_path():
    model = random_model(4, 2, np.random.default_rng(0))
    policy = TabularSoftmaxPolicy(4, 2)
    from covariant.samplers import StreamKey

    sampler = FiniteModelSampler(model, 30, continuation=0.8)
    key = StreamKey(3, (1,))
    whole = sampler.sample(policy, np.zeros(8), 20, key)
    parts = [sampler.sample(policy, np.zeros(8), 7, key), sampler.sample(policy, np.zeros(8), 13, key, first_path=7)]
    joined = StepBatch.concatenate(parts)
    for name in ("observations", "actions", "rewards", "lengths", "terminated", "states"):
        assert getattr(joined, name).tobytes() == getattr(whole, name).tobytes(), name


def test_a_theta_too_long_to_name_a_file_is_read_as_numbers():
    """``theta`` as a comma list longer than a file name may be (a network's thousands of weights): read as numbers,
    not an OSError from asking the file system about it."""
    from covariant.problems import _is_saved_policy, parse_theta
    values = [0.25 * k for k in range(3000)]
    text = ",".join(repr(v) for v in values)
    assert len(text) > 4096  # beyond PATH_MAX
    np.testing.assert_array_equal(parse_theta(text, 3000, "a test"), values)
    assert not _is_saved_policy(text)
    with pytest.raises(ValueError, match="theta: expected 2999 finite values"):
        parse_theta(text, 2999, "a test")
