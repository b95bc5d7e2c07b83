"""The per-path randomness layout that lets any split of a batch give the same paths (no Ray needed here)."""

import numpy as np
import pytest

from covariant.models import random_model
from covariant.policies import TabularSoftmaxPolicy
from covariant.samplers import FiniteModelSampler, StreamKey, uniforms_needed, uniforms_per_path
from covariant.samplers import finite as finite_module

FIELDS = ("states", "observations", "actions", "rewards", "lengths", "terminated")


def setup(seed=0, pomdp=True):
    rng = np.random.default_rng(seed)
    model = random_model(5, 3, rng, n_observations=4 if pomdp else None)
    policy = TabularSoftmaxPolicy(model.n_observations, 3)
    return model, policy, rng.standard_normal(policy.n_params)


def assert_rows_equal(whole, part, rows):
    T = part.horizon
    for name in ("states", "observations", "actions", "rewards"):
        a = getattr(whole, name)[rows]
        assert np.all(a[:, T:] == 0)
        np.testing.assert_array_equal(a[:, :T], getattr(part, name))
    np.testing.assert_array_equal(whole.lengths[rows], part.lengths)
    np.testing.assert_array_equal(whole.terminated[rows], part.terminated)


def reference_path(model, probs, u, horizon, cont):
    """Path from its own L = 1 + 4T uniforms with a plain per-step loop (an independent reading of the layout)."""
    def draw(p, x):
        return min(int(np.searchsorted(np.cumsum(p), x, side="right")), len(p) - 1)
    s = draw(model.start, u[0])
    out = []
    for t in range(horizon):
        uo, ua, us, uc = u[1 + 4 * t: 5 + 4 * t]
        o = draw(model.observation_matrix[s], uo)
        a = draw(probs[o], ua)
        out.append((s, o, a))
        if cont is not None and uc >= cont:
            break
        s = draw(model.transitions[s, a], us)
    return out


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("cont", [None, 0.9])
def test_each_path_reads_its_own_block_of_the_keyed_stream(backend, cont):
    model, policy, theta = setup(1)
    key = StreamKey.for_iteration(11, 4)
    N, T = 30, 12
    batch = FiniteModelSampler(model, T, cont, backend).sample(policy, theta, N, key)
    stream = np.random.Generator(np.random.PCG64(np.random.SeedSequence(11, spawn_key=(4,)))).random(N * (1 + 4 * T))
    L = uniforms_per_path(T)
    for i in range(N):
        path = reference_path(model, policy.probs(theta), stream[i * L:(i + 1) * L], T, cont)
        assert batch.lengths[i] == len(path)
        np.testing.assert_array_equal(batch.states[i, :len(path)], [p[0] for p in path])
        np.testing.assert_array_equal(batch.observations[i, :len(path)], [p[1] for p in path])
        np.testing.assert_array_equal(batch.actions[i, :len(path)], [p[2] for p in path])


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("cont", [None, 0.8])
def test_any_range_of_paths_equals_those_rows_of_the_whole_batch(backend, cont):
    model, policy, theta = setup(2)
    key = StreamKey.for_iteration(5, 0)
    sampler = FiniteModelSampler(model, 25, cont, backend)
    whole = sampler.sample(policy, theta, 40, key)
    for a, b in [(0, 1), (0, 40), (7, 19), (39, 40), (13, 35)]:
        part = sampler.sample(policy, theta, b - a, key, first_path=a)
        assert_rows_equal(whole, part, slice(a, b))


def test_numpy_and_numba_bit_identical_on_keyed_streams():
    model, policy, theta = setup(3)
    key = StreamKey(123, (9, 2))
    for cont in (None, 0.95):
        a = FiniteModelSampler(model, 40, cont, "numpy").sample(policy, theta, 64, key)
        b = FiniteModelSampler(model, 40, cont, "numba").sample(policy, theta, 64, key)
        for name in FIELDS:
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_blocked_reading_matches_one_read(backend, monkeypatch):
    """Batches too large to hold at once are read a block of steps at a time, per path: same numbers."""
    model, policy, theta = setup(4)
    key = StreamKey(8)
    sampler = FiniteModelSampler(model, 50, 0.97, backend)
    whole = sampler.sample(policy, theta, 20, key)
    monkeypatch.setattr(finite_module, "_TIME_CHUNK_ELEMENTS", 4 * 20 * 7)  # 7 steps per block
    blocked = sampler.sample(policy, theta, 20, key)
    part = sampler.sample(policy, theta, 9, key, first_path=6)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(whole, name), getattr(blocked, name))
    assert_rows_equal(whole, part, slice(6, 15))


def test_generator_stream_is_read_in_place_and_advanced_exactly():
    """A caller's generator is the batch stream: path i reads its positions [i·L, (i+1)·L)."""
    model, policy, theta = setup(5)
    N, T = 12, 9
    for make in (lambda: np.random.default_rng(3), lambda: np.random.Generator(np.random.MT19937(3))):
        rng = make()
        batch = FiniteModelSampler(model, T).sample(policy, theta, N, rng)
        ref = make()
        stream = ref.random(uniforms_needed(N, T))
        assert rng.random() == ref.random()
        L = uniforms_per_path(T)
        for i in (0, 5, N - 1):
            path = reference_path(model, policy.probs(theta), stream[i * L:(i + 1) * L], T, None)
            np.testing.assert_array_equal(batch.actions[i], [p[2] for p in path])


def test_different_keys_give_different_paths_and_bad_keys_are_refused():
    model, policy, theta = setup(6)
    sampler = FiniteModelSampler(model, 20)
    a = sampler.sample(policy, theta, 50, StreamKey.for_iteration(1, 0))
    b = sampler.sample(policy, theta, 50, StreamKey.for_iteration(1, 1))
    c = sampler.sample(policy, theta, 50, StreamKey.for_iteration(2, 0))
    assert not np.array_equal(a.actions, b.actions) and not np.array_equal(a.actions, c.actions)
    with pytest.raises(ValueError, match="seed"):
        StreamKey(-1)
    with pytest.raises(ValueError, match="key"):
        StreamKey(0, (1, -2))
    with pytest.raises(ValueError, match="first_path"):
        sampler.sample(policy, theta, 5, np.random.default_rng(0), first_path=3)
    with pytest.raises(ValueError, match="probs"):
        sampler.sample_with_probs(np.full((4, 3), 0.5), 5, StreamKey(0))
