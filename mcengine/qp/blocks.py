"""Separable QPs: independent blocks of variables and rows, each solved on its own.

A QP ``min ½ xᵀPx + qᵀx  s.t.  l ≤ Ax ≤ u`` separates when its variables fall into
groups that no entry of ``P`` and no row of ``A`` connects: then it is several
independent QPs, and its optimum is theirs side by side. The 3-DOF coupled MPC is such a
QP (``mpc.build_coupled``): the axial inputs ``U_z`` with their box and relative-velocity
rows, and the lateral inputs ``U_x, U_y`` (with the slack, soft) with theirs and the
shear-octagon rows, 25 variables and 50 rows beside 50 (75) and 250 (275).

Solving each block with :func:`mcengine.qp.batch.solve_batch` changes what runs, not
what is solved: the shortcut, the exact active-set tier and ADMM each see a block's
smaller matrices, and a block that the shortcut or the tier answers exactly needs no
ADMM while another block of the same QP does. Where ADMM runs, its iterates are those
of the block's own problem (its own Ruiz scaling and cost scale), so an ADMM answer
differs from the unsplit ADMM's by the ADMM's own accuracy (the JAX-vs-CPU equivalence
tolerances cover it); an exact answer (shortcut or tier) is the same optimum.

The episode's answer combines its blocks': usable where every block's is, solved with
ADMM where any block was, its status the first block's that is not SOLVED (else
SOLVED), its residuals and iterations the largest. An unusable answer resets the whole
episode's warm start, as :func:`~mcengine.qp.batch.solve_batch` does for one block.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from mcengine.qp import batch
from mcengine.qp.admm import ADMMState
from mcengine.qp.types import QPSolution, QPStatus

Blocks = tuple  # ((variables, rows), ...): each a tuple of ints, in increasing order


def separable_blocks(P, A) -> Blocks:
    """The QP's independent blocks (host NumPy; static): connected components of the graph
    whose nodes are the variables and the rows, a variable joined to another where ``P``
    couples them and to a row where ``A`` uses it. Ordered by their first variable; a row
    with no nonzero (it constrains nothing) goes with the first block. One block: the QP
    does not separate."""
    P, A = np.asarray(P), np.asarray(A)
    n, m = P.shape[0], A.shape[0]
    pi, pj = np.nonzero(P)
    ai, aj = np.nonzero(A)
    i = np.concatenate([pi, n + ai])
    j = np.concatenate([pj, aj])
    graph = coo_matrix((np.ones(i.size), (i, j)), shape=(n + m, n + m))
    _, label = connected_components(graph, directed=False)
    var_label = label[:n]
    first = {}  # component -> its block's position, by first variable
    for lab in var_label:
        first.setdefault(lab, len(first))
    row_block = np.array([first.get(lab, 0) for lab in label[n:]], dtype=int)
    var_block = np.array([first[lab] for lab in var_label], dtype=int)
    return tuple(
        (tuple(int(v) for v in np.nonzero(var_block == b)[0]), tuple(int(r) for r in np.nonzero(row_block == b)[0]))
        for b in range(len(first))
    )


def block_matrices(P, A, blocks: Blocks):
    """Each block's ``(P_b, A_b)`` (host NumPy)."""
    P, A = np.asarray(P), np.asarray(A)
    return tuple((P[np.ix_(v, v)], A[np.ix_(r, v)]) for v, r in blocks)


def empty_caches(blocks: Blocks, dtype=None, pinned: int = 0) -> tuple:
    """One episode's factor caches (:func:`mcengine.qp.batch.empty_cache`), one per block."""
    return tuple(batch.empty_cache(len(v), len(r), dtype, pinned) for v, r in blocks)


def solve_blocks(
    factors: tuple, blocks: Blocks, q, l, u, warm: ADMMState, *, cache=None, **kwargs
) -> batch.BatchResult:
    """:func:`mcengine.qp.batch.solve_batch` on each block of a batch of separable QPs.

    ``factors``: one :class:`~mcengine.qp.batch.BatchFactors` per block (of
    :func:`block_matrices`); ``q``, ``l``, ``u``, ``warm``: the whole QPs' (leading axis
    B); ``cache``: one :class:`~mcengine.qp.batch.FactorCache` per block, or None;
    ``kwargs``: :func:`~mcengine.qp.batch.solve_batch`'s (``active``, ``iters``,
    ``capacity``, ...). Returns the whole QPs' :class:`~mcengine.qp.batch.BatchResult`
    (its ``cache`` the blocks' tuple, ``block_used_admm`` each block's ``used_admm``)."""
    B, n = q.shape
    m = l.shape[-1]
    dtype = factors[0].admm.G.dtype
    x, x_warm = jnp.zeros((B, n), dtype), jnp.zeros((B, n), dtype)
    y, z_warm, y_warm = (jnp.zeros((B, m), dtype) for _ in range(3))
    status = jnp.full((B,), QPStatus.SOLVED, jnp.int32)
    prim = dual = jnp.zeros((B,), dtype)
    iters = jnp.zeros((B,), jnp.int32)
    usable, used = jnp.ones((B,), bool), jnp.zeros((B,), bool)
    caches, block_used = [], []
    for b, ((v, r), bf) in enumerate(zip(blocks, factors)):
        vi, ri = np.asarray(v), np.asarray(r)
        res = batch.solve_batch(
            bf,
            q[:, vi],
            l[:, ri],
            u[:, ri],
            ADMMState(warm.x[:, vi], warm.z[:, ri], warm.y[:, ri]),
            cache=None if cache is None else cache[b],
            **kwargs,
        )
        s = res.sol
        x, y = x.at[:, vi].set(s.x), y.at[:, ri].set(s.y)
        x_warm = x_warm.at[:, vi].set(res.warm.x)
        z_warm, y_warm = z_warm.at[:, ri].set(res.warm.z), y_warm.at[:, ri].set(res.warm.y)
        status = jnp.where(status == QPStatus.SOLVED, s.status, status)
        prim, dual = jnp.maximum(prim, s.prim_res), jnp.maximum(dual, s.dual_res)
        iters = jnp.maximum(iters, s.iters)
        usable, used = usable & res.usable, used | res.used_admm
        block_used.append(res.used_admm)
        caches.append(res.cache)
    state = ADMMState(x_warm, z_warm, y_warm)
    state = batch._where_rows(usable, state, jax.tree.map(jnp.zeros_like, state))
    sol = QPSolution(x, y, status, prim, dual, iters)
    return batch.BatchResult(sol, state, usable, used, None if cache is None else tuple(caches), tuple(block_used))


__all__ = ["Blocks", "block_matrices", "empty_caches", "separable_blocks", "solve_blocks"]
