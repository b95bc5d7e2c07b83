"""The comparison the reproducibility tests use: exact except for the solver's rounding-level residual."""

from history_records import comparable


def test_residuals_compare_within_rounding_and_everything_else_exactly():
    record = {"iteration": 0, "J": 0.5, "solver_residual": 1.1137035051056321e-15, "wall_time_s": 1.0}
    twin = {**record, "solver_residual": 1.1137035051056323e-15, "wall_time_s": 2.0}
    assert comparable([record]) == comparable([twin])  # the last bit of a residual, and the timings
    assert comparable([record]) != comparable([{**twin, "J": 0.5000000000000001}])  # any other field, to the bit
    assert comparable([{**record, "solver_residual": 1e-3}]) != comparable([{**record, "solver_residual": 1.001e-3}])
    assert comparable([{**record, "solver_residual": None}]) == comparable([{**record, "solver_residual": None}])
