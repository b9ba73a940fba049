"""One compiled program per structure, whatever the chunking (mcengine/rollout/batched.py).

The sweep pads each structure's groups to the most of its episodes any chunk holds
(:func:`mcengine.studies.sweep.batch_shapes`), so a plan whose last chunk is short
compiles each structure once, and the padded rows never reach the store: the rows are
those of the same chunks run unpadded, bit for bit. The compile key carries every solver
setting through one :class:`mcengine.qp.solvers.Settings`.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from mcengine.config.plan import make_plan
from mcengine.config.schema import StudyConfig
from mcengine.params import ControllerParams, Params
from mcengine.qp import solvers
from mcengine.rollout import batched, executables
from mcengine.rollout.compiled import release_compiled
from mcengine.studies.sweep import batch_shapes, run_sweep

SHORT = {"duration_s": 0.3, "task": {"contact_window_s": (0.1, 0.3)}}


@pytest.fixture(autouse=True)
def _no_stored_executables(monkeypatch):
    """These tests count compiles: no program may come from a stored executable
    (tests/test_executables.py covers those)."""
    monkeypatch.setattr(executables, "directory", lambda: None)


def _key(controller: str = "preview_mpc", **changes):
    p = Params()
    return batched.compile_key(p.model_copy(update={"controller": p.controller.model_copy(update=changes)}), controller)


def _other(value):
    if isinstance(value, str):  # a choice (controller.qp_kernel): another of its values
        return {"jnp": "pallas", "pallas": "jnp"}[value]
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    return value * 0.5


def test_settings_read_every_solver_field_of_params():
    # the solver choice, what the batch and device give, and a merged structure's pinned rows
    derived = {"kind", "capacity", "blocks", "pinned"}
    assert {f.name for f in dataclasses.fields(solvers.Settings)} - derived == set(solvers.PARAMS)
    solver_fields = {n for n in ControllerParams.model_fields if n.startswith(("admm_", "qp_"))}
    assert solver_fields == set(solvers.PARAMS.values())
    p = Params()
    s = solvers.Settings.from_params(p, batched.group_structure(p, "preview_mpc").st.qp)
    for name, field in solvers.PARAMS.items():
        assert getattr(s, name) == getattr(p.controller, field)


def test_every_solver_field_changes_the_compile_key():
    base = _key()
    c = Params().controller
    for field in solvers.PARAMS.values():
        assert _key(**{field: _other(getattr(c, field))}) != base, field
    assert _key(solver="unconstrained") != base
    assert _key(solver="admm") == base  # the default, spelled out
    with pytest.raises(ValueError, match="osqp"):
        _key(solver="osqp")
    # a family without a QP has no solver: its key ignores the solver fields
    assert _key("lab_pd", admm_iters=7) == _key("lab_pd")


def test_structure_is_built_once_per_group():
    p = Params()
    g = batched.group_structure(p, "preview_mpc")
    assert g is batched.group_structure(p, "preview_mpc")
    assert g.key == batched.compile_key(p, "preview_mpc") and g.solver == solvers.Settings.from_params(p, g.st.qp)


def _config(**kw) -> StudyConfig:
    base = dict(study="shapes", controllers=["lab_pd", "impedance"], seeds={"count": 5}, backend="jax", **SHORT)
    return StudyConfig.model_validate({**base, **kw})


def test_batch_shapes_follow_the_plan():
    # lab_pd: episodes 0-4 (chunk 0); impedance: 5-6 (chunk 0) and 7-9 (chunk 1)
    plan = make_plan(_config(chunk_size=7))
    shapes = batch_shapes(plan)
    p = plan.params[0]
    assert shapes == {
        batched.compile_key(p, "lab_pd"): batched.BatchShape(5, 1),
        batched.compile_key(p, "impedance"): batched.BatchShape(3, 1),
    }
    # the 2x2 ablation (one structure) at 64 episodes a chunk: 64 + 56, at most 3 controllers a chunk
    ablation = make_plan(
        StudyConfig.model_validate(
            dict(study="a", controllers=["neither", "preview_only", "offset_free_only", "full"], seeds={"count": 30})
        )
    )
    assert list(batch_shapes(ablation).values()) == [batched.BatchShape(64, 3)]


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y)) for x, y in ((a[k], b[k]) for k in a)
    )


def test_short_last_chunk_compiles_once_per_structure(tmp_path):
    config = _config(chunk_size=7)
    plan = make_plan(config)
    batched.stats.reset()
    df = run_sweep(config, tmp_path / "out", quiet=True, print_summary=False)
    assert batched.stats.compiles == 2  # one per structure, though impedance runs 2 + 3 episodes
    assert batched.stats.reused == 1
    # the same chunks unpadded: impedance's two-episode group compiles a program of its own
    batched.stats.reset()
    reference = [row for i in range(plan.n_chunks) for row in batched.run_batch(list(plan.chunk(i)), on_compile=None)]
    assert batched.stats.compiles == 1 and batched.stats.reused == 2
    rows = df.sort_values("episode_id").to_dict("records")
    assert len(rows) == len(reference) == plan.n_episodes
    for got, want in zip(rows, reference):
        assert _same({k: got[k] for k in want}, want)


def test_compiles_are_announced_and_reused():
    specs = list(make_plan(_config(controllers=["lab_pd"], seeds={"count": 3})).episodes)
    shapes = {batched.compile_key(specs[0].params, "lab_pd"): batched.BatchShape(3)}
    notes = []
    release_compiled()
    batched.stats.reset()
    with batched.options(on_compile=lambda what, s: notes.append((what, s))):
        first = batched.run_batch(specs)
        pair = batched.run_batch(specs[:2], shapes=shapes)  # padded to the program of three
        alone = batched.run_batch(specs[:1], shapes=shapes)  # a lone episode keeps its batch of one
    assert notes[0] == ("lab_pd (1-DOF, 3 episodes, float64)", None) and notes[1][1] > 0
    assert notes[2] == ("lab_pd (1-DOF, 1 episode, float64)", None) and len(notes) == 4
    assert batched.stats.compiles == 2 and batched.stats.reused == 1
    assert _same(pair[0], first[0]) and _same(pair[1], first[1]) and alone[0]["status"] == first[0]["status"]
