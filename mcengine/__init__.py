"""mcengine: JAX-batched Monte Carlo and sensitivity engine for preview-based
relative-motion control of thread insertion into pulsating tissue."""

__version__ = "0.1.0"
