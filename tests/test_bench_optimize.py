"""``mcengine bench --workload optimize`` (mcengine.bench.optimize_step): its problems are
valid optimize configs, its bad options exit before any compute, and (slow) one step's two
evaluations agree and a CMA-ES generation is one batched rollout."""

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
    g = optimize_step.generation_cost(4, 2, 3.0)
    assert g["episodes"] == 8 and g["structures"] == 1 and g["rollout_programs_compiled"] <= 1
