"""Run folders: an output folder belongs to one run, and its outputs are committed as a whole (README, "Output
folders").

A run folder holds ``run.json`` — the format tag, the run's id, ``state`` (``running`` while the run goes on,
``complete`` once its outputs are in place) and the name and SHA-256 of every output — beside the outputs and, with
``--checkpoint-every``, the ``checkpoint/`` folder, whose manifest carries the same run id.

* A fresh run refuses a folder that is not empty unless told to replace it (``overwrite``); the previous contents are
  then moved aside into ``.replaced-<id>/`` and removed only when the new outputs are committed, so a run that fails
  leaves the previous complete set (restored) — or, in a folder that was empty, nothing at all.
* Outputs are written into ``.staging-<id>/`` and moved into place by renames, and ``run.json`` is written last: a
  failure while writing (a full disk) leaves the previous complete set, whose ``run.json`` still matches it.
* Resuming takes the run folder or its ``checkpoint/`` folder, writes into that run folder (never a path recomputed
  from the current directory), and refuses a checkpoint of another run, one moved out of its run folder, or one older
  than the outputs already committed.
* Stray temporary files of a killed run are removed when a run starts or resumes.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from covariant.io import atomic_write_json, ensure_output_dir, read_json

__all__ = ["RUN_FILE", "RunFolder", "commit_outputs", "open_for_resume", "prepare_run_folder", "restore_on_failure"]

RUN_FILE = "run.json"
RUN_FORMAT = "covariant-run"
_STAGING, _REPLACED = ".staging-", ".replaced-"


@dataclass(frozen=True)
class RunFolder:
    """The folder a run writes to, the run's id, whether this run created the folder, and where the previous
    contents were moved aside (``overwrite``)."""

    path: Path
    run_id: str
    fresh: bool = False
    created: bool = False
    replaced: Path | None = None


def _check_path(out: str | Path, field: str) -> Path:
    if not str(out).strip():
        raise ValueError(f"{field}: give a folder name (an empty name would mean the current directory)")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{field}: '{path}' exists and is not a directory")
    return path


def _remove_strays(folder: Path) -> None:
    """Temporary files (``.NAME.XXXX.tmp``) and staging folders a killed run left behind."""
    for sub in (folder, folder / "checkpoint"):
        if not sub.is_dir():
            continue
        for entry in sub.iterdir():
            if entry.name.startswith(".") and entry.name.endswith(".tmp") and entry.is_file():
                entry.unlink(missing_ok=True)
            elif entry.name.startswith(_STAGING) and entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)


def _contents(folder: Path) -> list[Path]:
    return sorted(folder.iterdir()) if folder.is_dir() else []


def _write_manifest(folder: Path, run_id: str, state: str, files: dict[str, str], iterations: int | None) -> None:
    atomic_write_json(folder / RUN_FILE, {"format": RUN_FORMAT, "version": 1, "run_id": run_id, "state": state,
                                          "iterations": iterations, "files": files})


def read_manifest(folder: str | Path, field: str = "resume") -> dict[str, Any]:
    """The ``run.json`` of a run folder; a ValueError naming ``field`` if it is missing or not a run manifest."""
    path = Path(folder) / RUN_FILE
    if not path.is_file():
        raise ValueError(f"{field}: '{folder}' has no {RUN_FILE}: not the folder of a covariant run")
    data = read_json(path, field)
    if not isinstance(data, dict) or data.get("format") != RUN_FORMAT or not isinstance(data.get("run_id"), str):
        raise ValueError(f"{field}: '{path}' is not a covariant run manifest")
    return data


def prepare_run_folder(out: str | Path, *, overwrite: bool = False, field: str = "out") -> RunFolder:
    """Claim ``out`` for a new run, before any work: refuse a file, or a folder that is not empty unless
    ``overwrite`` (its contents are moved aside until :func:`commit_outputs`); create it; write ``run.json`` with a
    new run id and state ``running``."""
    path = _check_path(out, field)
    _remove_strays(path)
    entries = _contents(path)
    if entries and not overwrite:
        raise ValueError(f"{field}: '{path}' is not empty (it holds {entries[0].name}{' …' if len(entries) > 1 else ''}"
                         "); give --overwrite to replace its contents, or --resume to continue the run in it")
    created = not path.exists()
    ensure_output_dir(path, field)
    run_id = uuid.uuid4().hex
    replaced = None
    if entries:
        replaced = path / f"{_REPLACED}{run_id}"
        replaced.mkdir()
        for entry in entries:
            entry.rename(replaced / entry.name)
    _write_manifest(path, run_id, "running", {}, None)
    return RunFolder(path, run_id, True, created, replaced)


def open_for_resume(checkpoint_run_id: str | None, checkpoint_path: Path, iteration: int) -> RunFolder:
    """The run folder of the checkpoint ``checkpoint_path`` (of run ``checkpoint_run_id`` at ``iteration``), after
    checking that the checkpoint sits in that folder's ``checkpoint/``, is its own run's, and is not stale."""
    folder = checkpoint_path.parent.parent
    if checkpoint_path.parent.name != "checkpoint":
        raise ValueError(f"resume: checkpoint '{checkpoint_path}' is not in the 'checkpoint' folder of a run folder "
                         "(give the run folder, where the run's outputs are)")
    manifest = read_manifest(folder)
    if checkpoint_run_id != manifest["run_id"]:
        raise ValueError(f"resume: checkpoint '{checkpoint_path}' belongs to run {checkpoint_run_id or '(none)'}, "
                         f"not to run {manifest['run_id']} of '{folder}'")
    done = manifest.get("iterations")
    if manifest.get("state") == "complete" and isinstance(done, int) and iteration < done:
        raise ValueError(f"resume: checkpoint '{checkpoint_path}' is stale (iteration {iteration}; the outputs in "
                         f"'{folder}' are of iteration {done})")
    _remove_strays(folder)
    return RunFolder(folder, manifest["run_id"])


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def commit_outputs(folder: RunFolder, write: Callable[[Path], dict[str, Path]],
                   iterations: int | None = None) -> dict[str, Path]:
    """Call ``write`` on a staging folder inside the run folder, move what it wrote into place, then write
    ``run.json`` (state ``complete``, every output's SHA-256) last and remove what was moved aside.

    If ``write`` fails (a full disk, bad data), the staging folder is removed and the run folder keeps its previous
    outputs; the error propagates."""
    stage = folder.path / f"{_STAGING}{folder.run_id}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        written = write(stage)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    names = sorted(p.name for p in stage.iterdir())
    files = {name: _sha256(stage / name) for name in names}
    for name in names:
        os.replace(stage / name, folder.path / name)
    stage.rmdir()
    _write_manifest(folder.path, folder.run_id, "complete", files, iterations)
    if folder.replaced is not None:
        shutil.rmtree(folder.replaced, ignore_errors=True)
    return {key: folder.path / Path(p).name for key, p in written.items()}


def restore_on_failure(folder: RunFolder) -> None:
    """Undo :func:`prepare_run_folder` after a run failed before committing: remove what the run wrote, put the
    moved-aside contents back, and remove the folder if this run created it and left it empty. A resumed run's
    folder is left as it is (its checkpoint still continues it)."""
    if not folder.fresh or not folder.path.is_dir():
        return
    for entry in _contents(folder.path):
        if entry != folder.replaced:
            shutil.rmtree(entry) if entry.is_dir() else entry.unlink(missing_ok=True)
    if folder.replaced is not None and folder.replaced.is_dir():
        for entry in _contents(folder.replaced):
            entry.rename(folder.path / entry.name)
        folder.replaced.rmdir()
    if folder.created and not any(folder.path.iterdir()):
        folder.path.rmdir()
