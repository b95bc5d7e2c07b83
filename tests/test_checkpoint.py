"""Checkpoint and resume: atomic, verified, and a SIGKILLed run resumed ends bit-identical to an unbroken one."""

import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from covariant.checkpoint import (
    CHECKPOINT_VERSION,
    TrainState,
    _manifest_digest,
    checkpoint_dir,
    load_checkpoint,
    save_checkpoint,
)
from covariant.cli import main
from covariant.models import random_model
from covariant.problems import build_run
from covariant.training import resume, settings_from, train
from history_records import comparable

SETTINGS = {"model": "m.json", "out": "x"}


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "covariant.cli", *args], capture_output=True, text=True,
                          timeout=120, check=False)


def read_outputs(out):
    history = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    return json.loads((out / "theta.json").read_text())["theta"], comparable(history)


def write_model(path, seed, **kw):
    path.write_text(json.dumps(random_model(3 if not kw else 4, 2 if not kw else 3, np.random.default_rng(seed),
                                            **kw).to_mapping()))
    return str(path)


def fingerprint(settings):
    parts = build_run(settings)
    parts.close()
    return parts.fingerprint


def test_train_resumed_from_any_checkpoint_equals_unbroken_run(tmp_path):
    out = tmp_path / "run"
    settings = settings_from(dict(model=write_model(tmp_path / "m.json", 1), objective="finite", horizon=6,
                                  iterations=9, episodes=30, seed=4, step="metric-length", checkpoint_every=4,
                                  out=str(out)))
    copies = {}

    def copy_checkpoint(state):  # callbacks run before the checkpoint of their iteration is written
        if state.iteration in (4, 8):
            copies[state.iteration] = shutil.copytree(checkpoint_dir(out), tmp_path / f"at{state.iteration}" /
                                                      "checkpoint")

    full = train(settings, callbacks=[copy_checkpoint])
    last = load_checkpoint(out)
    assert last.state.iteration == 9 and last.state.theta.tobytes() == full.theta.tobytes()
    assert last.state.history == full.history and last.problem_sha256 == fingerprint(settings)
    assert len(list(checkpoint_dir(out).glob("state-*.npz"))) == 1  # older array files removed
    for done, folder in copies.items():
        loaded = load_checkpoint(folder)
        assert loaded.state.iteration == done and loaded.state.history == full.history[:done]
        assert loaded.state.stream_seed == 4 and loaded.settings == settings
        assert loaded.state.total_steps == full.history[done - 1]["total_steps"]
        resumed = train({**loaded.settings, "theta": [99.0] * 6, "out": None}, start=loaded.state)  # θ₀ ignored
        assert resumed.theta.tobytes() == full.theta.tobytes()
        assert comparable(resumed.history) == comparable(full.history)
        again, checkpoint = resume(folder.parent)  # continues into at<done>/, checkpointing as it goes
        assert checkpoint.state.iteration == done and again.settings["out"] == str(folder.parent)
        assert again.theta.tobytes() == full.theta.tobytes()
        assert comparable(again.history) == comparable(full.history)
        assert load_checkpoint(folder).state.iteration == 9


def killed_run_command(problem, tmp_path):
    """A run of a second or so after its start-up, with a step check on every iteration and evaluations."""
    if problem == "model":
        return ["train", write_model(tmp_path / "m.json", 2, n_observations=3), "--objective", "discounted",
                "--discount", "0.9", "--iterations", "30", "--episodes", "1000", "--seed", "7", "--step",
                "backtracking:0.1"]
    if problem == "continue":  # a network whose copies' episodes run on across batches, saved in the checkpoints
        return ["train", "--env", "CartPole-v1", "--policy", "mlp:8", "--baseline", "value", "--value-function",
                "mlp:8", "--truncation", "bootstrap", "--num-envs", "2", "--batch-steps", "1000", "--batch-end",
                "continue", "--iterations", "30", "--eval-episodes", "2", "--eval-every", "3", "--step",
                "backtracking:0.1", "--seed", "5"]
    if problem == "env":
        return ["train", "--env", "CartPole-v1", "--horizon", "100", "--episodes", "20", "--num-envs", "2",
                "--iterations", "30", "--eval-episodes", "2", "--eval-every", "3", "--step", "backtracking:0.1",
                "--seed", "5"]
    return ["tetris", "train", "--features", "dellacherie", "--board", "6x8", "--episodes", "200", "--iterations",
            "25", "--eval-episodes", "2", "--eval-every", "3", "--step", "backtracking:0.1", "--seed", "5"]


@pytest.mark.parametrize("problem", ["model", "env", "continue", "tetris"])
def test_sigkilled_cli_run_resumes_bit_identical(tmp_path, capsys, problem):
    if problem == "continue":
        pytest.importorskip("torch")
    common = killed_run_command(problem, tmp_path)
    iterations = int(common[common.index("--iterations") + 1])
    whole = tmp_path / "whole"
    assert main([*common, "--out", str(whole), "--json"]) == 0  # the unbroken run, in this process

    broken = tmp_path / "broken"
    proc = subprocess.Popen([sys.executable, "-m", "covariant.cli", *common, "--out", str(broken), "--json",
                             "--checkpoint-every", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifest = broken / "checkpoint" / "checkpoint.json"
    deadline = time.time() + 90
    while time.time() < deadline and proc.poll() is None:  # past the first evaluation (after iteration 2)
        if manifest.exists() and json.loads(manifest.read_text())["iteration"] >= 4:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the run finished before it could be killed; make it longer"
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    stopped_at = load_checkpoint(broken).state.iteration
    assert 4 <= stopped_at < iterations and not (broken / "theta.json").exists()
    command = common[:2] if problem == "tetris" else common[:1]
    assert main([*command, "--resume", str(broken), "--json"]) == 0
    capsys.readouterr()
    theta_a, history_a = read_outputs(whole)
    theta_b, history_b = read_outputs(broken)
    assert np.array(theta_a).tobytes() == np.array(theta_b).tobytes()
    assert history_a == history_b and len(history_b) == iterations
    assert sum(h["accepted"] for h in history_a) > iterations // 2
    if problem != "model":
        evaluations = [json.loads((out / "evaluations.json").read_text())["evaluations"] for out in (whole, broken)]
        assert [(e["iteration"], e["mean_return"]) for e in evaluations[0]] == \
            [(e["iteration"], e["mean_return"]) for e in evaluations[1]]
        assert len(evaluations[0]) == iterations // 3 + (iterations % 3 != 0)
    if problem == "tetris":
        weights = [json.loads((out / "weights.json").read_text())["weights"] for out in (whole, broken)]
        assert weights[0] == weights[1] == theta_a


def test_killed_during_writes_never_leaves_a_half_checkpoint(tmp_path):
    """Kill a run that checkpoints every iteration at several moments; what is left always loads and verifies."""
    common = ["train", "two-state", "--iterations", "400", "--episodes", "4", "--horizon", "20",
              "--checkpoint-every", "1", "--no-exact", "--json"]
    for k, delay in enumerate((0.0, 0.013, 0.029, 0.047)):
        out = tmp_path / f"run{k}"
        manifest = out / "checkpoint" / "checkpoint.json"
        proc = subprocess.Popen([sys.executable, "-m", "covariant.cli", *common, "--out", str(out)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 60
        while not manifest.exists() and time.time() < deadline:
            time.sleep(0.002)
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait() == -signal.SIGKILL
        state = load_checkpoint(out).state
        assert 1 <= len(state.history) == state.iteration < 400
        assert len(list((out / "checkpoint").glob("state-*.npz"))) <= 2  # the live one (and one being replaced)


def test_a_failed_write_leaves_the_previous_checkpoint(tmp_path):
    state = TrainState(3, np.arange(4.0), tuple({"iteration": k, "J": 1.0} for k in range(3)), 30, 5)
    save_checkpoint(tmp_path, state, SETTINGS, "abc")
    bad = TrainState(4, np.arange(4.0) + 1, state.history + ({"iteration": 3, "J": float("nan")},), 40, 5)
    with pytest.raises(ValueError, match="checkpoint: cannot write"):
        save_checkpoint(tmp_path, bad, SETTINGS, "abc")
    loaded = load_checkpoint(tmp_path)
    assert loaded.state.iteration == 3 and loaded.state.theta.tolist() == [0, 1, 2, 3]
    assert len(list(tmp_path.glob("*.npz"))) == 1


def make_checkpoint(tmp_path):
    state = TrainState(2, np.array([0.5, -1.5]), ({"iteration": 0}, {"iteration": 1}), 20, 1)
    save_checkpoint(tmp_path, state, SETTINGS, "abc")
    manifest = json.loads((tmp_path / "checkpoint.json").read_text())
    return manifest, tmp_path / manifest["arrays"]["file"]


def rewrite(tmp_path, manifest):
    """Write a changed manifest, re-sealed with its digest (so the later checks are the ones tested)."""
    (tmp_path / "checkpoint.json").write_text(json.dumps({**manifest, "manifest_sha256": _manifest_digest(manifest)}))


def npz_with(path, **arrays):
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    path.write_bytes(buffer.getvalue())
    return hashlib.sha256(buffer.getvalue()).hexdigest()


CORRUPTIONS = {
    "wrongly typed setting": (lambda d, m, f: rewrite(d, {**m, "settings": {**m["settings"], "episodes": "9"}}),
                              "settings: .*episodes: expected an integer, got '9'|episodes: expected an integer"),
    "unknown setting": (lambda d, m, f: rewrite(d, {**m, "settings": {**m["settings"], "leap": 1}}),
                        "unknown setting 'leap'"),
    "truncated manifest": (lambda d, m, f: (d / "checkpoint.json").write_text(json.dumps(m)[:57]), "not valid JSON"),
    "manifest not an object": (lambda d, m, f: (d / "checkpoint.json").write_text("[1, 2]"), "JSON object"),
    "foreign format": (lambda d, m, f: rewrite(d, {**m, "format": "other-tool"}), "not a covariant checkpoint"),
    "future version": (lambda d, m, f: rewrite(d, {**m, "version": CHECKPOINT_VERSION + 1}),
                       f"version {CHECKPOINT_VERSION + 1} is not supported"),
    "version 1 (before the one pipeline)": (lambda d, m, f: rewrite(d, {**m, "version": 1}),
                                            "version 1 is not supported"),
    "missing key": (lambda d, m, f: rewrite(d, {k: v for k, v in m.items() if k != "rng"}), "missing 'rng'"),
    "wrong type": (lambda d, m, f: rewrite(d, {**m, "iteration": "2"}), "'iteration' has the wrong type"),
    "short history": (lambda d, m, f: rewrite(d, {**m, "history": m["history"][:1]}), "one record per iteration"),
    "flipped byte": (lambda d, m, f: f.write_bytes(f.read_bytes()[:-30] + b"X" + f.read_bytes()[-29:]),
                     "SHA-256 does not match"),
    "missing arrays": (lambda d, m, f: f.unlink(), "cannot read"),
    "path in file name": (lambda d, m, f: rewrite(d, {**m, "arrays": {**m["arrays"], "file": "../x.npz"}}),
                          "not a plain .npz name"),
    "pickled object array": (lambda d, m, f: rewrite(d, {**m, "arrays": {**m["arrays"], "sha256": npz_with(
        f, theta=np.array([{"a": 1}, None], dtype=object))}}), "unreadable"),
    "wrong theta size": (lambda d, m, f: rewrite(d, {**m, "arrays": {**m["arrays"], "sha256": npz_with(
        f, theta=np.zeros(3))}}), "theta must be 2 finite float64"),
    "non-finite theta": (lambda d, m, f: rewrite(d, {**m, "arrays": {**m["arrays"], "sha256": npz_with(
        f, theta=np.array([np.inf, 0.0]))}}), "theta must be 2 finite"),
    "edited value": (lambda d, m, f: (d / "checkpoint.json").write_text(
        json.dumps({**m, "total_steps": 21})), "manifest's SHA-256 does not match"),
    "edited history": (lambda d, m, f: (d / "checkpoint.json").write_text(
        json.dumps(m).replace('"iteration": 1}', '"iteration": 1, "J": 2.0}')), "manifest's SHA-256 does not match"),
    "NaN in manifest": (lambda d, m, f: (d / "checkpoint.json").write_text(
        json.dumps(m).replace('"total_steps": 20', '"total_steps": NaN')), "not valid JSON"),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_corrupted_or_foreign_checkpoints_are_refused(tmp_path, name):
    manifest, npz = make_checkpoint(tmp_path)
    corrupt, message = CORRUPTIONS[name]
    corrupt(tmp_path, manifest, npz)
    with pytest.raises(ValueError, match=message):
        load_checkpoint(tmp_path)


def test_cli_refuses_bad_resumes_with_one_line(tmp_path, capsys):
    model_file = write_model(tmp_path / "m.json", 3)
    out = tmp_path / "run"
    assert main(["train", model_file, "--out", str(out), "--iterations", "3", "--episodes", "5",
                 "--checkpoint-every", "2", "--json"]) == 0
    capsys.readouterr()
    assert load_checkpoint(out).state.iteration == 3  # the last iteration is always checkpointed
    write_model(tmp_path / "m.json", 4)  # the model changed under the checkpoint
    # a checkpoint whose settings describe another problem than the one it was written for (a Tetris run's
    # settings sealed with the finite model's fingerprint)
    foreign = tmp_path / "foreign"
    tetris = settings_from({"problem": "tetris", "features": "dellacherie", "board": "6x8", "iterations": 3,
                            "episodes": 4, "out": str(foreign)})
    save_checkpoint(foreign / "checkpoint", load_checkpoint(out).state, tetris, load_checkpoint(out).problem_sha256)
    # a checkpoint written through the Python API with no output folder in its settings
    bare = tmp_path / "bare"
    save_checkpoint(bare, load_checkpoint(out).state, {**load_checkpoint(out).settings, "out": None},
                    load_checkpoint(out).problem_sha256)
    cases = [(["train", "--resume", str(out)], "is not the one checkpoint"),
             (["tetris", "train", "--resume", str(foreign)], "has no run.json: not the folder of a covariant run"),
             (["train", "--resume", str(bare)], "is not in the 'checkpoint' folder of a run folder"),
             (["train", "--resume", str(tmp_path / "nowhere")], "does not exist"),
             (["train", "--resume", str(tmp_path)], "no checkpoint.json"),
             (["train", "--resume", str(out), "--episodes", "9"], "drop --episodes"),
             (["train", "two-state", "--out", str(tmp_path / "o"), "--checkpoint-every", "-1"],
              "checkpoint-every: must be >= 0")]
    for argv, message in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.sampled_from(["manifest", "arrays"]), st.sampled_from(["flip", "truncate", "insert", "delete"]),
       st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 255))
def test_any_byte_corruption_is_refused_or_harmless(target, op, where, byte):
    """Random damage to either file: the load fails with a checkpoint error, or (whitespace) reads the same."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        history = tuple({"iteration": k, "J": 0.1 * k, "reason": "ok"} for k in range(3))
        state = TrainState(3, np.array([0.25, -1.0, 3.5]), history, 30, 9)
        save_checkpoint(folder, state, {"model": "m.json", "out": "x", "theta": [0.0, 0.0, 0.0]}, "abc")
        path = folder / "checkpoint.json" if target == "manifest" else next(folder.glob("state-*.npz"))
        blob = bytearray(path.read_bytes())
        i = int(where * len(blob))
        if op == "flip":
            blob[i] ^= byte or 1
        elif op == "truncate":
            del blob[i:]
        elif op == "insert":
            blob.insert(i, byte)
        else:
            del blob[i]
        path.write_bytes(bytes(blob))
        try:
            loaded = load_checkpoint(folder)
        except ValueError as exc:
            assert str(exc).startswith("checkpoint '") and "\n" not in str(exc)
            return
        assert target == "manifest" and bytes(blob).decode("utf-8", "replace").strip()
        assert loaded.state.theta.tobytes() == state.theta.tobytes() and loaded.state.history == history
        assert (loaded.state.iteration, loaded.state.total_steps, loaded.state.stream_seed) == (3, 30, 9)
