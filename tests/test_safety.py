"""Non-finite numbers never leave silently, environments fail in one line, sizes are checked before building."""

import json

import gymnasium
import numpy as np
import pytest

from covariant.cli import main
from covariant.policies.softmax import TabularSoftmaxPolicy
from tests.test_hostile import assert_one_line_error, run


class _BrokenStep(gymnasium.Env):
    observation_space = gymnasium.spaces.Box(-1.0, 1.0, (2,))
    action_space = gymnasium.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action):
        raise RuntimeError("the simulator lost its state")


class _MissingDependency(gymnasium.Env):
    def __init__(self):
        raise gymnasium.error.DependencyNotInstalled('needs pygame: run `pip install "gymnasium[classic-control]"`')


class _NaNObservation(gymnasium.Env):
    """Finite observations until step ``nan_at``, then NaN (after the first step, which Gymnasium's own checker
    inspects)."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (3,))
    action_space = gymnasium.spaces.Discrete(2)

    def __init__(self, nan_at=3):
        self.nan_at, self.t = nan_at, 0

    def _obs(self):
        return np.full(3, np.nan if self.t >= self.nan_at else 0.1 * self.t, dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), 1.0, False, False, {}


class _NaNAtReset(_NaNObservation):
    def __init__(self):
        super().__init__(nan_at=0)


class _MultiDiscreteActions(_NaNObservation):
    action_space = gymnasium.spaces.MultiDiscrete([2, 3])

    def __init__(self):
        super().__init__(nan_at=10**9)


class _MatrixActions(_MultiDiscreteActions):
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (2, 2))


gymnasium.register("test-covariant/BrokenStep-v0", entry_point=_BrokenStep, max_episode_steps=10)
gymnasium.register("test-covariant/NaNObservation-v0", entry_point=_NaNObservation, max_episode_steps=10)
gymnasium.register("test-covariant/NaNAtReset-v0", entry_point=_NaNAtReset, max_episode_steps=10)
gymnasium.register("test-covariant/MultiDiscrete-v0", entry_point=_MultiDiscreteActions, max_episode_steps=10)
gymnasium.register("test-covariant/MatrixActions-v0", entry_point=_MatrixActions, max_episode_steps=10)
gymnasium.register("test-covariant/MissingDependency-v0", entry_point=_MissingDependency)


@pytest.mark.parametrize("env_id, message", [
    ("test-covariant/BrokenStep-v0", "env: 'test-covariant/BrokenStep-v0' raised RuntimeError in step (the simulator "
                                     "lost its state)"),
    ("test-covariant/MissingDependency-v0", "needs an optional dependency that is not installed (needs pygame: run "
                                            '`pip install "gymnasium[classic-control]"`)'),
    ("NoSuchEnv-v0", "env: 'NoSuchEnv-v0' is not a registered Gymnasium environment"),
])
def test_environment_failures_are_one_line_naming_the_env(tmp_path, env_id, message):
    out = tmp_path / "o"
    err = assert_one_line_error(["train", "--env", env_id, "--iterations", "1", "--episodes", "2", "--out", str(out)],
                                absent=[out])
    assert message in err, err


@pytest.mark.parametrize("policy", ["linear", "mlp:8"])
@pytest.mark.parametrize("env_id, message", [
    ("test-covariant/MultiDiscrete-v0", "env: 'test-covariant/MultiDiscrete-v0' has action space MultiDiscrete([2 3]); "
                                        "Discrete or a 1-D Box is needed"),
    ("test-covariant/MatrixActions-v0", "env: 'test-covariant/MatrixActions-v0' has action space Box(-1.0, 1.0, (2, 2), "
                                        "float32); Discrete or a 1-D Box is needed"),
    ("test-covariant/NaNObservation-v0", "env: 'test-covariant/NaNObservation-v0' returned an observation with NaN "
                                         "(episode 0, step 3); covariant needs finite observations"),
    # Gymnasium's own environment checker warns of the NaN at the first reset (a warning of the environment's, not
    # covariant's: left to show, ignored here); the error is still covariant's one line
    pytest.param("test-covariant/NaNAtReset-v0", "env: 'test-covariant/NaNAtReset-v0' returned an observation with NaN "
                 "(episode 0, reset); covariant needs finite observations",
                 marks=pytest.mark.filterwarnings("ignore:.*reset.*not within the observation space:UserWarning")),
])
def test_unsupported_action_spaces_and_nan_observations_are_one_line_and_write_nothing(tmp_path, env_id, message,
                                                                                        policy):
    """For the linear and the network policy: exit status 2, one line, no traceback; a new --out folder is not
    created, and an existing run's folder given with --overwrite is left exactly as it was."""
    if policy != "linear":
        pytest.importorskip("torch")
    argv = ["train", "--env", env_id, "--policy", policy, "--iterations", "2", "--episodes", "3", "--num-envs", "2"]
    out = tmp_path / "new"
    assert message in assert_one_line_error([*argv, "--out", str(out)], absent=[out])
    old = tmp_path / "old"
    assert main(["train", "two-state", "--iterations", "2", "--episodes", "4", "--horizon", "5", "--no-tensorboard",
                 "--out", str(old)]) == 0
    before = sorted(p.name for p in old.iterdir())
    files = [p for p in old.iterdir() if p.is_file()]
    assert message in assert_one_line_error([*argv, "--out", str(old), "--overwrite"], files=files)
    assert sorted(p.name for p in old.iterdir()) == before  # no staging or moved-aside folder left


def test_a_nan_in_the_pilot_of_the_feature_scales_is_one_line_naming_the_env(tmp_path):
    out = tmp_path / "o"
    err = assert_one_line_error(["train", "--env", "test-covariant/NaNObservation-v0", "--features", "fourier:8:1:std",
                                 "--iterations", "1", "--episodes", "2", "--out", str(out)], absent=[out])
    assert ("env: 'test-covariant/NaNObservation-v0' returned a non-finite observation in the pilot episodes of the "
            "feature scales") in err, err


def test_json_output_is_standard_json_one_game_has_no_standard_error():
    code, out, err = run(["tetris", "play", "--weights", "bt22", "--episodes", "1", "--max-pieces", "5", "--json"])
    assert code == 0, err
    summary = json.loads(out, parse_constant=lambda name: pytest.fail(f"{name} in JSON output"))
    assert summary["games"] == 1 and summary["stderr_lines"] is None


def test_an_overflowing_value_is_an_error_naming_it(tmp_path):
    model = tmp_path / "big.json"
    model.write_text(json.dumps({"transitions": [[[1.0], [1.0]]], "rewards": [[1e308, 1e308]], "start": [1.0]}))
    err = assert_one_line_error(["analyze", str(model), "--objective", "discounted", "--discount", "0.99", "--json"])
    assert "J: the exact value is not a finite number (an overflow" in err, err


def test_json_lines_name_a_non_finite_field_instead_of_writing_nan():
    from covariant.cli.options import json_line

    assert json.loads(json_line({"J": 1.5, "runs": [{"gap": None}]})) == {"J": 1.5, "runs": [{"gap": None}]}
    with pytest.raises(ValueError, match=r"^runs\.1\.final_J: the result is not a finite number"):
        json_line({"J": 1.5, "runs": [{"final_J": 1.0}, {"final_J": float("-inf")}]})


def test_a_step_of_infinite_length_is_rejected_with_the_reason(tmp_path):
    code, out, err = run(["train", "two-state", "--iterations", "3", "--episodes", "5", "--horizon", "10", "--step",
                          "constant:1e308", "--out", str(tmp_path / "o"), "--json"])
    assert code == 0 and err == "", err
    history = [json.loads(line) for line in (tmp_path / "o" / "history.jsonl").read_text().splitlines()]
    assert not any(h["accepted"] for h in history)
    assert all("α = 1e+308" in h["reason"] for h in history), history[0]["reason"]
    assert json.loads(out)["theta"] == [0.0, 0.0, 0.0, 0.0]


def test_scales_whose_square_overflows_are_refused():
    with pytest.raises(ValueError, match=r"scale: \|λ\| must be <= 1e\+150"):
        TabularSoftmaxPolicy(2, 2, scale=1e308)
    for bad in (2.5, True, "2"):
        with pytest.raises(ValueError, match="n_observations: must be an integer >= 1"):
            TabularSoftmaxPolicy(bad, 2)
    policy = TabularSoftmaxPolicy(1, 2)
    for theta, message in (([1 + 2j, 0], "complex"), ([True, False], "bool"), (["1", "2"], "<U1")):
        with pytest.raises(ValueError, match=f"theta: expected real numbers, got dtype {message}"):
            policy.probs(theta)


def test_a_dense_metric_too_large_for_json_is_refused_before_it_is_built(tmp_path):
    n_obs = 2100  # 4,200 parameters: 17.6 M dense entries, over the 4.2 M limit
    O = np.zeros((2, n_obs))
    half = n_obs // 2
    O[0, :half], O[1, half:] = 1.0 / half, 1.0 / (n_obs - half)
    model = tmp_path / "wide.json"
    model.write_text(json.dumps({"transitions": np.full((2, 2, 2), 0.5).tolist(), "rewards": [[1, 0], [0, 2]],
                                 "start": [0.5, 0.5], "observations": O.tolist()}))
    err = assert_one_line_error(["analyze", str(model), "--json"])
    assert "metric: --json would write the dense 4200×4200 metric" in err and "--no-metric" in err, err
    code, out, err = run(["analyze", str(model), "--json", "--no-metric"])
    assert code == 0, err
    data = json.loads(out)
    assert "metric" not in data and len(data["natural_gradient"]) == 2 * n_obs
    assert abs(sum(data["observation_weights"]) - 1.0) < 1e-9  # the average objective's weights: a distribution
    estimate = ["estimate", str(model), "--episodes", "4", "--horizon", "5", "--json"]
    assert "--no-metric" in assert_one_line_error(estimate)
    code, out, err = run([*estimate, "--no-metric"])
    assert code == 0 and "metric" not in json.loads(out), err


def test_ctrl_c_in_library_code_reaches_the_cli_as_one_line(monkeypatch, capsys):
    import covariant.models

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(covariant.models, "load_model", interrupted)
    assert main(["analyze", "two-state"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("covariant: interrupted"), err


def test_board_place_names_a_piece_out_of_range():
    from covariant.tetris.board import Board
    board = Board()
    with pytest.raises(ValueError, match="^piece: must be 0–6"):
        board.place(7, 0, 0)
    with pytest.raises(ValueError, match="^piece: "):
        board.place(-1, 0, 0)


@pytest.mark.parametrize("kwargs, field", [({"n_states": 0}, "n_states"), ({"n_actions": 2.5}, "n_actions"),
                                           ({"n_observations": 0}, "n_observations"),
                                           ({"concentration": 0.0}, "concentration"),
                                           ({"concentration": float("nan")}, "concentration")])
def test_random_model_checks_its_arguments(kwargs, field):
    from covariant.models import random_model
    args = {"n_states": 3, "n_actions": 2, **kwargs}
    with pytest.raises(ValueError, match=f"^{field}: "):
        random_model(args.pop("n_states"), args.pop("n_actions"), np.random.default_rng(0), **args)
