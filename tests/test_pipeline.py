"""The one pipeline: every problem × direction × step rule trains through the one loop; on Ray with two workers it
gives the local numbers bit for bit; a run that crashed after a checkpoint and was resumed ends bit-identical to an
unbroken one."""

import json

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from covariant.training import resume, train  # noqa: E402
from history_records import Crash, comparable, crash_at  # noqa: E402

PROBLEMS = {
    "model": dict(model="two-state", objective="finite", horizon=10, episodes=10),
    "env": dict(env="CartPole-v1", horizon=30, episodes=4, num_envs=2, eval_episodes=2, eval_every=2),
    "tetris": dict(problem="tetris", features="dellacherie", board="6x8", episodes=8, eval_episodes=2,
                   eval_every=2),
}
SIZES = {"constant": 0.05, "metric-length": 0.1, "backtracking": 0.1}
ITERATIONS = 3


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()


@pytest.mark.parametrize("rule", sorted(SIZES))
@pytest.mark.parametrize("method", ["vanilla", "natural", "enac"])
@pytest.mark.parametrize("problem", sorted(PROBLEMS))
def test_every_combination_trains_equal_on_ray_and_after_a_resume(cluster, tmp_path, problem, method, rule):
    options = dict(PROBLEMS[problem], method=method, step=f"{rule}:{SIZES[rule]}", iterations=ITERATIONS, seed=11)
    local = train(**options)
    assert len(local.history) == ITERATIONS
    assert all(np.isfinite(h["J"]) for h in local.history)
    assert any(h["accepted"] for h in local.history), [h["reason"] for h in local.history]
    assert not np.array_equal(local.theta, train(**{**options, "iterations": 0}).theta)  # it moved

    remote = train(**options, backend="ray", workers=2)
    assert remote.theta.tobytes() == local.theta.tobytes()
    assert comparable(remote.history) == comparable(local.history)

    out = tmp_path / "run"

    with pytest.raises(Crash):  # at iteration 1: iteration 0's checkpoint is on disk, this one's is not yet
        train(**options, out=str(out), checkpoint_every=1, callbacks=[crash_at(1)])
    manifest = json.loads((out / "checkpoint" / "checkpoint.json").read_text())
    assert manifest["iteration"] == 1
    resumed, _ = resume(out)
    assert resumed.theta.tobytes() == local.theta.tobytes()
    assert comparable(resumed.history) == comparable(local.history)


# The per-path statistics gather on a finite model (policies with exact per-path sums): every direction, step rule
# and metric gives the path gather's numbers bit for bit, in this process and on 1, 2 and 3 Ray workers, and the
# default gather (auto) is one of them. Paths of unequal lengths (the 1 − γ termination) and a finite-state
# controller are included: a range's rows are padded to its own longest path, not the batch's.
GATHER_CASES = [dict(method=m, step=f"{r}:{SIZES[r]}", metric=metric)
                for m in ("vanilla", "natural", "enac", "nac") for r in sorted(SIZES) for metric in ("per-step",)]
GATHER_CASES += [dict(method="natural", step=f"{r}:{SIZES[r]}", metric="algorithm1") for r in sorted(SIZES)]
GATHER_CASES += [dict(method="natural", step="backtracking:0.1", objective="discounted", discount=0.8,
                      termination="geometric", horizon=30, baseline="constant"),
                 dict(method="enac", step="metric-length:0.1", policy="fsc:2", metric="algorithm1"),
                 dict(method="vanilla", step="backtracking:0.1", objective="finite", estimator="reinforce",
                      baseline="optimal")]


@pytest.mark.parametrize("case", GATHER_CASES, ids=lambda c: "-".join(str(v) for v in c.values()))
def test_statistics_gather_equals_paths_gather_on_any_worker_count(cluster, case):
    options = {**dict(model="two-state", horizon=10, episodes=10, iterations=3, seed=11), **case}
    paths = train(**options, gather="paths")
    assert any(h["accepted"] for h in paths.history), [h["reason"] for h in paths.history]
    if case["step"].startswith("backtracking") or case["step"].startswith("metric-length"):
        assert all(h["kl"] is not None for h in paths.history if h["accepted"])  # the step check was measured
    runs = {"local statistics": train(**options, gather="statistics"), "local auto": train(**options)}
    for workers in (1, 2, 3):
        runs[f"ray {workers} statistics"] = train(**options, backend="ray", workers=workers, gather="statistics")
    runs["ray 3 auto"] = train(**options, backend="ray", workers=3)
    for name, run in runs.items():
        assert run.theta.tobytes() == paths.theta.tobytes(), name
        assert comparable(run.history) == comparable(paths.history), name


def test_auto_gather_sends_sums_where_they_are_exact_and_paths_elsewhere():
    from covariant.estimators import EstimatorSettings, Reduction
    from covariant.loop import resolve_gather
    from covariant.objectives import AverageReward, FiniteHorizon
    from covariant.policies.softmax import LinearSoftmaxFeaturePolicy, TabularSoftmaxPolicy

    tabular, features = TabularSoftmaxPolicy(3, 2), LinearSoftmaxFeaturePolicy(4, 2)
    average = Reduction(AverageReward())
    assert resolve_gather("auto", average, tabular, 100) == "statistics"
    assert resolve_gather("auto", average, features, 100) == "paths"  # BLAS-rounded per-step products
    assert resolve_gather("auto", Reduction(FiniteHorizon(10)), tabular, 100) == "paths"  # per-time mean baseline
    constant = Reduction(FiniteHorizon(10), EstimatorSettings(baseline="constant"))
    assert resolve_gather("auto", constant, tabular, 100) == "statistics"
    nac = Reduction(AverageReward(), critic="nac")
    assert resolve_gather("auto", nac, tabular, 100) == "statistics"
    assert resolve_gather("auto", nac, TabularSoftmaxPolicy(2000, 20), 100) == "paths"  # per-path LSTD-Q too big
    assert resolve_gather("auto", average, TabularSoftmaxPolicy(10**6, 2), 100) == "paths"  # N × Ω visit counts
    assert resolve_gather("paths", average, tabular, 100) == "paths"
