"""``mcengine bench --workload optimize`` (mcengine.bench.optimize_step): its problems are
valid optimize configs, its bad options exit before any compute, its memory line reports
the plain and the checkpointed reverse form, and (slow) one step's two evaluations agree
and a CMA-ES generation is one batched rollout."""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mcengine.bench import optimize_step  # noqa: E402
from mcengine.bench.throughput import main  # noqa: E402


@pytest.mark.parametrize("method", ["gradient", "cmaes"])
def test_the_workload_is_a_valid_optimize_problem(method):
    c = optimize_step._config(3.0, 16, method, population=32 if method == "cmaes" else None)
    o = c.optimize
    assert list(o.variables) == list(optimize_step.VARIABLES)
    assert o.scenarios.n == 16 and list(o.scenarios.parameters) == list(optimize_step.SCENARIO_PARAMETERS)
    assert (o.population == 32) is (method == "cmaes")
    m = optimize_step._config(3.0, 2, "gradient", solver=optimize_step.MEMORY_SOLVER)
    assert m.controller.solver == "unconstrained"


@pytest.mark.parametrize("flags", [{"dtype": "float32"}, {"admm_iters": 10}, {"cpu_episodes": 0}])
def test_options_it_does_not_take_exit_before_compute(flags, tmp_path):
    with pytest.raises(SystemExit, match="optimize workload"):
        main(workload="optimize", json_out=str(tmp_path / "o.json"), **flags)
    assert not (tmp_path / "o.json").exists()


@pytest.mark.slow  # three compiles of a 3 s rollout (plain, forward mode, the generation's shape)
def test_one_step_and_one_generation():
    s = optimize_step.step_costs(4, 3.0)
    assert s["episodes"] == 4 and s["variables"] == 3
    # the gradient step's objective is the plain rollout's, from the same episodes
    assert s["objective_in_gradient_step"] == pytest.approx(s["objective"], rel=1e-12)
    assert np.isfinite(s["grad_norm"]) and s["grad_norm"] > 0
    assert 0 < s["setups_s"] < s["gradient_s"]  # the step's seven set-ups are part of it
    g = optimize_step.generation_cost(4, 2, 3.0)
    assert g["episodes"] == 8 and g["structures"] == 1 and g["rollout_programs_compiled"] <= 1


def test_the_two_reverse_forms_are_compared_on_finite_entries():
    a = [np.array([1.0, np.nan, -4.0]), np.array([[2.0]])]
    assert optimize_step._rel_diff(a, [x.copy() for x in a]) == 0.0
    b = [np.array([1.0, np.nan, -4.0 + 4e-12]), np.array([[2.0]])]
    assert optimize_step._rel_diff(a, b) == pytest.approx(1e-12, rel=1e-3)  # over the largest magnitude, 4
    c = [np.array([1.0, 0.0, -4.0]), np.array([[2.0]])]  # a NaN in one form only: not the same gradient
    assert optimize_step._rel_diff(a, c) == float("inf")


def test_the_memory_line_reports_both_reverse_forms():
    m = {"episodes": 2, "steps": 3000, "segment": 50, "rollout_temp_bytes": 5e4, "forward_temp_bytes": 8e4}
    m |= {"reverse_temp_bytes": 1.12e8, "reverse_bytes_per_step_episode": 1.87e4}
    m |= {"reverse_checkpointed_temp_bytes": 3e6, "reverse_checkpointed_bytes_per_step_episode": 5e2}
    out = {"workload": "w", "duration_s": 3.0, "dtype": "float64", "steps": [], "generation": None, "memory": m}
    out["device"] = {"jax_backend": "cpu", "device_kind": "cpu", "jax": jax.__version__}
    text = optimize_step.format_table(out)
    assert "reverse 112.0 MB" in text and "reverse checkpointed (50-step segments) 3.00 MB" in text
    assert "reverse step" not in text  # untimed
    m |= {"reverse_s": 2.0, "reverse_checkpointed_s": 3.0, "checkpoint_time_ratio": 1.5}
    m |= {"checkpoint_max_rel_diff": 1e-15, "reverse_compile_s": 100.0, "reverse_checkpointed_compile_s": 120.0}
    assert "2.00 s plain, 3.00 s checkpointed (1.50x" in optimize_step.format_table(out)
