"""The command grammar shared by every sub-command: options made from the one settings schema
(:mod:`covariant.config`), help that shows every default, ``--quiet``, progress bars on stderr, tables that are
never cut, numbers to sensible digits, and the flags' values as settings.

Nothing here imports rich (or anything heavy) at module level: ``covariant --help`` loads only argparse and the
schema. The machinery is general — a new option or sub-command gets its default in the help (:class:`HelpFormatter`),
``--quiet`` (:func:`add_quiet_flags`), progress (:func:`progress`) and uncut tables (:func:`make_console`) without
code of its own.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
from collections.abc import Sequence
from typing import Any

from covariant.config import OPTIONS, Option

__all__ = ["CAP_VARIABLE", "HelpFormatter", "add_named_options", "add_quiet_flags", "add_training_options",
           "apply_caps", "caps", "finite_float", "flag_values", "format_estimate", "format_number", "integer",
           "json_line", "make_console", "progress", "progress_shown", "right_table", "set_quiet", "shown",
           "table_width"]

_STATE = {"quiet": False}


def finite_float(text: str) -> float:
    """A finite float, or an ``ArgumentTypeError`` naming the text (argparse's one-line usage error, exit 2)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return value


def integer(text: str) -> int:
    """An integer, or an ``ArgumentTypeError`` naming the text."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None

_TYPES = {"int": integer, "float": finite_float}
_PROBLEM_WORDS = {"model": "finite models", "env": "environments", "tetris": "Tetris"}


def _default_text(option: Option, problems: tuple[str, ...]) -> str:
    shown = {p: v for p in problems if p in option.problems and (v := option.default_for(p)) is not None}
    if not shown:
        return ""
    if len(set(map(str, shown.values()))) == 1:
        value = next(iter(shown.values()))
        return "" if value is False else f" (default {value})"
    return " (default " + "; ".join(f"{v} for {_PROBLEM_WORDS[p]}" for p, v in shown.items()) + ")"


def add_training_options(parser: argparse.ArgumentParser, problems: tuple[str, ...]) -> None:
    """``--name`` for every option of ``problems`` (defaults None, so that only what was given overrides the
    config file); the help shows each default."""
    groups: dict[str, argparse._ArgumentGroup] = {}
    for option in OPTIONS:
        applies = [p for p in problems if p in option.problems]
        if not applies or not option.cli:
            continue
        label = "training" if len(applies) == len(problems) or len(problems) == 1 else _PROBLEM_WORDS[applies[0]]
        group = groups.setdefault(label, parser.add_argument_group(f"{label} options"))
        _add(group, option, option.help + _default_text(option, tuple(applies)), None,
             None if isinstance(option.choices, dict) else option.choices)


def _add(parser: argparse._ActionsContainer, option: Option, help_text: str, default: Any,
         choices: tuple[str, ...] | None) -> None:
    if option.kind == "bool" and option.default is None:  # unset, true or false: --NAME / --no-NAME
        parser.add_argument(f"--{option.name}", action=argparse.BooleanOptionalAction, default=default,
                            help=help_text)
    elif option.kind == "bool":
        parser.add_argument(f"--{option.name}", action="store_true", default=default, help=help_text)
    else:
        parser.add_argument(f"--{option.name}", type=_TYPES.get(option.kind, str), default=default, choices=choices,
                            metavar=option.metavar or (None if choices else option.name.split("-")[-1].upper()),
                            help=help_text)


def flag_values(args: argparse.Namespace) -> dict[str, Any]:
    """The schema's options that were given on the command line, by option name."""
    return {o.name: getattr(args, o.key) for o in OPTIONS if getattr(args, o.key, None) is not None}


CAP_VARIABLE = "COVARIANT_CAP"
"""Environment variable ``name=N,name=N,…``: caps on integer options, for a quick try of any command (and for the
README test, which shortens long examples with it). A capped option gets min(value, N) whether it was given or is
the default; for ``max-pieces`` and ``eval-max-pieces`` 0 (no limit) becomes N."""

_CAPPABLE = ("iterations", "sampled-iterations", "episodes", "eval-episodes", "max-pieces", "eval-max-pieces",
             "pieces", "repeats")
_ZERO_IS_UNLIMITED = ("max-pieces", "eval-max-pieces")


def caps() -> dict[str, int]:
    """The caps of :data:`CAP_VARIABLE` (empty when it is unset); a ValueError naming a bad entry."""
    out: dict[str, int] = {}
    for item in filter(None, (x.strip() for x in os.environ.get(CAP_VARIABLE, "").split(","))):
        name, _, value = item.partition("=")
        if name not in _CAPPABLE or not value.isdigit():
            raise ValueError(f"{CAP_VARIABLE}: expected NAME=N with NAME one of {', '.join(_CAPPABLE)}, got '{item}'")
        out[name] = int(value)
    return out


def apply_caps(values: dict[str, Any] | argparse.Namespace) -> None:
    """Cap the integer settings in ``values`` (option names as keys, or an argparse namespace) by :func:`caps`."""
    for name, cap in caps().items():
        key = name if isinstance(values, dict) else name.replace("-", "_")
        value = values.get(key) if isinstance(values, dict) else getattr(values, key, None)
        if not isinstance(value, int) or isinstance(value, bool):
            continue
        new = cap if value == 0 and name in _ZERO_IS_UNLIMITED else min(value, cap)
        if isinstance(values, dict):
            values[key] = new
        else:
            setattr(values, key, new)


def set_quiet(quiet: bool) -> None:
    """``--quiet``: no progress bars for the rest of this command (set once by the main command)."""
    _STATE["quiet"] = bool(quiet)


def progress_shown(json_mode: bool = False) -> bool:
    """Whether progress is drawn: on a terminal (stderr), without ``--quiet`` and without ``--json``."""
    return not (json_mode or _STATE["quiet"]) and sys.stderr.isatty()


def progress(json_mode: bool = False) -> Any:
    """A rich ``Progress`` on stderr (done / total, elapsed, ETA and a ``status`` field), shown only on a terminal,
    without ``--quiet`` and without ``--json``; a task with ``total=None`` shows a pulsing bar (work of unknown
    length). Disabled, it still accepts every call, so callers need no branches."""
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.fields[status]}"),
                    console=Console(stderr=True), transient=True, disable=not progress_shown(json_mode))


def add_quiet_flags(parser: argparse.ArgumentParser) -> None:
    """``-q/--quiet`` on every command of ``parser`` that runs something (every parser without sub-commands)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for action in subs:
        for child in dict.fromkeys(action.choices.values()):
            add_quiet_flags(child)
    if not subs and "--quiet" not in parser._option_string_actions:
        parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, adding "(default X)" to every option whose help does not already give its default."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help
        default = action.default
        if (text is None or text is argparse.SUPPRESS or not action.option_strings or "default" in text
                or default is None or default is False or default is argparse.SUPPRESS
                or isinstance(action, (argparse._HelpAction, argparse._VersionAction))):
            return text
        shown = ", ".join(map(str, default)) if isinstance(default, (list, tuple)) else str(default)
        return f"{text} (default {shown.replace('%', '%%')})"


def format_number(x: float | None, digits: int = 4) -> str:
    """``x`` to ``digits`` significant digits (``—`` for None, ``nan``/``inf`` as such)."""
    if x is None:
        return "—"
    x = float(x)
    return f"{x:.{digits}g}" if math.isfinite(x) else str(x)


def format_estimate(value: float, stderr: float | None, digits: int = 6) -> str:
    """``value ± stderr`` with the standard error to two significant digits and the value to the same decimal
    place (at most ``digits`` significant digits): ``12.346 ± 0.023``; a standard error below 10⁻⁶ of the value
    (a deterministic batch) is shown to one digit: ``1.998 ± 2e-17``."""
    if stderr is None or not math.isfinite(stderr) or not math.isfinite(value):
        return f"{format_number(value, digits)} ± n/a"
    if stderr <= 1e-6 * abs(value) or stderr == 0:
        return f"{value:.{digits}g} ± {stderr:.1g}"
    place = 1 - math.floor(math.log10(stderr))  # decimals that keep two digits of the standard error
    magnitude = math.floor(math.log10(abs(value))) + 1 if value else 1
    place = min(place, digits - magnitude)
    if place > 0:
        return f"{value:.{place}f} ± {stderr:.{place}f}"
    return f"{round(value, place):.0f} ± {round(stderr, place):.0f}"


def right_table(title: str, columns: Sequence[str], key_columns: int = 1) -> Any:
    """A rich table titled ``title`` with right-justified ``columns``; when it is wider than the terminal, the
    console of :func:`make_console` prints it in column groups, each repeating the first ``key_columns`` columns."""
    from rich import box
    from rich.markup import escape
    from rich.table import Table
    table = Table(title=escape(title), box=box.SIMPLE_HEAD, show_edge=False)
    table.key_columns = key_columns  # read by _split_table
    for column in columns:
        table.add_column(escape(column), justify="right", overflow="fold")
    return table


def _column_widths(table: Any) -> list[int]:
    """Each column's natural width in cells: its longest line (header or cell) plus padding and a rule."""
    from rich.cells import cell_len

    def longest(text: Any) -> int:
        return max((cell_len(line) for line in str(text).splitlines()), default=0)

    rule = 1 if table.box is not None else 0
    return [max(longest(column.header), *(longest(c) for c in column.cells), 0) + 2 + rule
            for column in table.columns]


def table_width(table: Any) -> int:
    """The cells a rich table of strings needs on one line per row (its natural width)."""
    edges = 1 if table.box is not None and table.show_edge else -1 if table.box is not None else 0
    return sum(_column_widths(table)) + edges


def _split_table(table: Any, width: int) -> list[Any]:
    """``table`` as column groups that each fit ``width`` cells, the key columns repeated in every group."""
    from rich.table import Table
    columns = table.columns
    key = min(getattr(table, "key_columns", 1), len(columns))
    widths = _column_widths(table)
    room = width - (table_width(table) - sum(widths)) - sum(widths[:key])
    groups: list[list[int]] = [[]]
    used = 0
    for j in range(key, len(columns)):
        if groups[-1] and used + widths[j] > room:
            groups.append([])
            used = 0
        groups[-1].append(j)
        used += widths[j]
    parts = []
    for n, group in enumerate(groups):
        title = table.title if len(groups) == 1 else f"{table.title} ({n + 1}/{len(groups)})"
        part = Table(title=title, show_header=table.show_header, box=table.box, show_edge=table.show_edge)
        chosen = [*range(key), *group]
        for j in chosen:
            part.add_column(columns[j].header, justify=columns[j].justify, overflow="fold")
        for row in zip(*(list(columns[j].cells) for j in chosen)):
            part.add_row(*row)
        parts.append(part)
    return parts


@functools.cache
def _table_console_class() -> type:
    from rich.console import Console
    from rich.table import Table

    class TableConsole(Console):
        """A rich Console whose tables are never cut: a table wider than the terminal is printed as column groups
        (each repeating its key columns); off a terminal the console is unboundedly wide."""

        def print(self, *objects: Any, **kwargs: Any) -> None:
            if self.is_terminal:
                objects = tuple(part for obj in objects for part in
                                (_split_table(obj, self.width) if isinstance(obj, Table)
                                 and table_width(obj) > self.width else [obj]))
            super().print(*objects, **kwargs)

    return TableConsole


def make_console() -> Any:
    """The console commands print to: on a terminal, as wide as it (wider tables printed in column groups); when
    stdout is not a terminal (piped, redirected), wide enough that no table or line is ever cut or wrapped
    (``COVARIANT_WIDTH`` overrides the width)."""
    cls = _table_console_class()
    width = os.environ.get("COVARIANT_WIDTH")
    if width is not None and not (width.isdigit() and int(width) >= 20):
        raise ValueError(f"COVARIANT_WIDTH: expected a number of columns >= 20, got '{width}'")
    if sys.stdout.isatty() and width is None:
        return cls()
    return cls(width=int(width or 100_000), soft_wrap=False)


def add_named_options(parser: argparse.ArgumentParser, names: tuple[str, ...], problem: str = "model",
                      defaults: dict[str, Any] | None = None) -> None:
    """The schema's options ``names`` with their defaults for ``problem`` (or ``defaults``) filled in — for the
    commands that do not train (``analyze``, ``estimate``), whose settings do not come from a config file."""
    by_name = {o.name: o for o in OPTIONS}
    for name in names:
        option = by_name[name]
        default = (defaults or {}).get(name, option.default_for(problem))
        _add(parser, option, option.help + ("" if default is None or default is False else f" (default {default})"),
             False if option.kind == "bool" else default, option.choices_for(problem))


def _non_finite_field(data: Any, where: str = "") -> str | None:
    """The dotted name of the first non-finite number in ``data`` (dicts and lists), or None."""
    if isinstance(data, float):
        return where if not math.isfinite(data) else None
    items = data.items() if isinstance(data, dict) else enumerate(data) if isinstance(data, (list, tuple)) else ()
    for key, value in items:
        found = _non_finite_field(value, f"{where}.{key}" if where else str(key))
        if found is not None:
            return found
    return None


def json_line(data: Any) -> str:
    """``data`` as one line of standard JSON; a ValueError naming the field if a number in it is not finite (JSON
    has no NaN or Infinity: such a value is an overflow the command reports, never a silent ``NaN``)."""
    field = _non_finite_field(data)
    if field is not None:
        raise ValueError(f"{field}: the result is not a finite number (an overflow: rescale the rewards, or shorten "
                         "the horizon)")
    return json.dumps(data, allow_nan=False) + "\n"


def shown(text: Any) -> str:
    """Data (a model's name, a path) made safe to print through rich: markup escaped, control characters (ANSI
    escapes, bells, newlines) written as ``\\xNN`` so that they never reach the terminal raw."""
    from rich.markup import escape
    clean = "".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in str(text))
    return escape(clean)
