"""The log marginal likelihood and its gradient for fcpd's kernels, vectorised.

scikit-learn computes the same quantity through its kernel objects: each evaluation builds an
(n, n, hyperparameters) gradient tensor and walks the composed kernel in Python. A fit is
three L-BFGS runs of ~40 evaluations, and at 20 points that overhead was ~2 ms of each
evaluation, most of a ``suggest`` (p99 255–303 ms at n = 20 against a 250 ms budget).

Here the kernel is the one :func:`fcpd.tuner.gp.make_kernel` builds: a sum of
``ConstantKernel × Matern(ν = 2.5, ARD)`` terms plus a ``WhiteKernel``. The squared
differences per input are computed once per training set; an evaluation is then a weighted
sum of them, one Cholesky factorisation and closed-form gradients (Rasmussen & Williams,
eq. 5.9), with no per-hyperparameter tensor. :func:`structure_of` returns ``None`` for any
other kernel, and the caller falls back to scikit-learn. The value and gradient agree with
scikit-learn's to rounding (tests/test_lml.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_solve, cholesky
from sklearn.gaussian_process.kernels import (
    ConstantKernel,
    Kernel,
    Matern,
    Product,
    Sum,
    WhiteKernel,
)

_SQRT5 = math.sqrt(5.0)


@dataclass(frozen=True)
class KernelStructure:
    """Where each hyperparameter sits in the kernel's log-theta vector."""

    terms: tuple[tuple[int, slice], ...]  # per Matern term: (constant's index, length scales)
    noise: int  # the white noise level's index


def _flatten_sum(kernel: Kernel) -> list[Kernel]:
    if isinstance(kernel, Sum):
        return _flatten_sum(kernel.k1) + _flatten_sum(kernel.k2)
    return [kernel]


def structure_of(kernel: Kernel, n_inputs: int) -> KernelStructure | None:
    """The structure of ``kernel`` if it is a sum of constant × Matern-5/2 terms (one length
    scale per input) and exactly one white-noise term, every hyperparameter free; else None."""
    parts = _flatten_sum(kernel)
    terms: list[tuple[int, slice]] = []
    noise: int | None = None
    i = 0
    for part in parts:
        if any(h.fixed for h in part.hyperparameters):
            return None
        if isinstance(part, WhiteKernel):
            if noise is not None:
                return None
            noise = i
            i += 1
        elif (isinstance(part, Product) and isinstance(part.k1, ConstantKernel)
              and isinstance(part.k2, Matern) and part.k2.nu == 2.5
              and np.size(part.k2.length_scale) == n_inputs):
            terms.append((i, slice(i + 1, i + 1 + n_inputs)))
            i += 1 + n_inputs
        else:
            return None
    if noise is None or not terms or i != len(kernel.theta):
        return None
    return KernelStructure(tuple(terms), noise)


class MarginalLikelihood:
    """log p(y | X, θ) and its gradient in log θ, for one training set and kernel structure.

    ``jitter`` is the regressor's ``alpha``, added to the diagonal as scikit-learn does.
    """

    def __init__(self, X: np.ndarray, y: np.ndarray, structure: KernelStructure,
                 jitter: float) -> None:
        self.structure = structure
        self.y = np.asarray(y, dtype=float).ravel()
        self.jitter = jitter
        X = np.asarray(X, dtype=float)
        # Squared differences per input, (inputs, n, n): fixed for the whole fit.
        diff = X.T[:, :, None] - X.T[:, None, :]
        self._sq = diff * diff
        self._n = len(X)

    def __call__(self, theta: np.ndarray, eval_gradient: bool = True
                 ) -> float | tuple[float, np.ndarray]:
        s, n = self.structure, self._n
        theta = np.asarray(theta, dtype=float)
        K = np.zeros((n, n))
        pieces: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        for c_i, ls in s.terms:
            c = math.exp(theta[c_i])
            inv_l2 = np.exp(-2.0 * theta[ls])
            r = np.sqrt(np.maximum(np.tensordot(inv_l2, self._sq, axes=1), 0.0))
            e = np.exp(-_SQRT5 * r)
            base = (1.0 + _SQRT5 * r + (5.0 / 3.0) * r * r) * e
            K += c * base
            pieces.append((c, base, inv_l2, (5.0 / 3.0) * (1.0 + _SQRT5 * r) * e))
        noise = math.exp(theta[s.noise])
        K[np.diag_indices(n)] += noise + self.jitter
        try:
            L = cholesky(K, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return (-math.inf, np.zeros_like(theta)) if eval_gradient else -math.inf
        alpha = cho_solve((L, True), self.y, check_finite=False)
        lml = (-0.5 * float(self.y @ alpha) - float(np.log(np.diag(L)).sum())
               - 0.5 * n * math.log(2.0 * math.pi))
        if not eval_gradient:
            return lml
        W = np.outer(alpha, alpha) - cho_solve((L, True), np.eye(n), check_finite=False)
        grad = np.zeros_like(theta)
        for (c_i, ls), (c, base, inv_l2, dbase) in zip(s.terms, pieces, strict=True):
            grad[c_i] = 0.5 * c * float(np.sum(W * base))
            # d K / d log ℓ_d = c · (5/3)(1 + √5 r) e^(−√5 r) · (x_d − x'_d)² / ℓ_d²
            grad[ls] = 0.5 * c * inv_l2 * np.tensordot(self._sq, W * dbase, axes=([1, 2], [0, 1]))
        grad[s.noise] = 0.5 * noise * float(np.trace(W))
        return lml, grad
