"""argparse value types shared by the ``covariant`` command and its sub-command groups: each turns bad text into
argparse's one-line usage error (exit status 2) rather than a traceback."""

from __future__ import annotations

import argparse
import math

__all__ = ["finite_float", "integer"]


def finite_float(text: str) -> float:
    """A finite float, or an ``ArgumentTypeError`` naming the text."""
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
