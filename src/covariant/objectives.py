"""The three objectives of the paper, as validated settings shared by exact analysis and sampling.

* ``finite`` — J_T = E[Σ_{t<T} R(s_t, a_t)] (§4.1, Algorithm 1);
* ``average`` — J = lim (1/T) E[Σ_{t<T} R(s_t, a_t)] (§4.2, Theorem 1);
* ``discounted`` — J_γ = E[Σ_t γᵗ R(s_t, a_t)] from the start distribution (§4.2, Theorem 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["OBJECTIVE_KINDS", "Objective", "ObjectiveKind"]

ObjectiveKind = Literal["finite", "average", "discounted"]
OBJECTIVE_KINDS: tuple[str, ...] = ("finite", "average", "discounted")


@dataclass(frozen=True)
class Objective:
    """Which return is maximised: ``kind`` with its ``horizon`` T (finite) or ``discount`` γ (discounted)."""

    kind: ObjectiveKind
    horizon: int | None = None
    discount: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in OBJECTIVE_KINDS:
            raise ValueError(f"objective: unknown kind '{self.kind}' (choose from {', '.join(OBJECTIVE_KINDS)})")
        if self.kind == "finite":
            if self.horizon is None:
                raise ValueError("horizon: the finite objective needs a horizon T >= 1")
            if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, float, np.integer)) \
                    or not math.isfinite(self.horizon) or int(self.horizon) != self.horizon or self.horizon < 1:
                raise ValueError(f"horizon: must be an integer >= 1, got {self.horizon}")
            object.__setattr__(self, "horizon", int(self.horizon))
        if self.kind == "discounted":
            if self.discount is None:
                raise ValueError("discount: the discounted objective needs a discount factor in [0, 1)")
            if isinstance(self.discount, bool) or not isinstance(self.discount, (int, float, np.floating)):
                raise ValueError(f"discount: must be a number in [0, 1), got {self.discount!r}")
            g = float(self.discount)
            if not math.isfinite(g) or not 0.0 <= g < 1.0:
                raise ValueError(f"discount: must be in [0, 1), got {self.discount}")
            object.__setattr__(self, "discount", g)

    @classmethod
    def finite(cls, horizon: int) -> Objective:
        """The finite-horizon objective with horizon T."""
        return cls("finite", horizon=horizon)

    @classmethod
    def average(cls) -> Objective:
        """The average-reward objective."""
        return cls("average")

    @classmethod
    def discounted(cls, discount: float) -> Objective:
        """The discounted start-state objective with factor γ."""
        return cls("discounted", discount=discount)

    def describe(self) -> str:
        """A short human label, e.g. ``finite (T=10)``."""
        if self.kind == "finite":
            return f"finite (T={self.horizon})"
        if self.kind == "discounted":
            return f"discounted (γ={self.discount:g})"
        return "average"
