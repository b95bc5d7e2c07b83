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


def test_record_json_reads_back_as_json_dumps_writes_it_with_curves_on_one_line():
    from _common import record_json

    value = {"meta": {"date": "2026-12-18", "tasks": ["A", "B"], "nested": {}, 3: None, True: 1.5, None: [],
                      "nan": float("nan")},
             "rows": [{"curve": [[0, 1.25, 3], [2000, None, 0]], "pairs": ({"a": 1}, {"b": [1, 2]}),
                       "mixed": [1, [2, 3], {"c": 4}], "empty": []}]}
    text = record_json(value)
    assert text == record_json(json.loads(text))  # a fixed point: what it wrote, read back, writes the same
    assert json.dumps(json.loads(text), sort_keys=True) == json.dumps(json.loads(json.dumps(value)), sort_keys=True)
    lines = text.splitlines()
    assert '      "curve": [[0, 1.25, 3], [2000, null, 0]],' in lines  # a curve is one line
    assert '    "tasks": ["A", "B"],' in lines
    assert any(line.strip() == '"a": 1' for line in lines)  # a list of objects is indented, as json.dumps does


def test_records_are_written_compact():
    """Every committed record is in record_json's form (results written by write_results since it was): curves on
    one line, so the deep-RL record is a fraction of its indented size."""
    from _common import record_json

    for path in sorted((ROOT / "benchmarks" / "results").glob("*.json")):
        text = path.read_text()
        assert text == record_json(json.loads(text)) + "\n", f"{path.name}: not in record_json's form"
