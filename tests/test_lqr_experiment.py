"""``covariant reproduce lqr``: Kakade's LQR experiment, shortened."""

import json

import numpy as np
import pytest

from covariant.cli import main
from covariant.exact.lqr import analyze_lqr, kakade_lqr
from covariant.exact.oracles import LQROracle
from covariant.experiments.lqr import LQRExperimentConfig, run_lqr_experiment
from covariant.loop import run
from covariant.policies import LinearGaussianPolicy
from covariant.updates import Update, constant_step, make_direction, make_step_rule, metric_length_step


@pytest.fixture(scope="module")
def short_result():
    return run_lqr_experiment(LQRExperimentConfig(iterations=150, sampled_iterations=15, episodes=10))


def test_natural_paths_are_identical_for_every_scaling(short_result):
    """Exact and sampled (same seed): the natural controller path does not depend on (s₁, s₂) (paper §2.1)."""
    for mode, rule in (("exact", "constant"), ("exact", "metric-length"), ("sampled", "metric-length")):
        ref = short_result.run("natural", mode, rule, (1.0, 1.0))
        for scaling in ((0.1, 1.0), (10.0, 1.0)):
            other = short_result.run("natural", mode, rule, scaling)
            np.testing.assert_allclose(other.controller, ref.controller, rtol=1e-9, atol=1e-12)
            vanilla_ref = short_result.run("vanilla", mode, rule, (1.0, 1.0))
            vanilla = short_result.run("vanilla", mode, rule, scaling)
            if vanilla.diverged_at is None:  # the vanilla path moves with the coordinates
                n = min(vanilla.controller.shape[0], vanilla_ref.controller.shape[0])
                assert np.nanmax(np.abs(vanilla.controller[:n] - vanilla_ref.controller[:n])) > 1e-3


def test_summary_reports_targets_and_divergence(short_result):
    summary = short_result.summary()
    assert summary["optimal_cost"] == pytest.approx(20.0)
    rows = {(r["method"], r["mode"], r["step_rule"], tuple(r["scaling"])): r for r in summary["runs"]}
    # a constant step that suits s₁ = 1 makes the vanilla gradient at s₁ = 10 diverge (100× larger effective step)
    assert rows[("vanilla", "exact", "constant", (10.0, 1.0))]["diverged_at"] is not None
    nat = rows[("natural", "exact", "metric-length", (1.0, 1.0))]
    assert nat["iterations_to_0.01"] is not None and nat["iterations_to_0.01"] < 150
    assert rows[("natural", "exact", "metric-length", (10.0, 1.0))]["iterations_to_0.01"] == nat["iterations_to_0.01"]
    for r in summary["runs"]:
        if r["final_cost"] is not None:
            assert r["final_cost"] >= 20.0 - 1e-9  # nobody beats the optimum


def test_cli_writes_figure_and_summary(tmp_path, capsys):
    out = tmp_path / "lqr"
    rc = main(["reproduce", "lqr", "--out", str(out), "--iterations", "40", "--sampled-iterations", "3",
               "--episodes", "4", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert (out / "lqr.png").stat().st_size > 10_000
    assert json.loads((out / "summary.json").read_text()) == summary
    assert len(summary["runs"]) == 18


def test_cli_rejects_bad_settings(tmp_path, capsys):
    assert main(["reproduce", "lqr", "--out", str(tmp_path), "--episodes", "1"]) == 2
    assert "episodes: must be an integer >= 2" in capsys.readouterr().err


def direct_ascent(scaling, method, rule, size, iterations):
    """Exact ascent written out: θ ← θ + α d or ε d/√(dᵀGd) with d = ∇J or G⁺∇J from analyze_lqr."""
    policy = LinearGaussianPolicy(1, 1, mean_scale=scaling[0], log_std_scale=scaling[1])
    theta = policy.theta_from([[-0.8]], [-0.8])
    costs, controller, lengths = [], [], []
    for _ in range(iterations):
        a = analyze_lqr(kakade_lqr(), policy, theta)
        costs.append(-a.J)
        controller.append([policy.gain(theta)[0, 0], policy.log_std(theta)[0]])
        d = a.natural_gradient if method == "natural" else a.gradient
        step = metric_length_step(d, a.metric, size) if rule == "metric-length" else constant_step(d, size, a.metric)
        assert step.accepted
        lengths.append(step.metric_length)
        theta = theta + step.delta
    return policy, theta, np.array(costs), np.array(controller), np.array(lengths)


@pytest.mark.parametrize("method, rule, size, scaling", [("natural", "metric-length", 0.1, (10.0, 1.0)),
                                                         ("natural", "constant", 0.01, (0.1, 1.0)),
                                                         ("vanilla", "constant", 0.01, (1.0, 1.0)),
                                                         ("vanilla", "metric-length", 0.1, (0.1, 1.0))])
def test_exact_ascent_on_the_loop_is_the_direct_iteration(short_result, method, rule, size, scaling):
    """covariant.loop.run with the LQROracle takes the steps of the written-out iteration — the same numbers, bit for
    bit: J, step lengths and θ at every iterate — and the experiment's exact runs are that loop."""
    n = 40
    policy, theta, costs, controller, lengths = direct_ascent(scaling, method, rule, size, n)
    theta0 = policy.theta_from([[-0.8]], [-0.8])
    result = run(LQROracle(kakade_lqr()), policy, theta0, Update(make_direction(method), make_step_rule(rule, size)),
                 n)
    assert len(result.history) == n and all(h["accepted"] for h in result.history)
    np.testing.assert_array_equal([-h["J"] for h in result.history], costs)
    np.testing.assert_array_equal([h["step_metric_length"] for h in result.history], lengths)
    np.testing.assert_array_equal(result.theta, theta)
    assert costs[-1] < costs[0] - 0.5  # it did climb
    experiment = short_result.run(method, "exact", rule, scaling)
    np.testing.assert_array_equal(experiment.costs[:n], costs)
    np.testing.assert_array_equal(experiment.controller[:n], controller)
