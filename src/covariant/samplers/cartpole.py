"""CartPole-v1 episodes in a compiled loop: the same batches as stepping Gymnasium's env, without its per-step cost.

:class:`CartPoleSampler` is :class:`~covariant.samplers.gym.VectorEnvSampler` for ``CartPole-v1`` with the stepping
done by a numba kernel (:func:`_rollouts`) that runs each episode from its start state to its end, with the policy's
action draw inside the loop. It keeps the parent's stream layout (episode i reads L = 1 + T uniforms; u[0] seeds the
episode's reset, u[1 + t] draws the action at step t), so episode i is the one the real env would give for the same
seed, key and i — for any number of copies, which the compiled loop does not need.

The dynamics are those of the cart-pole of Barto, Sutton & Anderson (1983) as Gymnasium's ``CartPole-v1`` states them:
a cart of mass 1 and a pole of mass 0.1 and half-length 0.5 under gravity 9.8, pushed left or right by a force of
magnitude 10 (action 0: left, 1: right), integrated by explicit Euler steps of τ = 0.02 s; the episode terminates once
the cart leaves |x| ≤ 2.4 or the pole leaves |angle| ≤ 12°, every step (the terminating one included) is worth 1, and it
is truncated after T steps (the env's limit of 500, or the horizon). The state is kept in float64 and observed as
float32. A reset with seed s draws the four state entries uniformly from [−0.05, 0.05) with the env's generator
``PCG64(SeedSequence(s))``, which :func:`start_states` reproduces.

The kernel serves :class:`~covariant.policies.softmax.LinearSoftmaxFeaturePolicy` over
:class:`~covariant.gym.features.IdentityFeatures` or :class:`~covariant.gym.features.PolynomialFeatures`; any other
policy, feature map, or non-empty ``env_kwargs`` is sampled by the parent through Gymnasium. The stored feature rows
are computed from the observations by the feature map itself, so they are exactly the parent's; the action draw
computes the same softmax inside the kernel, where exp/log may differ from numpy's in the last bit, so a draw could
differ only for a uniform within about 1e-16 of a cumulative boundary."""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.batch import StepBatch
from covariant.gym.features import IdentityFeatures, PolynomialFeatures
from covariant.policies.base import check_theta
from covariant.policies.softmax import LinearSoftmaxFeaturePolicy
from covariant.samplers.gym import _READ_AT_ONCE, VectorEnvSampler
from covariant.samplers.streams import StreamKey, UniformStream

__all__ = ["CartPoleSampler", "start_states"]

ENV_ID = "CartPole-v1"
_GRAVITY, _MASS_CART, _MASS_POLE, _HALF_LENGTH, _FORCE, _TAU = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
_TOTAL_MASS = _MASS_POLE + _MASS_CART
_POLE_MOMENT = _MASS_POLE * _HALF_LENGTH  # pole mass × half-length
_X_LIMIT = 2.4
_ANGLE_LIMIT = 12 * 2 * math.pi / 360  # 12° in radians
_START_BOUND = 0.05


_U = np.uint64
_LOW32 = np.uint64(0xFFFFFFFF)
_PCG_MULT_HI, _PCG_MULT_LO = np.uint64(2549297995355413924), np.uint64(4865540595714422341)
"""The 128-bit LCG multiplier of PCG64, as its high and low 64-bit halves."""


@numba.njit(cache=True)
def _hashmix(value: np.uint64, hash_const: NDArray[np.uint64]) -> np.uint64:
    """SeedSequence's hash of one 32-bit word, advancing the running constant ``hash_const[0]``."""
    value = value ^ hash_const[0]
    hash_const[0] = (hash_const[0] * _U(0x931E8875)) & _LOW32
    value = (value * hash_const[0]) & _LOW32
    return value ^ (value >> _U(16))


@numba.njit(cache=True)
def _mix(x: np.uint64, y: np.uint64) -> np.uint64:
    """SeedSequence's combination of two pool words."""
    out = (_U(0xCA01F9DD) * x - _U(0x4973F715) * y) & _LOW32
    return out ^ (out >> _U(16))


@numba.njit(cache=True)
def _seed_sequence_words(seed: int) -> NDArray[np.uint64]:
    """``numpy.random.SeedSequence(seed).generate_state(4, uint64)`` for 0 ≤ seed < 2⁶⁴, no spawn key: the seed's
    32-bit words (one, or two above 2³² − 1) hashed into a pool of four, the pool mixed with itself, then eight
    32-bit output words paired little-end first (numpy's documented seed_seq_fe design, after O'Neill)."""
    seed_u = _U(seed)
    entropy = np.zeros(2, dtype=np.uint64)
    entropy[0], entropy[1] = seed_u & _LOW32, seed_u >> _U(32)
    n_words = 2 if entropy[1] != _U(0) else 1
    pool = np.zeros(4, dtype=np.uint64)
    hash_const = np.full(1, _U(0x43B0D7E5))
    for i in range(4):
        pool[i] = _hashmix(entropy[i] if i < n_words else _U(0), hash_const)
    for src in range(4):
        for dst in range(4):
            if src != dst:
                pool[dst] = _mix(pool[dst], _hashmix(pool[src], hash_const))
    out = np.zeros(4, dtype=np.uint64)
    const = _U(0x8B51F9DD)
    for k in range(8):
        word = pool[k % 4] ^ const
        const = (const * _U(0x58F38DED)) & _LOW32
        word = (word * const) & _LOW32
        word = word ^ (word >> _U(16))
        out[k // 2] |= word if k % 2 == 0 else word << _U(32)
    return out


@numba.njit(cache=True)
def _mul_high(a: np.uint64, b: np.uint64) -> np.uint64:
    """The high 64 bits of the 128-bit product a·b, from 32-bit halves."""
    a0, a1, b0, b1 = a & _LOW32, a >> _U(32), b & _LOW32, b >> _U(32)
    p00, p01, p10, p11 = a0 * b0, a0 * b1, a1 * b0, a1 * b1
    middle = (p00 >> _U(32)) + (p01 & _LOW32) + (p10 & _LOW32)
    return p11 + (p01 >> _U(32)) + (p10 >> _U(32)) + (middle >> _U(32))


@numba.njit(cache=True)
def _add128(hi: np.uint64, lo: np.uint64, add_hi: np.uint64, add_lo: np.uint64) -> tuple[np.uint64, np.uint64]:
    total = lo + add_lo
    return hi + add_hi + (_U(1) if total < lo else _U(0)), total


@numba.njit(cache=True)
def _lcg_step(hi: np.uint64, lo: np.uint64, inc_hi: np.uint64, inc_lo: np.uint64) -> tuple[np.uint64, np.uint64]:
    """PCG64's state update s ← s·M + inc mod 2¹²⁸."""
    prod_hi = _mul_high(lo, _PCG_MULT_LO) + lo * _PCG_MULT_HI + hi * _PCG_MULT_LO
    return _add128(prod_hi, lo * _PCG_MULT_LO, inc_hi, inc_lo)


@numba.njit(cache=True)
def _start_states(seeds: NDArray[np.int64], out: NDArray[np.float64]) -> None:
    """Row i of ``out``: four uniforms on [−0.05, 0.05) from ``Generator(PCG64(SeedSequence(seeds[i])))``. PCG64
    (O'Neill 2014, XSL-RR 128/64) is seeded with state word pair w0:w1 and stream w2:w3 of the SeedSequence words
    (increment = stream·2 + 1, then step, add the state, step); each output xors the state's halves and rotates right
    by its top 6 bits; a double is the output's top 53 bits × 2⁻⁵³; the uniform is low + (high − low)·double."""
    for i in range(seeds.shape[0]):
        words = _seed_sequence_words(seeds[i])
        inc_hi = (words[2] << _U(1)) | (words[3] >> _U(63))
        inc_lo = (words[3] << _U(1)) | _U(1)
        hi, lo = _lcg_step(_U(0), _U(0), inc_hi, inc_lo)
        hi, lo = _add128(hi, lo, words[0], words[1])
        hi, lo = _lcg_step(hi, lo, inc_hi, inc_lo)
        for j in range(4):
            hi, lo = _lcg_step(hi, lo, inc_hi, inc_lo)
            mixed, rot = hi ^ lo, hi >> _U(58)
            word = (mixed >> rot) | (mixed << ((_U(64) - rot) & _U(63)))
            unit = np.float64(word >> _U(11)) * (1.0 / 9007199254740992.0)
            out[i, j] = -_START_BOUND + (_START_BOUND - (-_START_BOUND)) * unit


def start_states(seeds: ArrayLike) -> NDArray[np.float64]:
    """The state (x, ẋ, angle, angular velocity) that ``reset(seed=s)`` of CartPole-v1 draws for each seed
    0 ≤ s < 2⁶³, (N, 4): uniforms on [−0.05, 0.05) from the env's ``Generator(PCG64(SeedSequence(s)))``, computed
    in a compiled loop (about 0.1 µs a seed against 10 µs for numpy's objects)."""
    s = np.asarray(seeds, dtype=np.int64).reshape(-1)
    if s.size and s.min() < 0:
        raise ValueError("seeds: must be >= 0")
    out = np.empty((s.size, 4))
    _start_states(s, out)
    return out


@numba.njit(cache=True)
def _features(x: NDArray[np.float64], monomials: NDArray[np.int64], bias: bool, phi: NDArray[np.float64]) -> None:
    """φ(x) into ``phi``: each row of ``monomials`` is the product of the entries it indexes (−1: none), left to
    right (the identity map is one monomial per entry), then a constant 1 with ``bias``."""
    M, D = monomials.shape
    for m in range(M):
        value = x[monomials[m, 0]]
        for j in range(1, D):
            if monomials[m, j] < 0:
                break
            value = value * x[monomials[m, j]]
        phi[m] = value
    if bias:
        phi[M] = 1.0


@numba.njit(cache=True)
def _draw(phi: NDArray[np.float64], W: NDArray[np.float64], scale: float, u: float, greedy: bool,
          logits: NDArray[np.float64], cdf: NDArray[np.float64]) -> int:
    """One action from π(·|φ) ∝ exp(λ Wφ) by inverse CDF of ``u``, as the policy's ``actions_from_uniforms`` does it
    (log-sum-exp, then the cumulative sum); its mode (the first most likely action) with ``greedy``."""
    A, k = W.shape
    top = -np.inf
    for a in range(A):
        z = 0.0
        for j in range(k):
            z += phi[j] * W[a, j]
        logits[a] = scale * z
        top = max(top, logits[a])
    total = 0.0
    for a in range(A):
        logits[a] -= top
        total += math.exp(logits[a])
    log_total = math.log(total)
    best, running = 0, 0.0
    for a in range(A):
        logits[a] -= log_total  # log π(a)
        if logits[a] > logits[best]:
            best = a
        running += math.exp(logits[a])
        cdf[a] = running
    if greedy:
        return best
    action, threshold = 0, u * cdf[A - 1]
    for a in range(A):
        if threshold >= cdf[a]:
            action += 1
    return min(action, A - 1)


@numba.njit(cache=True)
def _rollouts(starts: NDArray[np.float64], uniforms: NDArray[np.float64], W: NDArray[np.float64], scale: float,
              monomials: NDArray[np.int64], bias: bool, greedy: bool, observations: NDArray[np.float32],
              actions: NDArray[np.int64], lengths: NDArray[np.int64], terminated: NDArray[np.bool_]) -> None:
    """Episode i from state ``starts[i]`` with action uniforms ``uniforms[i, 1:]`` (module docstring), into row i of
    the outputs (observations before each step as float32, the actions, the lengths, whether it terminated)."""
    N, T = actions.shape
    x = np.empty(4)
    phi = np.empty(W.shape[1])
    logits, cdf = np.empty(W.shape[0]), np.empty(W.shape[0])
    for i in range(N):
        pos, vel, angle, spin = starts[i, 0], starts[i, 1], starts[i, 2], starts[i, 3]
        ended = False
        t = 0
        while t < T and not ended:
            observations[i, t, 0], observations[i, t, 1] = np.float32(pos), np.float32(vel)
            observations[i, t, 2], observations[i, t, 3] = np.float32(angle), np.float32(spin)
            for j in range(4):  # the policy sees the float32 observation
                x[j] = np.float64(observations[i, t, j])
            _features(x, monomials, bias, phi)
            a = _draw(phi, W, scale, uniforms[i, 1 + t], greedy, logits, cdf)
            actions[i, t] = a
            push = _FORCE if a == 1 else -_FORCE
            cos, sin = math.cos(angle), math.sin(angle)
            # Barto, Sutton & Anderson (1983): the pole's angular acceleration, then the cart's
            common = (push + _POLE_MOMENT * (spin * spin) * sin) / _TOTAL_MASS
            angular_acc = (_GRAVITY * sin - cos * common) / (
                _HALF_LENGTH * (4.0 / 3.0 - _MASS_POLE * (cos * cos) / _TOTAL_MASS))
            cart_acc = common - _POLE_MOMENT * angular_acc * cos / _TOTAL_MASS
            pos, vel = pos + _TAU * vel, vel + _TAU * cart_acc  # explicit Euler: positions from the old velocities
            angle, spin = angle + _TAU * spin, spin + _TAU * angular_acc
            ended = pos < -_X_LIMIT or pos > _X_LIMIT or angle < -_ANGLE_LIMIT or angle > _ANGLE_LIMIT
            t += 1
        lengths[i], terminated[i] = t, ended


def _monomials(features: Any) -> NDArray[np.int64] | None:
    """The feature map's monomials as index rows padded with −1, or None for a map the kernel does not compute."""
    if type(features) is IdentityFeatures:
        return np.arange(features.obs_dim, dtype=np.int64)[:, None]
    if type(features) is PolynomialFeatures:
        out = np.full((len(features.monomials), features.degree), -1, dtype=np.int64)
        for m, combo in enumerate(features.monomials):
            out[m, :len(combo)] = combo
        return out
    return None


class CartPoleSampler(VectorEnvSampler):
    """:class:`VectorEnvSampler` for ``CartPole-v1`` whose :meth:`sample` runs the episodes in a compiled loop
    (module docstring), giving the same batches; unsupported policies, feature maps or ``env_kwargs`` fall back to the
    parent's Gymnasium stepping."""

    def __init__(self, env_id: str, features: Any, num_envs: int = 8, horizon: int | None = None,
                 env_kwargs: dict[str, Any] | None = None) -> None:
        super().__init__(env_id, features, num_envs, horizon, env_kwargs)
        self._monomials = _monomials(features) if env_id == ENV_ID and not self.env_kwargs else None

    def compiled_for(self, policy: Any) -> bool:
        """Whether :meth:`sample` runs ``policy``'s episodes in the compiled loop (else through Gymnasium)."""
        return self._monomials is not None and type(policy) is LinearSoftmaxFeaturePolicy

    def sample(self, policy: Any, theta: ArrayLike, n_paths: int, rng: np.random.Generator | StreamKey,
               first_path: int = 0, greedy: bool = False, max_length: int | None = None) -> StepBatch:
        """Episodes first_path … first_path + n_paths − 1 of the keyed batch under π_θ (its mode with ``greedy``);
        episodes stopped at ``max_length`` are stepped through the parent (the same episodes, their first steps)."""
        if not self.compiled_for(policy) or (max_length is not None and max_length < self.horizon):
            return super().sample(policy, theta, n_paths, rng, first_path, greedy, max_length)
        N, first = self._request(policy, n_paths, rng, first_path)
        W = check_theta(theta, policy.n_params).reshape(policy.n_actions, -1)
        T = self.horizon
        L = 1 + T
        stream = UniformStream(rng)
        stream.preload(N * L)
        raw = np.zeros((N, T, 4), dtype=np.float32)
        actions = np.zeros((N, T), dtype=np.int64)
        lengths, terminated = np.zeros(N, dtype=np.int64), np.zeros(N, dtype=bool)
        chunk = max(1, _READ_AT_ONCE // L)
        assert self._monomials is not None
        for lo in range(0, N, chunk):
            hi = min(N, lo + chunk)
            block = stream.read((first + lo) * L, (hi - lo) * L).reshape(hi - lo, L)
            starts = start_states((block[:, 0] * 2.0**53).astype(np.int64))
            _rollouts(starts, block, W, float(policy.scale), self._monomials, self.features.bias, bool(greedy),
                      raw[lo:hi], actions[lo:hi], lengths[lo:hi], terminated[lo:hi])
        stream.finish(N * L)
        width = max(1, int(lengths.max()))
        valid = np.arange(width)[None, :] < lengths[:, None]
        observations = self.features(raw[:, :width].astype(np.float64))
        observations[~valid] = 0.0
        observations.setflags(write=False)  # owned and read-only: the policy may keep its log-probabilities
        return StepBatch(observations=observations, actions=actions[:, :width], rewards=valid.astype(np.float64),
                         lengths=lengths, terminated=terminated,
                         summary={"truncated_episodes": int((~terminated & (lengths < T)).sum())})
