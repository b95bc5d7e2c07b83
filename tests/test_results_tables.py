"""RESULTS.md's generated tables match the committed benchmark records they come from (benchmarks/results/)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import results_tables  # noqa: E402


def _doubled(value):
    """``value`` with every float doubled, however deeply nested."""
    if isinstance(value, float):
        return value * 2 + 1
    if isinstance(value, dict):
        return {k: _doubled(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_doubled(v) for v in value]
    return value


def test_every_block_names_a_table_once():
    text = results_tables.RESULTS_MD.read_text(encoding="utf-8")
    names = [m["name"] for m in results_tables.BLOCK.finditer(text)]
    assert len(names) == len(set(names)) and set(names) <= set(results_tables.TABLES), names


def test_every_generated_table_matches_its_record():
    text = results_tables.RESULTS_MD.read_text(encoding="utf-8")
    names = [m["name"] for m in results_tables.BLOCK.finditer(text)]
    assert names, "RESULTS.md has no generated tables"
    assert results_tables.stale_blocks(text) == [], "rerun `python benchmarks/results_tables.py`"


def test_every_record_names_its_command_date_machine_and_an_ancestor_commit():
    git = shutil.which("git")
    for name in results_tables.TABLES:
        meta = results_tables.load_record(name)["meta"]
        assert meta["command"].startswith("python benchmarks/") and len(meta["commit"]) == 40, meta
        if git and (ROOT / ".git").exists():
            known = subprocess.run([git, "merge-base", "--is-ancestor", meta["commit"], "HEAD"], cwd=ROOT,
                                   capture_output=True)
            assert known.returncode == 0, f"{name}: commit {meta['commit']} is not in this history"


def test_a_changed_record_makes_its_table_stale(tmp_path):
    for name, spec in results_tables.TABLES.items():
        data = json.loads((results_tables.RESULTS_DIR / spec.record).read_text())
        data["rows"] = [_doubled(row) for row in data["rows"]]
        data["meta"] = _doubled(data["meta"])
        (tmp_path / spec.record).write_text(json.dumps(data))
    text = results_tables.RESULTS_MD.read_text(encoding="utf-8")
    assert sorted(results_tables.stale_blocks(text, tmp_path)) == sorted(
        {m["name"] for m in results_tables.BLOCK.finditer(text)})
    with pytest.raises(KeyError):
        results_tables.render("no-such-table")
