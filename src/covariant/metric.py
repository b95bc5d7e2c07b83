"""Metrics on parameter space and the natural gradient (paper §2.4).

A metric is a symmetric positive semi-definite matrix G. The steepest-ascent direction of J measured in G is
G⁻¹∇J (§2.4, from the Lagrangian of max ∇Jᵀδ subject to δᵀGδ = ε²). Policy metrics are often singular (a
tabular softmax is unchanged by adding a constant to one observation's logits), so the direction of record is the
minimum-norm solution G⁺∇J; damping, (G + εI)⁻¹∇J, is used only when the caller asks for it.

Three representations are provided here:

* :class:`DenseMetric` — an explicit n×n matrix;
* :class:`BlockDiagonalMetric` — equal-size diagonal blocks over contiguous parameter ranges, as produced by a
  tabular policy (Theorems 1–2: Σ_o d(o)F(o) where F(o) only touches the parameters of observation o). Its
  pseudo-inverse is the block-wise pseudo-inverse, so it is solved in O(B·k³) rather than O((B·k)³);
* :class:`KroneckerBlockMetric` — m diagonal blocks that are multiples c_j·C of one (k, k) matrix C, then a
  diagonal: the per-step Fisher of a linear Gaussian policy (block j of its gain is c_j·Σ w φφᵀ, c_j = s₁²/σ_j²).
  One eigen-solve of C serves every block, O(k³) where the dense form costs O((m·k)³), for the same answer;
* :class:`ScoreMatrixMetric` — matrix-free, G = c·SᵀS/N from an (N, n) matrix of per-path score sums S
  (Algorithm 1's mean of z zᵀ), with G v = c·Sᵀ(S v)/N; never forms the n×n matrix unless asked to.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["DEFAULT_RTOL", "BlockDiagonalMetric", "DampedMetric", "DenseMetric", "KroneckerBlockMetric",
           "LinearCoordinates", "MAX_DENSE_DIM", "Metric", "ProductMetric", "PulledBackMetric", "RowsMetric",
           "ScoreMatrixMetric", "natural_gradient", "symmetric_pinv_solve"]

DEFAULT_RTOL = 1e-12
"""Eigenvalues at or below ``rtol`` times the largest are treated as zero by the pseudo-inverse."""


def _check_damping(damping: float) -> None:
    if damping < 0 or not np.isfinite(damping):
        raise ValueError(f"damping: must be a finite number >= 0, got {damping}")


def symmetric_pinv_solve(G: NDArray[np.float64], g: NDArray[np.float64], rtol: float = DEFAULT_RTOL,
                         damping: float = 0.0) -> NDArray[np.float64]:
    """Minimum-norm solution of G x = g for symmetric PSD G, or of (G + damping·I) x = g (§2.4).

    ``G`` may be a stack of matrices (…, k, k) with ``g`` of shape (…, k); each is solved on its own, and the
    zero-eigenvalue threshold ``rtol``·λ_max is relative to each matrix's largest eigenvalue.
    """
    _check_damping(damping)
    G = 0.5 * (G + np.swapaxes(G, -1, -2))
    evals, evecs = np.linalg.eigh(G)
    evals = evals + damping
    top = np.max(np.abs(evals), axis=-1, keepdims=True)
    # Eigenvalues below the smallest normal float carry no precision: they are treated as zero too.
    keep = (evals > rtol * top) & (evals > np.finfo(np.float64).tiny)
    coeffs = np.einsum("...ij,...i->...j", evecs, g)
    scaled = np.zeros_like(coeffs)
    np.divide(coeffs, evals, out=scaled, where=keep)
    return np.einsum("...ij,...j->...i", evecs, scaled)


class Metric(ABC):
    """A symmetric positive semi-definite matrix on parameter space."""

    @property
    @abstractmethod
    def dim(self) -> int:
        """The number of parameters n."""

    @abstractmethod
    def matvec(self, v: ArrayLike) -> NDArray[np.float64]:
        """G v."""

    @abstractmethod
    def to_dense(self) -> NDArray[np.float64]:
        """G as an explicit (n, n) array."""

    @abstractmethod
    def solve(self, g: ArrayLike, damping: float = 0.0, rtol: float = DEFAULT_RTOL) -> NDArray[np.float64]:
        """The minimum-norm solution of G x = g (damping 0), or the solution of (G + damping·I) x = g."""

    @abstractmethod
    def scaled(self, factor: float) -> Metric:
        """factor · G, keeping the representation."""

    def quadratic(self, v: ArrayLike) -> float:
        """vᵀ G v, the squared length of v in this metric."""
        v = np.asarray(v, dtype=np.float64)
        return float(v @ self.matvec(v))

    def congruent(self, jacobian: ArrayLike) -> DenseMetric:
        """Mᵀ G M: the metric pulled back through θ = f(η) with Jacobian M = ∂θ/∂η (covariance, §2.1)."""
        M = np.asarray(jacobian, dtype=np.float64)
        if M.ndim != 2 or M.shape[0] != self.dim:
            raise ValueError(f"jacobian: expected shape ({self.dim}, m), got {M.shape}")
        GM = np.column_stack([self.matvec(M[:, j]) for j in range(M.shape[1])]) if M.shape[1] else M
        return DenseMetric(M.T @ GM)

    def _check_vector(self, v: ArrayLike, name: str) -> NDArray[np.float64]:
        v = np.asarray(v, dtype=np.float64)
        if v.shape != (self.dim,):
            raise ValueError(f"{name}: expected shape ({self.dim},), got {v.shape}")
        return v


class DenseMetric(Metric):
    """A metric held as an explicit symmetric matrix."""

    def __init__(self, matrix: ArrayLike) -> None:
        G = np.array(matrix, dtype=np.float64)
        if G.ndim != 2 or G.shape[0] != G.shape[1]:
            raise ValueError(f"metric: expected a square matrix, got shape {G.shape}")
        if not np.all(np.isfinite(G)):
            raise ValueError("metric: contains non-finite entries")
        self.matrix = 0.5 * (G + G.T)

    @property
    def dim(self) -> int:
        return int(self.matrix.shape[0])

    def matvec(self, v: ArrayLike) -> NDArray[np.float64]:
        return self.matrix @ self._check_vector(v, "v")

    def to_dense(self) -> NDArray[np.float64]:
        return self.matrix.copy()

    def solve(self, g: ArrayLike, damping: float = 0.0, rtol: float = DEFAULT_RTOL) -> NDArray[np.float64]:
        return symmetric_pinv_solve(self.matrix, self._check_vector(g, "gradient"), rtol=rtol, damping=damping)

    def scaled(self, factor: float) -> DenseMetric:
        return DenseMetric(factor * self.matrix)

    def __repr__(self) -> str:
        return f"DenseMetric(dim={self.dim})"


class BlockDiagonalMetric(Metric):
    """A metric made of B equal (k, k) diagonal blocks; block b acts on parameters b·k … b·k + k − 1."""

    def __init__(self, blocks: ArrayLike) -> None:
        blocks = np.array(blocks, dtype=np.float64)
        if blocks.ndim != 3 or blocks.shape[1] != blocks.shape[2]:
            raise ValueError(f"metric blocks: expected shape (B, k, k), got {blocks.shape}")
        if not np.all(np.isfinite(blocks)):
            raise ValueError("metric blocks: contain non-finite entries")
        self.blocks = 0.5 * (blocks + np.swapaxes(blocks, 1, 2))

    @property
    def n_blocks(self) -> int:
        """Number of diagonal blocks B."""
        return int(self.blocks.shape[0])

    @property
    def block_size(self) -> int:
        """Size k of each block."""
        return int(self.blocks.shape[1])

    @property
    def dim(self) -> int:
        return self.n_blocks * self.block_size

    def _split(self, v: NDArray[np.float64]) -> NDArray[np.float64]:
        return v.reshape(self.n_blocks, self.block_size)

    def matvec(self, v: ArrayLike) -> NDArray[np.float64]:
        return np.einsum("bij,bj->bi", self.blocks, self._split(self._check_vector(v, "v"))).reshape(-1)

    def to_dense(self) -> NDArray[np.float64]:
        k = self.block_size
        G = np.zeros((self.dim, self.dim))
        for b in range(self.n_blocks):
            G[b * k:(b + 1) * k, b * k:(b + 1) * k] = self.blocks[b]
        return G

    def solve(self, g: ArrayLike, damping: float = 0.0, rtol: float = DEFAULT_RTOL) -> NDArray[np.float64]:
        """Block-wise minimum-norm solve; the zero threshold is relative to each block's largest eigenvalue."""
        g = self._check_vector(g, "gradient")
        return symmetric_pinv_solve(self.blocks, self._split(g), rtol=rtol, damping=damping).reshape(-1)

    def scaled(self, factor: float) -> BlockDiagonalMetric:
        return BlockDiagonalMetric(factor * self.blocks)

    def __repr__(self) -> str:
        return f"BlockDiagonalMetric(blocks={self.n_blocks}, block_size={self.block_size})"


class KroneckerBlockMetric(Metric):
    """G = diag(c₁C, …, c_mC, diag(t)): m diagonal (k, k) blocks that are non-negative multiples c_j of one
    symmetric PSD matrix C, on parameters j·k … j·k + k − 1, then a diagonal tail t ≥ 0 on the last len(t).

    This is the per-step metric of a linear Gaussian policy (:class:`covariant.policies.gaussian.LinearGaussianPolicy`:
    C = Σ w φφᵀ, c_j = s₁²/σ_j², t = 2 s₂² Σ w), i.e. (diag c ⊗ C) ⊕ diag t. With C = U diag(λ) Uᵀ, its eigenvalues
    are c_jλ_i (eigenvectors e_j ⊗ u_i) and t, so one eigen-solve of C gives G⁺g, or (G + δI)⁻¹g, in O(k³ + m·k²)
    where the dense form's costs O((m·k)³): the same solution, with the zero threshold ``rtol`` relative to the
    largest eigenvalue of the whole G, as :class:`DenseMetric`'s."""

    def __init__(self, shared: ArrayLike, multiples: ArrayLike, tail: ArrayLike = ()) -> None:
        C = np.array(shared, dtype=np.float64)
        c = np.array(multiples, dtype=np.float64).reshape(-1)
        t = np.array(tail, dtype=np.float64).reshape(-1)
        if C.ndim != 2 or C.shape[0] != C.shape[1] or C.shape[0] < 1:
            raise ValueError(f"metric shared block: expected a square (k, k) matrix, got shape {C.shape}")
        if c.size < 1:
            raise ValueError("metric multiples: expected at least one block")
        for name, v in (("shared block", C), ("multiples", c), ("tail", t)):
            if not np.all(np.isfinite(v)):
                raise ValueError(f"metric {name}: contains non-finite entries")
        if np.any(c < 0) or np.any(t < 0):
            raise ValueError("metric multiples and tail: must be >= 0 (a PSD metric)")
        self.shared, self.multiples, self.tail = 0.5 * (C + C.T), c, t

    @property
    def block_size(self) -> int:
        """k, the size of each block."""
        return int(self.shared.shape[0])

    @property
    def n_blocks(self) -> int:
        """m, the number of blocks."""
        return int(self.multiples.size)

    @property
    def dim(self) -> int:
        return self.n_blocks * self.block_size + int(self.tail.size)

    def _split(self, v: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        head = self.n_blocks * self.block_size
        return v[:head].reshape(self.n_blocks, self.block_size), v[head:]

    def matvec(self, v: ArrayLike) -> NDArray[np.float64]:
        blocks, tail = self._split(self._check_vector(v, "v"))
        return np.concatenate([(self.multiples[:, None] * (blocks @ self.shared)).reshape(-1), self.tail * tail])

    def to_dense(self) -> NDArray[np.float64]:
        k, head = self.block_size, self.n_blocks * self.block_size
        G = np.zeros((self.dim, self.dim))
        for j, c in enumerate(self.multiples):
            G[j * k:(j + 1) * k, j * k:(j + 1) * k] = c * self.shared
        idx = np.arange(head, self.dim)
        G[idx, idx] = self.tail
        return G

    def solve(self, g: ArrayLike, damping: float = 0.0, rtol: float = DEFAULT_RTOL) -> NDArray[np.float64]:
        _check_damping(damping)
        blocks, tail = self._split(self._check_vector(g, "gradient"))
        lam, U = np.linalg.eigh(self.shared)
        evals = self.multiples[:, None] * lam[None, :] + damping  # (m, k): block j's eigenvalues
        tail_evals = self.tail + damping
        top = max(float(np.max(np.abs(evals))), float(np.max(np.abs(tail_evals), initial=0.0)))
        tiny = np.finfo(np.float64).tiny
        keep, keep_tail = (evals > rtol * top) & (evals > tiny), (tail_evals > rtol * top) & (tail_evals > tiny)
        coeffs = blocks @ U  # row j: Uᵀ g_j
        scaled = np.zeros_like(coeffs)
        np.divide(coeffs, evals, out=scaled, where=keep)
        x_tail = np.zeros_like(tail)
        np.divide(tail, tail_evals, out=x_tail, where=keep_tail)
        return np.concatenate([(scaled @ U.T).reshape(-1), x_tail])

    def scaled(self, factor: float) -> KroneckerBlockMetric:
        return KroneckerBlockMetric(self.shared, factor * self.multiples, factor * self.tail)

    def __repr__(self) -> str:
        return f"KroneckerBlockMetric(blocks={self.n_blocks}, block_size={self.block_size}, tail={self.tail.size})"


MAX_DENSE_DIM = 20_000
"""The largest n for which a matrix-free metric agrees to build its dense n×n form (3.2 GB at n = 20 000)."""


class ScoreMatrixMetric(Metric):
    """G = c · SᵀS / N for an (N, n) score matrix S (rows z_i), held matrix-free (Algorithm 1).

    ``scale`` is c: 1 for Algorithm 1's E[z zᵀ], 1/T to normalise by path length (Theorem 1), and so on.
    """

    def __init__(self, scores: ArrayLike, scale: float = 1.0) -> None:
        S = np.asarray(scores, dtype=np.float64)
        if S.ndim != 2 or S.shape[0] < 1 or S.shape[1] < 1:
            raise ValueError(f"scores: expected a non-empty (N, n) matrix, got shape {S.shape}")
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale: must be a finite number > 0, got {scale}")
        if not np.all(np.isfinite(S)):
            raise ValueError("scores: contain non-finite values")
        self.scores, self.scale = S, float(scale)

    @property
    def n_samples(self) -> int:
        """The number of rows N of S."""
        return int(self.scores.shape[0])

    @property
    def dim(self) -> int:
        return int(self.scores.shape[1])

    @property
    def factor(self) -> float:
        """c / N, so that G = factor · SᵀS."""
        return self.scale / self.n_samples

    def matvec(self, v: ArrayLike) -> NDArray[np.float64]:
        return self.factor * (self.scores.T @ (self.scores @ self._check_vector(v, "v")))

    def quadratic(self, v: ArrayLike) -> float:
        Sv = self.scores @ self._check_vector(v, "v")
        return float(self.factor * (Sv @ Sv))

    def to_dense(self) -> NDArray[np.float64]:
        if self.dim > MAX_DENSE_DIM:
            raise ValueError(f"metric: the dense form of this {self.dim}×{self.dim} matrix-free metric would need "
                             f"{self.dim ** 2 * 8 / 1e9:.0f} GB; use a matrix-free solver")
        return self.factor * (self.scores.T @ self.scores)

    def solve(self, g: ArrayLike, damping: float = 0.0, rtol: float = DEFAULT_RTOL) -> NDArray[np.float64]:
        """Minimum-norm (or damped) solve through the N×N dual problem, without forming G.

        With the Gram matrix K = factor·S Sᵀ = U diag(λ) Uᵀ, the unit eigenvectors of G on its range are
        v_j = Sᵀu_j / √(λ_j/factor) with the same eigenvalues λ_j, so G⁺g = Σ_j v_j (v_jᵀg)/λ_j; with damping ε,
        (G + εI)⁻¹g = Σ_j v_j (v_jᵀg)/(λ_j + ε) + (g − Σ_j v_j v_jᵀg)/ε.
        """
        g = self._check_vector(g, "gradient")
        _check_damping(damping)
        S = self.scores
        K = self.factor * (S @ S.T)
        evals, U = np.linalg.eigh(0.5 * (K + K.T))
        keep = (evals > rtol * np.max(np.abs(evals))) & (evals > np.finfo(np.float64).tiny)
        norms = np.sqrt(np.where(keep, evals / self.factor, 1.0))
        along = np.where(keep, (U.T @ (S @ g)) / norms, 0.0)  # v_jᵀ g
        coef = np.zeros_like(evals)
        np.divide(along, evals + damping, out=coef, where=keep)
        if damping == 0:
            return S.T @ (U @ (coef / norms))
        return S.T @ (U @ ((coef - along / damping) / norms)) + g / damping

    def scaled(self, factor: float) -> ScoreMatrixMetric:
        return ScoreMatrixMetric(self.scores, self.scale * factor)

    def __repr__(self) -> str:
        return f"ScoreMatrixMetric(samples={self.n_samples}, dim={self.dim}, scale={self.scale:g})"


class RowsMetric(Metric):
    """G = c·ZᵀZ/N held matrix-free (products only) whose N rows z_i can be made explicit on demand: what the dual
    (Woodbury) solve of §2.4 needs. :class:`covariant.policies.neural.PathMetric` is one (Algorithm 1's metric of a
    network policy); the solvers dispatch on this class, not on attribute names."""

    n_samples: int

    @abstractmethod
    def score_matrix(self) -> ScoreMatrixMetric:
        """The same metric with its rows explicit."""


class DampedMetric(Metric):
    """G + δI of a metric G held in any representation (products through G's own): the matrix a damped natural
    direction (G + δI)⁻¹∇J is solved with. Measuring a step's length in it, as TRPO does (its step size
    √(2δ_KL / sᵀ(H + δI)s) uses the damped product), makes a step shorter along the directions where G is small
    against δ, where the damping also shortened the direction itself."""

    def __init__(self, metric: Metric, damping: float) -> None:
        if not (np.isfinite(damping) and damping >= 0):
            raise ValueError(f"damping: must be a finite number >= 0, got {damping!r}")
        self.metric, self.damping = metric, float(damping)

    @property
    def dim(self) -> int:
        return self.metric.dim

    def matvec(self, v: ArrayLike) -> NDArray[np.float64]:
        v = self._check_vector(v, "v")
        return self.metric.matvec(v) + self.damping * v

    def quadratic(self, v: ArrayLike) -> float:
        v = self._check_vector(v, "v")
        return self.metric.quadratic(v) + self.damping * float(v @ v)

    def to_dense(self) -> NDArray[np.float64]:
        return self.metric.to_dense() + self.damping * np.eye(self.dim)

    def solve(self, g: ArrayLike, damping: float = 0.0, rtol: float = DEFAULT_RTOL) -> NDArray[np.float64]:
        return self.metric.solve(g, damping=self.damping + damping, rtol=rtol)

    def scaled(self, factor: float) -> DampedMetric:
        return DampedMetric(self.metric.scaled(factor), factor * self.damping)

    def __repr__(self) -> str:
        return f"DampedMetric({self.metric!r}, damping={self.damping:g})"


class LinearCoordinates(Protocol):
    """Other coordinates η of the same parameters, θ = Aη with A invertible (n×n), held as its products: ``forward``
    maps a vector of η's coordinates to θ's (Av), ``adjoint`` a gradient in θ to the gradient in η (Aᵀg, the chain
    rule). :class:`covariant.policies.neural.FirstLayerCoordinates` is one: a network's weights on standardised
    inputs (it also has the inverse map)."""

    @property
    def dim(self) -> int:
        """n."""

    def forward(self, v: NDArray[np.float64]) -> NDArray[np.float64]:
        """A v."""

    def adjoint(self, g: NDArray[np.float64]) -> NDArray[np.float64]:
        """Aᵀ g."""


class ProductMetric(Metric):
    """A metric held as its products Gv alone (matrix-free): the dense form column by column, for small n only, and
    the exact minimum-norm solve through it."""

    def to_dense(self) -> NDArray[np.float64]:
        if self.dim > MAX_DENSE_DIM:
            raise ValueError(f"metric: the dense form of this {self.dim}×{self.dim} matrix-free metric is too big; "
                             "use a matrix-free solver")
        eye = np.eye(self.dim)
        return np.column_stack([self.matvec(eye[:, j]) for j in range(self.dim)])

    def solve(self, g: ArrayLike, damping: float = 0.0, rtol: float = DEFAULT_RTOL) -> NDArray[np.float64]:
        return symmetric_pinv_solve(self.to_dense(), self._check_vector(g, "gradient"), rtol=rtol, damping=damping)


class PulledBackMetric(ProductMetric):
    """AᵀGA: a metric G on θ seen in coordinates η with θ = Aη (§2.1: a metric transforms with the parameters, as
    :meth:`Metric.congruent` does with a dense Jacobian), held as products through G's own — matrix-free when G is.
    The natural direction is the same either way, A(AᵀGA)⁺Aᵀg = G⁺g for invertible A; what the coordinates change is
    a damped solve, (AᵀGA + δI)⁻¹ in η being (G + δA⁻ᵀA⁻¹)⁻¹ in θ, and how fast CG converges."""

    def __init__(self, metric: Metric, coordinates: LinearCoordinates) -> None:
        if coordinates.dim != metric.dim:
            raise ValueError(f"coordinates: of {coordinates.dim} parameters, the metric has {metric.dim}")
        self.metric, self.coordinates = metric, coordinates
        self.matrix_free = bool(getattr(metric, "matrix_free", False))

    @property
    def dim(self) -> int:
        return self.metric.dim

    def matvec(self, v: ArrayLike) -> NDArray[np.float64]:
        v = self._check_vector(v, "v")
        return self.coordinates.adjoint(self.metric.matvec(self.coordinates.forward(v)))

    def quadratic(self, v: ArrayLike) -> float:
        return self.metric.quadratic(self.coordinates.forward(self._check_vector(v, "v")))

    def scaled(self, factor: float) -> PulledBackMetric:
        return PulledBackMetric(self.metric.scaled(factor), self.coordinates)

    def __repr__(self) -> str:
        return f"PulledBackMetric({self.metric!r})"


def natural_gradient(metric: Metric, gradient: ArrayLike, damping: float = 0.0,
                     rtol: float = DEFAULT_RTOL) -> NDArray[np.float64]:
    """The natural (covariant) gradient G⁺∇J of §2.4, or (G + damping·I)⁻¹∇J when damping > 0."""
    return metric.solve(gradient, damping=damping, rtol=rtol)
