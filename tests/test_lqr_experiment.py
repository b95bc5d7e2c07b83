"""``covariant reproduce lqr``: Kakade's LQR experiment, shortened."""

import json

import numpy as np
import pytest

from covariant.cli import main
from covariant.experiments.lqr import LQRExperimentConfig, run_lqr_experiment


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
