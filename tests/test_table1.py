"""Table I on the CPU reference path: the paper's ordering (short episode by default)."""

import math

import pytest

from mcengine.params import Params
from mcengine.rollout.cpu import run_episode

CONTROLLERS = ("lab_pd", "impedance", "preview_mpc")


def _table(params):
    return {c: run_episode(params, c, seed=0) for c in CONTROLLERS}


def _check_ordering(t):
    for row in t.values():
        assert row["status"] == "ok"
    lab, imp, mpc = (t[c] for c in CONTROLLERS)
    # Preview beats delayed feedback in free space; feedback beats lab-frame PD.
    assert mpc["rms_e_free_um"] < imp["rms_e_free_um"] < lab["rms_e_free_um"]
    # Offset-free preview MPC reaches the depth; feedback keeps a large offset.
    assert mpc["rms_e_contact_um"] < 5.0
    assert imp["rms_e_contact_um"] > 100.0
    assert lab["rms_e_contact_um"] > imp["rms_e_contact_um"]
    # The price of offset-free tracking: more contact force than impedance.
    assert mpc["peak_force_contact_mN"] > imp["peak_force_contact_mN"]
    assert mpc["solve_p95_us"] > 0 and math.isnan(imp["solve_mean_us"])


def test_table1_ordering_short_episode():
    p = Params.model_validate({"duration_s": 4.0, "task": {"contact_window_s": (3.0, 4.0)}})
    _check_ordering(_table(p))


@pytest.mark.slow
def test_table1_full_episode_near_paper():
    t = _table(Params())
    _check_ordering(t)
    # Magnitudes near Table I (see results/REPORT.md for ours vs the paper's).
    assert 150 < t["lab_pd"]["rms_e_free_um"] < 400
    assert 10 < t["impedance"]["rms_e_free_um"] < 30
    assert 130 < t["impedance"]["rms_e_contact_um"] < 220
    assert 1.5 < t["impedance"]["peak_force_contact_mN"] < 2.5
    assert 3.0 < t["preview_mpc"]["peak_force_contact_mN"] < 4.0


def test_qp_infeasibility_ends_episode_with_status():
    """Mass -50 % is outside the certified box: the QP goes infeasible (paper: at 0.14 s)."""
    p = Params.model_validate({"duration_s": 1.0, "plant": {"mass_ratio": 0.5}})
    row = run_episode(p, "preview_mpc", seed=0)
    assert row["status"] == "qp_infeasible"
    assert 0.05 < row["t_fail_s"] < 0.5
    assert math.isnan(row["rms_e_free_um"])


def test_surface_offset_is_tracked_not_doubled():
    """With a nonzero nominal surface height a0 every controller still tracks the gap."""
    p = Params.model_validate(
        {"duration_s": 4.0, "task": {"contact_window_s": (3.0, 4.0)}, "surface": {"a0_um": 150.0}}
    )
    row = run_episode(p, "preview_mpc", seed=0)
    assert row["status"] == "ok"
    assert row["rms_e_contact_um"] < 5.0 and row["rms_e_free_um"] < 15.0
