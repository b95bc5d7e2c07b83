"""``covariant train --env``: outputs, config round trip, and one-line errors with exit status 2."""

import json

import pytest

from covariant.cli import main


def test_train_env_writes_outputs_and_config_reproduces(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--env", "CartPole-v1", "--iterations", "3", "--episodes", "4", "--num-envs", "2",
            "--step", "metric-length:4", "--seed", "2", "--eval-episodes", "3", "--out", str(out)]
    assert main(args + ["--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    for name in ("history.jsonl", "theta.json", "config.toml", "learning.png", "evaluations.json"):
        assert (out / name).exists(), name
    assert len(first["evaluations"]) == 1 and len(first["theta"]) == 8
    again = tmp_path / "again"
    assert main(["train", "--config", str(out / "config.toml"), "--out", str(again), "--json"]) == 0
    second = json.loads(capsys.readouterr().out)
    assert second["theta"] == first["theta"]
    strip = lambda line: {k: v for k, v in json.loads(line).items() if k not in ("wall_time", "eval_seconds")}
    assert [strip(x) for x in (out / "history.jsonl").read_text().splitlines()] == \
        [strip(x) for x in (again / "history.jsonl").read_text().splitlines()]


def test_train_env_on_lqr_with_box_actions(tmp_path, capsys):
    out = tmp_path / "lqr"
    assert main(["train", "--env", "covariant/LQR-v0", "--iterations", "2", "--episodes", "5",
                 "--init-log-std", "-0.5", "--step", "metric-length:0.1", "--out", str(out), "--json"]) == 0
    final = json.loads(capsys.readouterr().out)["final"]
    assert "exact_J" in final and final["steps"] == 100


@pytest.mark.parametrize("extra, message", [
    (["--env", "NoSuchEnv-v9"], "env: 'NoSuchEnv-v9' is not a registered"),
    (["--env", "CartPole-v1", "--backend", "numba"], "backend: not available with --env"),
    (["--env", "CartPole-v1", "--features", "wavelet"], "features: unknown kind 'wavelet'"),
    (["--env", "CartPole-v1", "--objective", "average"], "objective: environments are episodic"),
    (["--env", "CartPole-v1", "--theta", "1,2"], "theta: expected 8 parameter(s)"),
    (["--env", "FrozenLake-v1"], "observation space"),
    (["two-state", "--env", "CartPole-v1"], "model: not available with --env"),
])
def test_train_env_errors(tmp_path, capsys, extra, message):
    rc = main(["train", *extra, "--iterations", "1", "--episodes", "2", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
