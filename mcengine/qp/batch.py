"""Batch QP solve with the exact unconstrained shortcut.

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

Where the unconstrained minimiser is infeasible, the **active-set tier** guesses
which rows are active (the previous answer's, plus the violated ones), solves the
equality-constrained QP those rows define in closed form (one K×K Cholesky of a
principal block of ``A P⁻¹ Aᵀ``; on :data:`INVERSE_PLATFORMS` also that block's inverse,
and the solves are products with it) and accepts the answer only where the KKT
conditions hold to rounding, which makes it the exact optimum; a rejected guess is
corrected (drop wrong-sign rows, add violated ones) for up to ``active_rounds``
guesses (:func:`_active_set_guess`). On the shipped 1-DOF workloads this takes all
but ~1e-4 of the constrained ticks.

The remaining episodes (``used_admm``) run the warm-started fixed-iteration ADMM
with the usability rule, :func:`mcengine.qp.admm.admm_solve_usable`. Under ``vmap``
a branch does not skip work, so each tier's episodes are compacted instead
(:func:`_compacted`): their indices are gathered into a buffer of ``capacity`` rows
(``jnp.nonzero(size=capacity)``), solved vmapped and scattered back; if more than
``capacity`` episodes are left, a ``lax.while_loop`` takes further passes of
``capacity`` rows while more than an eighth of it is left, and a second one passes of
that eighth until none is left (so the answer never depends on ``capacity``, only the
time does), and a tier with no episode left costs two tests (one for a buffer under 8 rows).
``capacity >= B`` solves the full batch in one vmapped pass with a select (no gather).

Warm start: a shortcut or active-set episode's new state is the exact primal-dual pair in
OSQP's convention, ``(x, z, y) = (x_u, A x_u, 0)`` (or the tier's ``(x, A x, y)``) in unscaled variables (the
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
import numpy as np
from jax import lax

from mcengine.qp import admm
from mcengine.qp.admm import ADMMFactors, ADMMSettings, ADMMState
from mcengine.qp.types import QPSolution, QPStatus

_HI = lax.Precision.HIGHEST


class BatchFactors(NamedTuple):
    """What :func:`solve_batch` needs that depends only on (P, A, settings)."""

    admm: ADMMFactors
    P_inv: jax.Array  # (n, n) inverse of the unscaled P (the unconstrained minimiser)
    W: jax.Array  # (n, m) P⁻¹ Aᵀ (an active row's pull on the minimiser)
    S: jax.Array  # (m, m) A P⁻¹ Aᵀ (the active-set systems are its principal blocks)
    row_norm: jax.Array  # (m,) ‖Aᵢ‖₁ (the rounding scale of a row's value)


class FactorCache(NamedTuple):
    """Per episode, the last active set the tier accepted and its factor (leading axis B
    in a batch): a first guess equal to ``side`` reuses ``factor`` instead of factoring
    again. ``factor`` depends on the set alone, so the reuse changes no arithmetic."""

    side: jax.Array  # (m,) int8: the set's sides (+1 upper, −1 lower, 0 inactive); 2: no set yet
    idx: jax.Array  # (rows,) int32: its rows, as :func:`_factor` lists them
    # (rows, rows): the Cholesky factor of its shifted block of S, or on INVERSE_PLATFORMS
    # that block's inverse (_inverse)
    factor: jax.Array


def empty_cache(n: int, m: int, dtype=None, pinned: int = 0) -> FactorCache:
    """One episode's cache before any accepted set (``n`` variables, ``m`` rows; ``pinned``:
    :func:`active_rows`)."""
    rows = active_rows(n, m, pinned)
    dtype = dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    return FactorCache(jnp.full((m,), 2, jnp.int8), jnp.full((rows,), m, jnp.int32), jnp.eye(rows, dtype=dtype))


class BatchResult(NamedTuple):
    """One batch solve; every field has the leading batch axis B."""

    sol: QPSolution  # the answers (x: (B, n), y: (B, m), status/prim_res/dual_res/iters: (B,))
    warm: ADMMState  # the next warm start (cold where the answer is unusable)
    usable: jax.Array  # (B,) bool: the answer may be applied (admm.usable's rule)
    used_admm: jax.Array  # (B,) bool: the unconstrained minimiser was infeasible, ADMM ran
    cache: FactorCache | None = None  # the next factor cache (when one was given)
    # by blocks (:func:`mcengine.qp.blocks.solve_blocks`): each block's own ``used_admm``
    block_used_admm: tuple | None = None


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
    Aw = jnp.asarray(A).astype(wdt)
    W = P_inv @ Aw.T
    S = Aw @ W
    S = 0.5 * (S + S.T)
    dt = f.G.dtype
    return BatchFactors(f, P_inv.astype(dt), W.astype(dt), S.astype(dt), jnp.sum(jnp.abs(Aw), axis=1).astype(dt))


def unconstrained(bf: BatchFactors, q):
    """``(x_u, A x_u)`` for a batch of linear terms ``q`` (B, n): ``x_u = −P⁻¹q`` (linear in
    ``q``, so also the tangent of the minimiser, :mod:`mcengine.qp.implicit`)."""
    x = -jnp.matmul(q, bf.P_inv, precision=_HI)  # P⁻¹ symmetric: (P⁻¹ qᵢ)ᵀ = qᵢᵀ P⁻¹
    return x, jnp.matmul(x, bf.admm.A.T, precision=_HI)


def unconstrained_batch(bf: BatchFactors, q, l, u):
    """``(x_u, A x_u, feasible)`` for a batch: the unconstrained minimisers, their row
    values and whether every row holds exactly (NaN or inf anywhere -> not feasible)."""
    dtype = bf.admm.G.dtype
    q, l, u = (jnp.asarray(v, dtype) for v in (q, l, u))
    x, Ax = unconstrained(bf, q)
    feasible = jnp.all(jnp.isfinite(x), axis=-1) & jnp.all(l <= Ax, axis=-1) & jnp.all(Ax <= u, axis=-1)
    return x, Ax, feasible


def _shortcut(bf: BatchFactors, q, x, Ax, y=None):
    """QPSolution (SOLVED, 0 iterations) and warm state of an exact pair (x, z = A x, y);
    ``y`` defaults to 0 (the unconstrained minimiser)."""
    f = bf.admm
    y = jnp.zeros_like(Ax) if y is None else y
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


ACTIVE_ROUNDS = 6  # default guesses of the active-set tier (= ControllerParams.qp_active_set_rounds)
ACTIVE_ROWS = 48  # most active rows a guess may hold (fewer when n is smaller)
_WARM_ACTIVE = 1e-3  # a warm multiplier above this share of the largest marks its row active
_ROUND_TOL = 1e3  # rounding allowance of the KKT test, in units of eps times the row's scale
_SHIFT = 1e-10  # diagonal shift of a guess's factor, relative to S's largest diagonal (_factor)
_REFINE = 1  # iterative-refinement steps of a guess's solve with the shifted factor


def active_rows(n: int, m: int, pinned: int = 0) -> int:
    """Most active rows a guess may hold for ``n`` variables and ``m`` rows: ``ACTIVE_ROWS``,
    plus ``pinned``, the number of rows (the QP's last) that some episodes hold as
    equalities on top of their own active rows (a merged structure's pinned variables,
    :attr:`mcengine.control.family.QPSpec.pinned`; :func:`_block` lists them first)."""
    return min(ACTIVE_ROWS + pinned, n, m)


# jaxlib 0.10's CPU LAPACK kernels (potrf, trsm) split a batch whose flop estimate reaches
# this over the CPU thread pool and block until it is done; two executions doing that at
# once (one per CPU device, each holding a pool thread) wait for each other for ever
# (later jaxlib releases run every batch inline). So on the CPU a batch of factorisations or
# triangular solves is cut into chunks below it. Each matrix still goes through the same
# LAPACK routine on its own, so a chunked factorisation is that of one batched call, bit for
# bit, and so is a chunked inverse (INVERSE_PLATFORMS); a chunked guess solve (more than 86
# rows of a 48-row set, 319 of a 25-row one) also runs its products per chunk, which XLA may
# round differently.
_LAPACK_SPLIT_FLOP = 200_000

# Platforms whose tier solves a guess with its block's inverse (:func:`_inverse`) instead of
# two triangular solves with its factor per step; the answers agree to rounding. On a GPU the
# batched single-column triangular solves are a large share of the kernel time and products
# with the inverse are cheaper; on the CPU a solve with many columns is one matrix per LAPACK
# chunk (above), the inverse is no faster and its unrolled products compile longer, so CPUs
# keep the factor.
INVERSE_PLATFORMS = ("gpu",)


def _vmap_lapack(fn, flop: int, *args):
    """``jax.vmap(fn)(*args)``, in chunks of fewer than ``_LAPACK_SPLIT_FLOP`` flop
    (``flop``: jaxlib's estimate for one matrix) on the CPU, in one call elsewhere."""
    chunk = max(1, (_LAPACK_SPLIT_FLOP - 1) // max(1, int(flop)))
    if jax.default_backend() != "cpu" or args[0].shape[0] <= chunk:
        return jax.vmap(fn)(*args)
    return lax.map(lambda a: fn(*a), args, batch_size=chunk)


def _potrf_flop(rows: int) -> int:  # jaxlib's estimate for one Cholesky factorisation
    return rows**3 // 3


def _trsm_flop(rows: int) -> int:  # ... and for one triangular solve with one right-hand side
    return rows * rows


def _inverse_flop(rows: int) -> int:  # ... and the larger one for _factor then _inverse
    return max(_potrf_flop(rows), rows * _trsm_flop(rows))  # (a solve with rows columns)


def _first_guess(Ax_u, l, u, y_warm):
    """Rows' sides of the first active-set guess (+1 upper, −1 lower, 0 inactive): the
    previous answer's active rows (``|y_warm|`` above ``_WARM_ACTIVE`` of its largest:
    an ADMM answer's inactive multipliers are small but not zero), the rows the
    unconstrained minimiser violates, and every equality row."""
    side = jnp.where(Ax_u > u, 1, jnp.where(Ax_u < l, -1, marked_sides(y_warm)))
    return jnp.where(l == u, 1, side).astype(jnp.int32)


def marked_sides(y, exact=False):
    """The sides (+1 upper, −1 lower, 0 inactive) an answer's multipliers mark, by their
    sign (OSQP's convention: ``y > 0`` on an upper bound): the rows whose ``|y|`` is above
    ``_WARM_ACTIVE`` of the largest (an ADMM answer's inactive multipliers are small but not
    zero), or where ``exact`` (a bool, may be traced: the shortcut's or the tier's answer,
    whose inactive multipliers are zero) every row with a nonzero multiplier."""
    big = jnp.abs(y) > jnp.where(exact, 0.0, _WARM_ACTIVE * jnp.max(jnp.abs(y), initial=0.0))
    return jnp.where(big & (y > 0), 1, jnp.where(big & (y < 0), -1, 0)).astype(jnp.int32)


def _factor(bf: BatchFactors, side, rows: int, pinned: int = 0):
    """The active rows of a guess and the Cholesky factor of their block of ``S``:
    ``(idx, L)``. ``idx`` holds the active rows' indices in order, padded with ``m``
    (no row); the padding's block is the identity. ``L`` depends on the set alone
    (``S`` is shared), so it (or its :func:`_inverse`) can be kept and reused
    (:class:`FactorCache`); a set with more than ``rows`` rows keeps its first ``rows``
    (the guess is then rejected).

    ``L`` is the factor of the block with its diagonal raised by ``δ``
    (:func:`_shift`); :func:`_solve_guess` removes the shift's error by iterative
    refinement. Unshifted, a dependent guess (three facet rows of one predicted step in
    the 3-DOF MPC: eight rows of rank two) gave a non-finite factor, every multiplier
    failed its sign test, the correction dropped every row, the next one added them all
    again, and the rounds alternated between the two until ADMM took over. Shifted, the
    multipliers stay finite and the correction drops the wrong-sign rows. (A shift within
    rounding, ``rows·eps·max diag S`` without refinement, kept the factor finite too but
    moved the answers of ill-conditioned axial sets past the KKT test's tolerance.)"""
    idx, M = _block(bf, side, rows, pinned)
    # S is exactly symmetric (batch_setup), so is M, and jnp.linalg.cholesky's
    # symmetrisation (M + Mᵀ)/2 would return M bit for bit: skipped
    return idx, lax.linalg.cholesky(M, symmetrize_input=False)


def _block(bf: BatchFactors, side, rows: int, pinned: int = 0):
    """A guess's rows ``idx`` and their shifted block of ``S`` (:func:`_factor`). The last
    ``pinned`` rows (those a merged structure's episodes may pin, :func:`active_rows`) are
    listed first, so a set cut at ``rows`` keeps them: without them its answer is not the
    pinned QP's, and the corrections from it do not lead to that QP's set."""
    m = side.shape[0]
    if pinned:
        order = np.concatenate([np.arange(m - pinned, m), np.arange(m - pinned), [m]])
        (j,) = jnp.nonzero(side[order[:-1]] != 0, size=rows, fill_value=m)
        idx = jnp.asarray(order, jnp.int32)[j]
    else:
        (idx,) = jnp.nonzero(side != 0, size=rows, fill_value=m)
    valid = idx < m
    ic = jnp.minimum(idx, m - 1)
    # one gather of the block's elements (written as S[ic][:, ic], XLA:CPU fuses two gathers
    # and two transposes, slower)
    M = jnp.where(valid[:, None] & valid[None, :], bf.S[ic[:, None], ic[None, :]], jnp.eye(rows, dtype=bf.S.dtype))
    return idx.astype(jnp.int32), M + _shift(bf) * jnp.eye(rows, dtype=M.dtype)


def _inverse(L):
    """The inverse of the shifted block whose Cholesky factor is ``L`` (:func:`_factor`),
    as ``L⁻ᵀ L⁻¹``: one triangular solve with the identity's ``rows`` columns and one
    product (:data:`INVERSE_PLATFORMS`; a ``cho_solve`` with the identity would make two
    such solves, each a costly kernel on a GPU). A guess's solves
    (:func:`_solve_guess`) are then products with it, and a cached set's guess needs no
    library call at all. The product runs at full precision (no TF32 for float32)."""
    eye = jnp.eye(L.shape[-1], dtype=L.dtype)
    Li = lax.linalg.triangular_solve(L, eye, left_side=True, lower=True)
    return jnp.matmul(Li.mT, Li, precision=lax.Precision.HIGHEST)


def _product(M, v):
    """``M @ v`` as a sum of columns in a fixed order. A dot or a reduction rounds by
    the memory layout XLA gives ``M``, which for a fresh inverse (the solver library's
    column-major result) is not that of a cached one, so on the CPU the cache changed the
    last bits; this sum rounds the same for any layout (tested on the CPU)."""
    out = M[:, 0] * v[0]
    for j in range(1, M.shape[-1]):
        out = out + M[:, j] * v[j]
    return out


# Platforms where a guess's inverse is formed by one Pallas kernel (Gauss–Jordan,
# :mod:`mcengine.qp.pallas_inverse`) instead of the Cholesky factor, a triangular solve and a
# product (:func:`_inverse`): three library calls, a quarter of the 1-DOF step's kernel time
# at 120 episodes on one H200. Off until measured faster in the closed loop
# (``benchmarks/loop_forms.py --forms ...,inverse_kernel``).
INVERSE_KERNEL_PLATFORMS: tuple[str, ...] = ()


def _guess_factor(bf: BatchFactors, side, rows: int, inverse: bool, pinned: int = 0):
    """A guess's rows and what its solves use: :func:`_factor`'s ``(idx, L)``, or with
    ``inverse`` ``(idx, _inverse(L))`` (on :data:`INVERSE_KERNEL_PLATFORMS` the inverse of
    :func:`_block` by the kernel)."""
    if inverse and jax.default_backend() in INVERSE_KERNEL_PLATFORMS:
        from mcengine.qp import pallas_inverse

        idx, M = _block(bf, side, rows, pinned)
        return idx, pallas_inverse.inverse(M)
    idx, L = _factor(bf, side, rows, pinned)
    return idx, _inverse(L) if inverse else L


def _shift(bf: BatchFactors):
    """The diagonal shift of a guess's factor (:func:`_factor`): ``_SHIFT`` times ``S``'s
    largest diagonal. (In float32, whose eps is 1.2e-7, the shift is below the rounding
    of the larger diagonal entries, so there a dependent guess can still stall the rounds.)"""
    return _SHIFT * jnp.max(jnp.diagonal(bf.S))


def equality_solution(bf: BatchFactors, x_u, Ax_u, b, idx, F, rows: int, inverse: bool = False):
    """The minimiser of one QP's objective with the rows ``idx`` (padded with ``m``) held
    at ``b``: ``(x, A x, y)``, ``x = x_u − W_K λ`` with ``S_KK λ = A_K x_u − b_K``, solved with
    the rows' shifted factor ``F`` (:func:`_factor`; with ``inverse`` its :func:`_inverse`)
    and ``_REFINE`` steps of iterative refinement. Linear in ``(x_u, Ax_u, b)`` for given
    rows and factor, so it also gives the optimum's derivative at an active set
    (:mod:`mcengine.qp.implicit`)."""
    m = b.shape[0]
    valid = idx < m
    ic = jnp.minimum(idx, m - 1)
    Wk = bf.W[:, ic]
    lam = jnp.zeros((rows,), x_u.dtype)
    x, Ax = x_u, Ax_u
    for _ in range(1 + _REFINE):  # λ and its refinements: S_KK d = A_K x − b_K at the current x
        r = jnp.where(valid, Ax[ic] - b[ic], 0.0)
        d = jnp.where(valid, _product(F, r) if inverse else jax.scipy.linalg.cho_solve((F, True), r), 0.0)
        lam = lam + d
        x = x - jnp.matmul(Wk, d, precision=_HI)
        Ax = jnp.matmul(bf.admm.A, x, precision=_HI)
    return x, Ax, jnp.zeros((m,), x_u.dtype).at[idx].set(lam, mode="drop")


def _solve_guess(bf: BatchFactors, x_u, Ax_u, l, u, side, idx, F, rows: int, inverse: bool = False):
    """One QP's candidate optimum for one guess of its active set, given its rows and
    their shifted block's factor ``F`` (:func:`_factor`), or with ``inverse`` that
    block's :func:`_inverse`: ``(x, Ax, y, accepted, next_side)``.

    A guess gives each row a side (+1 upper, −1 lower, 0 inactive); the rows on a side
    hold as equalities, ``A_K x = b_K``, so ``x = x_u − W_K λ`` with
    ``S_KK λ = A_K x_u − b_K`` (``W = P⁻¹Aᵀ``, ``S = A P⁻¹ Aᵀ``; ``S_KK`` is positive
    definite exactly when the active rows are independent), solved with the shifted
    factor (or inverse) and ``_REFINE`` steps of iterative refinement (the residual
    ``A_K x_u − b_K − S_KK λ`` is ``A_K x − b_K`` at the candidate ``x``). The
    pair ``(x, y)``, ``y_K = λ``, satisfies the KKT conditions of the QP, and is
    therefore its unique optimum, when every row holds, every active row holds with
    equality and every multiplier has its side's sign (OSQP's convention: ``y > 0`` on
    an upper bound), each up to rounding (``_ROUND_TOL``·eps·scale): then it is
    accepted. A guess with more than ``rows`` active rows, a dependent set (whose
    multipliers are not unique) or a non-finite value is not. ``next_side`` is the
    primal–dual active-set correction of a rejected guess (drop wrong-sign rows, add
    violated ones).
    """
    eps = jnp.finfo(x_u.dtype).eps
    eq = l == u
    act = side != 0
    b = jnp.where(side > 0, u, l)
    x, Ax, y = equality_solution(bf, x_u, Ax_u, b, idx, F, rows, inverse)
    tol = _ROUND_TOL * eps * (bf.row_norm * jnp.max(jnp.abs(x)) + jnp.abs(jnp.where(act, b, 0.0)))
    tol_y = _ROUND_TOL * eps * jnp.max(jnp.abs(y), initial=1.0)
    dual_ok = eq | (side * y >= -tol_y)
    # every row within its bounds (NaN bounds fail), the active ones at their bound
    held = (l - tol <= Ax) & (Ax <= u + tol) & (~act | (jnp.abs(Ax - b) <= tol))
    ok = (jnp.sum(act) <= rows) & jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y)) & jnp.all(held) & jnp.all(dual_ok)
    new = jnp.where(act & ~dual_ok, 0, side)
    new = jnp.where(~act & (Ax > u + tol), 1, jnp.where(~act & (Ax < l - tol), -1, new))
    return x, Ax, y, ok, jnp.where(eq, 1, new).astype(side.dtype)


def _active_set_guess(bf: BatchFactors, x_u, Ax_u, l, u, side, rows: int, inverse: bool = False):
    """:func:`_solve_guess` with the guess's factor (or inverse) computed afresh."""
    idx, F = _guess_factor(bf, side, rows, inverse)
    return _solve_guess(bf, x_u, Ax_u, l, u, side, idx, F, rows, inverse)


def _active_set_one(bf: BatchFactors, x_u, Ax_u, l, u, y_warm, rounds: int, rows: int, inverse: bool = False):
    """Up to ``rounds`` guesses for one QP from :func:`_first_guess`: ``(x, Ax, y, accepted)``
    (for tests and single QPs; :func:`solve_batch` runs each round on the rejected rows only)."""
    side = _first_guess(Ax_u, l, u, y_warm)
    x, Ax, y, ok, side = _active_set_guess(bf, x_u, Ax_u, l, u, side, rows, inverse)
    for _ in range(rounds - 1):
        x2, Ax2, y2, ok2, side2 = _active_set_guess(bf, x_u, Ax_u, l, u, side, rows, inverse)
        x, Ax, y = (jnp.where(ok, a, b) for a, b in ((x, x2), (Ax, Ax2), (y, y2)))
        side = jnp.where(ok, side, side2)
        ok = ok | ok2
    return x, Ax, y, ok


def _where_rows(mask, a, b):
    """Row-wise select of two pytrees with a leading batch axis."""
    return jax.tree.map(lambda s, t: jnp.where(mask.reshape((-1,) + (1,) * (s.ndim - 1)), s, t), a, b)


_SMALL_PASS = 8  # the last passes of a tier take a buffer of cap // _SMALL_PASS rows (_compacted)

# Loop forms by platform (:func:`solve_batch`'s ``small_passes`` and ``whole_tier``). On a GPU
# every trip of a data-dependent ``lax.while_loop`` copies its test to the host and waits for
# it (XLA's while loop without a known trip count; a scan's or fori_loop's runs on the device).
# On LOOP_PLATFORMS a buffer of at most ``ONE_LOOP_ROWS`` rows takes one loop of full passes
# (no small passes: one test fewer a tier), and a batch of at most ``WHOLE_TIER_ROWS``
# episodes runs the active-set tier (its cached sets and its rounds) on the whole batch with
# a select, no loop at all (the ADMM keeps its loop: its iterations on every row would cost
# more than the test). The answers are the same in every form (the passes never change them;
# tests/test_plant_trim.py). The thresholds are measured (one H200, 2026-12-24, 1-DOF
# ablation workload, ``benchmarks/loop_forms.py``, ms a control step, two loops / one loop /
# whole tier): batch 120 1.20 / 1.09 / 0.87, 1 000 1.44 / 1.23 / 1.31, 10 000 1.91 / 1.94 /
# 5.87 (buffer 2 500). So one loop up to the largest buffer measured, the whole tier below
# the crossover between 120 and 1 000. CPUs keep the two loops everywhere.
LOOP_PLATFORMS = ("gpu",)
ONE_LOOP_ROWS = 2_500
WHOLE_TIER_ROWS = 256
# In the whole-tier form, on a QP of at most LOOPED_ROUNDS_ROWS rows, the rounds after the
# first LOOPED_ROUNDS_AFTER run in one ``lax.while_loop`` that stops when no episode needs
# another: one test a tick, read back to the host, instead of the remaining rounds' kernels
# (None: every round unrolled). Measured (one H200, 2026-12-25, ``benchmarks/loop_forms.py``,
# ms a control step, unrolled / after one / after two): the 1-DOF ablation at 120 episodes
# (50 rows; round 2 needed on 15 % of the ticks, round 3 on 0.3 %) 0.82-0.89 / 0.47 / 0.55;
# noise.yaml's merged QP at 150 (325 rows; rounds 2-5 needed on nearly every tick)
# 2.31 / - / 2.46. So small QPs loop after the first round, large ones keep the rounds
# unrolled; the answers are the same either way.
LOOPED_ROUNDS_AFTER: int | None = 1
LOOPED_ROUNDS_ROWS = 100


def loop_forms(batch: int, cap: int, platform: str | None = None) -> tuple[bool, bool]:
    """``(small_passes, whole_tier)`` for a batch of ``batch`` rows and a buffer of ``cap``
    on ``platform`` (default: JAX's default backend): see :data:`LOOP_PLATFORMS`."""
    platform = jax.default_backend() if platform is None else platform
    if platform not in LOOP_PLATFORMS:
        return True, False
    return cap > ONE_LOOP_ROWS, batch <= WHOLE_TIER_ROWS


def _compacted(fn, mask, cap: int, inputs, outputs, extra=None, small_passes: bool = True):
    """``fn`` on the rows where ``mask`` holds, ``cap`` rows per pass, scattered into ``outputs``.

    ``fn(*rows, valid)`` maps a batch of input rows (and a (b,) bool of the rows that are
    real) to a pytree shaped like ``outputs`` with that batch. Under ``vmap`` a branch
    does not skip work, so the masked rows are gathered into a buffer of ``cap`` rows
    (``jnp.nonzero(size=cap)``); a ``lax.while_loop`` takes further passes while more
    than ``cap // _SMALL_PASS`` are left and a second one passes of that size while any
    is left (the last rows do not pay for a full buffer), so the answer never depends on
    ``cap``, only the time does, and a tick with no masked row costs two tests (one when
    ``cap < _SMALL_PASS``).
    ``cap >= B``: one pass over the whole batch with a select. ``small_passes=False``: one
    loop of ``cap``-row passes only (one test fewer a call; :data:`LOOP_PLATFORMS`).

    ``extra``: a second pytree of outputs, written only on the rows that ``fn`` flags:
    ``fn`` then returns ``(res, (write, extra_rows))`` and the call ``(outputs, extra)``.
    ``extra`` is never read back (the factor cache: not passing it as an input too lets the
    loop update it in place; read and written, XLA copied all of it every pass).
    """
    B = mask.shape[0]
    if cap >= B:
        res = fn(*inputs, mask)
        if extra is None:
            return _where_rows(mask, res, outputs)
        res, (write, ex) = res
        return _where_rows(mask, res, outputs), _where_rows(mask & write, ex, extra)

    def body(size):
        def one_pass(carry):
            remaining, out, ex = carry
            (idx,) = jnp.nonzero(remaining, size=size, fill_value=B)  # B: an empty slot
            rows = jax.tree.map(lambda a: jnp.take(a, idx, axis=0, mode="clip"), inputs)
            res = fn(*rows, idx < B)
            if extra is not None:
                res, (write, ex_rows) = res
                at = jnp.where(write, idx, B)
                ex = jax.tree.map(lambda dst, src: dst.at[at].set(src, mode="drop"), ex, ex_rows)
            out = jax.tree.map(lambda dst, src: dst.at[idx].set(src, mode="drop"), out, res)
            return remaining.at[idx].set(False, mode="drop"), out, ex

        return one_pass

    # full passes while more than a small pass's rows are left, then small passes
    small = max(1, cap // _SMALL_PASS) if small_passes else cap
    carry = (mask, outputs, extra)
    if small < cap:
        carry = lax.while_loop(lambda c: jnp.sum(c[0]) > small, body(cap), carry)
    _, out, ex = lax.while_loop(lambda c: jnp.any(c[0]), body(small), carry)
    return out if extra is None else (out, ex)


KERNELS = ("jnp", "pallas")  # what may run the ADMM's fixed iterations (controller.qp_kernel)


def iterate_fn(kernel: str):
    """The ``iterate`` of :func:`mcengine.qp.admm.admm_solve_usable` for ``kernel``: None
    (``admm._iterate``, XLA operations) for ``"jnp"``, :func:`mcengine.qp.pallas_admm.iterate`
    for ``"pallas"`` (imported only then)."""
    if kernel == "jnp":
        return None
    if kernel == "pallas":
        from mcengine.qp import pallas_admm

        return pallas_admm.iterate
    raise ValueError(f"qp kernel must be one of {KERNELS}, got {kernel!r}")


def solve_batch(
    bf: BatchFactors,
    q,
    l,
    u,
    warm: ADMMState,
    *,
    iters: int = admm.ITERS,
    capacity: int | None = None,
    fail_res: float = admm.FAIL_RES,
    max_iters: int | None = None,
    check_every: int = admm.CHECK_EVERY,
    precision=lax.Precision.HIGHEST,
    unroll: int = 1,
    active=None,
    active_rounds: int = ACTIVE_ROUNDS,
    cache: FactorCache | None = None,
    inverse: bool | None = None,
    kernel: str = "jnp",
    small_passes: bool | None = None,
    whole_tier: bool | None = None,
    pinned: int = 0,
    looped_rounds_after: int | None = None,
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
        active_rounds: guesses of the active-set tier (:func:`_active_set_one`) for the
            episodes whose unconstrained minimiser is infeasible, before ADMM; an
            accepted guess is the exact optimum (status SOLVED, iters 0) and that
            episode skips ADMM. 0: off (every such episode runs ADMM).
        cache: optional :class:`FactorCache` of (B, ...) leaves (from :func:`empty_cache`
            broadcast, or the previous call's ``BatchResult.cache``). Before the rounds,
            the episodes whose first guess is their cached set are solved with its
            factor or inverse (no Cholesky), compacted like the rounds; an accepted
            guess of a round replaces the episode's cached set. The answers are those
            without the cache (the factor of a set is the same however it was obtained,
            and the inverse's products round the same for any layout: :func:`_product`).
        inverse: whether the tier solves each guess with its block's inverse
            (:func:`_inverse`) instead of its Cholesky factor; None: on
            :data:`INVERSE_PLATFORMS` only. A cache holds what this choice computes.
        kernel: what runs the ADMM's fixed iterations (:func:`iterate_fn`): ``"jnp"``
            (default) or ``"pallas"`` (one Pallas kernel per pass over the buffer).
        small_passes, whole_tier: the loops' form (:func:`loop_forms`; None: by the batch,
            the buffer and the platform): the tiers' last passes with a smaller buffer,
            and the active-set tier on the whole batch without a loop. Neither changes
            an answer.
        pinned: rows some episodes hold as equalities besides their own active rows: a
            guess may hold this many more (:func:`active_rows`; the cache's size).
        looped_rounds_after: in the whole-tier form, the rounds after this many run in a
            ``while`` loop that stops once no episode needs another; None:
            :data:`LOOPED_ROUNDS_AFTER` on :data:`LOOP_PLATFORMS` for a QP of at most
            :data:`LOOPED_ROUNDS_ROWS` rows (every round unrolled otherwise). It changes no
            answer.

    Returns:
        :class:`BatchResult` ``(sol, warm, usable, used_admm)``. Never raises on bad
        data: a NaN in an episode's data sends it to ADMM, whose answer is NON_FINITE
        (unusable), and leaves the other episodes untouched.
    """
    f = bf.admm
    B = q.shape[0]
    cap = B if capacity is None else max(1, min(int(capacity), B))
    forms = loop_forms(B, cap)
    small_passes = forms[0] if small_passes is None else bool(small_passes)
    whole_tier = forms[1] if whole_tier is None else bool(whole_tier)
    tier_cap = B if whole_tier else cap
    x_u, Ax, feasible = unconstrained_batch(bf, q, l, u)
    ok = jnp.all(jnp.isfinite(x_u), axis=-1)  # equal to True on every shortcut row
    need = ~feasible
    if active is not None:
        active = jnp.asarray(active, bool)
        need = need & active
        ok = ok & active
    dtype = f.G.dtype
    q, l, u = (jnp.asarray(v, dtype) for v in (q, l, u))
    warm = jax.tree.map(lambda a: jnp.asarray(a, dtype), warm)
    xs, Axs, ys = x_u, Ax, jnp.zeros_like(Ax)  # each row's exact pair so far (y = 0: x_u's)
    if active_rounds > 0:
        rows = active_rows(x_u.shape[-1], l.shape[-1], pinned)
        side = jax.vmap(_first_guess)(Ax, l, u, warm.y)

        if inverse is None:
            inverse = jax.default_backend() in INVERSE_PLATFORMS

        def guesses(*a):  # _solve_guess over a batch of rows, given their factors
            one = lambda *b: _solve_guess(bf, *b, rows, inverse)  # noqa: E731
            return jax.vmap(one)(*a) if inverse else _vmap_lapack(one, _trsm_flop(rows), *a)

        none = jnp.zeros_like(need)
        if cache is not None:
            # a first guess equal to the episode's last accepted set reuses its factor
            hit = need & jnp.all(side == cache.side, axis=-1)

            def cached(x_ub, Axb, lb, ub, sb, ib, Fb, _valid):
                return guesses(x_ub, Axb, lb, ub, sb, ib, Fb)

            xs, Axs, ys, acc, side = _compacted(
                cached,
                hit,
                tier_cap,
                (x_u, Ax, l, u, side, cache.idx, cache.factor),
                (xs, Axs, ys, none, side),
                small_passes=small_passes,
            )
            acc = acc & hit
            ok = ok | acc
            need = need & ~acc

        def exact(x_ub, Axb, lb, ub, sb, _valid):
            ib, Fb = _vmap_lapack(
                lambda s_: _guess_factor(bf, s_, rows, inverse, pinned),
                _inverse_flop(rows) if inverse else _potrf_flop(rows),
                sb,
            )
            xa, Axa, ya, acc, nxt = guesses(x_ub, Axb, lb, ub, sb, ib, Fb)
            res = (xa, Axa, ya, acc, nxt)
            if cache is None:
                return res
            # an accepted set becomes the episode's cached one
            return res, (acc, FactorCache(sb.astype(jnp.int8), ib, Fb))

        # each round on the rows still without an answer; an accepted row takes the exact
        # pair, a rejected one keeps its placeholder (ADMM overwrites it) and its next guess.
        # Unrolled: a lax.while_loop over the rounds (one compiled round, none once every
        # row is answered) runs slower on the CPU and compiles no faster.
        def one_round(xs, Axs, ys, side, cache, ok, need):
            out = _compacted(
                exact, need, tier_cap, (x_u, Ax, l, u, side), (xs, Axs, ys, none, side), cache, small_passes
            )
            (xs, Axs, ys, acc, side), cache = out if cache is not None else (out, None)
            acc = acc & need
            return xs, Axs, ys, side, cache, ok | acc, need & ~acc

        rounds = int(active_rounds)
        small_qp = l.shape[-1] <= LOOPED_ROUNDS_ROWS
        if looped_rounds_after is None and jax.default_backend() in LOOP_PLATFORMS and small_qp:
            looped_rounds_after = LOOPED_ROUNDS_AFTER
        unrolled = rounds if looped_rounds_after is None or not whole_tier else min(rounds, looped_rounds_after)
        carry = (xs, Axs, ys, side, cache, ok, need)
        for _ in range(unrolled):
            carry = one_round(*carry)
        if unrolled < rounds:
            carry = lax.while_loop(
                lambda c: (c[0] < rounds) & jnp.any(c[-1]),
                lambda c: (c[0] + 1, *one_round(*c[1:])),
                (jnp.asarray(unrolled, jnp.int32), *carry),
            )[1:]
        xs, Axs, ys, side, cache, ok, need = carry
    # the residuals and warm states of every exact pair at once, on the full batch
    sol, state = _shortcut(bf, q, xs, Axs, ys)
    iterate = iterate_fn(kernel)

    def solve(qb, lb, ub, wb, ext):  # ext: rows whose answer is used (may extend)
        return jax.vmap(
            lambda qi, li, ui, wi, ei: admm.admm_solve_usable(
                f,
                qi,
                li,
                ui,
                wi,
                iters,
                fail_res,
                max_iters=max_iters,
                check_every=check_every,
                precision=precision,
                unroll=unroll,
                extend=ei,
                iterate=iterate,
            )
        )(qb, lb, ub, wb, ext)

    sol, state, ok = _compacted(solve, need, cap, (q, l, u, warm), (sol, state, ok), small_passes=small_passes)
    state = _where_rows(ok, state, jax.tree.map(jnp.zeros_like, state))
    return BatchResult(sol, state, ok, need, cache)


__all__ = [
    "BatchFactors",
    "BatchResult",
    "FactorCache",
    "batch_setup",
    "empty_cache",
    "solve_batch",
    "unconstrained_batch",
]
