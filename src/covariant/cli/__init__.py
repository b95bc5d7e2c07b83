"""The ``covariant`` command line.

Library code never prints; this package renders results (rich tables, progress bars, JSON) and turns bad input
into one line on stderr with exit status 2. Every training command shares one grammar (:mod:`covariant.config`,
:mod:`covariant.cli.options`): the same option means the same thing in ``train``, ``tetris train`` and the TOML
files they read and write.

Start-up is kept short: only the sub-command named on the command line has its parser built (and its module
imported); the others are listed by name and summary (:data:`COMMANDS`), so ``covariant --help`` and ``covariant
--version`` import neither rich nor numpy.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from importlib import import_module
from typing import Any, NoReturn

from covariant import __version__
from covariant.cli.options import HelpFormatter, add_quiet_flags, apply_caps, make_console, set_quiet

__all__ = ["COMMANDS", "main"]

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
_VALUE_OPTIONS_MAY_BE_NEGATIVE = ("--theta", "--init-log-std", "--target-return", "--mean-scale",
                                  "--log-std-scale", "--scale")

#: Sub-command → (module, the function that adds its parser, the one-line summary shown by ``covariant --help``).
#: The function is called as ``fn(sub, name, summary)`` and sets the parser's ``handler`` default.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "analyze": ("covariant.cli.finite", "add_analyze_parser",
                "exact J, gradient, path metric and natural gradient of a finite model"),
    "estimate": ("covariant.cli.finite", "add_estimate_parser",
                 "sampled J, gradient (with standard errors), metric and natural gradient"),
    "train": ("covariant.cli.train", "add_model_train_parser", "sampled policy search on a finite model or a "
              "Gymnasium environment (vanilla, natural, eNAC or NAC)"),
    "reproduce": ("covariant.cli.reproduce", "add_reproduce_parser", "reproduce one of the paper's experiments"),
    "tetris": ("covariant.cli.tetris", "add_tetris_parser",
               "Tetris: train, play, inspect afterstates, benchmark the simulator"),
    "compare": ("covariant.cli.runs", "add_compare_parser", "learning curves of finished runs in one figure and a "
                "table (median and spread over seeds)"),
    "show": ("covariant.cli.runs", "add_show_parser", "a finished run's settings and final figures"),
}


class _UsageError(Exception):
    """Bad command-line input, reported as one line with exit status 2."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (no usage dump) and exit status 2, and whose help
    shows every option's default (:class:`~covariant.cli.options.HelpFormatter`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        from covariant.config import RENAMED
        if message.startswith("unrecognized arguments:"):
            for flag in message.split(":", 1)[1].split():
                if flag.startswith("--") and flag[2:] in RENAMED:
                    name, value = RENAMED[flag[2:]]
                    raise _UsageError(f"{flag}: replaced by --{name} {value}")
        raise _UsageError(message)


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    """Turn ``--theta -0.5,1`` into ``--theta=-0.5,1`` so argparse does not read the value as an option."""
    out: list[str] = []
    rest = iter(argv)
    for arg in rest:
        value = next(rest, None) if arg in _VALUE_OPTIONS_MAY_BE_NEGATIVE else None
        out.append(arg if value is None else f"{arg}={value}")
    return out


def _build_parser(argv: Sequence[str] = ()) -> _Parser:
    """The parser, with the full parser of the sub-command named in ``argv`` (the first word that is one) and a
    summary-only entry for each other sub-command."""
    parser = _Parser(prog="covariant", description="Covariant (natural) policy search: exact analysis, sampled "
                     "training on finite models, Gymnasium environments and Tetris, and the paper's experiments "
                     "(Bagnell & Schneider, IJCAI 2003).")
    parser.add_argument("--version", action="version", version=f"covariant {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    named = next((a for a in argv if a in COMMANDS), None)
    for name, (module, adder, summary) in COMMANDS.items():
        if name not in sub.choices:
            if name == named:
                getattr(import_module(module), adder)(sub, name, summary)
            else:
                sub.add_parser(name, help=summary)
    add_quiet_flags(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``covariant`` command; returns the exit status."""
    argv = _join_negative_values(sys.argv[1:] if argv is None else argv)
    parser = _build_parser(argv)
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return EXIT_USAGE
        set_quiet(getattr(args, "quiet", False))
        apply_caps(args)
        handler = getattr(args, "handler", None)
        if handler is None:
            raise ValueError(f"{args.command}: give a sub-command (see covariant {args.command} --help)")
        return handler(args, make_console())
    except (_UsageError, ValueError) as exc:
        print(f"covariant: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("covariant: interrupted (a run with --checkpoint-every continues with `covariant train --resume OUT`)",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as exc:  # the machine, not the input: a full disk, a folder removed under the run
        print(f"covariant: error: {exc.strerror or exc}{f' ({exc.filename})' if exc.filename else ''}; nothing "
              "half-written was left in place", file=sys.stderr)
        return 1
    except MemoryError as exc:
        print(f"covariant: error: out of memory ({' '.join(str(exc).split())}); ask for less (a smaller model; "
              "fewer episodes or a shorter horizon where paths are sampled)", file=sys.stderr)
        return EXIT_USAGE
    finally:
        set_quiet(False)
