"""``covariant reproduce memory``, shrunk: files, what must hold of every run, the config round trip, bad input."""

import json

import numpy as np

from covariant.cli import main
from covariant.experiments.memory import MemoryConfig, memory_value, run_memory
from covariant.pomdps import POMDPS


def _stated_memoryless(name):
    doc = " ".join(POMDPS[name].__doc__.split())
    return float(doc.split("best memoryless found ")[1].split()[0].rstrip(";,"))


def test_reproduce_memory_shrunk(tmp_path, capsys):
    out = tmp_path / "mem"
    args = ["reproduce", "memory", "--benchmarks", "load-unload", "--iterations", "25", "--starts", "2",
            "--sampled-iterations", "2", "--episodes", "10", "--out", str(out), "--json"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert {p.name for p in out.iterdir()} == {"summary.json", "memory.png", "config.toml", "run.json"}
    runs = summary["runs"]
    # exact: 2 memoryless/window policies + the controller from 2 start families, × 2 starts × 2 methods;
    # sampled: the controller's 2 families × 2 starts × 2 methods
    assert len(runs) == 4 * 2 * 2 + 2 * 2 * 2
    assert {r["policy"] for r in runs} == {"tabular", "window:2", "fsc:2", "fsc:2+persistent"}
    J_mem = memory_value("load-unload")
    for r in runs:
        assert r["J_best"] <= J_mem + 1e-4  # the stated controller (4 decimals) is optimal: the MDP's value
        if r["policy"] == "tabular":  # a memoryless policy never reaches the level: its best is below J_mem
            assert r["J_best"] <= _stated_memoryless("load-unload") + 1e-6 and r["iterations_to_level"] is None
        if r["iterations_to_level"] is not None:
            assert r["J_best"] >= r["target"]
    # the saved settings are accepted back and give the same numbers
    again = tmp_path / "again"
    assert main(["reproduce", "memory", "--config", str(out / "config.toml"), "--out", str(again), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["runs"] == runs


def test_memory_runs_start_from_keyed_parameters():
    config = MemoryConfig(benchmarks=("t-maze",), iterations=3, starts=1, sampled_iterations=0)
    a, b = run_memory(config), run_memory(config)
    assert all(np.array_equal(x.values, y.values) for x, y in zip(a.runs, b.runs))


def test_reproduce_memory_bad_settings(tmp_path, capsys):
    for extra in (["--benchmarks", "tiger,nope"], ["--starts", "0"]):
        assert main(["reproduce", "memory", *extra, "--out", str(tmp_path / "x")]) == 2
        assert capsys.readouterr().err.count("\n") == 1
    bad = tmp_path / "bad.toml"
    bad.write_text("stride = 3\n")
    assert main(["reproduce", "memory", "--config", str(bad), "--out", str(tmp_path / "y")]) == 2
    assert "config: unknown setting 'stride' for reproduce memory (known: benchmarks," in capsys.readouterr().err
