"""The batched QP's answer, differentiated at its active set (implicit differentiation).

The batched solver (:func:`mcengine.qp.solvers.solve`) finds each episode's optimum with
data-dependent steps: the exact shortcut, the active-set tier's compacted passes, the ADMM's
fixed iterations and its extension (``lax.while_loop``\\ s). Differentiating those steps
themselves costs a second pass through all of them, gives the derivative of the ADMM's
iterate rather than of the optimum, and cannot run in reverse mode (JAX does not transpose a
``while_loop``). The optimum's own derivative needs none of them. Where the active set
``K`` (rows held at a bound, ``b_K`` their bounds) is locally constant, the optimum ``x*`` of

    minimize ½ xᵀ P x + qᵀ x   subject to  l ≤ A x ≤ u

is the minimiser with the rows ``K`` held as equalities, ``x* = x_u − W_K λ`` with
``x_u = −P⁻¹ q`` and ``S_KK λ = A_K x_u − b_K`` (``W = P⁻¹Aᵀ``, ``S = A P⁻¹ Aᵀ``), which is
linear in ``(q, b_K)``; its tangent is the same map applied to the tangents::

    dx = dx_u − W_K dλ,   dx_u = −P⁻¹ dq,   S_KK dλ = A_K dx_u − db_K,

the KKT system's derivative (OptNet's and DiffMPC's rule, for a fixed ``P`` and ``A``:
both are in the rollout's compile key, so a parameter that moved them is refused as
structural, and a tangent of the factors is ignored).
:func:`solution` returns the solver's answer unchanged and gives it this tangent, using the
tier's own equality solve (:func:`mcengine.qp.batch.equality_solution`) with the rows the
answer's multipliers mark (:func:`mcengine.qp.batch.marked_sides`: every nonzero one of an
exact answer, the clearly nonzero ones of an ADMM answer, none where the unconstrained
minimiser is feasible; and every equality row). Exactness is known per block of a separable
QP (:mod:`mcengine.qp.blocks`), so a block the tier answered is marked as exact beside one
the ADMM answered.
The solver itself runs on inputs with their tangents stopped, so no derivative passes
through its loops: forward mode costs one small solve a tick instead of a second solver
pass, and reverse mode passes the batched QP.

What the rule is exact for, and where it is not: the answers of the shortcut and of the
tier are the exact optimum, whose derivative this is (up to rounding); where the ADMM
answered, its multipliers mark the set and the derivative is the optimum's at that set, which
differs from the iterate's own derivative by the ADMM's accuracy. Where the set changes
inside a finite-difference step (a constraint switching), neither derivative is the
difference quotient. A set of more than :func:`mcengine.qp.batch.active_rows` rows (a
degenerate vertex) keeps its first rows. The solves use the block's inverse (products only,
no library call in the tangent), computed from the marked set, which carries no tangent.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mcengine.qp import batch


def solution(factors, blocks, q, l, u, x, y, exact, pinned: int = 0):
    """``x`` (B, n), the batched solver's answers to the QPs ``(q, l, u)`` (B, n), (B, m)
    whose multipliers are ``y`` (B, m), with the optimum's tangent in ``(q, l, u)``;
    ``exact`` (B,) bool (with ``blocks``, one per block): the answer is the exact optimum
    (the shortcut's or the tier's), whose multipliers are zero on every inactive row (else
    the ADMM's: see :func:`mcengine.qp.batch.marked_sides`).

    ``factors``: the QPs' :class:`~mcengine.qp.batch.BatchFactors`, or with ``blocks`` (the
    QP's independent blocks, :func:`mcengine.qp.blocks.separable_blocks`) one per block; a
    separable QP's KKT system is block diagonal, so each block is differentiated on its own."""
    if blocks is None:
        return _solution(factors, q, l, u, x, y, exact, pinned)
    out = x
    for (v, r), bf, ex in zip(blocks, factors, exact):
        vi, ri = np.asarray(v), np.asarray(r)
        out = out.at[:, vi].set(_solution(bf, q[:, vi], l[:, ri], u[:, ri], x[:, vi], y[:, ri], ex, pinned))
    return out


@functools.partial(jax.custom_jvp, nondiff_argnums=(7,))
def _solution(bf, q, l, u, x, y, exact, pinned):
    del bf, q, l, u, y, exact
    return x


@_solution.defjvp
def _solution_jvp(pinned, primals, tangents):
    bf, q, l, u, x, y, exact = primals
    _, dq, dl, du, _, _, _ = tangents
    return x, tangent(bf, q, l, u, y, exact, dq, dl, du, pinned)


def tangent(bf, q, l, u, y, exact, dq, dl, du, pinned: int = 0):
    """The optimum's tangent (B, n) along ``(dq, dl, du)`` at the active sets the answers'
    multipliers ``y`` mark (see the module text); linear in the tangents. ``pinned``:
    :func:`mcengine.qp.batch.active_rows`."""
    n, m = bf.P_inv.shape[0], l.shape[-1]
    rows = batch.active_rows(n, m, pinned)
    dtype = bf.P_inv.dtype
    # no inequality row is active where the unconstrained minimiser is feasible (the
    # shortcut's test): there an ADMM answer's multipliers are rounding residue, not a set
    free = batch.unconstrained_batch(bf, q, l, u)[2]
    marked = jnp.where(free[:, None], 0, jax.vmap(batch.marked_sides)(y, exact))
    side = jnp.where(l == u, 1, marked)
    idx, F = batch._vmap_lapack(
        lambda s: batch._guess_factor(bf, s, rows, True, pinned), batch._inverse_flop(rows), lax.stop_gradient(side)
    )
    dq, dl, du = (jnp.asarray(v, dtype) for v in (dq, dl, du))
    dx_u, dAx = batch.unconstrained(bf, dq)
    db = jnp.where(side > 0, du, dl)
    dx, _, _ = jax.vmap(functools.partial(batch.equality_solution, bf, rows=rows, inverse=True))(dx_u, dAx, db, idx, F)
    return dx


__all__ = ["solution", "tangent"]
