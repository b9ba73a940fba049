"""Solver-agnostic QP result types shared by every QP backend.

The problem form is OSQP's::

    minimize   ½ xᵀ P x + qᵀ x
    subject to l ≤ A x ≤ u

with ``P`` (n×n) positive (semi)definite, ``A`` (m×n) and bounds that may be ±inf.

This module deliberately imports neither JAX nor OSQP: :class:`QPSolution` is a
plain ``NamedTuple`` so it is a JAX pytree when its fields are JAX arrays (the
JAX ADMM path, usable under ``jit``/``vmap``/``lax.scan``) and an ordinary record
when its fields are NumPy arrays / Python numbers (the CPU OSQP reference path).
"""

from __future__ import annotations

from typing import Any, NamedTuple


class QPStatus:
    """Named integer status codes (plain ``int`` so they work inside traced code).

    ``SOLVED`` and ``MAX_ITER`` are *usable* answers (see :func:`is_usable`);
    the others mean the controller must fall back.
    """

    UNSOLVED = 0
    SOLVED = 1  # residuals within eps_abs + eps_rel·(norms), OSQP's definition
    MAX_ITER = 2  # iteration budget spent before the tolerance was met; x is usable
    PRIMAL_INFEASIBLE = 3  # a primal infeasibility certificate was found
    NON_FINITE = 4  # NaN/inf in the data or the iterates
    DUAL_INFEASIBLE = 5  # unbounded below (only possible when P is not PD)


def is_usable(status: Any) -> Any:
    """True where the primal ``x`` may be applied (SOLVED or MAX_ITER).

    Works elementwise on NumPy or JAX integer arrays as well as on Python ints.
    """
    return (status == QPStatus.SOLVED) | (status == QPStatus.MAX_ITER)


class QPSolution(NamedTuple):
    """One QP answer (or a batch of them, with a leading batch axis on every field).

    Attributes:
        x: primal solution, shape ``(n,)``.
        y: constraint duals, shape ``(m,)`` (OSQP's sign convention: y > 0 on an
            active upper bound, y < 0 on an active lower bound).
        status: a :class:`QPStatus` code (integer scalar).
        prim_res: unscaled primal residual ``‖A x − z‖∞`` (z = the projection of
            ``A x`` onto ``[l, u]`` for a solver that has no z iterate).
        dual_res: unscaled dual residual ``‖P x + q + Aᵀ y‖∞``.
        iters: number of iterations performed (integer scalar).
    """

    x: Any
    y: Any
    status: Any
    prim_res: Any
    dual_res: Any
    iters: Any


__all__ = ["QPStatus", "QPSolution", "is_usable"]
