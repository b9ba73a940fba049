"""Compiler options of the rollouts (``mcengine.rollout.xla_options``): XLA:CPU programs
restrict YNNPACK to single dot products, other platforms and jaxlibs that do not know
the option get XLA's defaults, and the batched rollout is compiled with them."""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest

from mcengine.episode import EpisodeSpec
from mcengine.params import Params
from mcengine.rollout import batched, xla_options


@pytest.fixture
def fresh_options(monkeypatch):
    xla_options.for_platform.cache_clear()
    yield monkeypatch
    xla_options.for_platform.cache_clear()


def test_only_cpu_programs_get_options(fresh_options):
    assert xla_options.for_platform("gpu") == {}
    assert xla_options.for_platform("cpu") == xla_options.CPU


def test_an_option_this_jaxlib_refuses_gives_the_defaults(fresh_options):
    fresh_options.setattr(xla_options, "CPU", {"xla_cpu_experimental_ynn_fusion_type": "NO_SUCH_FUSION_TYPE"})
    assert xla_options.for_platform("cpu") == {}


def _ynn_roots(hlo: str) -> set[str]:
    """The root instruction kind of every YNNPACK fusion of an optimized HLO module."""
    roots = set()
    for name in re.findall(r'calls=%([\w.\-]+), backend_config=\{"fusion_config":\{"kind":"__ynn_fusion"', hlo):
        body = hlo[hlo.index(f"\n%{name} ") :]
        body = body[: body.index("\n}\n")]
        roots.add(re.search(r"ROOT %[\w.\-]+ = \S+ (\w[\w\-]*)\(", body).group(1))
    return roots


@pytest.mark.slow  # two compiles of the full 1-DOF rollout (ours and XLA's defaults): minutes on 2 cores
def test_batched_rollout_compiles_with_dot_only_ynn_fusions():
    """The 1-DOF rollout (MJX plant + MPC) compiled by the batched path holds YNNPACK
    fusions of dot products only; the same function compiled with XLA's defaults also
    fuses reductions there (the slow ones), so the check fails if the options are lost."""
    p = Params.model_validate({"duration_s": 0.01})
    # 120 episodes: at a batch of 2 XLA fuses no reduction into YNNPACK either way
    prep = batched.prepare_group([EpisodeSpec(i, "preview_mpc", i, p) for i in range(120)], p)
    with jax.enable_x64(prep.fn.x64):
        ours = prep.fn.fn.lower(*prep.args).compile()
        default = jax.jit(prep.fn.fn.__wrapped__).lower(*prep.args).compile()
    assert _ynn_roots(ours.as_text()) <= {"dot"}
    assert _ynn_roots(default.as_text()) - {"dot"}
    with jax.enable_x64(prep.fn.x64):
        a, b = ours(*prep.args), default(*prep.args)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):  # the arithmetic is the same here
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
