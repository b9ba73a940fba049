"""mcengine: JAX-batched Monte Carlo and sensitivity engine for preview-based
relative-motion control of thread insertion into pulsating tissue.

Importing it sets no JAX option: the rollouts scope their precision
(:mod:`mcengine.rollout.precision`).
"""

__version__ = "0.1.0"
