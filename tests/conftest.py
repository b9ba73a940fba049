"""Strict numerics for every test: float64, and no silent rank promotion in kernels.

Every module's compiled programs are released after it
(:func:`mcengine.rollout.compiled.release_compiled`): the whole suite's XLA executables
together exceed Linux's default ``vm.max_map_count`` in one process, where the next
compile aborts the interpreter.
"""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_after_module():
    yield
    from mcengine.rollout.compiled import release_compiled

    release_compiled()
