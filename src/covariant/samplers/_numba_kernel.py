"""The compiled inner loop of the ``numba`` sampler backend (imported only when that backend is used).

It follows the randomness layout of :mod:`covariant.samplers.finite` to the bit: the same uniforms, the same inverse-CDF
lookups (``row + u`` searched in the shifted cumulative table, first entry greater than it), the same termination test —
so both backends return identical paths for the same generator."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _lookup(table: np.ndarray, row: int, u: float, n_out: int) -> int:
    x = row + u
    lo, hi = 0, table.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if table[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    return min(max(lo - row * n_out, 0), n_out - 1)


@numba.njit(cache=True)
def advance_block(block, t0, s, alive, lengths, states, observations, actions, rewards, trans_table, n_states,
                  obs_table, has_obs, n_obs, act_table, n_actions, R, cont, use_cont):  # pragma: no cover
    """Advance every live path through one (steps, 4, N) block of uniforms, writing from time t0 on."""
    n_steps, N = block.shape[0], block.shape[2]
    for i in range(N):
        if not alive[i]:
            continue
        si = s[i]
        for dt in range(n_steps):
            t = t0 + dt
            o = _lookup(obs_table, si, block[dt, 0, i], n_obs) if has_obs else si
            a = _lookup(act_table, o, block[dt, 1, i], n_actions)
            states[i, t], observations[i, t], actions[i, t], rewards[i, t] = si, o, a, R[si, a]
            if use_cont and block[dt, 3, i] >= cont:
                lengths[i] = t + 1
                alive[i] = False
                break
            si = _lookup(trans_table, si * n_actions + a, block[dt, 2, i], n_states)
        s[i] = si
