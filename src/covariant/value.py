"""A learned state-value baseline: V(o, t) by a PyTorch network, fitted on each batch and used on the next.

GPOMDP with ``baseline = value`` weights each step by its GAE(λ) advantage (Schulman et al. 2016, eq. 16;
:func:`covariant.estimators.gae_weights`). Beside the cross-fitted linear V of the feature baseline (``value-function
= linear``), ``value-function = mlp:H1,H2,...`` learns V with a network, as TRPO and PPO implementations do:

1. iteration k predicts V on its batch with the weights fitted on batches 0 … k−1, so V does not depend on batch k's
   actions and the gradient stays unbiased at λ = 1 (a baseline that is a function of the state alone: §5's compatible
   critic argument, Sutton et al. 2000);
2. the estimate is formed with those advantages A;
3. the weights are then fitted to batch k's λ-returns V + A (the TD(λ) targets of GAE, Schulman et al. 2016 §5) by
   ``epochs`` passes of Adam (torch's fused Adam; the gradients by backpropagation written out for the MLP) over
   minibatches, in an order drawn from the stream (seed, (k, VALUE_FIT)).

The network's input is the observation row and t/T, a path's time step t over the episode cap T (``time_scale``: the
pipeline passes the sampler's horizon, the environment's time limit). Episodes cut at a time limit have values that
depend on the time left (Pardo et al. 2018); scaled by T the input lies in [0, 1) whatever the limit, as the
observations roughly do. (Until 2026-12-17 it was t/100, which reaches 10 late in a 1000-step MuJoCo episode and
saturates the first tanh layer there; benchmarks/HISTORY.md.) With ``truncation = bootstrap`` a path cut at the
limit continues by β·V of its final observation (:func:`covariant.estimators.gae_weights`), the value no longer
depends on the time left, and the input is the observation alone (``time_scale=None``). Its output is normalised:
V = μ + σ·f(x). Before each fit μ and σ become the targets' mean and standard deviation and the last layer is
rescaled so that V does not change (PopArt, van Hasselt et al. 2016), so returns of any scale are fitted at the
same learning rate.

Two choices bring the fit to TRPO's critic (sb3-contrib's, and the original's): ``targets = "raw"`` fits the
λ-returns as they are (μ = 0 and σ = 1 throughout, no PopArt), and ``adam = "keep"`` keeps one Adam for the run, its
moment estimates and step count carried from each fit to the next, where the default (``"reset"``) starts a fresh
Adam each fit, whose first steps, with both moments estimated from a single minibatch, move every weight by about
the learning rate whatever its gradient (Kingma & Ba 2015, §3: the effective step is bounded by the rate, and
reaches it when the gradient is steady).

With ``inputs = "normalised"`` the observation entries reach the network standardised, z = clip((o − m)/s, ±10),
m and s² the mean and variance of every observation row fitted so far (merged batch by batch: Chan, Golub & LeVeque
1979), updated before each fit; after the first fit the first layer is rescaled with them, W' = W·diag(s'/s) and
b' = b + W(m' − m)/s, so that V does not change where no entry is clipped (the input side of PopArt's output
rescaling). The policy's natural step does not need this: an affine change of its inputs is a reparameterisation of
its first layer, under which the undamped step is invariant (§2.4); V is fitted by Adam, which is not invariant to
it (sb3's VecNormalize standardises the observations for both). The default, ``"raw"``, passes the observations as
they are.

The weights and (μ, σ), the input statistics, and with ``adam = "keep"`` Adam's moments and step count, are the
run's only state beyond θ and the iteration; :meth:`NetworkValue.state_arrays` gives them to checkpoints (:mod:`covariant.checkpoint`), so a
resumed run ends bit-identical to an unbroken one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from covariant.config import parse_model_spec

__all__ = ["ADAM_STATES", "INPUT_VARIANCE_FLOOR", "TIME_SCALE", "VALUE_INPUTS", "VALUE_TARGETS", "NetworkValue",
           "explained_variance", "input_rescale", "merge_moments", "moments_scale", "parse_value_function",
           "popart_rescale"]

TIME_SCALE = 100.0
"""The default time scale of V's input t / time_scale when no horizon is given (that of the linear feature baseline,
:func:`covariant.estimators.value_features`); the pipeline gives the episode cap (module docstring)."""

_SIGMA_FLOOR = 1e-6
VALUE_TARGETS = ("popart", "raw")
"""How V's targets are scaled for the fit: PopArt-normalised (the default), or as they are (TRPO's critic)."""
ADAM_STATES = ("reset", "keep")
"""Whether each fit starts a fresh Adam (the default) or continues the run's one (TRPO's critic)."""
VALUE_INPUTS = ("raw", "normalised")
"""Whether V's network takes the observations as they are (the default) or standardised by their running moments."""
_INPUT_CLIP = 10.0
"""The bound on a standardised input entry (that of sb3's VecNormalize)."""
INPUT_VARIANCE_FLOOR = 1e-8
"""Added to each input entry's variance before its square root, so that a constant entry divides by 1e-4."""


def parse_value_function(spec: str) -> tuple[str, tuple[int, ...]]:
    """``linear`` → ("linear", ()); ``mlp:64,64`` → ("mlp", (64, 64)); anything else a ValueError naming
    ``value-function``."""
    return parse_model_spec(spec, "value-function")


def explained_variance(prediction: NDArray[np.float64], target: NDArray[np.float64]) -> float | None:
    """1 − Var(target − prediction) / Var(target): 1 for a perfect V, 0 for a constant, negative for worse; None
    when the targets do not vary."""
    var = float(np.var(target))
    if not var > 0.0:
        return None
    return 1.0 - float(np.var(target - prediction)) / var


def popart_rescale(weight: NDArray[np.float64], bias: NDArray[np.float64], old: tuple[float, float],
                   new: tuple[float, float]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The last layer (W, b) that keeps μ + σ(Wh + b) unchanged when (μ, σ) = ``old`` becomes ``new`` (van Hasselt
    et al. 2016, "Learning values across many orders of magnitude", eq. 8): W' = (σ/σ')W, b' = (σb + μ − μ')/σ'."""
    (mu, sigma), (mu_new, sigma_new) = old, new
    return weight * (sigma / sigma_new), (sigma * bias + mu - mu_new) / sigma_new


def merge_moments(count: int, mean: NDArray[np.float64], m2: NDArray[np.float64],
                  rows: NDArray[np.float64]) -> tuple[int, NDArray[np.float64], NDArray[np.float64]]:
    """The count, mean and sum of squared deviations (per column) of the rows seen so far and ``rows`` (M, k)
    together, from those of the rows seen so far: the pairwise update of Chan, Golub & LeVeque (1979), exact in
    exact arithmetic and stable in floating point; the variance is ``m2 / count``."""
    n = int(rows.shape[0])
    if n == 0:
        return count, mean, m2
    batch_mean = rows.mean(axis=0)
    batch_m2 = ((rows - batch_mean) ** 2).sum(axis=0)
    total = count + n
    delta = batch_mean - mean
    return total, mean + delta * (n / total), m2 + batch_m2 + delta ** 2 * (count * n / total)


def moments_scale(count: int, mean: NDArray[np.float64],
                  m2: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(m, s) that inputs with these moments (count >= 1, :func:`merge_moments`) are standardised by: the mean and
    √(variance + :data:`INPUT_VARIANCE_FLOOR`), so that a constant entry divides by 1e-4."""
    return mean, np.sqrt(m2 / count + INPUT_VARIANCE_FLOOR)


def input_rescale(weight: NDArray[np.float64], bias: NDArray[np.float64],
                  old: tuple[NDArray[np.float64], NDArray[np.float64]],
                  new: tuple[NDArray[np.float64], NDArray[np.float64]]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The first layer (W, b) on inputs standardised by ``new`` = (m', s') that computes what (``weight``,
    ``bias``) computed on inputs standardised by ``old`` = (m, s): W·(x − m)/s + b = W'·(x − m')/s' + b' for every x
    with W' = W·diag(s'/s) and b' = b + W·(m' − m)/s (module docstring). Columns beyond len(m) (the time input)
    are left as they are."""
    (m, s), (m2, s2) = old, new
    k = m.size
    w = weight.copy()
    w[:, :k] = weight[:, :k] * (s2 / s)[None, :]
    return w, bias + weight[:, :k] @ ((m2 - m) / s)


class NetworkValue:
    """V(o, t) = μ + σ·f([o, t/time_scale]) with f an MLP (module docstring). ``n_inputs`` is the width of the
    observation rows; ``time_scale`` the episode cap T (:data:`TIME_SCALE` by default), or None for V(o) = μ + σ·f(o)
    without a time input (``truncation = bootstrap``: with the cut paths continued past the time limit the value
    is a function of the state alone); the weights are initialised orthogonally (output gain 1) from a torch
    generator seeded by ``seed``. ``dtype`` ("float64" or "float32") is the type the network computes and is fitted
    in; its inputs, predictions, (μ, σ) and :meth:`state_arrays` are float64 either way. ``targets`` (one of
    :data:`VALUE_TARGETS`), ``adam`` (one of :data:`ADAM_STATES`) and ``inputs`` (one of :data:`VALUE_INPUTS`): the
    module docstring."""

    def __init__(self, n_inputs: int, hidden: Sequence[int], activation: str = "tanh", epochs: int = 10,
                 learning_rate: float = 1e-3, minibatch: int = 128, seed: int = 0,
                 time_scale: float | None = TIME_SCALE, dtype: str = "float64", targets: str = "popart",
                 adam: str = "reset", inputs: str = "raw") -> None:
        import torch

        from covariant.policies.neural import DTYPES, MLP, init_mlp
        if dtype not in DTYPES:
            raise ValueError(f"network-dtype: must be one of {', '.join(DTYPES)}, got {dtype!r}")
        if targets not in VALUE_TARGETS:
            raise ValueError(f"value-targets: must be one of {', '.join(VALUE_TARGETS)}, got {targets!r}")
        if adam not in ADAM_STATES:
            raise ValueError(f"value-adam: must be one of {', '.join(ADAM_STATES)}, got {adam!r}")
        if inputs not in VALUE_INPUTS:
            raise ValueError(f"value-inputs: must be one of {', '.join(VALUE_INPUTS)}, got {inputs!r}")
        self.targets, self.adam, self.inputs = targets, adam, inputs
        for name, value, low in (("value-epochs", epochs, 0), ("value-minibatch", minibatch, 1),
                                 ("n_inputs", n_inputs, 1)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
        for name, value in (("value-lr", learning_rate), ("time_scale", time_scale)):
            if value is None and name == "time_scale":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
        self.n_inputs, self.hidden, self.activation = int(n_inputs), tuple(int(h) for h in hidden), activation
        self.epochs, self.learning_rate, self.minibatch = int(epochs), float(learning_rate), int(minibatch)
        self.time_scale = None if time_scale is None else float(time_scale)
        self._torch, self.dtype = torch, dtype
        self._np_dtype = np.float64 if dtype == "float64" else np.float32
        self.net = MLP(self.n_inputs + (self.time_scale is not None), self.hidden, 1, activation).to(torch.float64)
        init_mlp(self.net, torch.Generator().manual_seed(int(seed)), output_gain=1.0)
        self.net.to(DTYPES[dtype])  # initialised in float64, so both types start from the same (rounded) weights
        self.mu, self.sigma = 0.0, 1.0
        # inputs = "normalised": the rows fitted so far, their per-entry mean and sum of squared deviations
        self._input_moments = (0, np.zeros(self.n_inputs), np.zeros(self.n_inputs))
        size = sum(p.numel() for p in self.net.parameters())
        # adam = "keep": Adam's first and second moment estimates (flat, in the parameters' order) and its step count
        self._moments = (np.zeros(size), np.zeros(size), 0)

    # --- state ----------------------------------------------------------------------------------------------------

    def state_arrays(self) -> dict[str, NDArray[np.float64]]:
        """The weights (flat, in the module's parameter order) and (μ, σ): what a checkpoint keeps."""
        flat = np.concatenate([p.detach().double().numpy().ravel() for p in self.net.parameters()])
        arrays = {"weights": flat, "normalisation": np.array([self.mu, self.sigma])}
        if self.inputs == "normalised":
            count, mean, m2 = self._input_moments
            arrays["input_moments"] = np.concatenate([[float(count)], mean, m2])
        if self.adam == "keep":
            first, second, steps = self._moments
            arrays.update(adam_moments=np.stack([first, second]), adam_steps=np.array([float(steps)]))
        return arrays

    def load_state_arrays(self, arrays: dict[str, NDArray[np.float64]]) -> None:
        """Restore :meth:`state_arrays`; a ValueError naming the array if a size or value is wrong."""
        params = list(self.net.parameters())
        size = sum(p.numel() for p in params)
        flat, norm = np.asarray(arrays.get("weights")), np.asarray(arrays.get("normalisation"))
        if flat.shape != (size,) or not np.all(np.isfinite(flat)):
            raise ValueError(f"value weights: expected {size} finite values for V's network, got shape {flat.shape}")
        if norm.shape != (2,) or not np.all(np.isfinite(norm)) or not norm[1] > 0:
            raise ValueError("value normalisation: expected (μ, σ) with σ > 0")
        if self.inputs == "normalised":
            k = self.n_inputs
            inputs = np.asarray(arrays.get("input_moments"))
            if inputs.shape != (1 + 2 * k,) or not np.all(np.isfinite(inputs)) or not float(inputs[0]).is_integer() \
                    or inputs[0] < 0 or np.any(inputs[1 + k:] < 0):
                raise ValueError(f"value input_moments: expected the count, {k} means and {k} sums of squared "
                                 f"deviations of V's inputs (value-inputs normalised), got shape {inputs.shape}")
        if self.adam == "keep":
            moments, steps = np.asarray(arrays.get("adam_moments")), np.asarray(arrays.get("adam_steps"))
            if moments.shape != (2, size) or not np.all(np.isfinite(moments)) or np.any(moments[1] < 0):
                raise ValueError(f"value adam_moments: expected Adam's two moment estimates of {size} finite values "
                                 f"(value-adam keep), got shape {moments.shape}")
            if steps.shape != (1,) or not (steps[0] >= 0 and float(steps[0]).is_integer()):
                raise ValueError("value adam_steps: expected Adam's step count, one integer >= 0 (value-adam keep)")
        with self._torch.no_grad():
            offset = 0
            for p in params:
                p.copy_(self._torch.from_numpy(flat[offset:offset + p.numel()].reshape(p.shape).copy()))
                offset += p.numel()
        self.mu, self.sigma = float(norm[0]), float(norm[1])
        if self.inputs == "normalised":
            self._input_moments = (int(inputs[0]), inputs[1:1 + k].copy(), inputs[1 + k:].copy())
        if self.adam == "keep":
            self._moments = (moments[0].copy(), moments[1].copy(), int(steps[0]))

    # --- prediction and fit ---------------------------------------------------------------------------------------

    def _rows(self, observations: NDArray[Any], mask: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[Any]]:
        """The visited steps' feature rows (M, k) as they are, and their time steps t (M,)."""
        phi = np.asarray(observations)
        if phi.dtype.kind != "f" or phi.ndim != 3 or phi.shape[2] != self.n_inputs:
            raise ValueError(f"value-function: V's network takes (N, T, {self.n_inputs}) feature observations, got "
                             f"{phi.dtype} observations of shape {phi.shape}")
        return phi.astype(np.float64)[mask], np.nonzero(mask)[1]

    def _inputs(self, observations: NDArray[Any], mask: NDArray[np.bool_]) -> NDArray[np.float64]:
        return self._with_time(*self._rows(observations, mask))

    def input_scale(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(m, s): the mean and standard deviation V's inputs are standardised by (module docstring); (0, 1) with
        ``inputs = "raw"`` or before the first fit."""
        count, mean, m2 = self._input_moments
        if self.inputs == "raw" or count == 0:
            return np.zeros(self.n_inputs), np.ones(self.n_inputs)
        return moments_scale(count, mean, m2)

    def _with_time(self, rows: NDArray[np.float64], steps: NDArray[Any]) -> NDArray[np.float64]:
        """V's network inputs: the feature rows (M, k) (standardised with ``inputs = "normalised"``), and t/T beside
        them unless V has no time input."""
        if self.inputs == "normalised":
            m, s = self.input_scale()
            rows = np.clip((rows - m) / s, -_INPUT_CLIP, _INPUT_CLIP)
        if self.time_scale is None:
            return rows
        return np.concatenate([rows, (np.asarray(steps) / self.time_scale)[:, None]], axis=1)

    def _raw(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        with self._torch.no_grad():
            return self.net(self._torch.from_numpy(x.astype(self._np_dtype, copy=False))).double().numpy()[:, 0]

    def loss_gradient(self, x: Any, y: Any) -> list[Any]:
        """∇ of the mean squared error mean_i (f(x_i) − y_i)² over the network's parameters (in their order): the
        backward product Jᵀu of the MLP's linearization (:meth:`covariant.policies.neural.MLP.linearization`, as the
        policy's metric products) with u = 2(f(x) − y)/n; the tests check it against autograd."""
        params = dict(self.net.named_parameters())
        flat = self._flat_loss_gradient(params, x, y)
        return [g.view(p.shape) for g, p in zip(self._torch.split(flat, [p.numel() for p in params.values()]),
                                                 params.values())]

    def _flat_loss_gradient(self, params: dict[str, Any], x: Any, y: Any) -> Any:
        """:meth:`loss_gradient` at ``params`` (by name), as one flat vector in the parameters' order."""
        lin = self.net.linearization(params, x)
        return lin.vjp((2.0 / x.shape[0]) * (lin.value - y[:, None]))

    def predict(self, observations: NDArray[Any], mask: NDArray[np.bool_]) -> NDArray[np.float64]:
        """V (N, T) on the visited steps, 0 on padding."""
        out = np.zeros(mask.shape)
        out[mask] = self.mu + self.sigma * self._raw(self._inputs(observations, mask))
        return out

    def predict_rows(self, rows: NDArray[Any], steps: NDArray[np.int64]) -> NDArray[np.float64]:
        """V (M,) at single feature rows (M, k) reached at time steps ``steps`` (M,): the final observations of
        cut paths, where ``truncation = bootstrap`` reads V (:func:`covariant.estimators.final_values`)."""
        x = np.asarray(rows, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_inputs:
            raise ValueError(f"value-function: V's network takes (M, {self.n_inputs}) feature rows, got shape "
                             f"{x.shape}")
        return self.mu + self.sigma * self._raw(self._with_time(x, steps))

    def _update_input_scale(self, rows: NDArray[np.float64]) -> None:
        """Merge ``rows`` into the input moments and rescale the first layer so that V does not change (module
        docstring). At the first fit the initial weights are kept as they are, for standardised inputs: the
        initialisation's scale is meant for inputs of unit scale, and V has not been fitted to anything yet."""
        torch = self._torch
        old, fitted = self.input_scale(), self._input_moments[0] > 0
        self._input_moments = merge_moments(*self._input_moments, rows)
        if not fitted:
            return
        first = self.net.layers[0]
        with torch.no_grad():
            w, b = input_rescale(first.weight.double().numpy(), first.bias.double().numpy(), old, self.input_scale())
            first.weight.copy_(torch.from_numpy(w))
            first.bias.copy_(torch.from_numpy(b))

    def fit(self, observations: NDArray[Any], targets: NDArray[np.float64], mask: NDArray[np.bool_],
            rng: np.random.Generator) -> dict[str, float | None]:
        """Fit V to ``targets`` (N, T) on the visited steps: the input moments' update (``inputs = "normalised"``),
        PopArt renormalisation, then ``epochs`` passes of Adam
        over minibatches in orders drawn from ``rng``. Returns the figures of the fit: the mean squared error after
        it (``value_loss``, in the targets' units)."""
        torch = self._torch
        y = np.asarray(targets, dtype=np.float64)[mask]
        if y.size == 0:
            return {"value_loss": None}
        if not np.all(np.isfinite(y)):
            raise ValueError("value-function: the λ-return targets are not finite")
        rows, steps = self._rows(observations, mask)
        if self.inputs == "normalised":
            self._update_input_scale(rows)
        x = self._with_time(rows, steps)
        if self.targets == "popart":
            new = (float(y.mean()), max(float(y.std()), _SIGMA_FLOOR))
            last = self.net.layers[-1]
            with torch.no_grad():
                w, b = popart_rescale(last.weight.double().numpy(), last.bias.double().numpy(), (self.mu, self.sigma),
                                      new)
                last.weight.copy_(torch.from_numpy(w))  # copy_ casts to the network's dtype
                last.bias.copy_(torch.from_numpy(b))
            self.mu, self.sigma = new
        xt = torch.from_numpy(x.astype(self._np_dtype, copy=False))
        yt = torch.from_numpy(((y - self.mu) / self.sigma).astype(self._np_dtype, copy=False))
        # One flat parameter vector with the layers as views into it: the backward product writes its gradient in
        # that layout (loss_gradient's), and Adam steps one tensor instead of one per layer (the same arithmetic
        # element by element, at a quarter of the per-step overhead on a 64-64 network).
        named = dict(self.net.named_parameters())
        flat = torch.cat([p.detach().reshape(-1) for p in named.values()])
        views, offset = {}, 0
        for name, p in named.items():
            views[name] = flat[offset:offset + p.numel()].view(p.shape)
            offset += p.numel()
        optimizer = torch.optim.Adam([flat], lr=self.learning_rate, fused=True)
        if self.adam == "keep" and self._moments[2] > 0:  # continue the run's Adam where the last fit left it
            first, second, steps = self._moments
            optimizer.state[flat] = {"step": torch.tensor(float(steps), dtype=torch.float32),
                                     "exp_avg": torch.from_numpy(first.astype(self._np_dtype)),
                                     "exp_avg_sq": torch.from_numpy(second.astype(self._np_dtype))}
        n = y.size
        with torch.no_grad():
            for _ in range(self.epochs):
                order = torch.from_numpy(rng.permutation(n))
                xs, ys = xt[order], yt[order]  # one gather per pass; the minibatches are slices of it
                for start in range(0, n, self.minibatch):
                    stop = start + self.minibatch
                    flat.grad = self._flat_loss_gradient(views, xs[start:stop], ys[start:stop])
                    optimizer.step()
            for name, p in named.items():
                p.copy_(views[name])
        if self.adam == "keep" and flat in optimizer.state:
            state = optimizer.state[flat]
            self._moments = (state["exp_avg"].double().numpy().copy(), state["exp_avg_sq"].double().numpy().copy(),
                             int(state["step"].item()))
        residual = self.mu + self.sigma * self._raw(x) - y
        return {"value_loss": float(np.mean(residual ** 2))}
