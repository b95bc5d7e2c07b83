"""``covariant train --env``: outputs, config round trip, evaluations with an early stop, and one-line errors with
exit status 2."""

import json

import pytest

from covariant.cli import main


def strip(line):
    return {k: v for k, v in json.loads(line).items() if not k.startswith("wall_time") and k != "eval_seconds"}


def history(folder):
    return [strip(x) for x in (folder / "history.jsonl").read_text().splitlines()]


def test_train_env_writes_outputs_and_config_reproduces(tmp_path, capsys):
    """The saved config.toml, given back with --config, reproduces the run: the same history and θ."""
    out = tmp_path / "run"
    args = ["train", "--env", "CartPole-v1", "--iterations", "3", "--episodes", "4", "--num-envs", "2",
            "--step", "metric-length:4", "--seed", "2", "--eval-episodes", "3", "--out", str(out)]
    assert main(args + ["--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    for name in ("history.jsonl", "theta.json", "config.toml", "learning.png", "evaluations.json"):
        assert (out / name).exists(), name
    evaluations = json.loads((out / "evaluations.json").read_text())["evaluations"]
    assert len(evaluations) == 1 and evaluations[0]["iteration"] == 2 and evaluations[0]["episodes"] == 3
    assert len(first["theta"]) == 8 and first["final"]["eval_return"] == evaluations[0]["mean_return"]
    config = (out / "config.toml").read_text()
    assert 'env = "CartPole-v1"' in config and 'step = "metric-length:4"' in config and "num-envs = 2" in config
    again = tmp_path / "again"
    assert main(["train", "--config", str(out / "config.toml"), "--out", str(again), "--json"]) == 0
    second = json.loads(capsys.readouterr().out)
    assert second["theta"] == first["theta"]
    assert len(history(out)) == 3 and history(out) == history(again)
    # a flag overrides the file: another seed, other episodes
    other = tmp_path / "other"
    assert main(["train", "--config", str(out / "config.toml"), "--seed", "3", "--out", str(other), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["theta"] != first["theta"]


def test_train_env_stops_at_the_target_return(tmp_path, capsys):
    """--eval-episodes/--eval-every/--target-return: the run stops after the first evaluation that reaches the
    target, records where, and writes every evaluation made."""
    out = tmp_path / "target"
    assert main(["train", "--env", "CartPole-v1", "--iterations", "40", "--episodes", "10", "--num-envs", "5",
                 "--step", "metric-length:4", "--seed", "3", "--eval-episodes", "5", "--eval-every", "2",
                 "--target-return", "60", "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    records = history(out)
    assert len(records) < 40 and result["solved_at"] == len(records) - 1 == result["final"]["iteration"]
    assert result["final"]["target_reached"] is True and result["final"]["eval_return"] >= 60
    evaluations = json.loads((out / "evaluations.json").read_text())["evaluations"]
    assert [e["iteration"] for e in evaluations] == list(range(1, len(records), 2))
    assert all(e["mean_return"] < 60 for e in evaluations[:-1]) and evaluations[-1]["mean_return"] >= 60


def test_train_env_on_lqr_with_box_actions(tmp_path, capsys):
    out = tmp_path / "lqr"
    assert main(["train", "--env", "covariant/LQR-v0", "--iterations", "2", "--episodes", "5",
                 "--init-log-std", "-0.5", "--step", "metric-length:0.1", "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    final = result["final"]
    assert "exact_J" in final and final["steps"] == 100 and final["total_steps"] == 200
    assert result["final_exact_J"] is not None and len(result["theta"]) == 2


@pytest.mark.parametrize("extra, message", [
    (["--env", "NoSuchEnv-v9"], "env: 'NoSuchEnv-v9' is not a registered"),
    (["--env", "CartPole-v1", "--kernel", "numba"], "kernel: does not apply to a Gymnasium environment"),
    (["--env", "CartPole-v1", "--backend", "numba"], "argument --backend: invalid choice: 'numba'"),
    (["--env", "CartPole-v1", "--features", "wavelet"], "features: unknown kind 'wavelet'"),
    (["--env", "CartPole-v1", "--features", "fourier:8:1,2:std"], "features: 'fourier:8:1,2:std' gives 2 bandwidths"),
    (["--env", "CartPole-v1", "--objective", "average"], "objective: environments are episodic"),
    (["--env", "CartPole-v1", "--objective", "discounted", "--discount", "0.9", "--termination", "geometric"],
     "termination: environments end episodes themselves"),
    (["--env", "CartPole-v1", "--target-return", "100"], "target-return: needs evaluations"),
    (["--env", "CartPole-v1", "--theta", "1,2"], "theta: expected 8 finite values"),
    (["--env", "FrozenLake-v1"], "observation space"),
    (["two-state", "--env", "CartPole-v1"], "model: does not apply to a Gymnasium environment"),
])
def test_train_env_errors(tmp_path, capsys, extra, message):
    rc = main(["train", *extra, "--iterations", "1", "--episodes", "2", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()  # refused before anything is written
