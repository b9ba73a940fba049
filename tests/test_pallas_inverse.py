"""The guess's block inverse as one Pallas kernel (mcengine/qp/pallas_inverse.py), in
interpret mode on the CPU, against NumPy's inverse and the tier's own ``L⁻ᵀ L⁻¹``.

Tolerance: the kernel's Gauss–Jordan elimination and ``L⁻ᵀ L⁻¹`` are both backward stable
for these symmetric positive definite blocks, so they differ by rounding times the
condition number (≤ 1e3 for the random blocks here: 1e-12 relative); in the tier the two
inverses give the same accepted guesses and answers to the tier's KKT tolerance.
"""

from __future__ import annotations

import functools

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from qp_helpers import kkt_violation  # noqa: E402
from test_qp_batch import FAIL_RES, ITERS, data_of, factors, matrices, recorded  # noqa: E402, F401

from mcengine.qp import batch, pallas_inverse  # noqa: E402


def _spd(B: int, r: int, seed: int = 0) -> np.ndarray:
    X = np.random.default_rng(seed).standard_normal((B, r, r))
    return X @ X.transpose(0, 2, 1) + r * np.eye(r)


@pytest.mark.parametrize("r", [1, 7, 25, 48])
def test_kernel_inverts_spd_blocks(r):
    M = _spd(5, r)
    got = np.asarray(pallas_inverse.inverse_batch(jnp.asarray(M), interpret=True))
    want = np.linalg.inv(M)
    assert np.max(np.abs(got - want)) <= 1e-12 * np.max(np.abs(want))


def test_vmapped_inverse_is_one_kernel_call():
    M = jnp.asarray(_spd(6, 25))
    jaxpr = str(jax.make_jaxpr(jax.vmap(pallas_inverse.inverse))(M))
    assert jaxpr.count("pallas_call") == 1
    np.testing.assert_array_equal(
        np.asarray(jax.vmap(pallas_inverse.inverse)(M)), np.asarray(pallas_inverse.inverse_batch(M, interpret=True))
    )


@pytest.mark.parametrize("r, dtype", [(25, jnp.float64), (48, jnp.float64), (25, jnp.float32)])
def test_gpu_branch_lowers_to_one_triton_kernel(r, dtype):
    """The GPU branch lowers for CUDA on this CPU-only machine (every operation has a
    Triton lowering rule, in float64 too; every array a power of two in size)."""
    fn = jax.jit(lambda M: pallas_inverse.inverse_batch(M, interpret=False))
    text = fn.trace(jnp.zeros((120, r, r), dtype)).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("xla.gpu.triton") == 1


@pytest.mark.parametrize("name", ["mpc1", pytest.param("hard3", marks=pytest.mark.slow)])
def test_tier_with_the_kernel_accepts_the_same_guesses(recorded, monkeypatch, name):  # noqa: F811
    """The active-set tier on recorded QPs with its guesses' inverses from the kernel:
    the same QPs answered exactly (and the same left to the ADMM), each answer within the
    tier's KKT tolerance and within 1e-9 of the ``L⁻ᵀ L⁻¹`` tier's."""
    bf = factors(name)
    P, A = matrices(name)
    q, l, u, warm = data_of(recorded[name])

    def tier():
        fn = functools.partial(
            batch.solve_batch, iters=ITERS, fail_res=FAIL_RES, active_rounds=batch.ACTIVE_ROUNDS, inverse=True
        )
        return jax.jit(fn)(bf, q, l, u, warm)

    ref = tier()
    monkeypatch.setattr(batch, "INVERSE_KERNEL_PLATFORMS", (jax.default_backend(),))
    got = tier()
    used = np.asarray(ref.used_admm)
    np.testing.assert_array_equal(np.asarray(got.used_admm), used)
    exact = ~used
    x, y, x_ref = np.asarray(got.sol.x), np.asarray(got.sol.y), np.asarray(ref.sol.x)
    assert exact.sum() >= 3
    for i in np.nonzero(exact)[0]:
        assert kkt_violation(P, A, q[i], l[i], u[i], x[i], y[i]) <= 1e-11
    scale = np.abs(x_ref[exact]).max()
    assert np.abs(x[exact] - x_ref[exact]).max() <= 1e-9 * scale
