"""Condensed MPC QP for the double integrator with an acceleration bias (§VI-A/B).

Prediction (nominal mass ``m``, period ``Ts``), for i = 1..N::

    x_i = A_d^i x_0 + sum_{j<i} A_d^{i-1-j} Bbar (u_j / m + a_hat),   Bbar = [Ts^2/2, Ts]

Cost ``sum_i q_p (p_i - pdes_i)^2 + q_v (v_i - vdes_i)^2 + sum_j r u_j^2`` gives the
OSQP-form QP ``min 1/2 U'HU + f'U`` with ``H = 2 (Su'QSu + R)`` constant (A_d is
constant), and constraints ``l <= A U <= u`` with ``A = [I_N; Su_v]``: the input
box and the relative-velocity rows on predicted steps 1..N.

The matrices are built once in NumPy float64 (:func:`build`); the per-step data
(:func:`qp_vectors`) is a pure jax.numpy function shared by every solver and
both execution paths.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class MPCMatrices(NamedTuple):
    """Constant prediction and QP matrices of one controller structure."""

    Sx_p: np.ndarray  # (N, 2)
    Sx_v: np.ndarray  # (N, 2)
    Su_p: np.ndarray  # (N, N)
    Su_v: np.ndarray  # (N, N)
    Sa_p: np.ndarray  # (N,)
    Sa_v: np.ndarray  # (N,)
    H: np.ndarray  # (N, N)  OSQP P
    A: np.ndarray  # (2N, N) OSQP A = [I; Su_v]
    H_inv: np.ndarray  # (N, N)
    q_p: float
    q_v: float


def prediction(N: int, Ts: float, m: float):
    """Stacked prediction matrices of positions and velocities for steps 1..N."""
    Sx_p = np.zeros((N, 2))
    Sx_v = np.zeros((N, 2))
    Su_p = np.zeros((N, N))
    Su_v = np.zeros((N, N))
    Sa_p = np.zeros(N)
    Sa_v = np.zeros(N)
    for i in range(1, N + 1):
        Sx_p[i - 1] = (1.0, i * Ts)
        Sx_v[i - 1] = (0.0, 1.0)
        for j in range(i):
            k = i - 1 - j  # A_d^k Bbar = [Ts^2 (k + 1/2), Ts]
            Su_p[i - 1, j] = Ts**2 * (k + 0.5) / m
            Su_v[i - 1, j] = Ts / m
        Sa_p[i - 1] = Ts**2 * i**2 / 2.0
        Sa_v[i - 1] = Ts * i
    return Sx_p, Sx_v, Su_p, Su_v, Sa_p, Sa_v


def build(N: int, Ts: float, m: float, q_p: float, q_v: float, r: float) -> MPCMatrices:
    Sx_p, Sx_v, Su_p, Su_v, Sa_p, Sa_v = prediction(N, Ts, m)
    H = 2.0 * (q_p * Su_p.T @ Su_p + q_v * Su_v.T @ Su_v + r * np.eye(N))
    H = 0.5 * (H + H.T)
    A = np.vstack([np.eye(N), Su_v])
    return MPCMatrices(Sx_p, Sx_v, Su_p, Su_v, Sa_p, Sa_v, H, A, np.linalg.inv(H), float(q_p), float(q_v))


def first_move_gain(mats: MPCMatrices) -> np.ndarray:
    """``K_N``: u_0 = -K_N [p_0 - p*, v_0 - v*] for a constant reference, constraints inactive."""
    G = 2.0 * (mats.q_p * mats.Su_p.T @ mats.Sx_p + mats.q_v * mats.Su_v.T @ mats.Sx_v)
    return np.linalg.solve(mats.H, G)[0]


class QPVectors(NamedTuple):
    q: jnp.ndarray  # (N,)
    l: jnp.ndarray  # (2N,)
    u: jnp.ndarray  # (2N,)


def qp_vectors(mats: MPCMatrices, x0, a_hat, p_des, v_des, u_max, v_max) -> QPVectors:
    """Per-step QP data. ``p_des``, ``v_des``: (N,) references on steps 1..N.

    The bounds are arguments (not matrix constants) so that they can vary across
    a batch without changing the factorised structure.
    """
    free_p = mats.Sx_p @ x0 + mats.Sa_p * a_hat
    free_v = mats.Sx_v @ x0 + mats.Sa_v * a_hat
    q = 2.0 * (mats.q_p * (mats.Su_p.T @ (free_p - p_des)) + mats.q_v * (mats.Su_v.T @ (free_v - v_des)))
    N = mats.H.shape[0]
    u_box = jnp.full((N,), 1.0, dtype=q.dtype) * u_max
    v_lo = v_des - v_max - free_v
    v_hi = v_des + v_max - free_v
    return QPVectors(q, jnp.concatenate([-u_box, v_lo]), jnp.concatenate([u_box, v_hi]))


# --------------------------------------------------------------------------- 3-DOF
N_FACETS = 8


def facet_normals(n: int = N_FACETS) -> np.ndarray:
    """Outward normals ``c_j = [cos phi_j, sin phi_j]`` of the octagon, phi_j = 2 pi j / n."""
    phi = 2.0 * np.pi * np.arange(n) / n
    return np.stack([np.cos(phi), np.sin(phi)], axis=1)


def facet_bound(v_shear: float, backoff: float, n: int = N_FACETS) -> float:
    """``v_facet = backoff * v_shear * cos(pi / n)``: the apothem of the octagon inscribed
    in the disc of radius ``backoff * v_shear`` (so the octagon lies inside the disc)."""
    return backoff * v_shear * np.cos(np.pi / n)


class Coupled3(NamedTuple):
    """Constant matrices of the 3-axis QP over ``[U_z, U_x, U_y (, s)]``.

    Rows: input box on all 3N inputs; axial relative-velocity rows (N); for
    ``rows in {'hard', 'soft'}`` the 8N facet rows ``c_j' rdot_lat,i (- s_i) <= v_facet``
    on predicted steps i = 1..N; for ``'soft'`` also ``s >= 0`` (N). The slack is
    shared by the 8 facets of a step, unbounded above, weighted ``rho_s / 2 ||s||^2``.
    """

    axis: MPCMatrices
    rows: str
    H: np.ndarray
    A: np.ndarray
    C: np.ndarray  # (8, 2) facet normals
    n: int
    m: int


def build_coupled(axis: MPCMatrices, rows: str, rho_s: float) -> Coupled3:
    N = axis.H.shape[0]
    soft = rows == "soft"
    n = 3 * N + (N if soft else 0)
    H = np.zeros((n, n))
    for a in range(3):
        H[a * N : (a + 1) * N, a * N : (a + 1) * N] = axis.H
    if soft:
        H[3 * N :, 3 * N :] = rho_s * np.eye(N)
    blocks = [np.hstack([np.eye(3 * N), np.zeros((3 * N, n - 3 * N))])]
    vz = np.zeros((N, n))
    vz[:, :N] = axis.Su_v
    blocks.append(vz)
    C = facet_normals()
    if rows in ("hard", "soft"):
        F = np.zeros((N_FACETS * N, n))
        for i in range(N):
            for j in range(N_FACETS):
                r = i * N_FACETS + j
                F[r, N : 2 * N] = C[j, 0] * axis.Su_v[i]
                F[r, 2 * N : 3 * N] = C[j, 1] * axis.Su_v[i]
                if soft:
                    F[r, 3 * N + i] = -1.0
        blocks.append(F)
    if soft:
        blocks.append(np.hstack([np.zeros((N, 3 * N)), np.eye(N)]))
    A = np.vstack(blocks)
    return Coupled3(axis, rows, H, A, C, n, A.shape[0])


def coupled_vectors(cm: Coupled3, x0, a_hat, p_des, v_des, u_max, v_max, v_facet, facets=True, soft=True) -> QPVectors:
    """Per-step data of the 3-axis QP. ``x0``: (3, 2); ``a_hat``: (3,); refs: (3, N).

    ``facets``, ``soft`` (bools, may be traced): the rows of the QP to pose inside the one
    ``cm`` holds. Without ``facets`` its facet rows get an infinite upper bound (the
    ``none`` QP); without ``soft`` its slack is pinned at 0 (``0 <= s <= 0``, the
    ``hard`` QP; without either the slack keeps ``s >= 0``, which its weight and zero
    linear term already make 0). Either way the optimum over ``U`` is that QP's, with
    ``s = 0``. Rows ``cm`` lacks are not added."""
    ax = cm.axis
    N = ax.H.shape[0]
    free_p = x0 @ ax.Sx_p.T + a_hat[:, None] * ax.Sa_p[None, :]  # (3, N)
    free_v = x0 @ ax.Sx_v.T + a_hat[:, None] * ax.Sa_v[None, :]
    q_ax = 2.0 * (ax.q_p * (free_p - p_des) @ ax.Su_p + ax.q_v * (free_v - v_des) @ ax.Su_v)
    q = q_ax.reshape(-1)
    lo = [-jnp.ones(3 * N) * u_max, v_des[0] - v_max - free_v[0]]
    hi = [jnp.ones(3 * N) * u_max, v_des[0] + v_max - free_v[0]]
    if cm.rows in ("hard", "soft"):
        rel_free = (free_v[1:] - v_des[1:]).T  # (N, 2) predicted lateral rel. velocity at U = 0
        b = v_facet - rel_free @ cm.C.T  # (N, 8)
        lo.append(jnp.full(N_FACETS * N, -jnp.inf))
        hi.append(jnp.where(facets, b.reshape(-1), jnp.inf))
    if cm.rows == "soft":
        q = jnp.concatenate([q, jnp.zeros(N)])
        lo.append(jnp.zeros(N))
        hi.append(jnp.where(soft | ~jnp.asarray(facets), jnp.inf, jnp.zeros(N)))
    return QPVectors(q, jnp.concatenate(lo), jnp.concatenate(hi))


# --------------------------------------------------------------------------- force rows
class ForceQP(NamedTuple):
    """Constant matrices of the 1-DOF QP with the contact-force rows (§Appendix force).

    Variables ``[U (, s)]``. Rows: input box (N), relative-velocity rows (N), the force
    rows ``p_i (+ s_i) >= s_hat_i - F_max / K_env`` on predicted steps i = 1..N (N) and,
    soft, ``s >= 0`` (N). The soft slack (m) is per step, unbounded above, penalised
    ``rho_f ||s||^2`` as the paper writes it (``rho sl^2``; the shear slack's
    ``rho_s / 2`` convention would halve it).
    """

    axis: MPCMatrices
    soft: bool
    H: np.ndarray
    A: np.ndarray


def build_force(axis: MPCMatrices, soft: bool, rho_f: float) -> ForceQP:
    N = axis.H.shape[0]
    n = 2 * N if soft else N
    H = np.zeros((n, n))
    H[:N, :N] = axis.H
    rows = np.zeros((N, n))
    rows[:, :N] = axis.Su_p
    blocks = [np.hstack([axis.A, np.zeros((2 * N, n - N))]), rows]
    if soft:
        H[N:, N:] = 2.0 * rho_f * np.eye(N)
        rows[:, N:] = np.eye(N)
        blocks.append(np.hstack([np.zeros((N, N)), np.eye(N)]))
    return ForceQP(axis, soft, H, np.vstack(blocks))


def force_vectors(fq: ForceQP, x0, a_hat, p_des, v_des, u_max, v_max, p_min) -> QPVectors:
    """Per-step data of :class:`ForceQP`: :func:`qp_vectors` plus the force rows' lower
    bounds ``p_min - free_p`` (``p_min``: (N,) the lowest tip position the cap allows,
    ``s_hat - F_max / K_env``; -inf for no cap)."""
    ax = fq.axis
    base = qp_vectors(ax, x0, a_hat, p_des, v_des, u_max, v_max)
    N = ax.H.shape[0]
    free_p = ax.Sx_p @ x0 + ax.Sa_p * a_hat
    lo, hi = [base.l, p_min - free_p], [base.u, jnp.full(N, jnp.inf)]
    q = base.q
    if fq.soft:
        q = jnp.concatenate([q, jnp.zeros(N)])
        lo.append(jnp.zeros(N))
        hi.append(jnp.full(N, jnp.inf))
    return QPVectors(q, jnp.concatenate(lo), jnp.concatenate(hi))
