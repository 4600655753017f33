"""Sparse factorisations: CHOLMOD where installed, SuperLU otherwise or for a matrix
CHOLMOD finds not positive definite; both against a dense solve."""

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import core


def _spd(n=120, seed=0):
    a = sp.random(n, n, density=0.04, random_state=seed)
    return (a @ a.T + 0.5 * sp.eye(n)).tocsc()


def test_cholmod_is_there_in_development_and_in_ci():
    # the test environment installs the bundled cvxopt: a missing one would make every
    # other test here test SuperLU twice
    assert core.cholesky.have_cholmod()


@pytest.mark.parametrize("method, name", [("AUTO", "CHOLMOD"), ("CHOLMOD", "CHOLMOD"),
                                          ("SUPERLU", "SuperLU")])
def test_each_solves_as_a_dense_solve(method, name):
    m = _spd()
    dense = m.toarray()
    rng = np.random.default_rng(1)
    f = core.cholesky.factor_spd(m, method)
    assert f.method == name and f.shape == m.shape
    b = rng.normal(size=m.shape[0])
    x = f.solve(b)
    assert x.shape == b.shape
    np.testing.assert_allclose(x, np.linalg.solve(dense, b), rtol=1e-9, atol=1e-12)
    many = rng.normal(size=(m.shape[0], 3))
    xs = f.solve(many)
    assert xs.shape == many.shape
    np.testing.assert_allclose(xs, np.linalg.solve(dense, many), rtol=1e-9, atol=1e-12)
    assert np.array_equal(f.solve(b), x)  # a factor solves again, unchanged


def test_an_indefinite_matrix_goes_to_superlu():
    m = sp.diags([2.0, -1.0, 3.0, 4.0]).tocsc() + sp.csc_matrix(
        (np.full(2, 0.5), ([0, 1], [1, 0])), shape=(4, 4))
    f = core.cholesky.factor_spd(m)
    assert f.method == "SuperLU"
    b = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(f.solve(b), np.linalg.solve(m.toarray(), b), rtol=1e-12)
    with pytest.raises(ArithmeticError):
        core.cholesky.factor_spd(m, "CHOLMOD")


def test_slips_of_the_caller_are_named():
    ch = core.cholesky
    with pytest.raises(ValueError, match="not square"):
        ch.factor_spd(sp.eye(3, 4, format="csc"))
    with pytest.raises(ValueError, match="unknown method 'LU'"):
        ch.factor_spd(sp.eye(3, format="csc"), "LU")
    f = ch.factor_spd(_spd(10))
    with pytest.raises(ValueError, match="3 rows, the matrix 10"):
        f.solve(np.ones(3))


def test_annotations_resolve():
    from conftest import assert_annotations_resolve

    assert_annotations_resolve(core.cholesky)
