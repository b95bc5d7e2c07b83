"""The one pipeline: every problem × direction × step rule trains through the one loop; on Ray with two workers it
gives the local numbers bit for bit; a run that crashed after a checkpoint and was resumed ends bit-identical to an
unbroken one."""

import json

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from covariant.training import resume, train  # noqa: E402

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


def comparable(history):
    return [{k: v for k, v in h.items() if not k.startswith("wall_time") and k not in ("eval_seconds",)}
            for h in history]


class Crash(Exception):
    pass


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

    def crash_after_first_checkpoint(state):
        if state.iteration == 1:  # iteration 0's checkpoint is on disk; this one's is not yet
            raise Crash

    with pytest.raises(Crash):
        train(**options, out=str(out), checkpoint_every=1, callbacks=[crash_after_first_checkpoint])
    manifest = json.loads((out / "checkpoint" / "checkpoint.json").read_text())
    assert manifest["iteration"] == 1
    resumed, _ = resume(out)
    assert resumed.theta.tobytes() == local.theta.tobytes()
    assert comparable(resumed.history) == comparable(local.history)
