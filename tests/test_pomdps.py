"""The benchmark POMDPs: the values their docstrings state, computed exactly and independently where possible."""

import itertools
import re

import numpy as np
import pytest

from covariant.exact.finite import solve_objective
from covariant.models import load_model
from covariant.objectives import Objective
from covariant.policies.memory import controller_model, controller_table
from covariant.pomdps import CONTROLLERS, POMDPS, STATED_VALUES


def stated(name, what):
    """The value of ``what`` stated for the benchmark."""
    return STATED_VALUES[name][what]


@pytest.mark.parametrize("name", sorted(POMDPS))
def test_the_docstrings_state_the_tabled_values(name):
    doc = " ".join(POMDPS[name].__doc__.split())
    for what, value in STATED_VALUES[name].items():
        found = re.search(rf"{what} (−?[\d.]+)", doc)
        assert found is not None, (name, what)
        assert float(found.group(1).replace("−", "-")) == value, (name, what)
    assert sorted(STATED_VALUES) == sorted(POMDPS)


def _discounted(model):
    return Objective.discounted(model.discount)


@pytest.mark.parametrize("name", sorted(POMDPS))
def test_best_deterministic_memoryless_value_by_enumeration(name):
    """The best deterministic memoryless policy over every assignment of actions to observations."""
    model = load_model(name)
    eye = np.eye(model.n_actions)
    best = max(solve_objective(model, eye[list(acts)], _discounted(model)).value
               for acts in itertools.product(range(model.n_actions), repeat=model.n_observations))
    assert best == pytest.approx(stated(name, "deterministic memoryless"), abs=5e-4)


def _ascended(name, spec, start, iterations, init_scale=1.0):
    from covariant.experiments.two_state import exact_ascent
    from covariant.policies.memory import finite_policy
    from covariant.samplers.streams import StreamKey
    model, policy = finite_policy(spec, load_model(name))
    # the plain start θ₀ = σ·N(0, I) from the stream (seed 0, (start,)), as the docstrings state
    theta0 = init_scale * np.random.Generator(StreamKey(0, (start,)).bit_generator()).standard_normal(policy.n_params)
    trace = exact_ascent(model, policy, theta0, _discounted(model), method="natural",
                         step_rule="backtracking", step_size=0.5, iterations=iterations)
    return float(trace.values.max())


@pytest.mark.parametrize("name", sorted(POMDPS))
def test_best_memoryless_value_found_by_natural_ascent(name):
    """The stated best memoryless value is what exact natural ascent reaches (here from the experiment's start 0),
    at least the best deterministic one."""
    assert _ascended(name, "tabular", 0, 100) == pytest.approx(stated(name, "memoryless found"), abs=5e-4)
    assert stated(name, "memoryless found") >= stated(name, "deterministic memoryless") - 5e-4


def test_4x3_value_with_memory_is_reached_by_the_stated_run():
    assert _ascended("4x3", "fsc:3", 1, 200, init_scale=0.3) == pytest.approx(stated("4x3", "with memory"), abs=5e-4)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_the_stated_controller_with_memory_attains_the_stated_value(name):
    model = load_model(name)
    act, nxt = CONTROLLERS[name]
    table = controller_table(act, nxt, model.n_actions)
    J = solve_objective(controller_model(model, len(act)), table, _discounted(model)).value
    assert J == pytest.approx(stated(name, "with memory"), abs=5e-4)
    assert J > stated(name, "memoryless found") + 0.5  # memory matters on every benchmark


def test_tiger_controller_is_optimal_by_belief_value_iteration():
    """Value iteration on the tiger's one-dimensional belief b = P(tiger-left) (a 4001-point grid, linear
    interpolation) gives V*(½), independent of the controller: the 4-node controller attains it."""
    p = POMDPS["tiger"]()
    gamma, b = p.discount, np.linspace(0.0, 1.0, 4001)
    hear_left = 0.85 * b + 0.15 * (1 - b)
    after = [(hear_left, 0.85 * b / hear_left), (1 - hear_left, 0.15 * b / (1 - hear_left))]
    open_left, open_right = -100 * b + 10 * (1 - b), 10 * b - 100 * (1 - b)
    V = np.zeros_like(b)
    for _ in range(1500):
        listen = -1 + gamma * sum(p_o * np.interp(b_o, b, V) for p_o, b_o in after)
        V = np.maximum(listen, np.maximum(open_left, open_right) + gamma * np.interp(0.5, b, V))
    assert np.interp(0.5, b, V) == pytest.approx(stated("tiger", "with memory"), abs=0.01)


@pytest.mark.parametrize("name, n", [("t-maze", 1), ("t-maze", 7), ("load-unload", 2), ("load-unload", 9)])
def test_corridor_controllers_by_counting_steps(name, n):
    """T-maze: one step from ``init``, then every n + 1 steps +4 (n east, one turn): 4γ^{n+1}/(1 − γ^{n+1}).
    Load/unload: the first unload after n − 1 moves, then one every 2(n − 1): γ^{n−2}/(1 − γ^{2(n−1)})."""
    model, g = load_model(f"{name}:{n}"), 0.95
    act, nxt = CONTROLLERS[name]
    J = solve_objective(controller_model(model, 2), controller_table(act, nxt, model.n_actions),
                        _discounted(model)).value
    expected = 4 * g ** (n + 1) / (1 - g ** (n + 1)) if name == "t-maze" else g ** (n - 2) / (1 - g ** (2 * n - 2))
    assert J == pytest.approx(expected, rel=1e-12)


def test_bad_benchmark_sizes():
    with pytest.raises(ValueError, match="length"):
        POMDPS["t-maze"](0)
    for bad in ("tiger:3", "t-maze:x", "load-unload:²"):
        with pytest.raises(ValueError, match="^model: "):
            load_model(bad)
