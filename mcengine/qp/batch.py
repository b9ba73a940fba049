"""Batch QP solve with the exact unconstrained shortcut (issue 14, part 1).

Every episode of a batch (leading axis B) poses one QP of the same structure
(OSQP form, see :mod:`mcengine.qp.admm`)::

    minimize ½ xᵀ P x + qᵀ x   subject to  l ≤ A x ≤ u.

:func:`solve_batch` first computes the unconstrained minimiser ``x_u = −P⁻¹q`` of
every episode (one (B, n)·(n, n) product). Where ``l ≤ A x_u ≤ u`` holds on every
row, ``x_u`` *is* the QP's optimum (a feasible point that minimises the objective
over all of ℝⁿ) and is taken as the answer, with ``y = 0``: status SOLVED, the
residuals computed (``prim_res`` = 0, ``dual_res`` = ‖P x_u + q‖∞, rounding-sized)
and ``iters`` = 0. The comparison is exact (no tolerance): a row that the
computed ``x_u`` violates by any amount, rounding included, goes to ADMM. That is
the honest default: whenever the shortcut is taken its answer is feasible as
computed and within rounding of the true optimum (if rounding hides a true
violation of order eps·‖A x_u‖, the true optimum lies within that distance on the
boundary); a tolerance would only trade exactness for a few more shortcut ticks.

The remaining episodes (``used_admm``) run the warm-started fixed-iteration ADMM
with the usability rule, :func:`mcengine.qp.admm.admm_solve_usable`. Under ``vmap``
a branch does not skip work, so they are compacted instead: the indices of the
episodes that need ADMM are gathered into a buffer of ``capacity`` rows
(``jnp.nonzero(size=capacity)``), solved by the vmapped ADMM and scattered back;
if more than ``capacity`` episodes need ADMM, a ``lax.while_loop`` takes further
passes of ``capacity`` rows until none is left (so the answer never depends on
``capacity``, only the time does). ``capacity >= B`` solves the full batch in one
vmapped pass with a select (no gather).

Warm start: a shortcut episode's new state is the exact primal-dual pair in
OSQP's convention, ``(x, z, y) = (x_u, A x_u, 0)`` in unscaled variables (the
state :class:`~mcengine.qp.admm.ADMMState` holds; :func:`~mcengine.qp.admm.admm_solve`
applies the Ruiz scaling itself). It is a fixed point of the ADMM iteration, so
an episode whose next QP needs ADMM starts from the optimum of this one. An
unusable answer resets that episode's state to the cold start (zeros).

Everything is pure jax.numpy on pytrees: safe under ``jit`` and inside
``lax.scan``, in the dtype of the factors (float64 or float32).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from mcengine.qp import admm
from mcengine.qp.admm import ADMMFactors, ADMMSettings, ADMMState
from mcengine.qp.types import QPSolution, QPStatus

_HI = lax.Precision.HIGHEST


class BatchFactors(NamedTuple):
    """What :func:`solve_batch` needs that depends only on (P, A, settings)."""

    admm: ADMMFactors
    P_inv: jax.Array  # (n, n) inverse of the unscaled P (the unconstrained minimiser)


class BatchResult(NamedTuple):
    """One batch solve; every field has the leading batch axis B."""

    sol: QPSolution  # the answers (x: (B, n), y: (B, m), status/prim_res/dual_res/iters: (B,))
    warm: ADMMState  # the next warm start (cold where the answer is unusable)
    usable: jax.Array  # (B,) bool: the answer may be applied (admm.usable's rule)
    used_admm: jax.Array  # (B,) bool: the unconstrained minimiser was infeasible, ADMM ran


def batch_setup(
    P,
    A,
    settings: ADMMSettings = ADMMSettings(),
    l_pattern=None,
    u_pattern=None,
    *,
    q_ref=None,
) -> BatchFactors:
    """:func:`mcengine.qp.admm.admm_setup` plus ``P⁻¹`` (Cholesky, in the working
    precision: float64 when x64 is enabled; then cast to the dtype of P/A)."""
    f = admm.admm_setup(P, A, settings, l_pattern, u_pattern, q_ref=q_ref)
    wdt = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    Pw = jnp.asarray(P).astype(wdt)
    Pw = 0.5 * (Pw + Pw.T)
    n = Pw.shape[0]
    L = jnp.linalg.cholesky(Pw)
    P_inv = jax.scipy.linalg.cho_solve((L, True), jnp.eye(n, dtype=wdt))
    P_inv = 0.5 * (P_inv + P_inv.T)
    return BatchFactors(f, P_inv.astype(f.G.dtype))


def unconstrained_batch(bf: BatchFactors, q, l, u):
    """``(x_u, A x_u, feasible)`` for a batch: the unconstrained minimisers, their row
    values and whether every row holds exactly (NaN or inf anywhere -> not feasible)."""
    f = bf.admm
    dtype = f.G.dtype
    q, l, u = (jnp.asarray(v, dtype) for v in (q, l, u))
    x = -jnp.matmul(q, bf.P_inv, precision=_HI)  # P⁻¹ symmetric: (P⁻¹ qᵢ)ᵀ = qᵢᵀ P⁻¹
    Ax = jnp.matmul(x, f.A.T, precision=_HI)
    feasible = (
        jnp.all(jnp.isfinite(x), axis=-1) & jnp.all(l <= Ax, axis=-1) & jnp.all(Ax <= u, axis=-1)
    )
    return x, Ax, feasible


def _shortcut(bf: BatchFactors, q, x, Ax):
    """QPSolution and warm state of the exact pair (x_u, z = A x_u, y = 0)."""
    f = bf.admm
    y = jnp.zeros_like(Ax)
    q = jnp.asarray(q, x.dtype)
    prim, dual, _, _ = jax.vmap(lambda qi, xi, zi, yi: admm._residuals(f, qi, xi, zi, yi))(q, x, Ax, y)
    B = x.shape[0]
    sol = QPSolution(
        x=x,
        y=y,
        status=jnp.full((B,), QPStatus.SOLVED, jnp.int32),
        prim_res=prim,
        dual_res=dual,
        iters=jnp.zeros((B,), jnp.int32),
    )
    return sol, ADMMState(x, Ax, y)


def _where_rows(mask, a, b):
    """Row-wise select of two pytrees with a leading batch axis."""
    return jax.tree.map(lambda s, t: jnp.where(mask.reshape((-1,) + (1,) * (s.ndim - 1)), s, t), a, b)


def solve_batch(
    bf: BatchFactors,
    q,
    l,
    u,
    warm: ADMMState,
    *,
    iters: int = ADMMSettings.iters,
    capacity: int | None = None,
    fail_res: float = admm.FAIL_RES,
    max_iters: int | None = None,
    check_every: int = admm.CHECK_EVERY,
    precision=lax.Precision.HIGHEST,
    unroll: int = 1,
    active=None,
) -> BatchResult:
    """Solve B QPs of one structure: exact closed form where it is feasible, ADMM elsewhere.

    Args:
        bf: from :func:`batch_setup` (shared by the batch).
        q: (B, n); l, u: (B, m) (±inf allowed); warm: :class:`ADMMState` of (B, n),
            (B, m), (B, m), e.g. the previous call's ``BatchResult.warm``.
        iters, fail_res, max_iters, check_every, precision, unroll: of the ADMM
            solves, as in :func:`mcengine.qp.admm.admm_solve_usable`.
        capacity: rows of the ADMM buffer per pass (static). ``None`` or ``>= B``:
            one pass over the whole batch. Smaller values make a pass cheaper; a
            tick with more than ``capacity`` constrained episodes takes
            ⌈count / capacity⌉ passes and returns the same answers.
        active: optional (B,) bool, the episodes whose answer will be applied.
            An inactive episode (failed, parked) is never sent to ADMM: it takes no
            buffer row and no iterations; its answer is the unconstrained minimiser,
            ``usable`` False, ``used_admm`` False and its warm state the cold start.
            Default: all active.

    Returns:
        :class:`BatchResult` ``(sol, warm, usable, used_admm)``. Never raises on bad
        data: a NaN in an episode's data sends it to ADMM, whose answer is NON_FINITE
        (unusable), and leaves the other episodes untouched.
    """
    f = bf.admm
    B = q.shape[0]
    cap = B if capacity is None else max(1, min(int(capacity), B))
    x_u, Ax, feasible = unconstrained_batch(bf, q, l, u)
    sol, state = _shortcut(bf, q, x_u, Ax)
    ok = jnp.all(jnp.isfinite(x_u), axis=-1)  # equal to True on every shortcut row
    need = ~feasible
    if active is not None:
        active = jnp.asarray(active, bool)
        need = need & active
        ok = ok & active
    dtype = f.G.dtype
    q, l, u = (jnp.asarray(v, dtype) for v in (q, l, u))
    warm = jax.tree.map(lambda a: jnp.asarray(a, dtype), warm)

    def solve(qb, lb, ub, wb, ext):  # ext: rows whose answer is used (may extend)
        return jax.vmap(
            lambda qi, li, ui, wi, ei: admm.admm_solve_usable(
                f, qi, li, ui, wi, iters, fail_res, max_iters=max_iters,
                check_every=check_every, precision=precision, unroll=unroll, extend=ei,
            )
        )(qb, lb, ub, wb, ext)

    if cap == B:
        s_a, w_a, ok_a = solve(q, l, u, warm, need)
        sol = _where_rows(need, s_a, sol)
        state = _where_rows(need, w_a, state)
        ok = jnp.where(need, ok_a, ok)
    else:

        def cond(carry):
            return jnp.any(carry[0])

        def body(carry):
            remaining, sol, state, ok = carry
            (idx,) = jnp.nonzero(remaining, size=cap, fill_value=B)  # B: an empty slot
            take = lambda a: jnp.take(a, idx, axis=0, mode="clip")  # noqa: E731
            s_a, w_a, ok_a = solve(take(q), take(l), take(u), jax.tree.map(take, warm), idx < B)
            put = lambda dst, src: dst.at[idx].set(src, mode="drop")  # noqa: E731
            sol = jax.tree.map(put, sol, s_a)
            state = jax.tree.map(put, state, w_a)
            ok = put(ok, ok_a)
            return put(remaining, jnp.zeros((cap,), bool)), sol, state, ok

        _, sol, state, ok = lax.while_loop(cond, body, (need, sol, state, ok))

    state = _where_rows(ok, state, jax.tree.map(jnp.zeros_like, state))
    return BatchResult(sol, state, ok, need)


__all__ = ["BatchFactors", "BatchResult", "batch_setup", "solve_batch", "unconstrained_batch"]
