"""Property-based fuzzing of configs and overrides through ``mcengine sweep --dry-run``.

Cases are drawn from the schema (every dotted leaf of ``Params`` in ``LEAVES`` and every
key of the study sections, with values of the leaf's type, on and past its bounds, of
other types, huge, empty or nested garbage, plus unknown keys at every depth) and from
mutations of the shipped ``configs/*.yaml`` (a value replaced, a key removed or added,
a window reversed, a size made huge, the YAML text itself damaged). The property, for
every case: exit 0 or 2, never another code and never a traceback; nothing is written
(a dry run writes nothing, and a config error writes nothing); an exit-2 message is
one bounded error that names what is wrong.

The default run draws a few hundred cases; ``-m slow`` draws a few thousand. A failing
case is shrunk by hypothesis and printed with its reproduction blob.
"""

from __future__ import annotations

import contextlib
import copy
import math
import re
import signal
import tempfile
import types
import typing
from pathlib import Path
from typing import Any, Literal

import annotated_types
import pytest
import yaml
from hypothesis import HealthCheck, currently_in_test_context, given, note, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir
from pydantic import BaseModel
from typer.testing import CliRunner

from mcengine.cli import app
from mcengine.config.load import load_yaml
from mcengine.config.schema import LEAVES, StudyConfig
from mcengine.control.registry import CONTROLLERS
from mcengine.params import Params

REPO = Path(__file__).resolve().parents[1]
# Hypothesis keeps caches in ./.hypothesis; not in the repository (and database=None below:
# no example database at all).
set_hypothesis_home_dir(str(Path(tempfile.gettempdir()) / "mcengine-hypothesis"))
SHIPPED = sorted((REPO / "configs").glob("*.yaml"))
CASE_LIMIT_S = 30  # one case (load, validate, plan) taking longer than this is a hang
MESSAGE_LIMIT = 5000


# --------------------------------------------------------------------------- the schema


def _model_of(ann: Any) -> type[BaseModel] | None:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        models = [a for a in typing.get_args(ann) if isinstance(a, type) and issubclass(a, BaseModel)]
        return models[0] if len(models) == 1 else None
    return None


def _study_leaves() -> dict[str, Any]:
    """Every key of the study beyond Params: ``study``, ``seeds.count``, ``design.n``, ...
    (dotted path -> FieldInfo), read from the model so a new key is fuzzed too."""
    out = {}
    for name, info in StudyConfig.model_fields.items():
        if name in Params.model_fields:
            continue
        model = _model_of(info.annotation)
        if model is None:
            out[name] = info
        else:
            for sub, sinfo in model.model_fields.items():
                out[f"{name}.{sub}"] = sinfo
    return out


STUDY_LEAVES = _study_leaves()
SECTIONS = sorted({p.split(".")[0] for p in [*LEAVES, *STUDY_LEAVES]})
ALL_KEYS = sorted([*LEAVES, *STUDY_LEAVES])


def _trace_path(raw: dict, config: Path) -> None:
    """Make a shipped config's relative trace path absolute (its copy is written elsewhere)."""
    surface = raw.get("surface")
    trace = surface.get("trace") if isinstance(surface, dict) else None
    if isinstance(trace, str) and not Path(trace).is_absolute():
        for base in (config.parent, REPO):
            if (base / trace).exists():
                surface["trace"] = str(base / trace)
                break


def _base(path: Path) -> dict:
    raw = load_yaml(path)
    _trace_path(raw, path)
    return raw


BASES = {p.name: _base(p) for p in SHIPPED}
BASE_NAMES = sorted(BASES)


# --------------------------------------------------------------------------- values

NAMED_NUMBERS = [
    0,
    1,
    -1,
    2,
    2**31 - 1,
    2**31,
    2**32 - 1,
    2**32,
    2**53 + 1,
    2**63 - 1,
    2**63,
    2**64,
    -(2**63),
    10**7,
    10**9,
    10**12,
    10**18,
    10**30,
    0.5,
    -0.0,
    1e-300,
    5e-324,
    1e308,
    -1e308,
    1e9,
    1e7,
    math.inf,
    -math.inf,
    math.nan,
]
NAMED_TEXT = [
    "",
    " ",
    "nan",
    "NaN",
    ".nan",
    "inf",
    ".inf",
    "-.inf",
    "1e309",
    "1e3",
    "1e9",
    "0x10",
    "0o7",
    "1_000",
    "yes",
    "no",
    "on",
    "~",
    "null",
    "[]",
    "{}",
    "all",
    "none",
    "True",
    "\t",
    "\x00",
    "é",
    "../..",
    "/",
    "a" * 300,
    "grid",
    "controllers",
    "seeds",
    "-1",
    "+5",
    "1,2",
    "[1, 2]",
]
KEY_WORDS = [
    "start",
    "count",
    "bounds",
    "step",
    "method",
    "n",
    "parameters",
    "outputs",
    "dof",
    "x",
    "",
    "zz",
    *SECTIONS,
]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.sampled_from(NAMED_NUMBERS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(NAMED_TEXT),
)
garbage = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.one_of(st.sampled_from(KEY_WORDS), st.text(max_size=6)), inner, max_size=3)
    ),
    max_leaves=8,
)


def _bounds(info) -> tuple[float | None, float | None]:
    lo = hi = None
    for m in info.metadata if info is not None else []:
        if isinstance(m, (annotated_types.Gt, annotated_types.Ge)):
            lo = getattr(m, "gt", getattr(m, "ge", None))
        if isinstance(m, (annotated_types.Lt, annotated_types.Le)):
            hi = getattr(m, "lt", getattr(m, "le", None))
    return lo, hi


def _near(lo, hi, integer: bool) -> st.SearchStrategy:
    """Numbers on, just inside and just outside the bounds, and far beyond them."""
    edges = []
    for b in (lo, hi):
        if b is not None:
            edges += [b, b - 1, b + 1] if integer else [b, b - 1e-9, b + 1e-9, b * 10, -b]
    a = -1e6 if lo is None else lo - 10
    z = 1e6 if hi is None else hi + 10
    inner = st.integers(int(a), int(z)) if integer else st.floats(a, z, allow_nan=False)
    return st.one_of(inner, st.sampled_from(edges or [0]), st.sampled_from(NAMED_NUMBERS))


def _typed(ann: Any, info) -> st.SearchStrategy:
    """Values a user would plausibly write for a key of this annotation, valid or not."""
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin is typing.Annotated:
        return _typed(args[0], info)
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*[_typed(a, info) for a in args])
    if ann is type(None):
        return st.none()
    if origin is Literal:
        words = [a for a in args if isinstance(a, str)]
        near = [w.upper() for w in words] + [w + " " for w in words] + [w[:-1] for w in words if w]
        return st.one_of(st.sampled_from(args), st.sampled_from(near or [0]))
    if ann is bool:
        return st.one_of(st.booleans(), st.sampled_from(["true", "false", 0, 1, "yes", 2]))
    if ann is int:
        return _near(*_bounds(info), integer=True)
    if ann is float:
        return _near(*_bounds(info), integer=False)
    if ann is str:
        return st.one_of(st.text(max_size=20), st.sampled_from(NAMED_TEXT))
    if origin is tuple:
        n = len(args) if args and args[-1] is not Ellipsis else 2
        item = st.floats(-20, 20, allow_nan=False) | st.sampled_from(NAMED_NUMBERS)
        return st.one_of(
            st.lists(item, min_size=n, max_size=n),  # unordered windows among them
            st.lists(item, min_size=n, max_size=n).map(lambda xs: sorted(xs, reverse=True)),
            st.lists(item, max_size=n + 2),
        )
    if origin is list:
        inner = _typed(args[0], None) if args else garbage
        return st.lists(inner, max_size=4)
    if origin is dict:
        return st.dictionaries(st.sampled_from(ALL_KEYS + ["nope"]), garbage, max_size=3)
    return garbage


def _value_for(path: str) -> st.SearchStrategy:
    info = LEAVES[path].info if path in LEAVES else STUDY_LEAVES[path]
    special = SPECIAL.get(path)
    typed = st.one_of(_typed(info.annotation, info), *([special] if special is not None else []))
    return st.one_of(typed, typed, garbage)


controller_names = st.one_of(
    st.sampled_from(sorted(CONTROLLERS)),
    st.sampled_from(
        [
            ":FAMILY",
            "predictive_pd:FAMILY",
            "no_such_module_zz:FAMILY",
            "mcengine.params:Params",
            "mcengine.control.registry:CONTROLLERS",
            "lab-pd",
            "LAB_PD",
            "",
            " ",
            "preview mpc",
            "mcengine.control.families.lab_pd:FAMILY",
            "mcengine.control.families.lab_pd:",
            "a:b:c",
        ]
    ),
    st.text(alphabet="xyz_:.", max_size=8),
)
SPECIAL = {
    "controllers": st.one_of(st.lists(controller_names, max_size=4), controller_names),
    "seeds.count": st.sampled_from([0, -1, 10**7, 10**9, 10**12, 2**63, 2**64, 1e9, "1e9", 1.0, True]),
    "seeds.start": st.sampled_from([-1, 2**31, 2**32 - 1, 2**32, 2**63, 2**64, 10**30, -(2**63), 1.5, "0"]),
    "chunk_size": st.sampled_from([0, -1, 1, 10**12, 2**63, 1.5, "64"]),
    "devices": st.sampled_from(["all", 0, 1, -1, 10**6, [], [0], [0, 0], [-1], [10**6], "ALL", True, [True]]),
    "design.n": st.sampled_from([0, 1, 3, 64, 10**8, 2**40, 2**63, -8]),
}


def _dump(v: Any) -> str:
    text = yaml.safe_dump(v, default_flow_style=True, width=math.inf, allow_unicode=True)
    return text.removesuffix("\n").removesuffix("\n...").removesuffix("\n")


# --------------------------------------------------------------------------- overrides


def _axis(kind: str) -> st.SearchStrategy:
    """``grid.<leaf>=[...]`` / ``zip.<leaf>=[...]``: valid, invalid, duplicate or no values."""
    return st.sampled_from(sorted(LEAVES)).flatmap(
        lambda p: st.one_of(st.lists(_typed(LEAVES[p].info.annotation, LEAVES[p].info), max_size=5), garbage).map(
            lambda v, p=p: f"{kind}.{p}={_dump(v)}"
        )
    )


def _design_parameter() -> st.SearchStrategy:
    pair = st.lists(st.floats(-5, 5, allow_nan=False) | st.sampled_from(NAMED_NUMBERS), min_size=2, max_size=2)
    value = st.one_of(pair, st.fixed_dictionaries({"bounds": pair}, optional={"step": scalars}), garbage)
    return st.tuples(st.sampled_from(sorted(LEAVES) + ["nope.x", "seeds.count"]), value).map(
        lambda t: f"design.parameters.{t[0]}={_dump(t[1])}"
    )


def _unknown_key() -> st.SearchStrategy:
    """A key that does not exist, at every depth: a typo'd section, name or axis, a leaf
    treated as a section, a section given a scalar."""
    typo = st.sampled_from(["zz", "x", "nope", "Dof", "count ", "_"])
    return st.one_of(
        st.tuples(typo, garbage).map(lambda t: f"{t[0]}={_dump(t[1])}"),
        st.tuples(st.sampled_from(SECTIONS), typo, garbage).map(lambda t: f"{t[0]}.{t[1]}={_dump(t[2])}"),
        st.tuples(st.sampled_from(ALL_KEYS), typo, garbage).map(lambda t: f"{t[0]}.{t[1]}={_dump(t[2])}"),
        st.tuples(st.sampled_from(["grid", "zip"]), typo, st.lists(scalars, max_size=3)).map(
            lambda t: f"{t[0]}.{t[1]}={_dump(t[2])}"
        ),
        st.tuples(st.sampled_from(SECTIONS + ["grid", "zip"]), scalars).map(lambda t: f"{t[0]}={_dump(t[1])}"),
    )


MALFORMED = [
    "",
    "=",
    "=1",
    "noequals",
    "plant..dof=1",
    ".plant=1",
    "plant.=1",
    "seeds.count=[",
    "seeds.count={",
    "a=b=c",
    "seeds.count= ",
    "seeds.count=&a [*a]",
    "controllers=*x",
    "seeds.count=!!python/object/apply:os.system ['true']",
    "plant=!!binary AAAA",
    "seeds.count=1\n2",
    "seeds.count=\t1",
    "seeds={start: 1, start: 2}",
    "grid.=[1]",
    "grid=[1]",
    "zip.plant.dof=[1, 3]",
    "design.parameters.=[0, 1]",
    "study=",
    "controllers=[]",
    "controllers=",
    "controllers=null",
]

BIG_GRID_KEYS = [
    "plant.mass_ratio",
    "plant.k_env_ratio",
    "sensor.noise_um",
    "plant.friction",
    "surface.a_c_um",
    "surface.a_r_um",
    "controller.k_m",
    "controller.q_v",
    "plant.servo_kv",
]


def _big_grid() -> st.SearchStrategy:
    """A grid of ~10^4 .. 10^9 points from axes that are each valid."""
    return st.tuples(st.integers(4, len(BIG_GRID_KEYS)), st.sampled_from([10, 20])).map(
        lambda t: [f"grid.{k}=[{', '.join(str(1.0 + i) for i in range(t[1]))}]" for k in BIG_GRID_KEYS[: t[0]]]
    )


def _long_zip(sizes) -> st.SearchStrategy:
    return st.sampled_from(sizes).map(
        lambda n: [
            f"zip.plant.mass_ratio=[{', '.join(str(1 + i / n) for i in range(n))}]",
            f"zip.sensor.noise_um=[{', '.join(str(i / 10) for i in range(n))}]",
        ]
    )


def _huge(zip_sizes=(10**3, 10**4)) -> st.SearchStrategy:
    limit = st.sampled_from(
        [
            "",
            "max_episodes=1000000000000",
            "max_points=1000000000000",
            "max_episodes=1000000000000 max_points=1000000000000",
        ]
    )
    sizes = st.one_of(
        st.sampled_from(
            [
                ["seeds.count=1000000000"],
                ["seeds.count=10000000"],
                ["seeds.count=1000000000000"],
                ["design.n=100000000"],
                ["design.n=1073741824"],
                ["chunk_size=1000000000000"],
                ["seeds.start=4294967295", "seeds.count=2"],
                ["seeds.start=4294967296"],
                ["seeds.start=18446744073709551616"],
            ]
        ),
        _big_grid(),
        _long_zip(zip_sizes),
    )
    return st.tuples(sizes, limit).map(lambda t: [*t[0], *t[1].split()])


leaf_override = st.sampled_from(ALL_KEYS).flatmap(lambda p: _value_for(p).map(lambda v, p=p: f"{p}={_dump(v)}"))
override = st.one_of(
    leaf_override,
    leaf_override,
    leaf_override,
    _axis("grid"),
    _axis("zip"),
    _design_parameter(),
    _unknown_key(),
    st.sampled_from(MALFORMED),
)


@st.composite
def schema_case(draw, huge=None) -> tuple[str, str, list[str]]:
    """A shipped config and overrides drawn from the schema."""
    base = draw(st.sampled_from(BASE_NAMES))
    overrides = draw(st.lists(override, min_size=1, max_size=4))
    if draw(st.integers(0, 9)) == 0:
        overrides += draw(_huge() if huge is None else huge)
    return base, yaml.safe_dump(BASES[base], sort_keys=False, allow_unicode=True), overrides


# --------------------------------------------------------------------------- mutations of the shipped configs


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path into a raw config (keys of mappings, indices of lists), the root included."""
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


def _get(node: Any, path: tuple) -> Any:
    for p in path:
        node = node[p]
    return node


def _leaf_for(path: tuple) -> str | None:
    """The schema key a raw path sets, if any (``grid: {plant.dof: [..]}`` -> ``plant.dof``)."""
    keys = [p for p in path if isinstance(p, str)]
    for n in (2, 1):
        dotted = ".".join(keys[:n])
        if dotted in LEAVES or dotted in STUDY_LEAVES:
            return dotted
    if len(keys) >= 2 and keys[0] in ("grid", "zip") and keys[1] in LEAVES:
        return keys[1]
    return None


@st.composite
def mutation_case(draw) -> tuple[str, str, list[str]]:
    """A shipped config with 1-3 mutations, written back as YAML, and 0-2 overrides."""
    base = draw(st.sampled_from(BASE_NAMES))
    raw = copy.deepcopy(BASES[base])
    done = []
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(raw)
        path = draw(st.sampled_from(paths))
        kind = draw(st.sampled_from(["replace", "typed", "delete", "unknown", "reverse", "none", "wrap", "huge"]))
        target = _get(raw, path)
        parent = _get(raw, path[:-1]) if path else None
        leaf = _leaf_for(path)
        if kind == "typed" and leaf is not None and path:
            parent[path[-1]] = draw(_value_for(leaf))
        elif kind in ("replace", "typed") and path:
            parent[path[-1]] = draw(garbage)
        elif kind == "delete" and path:
            del parent[path[-1]]
        elif kind == "unknown":
            where = target if isinstance(target, dict) else parent if isinstance(parent, dict) else raw
            where[draw(st.one_of(st.sampled_from(KEY_WORDS), st.text(max_size=8)))] = draw(garbage)
        elif kind == "reverse" and isinstance(target, list):
            target.reverse()
        elif kind == "none" and path:
            parent[path[-1]] = None
        elif kind == "wrap" and path:
            parent[path[-1]] = draw(st.sampled_from([[target], {"x": target}, [target, target]]))
        elif kind == "huge" and path:
            parent[path[-1]] = draw(st.sampled_from([10**9, 2**63, 10**30, -(10**9), 1e300, [0.0] * 1000]))
        else:
            continue
        done.append((kind, path))
    note(f"mutations: {done}")
    if not isinstance(raw, dict):
        raw = {"value": raw}
    overrides = draw(st.lists(override, max_size=2))
    return base, yaml.safe_dump(raw, sort_keys=False, allow_unicode=True), overrides


def _alias_bomb(levels: int) -> str:
    """A few lines that expand to 9**levels items (YAML aliases share, json would not)."""
    value = "&a0 [0, 0, 0, 0, 0, 0, 0, 0, 0]"
    for i in range(1, levels + 1):
        value = f"&a{i} [{value}, " + ", ".join([f"*a{i - 1}"] * 8) + "]"
    return value


@st.composite
def text_case(draw) -> tuple[str, str, list[str]]:
    """The YAML text of a shipped config damaged: truncated, a key repeated, a tag, an
    alias bomb in a typed key, a tab, garbage bytes."""
    base = draw(st.sampled_from(BASE_NAMES))
    text = yaml.safe_dump(BASES[base], sort_keys=False, allow_unicode=True)
    kind = draw(st.sampled_from(["truncate", "duplicate", "tag", "bomb", "tab", "splice", "empty", "scalar"]))
    if kind == "truncate":
        text = text[: draw(st.integers(0, len(text)))]
    elif kind == "duplicate":
        lines = text.splitlines()
        i = draw(st.integers(0, len(lines) - 1))
        text = "\n".join([*lines[: i + 1], lines[i], *lines[i + 1 :]]) + "\n"
    elif kind == "tag":
        tag = draw(
            st.sampled_from(
                [
                    "!!python/object/apply:os.system ['true']",
                    "!!python/name:os.system",
                    "!custom 1",
                    "!!binary AAAA",
                    "!!set {a, b}",
                    "!!timestamp 2020-01-01",
                    "!!omap [a: 1]",
                    "!!float 1",
                ]
            )
        )
        key = draw(st.sampled_from(["seeds:\n  count:", "plant:\n  dof:", "study:", "zz:"]))
        text += f"{key} {tag}\n"
    elif kind == "bomb":  # the section given once, holding the bomb in a typed key
        section, key = draw(
            st.sampled_from(
                [
                    ("seeds", "start"),
                    ("seeds", "count"),
                    ("plant", "dof"),
                    ("controllers", None),
                    ("duration_s", None),
                    ("study", None),
                    ("grid", "plant.mass_ratio"),
                    ("design", "n"),
                    ("zz", None),
                ]
            )
        )
        raw = {k: v for k, v in BASES[base].items() if k != section}
        text = yaml.safe_dump(raw, sort_keys=False, allow_unicode=True) + section + ":"
        text += f"\n  {key}:" if key else ""
        text += f" {_alias_bomb(draw(st.integers(3, 9)))}\n"
    elif kind == "tab":
        text = text.replace("  ", "\t", 1)
    elif kind == "splice":
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.text(max_size=6)) + text[i:]
    elif kind == "empty":
        text = draw(st.sampled_from(["", "\n", "# only a comment\n", "---\n", "...\n"]))
    else:
        text = draw(st.sampled_from(["5\n", "[a, b]\n", "plant\n", "'study'\n", "null\n"]))
    note(f"damage: {kind}")
    return base, text, draw(st.lists(override, max_size=2))


cases = st.one_of(schema_case(), schema_case(), mutation_case(), mutation_case(), text_case())
# -m slow: also zip axes of 10^5 values (each is validated: seconds a case)
many_cases = st.one_of(
    schema_case(), schema_case(_huge((10**3, 10**4, 10**5))), mutation_case(), mutation_case(), text_case()
)


# --------------------------------------------------------------------------- the property


class CaseTimeout(BaseException):
    """A case past CASE_LIMIT_S (a BaseException: the CLI's handler must not turn it into exit 1)."""


@contextlib.contextmanager
def _time_limit(seconds: float):
    def fire(signum, frame):
        raise CaseTimeout(f"the case took longer than {seconds} s (a hang?)")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


KEY_PATH = re.compile(r"`[^`\s][^`]*`")  # a dotted key path, as messages quote it
WHERE_IN_FILE = re.compile(r"\bline \d+")  # or a place in the YAML text
WHOLE_FILE = ("the file is empty", "the top level must be a mapping", "YAML syntax error", "is not KEY=VALUE")


def _note(text: str) -> None:
    if currently_in_test_context():
        note(text)
    else:
        print(text)


def check_case(root: Path, base: str, text: str, overrides: list[str]) -> None:
    case = Path(tempfile.mkdtemp(dir=root))
    config, cwd, out = case / base, case / "cwd", case / "out"
    config.write_text(text, encoding="utf-8")
    cwd.mkdir()
    _note(f"config {base}:\n{text if len(text) < 3000 else text[:3000] + '...'}")
    _note(f"overrides: {[o if len(o) < 300 else o[:300] + '...' for o in overrides]}")
    with contextlib.chdir(cwd), _time_limit(CASE_LIMIT_S):
        res = CliRunner().invoke(app, ["sweep", str(config), *overrides, "--out", str(out), "--dry-run"])
    output = res.output
    _note(f"exit {res.exit_code}: {output[:3000]}")
    seen = f"exit {res.exit_code}, output ({len(output)} characters): {output[:1500]}"
    assert res.exception is None or isinstance(res.exception, SystemExit), f"{res.exception!r}; {seen}"
    assert "Traceback" not in output, seen
    assert res.exit_code in (0, 2), seen
    # A dry run writes nothing, and neither does a config error: no output directory, no
    # file in the current directory, nothing beside the config.
    assert not out.exists(), f"{sorted(p.name for p in out.rglob('*'))}; {seen}"
    assert not any(cwd.iterdir()), f"{sorted(p.name for p in cwd.iterdir())}; {seen}"
    assert sorted(p.name for p in case.iterdir()) == sorted([base, "cwd"]), seen
    if res.exit_code == 0:
        assert "dry run" in output, seen
        return
    message = output.strip()
    assert message, f"exit 2 with no message; {seen}"
    assert len(message) < MESSAGE_LIMIT, f"message too long; {seen}"
    assert message.count("mcengine: error:") == 1, f"not one error block; {seen}"
    assert KEY_PATH.search(message) or WHERE_IN_FILE.search(message) or any(w in message for w in WHOLE_FILE), (
        f"names no key path; {seen}"
    )


FUZZ = settings(
    max_examples=250,
    deadline=None,
    database=None,
    print_blob=True,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
        HealthCheck.large_base_example,
    ],
)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _shipped(name: str, extra: str = "") -> str:
    return yaml.safe_dump(BASES[name], sort_keys=False) + extra


# Cases the fuzzer found, minimised: each runs in every default run (test_found_case).
FOUND = [
    # an empty key at the top level: "unknown key" naming no key
    ("table1.yaml", _shipped("table1.yaml", "'': 1\n"), []),
    # 200 bad values of one axis: 200 problems, each repeating the whole override (255 kB)
    ("table1.yaml", _shipped("table1.yaml"), [f"grid.plant.mass_ratio=[{', '.join(str(-i) for i in range(1, 201))}]"]),
]


@FUZZ
@given(case=cases)
def test_fuzzed_config_exits_0_or_2_and_writes_nothing(root, case):
    check_case(root, *case)


@pytest.mark.slow
@settings(FUZZ, max_examples=3000)
@given(case=many_cases)
def test_fuzzed_config_exits_0_or_2_and_writes_nothing_many(root, case):
    check_case(root, *case)


def test_shipped_configs_dry_run(root):
    """Every shipped config dry-runs (exit 0), or is refused as a non-sweep (exit 2)."""
    for name in BASE_NAMES:
        check_case(root, name, yaml.safe_dump(BASES[name], sort_keys=False), [])


@pytest.mark.parametrize("case", FOUND, ids=["empty_top_level_key", "200_bad_axis_values"])
def test_found_case(root, case):
    check_case(root, *case)
