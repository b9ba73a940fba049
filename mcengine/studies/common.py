"""What the front-ends share: progress notes, their config section, their output directory,
the default episode runner and the text of a result table.

``sweep``, ``boundary``, ``gradient`` and ``run`` each had their own copy of these; one
copy here keeps their behaviour the same (stderr notes hidden by ``quiet``; the same
"no `boundary:` section" message shape; ``--out`` > ``out:`` > ``results/<study>/``).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from mcengine.config.schema import ConfigError, Issue, StudyConfig
from mcengine.episode import EpisodeSpec

__all__ = ["note", "section", "out_target", "default_runner", "table_text"]


def note(msg: str, quiet: bool) -> None:
    """One progress line on stderr (stdout is the result), unless ``quiet``."""
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def section(config: StudyConfig, name: str, needs: str, hint: str = "") -> Any:
    """``config.<name>`` (``boundary``, ``gradient``), or a ConfigError naming the key: the
    command ``mcengine <name>`` needs that section; ``needs`` says what it holds, ``hint``
    is added to the sentence."""
    value = getattr(config, name)
    if value is None:
        why = f"this config has no `{name}:` section; `mcengine {name}` needs one ({needs}){hint}"
        raise ConfigError([Issue(name, why)])
    return value


def out_target(config: StudyConfig, out: str | Path | None = None, suffix: str = "", use_config: bool = True):
    """The output directory and how it was named (:func:`mcengine.results.outdir.choose`):
    ``out`` > the config's ``out:`` (``use_config``) > ``results/<study><suffix>/``."""
    from mcengine.results import outdir

    return outdir.choose(out, config.out if use_config else None, Path("results") / f"{config.study}{suffix}")


def default_runner(specs: Sequence[EpisodeSpec], backend: str, devices: Any = "all") -> Sequence[Mapping[str, Any]]:
    """:func:`mcengine.rollout.run_episodes`, looked up per call (so tests can monkeypatch
    it), with two arguments unless devices are chosen."""
    from mcengine import rollout

    return rollout.run_episodes(specs, backend) if devices == "all" else rollout.run_episodes(specs, backend, devices)


def table_text(
    df: pd.DataFrame, columns: Sequence[str], head: str | None = None, six_digits: Sequence[str] | None = None
) -> str:
    """``columns`` of ``df`` as a plain text table, under ``head`` if given: the numbers of
    ``six_digits`` to 6 significant digits (NaN as ``nan``), the rest as pandas prints
    them; ``six_digits`` None: every float to 6 significant digits."""
    shown = df[list(columns)].copy()
    if six_digits is None:
        text = shown.to_string(index=False, float_format=lambda v: f"{v:.6g}")
    else:
        for c in six_digits:
            shown[c] = shown[c].map(lambda v: "nan" if pd.isna(v) else f"{v:.6g}")
        text = shown.to_string(index=False)
    return text if head is None else head + "\n" + text
