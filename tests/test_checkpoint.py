"""Checkpoint and resume: atomic, verified, and a SIGKILLed run resumed ends bit-identical to an unbroken one."""

import hashlib
import io
import json
import os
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

from covariant.algorithms.train import TrainConfig, train
from covariant.checkpoint import TrainState, _manifest_digest, load_checkpoint, model_fingerprint, save_checkpoint
from covariant.cli import main
from covariant.models import random_model
from covariant.policies import TabularSoftmaxPolicy

SETTINGS = {"model": "m.json", "out": "x"}


def comparable(history):
    """History records without the wall time (the only field that may differ between runs)."""
    return [{k: v for k, v in h.items() if k != "wall_time"} for h in history]


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "covariant.cli", *args], capture_output=True, text=True,
                          timeout=120, check=False)


def read_outputs(out):
    history = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    return json.loads((out / "theta.json").read_text())["theta"], comparable(history)


def small_run(iterations, **kw):
    model = random_model(3, 2, np.random.default_rng(1))
    policy = TabularSoftmaxPolicy(3, 2)
    config = TrainConfig(objective="finite", horizon=6, iterations=iterations, episodes=30, seed=4,
                         step_rule="metric-length", **kw)
    return model, policy, config


def test_train_resumed_from_any_checkpoint_equals_unbroken_run(tmp_path):
    model, policy, config = small_run(9)
    saved = []
    full = train(model, policy, np.zeros(6), config, on_checkpoint=saved.append, checkpoint_every=4)
    assert [s.iteration for s in saved] == [4, 8, 9]
    for state in saved[:2]:
        save_checkpoint(tmp_path, state, SETTINGS, model_fingerprint(model))
        loaded = load_checkpoint(tmp_path).state
        assert loaded.theta.tobytes() == state.theta.tobytes()
        assert loaded.history == state.history and loaded.stream_seed == 4
        resumed = train(model, policy, np.full(6, 99.0), config, start=loaded)  # θ₀ ignored on resume
        assert resumed.theta.tobytes() == full.theta.tobytes()
        assert comparable(resumed.history) == comparable(full.history)
    assert len(list(tmp_path.glob("state-*.npz"))) == 1  # older array files removed


def test_sigkilled_cli_run_resumes_bit_identical(tmp_path):
    model = random_model(4, 3, np.random.default_rng(2), n_observations=3)
    (tmp_path / "m.json").write_text(json.dumps(model.to_mapping()))
    common = ["train", str(tmp_path / "m.json"), "--objective", "discounted", "--discount", "0.9",
              "--iterations", "30",
              "--episodes", "200", "--seed", "7", "--step", "backtracking:0.1"]
    whole = tmp_path / "whole"
    done = run_cli(*common, "--out", str(whole), "--json")
    assert done.returncode == 0, done.stderr

    broken = tmp_path / "broken"
    proc = subprocess.Popen([sys.executable, "-m", "covariant.cli", *common, "--out", str(broken), "--json",
                             "--checkpoint-every", "3"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifest = broken / "checkpoint" / "checkpoint.json"
    deadline = time.time() + 90
    while time.time() < deadline and proc.poll() is None:
        if manifest.exists() and json.loads(manifest.read_text())["iteration"] >= 6:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run finished before it could be killed; make it longer"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    stopped_at = load_checkpoint(broken).state.iteration
    assert 6 <= stopped_at < 30 and not (broken / "theta.json").exists()
    resumed = run_cli("train", "--resume", str(broken), "--json")
    assert resumed.returncode == 0, resumed.stderr
    theta_a, history_a = read_outputs(whole)
    theta_b, history_b = read_outputs(broken)
    assert np.array(theta_a).tobytes() == np.array(theta_b).tobytes()
    assert history_a == history_b and len(history_b) == 30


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
    "truncated manifest": (lambda d, m, f: (d / "checkpoint.json").write_text(json.dumps(m)[:57]), "not valid JSON"),
    "manifest not an object": (lambda d, m, f: (d / "checkpoint.json").write_text("[1, 2]"), "JSON object"),
    "foreign format": (lambda d, m, f: rewrite(d, {**m, "format": "other-tool"}), "not a covariant checkpoint"),
    "future version": (lambda d, m, f: rewrite(d, {**m, "version": 2}), "version 2 is not supported"),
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
    model = random_model(3, 2, np.random.default_rng(3))
    (tmp_path / "m.json").write_text(json.dumps(model.to_mapping()))
    out = tmp_path / "run"
    assert main(["train", str(tmp_path / "m.json"), "--out", str(out), "--iterations", "3", "--episodes", "5",
                 "--checkpoint-every", "2", "--json"]) == 0
    capsys.readouterr()
    other = random_model(3, 2, np.random.default_rng(4))
    (tmp_path / "m.json").write_text(json.dumps(other.to_mapping()))  # the model changed under the checkpoint
    cases = [(["train", "--resume", str(out)], "is not the one checkpoint"),
             (["train", "--resume", str(tmp_path / "nowhere")], "does not exist"),
             (["train", "--resume", str(tmp_path)], "no checkpoint.json"),
             (["train", "--resume", str(out), "--episodes", "9"], "drop --episodes"),
             (["train", "two-state", "--out", str(tmp_path / "o"), "--checkpoint-every", "0"], "checkpoint_every")]
    for argv, message in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, err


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
