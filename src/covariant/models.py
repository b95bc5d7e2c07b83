"""Finite Markov decision processes and POMDPs (paper §1.1).

A finite model is four arrays with fixed index conventions (DESIGN.md):

* ``transitions[s, a, s']`` — P(s' | s, a),
* ``rewards[s, a]`` — expected reward R(s, a),
* ``start[s]`` — the start distribution mu0,
* ``observations[s, o]`` — P(o | s); an MDP is the case O = I.

Every model is validated when it is built, so downstream code can rely on the shapes and on every probability row
summing to one. Models load from JSON or TOML files with keys ``transitions``, ``rewards``, ``start`` and the
optional ``observations`` and ``name``, or by built-in name (see :data:`BUILTIN_MODELS`).
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.io import read_input, strict_json_loads

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised only on Python 3.10
    import tomli as tomllib

__all__ = ["BUILTIN_MODELS", "FiniteModel", "ROW_SUM_TOLERANCE", "builtin_model", "load_model", "model_from_mapping",
           "random_model", "two_state_mdp"]

ROW_SUM_TOLERANCE = 1e-8
"""How far a probability row may stray from summing to one."""

_FILE_KEYS = ("transitions", "rewards", "start", "observations", "name", "discount")


def _non_number(value: Any) -> tuple[bool, Any]:
    """(True, the first leaf) if nested lists/arrays ``value`` hold anything but real numbers (a string, a boolean,
    a complex number, an object), else (False, None): numbers are never coerced from other types."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, np.ndarray):
            if item.dtype.kind not in "iuf":
                return True, item.dtype
        elif isinstance(item, (list, tuple)):
            stack.extend(item)
        elif isinstance(item, (bool, np.bool_)) or not isinstance(item, (int, float, np.integer, np.floating)):
            return True, item
    return False, None


def _as_float_array(value: ArrayLike, key: str, ndim: int) -> NDArray[np.float64]:
    """Convert ``value`` to a float array of ``ndim`` dimensions or raise a ValueError naming ``key``."""
    bad, leaf = _non_number(value)
    if bad:
        raise ValueError(f"{key}: expected numbers, got {leaf!r} ({type(leaf).__name__})"[:200])
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:
        raise ValueError(f"{key}: not a rectangular array of numbers ({exc})") from None
    if array.ndim != ndim:
        raise ValueError(f"{key}: expected a {ndim}-dimensional array, got {array.ndim} dimension(s) "
                         f"with shape {array.shape}")
    if array.size == 0:
        raise ValueError(f"{key}: array is empty (shape {array.shape})")
    if not np.all(np.isfinite(array)):
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
        raise ValueError(f"{key}: non-finite value {array[where]} at index {list(where)}")
    return array


def _check_distribution_rows(array: NDArray[np.float64], key: str) -> None:
    """Check that every row (last axis) of ``array`` is a probability distribution."""
    for bad, message in ((array < 0.0, "negative probability {:g}"), (array > 1.0, "probability {:g} greater than 1")):
        if np.any(bad):
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{key}: {message.format(array[where])} at index {list(where)}")
    sums = array.sum(axis=-1)
    bad = np.abs(sums - 1.0) > ROW_SUM_TOLERANCE
    if np.any(bad):
        where = tuple(int(i) for i in np.argwhere(np.atleast_1d(bad))[0])
        total = np.atleast_1d(sums)[where]
        label = f" row {list(where)}" if array.ndim > 1 else ""
        raise ValueError(f"{key}:{label} sums to {total:.12g}, not 1 (tolerance {ROW_SUM_TOLERANCE:g})")


@dataclass(frozen=True, eq=False)
class FiniteModel:
    """A validated finite MDP or POMDP: ``transitions`` P[s, a, s'] (S, A, S), each P[s, a, :] summing to one;
    ``rewards`` R[s, a] (S, A), finite; ``start`` mu0[s] (S,), a distribution; ``observations`` O[s, o] (S, Ω), each
    row a distribution, or ``None`` for the MDP case O = I; ``name``, a label used in output; ``discount``, the γ
    in [0, 1) the problem is posed with (a ``.POMDP`` file's), or None: where given, a run that names no
    objective uses the discounted objective with it."""

    transitions: NDArray[np.float64]
    rewards: NDArray[np.float64]
    start: NDArray[np.float64]
    observations: NDArray[np.float64] | None = None
    name: str = "model"
    discount: float | None = None
    _obs_matrix: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        P = _as_float_array(self.transitions, "transitions", 3)
        R = _as_float_array(self.rewards, "rewards", 2)
        mu0 = _as_float_array(self.start, "start", 1)
        S, A, S2 = P.shape
        if S2 != S:
            raise ValueError(f"transitions: shape {P.shape} is not (S, A, S): {S} source states but {S2} next states")
        if R.shape != (S, A):
            raise ValueError(f"rewards: shape {R.shape} does not match transitions, expected ({S}, {A})")
        if mu0.shape != (S,):
            raise ValueError(f"start: shape {mu0.shape} does not match transitions, expected ({S},)")
        _check_distribution_rows(P, "transitions")
        _check_distribution_rows(mu0, "start")
        if self.observations is not None:
            O = _as_float_array(self.observations, "observations", 2)
            if O.shape[0] != S:
                raise ValueError(f"observations: shape {O.shape} has {O.shape[0]} rows, expected one per state ({S})")
            _check_distribution_rows(O, "observations")
            object.__setattr__(self, "observations", O)
        obs_matrix = O if self.observations is not None else np.eye(S)
        if self.discount is not None and not (isinstance(self.discount, (int, float)) and 0 <= self.discount < 1):
            raise ValueError(f"discount: must be a number in [0, 1), got {self.discount!r}")
        if not isinstance(self.name, str):
            raise ValueError(f"name: expected a string, got {type(self.name).__name__}")
        for key, array in (("transitions", P), ("rewards", R), ("start", mu0), ("_obs_matrix", obs_matrix)):
            array.setflags(write=False)
            object.__setattr__(self, key, array)

    @property
    def n_states(self) -> int:
        """Number of states S."""
        return int(self.transitions.shape[0])

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return int(self.transitions.shape[1])

    @property
    def n_observations(self) -> int:
        """Number of observations Ω (equal to S for an MDP)."""
        return int(self._obs_matrix.shape[1])

    @property
    def is_pomdp(self) -> bool:
        """Whether an explicit observation matrix was given."""
        return self.observations is not None

    @property
    def observation_matrix(self) -> NDArray[np.float64]:
        """``O[s, o]``; the identity for an MDP."""
        return self._obs_matrix

    def check_policy_shape(self, n_observations: int, n_actions: int) -> None:
        """A ValueError naming ``policy`` unless a policy over ``n_observations`` observations and ``n_actions``
        actions can act on this model."""
        if n_observations != self.n_observations or n_actions != self.n_actions:
            raise ValueError(f"policy: acts on {n_observations} observation(s) and {n_actions} action(s), but the "
                             f"model '{self.name}' has {self.n_observations} observation(s) and {self.n_actions} "
                             "action(s)")

    def to_mapping(self) -> dict[str, Any]:
        """The model as plain nested lists, in the file format that :func:`model_from_mapping` reads."""
        out: dict[str, Any] = {"name": self.name, "transitions": self.transitions.tolist(),
                               "rewards": self.rewards.tolist(), "start": self.start.tolist()}
        if self.observations is not None:
            out["observations"] = self.observations.tolist()
        if self.discount is not None:
            out["discount"] = self.discount
        return out

    def __repr__(self) -> str:
        kind = "POMDP" if self.is_pomdp else "MDP"
        extra = f", observations={self.n_observations}" if self.is_pomdp else ""
        return f"FiniteModel({self.name!r}, {kind}, states={self.n_states}, actions={self.n_actions}{extra})"


def model_from_mapping(data: Mapping[str, Any], source: str = "model") -> FiniteModel:
    """Build a model from a mapping with the file keys; errors name the key (and ``source``)."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{source}: expected a table/object at the top level, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_FILE_KEYS))
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; "
                         f"allowed keys are {', '.join(_FILE_KEYS)}")
    for key in ("transitions", "rewards", "start"):
        if key not in data:
            raise ValueError(f"{source}: missing required key '{key}'")
    name = data.get("name", Path(source).stem if source != "model" else "model")
    try:
        return FiniteModel(transitions=data["transitions"], rewards=data["rewards"], start=data["start"],
                           observations=data.get("observations"), name=name, discount=data.get("discount"))
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


_MODEL_FILES: OrderedDict[tuple[str, bytes], FiniteModel] = OrderedDict()
"""The last few model files read, by the path as given and the SHA-256 of their bytes: a FiniteModel is immutable
(frozen, its arrays read-only), so a file read twice in one process (``covariant train MODEL`` reads γ from it
before building the run) is parsed once, and a file whose bytes changed is parsed again."""
_MODEL_FILES_KEPT = 4


def _read_model_file(path: Path) -> FiniteModel:
    suffix = path.suffix.lower()
    if suffix not in (".json", ".toml", ".pomdp"):
        raise ValueError(f"{path}: unknown model file type '{suffix}' (use .json, .toml or .POMDP)")
    raw = read_input(path, "model")
    key = (str(path), hashlib.sha256(raw).digest())
    model = _MODEL_FILES.get(key)
    if model is None:
        model = _parse_model_file(path, suffix, raw)
        _MODEL_FILES[key] = model
        while len(_MODEL_FILES) > _MODEL_FILES_KEPT:
            _MODEL_FILES.popitem(last=False)
    else:
        _MODEL_FILES.move_to_end(key)
    return model


def _parse_model_file(path: Path, suffix: str, raw: bytes) -> FiniteModel:
    """The model in a file's bytes: a Cassandra POMDP through its exact augmentation, or a JSON/TOML mapping."""
    if suffix == ".pomdp":
        from covariant.pomdp import pomdp_from_bytes
        return pomdp_from_bytes(raw, path).to_model()
    try:
        data = tomllib.loads(raw.decode("utf-8")) if suffix == ".toml" else strict_json_loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from None
    except ValueError as exc:  # strict_json_loads: a duplicate key or a NaN/Infinity constant
        raise ValueError(f"{path}: invalid JSON: {exc}") from None
    except RecursionError:
        raise ValueError(f"{path}: arrays nested too deeply to be a model") from None
    return model_from_mapping(data, source=str(path))


def two_state_mdp() -> FiniteModel:
    """Kakade's two-state MDP (paper §2.2, Figure 1).

    State 0: action 0 stays and earns 1; action 1 moves to state 1 and earns 0.
    State 1: action 0 stays and earns 2; action 1 moves to state 0 and earns 0."""
    P = np.zeros((2, 2, 2))
    P[0, 0, 0] = P[0, 1, 1] = P[1, 0, 1] = P[1, 1, 0] = 1.0
    R = np.array([[1.0, 0.0], [2.0, 0.0]])
    return FiniteModel(P, R, np.array([1.0, 0.0]), name="two-state")


def _benchmark(name: str) -> Callable[..., FiniteModel]:
    def factory(*args: int) -> FiniteModel:
        from covariant.pomdps import POMDPS
        return POMDPS[name](*args).to_model()
    return factory


BUILTIN_MODELS: dict[str, Callable[..., FiniteModel]] = {
    "two-state": two_state_mdp, **{name: _benchmark(name) for name in ("tiger", "t-maze", "load-unload",
                                                                      "heaven-hell", "4x3")}}
"""Built-in models by name; the POMDP benchmarks (:mod:`covariant.pomdps`) through their exact augmentation.
``t-maze:N`` and ``load-unload:N`` give the corridor length."""


def builtin_model(name: str) -> FiniteModel:
    """Return a built-in model by name (``NAME:N`` for a sized one), or raise a ValueError listing the known ones."""
    base, _, size = name.partition(":")
    factory = BUILTIN_MODELS.get(base)
    if factory is None or (size and base not in ("t-maze", "load-unload")):
        raise ValueError(f"model: unknown built-in '{name}' (known: {', '.join(sorted(BUILTIN_MODELS))}, "
                         "t-maze:N, load-unload:N; or give a path to a .json/.toml/.POMDP file)")
    if not size:
        return factory()
    if not size.isascii() or not size.isdigit():
        raise ValueError(f"model: '{name}': the length after ':' must be an integer")
    return factory(int(size))


def load_model(spec: str | Path) -> FiniteModel:
    """Load a model from a ``.json``/``.toml`` file, a Cassandra ``.POMDP`` file (:mod:`covariant.pomdp`, read
    through its exact augmentation), or by built-in name.

    A string that names an existing file, or ends in ``.json``/``.toml``/``.POMDP``, is read as a file; any other
    string is looked up among the built-ins. A file read again with the same bytes gives the same (immutable)
    model, parsed once."""
    path = Path(spec)
    if isinstance(spec, Path) or path.exists() or path.suffix.lower() in (".json", ".toml", ".pomdp"):
        return _read_model_file(path)
    return builtin_model(str(spec))


def random_model(n_states: int, n_actions: int, rng: np.random.Generator, n_observations: int | None = None,
                 concentration: float = 1.0, name: str = "random") -> FiniteModel:
    """A random model: Dirichlet(``concentration``) transition, start and observation rows, normal rewards.

    With Dirichlet rows every transition probability is positive, so the chain is ergodic (one recurrent class)
    under any policy. ``n_observations`` gives a POMDP; ``None`` an MDP."""
    for name_, value in (("n_states", n_states), ("n_actions", n_actions), ("n_observations", n_observations)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
            raise ValueError(f"{name_}: must be an integer >= 1, got {value!r}")
    if isinstance(concentration, bool) or not isinstance(concentration, (int, float, np.floating)) \
            or not np.isfinite(concentration) or concentration <= 0:
        raise ValueError(f"concentration: must be a finite number > 0, got {concentration!r}")
    alpha = np.full(n_states, concentration)
    P = rng.dirichlet(alpha, size=(n_states, n_actions))
    R = rng.standard_normal((n_states, n_actions))
    mu0 = rng.dirichlet(alpha)
    O = None if n_observations is None else rng.dirichlet(np.full(n_observations, concentration), size=n_states)
    return FiniteModel(P, R, mu0, O, name=name)
