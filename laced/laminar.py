"""Algorithm 1 of the paper (Bayes filter extracting the laminar component), vectorised.

The transition model of Eq. 3 depends only on the target state J, so the prediction step
reduces to p_bar_i(J) = C_i(J) = 1/N_S + sum_{i' <= i} M_i'(J): a cumulative sum over each
cluster's observations in time order. The update is p_i(J) = C_i(J) M_i(J) / sum_J C_i(J) M_i(J),
and Gamma_L is proportional to sum_i p_i. Running sums make the filter resumable exactly.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

try:  # the kernel behind `csr_matrix @ dense`, which adds into a given output array
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # only if scipy moves it; the public product is used then
    _csr_matvecs = None


def block_shape(n: int) -> tuple[int, int]:
    """(rows per block, blocks) of the slot layout of a chunk of n rows: about sqrt(n) each,
    so that both Python-level loops of the cumulative sum stay short."""
    b = max(1, int(np.ceil(np.sqrt(n))))
    return b, -(-n // b)


class Workspace:
    """Scratch arrays of `accumulate` for chunks of up to ``rows`` observations, reused from
    chunk to chunk and from call to call.

    Fresh large temporaries are far from free: each 4 kB page of a new allocation faults on
    first touch, and on the development VMs that cost more than the arithmetic done on it.
    """

    def __init__(self, rows: int, n_speed: int, n_direction: int) -> None:
        # Any chunk of n <= rows pads to fewer than n + b rows in at most b blocks.
        b, _ = block_shape(rows)
        padded = rows + b
        n_states = n_speed * n_direction
        self.rows = rows
        self.shape = (n_speed, n_direction)
        self.m = np.empty((padded, n_states))  # measurement model M_i, in slot order
        self.c = np.empty((padded, n_states))  # C_i, then C_i M_i
        self.blocks = np.empty((b, n_states))
        self.speed = np.empty((padded, n_speed))  # factors of m
        self.direction = np.empty((padded, n_direction))
        # Per-run rows: C before each run, cum after it, the first row of each run, a spare.
        self.carry = np.empty((rows, n_states))
        self.new_cum = np.empty((rows, n_states))
        self.first = np.empty((rows, n_states))
        self.spare = np.empty((rows, n_states))

    def fits(self, rows: int, n_speed: int, n_direction: int) -> bool:
        return rows <= self.rows and (n_speed, n_direction) == self.shape


def accumulate(
    labels: np.ndarray,
    m_speed: np.ndarray,
    m_direction: np.ndarray,
    work: Workspace,
    cum: np.ndarray,
    post: np.ndarray,
    prior: float,
) -> None:
    """Run the filter over one chunk of observations, updating the running sums in place.

    No validation (hot path). labels: int64 (n,), n <= work.rows, sorted so that each
    cluster's rows are contiguous and in time order; m_speed, m_direction: float64
    (n, n_speed) and (n, n_direction), the factors of the measurement model of those rows
    (VelocityGrid.measurement_factors); cum: float64 (K, N_S) running sum of M per cluster
    (without the prior); post: float64 (K, N_S) running sum of posteriors p per cluster;
    prior: 1 / N_S.
    """
    n = len(labels)
    if n == 0:
        return
    b, nb = block_shape(n)
    padded = b * nb
    n_states = work.m.shape[1]
    ns, nd = work.shape
    # Slot layout: row j = blk * b + i of the chunk is stored at slot i * nb + blk, so that
    # each step of the cumulative sum below adds one contiguous slab (the i-th rows of all
    # blocks); the same adds on strided rows run about three times slower. Every other step
    # works row by row and only needs to know where each row is.
    rows = np.arange(n)
    slot = (rows % b) * nb + rows // b
    pad = np.arange(n, padded)
    speed = work.speed[:padded]
    direction = work.direction[:padded]
    speed[slot] = m_speed
    speed[(pad % b) * nb + pad // b] = 0.0  # padding to whole blocks: M = 0 adds nothing to any sum
    direction[slot] = m_direction
    direction[(pad % b) * nb + pad // b] = 0.0
    m = work.m[:padded]
    np.einsum("js,jd->jsd", speed, direction, out=m.reshape(padded, ns, nd))

    run_start = np.flatnonzero(np.concatenate([[True], labels[1:] != labels[:-1]]))
    run_label = labels[run_start]
    n_runs = len(run_start)
    start_slot = slot[run_start]
    # Run r is the rows indptr[r]:indptr[r + 1]: segment sums over runs are sparse products
    # with this (n_runs, padded) pattern, weighted by `ones` or by the normalisers.
    indptr = np.append(run_start, n)
    ones = np.ones(n)
    carry = np.take(cum, run_label, axis=0, out=work.carry[:n_runs], mode="clip")
    new_cum = work.new_cum[:n_runs]
    new_cum[:] = carry
    add_segment_sums(indptr, slot, ones, m, new_cum)  # each cluster's cum after this chunk
    carry += prior  # C before each run's first observation

    # One cumulative sum over the whole chunk gives every C_i, if the first row of each run
    # also cancels what the previous run left in the sum (its C after its last row) and adds
    # its own carry-in.
    first = np.take(m, start_slot, axis=0, out=work.first[:n_runs], mode="clip")
    reset = work.spare[:n_runs]
    reset[0] = 0.0
    np.add(new_cum[:-1], prior, out=reset[1:])
    np.subtract(carry, reset, out=reset)
    reset += first
    m[start_slot] = reset
    c = work.c[:padded]
    _cumsum_slots(m.reshape(b, nb, n_states), c.reshape(b, nb, n_states), work.blocks[:nb])
    m[start_slot] = first

    c *= m
    total = c.sum(axis=1)
    # Normalising each row and summing it into its cluster's posterior sum in one sparse
    # product. Labels are unique within a chunk (one run per cluster), so the scatters lose
    # nothing.
    new_post = np.take(post, run_label, axis=0, out=work.spare[:n_runs], mode="clip")
    add_segment_sums(indptr, slot, 1.0 / total[slot], c, new_post)
    post[run_label] = new_post
    cum[run_label] = new_cum


def add_segment_sums(indptr: np.ndarray, rows: np.ndarray, weights: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out[r] += sum_k weights[k] * x[rows[k]] over k in indptr[r]:indptr[r + 1]: the product
    of a CSR matrix (len(out), len(x)) with x. Shapes: indptr int (len(out) + 1,); rows int
    and weights float64 (indptr[-1],); x and out C-contiguous float64 (., n).

    ``csr_matrix @ x`` would build the matrix (tens of microseconds of checks) and return a
    fresh np.zeros array, whose pages fault on first touch; together that cost more than the
    product itself in a stream of small batches. Its kernel adds into the array it is given.
    """
    if _csr_matvecs is None:
        out += sparse.csr_matrix((weights, rows, indptr), shape=(len(out), len(x))) @ x
        return
    if not (x.flags.c_contiguous and out.flags.c_contiguous):
        raise ValueError("add_segment_sums needs C-contiguous arrays")
    indptr = indptr.astype(np.int64, copy=False)
    rows = rows.astype(np.int64, copy=False)
    _csr_matvecs(len(out), len(x), x.shape[1], indptr, rows, weights, x.ravel(), out.ravel())


def _cumsum_slots(m: np.ndarray, out: np.ndarray, before: np.ndarray) -> None:
    """np.cumsum over the rows of a chunk in slot layout: m and out float64 (b, nb, N_S), where
    [i, blk] is row blk * b + i; before: scratch (nb, N_S).

    numpy's cumsum along rows is a scalar loop, several times slower than vectorised adds of
    whole rows. So each block starts from the sum of all blocks before it, and then the b rows
    of every block are added in turn, each step one add across all blocks. Both loops are
    about sqrt(chunk rows) long (`block_shape`).
    """
    b, nb, _ = m.shape
    np.sum(m, axis=0, out=before)  # block totals
    for k in range(1, nb):
        before[k] += before[k - 1]
    out[0, 0] = m[0, 0]
    np.add(m[0, 1:], before[:-1], out=out[0, 1:])
    for i in range(1, b):
        np.add(out[i - 1], m[i], out=out[i])
