"""The classic POMDP benchmarks as :class:`~covariant.pomdp.POMDP` values (Cassandra semantics; built-in models).

Each docstring states the best memoryless value found and the value a policy with memory reaches, both computed
exactly by this library (the discounted objective from b₀, through the augmentation of :mod:`covariant.pomdp`,
whose first decision is taken on the ``start`` observation) and checked by ``tests/test_pomdps.py``; the memoryless
and FSC values are the best of exact natural-gradient ascent from several starts (``tests/test_pomdps.py``), so
they are values *reached*, not proven optima, except where a docstring proves optimality. Published values were
searched for in public pages, documentation and code (solver logs included): only tiger's was found for the
exact problem and is cited; this heaven/hell is a 12-state variant of Geffner & Bonet's 20-state map, and the
T-maze and load/unload values are those of the fully observed MDP, proved here by counting steps.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from covariant.pomdp import POMDP

__all__ = ["CONTROLLERS", "POMDPS", "STATED_VALUES", "four_by_three", "heaven_hell", "load_unload", "t_maze", "tiger"]


def _observe(obs_of_state: list[int], n_actions: int, n_obs: int) -> NDArray[np.float64]:
    """O[a, s', o] = 1 for the observation of s', whatever the action."""
    return np.broadcast_to(np.eye(n_obs)[obs_of_state], (n_actions, len(obs_of_state), n_obs)).copy()


def _arrival_rewards(r: NDArray[np.float64], n_obs: int) -> NDArray[np.float64]:
    """R[a, s, s', o] from rewards r[a, s, s'] that do not depend on the observation."""
    return np.repeat(r[..., None], n_obs, axis=3)


def tiger(discount: float = 0.95) -> POMDP:
    """The tiger problem (Kaelbling, Littman & Cassandra 1998): listen (−1, hears the tiger's side right with
    probability 0.85) or open a door (+10 for the treasure, −100 for the tiger; the problem then restarts uniformly).

    Values (γ = 0.95, b₀ = (½, ½)): best deterministic memoryless −20.0 (always listen); best memoryless found
    −20.0; with memory 19.371, the 4-node controller of :data:`CONTROLLERS` (open once the heard sides differ by
    two), which value iteration on the belief confirms optimal to 0.01 (``tests/test_pomdps.py``). Published: SARSOP
    (Kurniawati, Hsu & Lee 2008) converges on the same problem (γ = 0.95, uniform start belief) to 19.3714 at the
    start belief, in the solver log of pomdp_py's tests (h2r/pomdp-py, ``tests/README.md``); the conventions agree
    (the first action is taken before any observation, rewards R(s, a), the value of the start belief)."""
    A, S = 3, 2  # listen, open-left, open-right; tiger-left, tiger-right
    T = np.stack([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    O = np.stack([np.array([[0.85, 0.15], [0.15, 0.85]]), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    r = np.zeros((A, S, S))
    r[0] = -1.0
    r[1, 0], r[1, 1], r[2, 0], r[2, 1] = -100.0, 10.0, 10.0, -100.0
    return POMDP(T, O, _arrival_rewards(r, 2), np.full(2, 0.5), discount, ("tiger-left", "tiger-right"),
                 ("listen", "open-left", "open-right"), ("tiger-left", "tiger-right"), name="tiger")


def t_maze(length: int = 4, discount: float = 0.95) -> POMDP:
    """The T-maze (Bakker 2002) with a corridor of ``length`` cells after the start cell: the start cell shows the
    way (``up`` or ``down``), the corridor shows ``corridor``, its end ``junction``; going north or south there
    earns +4 on the shown side and −1 on the other and restarts with a fresh signal; bumping a wall costs 0.1.
    The episode begins in ``init``, from which any action enters the start cell (so the signal is the
    observation of the first arrival). Actions east, north, south.

    Values (γ = 0.95, length 4): best deterministic memoryless 5.1307; best memoryless found 5.1307; with memory
    13.682 (2 nodes; 4γ^{n+1}/(1 − γ^{n+1}), the value of the fully observed MDP, so optimal)."""
    if isinstance(length, bool) or not isinstance(length, int) or length < 1:
        raise ValueError(f"length: the T-maze corridor needs an integer length >= 1, got {length!r}")
    n, A = length, 3
    states = ("init", *(f"c{i}-{side}" for i in range(n + 1) for side in ("up", "down")))
    S = len(states)

    def cell(i: int, side: int) -> int:
        return 1 + 2 * i + side

    T, r = np.zeros((A, S, S)), np.zeros((A, S, S))
    T[:, 0, cell(0, 0)] = T[:, 0, cell(0, 1)] = 0.5
    for i in range(n + 1):
        for side in (0, 1):
            s = cell(i, side)
            if i < n:
                T[0, s, cell(i + 1, side)] = 1.0
                T[1:, s, s], r[1:, s, s] = 1.0, -0.1
            else:
                T[0, s, s], r[0, s, s] = 1.0, -0.1
                for a, goal in ((1, 0), (2, 1)):
                    T[a, s, cell(0, 0)] = T[a, s, cell(0, 1)] = 0.5
                    r[a, s] = 4.0 if goal == side else -1.0
    obs_of = [2] + [side if i == 0 else (3 if i == n else 2) for i in range(n + 1) for side in (0, 1)]
    return POMDP(T, _observe(obs_of, A, 4), _arrival_rewards(r, 4), np.eye(S)[0], discount, states,
                 ("east", "north", "south"), ("up", "down", "corridor", "junction"), name=f"t-maze-{n}")


def load_unload(length: int = 5, discount: float = 0.95) -> POMDP:
    """Load/unload (Meuleau, Peshkin, Kim & Kaelbling 1999): a road of ``length`` cells; arriving at the left end
    loads the cart, arriving loaded at the right end unloads it for +1. The agent sees only ``load``, ``unload`` or
    ``middle``, so in the middle it cannot tell which way to go without remembering. Starts at the left end,
    loaded. Actions left, right.

    Values (γ = 0.95, length 5): best deterministic memoryless 0.8574 (one unload, then stuck at the right end);
    best memoryless found 0.8574; with memory 2.5473 (2 nodes; γ^{n−2}/(1 − γ^{2(n−1)}), the value of the fully
    observed MDP, so optimal)."""
    if isinstance(length, bool) or not isinstance(length, int) or length < 2:
        raise ValueError(f"length: load/unload needs an integer length >= 2, got {length!r}")
    n, A = length, 2
    states = tuple(f"p{i}-{'loaded' if k else 'empty'}" for i in range(n) for k in (0, 1))
    T, r = np.zeros((A, 2 * n, 2 * n)), np.zeros((A, 2 * n, 2 * n))
    for i in range(n):
        for k in (0, 1):
            for a, j in ((0, max(i - 1, 0)), (1, min(i + 1, n - 1))):
                loaded = 1 if j == 0 else (0 if j == n - 1 else k)
                T[a, 2 * i + k, 2 * j + loaded] = 1.0
                if j == n - 1 and k == 1 and i != j:
                    r[a, 2 * i + k, 2 * j + loaded] = 1.0
    obs_of = [0 if i == 0 else (1 if i == n - 1 else 2) for i in range(n) for _ in (0, 1)]
    return POMDP(T, _observe(obs_of, A, 3), _arrival_rewards(r, 3), np.eye(2 * n)[1], discount, states,
                 ("left", "right"), ("load", "unload", "middle"), name="load-unload")


def heaven_hell(discount: float = 0.95) -> POMDP:
    """Heaven/hell (after Geffner & Bonet 1998): from the start cell a corridor leads up to a fork whose left and
    right ends are heaven (+1) and hell (−1) in an order drawn uniformly at each episode; a priest to the right of
    the start tells which side heaven is. The cells are seen (``origin``, ``corridor``, ``fork``, ``end``), the
    priest's cell as ``heaven-left`` or ``heaven-right``; from an end any action restarts. Actions up, down, left,
    right; a move into a wall stays put.

    Values (γ = 0.95): best deterministic memoryless 0.4073 and best memoryless found 0.5238 (a memoryless policy
    can use the priest's cell as a trap for the heaven-right episodes); with memory 3.0747 (3 nodes: visit the
    priest, remember, turn; γ⁴/(1 − γ⁶)); the fully observed MDP would reach 4.8654."""
    # cells: 0 start, 1 priest, 2 corridor, 3 fork, 4 left end, 5 right end; side 0: heaven left
    moves = {(0, 3): 1, (1, 2): 0, (0, 0): 2, (2, 1): 0, (2, 0): 3, (3, 1): 2, (3, 2): 4, (3, 3): 5}
    A, S = 4, 12
    T, r = np.zeros((A, S, S)), np.zeros((A, S, S))
    for side in (0, 1):
        for c in range(6):
            s = 2 * c + side
            for a in range(A):
                if c >= 4:  # an end: restart with a fresh side
                    T[a, s, 0] = T[a, s, 1] = 0.5
                    continue
                c2 = moves.get((c, a), c)
                T[a, s, 2 * c2 + side] = 1.0
                if c2 >= 4:
                    r[a, s, 2 * c2 + side] = 1.0 if (c2 == 4) == (side == 0) else -1.0
    obs_of = [[0, 0], [4, 5], [1, 1], [2, 2], [3, 3], [3, 3]]
    states = tuple(f"{name}-{'heaven-left' if side == 0 else 'heaven-right'}"
                   for name in ("start", "priest", "corridor", "fork", "left-end", "right-end") for side in (0, 1))
    return POMDP(T, _observe([obs_of[c][side] for c in range(6) for side in (0, 1)], A, 6), _arrival_rewards(r, 6),
                 np.array([0.5, 0.5] + [0.0] * 10), discount, states, ("up", "down", "left", "right"),
                 ("origin", "corridor", "fork", "end", "heaven-left", "heaven-right"), name="heaven-hell")


def four_by_three(discount: float = 0.95) -> POMDP:
    """Russell & Norvig's 4×3 world as a POMDP (the ``4x3.95`` problem of Cassandra's collection): 11 cells, a
    wall at (2, 2), +1 at (4, 3) and −1 at (4, 2), each collected by any action taken there, which restarts in a
    uniformly drawn non-terminal cell. Moves N, S, E, W succeed with 0.8 and slip to either side with 0.1; a move
    into a wall stays. The agent senses only whether there is a wall to its west and east (``left``, ``right``,
    ``both``, ``neither``) and ``good``/``bad`` in the terminal cells. Starts uniformly in a non-terminal cell.

    Values (γ = 0.95): best deterministic memoryless 1.1715; best memoryless found 1.4560; with memory 2.4254,
    the best 3-node controller found (exact natural ascent, backtracking ε = 0.5, from θ₀ = 0.3·N(0, I) drawn
    from the stream (seed 0, (1,)); no optimality claim);
    the fully observed MDP would reach 3.1315."""
    cells = [(c, r) for r in (1, 2, 3) for c in (1, 2, 3, 4) if (c, r) != (2, 2)]
    index = {cell: i for i, cell in enumerate(cells)}
    goal, pit = index[(4, 3)], index[(4, 2)]
    S, A = len(cells), 4
    steps = ((0, 1), (0, -1), (1, 0), (-1, 0))  # N, S, E, W
    side = {0: (2, 3), 1: (2, 3), 2: (0, 1), 3: (0, 1)}
    start = np.array([0.0 if i in (goal, pit) else 1.0 for i in range(S)])
    start /= start.sum()
    T, r = np.zeros((A, S, S)), np.zeros((A, S, S))
    for (c, row), s in index.items():
        for a in range(A):
            if s in (goal, pit):
                T[a, s] = start
                r[a, s] = 1.0 if s == goal else -1.0
                continue
            for b, p in ((a, 0.8), (side[a][0], 0.1), (side[a][1], 0.1)):
                T[a, s, index.get((c + steps[b][0], row + steps[b][1]), s)] += p

    def sense(cell: tuple[int, int]) -> int:
        if cell == (4, 3) or cell == (4, 2):
            return 4 if cell == (4, 3) else 5
        west, east = (cell[0] - 1, cell[1]) not in index, (cell[0] + 1, cell[1]) not in index
        return 3 if west and east else 0 if west else 1 if east else 2

    return POMDP(T, _observe([sense(c) for c in cells], A, 6), _arrival_rewards(r, 6), start, discount,
                 tuple(f"c{c}{row}" for c, row in cells), ("north", "south", "east", "west"),
                 ("left", "right", "neither", "both", "good", "bad"), name="4x3")


POMDPS: dict[str, Callable[[], POMDP]] = {"tiger": tiger, "t-maze": t_maze, "load-unload": load_unload,
                                         "heaven-hell": heaven_hell, "4x3": four_by_three}
"""The benchmarks by built-in model name (their default sizes)."""


CONTROLLERS: dict[str, tuple[tuple[tuple[int, ...], ...], tuple[tuple[int, ...], ...]]] = {
    # (act[m][o], next[m][o]) over the augmented observations (the file's, then ``start``), node 0 first
    # tiger — nodes: 0 the observation is noise (start, or just after a door), 1 evidence even, 2 / 3 one more
    # "tiger-left" / "tiger-right" heard; opens once the count differs by two
    "tiger": (((0, 0, 0), (0, 0, 0), (2, 0, 0), (0, 1, 0)), ((1, 1, 1), (2, 3, 1), (0, 1, 1), (1, 0, 1))),
    # T-maze — remember the signal, walk east, turn its way
    "t-maze": (((0, 0, 0, 1, 0), (0, 0, 0, 2, 0)), ((0, 1, 0, 0, 0), (0, 1, 1, 1, 1))),
    # load/unload — node 0 loaded: go right; node 1 empty: go left
    "load-unload": (((1, 0, 1, 1), (1, 0, 0, 1)), ((0, 1, 0, 0), (0, 1, 1, 0))),
    # heaven/hell — node 0 not told yet: visit the priest; nodes 1 / 2 heaven left / right: go up and turn
    "heaven-hell": (((3, 1, 1, 0, 2, 2, 3), (0, 0, 2, 0, 2, 2, 3), (0, 0, 3, 0, 2, 2, 3)),
                    ((0, 0, 0, 0, 1, 2, 0), (1, 1, 1, 0, 1, 2, 0), (2, 2, 2, 0, 1, 2, 0))),
}
"""A deterministic controller with memory for each benchmark whose docstring value it attains
(:func:`covariant.policies.memory.controller_table`)."""


STATED_VALUES: dict[str, dict[str, float]] = {
    "tiger": {"deterministic memoryless": -20.0, "memoryless found": -20.0, "with memory": 19.371},
    "t-maze": {"deterministic memoryless": 5.1307, "memoryless found": 5.1307, "with memory": 13.682},
    "load-unload": {"deterministic memoryless": 0.8574, "memoryless found": 0.8574, "with memory": 2.5473},
    "heaven-hell": {"deterministic memoryless": 0.4073, "memoryless found": 0.5238, "with memory": 3.0747},
    "4x3": {"deterministic memoryless": 1.1715, "memoryless found": 1.4560, "with memory": 2.4254},
}
"""The values each benchmark's docstring states (γ = 0.95): the best deterministic memoryless policy, the best
memoryless policy found, and the value with memory (J_mem) — values reached, not proven optima (module docstring).
``tests/test_pomdps.py`` recomputes each and checks that the docstrings say the same."""
