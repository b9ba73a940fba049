"""Releasing compiled programs in a long-lived process.

XLA's CPU backend maps every compiled executable (each jitted rollout, and each eager
JAX op at each new shape) into memory with its own mappings. A process that runs many
studies one after another — ``mcengine reproduce``, the test suite — accumulates them
until Linux's ``vm.max_map_count`` (65 530 by default) is reached, and the next compile
aborts the interpreter ("LLVM ERROR: Unable to allocate section memory"). Between
independent units of work, drop them: JAX's own caches and mcengine's ``lru_cache``s and
:class:`ProgramCache`s, which hold jitted functions, compiled executables and built
structures. Everything is rebuilt on demand.
"""

from __future__ import annotations

import functools
import sys

import jax


class ProgramCache(dict):
    """A module's compiled executables by key (a plain dict), emptied by :func:`release_compiled`."""

    def cache_clear(self) -> None:
        self.clear()


def release_compiled() -> None:
    """Clear every mcengine ``functools.lru_cache`` and :class:`ProgramCache` and JAX's
    compilation caches."""
    for name, module in list(sys.modules.items()):
        if not name.startswith("mcengine") or module is None:
            continue
        for obj in list(vars(module).values()):
            if isinstance(obj, (functools._lru_cache_wrapper, ProgramCache)):
                obj.cache_clear()
    jax.clear_caches()
