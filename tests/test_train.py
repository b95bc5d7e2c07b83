import json

import numpy as np
import pytest

from covariant.algorithms.train import TrainConfig, sampled_kl, surrogate_improvement, train
from covariant.cli import main
from covariant.exact import analyze
from covariant.metric import DenseMetric
from covariant.models import random_model, two_state_mdp
from covariant.objectives import Objective
from covariant.policies import TabularSoftmaxPolicy
from covariant.samplers import FiniteModelSampler
from covariant.steps import TrialOutcome, backtracking_step

START = np.log([[0.8, 0.2], [0.1, 0.9]])  # the paper's start policy on the two-state MDP


def two_state_run(method, iterations=150, episodes=10, seed=3, **kw):
    policy = TabularSoftmaxPolicy(2, 2)
    config = TrainConfig(method=method, objective="average", horizon=100, iterations=iterations,
                         episodes=episodes, seed=seed, **kw)
    return train(two_state_mdp(), policy, policy.theta_from_logits(START), config)


def first_reaching(result, level):
    exact = np.array([h["exact_J"] for h in result.history])
    hits = np.flatnonzero(exact >= level)
    return int(hits[0]) if hits.size else None


def test_sampled_natural_beats_vanilla_on_two_state():
    """Same samples per iteration, same constant step: natural reaches J ≥ 1.9 in tens of iterations."""
    natural = two_state_run("natural", step_rule="constant", step_size=0.05)
    vanilla = two_state_run("vanilla", step_rule="constant", step_size=0.05)
    n_hit = first_reaching(natural, 1.9)
    assert n_hit is not None and n_hit < 100
    assert first_reaching(vanilla, 1.9) is None  # not within the same 150 iterations (15 000 paths)
    assert natural.history[-1]["total_steps"] == vanilla.history[-1]["total_steps"]


@pytest.mark.parametrize("rule, size", [("metric-length", 0.05), ("backtracking", 0.1)])
def test_natural_with_trust_region_rules_learns(rule, size):
    result = two_state_run("natural", step_rule=rule, step_size=size, iterations=80)
    assert first_reaching(result, 1.9) is not None and first_reaching(result, 1.9) < 60
    if rule == "backtracking":  # the unchecked metric-length rule can jump away again (see TrainConfig)
        assert result.final_exact_J > 1.9
    for h in result.history:
        if h["accepted"] and rule == "backtracking":
            assert h["kl"] <= size ** 2 + 1e-15 and h["surrogate_improvement"] > 0


def test_same_seed_identical_history():
    a = two_state_run("natural", iterations=20, step_rule="backtracking", step_size=0.1)
    b = two_state_run("natural", iterations=20, step_rule="backtracking", step_size=0.1)
    strip = [{k: v for k, v in h.items() if k != "wall_time"} for h in a.history]
    assert strip == [{k: v for k, v in h.items() if k != "wall_time"} for h in b.history]
    np.testing.assert_array_equal(a.theta, b.theta)
    c = two_state_run("natural", iterations=20, step_rule="backtracking", step_size=0.1, seed=4)
    assert [h["J"] for h in c.history] != [h["J"] for h in a.history]


def test_history_fields():
    result = two_state_run("natural", iterations=3, step_rule="constant", step_size=0.05)
    required = {"iteration", "J", "J_stderr", "grad_norm", "natural_sq", "step_metric_length", "kl",
                "solver_residual", "accepted", "reason", "wall_time", "episodes", "steps", "total_steps"}
    for h in result.history:
        assert required <= set(h)
        json.dumps(h, allow_nan=False)


def test_rejected_step_leaves_theta_unchanged():
    # an impossible KL bound: every backtracking trial fails and θ must stay exactly where it was
    result = two_state_run("natural", iterations=5, step_rule="backtracking", step_size=0.1, max_kl=1e-300,
                           max_backtracks=3)
    policy = TabularSoftmaxPolicy(2, 2)
    np.testing.assert_array_equal(result.theta, policy.theta_from_logits(START))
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


def test_sampled_kl_and_surrogate_against_exact_quantities():
    rng = np.random.default_rng(5)
    model = random_model(3, 3, rng)
    policy = TabularSoftmaxPolicy(3, 3)
    theta = rng.standard_normal(9)
    delta = 0.01 * rng.standard_normal(9)
    objective = Objective.finite(4)
    exact = analyze(model, policy, theta, objective)
    # the KL with the exact visit weights is ½ δᵀGδ to second order (§3)
    kl = sampled_kl(policy, theta, theta + delta, exact.obs_weights)
    assert kl == pytest.approx(0.5 * exact.metric.quadratic(delta), rel=0.05)
    # the surrogate's change tracks the exact change of J to first order
    from covariant.estimators import gpomdp
    batch = FiniteModelSampler(model).sample(policy, theta, 40_000, 4, np.random.default_rng(6))
    est = gpomdp(policy, theta, batch, baseline="mean")
    surr = surrogate_improvement(policy, theta, theta + delta, batch, est.step_weights)
    assert surr == pytest.approx(float(est.gradient @ delta), rel=0.05)
    assert abs(surr - float(exact.gradient @ delta)) < 4 * float(np.linalg.norm(est.stderr * np.abs(delta)) * 3)


def test_train_config_validation():
    with pytest.raises(ValueError, match="method: unknown 'newton'"):
        TrainConfig(method="newton")
    with pytest.raises(ValueError, match="horizon: the finite objective needs"):
        TrainConfig(objective="finite")
    with pytest.raises(ValueError, match="episodes: must be an integer >= 2"):
        TrainConfig(episodes=1)
    with pytest.raises(ValueError, match="step_size"):
        TrainConfig(step_size=0.0)
    with pytest.raises(ValueError, match="discount: must be in"):
        TrainConfig(objective="discounted", discount=1.0)
    with pytest.raises(ValueError, match="config: unknown setting 'stepsize'"):
        TrainConfig.from_dict({"stepsize": 1})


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


def test_cli_train_writes_outputs_and_config_round_trip(capsys, tmp_path):
    out = tmp_path / "run"
    code = main(["train", "two-state", "--method", "natural", "--objective", "average", "--horizon", "50",
                 "--iterations", "15", "--episodes", "8", "--step", "backtracking:0.1", "--seed", "7",
                 "--out", str(out)])
    _, err = capsys.readouterr()
    assert code == 0, err
    for name in ("history.jsonl", "theta.json", "config.toml", "learning.png"):
        assert (out / name).exists()
    lines = (out / "history.jsonl").read_text().splitlines()
    assert len(lines) == 15
    again = tmp_path / "again"
    assert main(["train", "--config", str(out / "config.toml"), "--out", str(again)]) == 0
    capsys.readouterr()

    def strip(path):
        return [{k: v for k, v in json.loads(line).items() if k != "wall_time"} for line in path.read_text().splitlines()]

    assert strip(out / "history.jsonl") == strip(again / "history.jsonl")


def test_cli_train_flags_override_config(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('model = "two-state"\niterations = 4\nepisodes = 5\nhorizon = 20\nmethod = "vanilla"\n')
    out = tmp_path / "o"
    assert main(["train", "--config", str(cfg), "--iterations", "2", "--out", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["final"]["iteration"] == 1
    saved = (out / "config.toml").read_text()
    assert 'method = "vanilla"' in saved and "iterations = 2" in saved


@pytest.mark.parametrize("args, message", [
    (["train", "two-state"], "out: give --out DIR"),
    (["train", "--out", "x"], "model: give MODEL"),
    (["train", "two-state", "--out", "x", "--step", "sideways"], "step: unknown rule 'sideways'"),
    (["train", "two-state", "--out", "x", "--step", "constant:fast"], "step: size 'fast' is not a number"),
    (["train", "two-state", "--out", "x", "--episodes", "1"], "episodes: must be an integer >= 2"),
    (["train", "two-state", "--out", "x", "--config", "missing.toml"], "config: cannot read 'missing.toml'"),
    (["train", "two-state", "--out", "x", "--objective", "finite"], "horizon: the finite objective needs"),
    (["estimate", "two-state", "--episodes", "10"], "the following arguments are required: --seed"),
    (["estimate", "two-state", "--episodes", "1", "--seed", "0"], "episodes: must be an integer >= 2"),
    (["estimate", "two-state", "--episodes", "5", "--seed", "0", "--baseline", "optimal"],
     "baseline: the average-reward estimator takes"),
])
def test_cli_train_estimate_bad_input(capsys, tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err


def test_cli_train_bad_config_value(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('model = "two-state"\nstep_rule = "leap"\n')
    code = main(["train", "--config", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "step_rule: unknown 'leap'" in err
    bad = tmp_path / "bad.toml"
    bad.write_text("iterations = [")
    assert main(["train", "two-state", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "config: " in capsys.readouterr().err


def test_backends_give_the_same_history():
    pytest.importorskip("numba")
    a = two_state_run("natural", iterations=10, step_rule="backtracking", step_size=0.1, backend="numpy")
    b = two_state_run("natural", iterations=10, step_rule="backtracking", step_size=0.1, backend="numba")
    assert [h["J"] for h in a.history] == [h["J"] for h in b.history]
    np.testing.assert_array_equal(a.theta, b.theta)
