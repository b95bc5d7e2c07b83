"""An output folder belongs to one run (covariant.outputs): refused when not empty, replaced only with --overwrite and
only once the new outputs are in place, committed as a whole, resumed only by its own checkpoint."""

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np

import covariant.reporting
from covariant.checkpoint import TrainState, load_checkpoint, save_checkpoint
from covariant.cli import main

FAST = ["train", "two-state", "--iterations", "4", "--episodes", "5", "--horizon", "10", "--json"]


def snapshot(folder):
    """Every file under ``folder`` (relative name → bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def one_line(capsys):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_a_non_empty_folder_is_refused_before_any_work_and_left_as_it_was(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*FAST, "--out", str(out)]) == 0
    capsys.readouterr()
    before = snapshot(out)
    assert main([*FAST, "--out", str(out)]) == 2
    err = one_line(capsys)
    assert f"out: '{out}' is not empty" in err and "--overwrite" in err and "--resume" in err
    assert snapshot(out) == before
    loose = tmp_path / "notes"
    loose.mkdir()
    (loose / "mine.txt").write_text("keep me")
    assert main(["reproduce", "two-state", "--iterations", "5", "--out", str(loose)]) == 2
    assert "is not empty (it holds mine.txt)" in one_line(capsys)
    assert snapshot(loose) == {"mine.txt": b"keep me"}


def test_run_json_lists_every_output_with_its_hash(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*FAST, "--out", str(out), "--checkpoint-every", "2"]) == 0
    capsys.readouterr()
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["state"] == "complete" and manifest["iterations"] == 4
    names = {p.name for p in out.iterdir() if p.is_file() and p.name != "run.json"}
    assert set(manifest["files"]) == names == {"history.jsonl", "theta.json", "config.toml", "learning.png"}
    for name, digest in manifest["files"].items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == digest
    assert load_checkpoint(out).run_id == manifest["run_id"]


def test_overwrite_replaces_the_old_run_and_its_stale_checkpoint(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*FAST, "--out", str(out), "--checkpoint-every", "1", "--seed", "1"]) == 0
    old_id = json.loads((out / "run.json").read_text())["run_id"]
    assert main([*FAST, "--out", str(out), "--overwrite", "--seed", "2"]) == 0
    capsys.readouterr()
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["run_id"] != old_id and not (out / "checkpoint").exists()
    live = ["tensorboard"] if (out / "tensorboard").exists() else []  # the live log (when the package is there)
    assert sorted(p.name for p in out.iterdir()) == sorted([*manifest["files"], "run.json", *live])
    assert all(len(list((out / name).iterdir())) == 1 for name in live)  # the old run's log went with it
    assert main(["train", "--resume", str(out)]) == 2  # nothing of the old run can be resumed any more
    assert "no checkpoint.json" in one_line(capsys)


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device", "learning.png")


def test_a_full_disk_leaves_the_previous_complete_set(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    assert main([*FAST, "--out", str(out), "--seed", "1"]) == 0
    capsys.readouterr()
    before = snapshot(out)
    monkeypatch.setattr(covariant.reporting, "atomic_write", _no_space)  # the plot, the last output, fails
    assert main([*FAST, "--out", str(out), "--overwrite", "--seed", "2"]) == 1
    err = one_line(capsys)
    assert "No space left on device" in err
    assert snapshot(out) == before  # restored: the same files, byte for byte, and nothing else
    fresh = tmp_path / "fresh"
    assert main([*FAST, "--out", str(fresh)]) == 1
    one_line(capsys)
    assert not fresh.exists()  # a failed run into a new folder leaves no folder


def test_resume_refuses_a_foreign_a_moved_and_a_stale_checkpoint(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        assert main([*FAST, "--out", str(out), "--checkpoint-every", "1"]) == 0
    capsys.readouterr()
    ids = {out: json.loads((out / "run.json").read_text())["run_id"] for out in (a, b)}
    foreign = tmp_path / "foreign"
    shutil.copytree(b, foreign)
    shutil.rmtree(foreign / "checkpoint")
    shutil.copytree(a / "checkpoint", foreign / "checkpoint")
    assert main(["train", "--resume", str(foreign)]) == 2
    assert f"belongs to run {ids[a]}, not to run {ids[b]}" in one_line(capsys)
    moved = tmp_path / "moved"
    shutil.copytree(b / "checkpoint", moved)
    assert main(["train", "--resume", str(moved)]) == 2
    assert "is not in the 'checkpoint' folder of a run folder" in one_line(capsys)
    ckpt = load_checkpoint(b)
    old = ckpt.state
    stale = TrainState(2, old.theta, old.history[:2], old.history[1]["total_steps"], old.stream_seed)
    save_checkpoint(b / "checkpoint", stale, ckpt.settings, ckpt.problem_sha256, ckpt.run_id)
    assert main(["train", "--resume", str(b / "checkpoint")]) == 2
    assert "is stale (iteration 2; the outputs in" in one_line(capsys)


def test_outputs_honour_the_umask_and_stray_temporaries_are_removed(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    script = "import os, sys; os.umask(0o027); from covariant.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run([sys.executable, "-c", script, *FAST, "--out", str(out), "--checkpoint-every", "1"],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    modes = {p.name: p.stat().st_mode & 0o777 for p in out.rglob("*") if p.is_file()}
    assert set(modes.values()) == {0o640}, modes
    for stray in (out / ".history.jsonl.x1y2.tmp", out / "checkpoint" / ".checkpoint.json.z3.tmp"):
        stray.write_text("left by a killed run")
    (out / ".staging-0123").mkdir()
    proc = subprocess.run([sys.executable, "-m", "covariant.cli", "train", "--resume", str(out), "--json"],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert not [p for p in out.rglob(".*") if p.name.endswith(".tmp") or p.name.startswith(".staging-")]


def _default_sigint() -> None:
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_is_one_line_and_the_run_resumes_bit_identical(tmp_path, capsys):
    common = ["train", "two-state", "--iterations", "500", "--episodes", "20", "--horizon", "20", "--seed", "3",
              "--json"]
    whole = tmp_path / "whole"
    assert main([*common, "--out", str(whole)]) == 0
    capsys.readouterr()
    broken = tmp_path / "broken"
    # A terminal's Ctrl-C reaches a process whose SIGINT is neither ignored nor blocked; by this point of the suite
    # the test process may have it ignored or blocked (earlier tests' libraries), and the child would inherit that.
    proc = subprocess.Popen([sys.executable, "-m", "covariant.cli", *common, "--out", str(broken),
                             "--checkpoint-every", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)
    manifest = broken / "checkpoint" / "checkpoint.json"
    deadline = time.time() + 90
    while time.time() < deadline and proc.poll() is None:
        if manifest.exists() and json.loads(manifest.read_text())["iteration"] >= 3:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the run finished before it could be interrupted; make it longer"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.count("\n") == 1 and "interrupted" in err and "Traceback" not in err, err
    assert main(["train", "--resume", str(broken), "--json"]) == 0
    capsys.readouterr()
    a, b = ([{k: v for k, v in json.loads(line).items() if not k.startswith("wall_time")}  # wall times differ
             for line in (out / "history.jsonl").read_text().splitlines()] for out in (whole, broken))
    assert a == b
    a, b = (json.loads((out / "theta.json").read_text()) for out in (whole, broken))
    assert a.pop("run_id") == json.loads((whole / "run.json").read_text())["run_id"] != b.pop("run_id")
    assert a == b
    theta = [np.array(json.loads((out / "theta.json").read_text())["theta"]) for out in (whole, broken)]
    assert theta[0].tobytes() == theta[1].tobytes()
