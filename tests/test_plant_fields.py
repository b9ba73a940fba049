"""Plant points differing only in numbers share one compiled model (mcengine/plant/fields.py).

The batched fields must be what compiling each point's MJCF gives, leaf for leaf of the
MJX model; no controller may read the keys whose episodes share an initial carry.
"""

import jax
import numpy as np
import pytest

from mcengine.control import registry
from mcengine.episode import EpisodeSpec
from mcengine.params import Params, PlantParams
from mcengine.plant import fields, mjx_plant
from mcengine.rollout import tick

rng = np.random.default_rng(3)


def _random_plant(dof, tip, contact):
    return PlantParams(
        dof=dof,
        tip=tip,
        contact=contact,
        mass_ratio=rng.uniform(0.5, 1.5),
        tissue_mass_kg=rng.uniform(0.2, 1.0),
        servo_kp=rng.uniform(2e3, 1e4),
        servo_kv=rng.uniform(20, 200),
        phantom=rng.choice(["stiff", "soft"]),
        k_env_ratio=rng.uniform(0.3, 3.0),
        contact_damping_ratio=rng.uniform(0, 2),
        friction=rng.uniform(0, 1),
    )


def _assert_same_model(a, b, rtol=1e-12):
    la = jax.tree_util.tree_flatten_with_path(a)[0]
    lb = jax.tree.leaves(b)
    assert len(la) == len(lb)
    for (path, x), y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype, jax.tree_util.keystr(path)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-300, err_msg=jax.tree_util.keystr(path))
        else:
            np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(path))


@pytest.mark.parametrize(
    "dof, tip, contact",
    [
        (1, "capsule", "default"),
        (3, "capsule", "default"),
        (1, "probe_box", "stiff_contact"),
        (3, "probe_box", "default"),
    ],
)
def test_fields_equal_the_compiled_model_on_every_leaf(dof, tip, contact):
    for _ in range(3):
        p = _random_plant(dof, tip, contact)
        _assert_same_model(mjx_plant.with_fields(p), mjx_plant.mjx_model(p)[0])


def test_a_batch_of_plants_is_one_layout_with_stacked_fields():
    plants = [_random_plant(1, "capsule", "default") for _ in range(4)]
    model, axes, _ = mjx_plant.plant_batch(plants)
    batched = [
        k
        for k, ax in zip(
            jax.tree_util.tree_flatten_with_path(model)[0], jax.tree.leaves(axes, is_leaf=lambda x: x is None)
        )
        if ax == 0
    ]
    names = {jax.tree_util.keystr(path) for path, _ in batched}
    assert names and names <= {f".{f}" for f in fields.FIELDS} | {f".stat.{s}" for s in fields.STAT}
    for i, p in enumerate(plants):
        row = jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[i], model, axes, is_leaf=lambda x: x is None)
        _assert_same_model(row, mjx_plant.mjx_model(p)[0])


@pytest.mark.parametrize(
    "dof, differ",
    [(1, {"mass_ratio": (0.8, 1.2)}), (3, {"friction": (0.2, 0.3)}), (1, {"tissue_mass_kg": (0.4, 0.6)})],
)
def test_a_field_the_batch_shares_keeps_its_value(dof, differ):
    """Plants that differ in one field and share non-default values of the others: the
    shared values are in the batch's model (they were left at the layout's defaults)."""
    shared = {"k_env_ratio": 0.255, "contact_damping_ratio": 1.3, "servo_kp": 6000.0}
    ((key, values),) = differ.items()
    plants = [PlantParams(dof=dof, **{**shared, key: v}) for v in values]
    model, axes, _ = mjx_plant.plant_batch(plants)
    for i, p in enumerate(plants):
        row = jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[i], model, axes, is_leaf=lambda x: x is None)
        _assert_same_model(row, mjx_plant.mjx_model(p)[0])


def test_layout_keeps_what_is_not_a_field():
    p = _random_plant(3, "probe_box", "stiff_contact")
    lay = fields.layout(p)
    assert (lay.dof, lay.tip, lay.contact, lay.timestep_s, lay.tip_mass_kg) == (
        3,
        "probe_box",
        "stiff_contact",
        p.timestep_s,
        p.tip_mass_kg,
    )
    assert all(getattr(lay, k) == PlantParams.model_fields[k].default for k in fields.KEYS)


@pytest.mark.parametrize("name", sorted(registry.CONTROLLERS))
def test_no_controller_reads_the_field_keys(name):
    """The claim behind sharing one initial carry: consts and initial state are the same
    for plants that differ only in fields.KEYS."""
    spec = registry.get(name)
    base = Params.model_validate({"plant": {"dof": spec.dof}})
    other = base.model_copy(update={"plant": _random_plant(spec.dof, "capsule", "default")})
    S = tick.make_structure(base, spec)
    assert tick.structure_key(other, spec) == S.key
    a = jax.tree.leaves(tick.initial(S, base, spec.family.consts(base, S.static, spec.switches), 3))
    b = jax.tree.leaves(tick.initial(S, other, spec.family.consts(other, S.static, spec.switches), 3))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_batched_plants_equal_one_plant_at_a_time():
    from mcengine.rollout.batched import run_batch

    # Plain ADMM on every tick: a batch of 3 and a batch of 1 round differently (1e-17 N on
    # the first command), and with the shortcut's exact tests such a difference can send a
    # tick to the exact tier in one run and to the 50-iteration ADMM in the other (seen on
    # the third plant, 89 % of whose ticks need ADMM: 1.7e-9 N apart from tick 38 on). This
    # test is about the plant fields, so it keeps the solver free of such branches.
    base = Params.model_validate(
        {
            "duration_s": 0.4,
            "task": {
                "approach_s": [0.0, 0.1],
                "free_window_s": [0.1, 0.2],
                "ramp_s": [0.2, 0.3],
                "contact_window_s": [0.3, 0.4],
            },
            "controller": {"qp_shortcut": False},
        }
    )
    plants = [
        base.plant.model_copy(update={"mass_ratio": m, "k_env_ratio": k})
        for m, k in ((0.8, 1.0), (1.2, 0.5), (1.0, 2.0))
    ]
    specs = [EpisodeSpec(i, "preview_mpc", 0, base.model_copy(update={"plant": pl})) for i, pl in enumerate(plants)]
    together = run_batch(specs)
    for s, row in zip(specs, together):
        alone = run_batch([s])[0]
        assert row["status"] == alone["status"] == "ok"
        for k in ("rms_e_free_um", "rms_e_contact_um", "peak_force_contact_mN"):
            assert row[k] == pytest.approx(alone[k], rel=1e-12, abs=1e-12), k
    # the plants did differ
    assert len({r["rms_e_free_um"] for r in together}) == 3


def test_bench_sobol_prepares_a_plant_design_as_one_structure(tmp_path, capsys):
    """``mcengine bench --workload sobol`` bookkeeping at a tiny size (preparation only:
    no timed assertion, no compile): the design's rows share one compiled structure and
    one layout, the row counts follow the Saltelli scheme."""
    import json

    from mcengine.bench import sampling as bench_design
    from mcengine.bench import throughput as bench

    assert bench_design._sobol_n(100_000) == 16384 and bench_design._sobol_n(120, at_least=True) == 32
    out_json = tmp_path / "sobol.json"
    assert bench.main(sizes="0", duration_s=0.1, workload="sobol", prep_rows=100, json_out=str(out_json)) == 0
    out = json.loads(out_json.read_text())
    assert out["prep"]["design_n"] == 16 and out["prep"]["rows"] == 16 * (len(bench_design.PARAMETERS) + 2)
    assert out["prep"]["prepare_s"] > 0 and out["results"] == []
    assert "96-row design" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="prep-rows"):
        bench.main(workload="ablation", prep_rows=10)
