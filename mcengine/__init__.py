"""mcengine: JAX-batched Monte Carlo and sensitivity engine for preview-based
relative-motion control of thread insertion into pulsating tissue.

The public API, each name imported from its module on first use (PEP 562), so
``import mcengine`` imports no JAX (nor pydantic, pandas or MuJoCo):

- :class:`Family`, :class:`Obs`, :class:`QPSpec`: the controller-family protocol
  (:mod:`mcengine.control.family`);
- :class:`Metric`: one declared result column (:mod:`mcengine.metrics`);
- :func:`load_config`: a YAML study config and overrides -> a validated config
  (:mod:`mcengine.config.load`);
- :func:`run_sweep`: run or resume a sweep into a Parquet dataset (:mod:`mcengine.studies.sweep`);
- :func:`read_results`: a dataset's rows and manifest (:mod:`mcengine.results.store`).

Importing it sets no JAX option: the rollouts scope their precision
(:mod:`mcengine.rollout.precision`).
"""

from __future__ import annotations

import importlib
from typing import Any

_API = {
    "Family": "mcengine.control.family",
    "Obs": "mcengine.control.family",
    "QPSpec": "mcengine.control.family",
    "Metric": "mcengine.metrics",
    "load_config": "mcengine.config.load",
    "run_sweep": "mcengine.studies.sweep",
    "read_results": "mcengine.results.store",
}

__all__ = [
    "Family",
    "Obs",
    "QPSpec",
    "Metric",
    "load_config",
    "run_sweep",
    "read_results",
    "__version__",
]


def _version() -> str:
    """The installed package's version (its metadata, the one source: pyproject.toml)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mcengine")
    except PackageNotFoundError:  # a source tree that is not installed
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        value = globals()["__version__"] = _version()
        return value
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # imported once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
