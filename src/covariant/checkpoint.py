"""Checkpoints of a training run: everything needed to continue it and end bit-identical to an unbroken run.

A checkpoint folder holds

* ``checkpoint.json`` — the manifest, and the commit point: format tag and version, the iterations done, the
  random-stream state, the step rule's state, the run's resolved settings, a fingerprint of the problem, the history
  so far, the name and SHA-256 of the array file, and a SHA-256 of the manifest's own canonical JSON;
* ``state-<iteration>-<hash>.npz`` — θ and what the source learned or carries (``source.<name>``: a learned value
  function's weights, :mod:`covariant.value`; the policy's input moments; with ``batch-end continue`` the episodes
  the copies run on into the next batch, ``source.continuing.*``, each copy's environment state by
  :func:`covariant.samplers.gym.environment_state`), written with ``numpy.savez``, read with
  ``allow_pickle=False``. Nothing is ever pickled.

Both files are written atomically (write to a temporary file, fsync, rename; :mod:`covariant.io`), the array file
first under a new name, then the manifest that points at it, then older array files are removed. A run killed at
any moment therefore leaves either the previous checkpoint or the new one, never a mixture; the hash check refuses
an array file that does not belong to its manifest.

Random-stream state: the sampler draws the paths of iteration k from the per-path streams of
``StreamKey.for_iteration(stream_seed, k)`` (:mod:`covariant.samplers.streams`), evaluations and random feature
maps from keys of their own, so the stream seed and the number of iterations done *are* the whole RNG state, for
every problem. The step rules of :mod:`covariant.updates` keep no state between iterations; ``step_state`` is
stored (empty for them) so that a rule that does can be resumed the same way.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from covariant.io import atomic_write, atomic_write_text, ensure_output_dir, read_input, strict_json_loads
from covariant.loop import TrainState

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "Checkpoint", "TrainState", "checkpoint_dir",
           "find_checkpoint", "load_checkpoint", "save_checkpoint"]

CHECKPOINT_FORMAT = "covariant-checkpoint"
CHECKPOINT_VERSION = 2
MANIFEST = "checkpoint.json"
_SUBDIR = "checkpoint"


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the state, the run's settings and the fingerprint of the problem it was made on."""

    state: TrainState
    settings: dict[str, Any]
    problem_sha256: str
    path: Path
    run_id: str | None = None


def _manifest_digest(manifest: dict[str, Any]) -> str:
    """SHA-256 of the manifest's canonical JSON (sorted keys, no spaces), its own digest left out: any change of a
    value in the file is detected, while changes of layout (indentation) are not changes."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()).hexdigest()


def save_checkpoint(directory: str | Path, state: TrainState, settings: dict[str, Any], problem_sha256: str,
                    run_id: str | None = None) -> Path:
    """Write ``state`` into ``directory`` (created if needed) atomically; return the manifest's path. ``settings``
    (the run's resolved settings) and every history record must be JSON with finite numbers; ``run_id`` is the id of
    the run folder the checkpoint belongs to (:mod:`covariant.outputs`)."""
    folder = ensure_output_dir(directory, "checkpoint")
    theta = np.ascontiguousarray(state.theta, dtype=np.float64)
    buffer = io.BytesIO()
    source = {f"source.{k}": np.ascontiguousarray(v, dtype=np.float64) for k, v in state.source_arrays.items()}
    if not all(np.all(np.isfinite(v)) for v in source.values()):
        raise ValueError(f"checkpoint: cannot write a checkpoint in '{folder}' (learned arrays are not finite)")
    np.savez(buffer, theta=theta, **source)
    blob = buffer.getvalue()
    digest = hashlib.sha256(blob).hexdigest()
    name = f"state-{state.iteration:08d}-{digest[:16]}.npz"  # by content: a referenced file is never rewritten
    manifest = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "iteration": int(state.iteration),
        "total_steps": int(state.total_steps),
        "rng": {"kind": "per-path streams", "stream_seed": int(state.stream_seed),
                "next_iteration_key": [int(state.stream_seed), int(state.iteration)]},
        "step_state": state.step_state, "settings": settings, "problem_sha256": problem_sha256,
        "arrays": {"file": name, "sha256": digest, "theta_size": int(theta.size),
                   "source": sorted(state.source_arrays)}, "history": list(state.history),
        "run_id": run_id}
    try:
        manifest = json.loads(json.dumps(manifest, allow_nan=False))  # JSON's own types (tuples become lists)
    except (TypeError, ValueError) as exc:  # a non-finite number or a non-JSON value: refuse before writing
        raise ValueError(f"checkpoint: cannot write a checkpoint in '{folder}' ({exc})") from None
    manifest["manifest_sha256"] = _manifest_digest(manifest)
    text = json.dumps(manifest, indent=1, allow_nan=False) + "\n"
    atomic_write(folder / name, lambda handle: handle.write(blob))
    path = atomic_write_text(folder / MANIFEST, text)
    for old in folder.glob("state-*.npz"):
        if old.name != name:
            old.unlink(missing_ok=True)
    return path


def find_checkpoint(directory: str | Path) -> Path:
    """The manifest in ``directory`` or in its ``checkpoint/`` subfolder (a run's output folder)."""
    folder = Path(directory)
    for candidate in (folder / MANIFEST, folder / _SUBDIR / MANIFEST):
        if candidate.is_file():
            return candidate
    if not folder.exists():
        raise ValueError(f"resume: '{folder}' does not exist")
    raise ValueError(f"resume: no {MANIFEST} in '{folder}' or '{folder / _SUBDIR}'")


def checkpoint_dir(out_dir: str | Path) -> Path:
    """Where a run with output folder ``out_dir`` keeps its checkpoint."""
    return Path(out_dir) / _SUBDIR


def _checked_settings(settings: dict[str, Any], where: str) -> dict[str, Any]:
    """The manifest's settings checked by the one schema (:func:`covariant.config.resolve`), as a config file's
    would be: a wrong type or an unknown key is refused by name."""
    from covariant.config import infer_problem, renamed_settings, resolve
    try:
        settings = renamed_settings(settings)  # a checkpoint written before batch-end replaced its two switches
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    rest = {k: v for k, v in settings.items() if k != "problem"}
    try:
        return resolve(infer_problem(settings), rest, {}, source="settings")
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def _require(data: dict[str, Any], key: str, kinds: tuple[type, ...], where: str) -> Any:
    if key not in data:
        raise ValueError(f"{where}: missing '{key}' (not a covariant checkpoint, or a damaged one)")
    value = data[key]
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        raise ValueError(f"{where}: '{key}' has the wrong type ({type(value).__name__})")
    return value


def load_checkpoint(directory: str | Path) -> Checkpoint:
    """Read and verify a checkpoint; a ValueError naming the file and the problem if it is corrupted, foreign
    (another format or version), or inconsistent (hash, θ size or history length)."""
    path = find_checkpoint(directory)
    where = f"checkpoint '{path}'"
    raw = read_input(path, where)
    try:
        data = strict_json_loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ValueError(f"{where}: not valid JSON ({' '.join(str(exc).split())[:200]})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{where}: not a covariant checkpoint (expected a JSON object)")
    if data.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{where}: not a covariant checkpoint (format {data.get('format')!r}, expected "
                         f"'{CHECKPOINT_FORMAT}')")
    if data.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{where}: version {data.get('version')!r} is not supported (this is version "
                         f"{CHECKPOINT_VERSION})")
    if data.get("manifest_sha256") != _manifest_digest(data):
        raise ValueError(f"{where}: the manifest's SHA-256 does not match its content (corrupted or edited)")
    iteration, total_steps = _require(data, "iteration", (int,), where), _require(data, "total_steps", (int,), where)
    stream_seed = _require(_require(data, "rng", (dict,), where), "stream_seed", (int,), where)
    step_state, settings = _require(data, "step_state", (dict,), where), _require(data, "settings", (dict,), where)
    settings = _checked_settings(settings, where)
    problem_sha = _require(data, "problem_sha256", (str,), where)
    arrays, history = _require(data, "arrays", (dict,), where), _require(data, "history", (list,), where)
    if iteration < 0 or total_steps < 0 or stream_seed < 0:
        raise ValueError(f"{where}: iteration, total_steps and stream_seed must be >= 0")
    if len(history) != iteration or not all(isinstance(h, dict) and h.get("iteration") == k
                                            for k, h in enumerate(history)):
        raise ValueError(f"{where}: the history does not have one record per iteration 0..{iteration - 1}")
    name, digest = _require(arrays, "file", (str,), where), _require(arrays, "sha256", (str,), where)
    size = _require(arrays, "theta_size", (int,), where)
    if Path(name).name != name or not name.endswith(".npz"):
        raise ValueError(f"{where}: array file name {name!r} is not a plain .npz name")
    npz_path = path.parent / name
    blob = read_input(npz_path, f"checkpoint '{npz_path}'")
    if hashlib.sha256(blob).hexdigest() != digest:
        raise ValueError(f"checkpoint '{npz_path}': SHA-256 does not match the manifest (corrupted, or from "
                         "another checkpoint)")
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
            if "theta" not in npz.files:
                raise ValueError(f"checkpoint '{npz_path}': no 'theta' array")
            theta = np.array(npz["theta"])
            source = {k.removeprefix("source."): np.array(npz[k]) for k in npz.files if k.startswith("source.")}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"checkpoint '{npz_path}': unreadable ({' '.join(str(exc).split())[:200]})") from None
    if theta.dtype != np.float64 or theta.ndim != 1 or theta.size != size or not np.all(np.isfinite(theta)):
        raise ValueError(f"checkpoint '{npz_path}': theta must be {size} finite float64 values, got "
                         f"{theta.dtype} shape {theta.shape}")
    listed = arrays.get("source", [])
    if not isinstance(listed, list) or sorted(source) != sorted(listed) \
            or not all(v.dtype == np.float64 and np.all(np.isfinite(v)) for v in source.values()):
        raise ValueError(f"checkpoint '{npz_path}': its learned arrays {sorted(source)} are not the manifest's "
                         f"{listed} of finite float64 values")
    state = TrainState(iteration=iteration, theta=theta, history=tuple(history), total_steps=total_steps,
                       stream_seed=stream_seed, step_state=step_state, source_arrays=source)
    run_id = data.get("run_id")
    if run_id is not None and not isinstance(run_id, str):
        raise ValueError(f"{where}: 'run_id' has the wrong type ({type(run_id).__name__})")
    return Checkpoint(state=state, settings=settings, problem_sha256=problem_sha, path=path, run_id=run_id)
