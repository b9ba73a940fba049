"""Two-vertex common-P Lyapunov certificate for the MPC's running gain (§VI-D/E, App. common-P).

The constraint-inactive first move of the finite-horizon QP is ``u = -K_N xi`` with
``xi = [p - p*, v - v*]`` (:func:`mcengine.control.mpc.first_move_gain`, built from the
QP's own matrices). With the true reflected mass ``m = ratio * m_nom`` and
``theta = 1/m``, the tracking-error dynamics are

    xi+ = A_cl(theta) xi,   A_cl(theta) = A_d - theta * Bbar K_N,
    A_d = [[1, Ts], [0, 1]],  Bbar = [Ts^2/2, Ts]^T.

``A_d`` is constant and ``A_cl`` is affine in ``theta``, so ``x' (A_cl' P A_cl - P) x``
is convex in ``theta`` for any ``P > 0`` and the LMI at the two endpoints of the
mass box certifies the whole box (App. proof, Step 1). The common ``P`` solves

    minimize  trace(P)
    s.t.      P >= I,
              A_cl(theta_v)' P A_cl(theta_v) - P <= -eps I,   eps = 0.01, both vertices v,

with a real SDP solver through cvxpy (Clarabel; SCS as fallback). At the optimum
``lambda_min(P) = 1`` is active, so ``trace(P) = 1 + lambda_max(P)`` and this is the
same problem as minimizing the condition number ``t`` under ``I <= P <= t I``
(``objective="condition"`` solves that form). The paper's printed ``P`` is
reproduced to ~6e-8 relative by the trace form with Clarabel's default settings;
both forms agree with the exact optimum to ~2e-5 relative (the optimum is flat in
``P_12``, ``P_22``: moving along it changes ``lambda_max`` by < 1e-9 relative).

Every reported residual is evaluated directly in float64 from the solved ``P``; the
solver's claim is never taken on trust. Pure functions, no I/O except in :func:`main`.
"""

from __future__ import annotations

import json as _json
import math
from typing import Any

import numpy as np

from mcengine.params import Params

EPS_DEFAULT = 0.01  # vertex decrease margin: residual <= -eps * I
SYMMETRIC_BOX = (0.5, 1.5)
_FEASIBLE = ("optimal", "optimal_inaccurate")


# --------------------------------------------------------------------------- model
def nominal_gain(params: Params | None = None) -> np.ndarray:
    """``K_N`` (2,) of the running QP at the nominal mass, constraints inactive."""
    from mcengine.control.mpc import build, first_move_gain

    p = params if params is not None else Params()
    c, pl = p.controller, p.plant
    mats = build(N=c.horizon, Ts=pl.timestep_s, m=pl.tip_mass_kg, q_p=c.q_p, q_v=c.q_v, r=c.r)
    return np.asarray(first_move_gain(mats), dtype=np.float64)


def closed_loop(K: np.ndarray, ratio: float, Ts: float, m_nom: float) -> np.ndarray:
    """``A_cl(theta) = A_d - theta Bbar K`` with ``theta = 1 / (m_nom * ratio)``."""
    A_d = np.array([[1.0, Ts], [0.0, 1.0]])
    B_bar = np.array([[Ts**2 / 2.0], [Ts]])
    theta = 1.0 / (m_nom * ratio)
    return A_d - theta * B_bar @ np.asarray(K, dtype=np.float64).reshape(1, 2)


def spectral_radius(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def residual_max_eig(P: np.ndarray, A_cl: np.ndarray) -> float:
    """Max eigenvalue of ``A_cl' P A_cl - P``, in float64 (symmetrized before eigvalsh)."""
    M = A_cl.T @ P @ A_cl - P
    return float(np.linalg.eigvalsh(0.5 * (M + M.T)).max())


def stability_boundary(
    K: np.ndarray, Ts: float, m_nom: float, lo: float = 0.05, hi: float = 1.0, tol: float = 1e-6
) -> float:
    """Mass ratio below which ``rho(A_cl) >= 1``, by bisection (``rho(lo) >= 1 > rho(hi)``)."""
    rho = lambda x: spectral_radius(closed_loop(K, x, Ts, m_nom))  # noqa: E731
    if not (rho(lo) >= 1.0 > rho(hi)):
        raise ValueError(f"stability boundary not bracketed by [{lo}, {hi}]")
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if rho(mid) >= 1.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------- the SDP
def solve_common_p(
    vertices: list[np.ndarray],
    eps: float = EPS_DEFAULT,
    objective: str = "trace",
    solver: str | None = None,
    scs_scale: float = 1.0,
) -> dict[str, Any]:
    """Common ``P >= I`` with ``A' P A - P <= -eps I`` at every vertex ``A``.

    Clarabel first, SCS if Clarabel is missing or fails (``solver`` pins one). SCS
    solves in ``S = D^-1 P D^-1``, ``D = diag(1, scs_scale)``: an exact change of
    variables that only changes the solver's conditioning (SCS needs it here because
    ``P_11 / P_22 ~ 1e4``; Clarabel is run unscaled, which reproduces the paper's
    digits). Returns ``P`` (None unless the status is optimal/optimal_inaccurate),
    the cvxpy status, the solver used and the scale.
    """
    import cvxpy as cp

    if objective not in ("trace", "condition"):
        raise ValueError(f"objective must be 'trace' or 'condition', not {objective!r}")
    names = [solver.upper()] if solver else ["CLARABEL", "SCS"]
    installed = cp.installed_solvers()
    last_err: Exception | None = None
    for name in names:
        if name not in installed:
            last_err = RuntimeError(f"solver {name} not installed")
            continue
        d = scs_scale if name == "SCS" else 1.0
        try:
            sol = _solve(cp, vertices, eps, objective, name, d)
        except cp.error.SolverError as err:  # solver crashed: try the next one
            last_err = err
            continue
        if sol["status"] in _FEASIBLE or sol["status"].startswith("infeasible"):
            return sol
        last_err = RuntimeError(f"{name} returned status {sol['status']}")
    raise RuntimeError(f"no SDP solver succeeded: {last_err}")


def _solve(cp, vertices, eps, objective, name, d):
    D = np.diag([1.0, d])
    Di = np.diag([1.0, 1.0 / d])
    Di2 = Di @ Di
    S = cp.Variable((2, 2), symmetric=True)
    cons = [S >> Di2]
    for A in vertices:
        At = D @ A @ Di
        M = At.T @ S @ At - S
        cons.append(0.5 * (M + M.T) << -eps * Di2)
    if objective == "condition":
        t = cp.Variable()
        cons.append(S << t * Di2)
        obj = cp.Minimize(t)
    else:
        obj = cp.Minimize(cp.trace(D @ S @ D))
    prob = cp.Problem(obj, cons)
    prob.solve(solver=name)
    P = None
    if prob.status in _FEASIBLE and S.value is not None:
        P = D @ S.value @ D
        P = 0.5 * (P + P.T)
    return {"P": P, "status": str(prob.status), "solver": name, "scale": float(d), "objective": objective}


# --------------------------------------------------------------------------- certificate
def compute_certificate(
    params: Params | None = None,
    mass_box=(0.6, 1.5),
    eps: float = EPS_DEFAULT,
    objective: str = "trace",
    solver: str | None = None,
    grid: int = 401,
) -> dict[str, Any]:
    """Common-P certificate of ``K_N`` over ``m / m_nom in mass_box``; JSON-ready dict."""
    p = params if params is not None else Params()
    Ts, m_nom = p.plant.timestep_s, p.plant.tip_mass_kg
    lo, hi = float(mass_box[0]), float(mass_box[1])
    if not (0 < lo < hi):
        raise ValueError(f"mass_box must be 0 < lo < hi, got {mass_box}")
    K = nominal_gain(p)
    verts = [closed_loop(K, r, Ts, m_nom) for r in (lo, hi)]

    # SCS conditioning: measure velocity in position units, v / omega_n (nominal loop).
    scs_scale = 1.0 / math.sqrt(K[0] / m_nom)
    sol = solve_common_p(verts, eps=eps, objective=objective, solver=solver, scs_scale=scs_scale)
    P = sol["P"]
    out: dict[str, Any] = {
        "K_N": [float(k) for k in K],
        "mass_box": [lo, hi],
        "epsilon": float(eps),
        "formulation": (
            "min trace(P) s.t. P >= I, A_cl(v)'P A_cl(v) - P <= -eps I at both vertices"
            if objective == "trace"
            else "min t s.t. I <= P <= t I, A_cl(v)'P A_cl(v) - P <= -eps I at both vertices"
        ),
        "solver": {"name": sol["solver"], "status": sol["status"], "objective": objective, "scale": sol["scale"]},
        "spectral_radii": [spectral_radius(A) for A in verts],
    }
    if P is not None:
        ev = np.linalg.eigvalsh(P)
        res = [residual_max_eig(P, A) for A in verts]
        ratios = np.linspace(lo, hi, grid)
        grid_res = max(residual_max_eig(P, closed_loop(K, r, Ts, m_nom)) for r in ratios)
        out.update(
            {
                "P": P.tolist(),
                "P_eigenvalues": [float(e) for e in ev],
                "P_condition": float(ev[-1] / ev[0]),
                "residual_max_eig": res,
                "grid_residual_max_eig": float(grid_res),
                "certified": bool(ev[0] > 0 and max(res) < 0 and grid_res < 0),
            }
        )
    else:
        out.update(
            {
                "P": None,
                "P_eigenvalues": None,
                "P_condition": None,
                "residual_max_eig": None,
                "grid_residual_max_eig": None,
                "certified": False,
            }
        )

    # The naive symmetric box: same LMI, same solver; feasibility is the solver's status.
    sv = [closed_loop(K, r, Ts, m_nom) for r in SYMMETRIC_BOX]
    sym = solve_common_p(sv, eps=eps, objective=objective, solver=sol["solver"], scs_scale=scs_scale)
    sym_ok = sym["P"] is not None and max(residual_max_eig(sym["P"], A) for A in sv) < 0
    out["symmetric_box"] = list(SYMMETRIC_BOX)
    out["symmetric_box_feasible"] = bool(sym_ok)
    out["symmetric_box_status"] = sym["status"]
    out["symmetric_box_spectral_radii"] = [spectral_radius(A) for A in sv]
    out["linear_stability_boundary"] = stability_boundary(K, Ts, m_nom)
    return out


# --------------------------------------------------------------------------- CLI entry
def _fmt(x, f="{:.6g}"):
    return "-" if x is None else f.format(x)


def main(json: bool = False) -> int:
    """Print the certificate as one JSON object (``json=True``) or a short table."""
    c = compute_certificate()
    if json:
        print(_json.dumps(c))
        return 0
    lo, hi = c["mass_box"]
    res = c["residual_max_eig"] or [None, None]
    lines = [
        f"common-P certificate, m/m_nom in [{lo}, {hi}]  ({c['solver']['name']}: {c['solver']['status']})",
        f"  K_N                     [{c['K_N'][0]:.8f}, {c['K_N'][1]:.8f}]",
    ]
    if c["P"] is not None:
        P = c["P"]
        lines += [
            f"  P                       [[{P[0][0]:.8e}, {P[0][1]:.8g}],",
            f"                           [{P[1][0]:.8g}, {P[1][1]:.9g}]]",
            f"  eig(P), cond            {c['P_eigenvalues'][0]:.4f}, "
            f"{c['P_eigenvalues'][1]:.4e}, {c['P_condition']:.4e}",
        ]
    lines += [
        f"  {'mass ratio':<22}  {lo:>10}  {hi:>10}",
        f"  {'spectral radius':<22}  {c['spectral_radii'][0]:>10.4f}  {c['spectral_radii'][1]:>10.4f}",
        f"  {'residual max eig':<22}  {_fmt(res[0], '{:>10.5f}')}  {_fmt(res[1], '{:>10.5f}')}",
        f"  certified               {c['certified']}",
        f"  [0.5, 1.5] feasible     {c['symmetric_box_feasible']} ({c['symmetric_box_status']}; "
        f"rho at 0.5 = {c['symmetric_box_spectral_radii'][0]:.4f})",
        f"  linear stability bound  {c['linear_stability_boundary']:.4f}",
    ]
    print("\n".join(lines))
    return 0
