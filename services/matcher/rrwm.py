"""Reweighted random walks for graph matching (Cho, Lee and Lee, ECCV 2010) and Hungarian discretisation.

Our own numpy RRWM instead of ``pygmtools.classic_solvers.rrwm``: the same iteration
(random walk on the degree-normalised affinity, Sinkhorn-reweighted jump, L1
normalisation), but with the Sinkhorn step in the linear domain (the inflated scores are
bounded by exp(beta), so no log-sum-exp is needed) and no batch bookkeeping. At 19 x 30
candidates it is several times faster than pygmtools and gives the same assignment
(tests/test_matcher.py compares both on random problems; benchmarks/bench_matcher.py
times both).

Candidate vectors are row-major: candidate ``i * n2 + j`` pairs template node i with
observed node j.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment
from scipy.sparse import _sparsetools


def sinkhorn(scores: np.ndarray, n_iter: int) -> np.ndarray:
    """Alternate row and column normalisation of a positive (n1, n2) matrix.

    The shorter side is normalised first, as pygmtools does. (pygmtools adds a tiny
    epsilon against empty rows; RRWM's inflated scores are exponentials, never zero,
    so that step is left out: at 19 x 30 each saved ufunc call is a tenth of the loop.)
    """
    rows_first = scores.shape[0] <= scores.shape[1]
    transposed = scores.T
    u = np.ones(scores.shape[0]) if n_iter == 0 or not rows_first else np.empty(scores.shape[0])
    w = np.ones(scores.shape[1]) if n_iter == 0 or rows_first else np.empty(scores.shape[1])
    # in place into two buffers: at 19 x 30 the allocations cost as much as the products
    if rows_first:
        first, first_out, second, second_out = scores, u, transposed, w
    else:
        first, first_out, second, second_out = transposed, w, scores, u
    for _ in range(n_iter // 2):
        np.reciprocal(np.dot(first, second_out, out=first_out), out=first_out)
        np.reciprocal(np.dot(second, first_out, out=second_out), out=second_out)
    if n_iter % 2:
        np.reciprocal(np.dot(first, second_out, out=first_out), out=first_out)
    return u[:, None] * scores * w[None, :]


def rrwm(
    affinity: np.ndarray,
    n1: int,
    n2: int,
    *,
    alpha: float = 0.2,
    beta: float = 30.0,
    max_iter: int = 50,
    sk_iter: int = 20,
    tol: float = 1e-6,
    x0: np.ndarray | None = None,
) -> np.ndarray:
    """Soft assignment (n1, n2) maximising x^T K x under one-to-one constraints.

    ``affinity`` is the (n1*n2, n1*n2) symmetric non-negative matrix K (dense or
    scipy.sparse) with zeros between conflicting candidates. ``alpha`` weighs the reweighted jump against the plain walk,
    ``beta`` inflates the walk's scores before Sinkhorn (pygmtools' defaults). Stops when
    the L1 change of the normalised walk falls under ``tol`` (pygmtools compares the
    unnormalised walk with the normalised one, which rarely stops before ``max_iter``).
    """
    n = n1 * n2
    if affinity.shape != (n, n):
        raise ValueError(f"affinity is {affinity.shape}, expected ({n}, {n}) for {n1} x {n2} nodes")
    product = _matvec(affinity)
    degree = product(np.ones(n))
    dmax = float(degree.max()) if n else 0.0
    if dmax <= 0.0:
        return np.zeros((n1, n2))
    # the walk is K / (max degree); the scale is applied to K v rather than to a copy of K
    walk_scale = 1.0 / (dmax + float(degree.min()) * 1e-5)
    v = (
        np.full(n, 1.0 / n)
        if x0 is None
        else np.asarray(x0, float).reshape(n) / max(float(np.sum(x0)), 1e-300)
    )
    # in place on fresh arrays and plain reductions: the same arithmetic with a third of the allocations
    add, maximum = np.add.reduce, np.maximum.reduce
    for _ in range(max_iter):
        w = product(v)
        w *= walk_scale
        total = add(w)
        if total <= 0.0:
            break
        w /= total
        scores = w / maximum(w)
        scores -= 1.0
        scores *= beta
        jump = sinkhorn(np.exp(scores, out=scores).reshape(n1, n2), sk_iter).reshape(n)
        jump *= alpha
        w *= 1.0 - alpha
        jump += w
        last, v = v, jump
        v /= add(v)
        change = v - last
        if add(np.abs(change, out=change)) < tol:
            break
    return v.reshape(n1, n2)


def _matvec(affinity: np.ndarray | sp.spmatrix):
    """``lambda v: affinity @ v``; for CSR straight into scipy's kernel (the operator's checks cost
    more than the product at these sizes)."""
    if sp.issparse(affinity) and affinity.format == "csr" and affinity.dtype == np.float64:
        rows, cols = affinity.shape
        indptr, indices, data = affinity.indptr, affinity.indices, affinity.data

        def product(v: np.ndarray) -> np.ndarray:
            out = np.zeros(rows)
            _sparsetools.csr_matvec(rows, cols, indptr, indices, data, v, out)
            return out

        return product
    return affinity.__matmul__


def hungarian(soft: np.ndarray, allowed: np.ndarray | None = None) -> np.ndarray:
    """Discretise a soft (n1, n2) assignment: for each row the matched column, or -1.

    ``allowed`` (bool, same shape) marks candidates that may be chosen; a row whose
    maximising column is not allowed stays unmatched.
    """
    n1, _ = soft.shape
    rows, cols = linear_sum_assignment(soft, maximize=True)
    out = np.full(n1, -1, dtype=int)
    keep = soft[rows, cols] > 0 if allowed is None else allowed[rows, cols] & (soft[rows, cols] > 0)
    out[rows[keep]] = cols[keep]
    return out
