"""POMDPs with action-dependent observations and (a, s, s', o) rewards, and Cassandra's ``.POMDP`` file format.

In Cassandra's format (the one pomdp-solve and most published POMDP problems use) the observation depends on the
action and the state it leads to, O(o | s', a), and the reward on R(a, s, s', o). :class:`POMDP` holds exactly that;
:meth:`POMDP.to_model` turns it into an ordinary :class:`~covariant.models.FiniteModel` by an exact state
augmentation, so that exact analysis and every sampler use one and the same process (docs/architecture.md, "POMDPs
and memory"):

* an augmented state is a pair (s, o): the hidden state and the observation received on entering it. Its observation
  is o, deterministically, and P((s, o), a, (s', o')) = T(s' | s, a) O(o' | s', a);
* the expected reward of (s, o) under a is Σ_{s', o'} T(s' | s, a) O(o' | s', a) R(a, s, s', o') (the estimators use
  E[r | s, a], which leaves every gradient estimate unbiased: r_t's future is independent of it given (s_t, a_t));
* **timing**: there is no observation before the first action. The first decision is taken on the extra
  observation ``start`` (index Ω, seen only at t = 0), from augmented states (s, start) with probability b₀(s).

Pairs (s', o) that no action can produce are left out, so the augmented model has at most S·(Ω + 1) states.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from covariant.models import FiniteModel

__all__ = ["POMDP", "START_OBSERVATION", "parse_pomdp", "read_pomdp", "write_pomdp"]

START_OBSERVATION = "start"
"""The name of the extra observation of the first decision (module docstring)."""


@dataclass(frozen=True, eq=False)
class POMDP:
    """``transitions`` T[a, s, s'], ``observations`` O[a, s', o], ``rewards`` R[a, s, s', o], ``start`` b₀[s],
    ``discount`` γ, and the names of states, actions and observations (Cassandra's semantics, module docstring)."""

    transitions: NDArray[np.float64]
    observations: NDArray[np.float64]
    rewards: NDArray[np.float64]
    start: NDArray[np.float64]
    discount: float
    states: tuple[str, ...]
    actions: tuple[str, ...]
    observation_names: tuple[str, ...]
    name: str = "pomdp"

    def __post_init__(self) -> None:
        A, S, Om = len(self.actions), len(self.states), len(self.observation_names)
        for key, shape in (("transitions", (A, S, S)), ("observations", (A, S, Om)), ("rewards", (A, S, S, Om)),
                           ("start", (S,))):
            array = np.array(getattr(self, key), dtype=np.float64)
            if array.shape != shape or not np.all(np.isfinite(array)):
                raise ValueError(f"{key}: expected finite values of shape {shape}, got {array.shape}")
            array.setflags(write=False)
            object.__setattr__(self, key, array)
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"discount: must be in [0, 1], got {self.discount}")
        for key in ("states", "actions", "observation_names"):
            names = getattr(self, key)
            counted = names == tuple(str(k) for k in range(len(names)))
            if not names or len(set(names)) != len(names) or not (counted or all(_NAME.fullmatch(n) and n not in _RESERVED for n in names)):
                raise ValueError(f"{key}: expected distinct names (letters, digits, _ - .) or 0 … n − 1")

    def to_model(self) -> FiniteModel:
        """The exact augmented :class:`FiniteModel` over pairs (s, o) (module docstring); its observation names are
        ``observation_names`` + (``start``,) and its ``discount`` is γ when γ < 1."""
        T, O, R = self.transitions, self.observations, self.rewards
        A, S, Om = O.shape
        pairs = [(s, Om) for s in range(S) if self.start[s] > 0] + [tuple(x) for x in np.argwhere(O.max(axis=0) > 0)]
        index = {p: i for i, p in enumerate(pairs)}
        s_of = np.array([p[0] for p in pairs])
        arrive = np.einsum("ast,ato->asto", T, O)  # T(s'|s,a) O(o|s',a)
        P = np.zeros((len(pairs), A, len(pairs)))
        for (s2, o2), j in index.items():
            if o2 < Om:
                P[:, :, j] = arrive[:, s_of, s2, o2].T
        P /= P.sum(axis=2, keepdims=True)
        rewards = np.einsum("asto,asto->sa", arrive, R)[s_of]
        mu0 = np.array([self.start[s] if o == Om else 0.0 for s, o in pairs])
        mu0 /= mu0.sum()
        obs = np.eye(Om + 1)[[o for _, o in pairs]]
        return FiniteModel(P, rewards, mu0, obs, name=self.name,
                           discount=self.discount if self.discount < 1.0 else None)


# --- the file format ---------------------------------------------------------------------------------------------

_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_\-.]*")
_COUNT = re.compile(r"[0-9]+")
_RESERVED = ("discount", "values", "states", "actions", "observations", "start", "T", "O", "R", "uniform",
             "identity", "include", "exclude", "reward", "cost")
_MAX_ENTRIES = 20_000_000
"""At most this many numbers in R[a, s, s', o] (160 MB): a larger declaration is refused with its line."""
_PREAMBLE = ("discount", "values", "states", "actions", "observations")
_KEYWORDS = (*_PREAMBLE, "start", "T", "O", "R")
_SUM_TOLERANCE = 1e-6
"""How far a row of a file may stray from summing to one (written numbers are rounded); :meth:`POMDP.to_model`
normalises the augmented rows exactly."""


class _Tokens:
    """The tokens of a file, with their line numbers; ``fail`` raises the one-line error."""

    def __init__(self, text: str, source: str) -> None:
        self.source, self.items = source, []
        for number, line in enumerate(text.splitlines(), 1):
            for token in re.findall(r":|[^\s:]+", line.split("#", 1)[0]):
                self.items.append((token, number))
        self.last_line = len(text.splitlines()) or 1

    def fail(self, line: int, message: str) -> ValueError:
        return ValueError(f"{self.source}: line {line}: {message}")


def _statements(tokens: _Tokens) -> list[tuple[str, int, list[tuple[str, int]]]]:
    """Split the tokens into (keyword, line, the tokens after its colon) statements."""
    items, out, i = tokens.items, [], 0

    def starts(j: int) -> int:  # the number of tokens of the keyword and its colon at j, or 0
        if j + 1 < len(items) and items[j][0] in _KEYWORDS and items[j + 1][0] == ":":
            return 2
        if j + 2 < len(items) and items[j][0] == "start" and items[j + 1][0] in ("include", "exclude") \
                and items[j + 2][0] == ":":
            return 3
        return 0

    while i < len(items):
        width = starts(i)
        if not width:
            raise tokens.fail(items[i][1], f"expected a declaration such as 'states:' or 'T:', got '{items[i][0]}'")
        keyword = " ".join(t for t, _ in items[i:i + width - 1])
        j = i + width
        while j < len(items) and not starts(j):
            j += 1
        out.append((keyword, items[i][1], items[i + width:j]))
        i = j
    return out


def _numbers(tokens: _Tokens, values: list[tuple[str, int]], count: int, what: str, line: int) -> NDArray[np.float64]:
    if len(values) != count:
        where = values[min(len(values), count)][1] if len(values) > count else (values[-1][1] if values else line)
        raise tokens.fail(where, f"{what}: expected {count} number(s), got {len(values)}")
    for token, at in values:
        if not _NUMBER.fullmatch(token):
            raise tokens.fail(at, f"{what}: '{token}' is not a number")
    out = np.array([float(t) for t, _ in values])
    if not np.all(np.isfinite(out)):
        raise tokens.fail(values[int(np.argmin(np.isfinite(out)))][1], f"{what}: a number is too large")
    return out


def _declare(tokens: _Tokens, keyword: str, values: list[tuple[str, int]], line: int) -> tuple[str, ...]:
    if len(values) == 1 and _COUNT.fullmatch(values[0][0]):
        n = int(values[0][0])
        if not 1 <= n <= _MAX_ENTRIES:
            raise tokens.fail(line, f"{keyword}: need between 1 and {_MAX_ENTRIES} of them, got {n}")
        return tuple(str(k) for k in range(n))
    names = tuple(t for t, _ in values)
    for token, at in values:
        if not _NAME.fullmatch(token) or token in _RESERVED:
            raise tokens.fail(at, f"{keyword}: '{token}' is not a count or a name (nor may a name be a keyword)")
    if not names:
        raise tokens.fail(line, f"{keyword}: expected a count or a list of names")
    if len(set(names)) != len(names):
        raise tokens.fail(line, f"{keyword}: a name is declared twice")
    return names


def _indices(tokens: _Tokens, token: str, at: int, names: tuple[str, ...], what: str) -> list[int]:
    """'*' (every index), a declared name, or a number below the count."""
    if token == "*":
        return list(range(len(names)))
    if token in names:
        return [names.index(token)]
    if _COUNT.fullmatch(token) and int(token) < len(names):
        return [int(token)]
    raise tokens.fail(at, f"unknown {what} '{token}' (known: {', '.join(names[:8])}{', …' if len(names) > 8 else ''})")


def _specifiers(tokens: _Tokens, body: list[tuple[str, int]], line: int, most: int) -> tuple[list, list]:
    """The colon-separated names at the head of a T/O/R statement and the values after them."""
    if not body or body[0][0] == ":":
        raise tokens.fail(body[0][1] if body else line, "expected an action name, number or '*'")
    spec, i = [body[0]], 1
    while i < len(body) and body[i][0] == ":":
        if i + 1 >= len(body) or body[i + 1][0] == ":":
            raise tokens.fail(body[i][1], "expected a name, number or '*' after ':'")
        spec.append(body[i + 1])
        i += 2
    if len(spec) > most:
        raise tokens.fail(spec[most][1], f"too many ':' fields (at most {most})")
    return spec, body[i:]


def _preamble(tokens: _Tokens, keyword: str, body: list[tuple[str, int]], line: int) -> object:
    """The value of a ``discount:``, ``values:``, ``states:``, ``actions:`` or ``observations:`` declaration."""
    if keyword == "discount":
        value = float(_numbers(tokens, body, 1, "discount", line)[0])
        if not 0.0 <= value <= 1.0:
            raise tokens.fail(line, f"discount: must be in [0, 1], got {value:g}")
        return value
    if keyword == "values":
        if len(body) != 1 or body[0][0] not in ("reward", "cost"):
            raise tokens.fail(line, "values: expected 'reward' or 'cost'")
        return body[0][0]
    return _declare(tokens, keyword, body, line)


_KINDS = {"T": ("action", "state", "state"), "O": ("action", "state", "observation"),
          "R": ("action", "state", "state", "observation")}


def _entry(tokens: _Tokens, keyword: str, body: list[tuple[str, int]], line: int,
           names: dict[str, tuple[str, ...]]) -> tuple[list[list[int]], NDArray[np.float64] | float]:
    """The indices (one list per ':' field, '*' expanded) and the values of one T:, O: or R: entry: a number after
    all fields, a row or a matrix after fewer, or ``uniform`` / ``identity`` (T: and O: only)."""
    kinds = _KINDS[keyword]
    spec, values = _specifiers(tokens, body, line, len(kinds))
    if keyword == "R" and len(spec) < 2:
        raise tokens.fail(line, "R: expected at least 'R: action : state'")
    idx = [_indices(tokens, t, at, names[kinds[k]], kinds[k]) for k, (t, at) in enumerate(spec)]
    shape = tuple(len(names[k]) for k in kinds[len(spec):])
    what = f"{keyword}: " + " : ".join(t for t, _ in spec)
    if keyword != "R" and shape and len(values) == 1 and values[0][0] in ("uniform", "identity"):
        if values[0][0] == "identity" and (keyword != "T" or len(spec) != 1):
            raise tokens.fail(values[0][1], f"{what}: 'identity' is only for a whole T matrix")
        return idx, np.eye(shape[0]) if values[0][0] == "identity" else np.full(shape, 1.0 / shape[-1])
    block = _numbers(tokens, values, int(np.prod(shape)) if shape else 1, what, line)
    return idx, block.reshape(shape) if shape else float(block[0])


def parse_pomdp(text: str, source: str = "pomdp") -> POMDP:
    """A :class:`POMDP` from the text of a ``.POMDP`` file; a ValueError ``source: line N: what is wrong``.

    Declarations (``discount``, ``values``, ``states``, ``actions``, ``observations``) come first; then ``start``
    and the T:, O:, R: entries, later entries overwriting earlier ones; unset T and O entries are 0, so every row
    must be given. Rows must sum to one within 10⁻⁶."""
    tokens = _Tokens(text, source)
    decl: dict[str, object] = {}
    arrays: dict[str, NDArray[np.float64]] = {}
    start, touched = None, {}
    for keyword, line, body in _statements(tokens):
        if keyword in _PREAMBLE:
            if arrays:
                raise tokens.fail(line, f"'{keyword}:' must come before the first T:, O:, R: or start: entry")
            if keyword in decl:
                raise tokens.fail(line, f"'{keyword}:' is given twice")
            decl[keyword] = _preamble(tokens, keyword, body, line)
            continue
        if not arrays:
            for needed in ("states", "actions", "observations"):
                if needed not in decl:
                    raise tokens.fail(line, f"'{needed}:' must be declared before '{keyword}:'")
            names = {"state": decl["states"], "action": decl["actions"], "observation": decl["observations"]}
            S, A, Om = (len(names[k]) for k in ("state", "action", "observation"))  # type: ignore[arg-type]
            if A * S * S * Om > _MAX_ENTRIES:
                raise tokens.fail(line, f"{A} actions × {S}² states × {Om} observations is too large "
                                  f"(at most {_MAX_ENTRIES} reward entries)")
            arrays = {"T": np.zeros((A, S, S)), "O": np.zeros((A, S, Om)), "R": np.zeros((A, S, S, Om))}
        if keyword.startswith("start"):
            if start is not None:
                raise tokens.fail(line, "the start distribution is given twice")
            start = _start(tokens, keyword, body, line, names["state"])  # type: ignore[arg-type]
            continue
        idx, block = _entry(tokens, keyword, body, line, names)  # type: ignore[arg-type]
        arrays[keyword][np.ix_(*idx)] = block
        if keyword != "R":  # where a row was last written, for the error if it does not sum to one
            for a in idx[0]:
                for s in (idx[1] if len(idx) > 1 else range(S)):
                    touched[(keyword, a, s)] = body[-1][1] if body else line
    if not arrays:
        raise tokens.fail(tokens.last_line, "no T: entries (and no states/actions/observations before them)")
    if "discount" not in decl:
        raise tokens.fail(tokens.last_line, "no 'discount:' declaration")
    states, actions = names["state"], names["action"]
    for key in ("T", "O"):
        array = arrays[key]
        sums = array.sum(axis=-1)
        for a, s in np.argwhere((np.abs(sums - 1.0) > _SUM_TOLERANCE) | (array.min(axis=-1) < 0)):
            at = touched.get((key, int(a), int(s)), tokens.last_line)
            bad = "has a negative entry" if array[a, s].min() < 0 else f"sums to {sums[a, s]:.9g}, not 1"
            raise tokens.fail(at, f"{key}: the row of action '{actions[a]}', state '{states[s]}' {bad}")
    sign = -1.0 if decl.get("values", "reward") == "cost" else 1.0
    return POMDP(arrays["T"], arrays["O"], sign * arrays["R"], np.full(S, 1.0 / S) if start is None else start,
                 float(decl["discount"]), states, actions, names["observation"],  # type: ignore[arg-type]
                 name=Path(source).stem if source != "pomdp" else "pomdp")


def _start(tokens: _Tokens, keyword: str, body: list[tuple[str, int]], line: int,
           states: tuple[str, ...]) -> NDArray[np.float64]:
    S = len(states)
    if keyword != "start":  # start include: / start exclude: a list of states
        chosen = np.zeros(S, dtype=bool)
        if not body:
            raise tokens.fail(line, f"{keyword}: expected a list of states")
        for token, at in body:
            chosen[_indices(tokens, token, at, states, "state")] = True
        if keyword.endswith("exclude"):
            chosen = ~chosen
        if not chosen.any():
            raise tokens.fail(line, f"{keyword}: leaves no start state")
        return chosen / chosen.sum()
    if len(body) == 1 and body[0][0] == "uniform":
        return np.full(S, 1.0 / S)
    if len(body) == 1 and (S > 1 or not _NUMBER.fullmatch(body[0][0])):
        return np.eye(S)[_indices(tokens, body[0][0], body[0][1], states, "state")[0]]
    mu0 = _numbers(tokens, body, S, "start", line)
    if mu0.min() < 0 or abs(mu0.sum() - 1.0) > _SUM_TOLERANCE:
        raise tokens.fail(line, f"start: not a distribution (sum {mu0.sum():.9g})")
    return mu0


def read_pomdp(path: str | Path) -> POMDP:
    """:func:`parse_pomdp` of a file; errors name the file and the line."""
    from covariant.io import read_input
    path = Path(path)
    return pomdp_from_bytes(read_input(path, "model"), path)


def pomdp_from_bytes(raw: bytes, path: str | Path) -> POMDP:
    """:func:`parse_pomdp` of a file's bytes already read (:func:`read_pomdp`); errors name ``path`` and the line."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ValueError(f"{path}: line {line}: not UTF-8 text ({exc.reason})") from None
    return parse_pomdp(text, str(path))


def write_pomdp(pomdp: POMDP) -> str:
    """The text of a ``.POMDP`` file that :func:`parse_pomdp` reads back to the same arrays (every number in its
    shortest exact form; rewards as ``values: reward``)."""
    def names(xs: tuple[str, ...]) -> str:
        return str(len(xs)) if xs == tuple(str(k) for k in range(len(xs))) else " ".join(xs)

    lines = [f"# {pomdp.name}", f"discount: {pomdp.discount!r}", "values: reward", f"states: {names(pomdp.states)}",
             f"actions: {names(pomdp.actions)}", f"observations: {names(pomdp.observation_names)}",
             "start: " + " ".join(repr(float(p)) for p in pomdp.start)]
    row = " ".join
    for a, act in enumerate(pomdp.actions):
        for s, state in enumerate(pomdp.states):
            lines.append(f"T: {act} : {state}\n" + row(repr(float(p)) for p in pomdp.transitions[a, s]))
        for s, state in enumerate(pomdp.states):
            lines.append(f"O: {act} : {state}\n" + row(repr(float(p)) for p in pomdp.observations[a, s]))
    for a, s, s2, o in np.argwhere(pomdp.rewards != 0):
        lines.append(f"R: {pomdp.actions[a]} : {pomdp.states[s]} : {pomdp.states[s2]} : "
                     f"{pomdp.observation_names[o]} {float(pomdp.rewards[a, s, s2, o])!r}")
    return "\n".join(lines) + "\n"
