"""mcengine: JAX-batched Monte Carlo and sensitivity engine for preview-based
relative-motion control of thread insertion into pulsating tissue."""

__version__ = "0.1.0"

import jax as _jax

# The engine computes in float64 (unit tests and the CPU reference rely on it);
# the batched path runs in float32 when ``Params.dtype`` says so.
_jax.config.update("jax_enable_x64", True)
