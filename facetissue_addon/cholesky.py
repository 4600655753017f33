"""Sparse factorisations of the symmetric positive definite systems Face Tissue solves:
the exo-surface's biharmonic fill, the adaptation's bending system and the tissue's
Hessian.

CHOLMOD's supernodal Cholesky (SuiteSparse, through cvxopt's wheel) where it is
installed: a third of SuperLU's time on a 110k-unknown fill and on the tissue's
21,672-DOF Hessian. Elsewhere, or for a matrix CHOLMOD finds not positive definite,
SuperLU in its symmetric mode (scipy), which gives the same solutions to round-off.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

try:  # bundled for the platforms cvxopt has wheels for (not macOS)
    import cvxopt
    from cvxopt import cholmod
except ImportError:
    cvxopt = cholmod = None


class Factor:
    """A factorisation of a symmetric positive definite matrix: ``solve(b)`` for b (n,)
    or (n, k); ``method`` says whose ("CHOLMOD" or "SuperLU")."""

    def __init__(self, method: str, solve, n: int):
        self.method = method
        self._solve = solve
        self.shape = (n, n)

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, np.float64)
        if b.shape[0] != self.shape[0]:
            raise ValueError(f"the right-hand side has {b.shape[0]} rows, the matrix "
                             f"{self.shape[0]}")  # a caller's slip, not the data's
        return self._solve(b)


def _superlu(matrix: sp.spmatrix) -> Factor:
    from scipy.sparse.linalg import splu

    lu = splu(sp.csc_matrix(matrix), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options={"SymmetricMode": True})
    return Factor("SuperLU", lu.solve, matrix.shape[0])


def _cholmod(matrix: sp.spmatrix) -> Factor | None:
    lower = sp.tril(matrix, format="coo")
    n = matrix.shape[0]
    a = cvxopt.spmatrix(cvxopt.matrix(lower.data.astype(np.float64)),
                        cvxopt.matrix(lower.row.astype(np.int64)),
                        cvxopt.matrix(lower.col.astype(np.int64)), (n, n))
    cholmod.options["supernodal"] = 2  # CHOLMOD's choice: supernodal for a fill like this
    cholmod.options["postorder"] = True
    symbolic = cholmod.symbolic(a)
    try:
        cholmod.numeric(a, symbolic)
    except ArithmeticError:  # not positive definite (to round-off): SuperLU pivots on
        return None

    def solve(b: np.ndarray) -> np.ndarray:
        x = cvxopt.matrix(np.asfortranarray(b.reshape(n, -1)))
        cholmod.solve(symbolic, x)
        return np.array(x).reshape(b.shape)

    return Factor("CHOLMOD", solve, n)


def factor_spd(matrix: sp.spmatrix, method: str = "AUTO") -> Factor:
    """``matrix`` (square, symmetric positive definite) factored by CHOLMOD when it can
    ("AUTO", or "CHOLMOD" to insist), else by SuperLU ("SUPERLU" to insist)."""
    if matrix.shape[0] != matrix.shape[1]:
        raise ValueError(f"a {matrix.shape} matrix is not square")
    if method not in ("AUTO", "CHOLMOD", "SUPERLU"):
        raise ValueError(f"unknown method {method!r}")
    if method != "SUPERLU" and cholmod is not None:
        f = _cholmod(matrix)
        if f is not None:
            return f
    if method == "CHOLMOD":
        raise ArithmeticError("CHOLMOD is not installed or the matrix is not positive "
                              "definite")
    return _superlu(matrix)


def have_cholmod() -> bool:
    return cholmod is not None
