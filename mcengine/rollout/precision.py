"""Where the arithmetic precision is set: around a rollout, not at import.

The engine computes in float64 (the CPU reference, the unit tests, the default batched
path); ``Params.dtype = "float32"`` runs a batched group in single precision. Both are
scoped with ``jax.enable_x64`` so importing mcengine changes no global JAX setting.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def float64(fn):
    """Run ``fn`` with float64 enabled (build constants, trace and run in double)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.enable_x64(True):
            return fn(*args, **kwargs)

    return wrapper


class Precision(NamedTuple):
    """A jitted function traced and run at one precision (``Params.dtype``).

    float32 traces with ``jax_enable_x64`` off, so every constant the rollout closes
    over (structure matrices, gains, indices) becomes float32/int32 too; the
    arguments are cast by :func:`cast_args`.
    """

    fn: Any
    x64: bool

    def __call__(self, *args):
        with jax.enable_x64(self.x64):
            return self.fn(*args)

    def lower(self, *args):
        with jax.enable_x64(self.x64):
            return self.fn.lower(*args)


def cast_args(tree, dtype: str):
    """float64 -> float32 and int64 -> int32 leaves for a float32 run; unchanged otherwise."""
    if dtype == "float64":
        return tree

    def cast(x):
        if isinstance(x, jax.Array | np.ndarray):
            if jnp.issubdtype(x.dtype, jnp.floating):
                return jnp.asarray(x, jnp.float32)
            if x.dtype == np.int64:
                return jnp.asarray(x, jnp.int32)
            if x.dtype == np.uint64:
                return jnp.asarray(x, jnp.uint32)
        return x

    return jax.tree.map(cast, tree)
