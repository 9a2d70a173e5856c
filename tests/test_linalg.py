"""``linalg.matmul`` (a CSR product cut into row blocks on a thread pool) and ``single_threaded_blas``."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from sunlit import linalg
from sunlit.linalg import matmul, single_threaded_blas, unique_rows


@pytest.fixture
def parallel(monkeypatch):
    """Take the threaded path for any size, with more workers than the machine's cores."""
    monkeypatch.setattr(linalg, "PARALLEL_MIN_WORK", 0)
    monkeypatch.setattr(linalg, "cores", lambda: 4)


def _random_csr(rng, rows, cols, density, dtype=np.float32):
    """A random CSR matrix whose first 5 rows are dense: blocks balanced by non-zeros then differ in height."""
    sparse = sp.random(rows - 5, cols, density=density, format="csr", random_state=np.random.RandomState(7),
                       dtype=dtype)
    return sp.vstack([sp.csr_matrix(rng.random((5, cols)).astype(dtype)), sparse], format="csr")


def test_small_known_system_by_hand():
    # [[2, 0, 1],      [1]     [2*1 + 1*3]   [5]
    #  [0, 0, 0],  @   [2]  =  [0]         = [0]
    #  [0, 4, -1]]     [3]     [4*2 - 3]     [5]
    m = sp.csr_matrix(np.array([[2.0, 0, 1], [0, 0, 0], [0, 4, -1]]))
    np.testing.assert_array_equal(matmul(m, np.array([1.0, 2.0, 3.0])), [5.0, 0.0, 5.0])
    x = np.array([[1.0, 0.0], [2.0, 1.0], [3.0, -1.0]])
    # second column: [2*0 + 1*(-1), 0, 4*1 - (-1)] = [-1, 0, 5]
    np.testing.assert_array_equal(matmul(m, x), [[5.0, -1.0], [0.0, 0.0], [5.0, 5.0]])


def test_small_known_system_on_the_threaded_path(parallel):
    m = sp.csr_matrix(np.array([[2.0, 0, 1], [0, 0, 0], [0, 4, -1]]))
    np.testing.assert_array_equal(matmul(m, np.array([1.0, 2.0, 3.0])), [5.0, 0.0, 5.0])


@pytest.mark.parametrize("cols", [None, 1, 6])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_threaded_product_is_the_same_numbers_as_scipy(parallel, rng, cols, dtype):
    """The module's promise: each row summed by the same kernel in the same order, so bit for bit."""
    m = _random_csr(rng, 400, 300, 0.05)
    x = rng.random(300 if cols is None else (300, cols)).astype(dtype)
    got = matmul(m, x)
    want = m @ x
    assert got.shape == want.shape == ((400,) if cols is None else (400, cols))
    assert got.dtype == want.dtype == np.result_type(np.float32, dtype)
    np.testing.assert_array_equal(got, want)


def test_threaded_product_against_dense(parallel, rng):
    m = _random_csr(rng, 120, 50, 0.1, dtype=np.float64)
    x = rng.random((50, 3))
    np.testing.assert_allclose(matmul(m, x), m.toarray() @ x, rtol=1e-12)


def test_many_matrices_in_turn_each_get_their_own_product(parallel, rng):
    """Many matrices, each used twice: no matrix is given another's blocks."""
    mats = [_random_csr(rng, 30 + k, 20, 0.2) for k in range(40)]
    x = rng.random(20).astype(np.float32)
    for _ in range(2):
        for m in mats:
            np.testing.assert_array_equal(matmul(m, x), m @ x)


def test_the_row_blocks_go_with_their_matrix(parallel, rng):
    """The blocks live on the matrix: a dropped matrix (a light model the viewer replaced) frees them."""
    import gc
    import weakref

    m = _random_csr(rng, 60, 20, 0.2)
    matmul(m, np.ones(20, np.float32))
    data = weakref.ref(m._sunlit_row_blocks[3][0][2])
    del m
    gc.collect()
    assert data() is None


def test_a_matrix_changed_in_place_gives_its_new_product(parallel, rng):
    """The row blocks are views of the matrix's arrays: values changed in place, or arrays
    replaced, are seen by the next product."""
    m = _random_csr(rng, 60, 20, 0.2)
    x = np.ones(20, np.float32)
    matmul(m, x)
    m.data *= 2.0
    np.testing.assert_array_equal(matmul(m, x), m @ x)
    m.data = m.data * 3.0
    np.testing.assert_array_equal(matmul(m, x), m @ x)


def test_degenerate_matrices(parallel):
    empty = sp.csr_matrix((5, 4), dtype=np.float32)                 # no non-zeros
    np.testing.assert_array_equal(matmul(empty, np.ones(4, np.float32)), np.zeros(5, np.float32))
    no_rows = sp.csr_matrix((0, 4), dtype=np.float32)
    out = matmul(no_rows, np.ones((4, 2), np.float32))
    assert out.shape == (0, 2)


def test_other_operands_fall_back_to_the_plain_product(parallel, rng):
    dense = rng.random((6, 4))
    x = rng.random(4)
    np.testing.assert_array_equal(matmul(dense, x), dense @ x)
    csc = sp.csc_matrix(dense)
    np.testing.assert_allclose(matmul(csc, x), dense @ x, rtol=1e-12)


def test_one_worker_or_small_work_is_the_plain_product(monkeypatch, rng):
    m = _random_csr(rng, 50, 20, 0.2)
    x = rng.random(20).astype(np.float32)
    monkeypatch.setattr(linalg, "cores", lambda: 1)
    monkeypatch.setattr(linalg, "_blocks", lambda *a: pytest.fail("one worker must not split"))
    np.testing.assert_array_equal(matmul(m, x), m @ x)
    monkeypatch.setattr(linalg, "cores", lambda: 4)               # 4 workers, but far below PARALLEL_MIN_WORK
    np.testing.assert_array_equal(matmul(m, x), m @ x)


def test_single_threaded_blas_leaves_a_users_setting(monkeypatch):
    import threadpoolctl

    calls = []
    monkeypatch.setattr(threadpoolctl, "threadpool_limits", lambda **kw: calls.append(kw))
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    single_threaded_blas()
    assert calls == [] and linalg.os.environ["OPENBLAS_NUM_THREADS"] == "3"
    monkeypatch.delenv("OPENBLAS_NUM_THREADS")
    single_threaded_blas()
    assert linalg.os.environ["OPENBLAS_NUM_THREADS"] == "1"
    assert calls == [{"limits": 1, "user_api": "blas"}]


@pytest.mark.parametrize("rows", [
    np.random.default_rng(0).integers(-5, 5, (2000, 3)),                                  # many repeats
    np.random.default_rng(1).random((5000, 3)).astype(np.float32).round(1),
    np.array([[0.0, -0.0], [-0.0, 0.0], [1.0, 2.0], [1.0, -2.0]]),                         # -0 is 0, as numpy
    np.random.default_rng(2).integers(0, 2 ** 62, (1000, 8)),           # 1000^7 codes overflow: re-ranked
    np.random.default_rng(3).integers(0, 3, (50, 1)),
    np.zeros((0, 3)),
])
def test_unique_rows_is_numpys_unique_by_rows(rows):
    unique, inverse = np.unique(rows, axis=0, return_inverse=True)
    got, got_inverse = unique_rows(rows)
    assert np.array_equal(got, unique)
    assert np.array_equal(got_inverse, inverse.ravel())
    assert np.array_equal(got[got_inverse], rows)
