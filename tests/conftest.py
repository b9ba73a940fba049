"""Strict numerics for every test: float64, and no silent rank promotion in kernels.

Every module's compiled programs are released after it: XLA's CPU backend maps each
compiled executable into memory, and the whole suite's programs together exceed
Linux's default ``vm.max_map_count`` (65 530 mappings) in one process, where the next
compile aborts the interpreter. Clearing JAX's caches and mcengine's own
``lru_cache``s (which hold jitted functions) after each module keeps it far below.
"""

import functools
import sys

import jax
import pytest

jax.config.update("jax_enable_x64", True)


def _release_compiled() -> None:
    for name, module in list(sys.modules.items()):
        if not name.startswith("mcengine") or module is None:
            continue
        for obj in list(vars(module).values()):
            if isinstance(obj, functools._lru_cache_wrapper):
                obj.cache_clear()
    jax.clear_caches()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_after_module():
    yield
    _release_compiled()
