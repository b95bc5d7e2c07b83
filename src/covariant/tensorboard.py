"""TensorBoard event files beside ``history.jsonl``, written live (the convention of Stable-Baselines3, tianshou and
CleanRL), so that ``tensorboard --logdir OUT`` shows a run while it goes on.

:class:`TensorBoardLog` is a callback of the one loop (:mod:`covariant.loop`): after each iteration it writes every
number of the iteration's record — the estimate ``J``, ``exact_J`` where known, ``step_metric_length``, ``kl``,
``solver_residual``, ``eval_return``, ``wall_time_total``… (booleans as 0/1; None and non-finite values skipped) —
as a scalar whose tag is the record's key and whose step is the iteration, and flushes, into ``OUT/tensorboard/``.

How the folder fits the output rules (:mod:`covariant.outputs`): like ``checkpoint/`` it is written during the run,
so it is not staged and not among the hashed outputs of ``run.json``; ``history.jsonl`` stays the record of the run.
A failed fresh run removes it with everything else it wrote; ``--overwrite`` moves the previous run's aside with the
rest of its contents; ``--resume`` rebuilds it from the checkpoint's history (the iterations a crashed run logged
after its last checkpoint are dropped, since they are run again) and continues it live.

The scalars are TensorBoard's ``simple_value`` (float32). Needs the ``tensorboard`` package
(``pip install 'covariant[tensorboard]'``; no TensorFlow)."""

from __future__ import annotations

import importlib.util
import math
import shutil
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = ["TENSORBOARD_DIR", "TensorBoardLog", "record_scalars", "tensorboard_available", "wants_tensorboard"]

TENSORBOARD_DIR = "tensorboard"
"""The event folder's name inside the run folder."""


def tensorboard_available() -> bool:
    """Whether the ``tensorboard`` package can be imported (without importing it)."""
    return importlib.util.find_spec("tensorboard") is not None


def wants_tensorboard(settings: dict[str, Any]) -> bool:
    """Whether a run with ``settings`` writes event files: it has an output folder and ``tensorboard`` is true, or
    unset (None) with the package installed. A ValueError when it is asked for and the package is missing."""
    asked = settings.get("tensorboard")
    if asked is True and not tensorboard_available():
        raise ValueError("tensorboard: needs the tensorboard package (pip install 'covariant[tensorboard]'), or "
                         "give --no-tensorboard")
    return bool(settings.get("out")) and asked is not False and tensorboard_available()


def record_scalars(record: dict[str, Any]) -> dict[str, float]:
    """The numbers of one iteration record, by key: ints, floats and booleans (0/1), finite only; not the
    iteration itself (the step)."""
    out: dict[str, float] = {}
    for key, value in record.items():
        if key == "iteration" or not isinstance(value, (bool, int, float)):
            continue
        number = float(value)
        if math.isfinite(number):
            out[key] = number
    return out


class TensorBoardLog:
    """The callback that writes each record into ``folder`` (a run's ``OUT/tensorboard``). ``history``, when
    resuming, is the checkpoint's: the folder is then emptied and those records written first. Nothing is touched
    until the first iteration's record arrives, so a run refused before it (a checkpoint that does not fit) leaves
    the folder's events as they were."""

    def __init__(self, folder: str | Path, history: Iterable[dict[str, Any]] = ()) -> None:
        self.folder, self._history = Path(folder), list(history)
        self._writer: Any = None

    def _open(self) -> Any:
        if self._writer is None:
            from tensorboard.summary.writer.event_file_writer import EventFileWriter
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder.mkdir(parents=True)
            self._writer = EventFileWriter(str(self.folder), max_queue_size=100, flush_secs=3600)
            for record in self._history:
                self.write(record)
        return self._writer

    def write(self, record: dict[str, Any]) -> None:
        """One record's scalars at step ``record['iteration']``."""
        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.compat.proto.summary_pb2 import Summary
        values = [Summary.Value(tag=key, simple_value=value) for key, value in record_scalars(record).items()]
        self._open().add_event(Event(wall_time=time.time(), step=int(record["iteration"]),
                                     summary=Summary(value=values)))

    def __call__(self, state: Any) -> None:
        self.write(state.record)
        self._writer.flush()  # live: each iteration is on disk once the loop goes on

    def close(self) -> None:
        """Flush and close the event file (if the run wrote one)."""
        if self._writer is not None:
            self._writer.close()
