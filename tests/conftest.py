"""Strict numerics for every test: float64, and no silent rank promotion in kernels.

Every module's compiled programs are released after it
(:func:`mcengine.rollout.compiled.release_compiled`): the whole suite's XLA executables
together exceed Linux's default ``vm.max_map_count`` in one process, where the next
compile aborts the interpreter.

A test run shares one persistent compilation cache (a fresh temporary directory, also
seen by the xdist workers, the subprocesses the tests start and the commands they run,
whatever ``MCENGINE_COMPILE_CACHE`` the developer has set): a program that a later module builds again
after that release is loaded instead of compiled again. Each program is still compiled
once per test run; the cache only changes how long the suite takes.
"""

import os
import shutil
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)

_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ  # xdist workers inherit the controller's
_CACHE = os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="mcengine-jax-cache-") if _OWN_CACHE else ""
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ["MCENGINE_COMPILE_CACHE"] = _CACHE or "off"  # the commands' cache (mcengine.rollout.compile_cache): this one
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"])
)


def pytest_unconfigure(config):
    if _OWN_CACHE:  # the process that made the directory removes it (a user's own cache stays)
        shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_after_module():
    yield
    from mcengine.rollout.compiled import release_compiled

    release_compiled()
