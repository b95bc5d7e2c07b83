"""Feature maps φ(x) of a continuous observation x ∈ ℝᵈ, for linear policies over features.

* :class:`IdentityFeatures` — φ(x) = x (optionally with a constant 1 appended);
* :class:`StandardisedFeatures` — φ(x) = (x − m)/s with per-entry centres m and scales s;
* :class:`PolynomialFeatures` — every monomial x₁^{p₁}⋯x_d^{p_d} with 1 ≤ Σp ≤ degree;
* :class:`RandomFourierFeatures` — φ(x) = √(2/k) cos(Ω (x/ℓ) + b) with Ω ~ N(0, I), b ~ U[0, 2π): Rahimi & Recht
  (2007), an approximation of the Gaussian kernel of bandwidth ℓ.

All take an optional ``bias`` (a constant 1 as the last feature) and act on arrays of shape (..., d).
:func:`make_features` builds one from a short spec string (``identity``, ``polynomial:2``, ``fourier:128:0.5``,
``fourier:128:0.5,1,2,4`` with one bandwidth per observation entry, ``fourier:128:1:std`` with bandwidths in units
of each entry's standard deviation, or ``identity:std``, each entry centred by its mean and divided by its standard
deviation; the moments are measured by :func:`covariant.samplers.gym.observation_moments`).
"""

from __future__ import annotations

import itertools
import math
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["FEATURE_KINDS", "FeatureMap", "IdentityFeatures", "PolynomialFeatures", "RandomFourierFeatures",
           "StandardisedFeatures", "features_need_scales", "make_features"]

FEATURE_KINDS: tuple[str, ...] = ("identity", "polynomial", "fourier")


@runtime_checkable
class FeatureMap(Protocol):
    """φ: ℝᵈ → ℝᵏ applied along the last axis."""

    @property
    def obs_dim(self) -> int:
        """d."""

    @property
    def n_features(self) -> int:
        """k."""

    def __call__(self, obs: ArrayLike) -> NDArray[np.float64]:
        """φ(obs), shape (..., k)."""


class _Base:
    def __init__(self, obs_dim: int, bias: bool = False) -> None:
        if isinstance(obs_dim, bool) or int(obs_dim) != obs_dim or obs_dim < 1:
            raise ValueError(f"obs_dim: must be an integer >= 1, got {obs_dim!r}")
        self._d = int(obs_dim)
        self.bias = bool(bias)

    @property
    def obs_dim(self) -> int:
        return self._d

    def _check(self, obs: ArrayLike) -> NDArray[np.float64]:
        x = np.asarray(obs, dtype=np.float64)
        if x.ndim < 1 or x.shape[-1] != self._d:
            raise ValueError(f"observations: expected shape (..., {self._d}), got {x.shape}")
        return x

    def _with_bias(self, phi: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.concatenate([phi, np.ones(phi.shape[:-1] + (1,))], axis=-1) if self.bias else phi


class IdentityFeatures(_Base):
    """φ(x) = x, or [x, 1] with ``bias``."""

    @property
    def n_features(self) -> int:
        return self._d + int(self.bias)

    def __call__(self, obs: ArrayLike) -> NDArray[np.float64]:
        return self._with_bias(self._check(obs).copy())

    def __repr__(self) -> str:
        return f"IdentityFeatures(obs_dim={self._d}, bias={self.bias})"


class StandardisedFeatures(_Base):
    """φ(x) = (x − m)/s with per-entry centres m and scales s > 0, or [(x − m)/s, 1] with ``bias``. For a network
    policy this affine map of the inputs is an invertible linear reparameterisation of its first layer, W′ = W·diag(s),
    b′ = b + W·m, so the undamped natural step changes the policy as it did (§3: the metric transforms with the
    parameters); what it changes is the meaning of a fixed damping δI and of the initial weights, both set for inputs
    of unit scale. (A class of its own: the compiled samplers, which compute ``IdentityFeatures`` themselves, do not
    take it for the raw observations.)"""

    def __init__(self, obs_dim: int, centres: ArrayLike, scales: ArrayLike, bias: bool = False) -> None:
        super().__init__(obs_dim, bias)
        m, s = np.asarray(centres, dtype=np.float64), np.asarray(scales, dtype=np.float64)
        if m.shape != (self._d,) or not np.all(np.isfinite(m)):
            raise ValueError(f"centres: expected {self._d} finite numbers, got {centres!r}")
        if s.shape != (self._d,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError(f"scales: expected {self._d} finite numbers > 0, got {scales!r}")
        self.centres, self.scales = m.copy(), s.copy()

    @property
    def n_features(self) -> int:
        return self._d + int(self.bias)

    def __call__(self, obs: ArrayLike) -> NDArray[np.float64]:
        return self._with_bias((self._check(obs) - self.centres) / self.scales)

    def __repr__(self) -> str:
        return f"StandardisedFeatures(obs_dim={self._d}, bias={self.bias})"


class PolynomialFeatures(_Base):
    """All monomials of degree 1 … ``degree`` in the observation entries (with ``bias``, also degree 0)."""

    def __init__(self, obs_dim: int, degree: int, bias: bool = False) -> None:
        super().__init__(obs_dim, bias)
        if isinstance(degree, bool) or int(degree) != degree or degree < 1:
            raise ValueError(f"degree: must be an integer >= 1, got {degree!r}")
        self.degree = int(degree)
        self.monomials: tuple[tuple[int, ...], ...] = tuple(combo for p in range(1, self.degree + 1)
            for combo in itertools.combinations_with_replacement(range(self._d), p))

    @property
    def n_features(self) -> int:
        return len(self.monomials) + int(self.bias)

    def __call__(self, obs: ArrayLike) -> NDArray[np.float64]:
        x = self._check(obs)
        return self._with_bias(np.stack([np.prod(x[..., list(m)], axis=-1) for m in self.monomials], axis=-1))

    def __repr__(self) -> str:
        return f"PolynomialFeatures(obs_dim={self._d}, degree={self.degree}, bias={self.bias})"


class RandomFourierFeatures(_Base):
    """φ(x) = √(2/k) cos(Ω (x/ℓ) + b), Ω (k, d) ~ N(0, 1), b ~ U[0, 2π), drawn once from ``rng`` (Rahimi & Recht
    2007). ``bandwidth`` ℓ is a scalar or one length per observation entry."""

    def __init__(self, obs_dim: int, n_features: int, rng: np.random.Generator, bandwidth: ArrayLike = 1.0,
                 bias: bool = False) -> None:
        super().__init__(obs_dim, bias)
        if isinstance(n_features, bool) or int(n_features) != n_features or n_features < 1:
            raise ValueError(f"n_features: must be an integer >= 1, got {n_features!r}")
        ell = np.broadcast_to(np.asarray(bandwidth, dtype=np.float64), (self._d,)).copy()
        if not np.all(np.isfinite(ell)) or np.any(ell <= 0):
            raise ValueError(f"bandwidth: must be finite and > 0, got {bandwidth!r}")
        self.count, self.bandwidth = int(n_features), ell
        self.frequencies = rng.standard_normal((self.count, self._d)) / ell[None, :]
        self.phases = rng.uniform(0.0, 2.0 * math.pi, self.count)

    @property
    def n_features(self) -> int:
        return self.count + int(self.bias)

    def __call__(self, obs: ArrayLike) -> NDArray[np.float64]:
        x = self._check(obs)
        return self._with_bias(math.sqrt(2.0 / self.count) * np.cos(x @ self.frequencies.T + self.phases))

    def __repr__(self) -> str:
        return f"RandomFourierFeatures(obs_dim={self._d}, n_features={self.count}, bias={self.bias})"


def features_need_scales(spec: str) -> bool:
    """Whether ``spec`` is in units of the observation entries' moments (``fourier:…:…:std``, ``identity:std``)."""
    kind, *args = str(spec).split(":")
    return (kind == "fourier" and len(args) == 3 and args[2] == "std") or (kind == "identity" and args == ["std"])


def make_features(spec: str, obs_dim: int, rng: np.random.Generator, bias: bool = False,
                  scales: ArrayLike | None = None, centres: ArrayLike | None = None) -> FeatureMap:
    """A feature map from ``identity[:std]``, ``polynomial:DEGREE`` or ``fourier:COUNT[:BANDWIDTH[:std]]``: BANDWIDTH
    is one number or ``obs_dim`` numbers joined by commas (default 1); ``std`` multiplies them by ``scales`` (one per
    observation entry, e.g. the standard deviations of :func:`covariant.samplers.gym.observation_moments`), and
    ``identity:std`` is (x − ``centres``)/``scales``."""
    kind, *args = str(spec).split(":")
    if kind not in FEATURE_KINDS:
        raise ValueError(f"features: unknown kind '{kind}' (choose from identity[:std], polynomial:DEGREE, "
                         "fourier:COUNT[:BANDWIDTH[:std]])")

    def number(text: str, cast: type, what: str) -> float:
        try:
            return cast(text)
        except ValueError:
            raise ValueError(f"features: {what} '{text}' in '{spec}' is not a valid number") from None

    if kind == "identity":
        if args not in ([], ["std"]):
            raise ValueError(f"features: expected identity or identity:std, got '{spec}'")
        if not args:
            return IdentityFeatures(obs_dim, bias=bias)
        if scales is None or centres is None:
            raise ValueError(f"features: '{spec}' needs the observation moments (make_features(..., scales=..., "
                             "centres=...))")
        return StandardisedFeatures(obs_dim, centres, scales, bias=bias)
    if kind == "polynomial":
        if len(args) != 1:
            raise ValueError(f"features: expected polynomial:DEGREE, got '{spec}'")
        return PolynomialFeatures(obs_dim, int(number(args[0], int, "degree")), bias=bias)
    if len(args) not in (1, 2, 3) or (len(args) == 3 and args[2] != "std"):
        raise ValueError(f"features: expected fourier:COUNT[:BANDWIDTH[:std]], got '{spec}'")
    count = int(number(args[0], int, "count"))
    bandwidth = np.array([number(b, float, "bandwidth") for b in args[1].split(",")] if len(args) > 1 else [1.0])
    if bandwidth.size not in (1, obs_dim):
        raise ValueError(f"features: '{spec}' gives {bandwidth.size} bandwidths for observations of {obs_dim} "
                         "entries (give one, or one per entry)")
    if len(args) == 3:
        if scales is None:
            raise ValueError(f"features: '{spec}' needs the observation scales (make_features(..., scales=...))")
        scale = np.asarray(scales, dtype=np.float64)
        if scale.shape != (obs_dim,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
            raise ValueError(f"scales: expected {obs_dim} finite numbers > 0, got {scales!r}")
        bandwidth = bandwidth * scale
    return RandomFourierFeatures(obs_dim, count, rng, bandwidth=bandwidth if bandwidth.size > 1 else bandwidth[0],
                                 bias=bias)
