"""Keyed random streams: every path of a batch reads its own block of one stream (docs/architecture.md).

A :class:`StreamKey` (seed, key) names a PCG64 generator seeded by ``numpy.random.SeedSequence(seed, spawn_key=key)``.
The training loop keys iteration k of a run with seed s as (s, (k,)); evaluations and feature maps have keys of their
own (:data:`EVALUATION`, :data:`FEATURES`). A sampler that reserves L uniforms per path gives path i positions
[i·L, (i+1)·L), so path i is a function of the seed, the key and i alone: any range of paths can be sampled without the
others (``PCG64.advance`` jumps in O(log i·L)), which is what lets workers share a batch and a resumed run draw what an
unbroken one would.

Why one keyed stream read at offsets rather than one ``SeedSequence`` per path: seeding a generator costs about 20 µs, a
hundred times the cost of sampling a short path; a jump costs about 1 µs and is needed once per range."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["EVALUATION", "FEATURES", "NETWORK", "OBSERVATION_PILOT", "PLAY", "VALUE_FIT", "VALUE_NETWORK", "StreamKey",
           "UniformStream", "check_count", "path_words"]

EVALUATION = 1
"""Second key entry of the evaluation streams: evaluation after iteration k reads (seed, (k, EVALUATION))."""
FEATURES = 2**31 - 1
"""Key of the stream that draws random feature maps: (seed, (FEATURES,))."""
NETWORK = 2**31 - 2
"""Key of the stream that seeds a neural policy's initial weights: (seed, (NETWORK,))."""
VALUE_FIT = 2
"""Second key entry of the learned value function's minibatch orders: its fit after iteration k reads
(seed, (k, VALUE_FIT)) (:mod:`covariant.value`)."""
VALUE_NETWORK = 2**31 - 3
"""Key of the stream that seeds a learned value function's initial weights: (seed, (VALUE_NETWORK,))."""
OBSERVATION_PILOT = 2**31 - 4
"""Key of the stream of the pilot episodes that measure the observation moments of ``…:std`` features:
(seed, (OBSERVATION_PILOT,)) (:func:`covariant.samplers.gym.observation_moments`)."""
PLAY = 2**31 - 5
"""Key of the games of ``covariant tetris play --seed s``: game i's 64-bit seed is word i of (s, (PLAY,))."""

_SEEKABLE = (np.random.PCG64, np.random.PCG64DXSM)
"""Bit generators whose ``advance(k)`` skips exactly k doubles of ``Generator.random``."""


def check_count(value: int, field: str, minimum: int = 1) -> int:
    """An integer ≥ ``minimum``, or a ValueError naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{field}: must be an integer >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class StreamKey:
    """Names one batch's random stream: PCG64 seeded by ``SeedSequence(seed, spawn_key=key)``.
    ``StreamKey.for_iteration(seed, k)`` is the stream of iteration k of a training run with the user's seed."""

    seed: int
    key: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        check_count(self.seed, "seed", 0)
        if not isinstance(self.key, tuple) or not all(
                isinstance(k, (int, np.integer)) and not isinstance(k, bool) and k >= 0 for k in self.key):
            raise ValueError(f"key: expected a tuple of integers >= 0, got {self.key!r}")

    @classmethod
    def for_iteration(cls, seed: int, iteration: int) -> StreamKey:
        """The stream of one iteration of a run."""
        return cls(int(seed), (int(iteration),))

    def bit_generator(self) -> np.random.PCG64:
        """A fresh PCG64 at position 0 of the stream."""
        return np.random.PCG64(np.random.SeedSequence(self.seed, spawn_key=self.key))


class UniformStream:
    """Random access to one stream of uniforms: ``read(start, count)`` returns positions [start, start + count)."""

    def __init__(self, source: np.random.Generator | StreamKey) -> None:
        self._caller: np.random.Generator | None = None
        self._preloaded: NDArray[np.float64] | None = None
        bitgen = None
        if isinstance(source, StreamKey):
            bitgen = source.bit_generator()
        elif isinstance(source.bit_generator, _SEEKABLE):
            self._caller = source
            bitgen = type(source.bit_generator)()
            bitgen.state = source.bit_generator.state
        self._bitgen, self._source, self._pos = bitgen, source, 0
        self._base_state = bitgen.state if bitgen is not None else None

    def preload(self, total: int) -> None:
        """For a caller's generator that cannot jump (e.g. MT19937): draw the whole batch now, in order."""
        if self._bitgen is None:
            assert isinstance(self._source, np.random.Generator)
            self._preloaded = self._source.random(total)

    def read(self, start: int, count: int) -> NDArray[np.float64]:
        if self._preloaded is not None:
            return self._preloaded[start:start + count]
        assert self._bitgen is not None
        if start < self._pos:
            self._bitgen.state, self._pos = self._base_state, 0
        if start > self._pos:
            self._bitgen.advance(start - self._pos)
        out = np.random.Generator(self._bitgen).random(count)
        self._pos = start + count
        return out

    def finish(self, total: int) -> None:
        """Leave a caller's generator exactly ``total`` uniforms further on."""
        if self._caller is not None:
            self._caller.bit_generator.advance(total)


def path_words(key: StreamKey, first: int, count: int) -> NDArray[np.uint64]:
    """Raw 64-bit words [first, first + count) of the key's stream, one per path (e.g. a game's seed)."""
    bitgen = key.bit_generator()
    if first:
        bitgen.advance(first)
    return bitgen.random_raw(count).astype(np.uint64)
