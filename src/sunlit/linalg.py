"""Sparse matrix products on all cores.

scipy's CSR kernels are single-threaded but release the GIL, so a matrix cut
into row blocks (balanced by their non-zeros) multiplies on every core from
a small thread pool. On the 2-core machines: 1.8x on a synthetic 12 M
non-zero product, 1.3x on the camera's sky matrix (21.8 M non-zeros, where
memory bandwidth is the limit). Results are the same numbers as
``matrix @ x``: each row is summed by the same kernel in the same order.

Also :func:`unique_rows`, ``np.unique(axis=0)``'s result from 1-D sorts.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

PARALLEL_MIN_WORK = 2_000_000   # non-zeros x columns below which one thread is faster than handing out

_pool: ThreadPoolExecutor | None = None
_ALONE = threading.local()


def run_alone() -> None:
    """From now on this thread's parallel work (:func:`matmul`, the ray caster's queries) runs on this
    thread alone, not on every core: for a background worker that must leave the cores to the frames."""
    _ALONE.yes = True


def runs_alone() -> bool:
    return getattr(_ALONE, "yes", False)


def single_threaded_blas() -> None:
    """Run numpy's BLAS on one thread for the rest of the process (what sunlit's command line does).

    sunlit's dense products are small ((N, 3) by (3,), a few thousand by a few
    dozen); OpenBLAS's idle threads busy-wait after each of them and take the
    cores from the ray caster and from :func:`matmul`'s threads. Measured on the
    2-core machines: sun-move frames 15-20 % and derivation frames ~15 % faster
    with one BLAS thread (the parallel parts are Embree's and :func:`matmul`'s).
    A user's own ``OPENBLAS_NUM_THREADS`` is left as it is.
    """
    if "OPENBLAS_NUM_THREADS" in os.environ:
        return
    os.environ["OPENBLAS_NUM_THREADS"] = "1"      # BLAS libraries loaded later (scipy's) read it
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")  # the ones already loaded (numpy's)


def cores() -> int:
    """The cores this process may run on."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def _blocks(matrix: sp.csr_matrix, n: int) -> list[tuple[int, int, sp.csr_matrix]]:
    """Row blocks of ``matrix`` balanced by non-zeros, as views of its arrays (a value changed in
    place is seen by every block); kept on the matrix itself (they go with it) while it keeps the
    same arrays."""
    hit = getattr(matrix, "_sunlit_row_blocks", None)
    if hit is not None and hit[0] == n and hit[1] is matrix.data and hit[2] is matrix.indices:
        return hit[3]
    indptr = matrix.indptr
    bounds = np.searchsorted(indptr, np.linspace(0, matrix.nnz, n + 1)[1:-1])
    edges = [0, *sorted(set(int(b) for b in bounds)), matrix.shape[0]]
    blocks = []
    for a, b in zip(edges[:-1], edges[1:]):
        if b > a:
            lo, hi = indptr[a], indptr[b]
            view = sp.csr_matrix((b - a, matrix.shape[1]), dtype=matrix.dtype)   # the constructor would copy
            view.data, view.indices = matrix.data[lo:hi], matrix.indices[lo:hi]
            view.indptr = (indptr[a:b + 1] - lo).astype(indptr.dtype)
            blocks.append((a, b, view))
    matrix._sunlit_row_blocks = (n, matrix.data, matrix.indices, blocks)
    return blocks


def matmul(matrix: sp.spmatrix | NDArray, x: NDArray) -> NDArray:
    """``matrix @ x`` for a CSR ``matrix`` (M, N) and dense ``x`` (N,) or (N, C), on all cores."""
    global _pool
    n = cores()
    cols = 1 if x.ndim == 1 else x.shape[1]
    if (n == 1 or runs_alone() or not (sp.issparse(matrix) and matrix.format == "csr")
            or matrix.nnz * cols < PARALLEL_MIN_WORK):
        return matrix @ x
    blocks = _blocks(matrix, n)
    if _pool is None:
        _pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="sunlit-matmul")
    dtype = np.result_type(matrix.dtype, x.dtype)
    out = np.empty((matrix.shape[0],) + x.shape[1:], dtype)

    def run(block):
        a, b, m = block
        out[a:b] = m @ x

    list(_pool.map(run, blocks))
    return out


def unique_rows(a: NDArray) -> tuple[NDArray, NDArray[np.int64]]:
    """``np.unique(a, axis=0, return_inverse=True)`` for a 2-D array (the rows in lexicographic order and each
    row's index among them), the same result from one 1-D sort per column and one of the rows' codes: numpy
    sorts rows as records, 7x slower (4.0 s against 0.53 s for 3.5 M rows of 3 float32 taking 7 values).

    Each column is ranked; a row's code is its ranks in mixed radix (re-ranked before it would overflow),
    so the codes sort as the rows do."""
    a = np.asarray(a)
    if a.ndim != 2 or not len(a) or not a.shape[1]:
        unique, inverse = np.unique(a, axis=0, return_inverse=True)
        return unique, inverse.ravel().astype(np.int64)
    code = np.zeros(len(a), np.int64)
    size = 1
    for k in range(a.shape[1]):
        values, rank = np.unique(a[:, k], return_inverse=True)
        if size * len(values) >= 2 ** 62:
            _, code = np.unique(code, return_inverse=True)
            size = int(code.max()) + 1
        code = code * len(values) + rank.ravel()
        size *= len(values)
    _, first, inverse = np.unique(code, return_index=True, return_inverse=True)
    return a[first], inverse.ravel().astype(np.int64)


def weighted_median(values: NDArray, weights: NDArray) -> NDArray[np.float64]:
    """Weighted median along axis 0 of (N, C) values with (N,) weights: per column, the value where the
    weights' running sum, in the column's order, reaches half their total."""
    out = np.empty(values.shape[1])
    for k in range(values.shape[1]):
        order = np.argsort(values[:, k])
        cw = np.cumsum(weights[order])
        out[k] = values[order[np.searchsorted(cw, 0.5 * cw[-1])], k]
    return out
