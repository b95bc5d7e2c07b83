"""Gymnasium registrations of covariant's environments.

``import covariant`` registers them, so ``gymnasium.make("covariant/Tetris-v0")`` works after it (or, without an
import, ``gymnasium.make("covariant:covariant/Tetris-v0")``, which imports the package first). The entry points
are strings, so registering imports none of the environment modules.
"""

from __future__ import annotations

import gymnasium

__all__ = ["ENVIRONMENTS", "register_envs"]

#: Environment id → entry point ("module:class").
ENVIRONMENTS: dict[str, str] = {"covariant/Tetris-v0": "covariant.tetris.env:TetrisEnv",
                                "covariant/LQR-v0": "covariant.lqr.env:LQREnv"}


def register_envs() -> None:
    """Register every environment in :data:`ENVIRONMENTS` with Gymnasium (idempotent)."""
    for env_id, entry_point in ENVIRONMENTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point)
