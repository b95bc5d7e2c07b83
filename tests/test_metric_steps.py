import math

import numpy as np
import pytest

from covariant.metric import BlockDiagonalMetric, DenseMetric, natural_gradient
from covariant.updates import Constant, MetricLength, constant_step, make_step_rule, metric_length_step


def random_blocks(n_blocks=5, k=3, seed=0, rank=None):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n_blocks, k, rank or k))
    return X @ np.swapaxes(X, 1, 2)


def test_block_metric_matches_dense_representation():
    blocks = random_blocks()
    m = BlockDiagonalMetric(blocks)
    dense = m.to_dense()
    v = np.random.default_rng(1).standard_normal(m.dim)
    np.testing.assert_allclose(m.matvec(v), dense @ v, atol=1e-12)
    assert m.quadratic(v) == pytest.approx(v @ dense @ v)
    np.testing.assert_allclose(m.scaled(2.5).to_dense(), 2.5 * dense)


@pytest.mark.parametrize("rank", [3, 2, 1])
def test_pinv_solves_match_numpy(rank):
    m = BlockDiagonalMetric(random_blocks(rank=rank, seed=rank))
    g = np.random.default_rng(2).standard_normal(m.dim)
    expected = np.linalg.pinv(m.to_dense(), rcond=1e-10, hermitian=True) @ g
    np.testing.assert_allclose(m.solve(g), expected, atol=1e-8)
    np.testing.assert_allclose(DenseMetric(m.to_dense()).solve(g), expected, atol=1e-8)
    np.testing.assert_allclose(natural_gradient(m, g), expected, atol=1e-8)


def test_zero_block_gives_zero_direction():
    blocks = random_blocks()
    blocks[2] = 0.0
    g = np.ones(15)
    x = BlockDiagonalMetric(blocks).solve(g)
    np.testing.assert_array_equal(x[6:9], 0.0)


def test_congruent_pullback():
    m = DenseMetric(random_blocks(1, 4)[0])
    J = np.random.default_rng(3).standard_normal((4, 2))
    np.testing.assert_allclose(m.congruent(J).to_dense(), J.T @ m.to_dense() @ J, atol=1e-12)
    with pytest.raises(ValueError, match="jacobian"):
        m.congruent(np.ones((3, 2)))


def test_metric_input_errors():
    with pytest.raises(ValueError, match="square"):
        DenseMetric(np.ones((2, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        DenseMetric(np.array([[np.nan]]))
    with pytest.raises(ValueError, match="damping"):
        DenseMetric(np.eye(2)).solve(np.ones(2), damping=-1.0)
    with pytest.raises(ValueError, match="gradient: expected shape"):
        DenseMetric(np.eye(2)).solve(np.ones(3))


def test_constant_step():
    G = DenseMetric(np.diag([4.0, 1.0]))
    step = constant_step(np.array([1.0, 2.0]), 0.5, G)
    assert step.accepted
    np.testing.assert_allclose(step.delta, [0.5, 1.0])
    assert step.metric_length == pytest.approx(math.sqrt(4 * 0.25 + 1.0))
    bad = constant_step(np.array([1.0, np.inf]), 0.5, G)
    assert not bad.accepted and "not finite" in bad.reason and np.all(bad.delta == 0)
    with pytest.raises(ValueError, match="step_size"):
        constant_step(np.ones(2), -1.0)
    huge = constant_step(np.array([1e10, 2.0]), 1e308, G)  # α d overflows
    assert not huge.accepted and "overflows" in huge.reason and np.all(huge.delta == 0)
    long = constant_step(np.array([1e150, 2.0]), 1e150, G)  # α d is finite, its metric length is not
    assert not long.accepted and "metric length is not finite" in long.reason and np.all(long.delta == 0)


def test_metric_length_step():
    G = DenseMetric(np.diag([4.0, 1.0]))
    d = np.array([1.0, 2.0])
    step = metric_length_step(d, G, 0.3)
    assert step.accepted
    assert math.sqrt(G.quadratic(step.delta)) == pytest.approx(0.3)
    np.testing.assert_allclose(step.delta / np.linalg.norm(step.delta), d / np.linalg.norm(d))
    # a direction in the null space of the metric has no length: rejected, not divided by zero
    singular = DenseMetric(np.diag([1.0, 0.0]))
    rejected = metric_length_step(np.array([0.0, 1.0]), singular, 0.3)
    assert not rejected.accepted and "not positive" in rejected.reason
    assert not metric_length_step(np.array([np.nan, 1.0]), G, 0.3).accepted


def test_step_rule_values_are_the_step_functions():
    G = DenseMetric(np.diag([4.0, 1.0]))
    d = np.array([1.0, 2.0])

    def no_trial(delta):
        raise AssertionError("constant and metric-length rules never trial a step")

    for rule, expected in ((make_step_rule("constant", 0.5), constant_step(d, 0.5, G)),
                           (make_step_rule("metric-length", 0.3), metric_length_step(d, G, 0.3))):
        step = rule(d, G, no_trial)
        np.testing.assert_array_equal(step.delta, expected.delta)
        assert step.metric_length == expected.metric_length and step.accepted
    assert isinstance(make_step_rule("constant", 0.5), Constant)
    assert isinstance(make_step_rule("metric-length", 0.5), MetricLength)
    with pytest.raises(ValueError, match="step: unknown rule 'huge'"):
        make_step_rule("huge", 0.5)
    with pytest.raises(ValueError, match="step: must be a finite number > 0"):
        Constant(0.0)


def test_damped_metric_is_g_plus_delta_i_in_every_operation():
    """Against the dense G + δI built here: products, squared lengths, solves (with extra damping), scaling."""
    from covariant.metric import DampedMetric

    base = BlockDiagonalMetric(random_blocks(rank=2, seed=4))
    dense = base.to_dense() + 0.3 * np.eye(base.dim)
    m = DampedMetric(base, 0.3)
    v = np.random.default_rng(5).standard_normal(m.dim)
    np.testing.assert_allclose(m.to_dense(), dense, atol=1e-14)
    np.testing.assert_allclose(m.matvec(v), dense @ v, atol=1e-12)
    assert m.quadratic(v) == pytest.approx(v @ dense @ v, rel=1e-12)
    np.testing.assert_allclose(m.solve(v), np.linalg.solve(dense, v), rtol=1e-9)
    np.testing.assert_allclose(m.solve(v, damping=0.2), np.linalg.solve(dense + 0.2 * np.eye(m.dim), v), rtol=1e-9)
    np.testing.assert_allclose(m.scaled(2.0).to_dense(), 2.0 * dense, atol=1e-13)
    for bad in (-1.0, math.nan):
        with pytest.raises(ValueError, match="damping"):
            DampedMetric(base, bad)


def test_damped_length_measures_the_step_in_the_solved_metric():
    """With ``damped-length`` the proposed step has Δᵀ(G + δI)Δ = ε² (TRPO's step size), δ the solve's damping, and
    is shorter than the step of the same direction measured in G; without damping the two are the same."""
    from covariant.training import train

    options = dict(env="CartPole-v1", policy="mlp:8", episodes=4, iterations=0, damping=0.5, step="metric-length:0.05")
    parts = train(**options).parts
    evidence = parts.source.evidence(parts.policy, parts.theta0, 0)
    plain, damped = (train(**options, damped_length=flag).parts.update for flag in (False, True))
    step, solved, _, _ = damped(evidence)
    step_g, _, _, _ = plain(evidence)
    assert solved.damping == 0.5 and step.accepted and step_g.accepted
    G = evidence.metric
    length = G.quadratic(step.delta) + 0.5 * float(step.delta @ step.delta)
    assert length == pytest.approx(0.05 ** 2, rel=1e-9) and G.quadratic(step_g.delta) == pytest.approx(0.05 ** 2)
    np.testing.assert_allclose(step.delta / np.linalg.norm(step.delta), step_g.delta / np.linalg.norm(step_g.delta))
    assert np.linalg.norm(step.delta) < np.linalg.norm(step_g.delta)
    undamped = train(**{**options, "damping": 0.0, "relative_damping": 0.0}, damped_length=True).parts.update
    again = train(**{**options, "damping": 0.0, "relative_damping": 0.0}).parts.update
    np.testing.assert_array_equal(undamped(evidence)[0].delta, again(evidence)[0].delta)


def test_cg_truncated_takes_the_iterate_at_max_iter_and_says_so():
    """With ``cg-truncated`` a natural solve stopped at ``max-iter`` gives the step (TRPO's truncated CG): the step's
    direction is CG's K-th iterate, the solve is recorded as not converged; without it the same solve refuses the
    step; and the option is refused where no CG runs."""
    from covariant.solvers import solve
    from covariant.training import train

    options = dict(env="CartPole-v1", policy="mlp:8", episodes=4, iterations=0, damping=0.01, solver="cg",
                   max_iter=2, tol=1e-12, step="metric-length:0.05")
    parts = train(**options).parts
    evidence = parts.source.evidence(parts.policy, parts.theta0, 0)
    refused, _, _, _ = parts.update(evidence)
    step, solved, _, _ = train(**options, cg_truncated=True).parts.update(evidence)
    assert not refused.accepted and "did not converge" in refused.reason
    assert step.accepted and solved.truncated and not solved.converged and solved.iterations == 2
    direct = solve(evidence.metric, evidence.gradient, method="cg", damping=0.01, tol=1e-12, max_iter=2).x
    cosine = float(step.delta @ direct) / (np.linalg.norm(step.delta) * np.linalg.norm(direct))
    assert cosine == pytest.approx(1.0, abs=1e-9)
    assert evidence.metric.quadratic(step.delta) == pytest.approx(0.05 ** 2, rel=1e-9)
    for bad in (dict(solver="pinv"), dict(method="vanilla")):
        with pytest.raises(ValueError, match="cg-truncated"):
            train(**{**options, **bad}, cg_truncated=True)


def test_cli_refuses_cg_truncated_where_no_cg_runs(tmp_path, capsys):
    from covariant.cli import main

    rc = main(["train", "--env", "CartPole-v1", "--cg-truncated", "--solver", "pinv", "--iterations", "1",
               "--episodes", "2", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "cg-truncated: " in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()
