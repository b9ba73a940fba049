"""Force-constrained MPC (force_hard / force_soft, SPEC §3.6) and the force reading.

Stated tolerances:
* JAX (MJX + ADMM) vs CPU (MuJoCo C + OSQP), force_soft at F_max = 2 mN, with and without
  the force-sensor correction: the Table I tolerance (2 % or 0.2 um / 0.05 mN), same status.
* Hard form on QPs recorded from a real CPU episode: the warm-started ADMM of the batched
  path flags a solve unusable on the same ticks as OSQP, up to 2 % of the recorded ticks.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pydantic import ValidationError

from mcengine.control import mpc, registry
from mcengine.episode import EpisodeSpec
from mcengine.params import Params
from mcengine.qp import admm
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.rollout.batched import run_batch
from mcengine.rollout.cpu import run_episode

# Short episodes through first contact (ramp 2.0-2.5 s) into the hold.
SHORT = {"duration_s": 3.5, "task": {"contact_window_s": (2.6, 3.5)}, "plant": {"contact": "stiff_contact"}}
K_ENV = 16.0


def _params(**controller):
    return Params.model_validate({**SHORT, "controller": controller})


def _close(metric, a, b):
    tol = {"um": 0.2, "mN": 0.05}.get(metric.rsplit("_", 1)[1], 0.0)
    return abs(a - b) <= max(0.02 * abs(b), tol)


def _mats(N=6):
    return mpc.build(N, 1e-3, 1e-3, 5e8, 1e5, 1.0)


def test_params_accept_force_keys():
    p = Params.model_validate(
        {"controller": {"f_max_mN": 2.0, "rho_f": 5e5, "force_sensor": True}, "sensor": {"force_noise_mN": 0.05}}
    )
    assert p.controller.f_max_mN == 2.0 and p.controller.rho_f == 5e5
    assert math.isinf(Params.model_validate({"controller": {"f_max_mN": "inf"}}).controller.f_max_mN)
    for bad in ({"f_max_mN": float("nan")}, {"f_max_mN": -1.0}, {"rho_f": 0.0}):
        with pytest.raises(ValidationError):
            Params.model_validate({"controller": bad})


@pytest.mark.parametrize("soft", [False, True])
def test_force_rows_enforce_the_cap(soft):
    """OSQP on the force QP: the predicted tip positions respect p_i (+ s_i) >= p_min_i; the
    hard row binds (a reference below the cap ends on it); an inf cap is the plain MPC."""
    mats = _mats()
    fq = mpc.build_force(mats, soft, 5e7)
    N = 6
    x0, a_hat = jnp.array([-120e-6, 0.0]), 0.0  # near the cap, pulled below it
    p_des, v_des = jnp.full(N, -300e-6), jnp.zeros(N)
    p_min = jnp.full(N, -125e-6)
    qp = mpc.force_vectors(fq, x0, a_hat, p_des, v_des, 10.0, 10.0, p_min)
    x, usable = OSQPSolver(fq.H, fq.A, 1e-9).solve(*(np.asarray(v) for v in qp))
    assert usable
    x = np.asarray(x.x)
    p = mats.Sx_p @ np.asarray(x0) + mats.Su_p @ x[:N]
    s = x[N:] if soft else np.zeros(N)
    assert np.all(p + s >= np.asarray(p_min) - 1e-9)
    if not soft:
        assert np.min(p) == pytest.approx(-125e-6, abs=1e-8)
    else:
        assert np.max(s) > 1e-6  # weight 5e7 against q_p 5e8: the slack takes most of the conflict
    no_cap = mpc.force_vectors(fq, x0, a_hat, p_des, v_des, 10.0, 10.0, jnp.full(N, -jnp.inf))
    base = mpc.qp_vectors(mats, x0, a_hat, p_des, v_des, 10.0, 10.0)
    assert np.all(np.isneginf(np.asarray(no_cap.l[2 * N : 3 * N])))
    x_inf, ok = OSQPSolver(fq.H, fq.A, 1e-9).solve(*(np.asarray(v) for v in no_cap))
    x_ref, ok_ref = OSQPSolver(mats.H, mats.A, 1e-9).solve(*(np.asarray(v) for v in base))
    assert ok and ok_ref
    np.testing.assert_allclose(np.asarray(x_inf.x)[:N], np.asarray(x_ref.x), atol=1e-7)


def test_registry_names():
    for name, soft in (("force_hard", False), ("force_soft", True)):
        spec = registry.get(name)
        assert spec.dof == 1 and spec.family.name == "force_mpc" and spec.switches["soft"] is soft


@pytest.fixture(scope="module")
def soft_both():
    ps = [_params(f_max_mN=2.0), _params(f_max_mN=2.0, force_sensor=True)]
    specs = [EpisodeSpec(i, "force_soft", 0, p) for i, p in enumerate(ps)]
    return ps, run_batch(specs), [run_episode(p, "force_soft", 0) for p in ps]


def test_force_soft_jax_equals_cpu(soft_both):
    _, jx, cp = soft_both
    for a, b in zip(jx, cp):
        assert a["status"] == b["status"] == "ok"
        for m in (
            "rms_e_free_um",
            "rms_e_contact_um",
            "peak_force_contact_mN",
            "max_slack_f_contact_um",
            "mean_slack_f_contact_um",
        ):
            assert _close(m, a[m], b[m]), (m, a[m], b[m])
        assert a["fallback_count"] == b["fallback_count"] == 0


def test_force_sensor_row_changes_the_episode(soft_both):
    """The sensed-force correction reaches the controller on both paths: the two variants
    differ, by the same amount on both (measured: 16.537 vs 16.499 um contact RMS; at the
    default rho_f the slack absorbs most of the row, so the correction moves little)."""
    _, jx, cp = soft_both
    d_jax = jx[1]["rms_e_contact_um"] - jx[0]["rms_e_contact_um"]
    d_cpu = cp[1]["rms_e_contact_um"] - cp[0]["rms_e_contact_um"]
    assert abs(d_cpu) > 0.01
    assert d_jax == pytest.approx(d_cpu, rel=0.2)


@pytest.fixture(scope="module")
def hard_recorded():
    params = _params(f_max_mN=2.0)
    qps = []
    row = run_episode(
        params,
        "force_hard",
        0,
        on_qp=lambda k, qp, x: qps.append(([np.asarray(v) for v in qp], x is not None)) if k >= 2000 else None,
    )
    return params, row, qps


def test_hard_admm_flags_what_osqp_flags(hard_recorded):
    """The recorded hard-row QPs from the contact phase, replayed through the batched path's
    warm-started ADMM in tick order: its unusable flags agree with OSQP's on >= 98 % of ticks,
    and both see the joint infeasibility on a large share of them."""
    params, row, qps = hard_recorded
    c = params.controller
    fq = mpc.build_force(_mats(c.horizon), False, c.rho_f)
    factors = admm.admm_setup(fq.H, fq.A, admm.ADMMSettings(rho=c.admm_rho))
    q, l, u = (jnp.asarray(np.stack([r[0][i] for r in qps])) for i in range(3))

    def body(warm, qlu):
        _, warm, usable = admm.admm_solve_usable(factors, *qlu, warm, c.admm_iters, c.admm_fail_res)
        return warm, usable

    _, usable = jax.jit(lambda q, l, u: jax.lax.scan(body, admm.admm_init_state(*fq.A.shape[::-1]), (q, l, u)))(q, l, u)
    osqp_ok = np.array([r[1] for r in qps])
    admm_ok = np.asarray(usable)
    assert len(qps) == 1500 and row["status"] == "ok"
    assert (~osqp_ok).mean() > 0.3, "the hard row must be infeasible on many contact ticks"
    assert (admm_ok != osqp_ok).mean() <= 0.02, ((~osqp_ok).sum(), (~admm_ok).sum(), (admm_ok != osqp_ok).sum())


def test_paper_tables_label_force_and_realism_rows():
    import pandas as pd

    from mcengine.analysis.paper import PAPER, row_labels, study_table

    force = pd.DataFrame(
        {
            "controller": ["force_hard", "force_soft"],
            "controller.f_max_mN": [math.inf, 2.0],
            "status": "ok",
            "t_fail_s": math.nan,
            "seed": 0,
            "rms_e_contact_um": [1.0, 2.0],
            "peak_force_contact_mN": [4.8, 4.6],
            "fallback_rate": [0.0, 0.0],
        }
    )
    assert list(row_labels("force", force)) == ["force_hard inf", "force_soft 2"]
    assert set(row_labels("force", force)) <= set(PAPER["force"])
    realism = pd.DataFrame(
        {
            "controller": "force_soft",
            "status": "ok",
            "t_fail_s": math.nan,
            "seed": 0,
            "episode_id": range(5),
            "plant.tip": ["capsule", "probe_box", "capsule", "capsule", "probe_box"],
            "plant.phantom": ["stiff", "stiff", "soft", "stiff", "soft"],
            "controller.force_sensor": [False, False, False, True, True],
            "rms_e_contact_um": 1.0,
            "peak_force_contact_mN": [4.0, 4.1, 4.2, 3.5, 3.6],
        }
    )
    assert list(row_labels("realism", realism)) == list(PAPER["realism"])
    table = study_table("realism", realism)
    assert "| force sensor | 1 | ok 1 | 1 (330.7) | 3.5 (3.78) | 1.5 (1.78) |" in table


def _paper_frames():
    import pandas as pd

    from mcengine.analysis.paper import PAPER, REALISM_CASES

    force = pd.DataFrame(
        [
            {
                "controller": lab.split()[0],
                "controller.f_max_mN": float(lab.split()[1]),
                "status": "ok",
                "t_fail_s": math.nan,
                "seed": 0,
                **vals,
            }
            for lab, vals in PAPER["force"].items()
        ]
    )
    zips = {
        "baseline": ("capsule", "stiff", False),
        "needle geometry": ("probe_box", "stiff", False),
        "phantom compliance": ("capsule", "soft", False),
        "force sensor": ("capsule", "stiff", True),
        "all three": ("probe_box", "soft", True),
    }
    realism = pd.DataFrame(
        [
            {
                "controller": "force_soft",
                "status": "ok",
                "t_fail_s": math.nan,
                "seed": 0,
                "plant.tip": zips[c][0],
                "plant.phantom": zips[c][1],
                "controller.force_sensor": zips[c][2],
                **PAPER["realism"][c],
            }
            for c in REALISM_CASES
        ]
    )
    return force, realism


def test_force_and_realism_orderings_hold_on_the_paper_numbers_and_can_fail():
    from mcengine.analysis.paper import force_orderings, realism_orderings

    force, realism = _paper_frames()
    checks = force_orderings(force) + realism_orderings(realism)
    assert len(checks) == 11 and all(ok for _, ok in checks), [t for t, ok in checks if not ok]
    # our own finding: a soft cap that barely binds (16 um at 2.0 mN) fails the trade-off claim
    weak = force.copy()
    for cap, rms in ((4.5, 1.9), (4.0, 4.7), (3.0, 10.3), (2.0, 16.0), (1.5, 18.8)):  # our rho_f = 5e7 run
        weak.loc[(weak.controller == "force_soft") & (weak["controller.f_max_mN"] == cap), "rms_e_contact_um"] = rms
    assert [ok for _, ok in force_orderings(weak)] == [True] * 5 + [False, True]
    # a sensor row that changes nothing fails both of its claims
    same = realism.copy()
    i = same.index[same["controller.force_sensor"] & (same["plant.tip"] == "capsule")][0]
    same.loc[i, ["rms_e_contact_um", "peak_force_contact_mN"]] = [175.7, 4.29]
    assert [ok for _, ok in realism_orderings(same)] == [True, True, False, False]


def test_a_case_whose_episodes_all_fail_does_not_shift_the_later_labels():
    """Zip studies are labelled by file order: labelling only the ok episodes gave a wholly
    failed case's label to the next case (realism's "needle geometry" failed: "phantom
    compliance" got its numbers, and so on)."""
    from mcengine.analysis.paper import REALISM_CASES, _label_means

    _, realism = _paper_frames()
    failed = realism.copy()
    failed.loc[failed.index[1], "status"] = "qp_infeasible"
    means = _label_means("realism", failed, ["rms_e_contact_um"])
    assert REALISM_CASES[1] not in means.index
    for k, c in enumerate(REALISM_CASES[2:], start=2):
        assert means.loc[c, "rms_e_contact_um"] == realism.loc[k, "rms_e_contact_um"]
