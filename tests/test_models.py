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


def test_a_model_file_read_twice_is_parsed_once_until_its_bytes_change(tmp_path):
    """``covariant train MODEL`` reads the file for γ and again to build the run: the second read gives the same
    (immutable) model; bytes that changed, even at the same size, are parsed again."""
    path = tmp_path / "model.json"
    data = good_mapping()
    path.write_text(json.dumps(data))
    first = load_model(str(path))
    assert load_model(str(path)) is first
    assert not first.rewards.flags.writeable and not first.transitions.flags.writeable
    data["rewards"] = data["rewards"][::-1]  # the rows swapped: the same number of bytes
    before = path.stat().st_size
    path.write_text(json.dumps(data))
    assert path.stat().st_size == before
    changed = load_model(str(path))
    assert changed is not first
    np.testing.assert_array_equal(changed.rewards, first.rewards[::-1])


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
    (lambda d: d.update(rewards=[[1.0, "x"], [2.0, 0.0]]), "rewards: expected numbers, got 'x' (str)"),
    (lambda d: d.update(rewards=[[1.0, "1.5"], [2.0, 0.0]]), "rewards: expected numbers, got '1.5' (str)"),
    (lambda d: d.update(rewards=[[1.0, True], [2.0, 0.0]]), "rewards: expected numbers, got True (bool)"),
    (lambda d: d.update(start=[1.0 + 0j, 0.0]), "start: expected numbers, got (1+0j) (complex)"),
    (lambda d: d.update(start=np.array([True, False])), "start: expected numbers, got dtype('bool')"),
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
    with pytest.raises(ValueError, match="model: cannot read"):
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
    with pytest.raises(ValueError, match="is a directory, not a regular file"):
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


@pytest.mark.parametrize("text, message", [
    ('{"transitions": [[[1.0]]], "rewards": [[0.0]], "start": [1.0], "start": [1.0]}', "duplicate key 'start'"),
    ('{"transitions": [[[1.0]]], "rewards": [[NaN]], "start": [1.0]}', "NaN is not a JSON number"),
    ('{"transitions": [[[1.0]]], "rewards": [[-Infinity]], "start": [1.0]}', "-Infinity is not a JSON number"),
])
def test_model_json_refuses_duplicate_keys_and_non_numbers(tmp_path, text, message):
    path = tmp_path / "m.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_model(path)


def test_model_file_must_be_a_regular_file_under_the_size_limit(tmp_path, monkeypatch):
    import os

    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match=r"model: '.*pipe.json' is a FIFO, not a regular file"):
        load_model(fifo)  # opened non-blocking: no writer is needed for this not to hang
    big = tmp_path / "big.json"
    big.write_bytes(b" " * (2 * 2**20))
    monkeypatch.setenv("COVARIANT_MAX_INPUT_MB", "1")
    with pytest.raises(ValueError, match=r"big.json' is 2.0 MiB, over the input limit of 1 MiB"):
        load_model(big)
    monkeypatch.setenv("COVARIANT_MAX_INPUT_MB", "lots")
    with pytest.raises(ValueError, match="COVARIANT_MAX_INPUT_MB: expected a size in MiB > 0, got 'lots'"):
        load_model(big)
