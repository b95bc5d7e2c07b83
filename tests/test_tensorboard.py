"""TensorBoard event files beside history.jsonl (covariant.tensorboard): read back with TensorBoard's own reader and
compared with the history; how they fit the output-folder rules (not hashed, rebuilt on resume, refused cleanly)."""

import json

import numpy as np
import pytest

pytest.importorskip("tensorboard")

from tensorboard.backend.event_processing import event_accumulator  # noqa: E402

from covariant.cli import main  # noqa: E402
from covariant.training import resume, train  # noqa: E402
from history_records import Crash, crash_at  # noqa: E402

FAST = ["train", "two-state", "--iterations", "5", "--episodes", "6", "--horizon", "10", "--seed", "2"]
TAGS = ("J", "exact_J", "step_metric_length", "kl", "solver_residual", "wall_time_total", "total_steps", "accepted")


def read_events(folder):
    """{tag: [(step, value), ...]} by TensorBoard's EventAccumulator (every scalar kept)."""
    acc = event_accumulator.EventAccumulator(str(folder), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def history(folder):
    return [json.loads(line) for line in (folder / "history.jsonl").read_text().splitlines()]


def check_against_history(events, records, tags):
    for tag in tags:
        expected = [(h["iteration"], np.float32(float(h[tag]))) for h in records if h.get(tag) is not None]
        assert expected, tag
        assert [(s, np.float32(v)) for s, v in events[tag]] == expected, tag


def test_cli_writes_the_history_as_scalars_outside_the_hashed_outputs(tmp_path):
    out = tmp_path / "run"
    assert main([*FAST, "--out", str(out)]) == 0
    files = list((out / "tensorboard").iterdir())
    assert len(files) == 1 and files[0].name.startswith("events.out.tfevents.")
    records = history(out)
    assert len(records) == 5
    check_against_history(read_events(out / "tensorboard"), records, TAGS)
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["state"] == "complete" and not any(name.startswith("tensorboard") for name in manifest["files"])
    quiet = tmp_path / "quiet"
    assert main([*FAST, "--no-tensorboard", "--out", str(quiet)]) == 0
    assert not (quiet / "tensorboard").exists() and "tensorboard = false" in (quiet / "config.toml").read_text()


def test_evaluation_returns_are_logged(tmp_path):
    out = tmp_path / "cartpole"
    assert main(["train", "--env", "CartPole-v1", "--iterations", "3", "--episodes", "4", "--num-envs", "2",
                 "--eval-episodes", "2", "--eval-every", "1", "--out", str(out)]) == 0
    records = history(out)
    assert all("eval_return" in h for h in records)
    check_against_history(read_events(out / "tensorboard"), records, ("J", "eval_return", "kl", "solver_residual"))


def test_resume_rebuilds_the_log_from_the_checkpoint(tmp_path):
    options = dict(model="two-state", objective="finite", horizon=10, iterations=6, episodes=6, seed=4)
    unbroken = train(**options)
    out = tmp_path / "run"

    with pytest.raises(Crash):  # at iteration 4: logged up to iteration 4, checkpointed after iteration 3
        train(**options, out=str(out), checkpoint_every=2, callbacks=[crash_at(4)])
    assert [s for s, _ in read_events(out / "tensorboard")["J"]] == [0, 1, 2, 3, 4]
    resumed, _ = resume(out)
    assert resumed.theta.tobytes() == unbroken.theta.tobytes()
    events = read_events(out / "tensorboard")
    assert [s for s, _ in events["J"]] == list(range(6))  # each iteration once: the orphaned 4 was dropped
    check_against_history(events, unbroken.history, ("J", "step_metric_length", "kl", "solver_residual"))


def test_tensorboard_asked_for_without_the_package_is_refused_before_writing(tmp_path, capsys, monkeypatch):
    import covariant.tensorboard as tb
    monkeypatch.setattr(tb, "tensorboard_available", lambda: False)
    out = tmp_path / "run"
    assert main([*FAST, "--tensorboard", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "tensorboard: needs the tensorboard package" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert main([*FAST, "--out", str(out)]) == 0  # unset: runs without it
    assert not (out / "tensorboard").exists()
