"""Learning algorithms built from the shared parts (directions, metrics, step rules)."""

from covariant.algorithms.exact_ascent import AscentTrace, exact_ascent

__all__ = ["AscentTrace", "exact_ascent"]
