"""Start-up: the command's help and version load no heavy module, the environments register without a prior
``import covariant`` or in either import order, and the light copies of names agree with the modules they mirror.
(The start-up *time* is measured by benchmarks/bench_startup.py, not here.)"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = str(Path(__file__).resolve().parent.parent / "src")
HEAVY = ("numpy", "scipy", "numba", "matplotlib", "gymnasium", "rich", "torch", "ray")


def python(code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["train", "--help"], ["tetris", "--help"]])
def test_help_and_version_import_nothing_heavy(argv):
    done = python(f"""
import contextlib, io, json, sys
from covariant.cli import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    try:
        main({argv!r})
    except SystemExit:
        pass
print(json.dumps({{"out": out.getvalue(), "loaded": sorted(m for m in {HEAVY!r} if m in sys.modules)}}))
""")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["loaded"] == [] and ("usage: covariant" in report["out"] or "covariant 0" in report["out"])


def test_gymnasium_make_without_importing_covariant():
    done = python("""
import sys
import gymnasium
assert "covariant" not in sys.modules
env = gymnasium.make("covariant:covariant/Tetris-v0", width=6, height=8, features="dellacherie")
obs, info = env.reset(seed=0)
print(env.spec.id, len(info["action_mask"]))
""")
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[0] == "covariant/Tetris-v0" and int(done.stdout.split()[1]) > 0


@pytest.mark.parametrize("order", ["covariant first", "gymnasium first"])
def test_import_covariant_registers_in_either_order(order):
    imports = "import covariant\nimport gymnasium" if order == "covariant first" else \
        "import gymnasium\nimport covariant"
    done = python(imports + """
import sys
env = gymnasium.make("covariant/LQR-v0")
print(env.spec.id, type(env.unwrapped).__name__)
""")
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["covariant/LQR-v0", "LQREnv"]


def test_import_covariant_is_lazy_but_complete():
    done = python("""
import sys
import covariant
light = not any(m in sys.modules for m in ("numpy", "gymnasium", "numba", "scipy", "matplotlib"))
missing = [n for n in covariant.__all__ if not hasattr(covariant, n)]
print(light, missing, covariant.analyze.__module__)
""")
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "[]", "covariant.exact.finite"]


def test_light_name_copies_agree():
    from covariant.cli.tetris import PIECE_NAMES
    from covariant.config import OPTIONS, TETRIS_FEATURES
    from covariant.loop import BATCH_ENDS
    from covariant.tetris import features, pieces
    assert TETRIS_FEATURES == tuple(features.FEATURE_SETS)
    assert PIECE_NAMES == tuple(pieces.PIECE_NAMES)
    assert next(o.choices for o in OPTIONS if o.name == "batch-end") == BATCH_ENDS
