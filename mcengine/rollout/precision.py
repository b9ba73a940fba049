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
    """float64 -> float32 and int64 -> int32 leaves for a float32 run; unchanged otherwise.
    Host (NumPy) leaves are cast on the host, device leaves by one compiled program for
    all of them (a cast per leaf would compile one small program per shape)."""
    if dtype == "float64":
        return tree
    leaves, treedef = jax.tree.flatten(tree)
    on_device = []
    for i, x in enumerate(leaves):
        if isinstance(x, np.ndarray) and _single(x.dtype) is not None:
            leaves[i] = x.astype(_single(x.dtype))
        elif isinstance(x, jax.Array) and _single(x.dtype) is not None:
            on_device.append(i)
    if on_device:
        targets = tuple(np.dtype(_single(leaves[i].dtype)).name for i in on_device)
        for i, y in zip(on_device, _cast_program(targets)([leaves[i] for i in on_device])):
            leaves[i] = y
    return jax.tree.unflatten(treedef, leaves)


def _single(dtype):
    """The single-precision counterpart of a 64-bit dtype (None: kept as it is)."""
    if jnp.issubdtype(dtype, jnp.floating):
        return None if dtype == np.float32 else np.float32
    return {np.dtype(np.int64): np.int32, np.dtype(np.uint64): np.uint32}.get(np.dtype(dtype))


@functools.lru_cache(maxsize=64)
def _cast_program(targets: tuple[str, ...]):
    return jax.jit(lambda xs: [x.astype(t) for x, t in zip(xs, targets)])
