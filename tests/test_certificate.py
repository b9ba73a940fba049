"""Two-vertex common-P certificate (§VI-E, App. common-P; SPEC §6 `certificate`, §7).

Everything is NumPy float64 (the SDP itself is solved by Clarabel or SCS through
cvxpy; every residual checked here is recomputed in float64 from the returned P).

Tolerances, and why:
  * K_N: 1e-6 relative to the paper's 8-decimal values (a linear solve, ~1e-15).
  * spectral radii, stability boundary: the paper's 4-decimal values, to 5e-4 / 1e-3.
  * residual max eigenvalues: 5e-5 absolute to the paper's -0.01000 / -0.19546.
    The paper prints 5 decimals (rounding +-5e-6). The binding vertex (0.6) sits on
    the active constraint, -eps = -0.01, to the solver's accuracy (Clarabel ~1e-9,
    SCS ~1.3e-5). The non-binding vertex (1.5) depends on where along the optimum
    the solver stops: the optimum is flat in P_12/P_22 (points 2e-5 apart in P
    differ by < 1e-9 in lambda_max(P)), so correct solvers give -0.195460 ... -0.195465.
    5e-5 covers both with margin and still distinguishes e.g. eps = 0.0101.
  * P vs the paper's printed matrix: 1e-4 relative per entry, for the same reason
    (the exact optimum is 2.2e-5 from the paper's P in the off-diagonal entries).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from mcengine.analysis import certificate as cert
from mcengine.params import Params

PAPER_K = np.array([64.29137017, 1.03213632])
PAPER_P = np.array([[1.25932674e4, 97.660664], [97.660664, 1.75741763]])
PAPER_RHO = (0.9374, 0.9333)
PAPER_RES = (-0.01000, -0.19546)
RES_TOL = 5e-5
SPEC_KEYS = {
    "K_N",
    "mass_box",
    "P",
    "spectral_radii",
    "residual_max_eig",
    "symmetric_box_feasible",
    "linear_stability_boundary",
}


@pytest.fixture(scope="module", params=["CLARABEL", "SCS"])
def result(request):
    return cert.compute_certificate(solver=request.param)


@pytest.fixture(scope="module")
def default():
    return cert.compute_certificate()


def _model():
    p = Params()
    return p.plant.timestep_s, p.plant.tip_mass_kg


def test_gain_from_the_qp_matrices():
    K = cert.nominal_gain()
    assert K.dtype == np.float64 and K.shape == (2,)
    np.testing.assert_allclose(K, PAPER_K, rtol=1e-6)


def test_default_solver_is_clarabel(default):
    assert default["solver"]["name"] == "CLARABEL"
    assert default["solver"]["status"] == "optimal"
    # the paper's P is reproduced to ~6e-8 relative by this formulation + solver
    np.testing.assert_allclose(np.array(default["P"]), PAPER_P, rtol=1e-6)


def test_spectral_radii(result):
    np.testing.assert_allclose(result["spectral_radii"], PAPER_RHO, atol=5e-4)
    assert max(result["spectral_radii"]) < 1.0


def test_P_matches_paper_and_is_normalised(result):
    P = np.array(result["P"])
    assert P.shape == (2, 2)
    np.testing.assert_array_equal(P, P.T)
    ev = np.linalg.eigvalsh(P)
    assert ev[0] > 0  # P > 0
    assert ev[0] == pytest.approx(1.0, abs=1e-4)  # normalisation P >= I is active
    assert ev[1] == pytest.approx(1.2594e4, rel=1e-4)
    assert result["P_condition"] == pytest.approx(1.2594e4, rel=1e-4)
    np.testing.assert_allclose(P, PAPER_P, rtol=1e-4)


def test_vertex_residuals(result):
    Ts, m = _model()
    K = np.array(result["K_N"])
    P = np.array(result["P"])
    res = result["residual_max_eig"]
    np.testing.assert_allclose(res, PAPER_RES, atol=RES_TOL)
    assert max(res) < 0
    # reported numbers are the direct float64 evaluation, not solver output
    for r, v in zip(result["mass_box"], res):
        M = cert.closed_loop(K, r, Ts, m).T @ P @ cert.closed_loop(K, r, Ts, m) - P
        assert v == pytest.approx(np.linalg.eigvalsh(0.5 * (M + M.T)).max(), abs=1e-12)
    # the lower (-40%) vertex is the binding one
    assert res[0] > res[1]


def test_lmi_holds_on_dense_interior_grid(result):
    """Convexity in theta: the vertex bound holds everywhere in between."""
    Ts, m = _model()
    K = np.array(result["K_N"])
    P = np.array(result["P"])
    lo, hi = result["mass_box"]
    ratios = np.linspace(lo, hi, 2001)
    grid = np.array([cert.residual_max_eig(P, cert.closed_loop(K, r, Ts, m)) for r in ratios])
    assert grid.max() < 0
    assert grid.max() <= max(result["residual_max_eig"]) + 1e-12
    # scalar form below the chord in theta, for random directions
    rng = np.random.default_rng(0)
    th_lo, th_hi = 1.0 / (m * lo), 1.0 / (m * hi)
    Mv = [cert.closed_loop(K, r, Ts, m).T @ P @ cert.closed_loop(K, r, Ts, m) - P for r in (lo, hi)]
    for r in ratios[::50]:
        A = cert.closed_loop(K, r, Ts, m)
        lam = (1.0 / (m * r) - th_lo) / (th_hi - th_lo)
        for x in rng.standard_normal((8, 2)):
            q = x @ (A.T @ P @ A - P) @ x
            chord = (1 - lam) * (x @ Mv[0] @ x) + lam * (x @ Mv[1] @ x)
            assert q <= chord + 1e-9 * abs(chord)


def test_symmetric_box_infeasible(result):
    assert result["symmetric_box_feasible"] is False
    assert result["symmetric_box_status"].startswith("infeasible")  # solver's verdict
    rho_lo = result["symmetric_box_spectral_radii"][0]
    assert rho_lo > 1.0  # consistent: the 0.5 vertex is linearly unstable
    assert rho_lo == pytest.approx(1.0663, abs=5e-4)
    # and no P can work there: the solved P already fails at 0.5
    Ts, m = _model()
    P, K = np.array(result["P"]), np.array(result["K_N"])
    assert cert.residual_max_eig(P, cert.closed_loop(K, 0.5, Ts, m)) > 0


def test_stability_boundary(default):
    b = default["linear_stability_boundary"]
    assert b == pytest.approx(0.5161, abs=1e-3)
    Ts, m = _model()
    K = np.array(default["K_N"])
    assert cert.spectral_radius(cert.closed_loop(K, b - 1e-5, Ts, m)) > 1.0
    assert cert.spectral_radius(cert.closed_loop(K, b + 1e-5, Ts, m)) < 1.0
    assert b < default["mass_box"][0]


def test_condition_form_has_the_same_optimum(default):
    c = cert.compute_certificate(objective="condition")
    assert c["certified"]
    assert c["P_condition"] == pytest.approx(default["P_condition"], rel=1e-6)
    np.testing.assert_allclose(np.array(c["P"]), np.array(default["P"]), rtol=1e-4)


def test_bad_box_rejected():
    with pytest.raises(ValueError):
        cert.compute_certificate(mass_box=(1.5, 0.6))


def test_main_json(capsys):
    assert cert.main(json=True) == 0
    out = capsys.readouterr().out
    d = json.loads(out)
    assert SPEC_KEYS <= set(d)
    assert d["mass_box"] == [0.6, 1.5]
    assert len(d["K_N"]) == 2 and all(isinstance(k, float) for k in d["K_N"])
    assert np.array(d["P"]).shape == (2, 2)
    assert len(d["spectral_radii"]) == 2 and len(d["residual_max_eig"]) == 2
    assert d["symmetric_box_feasible"] is False
    assert isinstance(d["linear_stability_boundary"], float)
    assert d["solver"]["name"] in ("CLARABEL", "SCS")


def test_main_table(capsys):
    assert cert.main() == 0
    out = capsys.readouterr().out
    assert "0.9374" in out and "-0.01000" in out and "0.5161" in out
