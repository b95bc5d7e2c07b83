"""The feature sets of the Tetris literature (definitions with worked examples in docs/tetris.md).

Every feature describes the afterstate: the board after the piece has landed and full rows were cleared (landing
height and eroded piece cells also describe the move itself). Column heights count from the floor; a hole is an
empty cell with a filled cell somewhere above it in its column.

* ``bt22`` — Bertsekas & Tsitsiklis, *Neuro-Dynamic Programming* (1996), §8.3: the W column heights, the W − 1
  absolute differences of adjacent heights, the maximum height, the number of holes and a constant 1
  (2W + 2 features; 22 on a 10-wide board).
* ``dellacherie`` — Pierre Dellacherie's hand-tuned player as described by Fahey (2003) and Thiéry & Scherrer
  (2009): landing height, eroded piece cells, row transitions, column transitions, holes, cumulative wells.
* ``bcts`` — Thiéry & Scherrer, *Building Controllers for Tetris* (ICGA Journal 2009): Dellacherie's six, hole
  depth and rows with holes.
"""

from __future__ import annotations

from covariant.tetris import _kernels as K

__all__ = ["FEATURE_SETS", "feature_code", "feature_names", "n_features"]

FEATURE_SETS: tuple[str, ...] = ("bt22", "dellacherie", "bcts")

_CODES = {"bt22": K.FS_BT22, "dellacherie": K.FS_DELLACHERIE, "bcts": K.FS_BCTS}
_DELLACHERIE = ("landing_height", "eroded_piece_cells", "row_transitions", "column_transitions", "holes", "wells")


def feature_code(name: str) -> int:
    """The kernel code of a feature-set name; ValueError naming the field for an unknown one."""
    if name not in _CODES:
        raise ValueError(f"features: unknown '{name}' (choose from {', '.join(FEATURE_SETS)})")
    return _CODES[name]


def feature_names(name: str, width: int = 10) -> tuple[str, ...]:
    """The names of the features of a set, in the order of the feature vectors."""
    feature_code(name)
    if name == "bt22":
        return (tuple(f"height_{c}" for c in range(width)) + tuple(f"height_diff_{c}_{c + 1}" for c in range(width - 1))
                + ("max_height", "holes", "constant"))
    if name == "dellacherie":
        return _DELLACHERIE
    return _DELLACHERIE + ("hole_depth", "rows_with_holes")


def n_features(name: str, width: int = 10) -> int:
    """The length of the feature vectors of a set on a board of this width."""
    return len(feature_names(name, width))
