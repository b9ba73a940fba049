"""The inverse of an active-set guess's shifted block as one Pallas kernel (issue 39).

On GPUs the active-set tier solves each guess with its block's inverse
(:data:`mcengine.qp.batch.INVERSE_PLATFORMS`), formed from a batched Cholesky factorisation
(cuSOLVER), a triangular solve with the identity (cuBLAS) and a product: three library
calls, each several small kernels, which at 120 episodes were a quarter of the 1-DOF
step's kernel time on one H200 (``benchmarks/gpu_profile.py``, 2026-12-24). Here the whole
inverse is one kernel launch: :func:`inverse_batch` runs Gauss–Jordan elimination in place
(no pivoting: the blocks are symmetric positive definite, and shifted) on each episode's
block, held in registers, one program per episode.

Padding. The Triton lowering needs power-of-two array sizes, so an ``r × r`` block is
padded to the next power of two with the identity (the padded part of the inverse is the
identity, never read back) and only the first ``r`` pivots are taken.

Platforms and agreement: as :mod:`mcengine.qp.pallas_admm` (Triton on GPUs, interpret mode
elsewhere, for tests). The elimination rounds differently from ``L⁻ᵀ L⁻¹``; the tier's
refinement and KKT test use the inverse as they use that one (``tests/test_pallas_inverse.py``
bounds the difference).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

from mcengine.qp.pallas_admm import gpu_params, interpret_mode


def _kernel(m_ref, o_ref, *, r: int):
    """One episode's block (``(R, R)``, R a power of two ≥ r): its inverse by ``r`` steps of
    in-place Gauss–Jordan elimination."""
    A = m_ref[...]
    R = A.shape[-1]
    ri = lax.broadcasted_iota(jnp.int32, (R, R), 0)
    ci = lax.broadcasted_iota(jnp.int32, (R, R), 1)
    zero = jnp.zeros((), A.dtype)
    for j in range(r):
        in_row, in_col = ri == j, ci == j
        p = jnp.sum(jnp.where(in_row & in_col, A, zero))
        row = jnp.sum(jnp.where(in_row, A, zero), axis=0, keepdims=True)  # (1, R): row j
        col = jnp.sum(jnp.where(in_col, A, zero), axis=1, keepdims=True)  # (R, 1): column j
        scaled = row / p
        rest = jnp.where(in_col, -col / p, A - col * scaled)  # rows i != j
        A = jnp.where(in_row, jnp.where(in_col, 1.0 / p, scaled), rest)
    o_ref[...] = A


def _pow2(k: int) -> int:
    return 1 << max(k - 1, 0).bit_length()


def inverse_batch(M, *, interpret=None):
    """The inverses of ``M`` (B, r, r), symmetric positive definite, in one ``pallas_call``.
    ``interpret``: None = :func:`~mcengine.qp.pallas_admm.interpret_mode` of the default backend."""
    interpret = interpret_mode() if interpret is None else bool(interpret)
    B, r, _ = M.shape
    R = max(_pow2(r), 16)
    if R != r:
        eye = jnp.eye(R, dtype=M.dtype)
        M = jnp.broadcast_to(eye, (B, R, R)).at[:, :r, :r].set(M)
    out = pl.pallas_call(
        functools.partial(_kernel, r=r),
        out_shape=jax.ShapeDtypeStruct((B, R, R), M.dtype),
        grid=(B,),
        in_specs=[pl.BlockSpec((None, R, R), lambda i: (i, 0, 0))],
        out_specs=pl.BlockSpec((None, R, R), lambda i: (i, 0, 0)),
        interpret=interpret,
        compiler_params=None if interpret else gpu_params(),
        name="block_inverse",
    )(M)
    return out[:, :r, :r]


@functools.lru_cache(maxsize=8)
def _episode_fn(interpret: bool):
    """``M (r, r) -> M⁻¹``, which under ``vmap`` is one :func:`inverse_batch` call."""

    @jax.custom_batching.custom_vmap
    def inverse(M):
        return inverse_batch(M[None], interpret=interpret)[0]

    @inverse.def_vmap
    def _rule(axis_size, in_batched, M):
        (batched,) = in_batched
        M = M if batched else jnp.broadcast_to(M, (axis_size,) + M.shape)
        return inverse_batch(M, interpret=interpret), True

    return inverse


def inverse(M):
    """One block's inverse by the kernel (``M`` (r, r)); under ``vmap`` one kernel launch for
    the batch. No derivative rule: the tier forms its blocks without derivatives
    (:mod:`mcengine.qp.implicit`)."""
    return _episode_fn(interpret_mode())(M)


__all__ = ["inverse", "inverse_batch"]
