"""Neural-network policies (PyTorch) with exact, matrix-free Fisher-vector products (paper §1.1, §4; docs/architecture.md).

A :class:`TorchPolicy` is one more :class:`~covariant.policies.base.Policy`: a ``torch.nn.Module`` maps feature rows
φ(x) to a distribution's parameters, and a *head* turns those into π(a | x; θ) — :class:`CategoricalHead` (logits)
or :class:`GaussianHead` (the mean, with a state-independent log σ that is part of θ). θ is one flat float vector:
the module's parameters in ``named_parameters`` order, then the head's own (log σ); the module is evaluated at any θ
with ``torch.func.functional_call``. This module is the only one that imports torch, and nothing imports it when
``covariant`` is imported.

Write h(θ, x) ∈ ℝᵏ for the head's parameters at x and J = ∂h/∂θ. Because log π depends on θ only through h,

* the score is ∇θ log π(a|x) = Jᵀ ∂log π/∂h (one backward product), and
* the Fisher matrix is F(x) = Jᵀ F_h(x) J with F_h the Fisher matrix of the head's distribution in h — for a
  categorical head diag(p) − ppᵀ, for a Gaussian diag(1/σ²) on the mean and 2 on each log σ (Martens 2020, "New
  insights and perspectives on the natural gradient method", JMLR 21, §9.2: the generalized Gauss–Newton matrix of
  these heads *is* the Fisher). So F(x)v needs one forward-mode product Jv and one backward product Jᵀu, with no
  double backpropagation and no n×n matrix.

The two metrics of the paper are then matrix-free (:class:`GaussNewtonMetric`, :class:`PathMetric`):

* per step (§4, Theorems 1–2): G = Σ_t w_t J_tᵀ F_h(x_t) J_t, so Gv = Jᵀ(w ⊙ F_h (Jv));
* Algorithm 1's path metric G = c·ZᵀZ/N, z_i = Σ_t c_{i,t} ∇log π(a_{i,t}|x_{i,t}): Zv = per-path sums of
  c ⊙ (∂log π/∂h · Jv), and Zᵀu = Jᵀ(u_i c_{i,t} ∂log π/∂h); its exact minimum-norm solve is the N×N dual problem
  (:meth:`covariant.metric.ScoreMatrixMetric.solve`).

For :class:`MLP` (linear layers and one elementwise activation) Jv and Jᵀu are written out layer by layer over the
activations of one forward pass; for any other module they come from ``torch.func.jvp`` and ``torch.func.vjp``.
:func:`kl_hessian_operator` is the double-backpropagation product ∇²KL·v that TRPO implementations use (§3: the
metric is the Hessian of the KL), kept as the independent reference of the tests and the benchmark."""

from __future__ import annotations

import copy
import functools
import hashlib
import io
import itertools
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.special
import torch
from numpy.typing import ArrayLike, NDArray
from torch.func import functional_call, grad, jvp, vjp, vmap

from covariant.config import parse_policy_spec
from covariant.metric import DEFAULT_RTOL, ProductMetric, RowsMetric, ScoreMatrixMetric
from covariant.policies.base import Draw, FeaturePolicyBase, check_path_weights, check_theta, sample_from_probs

__all__ = ["ACTIVATIONS", "DTYPES", "CategoricalHead", "FirstLayerCoordinates", "GaussNewtonMetric", "GaussianHead",
           "MLP", "PathMetric",
           "TorchPolicy", "init_mlp", "kl_hessian_operator", "load_policy", "load_theta", "make_mlp_policy", "parse_policy_spec",
           "save_policy"]

_LOG_2PI = math.log(2.0 * math.pi)
DTYPES = {"float64": torch.float64, "float32": torch.float32}
"""The floating-point types a network computes in (``TorchPolicy(dtype=…)``, ``network-dtype``); θ is float64."""
_CHUNK = 2**22
"""Per-step score arrays are built in chunks of about this many floats."""

Tensor = torch.Tensor


# --- Heads: the distribution over actions given its parameters h (closed forms) ----------------------------------

class CategoricalHead:
    """π(a|x) = softmax(h)_a over ``n_actions`` actions, h the module's logits. ∂log π/∂h = e_a − p,
    F_h = diag(p) − ppᵀ, KL(p‖q) = Σ_a p_a (log p_a − log q_a)."""

    discrete = True
    uniforms_per_step = 1
    n_extra = 0

    def __init__(self, n_actions: int) -> None:
        if isinstance(n_actions, bool) or int(n_actions) != n_actions or n_actions < 2:
            raise ValueError(f"n_actions: must be an integer >= 2, got {n_actions!r}")
        self.n_actions = int(n_actions)

    @property
    def n_outputs(self) -> int:
        """What the module outputs per row: A logits."""
        return self.n_actions

    @property
    def width(self) -> int:
        """Length of h."""
        return self.n_actions

    def extra_init(self) -> NDArray[np.float64]:
        return np.zeros(0)

    def params(self, out: Tensor, extra: Tensor) -> Tensor:
        return out

    def params_array(self, out: NDArray[Any], extra: NDArray[Any]) -> NDArray[Any]:
        """:meth:`params` for numpy arrays (the sampler's draws)."""
        return out

    def log_prob(self, h: Tensor, a: Tensor) -> Tensor:
        return torch.log_softmax(h, -1).gather(-1, a.long()[..., None])[..., 0]

    def score(self, h: Tensor, a: Tensor) -> Tensor:
        return torch.nn.functional.one_hot(a.long(), self.n_actions).to(h.dtype) - torch.softmax(h, -1)

    def fisher_product(self, h: Tensor, w: Tensor) -> Callable[[Tensor], Tensor]:
        """u ↦ w ⊙ F_h u row by row, F_h = diag(p) − ppᵀ the Fisher of the softmax in its logits; p is computed
        once (a softmax over few actions costs more than the product itself)."""
        p, w = torch.softmax(h, -1), w[:, None]
        return lambda u: w * (p * u - p * (p * u).sum(-1, keepdim=True))

    def kl(self, h0: Tensor, h1: Tensor) -> Tensor:
        lp0, lp1 = torch.log_softmax(h0, -1), torch.log_softmax(h1, -1)
        return (lp0.exp() * (lp0 - lp1)).sum(-1)

    def draw(self, h: NDArray[np.float64], uniforms: NDArray[np.float64]) -> NDArray[np.int64]:
        p = scipy.special.softmax(h, axis=-1)
        return sample_from_probs(p, np.asarray(uniforms, dtype=np.float64)[..., 0])

    def mode(self, h: NDArray[np.float64]) -> NDArray[np.int64]:
        return np.argmax(h, axis=-1).astype(np.int64)

    def actions(self, a: ArrayLike, batch: tuple[int, ...]) -> NDArray[np.int64]:
        arr = np.asarray(a)
        if arr.shape != batch or (arr.size and (not np.issubdtype(arr.dtype, np.integer) or arr.min() < 0
                                                or arr.max() >= self.n_actions)):
            raise ValueError(f"actions: expected integers in [0, {self.n_actions}) of shape {batch}")
        return arr.astype(np.int64, copy=False)

    def spec(self) -> dict[str, Any]:
        return {"head": "categorical", "n_actions": self.n_actions}


class GaussianHead:
    """a ~ N(μ(x), diag σ²) with μ the module's output (m values) and log σ one parameter per action dimension
    (part of θ unless ``learn_std`` is False). h = [μ, log σ]; ∂log π/∂h = [r/σ², r²/σ² − 1] with r = a − μ;
    F_h = diag(1/σ², 2); KL = Σ_j log σ'_j − log σ_j + (σ_j² + (μ_j − μ'_j)²)/(2σ'_j²) − ½ (as in
    :mod:`covariant.policies.gaussian`)."""

    discrete = False

    def __init__(self, action_dim: int, learn_std: bool = True, init_log_std: float = 0.0) -> None:
        if isinstance(action_dim, bool) or int(action_dim) != action_dim or action_dim < 1:
            raise ValueError(f"action_dim: must be an integer >= 1, got {action_dim!r}")
        if not math.isfinite(init_log_std):
            raise ValueError(f"init_log_std: must be finite, got {init_log_std!r}")
        self.action_dim, self.learn_std, self.init_log_std = int(action_dim), bool(learn_std), float(init_log_std)

    @property
    def uniforms_per_step(self) -> int:
        return self.action_dim

    @property
    def n_extra(self) -> int:
        """log σ's entries in θ."""
        return self.action_dim if self.learn_std else 0

    @property
    def n_outputs(self) -> int:
        return self.action_dim

    @property
    def width(self) -> int:
        return 2 * self.action_dim

    def extra_init(self) -> NDArray[np.float64]:
        return np.full(self.n_extra, self.init_log_std)

    def params(self, out: Tensor, extra: Tensor) -> Tensor:
        ls = extra if self.learn_std else torch.full((self.action_dim,), self.init_log_std, dtype=out.dtype)
        return torch.cat([out, ls.expand_as(out)], -1)

    def params_array(self, out: NDArray[Any], extra: NDArray[Any]) -> NDArray[Any]:
        """:meth:`params` for numpy arrays (the sampler's draws)."""
        ls = extra if self.learn_std else np.full(self.action_dim, self.init_log_std, dtype=out.dtype)
        return np.concatenate([out, np.broadcast_to(ls.astype(out.dtype), out.shape)], -1)

    def _split(self, h: Tensor) -> tuple[Tensor, Tensor]:
        return h[..., :self.action_dim], h[..., self.action_dim:]

    def log_prob(self, h: Tensor, a: Tensor) -> Tensor:
        mu, ls = self._split(h)
        z = (a - mu) * torch.exp(-ls)
        return (-0.5 * z * z - ls).sum(-1) - 0.5 * self.action_dim * _LOG_2PI

    def score(self, h: Tensor, a: Tensor) -> Tensor:
        mu, ls = self._split(h)
        inv_var = torch.exp(-2.0 * ls)
        r = a - mu
        return torch.cat([r * inv_var, r * r * inv_var - 1.0], -1)

    def fisher_product(self, h: Tensor, w: Tensor) -> Callable[[Tensor], Tensor]:
        """u ↦ w ⊙ F_h u row by row, F_h = diag(σ⁻², 2) the Fisher of N(μ, σ²) in (μ, log σ); σ⁻² is computed
        once."""
        _, ls = self._split(h)
        inv_var, w, m = torch.exp(-2.0 * ls), w[:, None], self.action_dim
        return lambda u: w * torch.cat([u[..., :m] * inv_var, 2.0 * u[..., m:]], -1)

    def kl(self, h0: Tensor, h1: Tensor) -> Tensor:
        (mu0, ls0), (mu1, ls1) = self._split(h0), self._split(h1)
        return (ls1 - ls0 + 0.5 * (torch.exp(2.0 * (ls0 - ls1)) + (mu0 - mu1) ** 2 * torch.exp(-2.0 * ls1))
                - 0.5).sum(-1)

    def draw(self, h: NDArray[np.float64], uniforms: NDArray[np.float64]) -> NDArray[np.float64]:
        m = self.action_dim
        return h[..., :m] + np.exp(h[..., m:]) * scipy.special.ndtri(np.asarray(uniforms, dtype=np.float64))

    def mode(self, h: NDArray[np.float64]) -> NDArray[np.float64]:
        return h[..., :self.action_dim].copy()

    def actions(self, a: ArrayLike, batch: tuple[int, ...]) -> NDArray[np.float64]:
        arr = np.asarray(a, dtype=np.float64)
        if arr.shape != batch + (self.action_dim,):
            raise ValueError(f"actions: expected shape {batch + (self.action_dim,)}, got {arr.shape}")
        return arr

    def spec(self) -> dict[str, Any]:
        return {"head": "gaussian", "action_dim": self.action_dim, "learn_std": self.learn_std,
                "init_log_std": self.init_log_std}


Head = CategoricalHead | GaussianHead


# --- The MLP and its layer-by-layer products ---------------------------------------------------------------------

ACTIVATIONS: dict[str, tuple[Callable[[Tensor], Tensor], Callable[[Tensor, Tensor], Tensor]]] = {
    "tanh": (torch.tanh, lambda z, y: 1.0 - y * y),
    "relu": (torch.relu, lambda z, y: (z > 0).to(z.dtype)),
    "sigmoid": (torch.sigmoid, lambda z, y: y * (1.0 - y)),
    "elu": (torch.nn.functional.elu, lambda z, y: torch.where(z > 0, torch.ones_like(z), y + 1.0)),
}
"""Activation name → (σ, σ'(z) from z and y = σ(z))."""

ARRAY_ACTIVATIONS: dict[str, Callable[[NDArray[Any]], NDArray[Any]]] = {
    "tanh": np.tanh, "relu": lambda z: np.maximum(z, 0.0), "sigmoid": scipy.special.expit,
    "elu": lambda z: np.where(z > 0, z, np.expm1(np.minimum(z, 0.0))),
}
"""The same activations σ on numpy arrays (:meth:`MLP.array_forward`)."""


class MLP(torch.nn.Module):
    """x ↦ W_L σ(… σ(W_1 x + b_1) …) + b_L with ``hidden`` layer widths and activation ``activation``."""

    def __init__(self, n_inputs: int, hidden: Sequence[int], n_outputs: int, activation: str = "tanh") -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation: unknown '{activation}' (choose from {', '.join(ACTIVATIONS)})")
        widths = [int(n_inputs), *(int(h) for h in hidden), int(n_outputs)]
        if any(w < 1 for w in widths):
            raise ValueError(f"policy: layer widths must be >= 1, got {widths}")
        self.hidden, self.activation = tuple(widths[1:-1]), activation
        self.layers = torch.nn.ModuleList(torch.nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))

    def forward(self, x: Tensor) -> Tensor:
        act = ACTIVATIONS[self.activation][0]
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i + 1 < len(self.layers):
                x = act(x)
        return x

    def apply(self, params: dict[str, Tensor], x: Tensor) -> Tensor:
        """The forward pass at the given parameters (by name), without swapping the module's own."""
        act = ACTIVATIONS[self.activation][0]
        L = len(self.layers)
        for i in range(L):
            x = torch.addmm(params[f"layers.{i}.bias"], x, params[f"layers.{i}.weight"].T)
            if i + 1 < L:
                x = act(x)
        return x

    def linearization(self, params: dict[str, Tensor], x: Tensor) -> _MLPLinearization:
        return _MLPLinearization(self, params, x)

    def array_forward(self, params: dict[str, Tensor]) -> Callable[[NDArray[Any]], NDArray[Any]]:
        """x ↦ the forward pass at ``params`` in numpy, in the parameters' dtype: the same function as :meth:`apply`
        (equal to it up to rounding, ~1e-16), for the sampler's per-step draws, where torch's per-operation overhead
        is about ten times a small network's arithmetic on a few rows.

        Each row's output is the same bits whatever rows it is computed with, so a run does not depend on how many
        copies are stepped together (``num-envs``, ``workers``; docs/distributed.md). One product ``x @ W`` over all
        rows does not give that: BLAS rounds a row of a one-row product (gemv), and the odd last row of a larger
        one, unlike the rows of an even-row product. Here every row is carried as a pair of equal rows, a stack of
        two-row products (one gemm per row), and the first of each pair is returned."""
        act, L = ARRAY_ACTIVATIONS[self.activation], len(self.layers)
        layers = [(params[f"layers.{i}.weight"].detach().numpy().T.copy(),
                   params[f"layers.{i}.bias"].detach().numpy().copy()) for i in range(L)]

        def forward(x: NDArray[Any]) -> NDArray[Any]:
            pairs = np.repeat(np.asarray(x)[..., None, :], 2, axis=-2)
            for i, (W, b) in enumerate(layers):
                pairs = pairs @ W + b
                if i + 1 < L:
                    pairs = act(pairs)
            return pairs[..., 0, :]

        return forward


class _MLPLinearization:
    """The MLP at fixed parameters and inputs: its output, Jv by forward tangents through the stored activations,
    and Jᵀu by backpropagation (two matrix products per layer each). The hidden layers' tangents (Jv) and rows (Jᵀu)
    are written into one buffer per hidden layer, made on the first product and reused by every later one: a new
    rows × width tensor per layer and product costs the page faults of fresh memory, a share of the product's time
    that came and went with the allocator's state (``benchmarks/bench_fvp.py``). The results are new tensors."""

    def __init__(self, mlp: MLP, params: dict[str, Tensor], x: Tensor) -> None:
        act, deriv = ACTIVATIONS[mlp.activation]
        L = len(mlp.layers)
        self.W = [params[f"layers.{i}.weight"] for i in range(L)]
        b = [params[f"layers.{i}.bias"] for i in range(L)]
        self.inputs, self.slopes, h = [x], [], x
        for i in range(L):
            z = torch.addmm(b[i], h, self.W[i].T)
            if i + 1 < L:
                h = act(z)
                self.slopes.append(deriv(z, h))
                self.inputs.append(h)
        self.value = z
        self._sizes = [n for W in self.W for n in (W.numel(), W.shape[0])]
        self._offsets = [0, *itertools.accumulate(self._sizes)]
        self._work: list[Tensor] | None = None

    def _buffers(self) -> list[Tensor]:
        """One rows × width buffer per hidden layer (class docstring)."""
        if self._work is None:
            self._work = [torch.empty_like(s) for s in self.slopes]
        return self._work

    def jvp(self, v: Tensor) -> Tensor:
        parts, work = torch.split(v, self._sizes), self._buffers()
        t = None
        for i, W in enumerate(self.W):
            hidden = i < len(self.slopes)
            if hidden:  # layer i's tangent into its buffer; it reads layer i − 1's, a different one
                dz = torch.addmm(parts[2 * i + 1], self.inputs[i], parts[2 * i].view(W.shape).T, out=work[i])
            else:
                dz = torch.addmm(parts[2 * i + 1], self.inputs[i], parts[2 * i].view(W.shape).T)
            if t is not None:
                dz = dz.addmm_(t, W.T)
            if hidden:
                t = dz.mul_(self.slopes[i])
        return dz

    def vjp(self, u: Tensor, extra: int = 0) -> Tensor:
        """Jᵀu, written layer by layer into one flat vector (no concatenation), with ``extra`` entries left after it
        for the caller (uninitialised)."""
        out, work = u.new_empty(self._offsets[-1] + extra), self._buffers()
        for i in range(len(self.W) - 1, -1, -1):
            start, middle, end = self._offsets[2 * i], self._offsets[2 * i + 1], self._offsets[2 * i + 2]
            torch.mm(u.T, self.inputs[i], out=out[start:middle].view(self.W[i].shape))
            torch.sum(u, 0, out=out[middle:end])
            if i:  # layer i − 1's rows into its buffer, from layer i's (the caller's u, or buffer i)
                u = torch.mm(u, self.W[i], out=work[i - 1]).mul_(self.slopes[i - 1])
        return out


class _FunctionalLinearization:
    """Any module at fixed parameters and inputs, through ``torch.func``: the backward product is recorded once,
    the forward-mode product recomputes the forward pass with its tangent."""

    def __init__(self, fn: Callable[[Tensor], Tensor], theta: Tensor) -> None:
        self._fn, self._theta = fn, theta
        self.value, self._vjp = vjp(fn, theta)

    def jvp(self, v: Tensor) -> Tensor:
        return jvp(self._fn, (self._theta,), (v,))[1]

    def vjp(self, u: Tensor, extra: int = 0) -> Tensor:
        """Jᵀu, with ``extra`` entries left after it for the caller (uninitialised), as the MLP's."""
        g = self._vjp(u)[0]
        if not extra:
            return g
        out = g.new_empty(g.numel() + extra)
        out[:g.numel()] = g
        return out


def init_mlp(mlp: MLP, generator: torch.Generator, output_gain: float = 0.01) -> None:
    """Orthogonal weights (gain √2 for hidden layers, ``output_gain`` for the last; Saxe et al. 2014) and zero biases,
    drawn from ``generator`` — the initialization of the usual TRPO/PPO baselines."""
    with torch.no_grad():
        for i, layer in enumerate(mlp.layers):
            last = i + 1 == len(mlp.layers)
            torch.nn.init.orthogonal_(layer.weight, gain=output_gain if last else math.sqrt(2.0), generator=generator)
            layer.bias.zero_()


# --- The policy --------------------------------------------------------------------------------------------------

class _HeadLinearization:
    """h(θ, x) for a flat batch of rows at fixed θ: its value, J_h v and J_hᵀ u over all of θ. The head's columns
    beyond the module's outputs are the head's own parameters broadcast over the rows (log σ), or constants."""

    def __init__(self, policy: TorchPolicy, theta: Tensor, x: Tensor) -> None:
        n_net, k = policy.n_network_params, policy.head.n_outputs
        params, extra = policy._unflatten(theta)
        if isinstance(policy.module, MLP):
            self.net: _MLPLinearization | _FunctionalLinearization = policy.module.linearization(params, x)
        else:
            self.net = _FunctionalLinearization(lambda t: policy._module_out(t, x), theta[:n_net])
        policy._check_out(self.net.value, x.shape[0])
        self.value = policy.head.params(self.net.value, extra)
        self._n_net, self._k, self._extra = n_net, k, policy.head.n_extra
        self._rows, self._width = x.shape[0], policy.head.width

    def jvp(self, v: Tensor) -> Tensor:
        Jv = self.net.jvp(v[:self._n_net])
        if self._width == self._k:
            return Jv
        tail = v[self._n_net:].expand(self._rows, -1) if self._extra else Jv.new_zeros(self._rows, self._width - self._k)
        return torch.cat([Jv, tail], -1)

    def vjp(self, u: Tensor) -> Tensor:
        g = self.net.vjp(u[:, :self._k].contiguous(), extra=self._extra)
        if self._extra:
            torch.sum(u[:, self._k:], 0, out=g[self._n_net:])
        return g


class TorchPolicy(FeaturePolicyBase):
    """π(a | x; θ) = head(module(φ(x))) over feature rows of length ``n_features`` (module docstring). ``module`` maps
    (M, n_features) rows to (M, head.n_outputs); it is copied, and evaluated at the θ it is given (its own parameter
    values only give :meth:`initial_theta`). ``dtype`` is ``"float64"`` (default) or ``"float32"``."""

    def __init__(self, module: torch.nn.Module, head: Head, n_features: int, dtype: str = "float64") -> None:
        if not isinstance(module, torch.nn.Module):
            raise TypeError(f"module: expected a torch.nn.Module, got {type(module).__name__}")
        if not isinstance(head, (CategoricalHead, GaussianHead)):
            raise TypeError(f"head: expected CategoricalHead or GaussianHead, got {type(head).__name__}")
        if dtype not in DTYPES:
            raise ValueError(f"dtype: must be one of {', '.join(DTYPES)}, got {dtype!r}")
        if isinstance(n_features, bool) or int(n_features) != n_features or n_features < 1:
            raise ValueError(f"n_features: must be an integer >= 1, got {n_features!r}")
        self._k, self.head, self.dtype = int(n_features), head, dtype
        self._torch_dtype = DTYPES[dtype]
        self.module = copy.deepcopy(module).to(self._torch_dtype).requires_grad_(False)
        named = list(self.module.named_parameters())
        if not named:
            raise ValueError("module: has no parameters")
        self._names = [name for name, _ in named]
        self._shapes = [tuple(p.shape) for _, p in named]
        self._sizes = [p.numel() for _, p in named]
        self.n_network_params = int(sum(self._sizes))
        self.discrete = head.discrete
        with torch.no_grad():
            try:
                out = self.module(torch.zeros(2, self._k, dtype=self._torch_dtype))
            except Exception as exc:  # noqa: BLE001 - the user's module failed on the rows it will be given
                raise ValueError(f"module: cannot map (2, {self._k}) feature rows ({type(exc).__name__}: "
                                 f"{' '.join(str(exc).split())[:200]}); it must take n_features = {self._k} "
                                 "inputs") from None
            if not isinstance(out, torch.Tensor):
                raise ValueError(f"module: returns {type(out).__name__}, not a tensor of the head's parameters")
            self._check_out(out, 2)

    # sizes and conversions
    @property
    def n_params(self) -> int:
        return self.n_network_params + self.head.n_extra

    @property
    def uniforms_per_step(self) -> int:
        return self.head.uniforms_per_step

    @property
    def n_actions(self) -> int:
        """Discrete actions A, or the action dimension m (as ``action_dim``)."""
        return self.head.n_actions if isinstance(self.head, CategoricalHead) else self.head.action_dim

    @property
    def action_dim(self) -> int | None:
        return None if self.discrete else self.head.action_dim  # type: ignore[union-attr]

    def _check_out(self, out: Tensor, rows: int) -> None:
        want = (rows, self.head.n_outputs)
        if tuple(out.shape) != want:
            raise ValueError(f"module: maps ({rows}, {self._k}) features to shape {tuple(out.shape)}, but the "
                             f"{self.head.spec()['head']} head needs {want}")

    def _tensor(self, a: ArrayLike) -> Tensor:
        return torch.from_numpy(np.array(a, dtype=np.float64)).to(self._torch_dtype)  # a copy: inputs may be read-only

    def _theta(self, theta: ArrayLike) -> Tensor:
        return self._tensor(check_theta(theta, self.n_params))

    def _finite_rows(self, x: ArrayLike) -> tuple[NDArray[np.float64], tuple[int, ...]]:
        """x's feature rows (M, n_features), checked finite, and x's batch shape."""
        phi = self._features(x)
        if not np.isfinite(phi).all():
            raise ValueError("observations: contain non-finite values (NaN or inf)")
        return phi.reshape(-1, self._k), phi.shape[:-1]

    def _rows(self, x: ArrayLike) -> tuple[Tensor, tuple[int, ...]]:
        rows, batch = self._finite_rows(x)
        return self._tensor(rows), batch

    def _unflatten(self, theta: Tensor) -> tuple[dict[str, Tensor], Tensor]:
        parts = torch.split(theta[:self.n_network_params], self._sizes)
        return ({n: p.view(s) for n, p, s in zip(self._names, parts, self._shapes)}, theta[self.n_network_params:])

    def _module_out(self, theta_net: Tensor, x: Tensor) -> Tensor:
        parts = torch.split(theta_net, self._sizes)
        params = {n: p.view(s) for n, p, s in zip(self._names, parts, self._shapes)}
        if isinstance(self.module, MLP):  # the same function, without functional_call's parameter swapping
            return self.module.apply(params, x)
        return functional_call(self.module, params, (x,))

    def head_params(self, theta: Tensor, x: Tensor) -> Tensor:
        """h(θ, x) for rows x (M, n_features) as tensors."""
        out = self._module_out(theta[:self.n_network_params], x)
        self._check_out(out, x.shape[0])
        return self.head.params(out, theta[self.n_network_params:])

    def _h(self, theta: ArrayLike, x: ArrayLike) -> tuple[NDArray[np.float64], tuple[int, ...]]:
        return self._head_arrays(self._theta(theta))(x)

    def _head_arrays(self, theta: Tensor) -> Callable[[ArrayLike], tuple[NDArray[np.float64], tuple[int, ...]]]:
        """x ↦ (h(θ, x) as an array, x's batch shape): what sampling needs. For an :class:`MLP` it is the numpy
        forward pass (:meth:`MLP.array_forward`), with θ split once; for any other module the torch one."""
        if not isinstance(self.module, MLP):
            def torch_rows(x: ArrayLike) -> tuple[NDArray[np.float64], tuple[int, ...]]:
                rows, batch = self._rows(x)
                with torch.no_grad():
                    h = self.head_params(theta, rows)
                return h.double().numpy().reshape(batch + (self.head.width,)), batch
            return torch_rows
        forward, extra_array, dtype = self._array_parts(theta)

        def array_rows(x: ArrayLike) -> tuple[NDArray[np.float64], tuple[int, ...]]:
            rows, batch = self._finite_rows(x)
            h = self.head.params_array(forward(rows.astype(dtype, copy=False)), extra_array)
            return h.astype(np.float64, copy=False).reshape(batch + (self.head.width,)), batch

        return array_rows

    def _array_parts(self, theta: Tensor) -> tuple[Callable[[NDArray[Any]], NDArray[Any]], NDArray[Any], type]:
        """What the numpy draws of an :class:`MLP` read at θ: its forward pass (:meth:`MLP.array_forward`), the head's
        own parameters (log σ) as an array, and the network's numpy dtype."""
        params, extra = self._unflatten(theta)
        dtype = np.float64 if self.dtype == "float64" else np.float32
        return self.module.array_forward(params), extra.detach().numpy().copy(), dtype

    def input_coordinates(self, mean: ArrayLike, std: ArrayLike) -> FirstLayerCoordinates:
        """The coordinates θ̃ of this network on inputs standardised by (``mean``, ``std``), θ = Aθ̃
        (:class:`FirstLayerCoordinates`); an :class:`MLP` module only."""
        if not isinstance(self.module, MLP):
            raise ValueError(f"policy-inputs: standardises the first layer of an mlp policy; this module is a "
                             f"{type(self.module).__name__}")
        offsets = dict(zip(self._names, np.cumsum([0, *self._sizes[:-1]])))
        return FirstLayerCoordinates(self.n_params, int(offsets["layers.0.weight"]), int(offsets["layers.0.bias"]),
                                     self._shapes[self._names.index("layers.0.weight")], mean, std)

    def initial_theta(self) -> NDArray[np.float64]:
        """The module's own parameter values, then the head's initial parameters (log σ)."""
        net = torch.cat([p.detach().reshape(-1) for p in self.module.parameters()]).double().numpy()
        return np.concatenate([net, self.head.extra_init()])

    def named_arrays(self, theta: ArrayLike) -> dict[str, NDArray[np.float64]]:
        """θ as the module's named parameters (and ``head.log_std``): what :func:`save_policy` writes."""
        flat = check_theta(theta, self.n_params)  # float64, whatever the network computes in: saved as it is
        parts = np.split(flat[:self.n_network_params], np.cumsum(self._sizes)[:-1])
        out = {n: p.reshape(s).copy() for n, p, s in zip(self._names, parts, self._shapes)}
        if self.head.n_extra:
            out["head.log_std"] = flat[self.n_network_params:].copy()
        return out

    # sampling
    def actions_from_uniforms(self, theta: ArrayLike, x: ArrayLike, uniforms: ArrayLike) -> NDArray[Any]:
        h, batch = self._h(theta, x)
        u = np.asarray(uniforms, dtype=np.float64)
        if u.shape != batch + (self.uniforms_per_step,):
            raise ValueError(f"uniforms: expected shape {batch + (self.uniforms_per_step,)}, got {u.shape}")
        return self.head.draw(h, u)

    def mode(self, theta: ArrayLike, x: ArrayLike) -> NDArray[Any]:
        return self.head.mode(self._h(theta, x)[0])

    def bind_sampler(self, theta: ArrayLike, greedy: bool = False) -> Draw:
        theta_t = self._theta(theta)
        if isinstance(self.module, MLP) and isinstance(self.head, GaussianHead):
            return self._gaussian_mlp_draw(theta_t, greedy)
        head_arrays = self._head_arrays(theta_t)

        def draw(x: NDArray[np.float64], uniforms: NDArray[np.float64]) -> NDArray[Any]:
            h = head_arrays(x)[0]
            return self.head.mode(h) if greedy else self.head.draw(h, uniforms)

        return draw

    def _gaussian_mlp_draw(self, theta: Tensor, greedy: bool) -> Draw:
        """:meth:`bind_sampler`'s draw for an :class:`MLP` with a Gaussian head, a = μ(x) + σ·Φ⁻¹(u), without
        assembling h = [μ, log σ] each step (a quarter of a two-row draw's time on a 64-64 network): μ is the numpy
        forward pass's output, and σ = exp(log σ) is computed once per batch shape, in the layout h gives it to
        :meth:`GaussianHead.draw` (h's log σ columns), so the actions are that draw's to the bit."""
        forward, extra_array, dtype = self._array_parts(theta)
        head, m = self.head, self.head.n_outputs
        scales: dict[tuple[int, ...], NDArray[np.float64]] = {}

        def draw(x: NDArray[np.float64], uniforms: NDArray[np.float64]) -> NDArray[np.float64]:
            rows, batch = self._finite_rows(x)
            mean = forward(rows.astype(dtype, copy=False)).astype(np.float64).reshape(batch + (m,))
            if greedy:
                return mean
            scale = scales.get(batch)
            if scale is None:  # h's log σ columns for this batch shape, as _head_arrays lays them out
                h = head.params_array(np.zeros((rows.shape[0], m), dtype=dtype), extra_array)
                scale = scales[batch] = np.exp(h.astype(np.float64, copy=False).reshape(batch + (2 * m,))[..., m:])
            return mean + scale * scipy.special.ndtri(np.asarray(uniforms, dtype=np.float64))

        return draw

    # log-likelihoods and scores
    def _steps(self, theta: ArrayLike, x: ArrayLike, a: ArrayLike) -> tuple[Tensor, Tensor, Tensor, tuple[int, ...]]:
        theta_t = self._theta(theta)
        rows, batch = self._rows(x)
        acts = self.head.actions(a, batch)
        acts_t = torch.as_tensor(acts) if self.discrete else self._tensor(acts)
        return theta_t, rows, acts_t.reshape((rows.shape[0],) + acts_t.shape[len(batch):]), batch

    def log_prob(self, theta: ArrayLike, x: ArrayLike, a: ArrayLike) -> NDArray[np.float64]:
        theta_t, rows, acts, batch = self._steps(theta, x, a)
        with torch.no_grad():
            return self.head.log_prob(self.head_params(theta_t, rows), acts).double().numpy().reshape(batch)

    def kl(self, theta: ArrayLike, theta_new: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        rows, batch = self._rows(x)
        with torch.no_grad():
            h0 = self.head_params(self._theta(theta), rows)
            h1 = self.head_params(self._theta(theta_new), rows)
            return self.head.kl(h0, h1).double().numpy().reshape(batch)

    def kl_and_log_ratio(self, theta: ArrayLike, theta_new: ArrayLike, x: ArrayLike,
                         a: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`kl` and log π_θ'(a|x) − log π_θ(a|x) together, from one forward pass at each of θ and θ' where the
        two apart take four (a step trial's: :func:`covariant.estimators.step_trial`); the same values as those."""
        theta_t, rows, acts, batch = self._steps(theta, x, a)
        with torch.no_grad():
            h0, h1 = self.head_params(theta_t, rows), self.head_params(self._theta(theta_new), rows)
            kl = self.head.kl(h0, h1).double().numpy().reshape(batch)
            new, old = (self.head.log_prob(h, acts).double().numpy().reshape(batch) for h in (h1, h0))
        return kl, new - old

    def _step_log_prob(self, theta: Tensor, x: Tensor, a: Tensor) -> Tensor:
        return self.head.log_prob(self.head_params(theta, x[None]), a[None])[0]

    def score(self, theta: ArrayLike, x: ArrayLike, a: ArrayLike) -> NDArray[np.float64]:
        """∇θ log π per step (…, n_params), by per-sample gradients (``vmap`` of ``grad``)."""
        theta_t, rows, acts, batch = self._steps(theta, x, a)
        per = vmap(grad(self._step_log_prob), in_dims=(None, 0, 0))
        step = max(1, _CHUNK // self.n_params)
        out = [per(theta_t, rows[i:i + step], acts[i:i + step]) for i in range(0, rows.shape[0], step)]
        return torch.cat(out).double().numpy().reshape(batch + (self.n_params,)) if out else \
            np.zeros(batch + (self.n_params,))

    def path_score_sums(self, theta: ArrayLike, x: ArrayLike, a: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        """Σ_t w[i,t] ∇θ log π(a_{i,t}|x_{i,t}) per path (N, n): one backward pass per path over its steps up to its
        last non-zero weight, never the (N, T, n) per-step array. A path's row depends on that path alone — not on
        the padding of its batch or on which paths share it — so a batch split over workers gives the same rows."""
        phi = self._features(x)
        w = check_path_weights(phi.shape, weights)
        N, T = w.shape
        theta_t, rows, acts, _ = self._steps(theta, x, a)
        rows, acts = rows.view(N, T, self._k), acts.view((N, T) + acts.shape[1:])
        w_t = self._tensor(w)
        ends = T - np.argmax(w[:, ::-1] != 0, axis=1)
        ends[~(w != 0).any(axis=1)] = 0

        def path_value(th: Tensor, xp: Tensor, ap: Tensor, wp: Tensor) -> Tensor:
            return (wp * self.head.log_prob(self.head_params(th, xp), ap)).sum()

        path_grad = grad(path_value)
        out = torch.zeros(N, self.n_params, dtype=self._torch_dtype)
        with torch.no_grad():
            for i in np.flatnonzero(ends):
                L = int(ends[i])
                if isinstance(self.module, MLP):  # Jᵀ(w ⊙ ∂log π/∂h) through the layer-by-layer backward product
                    lin = _HeadLinearization(self, theta_t, rows[i, :L])
                    out[i] = lin.vjp(w_t[i, :L, None] * self.head.score(lin.value, acts[i, :L]))
                else:
                    with torch.enable_grad():
                        out[i] = path_grad(theta_t, rows[i, :L], acts[i, :L], w_t[i, :L])
        return out.double().numpy()

    # metrics
    def linearize(self, theta: ArrayLike, x: ArrayLike) -> _HeadLinearization:
        """h(θ, ·) on rows x (M, n_features), linearized at θ (Jv and Jᵀu)."""
        rows, _ = self._rows(x)
        return _HeadLinearization(self, self._theta(theta), rows)

    def fisher_metric(self, theta: ArrayLike, x: ArrayLike, weights: ArrayLike) -> GaussNewtonMetric:
        """Σ_i w_i F(x_i) = Σ_i w_i J_iᵀ F_h J_i, matrix-free (module docstring); rows of weight 0 are dropped."""
        phi, w = self._weighted_rows(x, weights)
        keep = w > 0
        return GaussNewtonMetric(self, self.linearize(theta, phi[keep]), self._tensor(w[keep]))

    def path_metric(self, theta: ArrayLike, x: ArrayLike, a: ArrayLike, weights: ArrayLike,
                    scale: float = 1.0) -> PathMetric:
        """Algorithm 1's scale·ZᵀZ/N with z_i = Σ_t weights[i,t] ∇log π(a_{i,t}|x_{i,t}) (paths (N, T, …)),
        matrix-free."""
        phi = self._features(x)
        w = check_path_weights(phi.shape, weights)
        theta_t, rows, acts, _ = self._steps(theta, x, a)
        lin = _HeadLinearization(self, theta_t, rows)
        with torch.no_grad():
            dlogp = self.head.score(lin.value, acts)
        rows_of = lambda: self.path_score_sums(theta, x, a, w)  # noqa: E731  (the explicit Z, for the dual solve)
        return PathMetric(lin, dlogp, self._tensor(w), scale, rows_of)

    def fisher_rows(self, theta: ArrayLike, x: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        raise ValueError("metric: a neural policy's per-step metric is matrix-free and has no per-path statistic; "
                         "gather 'paths', or use metric 'algorithm1'")

    def spec(self) -> dict[str, Any]:
        """What rebuilds this policy (for an :class:`MLP` module; other modules are the user's to rebuild)."""
        module: dict[str, Any] = ({"kind": "mlp", "hidden": list(self.module.hidden),
                                   "activation": self.module.activation} if isinstance(self.module, MLP)
                                  else {"kind": type(self.module).__name__})
        return {"module": module, **self.head.spec(), "n_features": self._k, "dtype": self.dtype,
                "n_params": self.n_params}

    def __repr__(self) -> str:
        return f"TorchPolicy({self.spec()})"


class FirstLayerCoordinates:
    """θ = Aθ̃ between an MLP's weights θ on inputs x and its weights θ̃ on the standardised inputs (x − m)/s
    (:class:`covariant.metric.LinearCoordinates`): the first layer W = W̃·diag(1/s), b = b̃ − W̃(m/s), so that
    W̃(x − m)/s + b̃ = Wx + b for every x; every other parameter is its own coordinate. A is linear in θ̃ (no
    offset), so it maps weights and steps alike. In θ̃ a damping δ‖Δθ̃‖² penalises, on the first layer,
    ‖ΔW̃‖² + ‖Δb̃‖² = ‖ΔW·diag(s)‖² + ‖ΔW·m + Δb‖², the expected squared change of its pre-activations over inputs
    of mean m and diagonal covariance diag(s²), in place of the raw ‖ΔW‖² + ‖Δb‖²
    (:class:`~covariant.metric.PulledBackMetric`)."""

    def __init__(self, n_params: int, weight_offset: int, bias_offset: int, weight_shape: tuple[int, ...],
                 mean: ArrayLike, std: ArrayLike) -> None:
        rows, cols = (int(d) for d in weight_shape)
        m, s = np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)
        if m.shape != (cols,) or not np.all(np.isfinite(m)):
            raise ValueError(f"mean: expected {cols} finite numbers, got shape {m.shape}")
        if s.shape != (cols,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError(f"std: expected {cols} finite numbers > 0, got shape {s.shape}")
        self._n, self.mean, self.std = int(n_params), m.copy(), s.copy()
        self._w = slice(weight_offset, weight_offset + rows * cols)
        self._b = slice(bias_offset, bias_offset + rows)
        self._shape = (rows, cols)

    @property
    def dim(self) -> int:
        return self._n

    def _split(self, v: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        v = np.array(v, dtype=np.float64)
        if v.shape != (self._n,):
            raise ValueError(f"v: expected shape ({self._n},), got {v.shape}")
        return v, v[self._w].reshape(self._shape).copy(), v[self._b].copy()

    def forward(self, v: ArrayLike) -> NDArray[np.float64]:
        out, W, b = self._split(v)
        out[self._w] = (W / self.std).ravel()
        out[self._b] = b - W @ (self.mean / self.std)
        return out

    def adjoint(self, g: ArrayLike) -> NDArray[np.float64]:
        out, gW, gb = self._split(g)
        out[self._w] = (gW / self.std - np.outer(gb, self.mean / self.std)).ravel()
        return out

    def inverse(self, v: ArrayLike) -> NDArray[np.float64]:
        out, W, b = self._split(v)
        out[self._w] = (W * self.std).ravel()
        out[self._b] = b + W @ self.mean
        return out

    def __repr__(self) -> str:
        return f"FirstLayerCoordinates(dim={self._n}, inputs={self._shape[1]})"


# --- Matrix-free metrics ---------------------------------------------------------------------------------------

class _LinearizedMetric(ProductMetric):
    """Shared parts: numpy in and out (the dense form and the exact solve are :class:`ProductMetric`'s)."""

    matrix_free = True
    _n: int
    _dtype: torch.dtype

    @property
    def dim(self) -> int:
        return self._n

    def _product(self, v: Tensor) -> Tensor:
        raise NotImplementedError

    def matvec(self, v: ArrayLike) -> NDArray[np.float64]:
        v = self._check_vector(v, "v")
        with torch.no_grad():
            return self._product(torch.as_tensor(v).to(self._dtype)).double().numpy()



class GaussNewtonMetric(_LinearizedMetric):
    """G = Σ_t w_t J_tᵀ F_h(x_t) J_t (the per-step metric of §4, Theorems 1–2), with Gv = Jᵀ(w ⊙ F_h(Jv))."""

    def __init__(self, policy: TorchPolicy, lin: _HeadLinearization, weights: Tensor) -> None:
        self._policy, self._lin, self._w = policy, lin, weights
        self._n, self._dtype = policy.n_params, policy._torch_dtype
        self._head_fisher = policy.head.fisher_product(lin.value, weights)

    def _product(self, v: Tensor) -> Tensor:
        return self._lin.vjp(self._head_fisher(self._lin.jvp(v)))

    def scaled(self, factor: float) -> GaussNewtonMetric:
        return GaussNewtonMetric(self._policy, self._lin, self._w * factor)

    def __repr__(self) -> str:
        return f"GaussNewtonMetric(dim={self.dim}, rows={self._w.shape[0]})"


class PathMetric(_LinearizedMetric, RowsMetric):
    """G = scale·ZᵀZ/N (Algorithm 1), Gv = scale·Zᵀ(Zv)/N with Zv and Zᵀu from one forward-mode and one backward
    product over the batch (module docstring). Its exact minimum-norm solve (:meth:`solve`) is the N×N dual problem of
    :meth:`covariant.metric.ScoreMatrixMetric.solve` on the explicit rows, with no CG truncation."""

    def __init__(self, lin: _HeadLinearization, dlogp: Tensor, weights: Tensor, scale: float,
                 rows: Callable[[], NDArray[np.float64]]) -> None:
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale: must be a finite number > 0, got {scale}")
        # the explicit rows are built once, on first use, and shared with the scaled copies (read-only)
        self._lin, self._dlogp, self._c, self.scale = lin, dlogp, weights, float(scale)
        self._rows = functools.cache(rows)
        self._n = lin._n_net + lin._extra
        self._dtype = dlogp.dtype
        self.n_samples = int(weights.shape[0])

    def _Z(self, v: Tensor) -> Tensor:
        return (self._c * (self._dlogp * self._lin.jvp(v)).sum(-1).view(self._c.shape)).sum(1)

    def _Zt(self, u: Tensor) -> Tensor:
        return self._lin.vjp((self._c * u[:, None]).reshape(-1, 1) * self._dlogp)

    def _product(self, v: Tensor) -> Tensor:
        return self._Zt(self._Z(v)) * (self.scale / self.n_samples)

    def score_matrix(self) -> ScoreMatrixMetric:
        """The same metric with its rows Z made explicit (N per-path gradients)."""
        return ScoreMatrixMetric(self._rows(), self.scale)

    def solve(self, g: ArrayLike, damping: float = 0.0, rtol: float = DEFAULT_RTOL) -> NDArray[np.float64]:
        return self.score_matrix().solve(self._check_vector(g, "gradient"), damping=damping, rtol=rtol)

    def scaled(self, factor: float) -> PathMetric:
        return PathMetric(self._lin, self._dlogp, self._c, self.scale * factor, self._rows)

    def __repr__(self) -> str:
        return f"PathMetric(samples={self.n_samples}, dim={self.dim}, scale={self.scale:g})"


def kl_hessian_operator(policy: TorchPolicy, theta: ArrayLike, x: ArrayLike,
                        weights: ArrayLike) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """v ↦ ∇²_θ' Σ_i w_i KL(π_θ(·|x_i) ‖ π_θ'(·|x_i)) |_{θ'=θ} v by double backpropagation: the first gradient is
    taken once with its graph kept, each product is one more backward pass (the KL-Hessian product of TRPO
    implementations; §3: this Hessian is the metric). The reference for :class:`GaussNewtonMetric`."""
    phi, w = policy._weighted_rows(x, weights)
    rows, w_t = policy._rows(phi)[0], policy._tensor(w)
    theta_t = policy._theta(theta)
    with torch.no_grad():
        h0 = policy.head_params(theta_t, rows)
    var = theta_t.clone().requires_grad_(True)
    kl = (w_t * policy.head.kl(h0, policy.head_params(var, rows))).sum()
    (g,) = torch.autograd.grad(kl, var, create_graph=True)

    def product(v: NDArray[np.float64]) -> NDArray[np.float64]:
        (hv,) = torch.autograd.grad(g @ policy._tensor(v), var, retain_graph=True)
        return hv.double().numpy()

    return product


# --- Settings, saving and loading --------------------------------------------------------------------------------

def make_mlp_policy(n_features: int, discrete: bool, n_actions: int, hidden: Sequence[int], activation: str = "tanh",
                    learn_std: bool = True, init_log_std: float = 0.0, seed: int = 0,
                    dtype: str = "float64") -> tuple[TorchPolicy, NDArray[np.float64]]:
    """An :class:`MLP` policy with a categorical head (``discrete``) over ``n_actions`` actions or a Gaussian head of
    that dimension, and its θ₀ from :func:`init_mlp` with a torch generator seeded by ``seed``."""
    head: Head = CategoricalHead(n_actions) if discrete else GaussianHead(n_actions, learn_std, init_log_std)
    mlp = MLP(n_features, hidden, head.n_outputs, activation)
    init_mlp(mlp, torch.Generator().manual_seed(int(seed)))
    policy = TorchPolicy(mlp, head, n_features, dtype)
    return policy, policy.initial_theta()


POLICY_FORMAT = "covariant-torch-policy"


def save_policy(directory: str | Path, policy: TorchPolicy, theta: ArrayLike) -> dict[str, Path]:
    """Write ``policy.npz`` (θ as the module's named parameters, ``numpy.savez``) and ``policy.json`` (what rebuilds
    the policy, the array file's SHA-256) into ``directory``, atomically and without pickle."""
    from covariant.io import atomic_write, atomic_write_json, ensure_output_dir
    folder = ensure_output_dir(directory)
    named = policy.named_arrays(theta)
    buffer = io.BytesIO()
    np.savez(buffer, **named)
    blob = buffer.getvalue()
    arrays = atomic_write(folder / "policy.npz", lambda f: f.write(blob))
    doc = {"format": POLICY_FORMAT, "version": 1, **policy.spec(), "arrays": "policy.npz",
           "sha256": hashlib.sha256(blob).hexdigest(), "names": list(named)}
    return {"policy": atomic_write_json(folder / "policy.json", doc), "policy_arrays": arrays}


def _read_saved(path: str | Path) -> tuple[Path, dict[str, Any], dict[str, NDArray[np.float64]]]:
    """The ``policy.json`` of a :func:`save_policy` folder (or the file itself), its document and its named arrays,
    their SHA-256 checked; a ValueError naming the file otherwise."""
    from covariant.io import read_json
    p = Path(path)
    p = p / "policy.json" if p.is_dir() else p
    doc = read_json(p, "policy")
    if not isinstance(doc, dict) or doc.get("format") != POLICY_FORMAT:
        raise ValueError(f"policy: '{p}' is not a {POLICY_FORMAT} file")
    try:
        blob = (p.parent / str(doc["arrays"])).read_bytes()
        if hashlib.sha256(blob).hexdigest() != doc["sha256"]:
            raise ValueError(f"policy: '{p.parent / doc['arrays']}' does not match its SHA-256 in '{p}'")
        with np.load(io.BytesIO(blob), allow_pickle=False) as arrays:
            named = {name: np.asarray(arrays[name], dtype=np.float64) for name in doc["names"]}
    except (KeyError, TypeError, OSError) as exc:
        raise ValueError(f"policy: '{p}' is incomplete or unreadable ({type(exc).__name__}: {exc})") from None
    return p, doc, named


def _theta_of(policy: TorchPolicy, named: dict[str, NDArray[np.float64]], p: Path) -> NDArray[np.float64]:
    """θ in ``policy``'s layout from the saved arrays (module parameters by name, then the head's log σ); a
    ValueError naming the parameter whose shape differs or that is missing."""
    for n, s in zip(policy._names, policy._shapes):
        if n not in named:
            raise ValueError(f"policy: '{n}' is not in '{p}'")
        if named[n].shape != s:
            raise ValueError(f"policy: '{n}' has shape {named[n].shape} in '{p}', the module needs {s}")
    parts = [named[n].reshape(-1) for n in policy._names]
    if policy.head.n_extra:
        if "head.log_std" not in named:
            raise ValueError(f"policy: 'head.log_std' is not in '{p}'")
        parts.append(named["head.log_std"].reshape(-1))
    return check_theta(np.concatenate(parts), policy.n_params)


def load_policy(path: str | Path, module: torch.nn.Module | None = None) -> tuple[TorchPolicy, NDArray[np.float64]]:
    """The policy and θ saved by :func:`save_policy` in ``path`` (a folder or its ``policy.json``). An MLP is rebuilt
    from the file; any other module must be given as ``module`` (same parameter names and shapes)."""
    p, doc, named = _read_saved(path)
    try:
        head: Head = (CategoricalHead(doc["n_actions"]) if doc["head"] == "categorical" else
                      GaussianHead(doc["action_dim"], doc["learn_std"], doc["init_log_std"]))
        spec = doc["module"]
        if module is None:
            if spec.get("kind") != "mlp":
                raise ValueError(f"policy: '{p}' holds a {spec.get('kind')} module; pass module= to rebuild it")
            module = MLP(doc["n_features"], spec["hidden"], head.n_outputs, spec["activation"])
        policy = TorchPolicy(module, head, doc["n_features"], doc["dtype"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"policy: '{p}' is incomplete or unreadable ({type(exc).__name__}: {exc})") from None
    return policy, _theta_of(policy, named, p)


def load_theta(path: str | Path, policy: TorchPolicy) -> NDArray[np.float64]:
    """θ saved by :func:`save_policy` in ``path``, for a ``policy`` already built (an agent's own, from its
    settings): the file's arrays checked against its parameters' names and shapes, no module rebuilt."""
    p, _, named = _read_saved(path)
    return _theta_of(policy, named, p)
