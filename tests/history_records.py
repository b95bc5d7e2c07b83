"""History records as the reproducibility tests compare them: every field to the bit, except the timings (which
differ between runs) and ``solver_residual``, compared to within rounding.

The residual is a diagnostic of how exactly a solve met its system, ‖Gx − g‖/‖g‖ or eNAC's projected
‖Mᵀ(Mc − y)‖/‖Mᵀy‖. When the solve is exact it is rounding noise (about 1e-15), and its last bit can change with
the order in which the BLAS kernels add the terms of Gx − g. That order is the CPU's, not ours: it differed between
a Ray worker's run and a local run on an AMD EPYC with θ identical to the bit. Everything the run learns from,
θ included, is still compared exactly."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

RESIDUAL_REL = 1e-9
RESIDUAL_ABS = 1e-14


class Residual(float):
    """A solver residual that equals another within RESIDUAL_REL (relative) or RESIDUAL_ABS (absolute); not
    hashable (an approximate equality has no consistent hash), which record comparison does not need."""

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, (int, float)):
            return NotImplemented
        return math.isclose(float(self), float(other), rel_tol=RESIDUAL_REL, abs_tol=RESIDUAL_ABS)

    def __ne__(self, other: object) -> bool:
        equal = self.__eq__(other)
        return equal if equal is NotImplemented else not equal


def comparable(history: Any) -> list[dict[str, Any]]:
    """The records without their timings, with ``solver_residual`` compared to within rounding (module docstring)."""
    out = []
    for record in history:
        kept = {k: v for k, v in record.items() if not k.startswith("wall_time") and k != "eval_seconds"}
        if isinstance(kept.get("solver_residual"), float):
            kept["solver_residual"] = Residual(kept["solver_residual"])
        out.append(kept)
    return out


class Crash(Exception):
    """A run stopped in its middle, as a killed process would stop it."""


def crash_at(iteration: int) -> Callable[[Any], None]:
    """A loop callback that raises :class:`Crash` when the run reaches ``iteration`` (the checkpoints written before it
    are on disk; that iteration's is not)."""

    def crash(state: Any) -> None:
        if state.iteration == iteration:
            raise Crash

    return crash


def assert_resume_matches(options: dict[str, Any], reference: Any, out: Path, *, at: int = 1) -> Any:
    """``train(**options)`` into ``out`` with a checkpoint after every iteration, crashed at iteration ``at`` and
    resumed: the resumed run's θ must equal ``reference``'s to the bit and its history ``reference``'s as
    :func:`comparable` records. Returns the resumed result."""
    import pytest

    from covariant.training import resume, train
    with pytest.raises(Crash):
        train(**options, out=str(out), checkpoint_every=1, callbacks=[crash_at(at)])
    resumed, _ = resume(out)
    assert resumed.theta.tobytes() == reference.theta.tobytes()
    assert comparable(resumed.history) == comparable(reference.history)
    return resumed


def assert_ray_matches(options: dict[str, Any], reference: Any, workers: int = 2) -> Any:
    """``train(**options)`` on ``workers`` Ray workers of a local two-CPU cluster (started and shut down here):
    θ must equal ``reference``'s to the bit and the history ``reference``'s as :func:`comparable` records. Skipped
    without Ray. Returns the remote result."""
    import pytest

    from covariant.training import train
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        remote = train(**options, backend="ray", workers=workers)
    finally:
        ray.shutdown()
    assert remote.theta.tobytes() == reference.theta.tobytes()
    assert comparable(remote.history) == comparable(reference.history)
    return remote
