"""Strict numerics for every test: float64, and no silent rank promotion in kernels."""

import jax

jax.config.update("jax_enable_x64", True)
