"""`mcengine run`'s per-step traces: the metrics recomputed from a trace (plain numpy,
from the table's own columns) equal that episode's sweep row, on both backends (each JAX
structure is two compiles, the recording rollout and the sweep's: the default run traces
the preview MPC on JAX, lab-PD under ``-m slow``)."""

import numpy as np
import pandas as pd
import pytest

from mcengine.config.schema import StudyConfig
from mcengine.rollout import run_episodes
from mcengine.studies.run import run_traces

# The episodes of tests/test_equivalence.py (1-DOF) and tests/test_3dof.py (3-DOF): the sweep
# rows' rollouts are the programs those tests compiled (the persistent cache of the test run).
SHORT = {
    1: {"duration_s": 4.0, "task": {"contact_window_s": (3.0, 4.0)}},
    3: {"duration_s": 3.5, "task": {"contact_window_s": (3.0, 3.5)}},
}


def _config(backend, dof=1, controllers=("lab_pd", "preview_mpc")):
    return StudyConfig.model_validate(
        {"study": "t", "controllers": list(controllers), "backend": backend, "plant": {"dof": dof}, **SHORT[dof]}
    )


def _recompute(tr: pd.DataFrame, params) -> dict:
    """Window reductions of the trace's columns, independent of mcengine.metrics."""
    t = tr["t_s"].to_numpy()

    def win(span):
        return (t >= span[0]) & (t < span[1])

    free, contact = win(params.task.free_window_s), win(params.task.contact_window_s)
    e, edot, f = tr["e_um"].to_numpy(), tr["edot_mm_s"].to_numpy(), tr["force_mN"].to_numpy()
    out = {
        "rms_e_free_um": np.sqrt(np.mean(e[free] ** 2)),
        "rms_e_contact_um": np.sqrt(np.mean(e[contact] ** 2)),
        "peak_edot_free_mm_s": np.max(np.abs(edot[free])),
        "peak_edot_contact_mm_s": np.max(np.abs(edot[contact])),
        "peak_force_contact_mN": np.max(f[contact]),
        "force_ripple_contact_mN": np.max(f[contact]) - np.min(f[contact]),
    }
    # The window labels agree with the windows.
    assert set(tr.loc[free, "window"]) == {"free"} and set(tr.loc[contact, "window"]) == {"contact"}
    return out


@pytest.mark.parametrize(
    "backend, controllers",
    [
        ("cpu", ("lab_pd", "preview_mpc")),
        ("jax", ("preview_mpc",)),
        pytest.param("jax", ("lab_pd",), marks=pytest.mark.slow),
    ],
)
def test_metrics_from_the_trace_equal_the_sweep_row(backend, controllers):
    cfg = _config(backend, controllers=controllers)
    rows, table = run_traces(cfg)
    from mcengine.studies.run import _episodes

    specs = _episodes(cfg, None)
    sweep_rows = run_episodes(specs, backend)
    for spec, row in zip(specs, sweep_rows):
        tr = table[table["controller"] == spec.controller]
        assert len(tr) == 4000 and (tr["status"] == "ok").all()
        np.testing.assert_allclose(tr["e_um"], tr["r_ref_um"] - tr["r_um"], atol=1e-9)
        for m, v in _recompute(tr, spec.params).items():
            assert v == pytest.approx(row[m], rel=1e-9, abs=1e-9), (backend, spec.controller, m)
    if "preview_mpc" in controllers:
        mpc = table[table["controller"] == "preview_mpc"]
        # The preview MPC's surface estimate tracks the true surface once the KF has converged.
        late = mpc["t_s"] > 1.0
        assert np.max(np.abs(mpc.loc[late, "d_hat_um"] - mpc.loc[late, "d_um"])) < 60.0
    if "lab_pd" in controllers:
        assert table.loc[table["controller"] == "lab_pd", "d_hat_um"].isna().all()


def test_3dof_trace_has_the_lateral_columns_and_matches_its_row():
    cfg = _config("jax", dof=3, controllers=("coupled_soft",))
    (row,), table = run_traces(cfg)
    for c in ("e_x_um", "e_y_um", "e_lat_um", "shear_mm_s", "friction_mN", "slack_mm_s", "fallback"):
        assert c in table.columns
    np.testing.assert_allclose(table["e_lat_um"], np.hypot(table["e_x_um"], table["e_y_um"]), rtol=1e-9)
    contact = table["window"] == "contact"
    assert table.loc[contact, "shear_mm_s"].max() == pytest.approx(row["peak_shear_contact_mm_s"], rel=1e-9)
    assert np.sqrt(np.mean(table.loc[contact, "e_lat_um"] ** 2)) == pytest.approx(row["rms_lat_contact_um"], rel=1e-9)
