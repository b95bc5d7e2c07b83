import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from covariant.models import FiniteModel, builtin_model, load_model, model_from_mapping, random_model, two_state_mdp


def good_mapping():
    return {
        "name": "tiny",
        "transitions": [[[1.0, 0.0], [0.3, 0.7]], [[0.5, 0.5], [0.0, 1.0]]],
        "rewards": [[1.0, 0.0], [2.0, -1.0]],
        "start": [0.25, 0.75],
    }


def test_two_state_is_kakades_mdp():
    m = two_state_mdp()
    assert (m.n_states, m.n_actions, m.n_observations) == (2, 2, 2)
    # state 0: action 0 stays (reward 1), action 1 moves (reward 0); state 1: stay earns 2, move earns 0
    assert m.transitions[0, 0, 0] == 1 and m.transitions[0, 1, 1] == 1
    assert m.transitions[1, 0, 1] == 1 and m.transitions[1, 1, 0] == 1
    np.testing.assert_array_equal(m.rewards, [[1, 0], [2, 0]])
    assert builtin_model("two-state").rewards.tolist() == m.rewards.tolist()
    assert not m.is_pomdp


@pytest.mark.parametrize("fmt", ["json", "toml"])
def test_load_from_file(tmp_path, fmt):
    data = good_mapping()
    data["observations"] = [[1.0, 0.0, 0.0], [0.0, 0.5, 0.5]]
    path = tmp_path / f"m.{fmt}"
    if fmt == "json":
        path.write_text(json.dumps(data))
    else:
        def arr(x):
            return json.dumps(x)
        path.write_text("\n".join(f"{k} = {arr(v)}" for k, v in data.items()))
    m = load_model(path)
    assert m.name == "tiny" and m.is_pomdp and m.n_observations == 3
    np.testing.assert_array_equal(m.transitions, data["transitions"])
    # round trip through the mapping form
    again = model_from_mapping(m.to_mapping())
    np.testing.assert_array_equal(again.observation_matrix, m.observation_matrix)


def test_load_by_string_path(tmp_path):
    path = tmp_path / "model.json"
    path.write_text(json.dumps(good_mapping()))
    assert load_model(str(path)).n_states == 2


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("transitions"), "missing required key 'transitions'"),
    (lambda d: d.pop("rewards"), "missing required key 'rewards'"),
    (lambda d: d.pop("start"), "missing required key 'start'"),
    (lambda d: d.update(extra=1), "unknown key"),
    (lambda d: d.update(rewards=[[1.0, 0.0]]), "rewards: shape (1, 2)"),
    (lambda d: d.update(start=[1.0]), "start: shape (1,)"),
    (lambda d: d.update(transitions=[[0.5, 0.5], [0.5, 0.5]]), "transitions: expected a 3-dimensional"),
    (lambda d: d["transitions"][0].__setitem__(1, [0.3, 0.6]), "transitions: row [0, 1] sums to 0.9"),
    (lambda d: d["transitions"][1].__setitem__(0, [1.5, -0.5]), "transitions: negative probability"),
    (lambda d: d["rewards"][0].__setitem__(0, float("nan")), "rewards: non-finite value"),
    (lambda d: d["rewards"][1].__setitem__(1, float("inf")), "rewards: non-finite value"),
    (lambda d: d.update(start=[0.5, 0.6]), "start: sums to 1.1"),
    (lambda d: d.update(observations=[[1.0], [0.5]]), "observations: row [1] sums to 0.5"),
    (lambda d: d.update(observations=[[1.0, 0.0]]), "observations: shape (1, 2)"),
    (lambda d: d.update(rewards=[[1.0, "x"], [2.0, 0.0]]), "rewards: not a rectangular array"),
    (lambda d: d.update(rewards=[[1.0], [2.0, 0.0]]), "rewards: not a rectangular array"),
    (lambda d: d.update(name=3), "name: expected a string"),
])
def test_bad_models_name_the_key(mutate, message):
    data = good_mapping()
    mutate(data)
    with pytest.raises(ValueError) as info:
        model_from_mapping(data, source="m.json")
    text = str(info.value)
    assert text.startswith("m.json: ")
    assert message in text, text
    assert "\n" not in text


def test_bad_files(tmp_path):
    with pytest.raises(ValueError, match="cannot read model file"):
        load_model(tmp_path / "absent.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="invalid JSON at line 1"):
        load_model(bad)
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("transitions = [[")
    with pytest.raises(ValueError, match="invalid TOML"):
        load_model(bad_toml)
    top = tmp_path / "list.json"
    top.write_text("[1, 2]")
    with pytest.raises(ValueError, match="top level"):
        load_model(top)
    folder = tmp_path / "dir.json"
    folder.mkdir()
    with pytest.raises(ValueError, match="cannot read"):
        load_model(folder)
    binary = tmp_path / "bin.json"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match="not UTF-8"):
        load_model(binary)
    other = tmp_path / "m.yaml"
    other.write_text("x")
    with pytest.raises(ValueError, match="unknown model file type"):
        load_model(other)


def test_unknown_builtin():
    with pytest.raises(ValueError, match="unknown built-in 'three-state'.*two-state"):
        load_model("three-state")


def test_arrays_are_read_only():
    m = two_state_mdp()
    with pytest.raises(ValueError):
        m.transitions[0, 0, 0] = 0.5


def test_row_sum_tolerance():
    P = np.array([[[1.0 - 5e-9]]])
    FiniteModel(P, np.zeros((1, 1)), np.ones(1))  # within 1e-8
    with pytest.raises(ValueError, match="sums to"):
        FiniteModel(np.array([[[1.0 - 2e-8]]]), np.zeros((1, 1)), np.ones(1))


@settings(max_examples=25, deadline=None)
@given(S=st.integers(1, 5), A=st.integers(1, 4), seed=st.integers(0, 2**32 - 1), pomdp=st.booleans())
def test_random_models_validate_and_perturbations_fail(S, A, seed, pomdp):
    rng = np.random.default_rng(seed)
    m = random_model(S, A, rng, n_observations=3 if pomdp else None)
    np.testing.assert_allclose(m.transitions.sum(axis=2), 1.0, atol=1e-12)
    P = m.transitions.copy()
    s, a = rng.integers(S), rng.integers(A)
    P[s, a, 0] += 1e-6
    with pytest.raises(ValueError, match=r"transitions: (row \[|probability)"):
        FiniteModel(P, m.rewards, m.start, m.observations)
