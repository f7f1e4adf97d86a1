"""Algorithm 1 of the paper (Bayes filter extracting the laminar component), vectorised.

The transition model of Eq. 3 depends only on the target state J, so the prediction step
reduces to p_bar_i(J) = C_i(J) = 1/N_S + sum_{i' <= i} M_i'(J): a cumulative sum over each
cluster's observations in time order. The update is p_i(J) = C_i(J) M_i(J) / sum_J C_i(J) M_i(J),
and Gamma_L is proportional to sum_i p_i. Running sums make the filter resumable exactly.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse


def accumulate(labels: np.ndarray, m: np.ndarray, cum: np.ndarray, post: np.ndarray, prior: float) -> None:
    """Run the filter over one chunk of observations, updating the running sums in place.

    No validation (hot path). labels: int64 (n,), sorted so that each cluster's rows are
    contiguous and in time order; m: float64 (n, N_S) measurement model of those rows (its
    values are restored before returning); cum: float64 (K, N_S) running sum of M per cluster
    (without the prior); post: float64 (K, N_S) running sum of posteriors p per cluster;
    prior: 1 / N_S.
    """
    n = len(labels)
    if n == 0:
        return
    run_start = np.flatnonzero(np.concatenate([[True], labels[1:] != labels[:-1]]))
    run_label = labels[run_start]
    n_runs = len(run_start)
    indptr = np.append(run_start, n)
    rows = np.arange(n)
    # Row r of `runs` sums the rows of run r: one pass over m, as a sparse product.
    runs = sparse.csr_matrix((np.ones(n), rows, indptr), shape=(n_runs, n))
    run_total = runs @ m
    carry = cum[run_label] + prior  # C before each run's first observation

    # One cumulative sum over the whole chunk gives every C_i, if the first row of each run
    # also cancels what the previous run left in the sum and adds its own carry-in.
    left = np.zeros_like(carry)
    left[1:] = carry[:-1] + run_total[:-1]
    first = m[run_start].copy()
    m[run_start] += carry - left
    c = cumsum_rows(m)
    m[run_start] = first

    c *= m
    weights = 1.0 / c.sum(axis=1)
    # Normalising each row and summing it into its cluster in one sparse product.
    post[run_label] += sparse.csr_matrix((weights, rows, indptr), shape=(n_runs, n)) @ c
    cum[run_label] += run_total


CUMSUM_BLOCK = 8


def cumsum_rows(a: np.ndarray) -> np.ndarray:
    """np.cumsum(a, axis=0) for float64 (n, k), about three times faster.

    numpy's accumulate runs a scalar loop; here each block of rows is summed by a small
    lower-triangular matrix product (vectorised BLAS) and the block totals are carried forward.
    """
    n = a.shape[0]
    b = CUMSUM_BLOCK
    nb = -(-n // b)
    if nb * b != n:
        a = np.concatenate([a, np.zeros((nb * b - n, a.shape[1]))])
    y = np.matmul(np.tril(np.ones((b, b))), a.reshape(nb, b, -1))
    if nb > 1:
        y[1:] += np.cumsum(y[:-1, -1, :], axis=0)[:, None, :]
    return y.reshape(nb * b, -1)[:n]
