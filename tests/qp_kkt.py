"""A QP's KKT conditions checked in NumPy, independently of the solvers under test
(imported by tests/test_qp_batch.py and tests/test_qp_blocks.py)."""

import numpy as np


def kkt_violation(P, A, q, l, u, x, y):
    """Independent NumPy check of the QP's KKT conditions at (x, y), OSQP's convention
    (y > 0 on an upper bound): stationarity, primal feasibility, complementarity and
    dual signs, each relative to the scale of its terms."""
    Ax = A @ x
    scale_x = np.abs(A).sum(1) * np.abs(x).max() + np.abs(np.where(np.isfinite(u), u, 0))
    stat = np.abs(P @ x + q + A.T @ y).max() / (np.abs(P @ x).max() + np.abs(q).max() + np.abs(A.T @ y).max())
    prim = np.max(np.maximum(l - Ax, Ax - u) / scale_x)
    upper, lower = y > 0, y < 0
    comp = max(np.max(np.abs(Ax - u)[upper] / scale_x[upper], initial=0.0),
               np.max(np.abs(Ax - l)[lower] / scale_x[lower], initial=0.0))
    return max(stat, prim, comp)
