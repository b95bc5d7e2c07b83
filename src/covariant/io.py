"""Atomic file output: a result file is either its old self or complete, never half written."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_write", "atomic_write_json", "atomic_write_text", "ensure_output_dir", "read_json"]


def read_json(path: str | Path, field: str, name: str | None = None) -> Any:
    """The JSON document in ``path``; a ValueError naming ``field`` (and ``name``, default the path) if it cannot
    be read or parsed."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"{field}: cannot read '{name or path}' ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{field}: '{path}' is not valid JSON ({exc})") from None


def ensure_output_dir(path: str | Path, field: str = "out") -> Path:
    """Create the output folder if needed; a ValueError naming ``field`` if it cannot be used."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{field}: '{path}' exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{field}: cannot create directory '{path}' ({exc.strerror or exc})") from None
    if not os.access(path, os.W_OK):
        raise ValueError(f"{field}: directory '{path}' is not writable")
    return path


def atomic_write(path: str | Path, writer: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``writer`` on a temporary file beside ``path``, then rename it over ``path``; if ``writer`` raises, the
    temporary file is removed and ``path`` is left as it was."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            writer(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def atomic_write_json(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented JSON (NaN is refused, so the file is standard JSON) atomically."""
    return atomic_write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")
