"""The batched QP's fixed ADMM iterations as one Pallas kernel (``controller.qp_kernel: pallas``).

:func:`iterate_batch` runs ``iters`` OSQP iterations (:func:`mcengine.qp.admm._admm_step`
repeated) for a batch of episodes in one ``pl.pallas_call``. Its contract is that of
:func:`mcengine.qp.admm._iterate` vmapped over the episodes (the factors shared): the
shared ``G`` (n, n + m), ``A_s`` (m, n), ``rho`` (m,) and ``alpha`` of
:class:`~mcengine.qp.admm.ADMMFactors`, each episode's ``Kq`` (B, n), ``l_s``, ``u_s``
(B, m) and scaled iterate ``(x, z, y, dy)`` in; the final iterate out.
:func:`iterate` is the per-episode form with ``_iterate``'s signature, which
:func:`mcengine.qp.admm.admm_solve_usable` calls in its place (``iterate=``): under
``vmap`` (the batched solve's ADMM stage) it becomes one :func:`iterate_batch` call for the
whole buffer (``jax.custom_batching.custom_vmap``), and its derivatives are those of
``_iterate`` (``jax.custom_jvp``), so gradient studies run with either kernel.

The kernel. A grid over blocks of ``block`` episodes (a power of two), one program per
block; the program loads its episodes' vectors once, keeps the iterate in registers through
the ``iters`` iterations (a ``fori_loop`` inside the kernel) and writes the final iterate
once: one kernel launch per ADMM pass instead of the jnp loop's kernels in every iteration.
The shared matrices are read tile by tile inside the loop (every program reads the same
tiles, which the GPU's caches can serve). Vectors are held as tuples of ``(block, tile)`` tiles and
each matrix-vector product is a sum over ``(tile, tile)`` tiles of a broadcast multiply and
a row sum (``sum(v[:, None, :] * M[None], -1)``): Triton's ``tl.dot``, which Pallas's
``dot`` lowers to, has no float64 (triton-lang/triton#5483: "dot is just a multiply and a
sum"), and the tiles bound the temporaries to ``block · tile²`` values whatever n and m are.
The products are plain elementwise multiplies, so float32 runs in full float32 (as
``Precision.HIGHEST`` does in the jnp path; no TF32).

Padding, and why. The Triton lowering requires every array inside a kernel to have a
power-of-two size (``_check_tensor_size`` in ``jax/_src/pallas/triton/lowering.py``), so
the batch is padded to a whole number of blocks and ``n`` and ``m`` to whole tiles (1-DOF:
n 25 -> 32, m 50 -> 64 with ``tile = 32``; 3-DOF hard: 75 -> 96, 300 -> 320), and every
output is sliced back. The padding is inert: padded variables and rows have zero matrix
entries and zero data, and ``rho = 1`` on padded rows (no division by zero), so they stay
exactly zero and add exact zeros to every sum; padded episodes have zero data and stay zero.

Platforms. On a GPU the kernel is lowered with Triton (selected by passing
``jax.experimental.pallas.triton.CompilerParams``: ``pallas_call`` takes the backend from
its ``compiler_params`` in both jax 0.10 and 0.11, whose ``backend=`` argument is gone);
Mosaic GPU is the later option (jax 0.11 deprecates the Triton backend), but it is built
for float32/bf16 tensor-core work and its float64 support is untried here. Everywhere else
the kernel runs in Pallas's **interpret mode**: an emulator that evaluates the kernel body as
ordinary XLA operations, block by block, for correctness tests only (2026-12-24, the shared
2-core CPU, ``benchmarks/pallas_check.py --quick``: 3-15x slower than the jnp path at 120
and 1 000 episodes), which is why the jnp path stays the default (``qp_kernel: jnp``) and
the reference on the CPU. ``tests/test_pallas_admm.py`` also lowers the GPU branch for CUDA
on the CPU (Triton IR, no GPU needed); Triton's compile to PTX and the timings need a GPU.

Agreement with the jnp path: the same arithmetic per element; the matrix-vector sums are
taken in a different order (tile by tile, ``G``'s two blocks apart), so iterates differ by
rounding, which ``tests/test_pallas_admm.py`` bounds.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

from mcengine.qp import admm
from mcengine.qp.admm import _Iter

BLOCK = 8  # episodes per program (a power of two; fewer for a smaller batch)
TILE = 32  # the side of a matrix tile (a power of two); n and m are padded to whole tiles
NUM_WARPS = 4  # Triton: warps per program
GPU_PLATFORMS = ("gpu",)  # lowered with Triton there; interpret mode elsewhere


class Shared(NamedTuple):
    """What the iterations read of :class:`~mcengine.qp.admm.ADMMFactors` (the batch's own)."""

    G: jax.Array  # (n, n + m)
    A_s: jax.Array  # (m, n)
    rho: jax.Array  # (m,)
    alpha: jax.Array  # ()


def shared(factors) -> Shared:
    return Shared(factors.G, factors.A_s, factors.rho, factors.alpha)


def interpret_mode(platform: str | None = None) -> bool:
    """Whether the kernel runs in interpret mode on ``platform`` (default: JAX's default
    backend): everywhere but :data:`GPU_PLATFORMS`."""
    return (jax.default_backend() if platform is None else platform) not in GPU_PLATFORMS


def _is_pow2(k: int) -> bool:
    return k >= 1 and k & (k - 1) == 0


def _round_up(k: int, to: int) -> int:
    return max(1, math.ceil(k / to)) * to


def _kernel(gx, gz, a, rho, alpha, kq, lo, hi, x0, z0, y0, dy0, x_out, z_out, y_out, dy_out, *, iters, tile):
    """One program: ``iters`` iterations for its block of episodes (refs: the shared padded
    matrices, ``rho`` (1, m), ``alpha`` (1, 1), then the block's rows)."""
    nt, mt = x0.shape[1] // tile, z0.shape[1] // tile

    def cols(k):
        return slice(k * tile, (k + 1) * tile)

    def tiles(ref, count):
        return tuple(ref[:, cols(k)] for k in range(count))

    def matvec(mat, vs, o):  # tile o of mat @ v, for v held as tiles vs
        acc = None
        for k, v in enumerate(vs):
            part = jnp.sum(v[:, None, :] * mat[cols(o), cols(k)][None, :, :], axis=2)
            acc = part if acc is None else acc + part
        return acc

    kq_t, l_t, u_t, rho_t = tiles(kq, nt), tiles(lo, mt), tiles(hi, mt), tiles(rho, mt)
    al = alpha[...]

    def step(_, it):  # admm._admm_step, tile by tile
        x, z, y, _ = it
        w = tuple(r * zk - yk for r, zk, yk in zip(rho_t, z, y))
        x_t = tuple(matvec(gx, x, o) + matvec(gz, w, o) - kq_t[o] for o in range(nt))
        z_t = tuple(matvec(a, x_t, r) for r in range(mt))
        x_new = tuple(al * xt + (1.0 - al) * xk for xt, xk in zip(x_t, x))
        z_relax = tuple(al * zt + (1.0 - al) * zk for zt, zk in zip(z_t, z))
        z_new = tuple(jnp.clip(zr + yk / r, lk, uk) for zr, yk, r, lk, uk in zip(z_relax, y, rho_t, l_t, u_t))
        dy = tuple(r * (zr - zn) for r, zr, zn in zip(rho_t, z_relax, z_new))
        return x_new, z_new, tuple(yk + d for yk, d in zip(y, dy)), dy

    start = (tiles(x0, nt), tiles(z0, mt), tiles(y0, mt), tiles(dy0, mt))
    final = lax.fori_loop(0, iters, step, start)
    for ref, vs in zip((x_out, z_out, y_out, dy_out), final):
        for k, v in enumerate(vs):
            ref[:, cols(k)] = v


def iterate_batch(
    sh: Shared, Kq, l_s, u_s, it: _Iter, iters: int, *, block: int = BLOCK, tile: int = TILE, interpret=None
) -> _Iter:
    """``iters`` ADMM iterations for B episodes in one ``pallas_call``: the result of
    ``jax.vmap(admm._iterate)`` over ``Kq`` (B, n), ``l_s``, ``u_s`` (B, m) and ``it`` (leaves
    (B, n) / (B, m)), with the factors ``sh`` shared, up to rounding.

    ``block``: episodes per program, ``tile``: the matrix tile's side (powers of two);
    ``interpret``: None = :func:`interpret_mode` of the default backend.
    """
    iters, block, tile = int(iters), int(block), int(tile)
    if not (_is_pow2(block) and _is_pow2(tile)):
        raise ValueError(f"block and tile must be powers of two, got {block} and {tile}")
    if iters == 0:
        return it
    interpret = interpret_mode() if interpret is None else bool(interpret)
    dtype = sh.G.dtype
    B, n = Kq.shape
    m = l_s.shape[-1]
    bb = min(block, 1 << max(B - 1, 0).bit_length())  # no larger than the batch needs
    Bp, n_p, m_p = _round_up(B, bb), _round_up(n, tile), _round_up(m, tile)

    def pad(v, rows, cols, value=0.0):
        v = jnp.asarray(v, dtype)
        return jnp.pad(v, ((0, rows - v.shape[0]), (0, cols - v.shape[1])), constant_values=value)

    G = jnp.asarray(sh.G, dtype)
    mats = (pad(G[:, :n], n_p, n_p), pad(G[:, n:], n_p, m_p), pad(sh.A_s, m_p, n_p))
    rho = pad(jnp.reshape(sh.rho, (1, m)), 1, m_p, 1.0)
    alpha = jnp.reshape(jnp.asarray(sh.alpha, dtype), (1, 1))
    width = (n_p, m_p, m_p, n_p, m_p, m_p, m_p)
    rows = [pad(v, Bp, w) for v, w in zip((Kq, l_s, u_s) + tuple(it), width)]

    whole = lambda v: pl.BlockSpec(v.shape, lambda i: (0, 0))  # noqa: E731
    per_block = lambda w: pl.BlockSpec((bb, w), lambda i: (i, 0))  # noqa: E731
    out_w = (n_p, m_p, m_p, m_p)
    out = pl.pallas_call(
        functools.partial(_kernel, iters=iters, tile=tile),
        out_shape=tuple(jax.ShapeDtypeStruct((Bp, w), dtype) for w in out_w),
        grid=(Bp // bb,),
        in_specs=[whole(v) for v in (*mats, rho, alpha)] + [per_block(w) for w in width],
        out_specs=tuple(per_block(w) for w in out_w),
        interpret=interpret,
        compiler_params=None if interpret else gpu_params(),
        name="admm_iterate",
    )(*mats, rho, alpha, *rows)
    return _Iter(out[0][:B, :n], out[1][:B, :m], out[2][:B, :m], out[3][:B, :m])


def gpu_params():
    """The GPU lowering: Triton (the only Pallas GPU backend with float64 arithmetic)."""
    from jax.experimental.pallas import triton as pl_triton

    return pl_triton.CompilerParams(num_warps=NUM_WARPS, num_stages=1)


@functools.lru_cache(maxsize=64)
def _episode_fn(iters: int, block: int, tile: int, interpret: bool):
    """The per-episode iterations ``(sh, Kq, l_s, u_s, it) -> it`` for these statics:
    vmapped, one :func:`iterate_batch`; differentiated, ``admm._iterate``'s derivatives."""

    def batched(sh, kq, lo, hi, it):
        return iterate_batch(sh, kq, lo, hi, it, iters, block=block, tile=tile, interpret=interpret)

    def alone(sh, kq, lo, hi, it):  # one episode as a batch of one
        one = lambda a: a[None]  # noqa: E731
        out = batched(sh, one(kq), one(lo), one(hi), jax.tree.map(one, it))
        return jax.tree.map(lambda a: a[0], out)

    @jax.custom_batching.custom_vmap
    def episode(sh, kq, lo, hi, it):
        return alone(sh, kq, lo, hi, it)

    @episode.def_vmap
    def _rule(axis_size, in_batched, sh, kq, lo, hi, it):
        if any(jax.tree.leaves(in_batched[0])):
            raise NotImplementedError(
                "controller.qp_kernel=pallas: the ADMM factors must be shared by the batch "
                "(vmapped with in_axes=None), not one set per episode"
            )
        full = lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + a.shape)  # noqa: E731
        kq, lo, hi, it = jax.tree.map(full, (kq, lo, hi, it), tuple(in_batched[1:]))
        out = batched(sh, kq, lo, hi, it)
        return out, jax.tree.map(lambda _: True, out)

    @jax.custom_jvp
    def fn(sh, kq, lo, hi, it):
        return episode(sh, kq, lo, hi, it)

    @fn.defjvp
    def _jvp(primals, tangents):
        reference = lambda *a: admm._iterate(*a, iters, lax.Precision.HIGHEST, 1)  # noqa: E731
        _, tangent = jax.jvp(reference, primals, tangents)
        return fn(*primals), tangent

    return fn


def iterate(factors, Kq, l_s, u_s, it: _Iter, iters: int, precision=None, unroll: int = 1) -> _Iter:
    """:func:`mcengine.qp.admm._iterate` (one episode, same signature) run by the kernel;
    under ``vmap`` one :func:`iterate_batch` for the whole batch. ``precision`` and
    ``unroll`` are the jnp loop's and change nothing here (the kernel's products are exact
    elementwise multiplies; its loop is one ``fori_loop`` inside the kernel)."""
    del precision, unroll
    iters = int(iters)
    if iters == 0:
        return it
    fn = _episode_fn(iters, BLOCK, TILE, interpret_mode())
    return _Iter(*fn(shared(factors), Kq, l_s, u_s, _Iter(*it)))


__all__ = ["BLOCK", "TILE", "Shared", "gpu_params", "interpret_mode", "iterate", "iterate_batch", "shared"]
