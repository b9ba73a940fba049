"""The documentation is true to the code: README.md and docs/ name only real commands,
options, configs, files and links, and the fast commands they show run.

- every ``mcengine <command>`` in a shell block, a synopsis block or an inline code span
  names a real command, and each ``--option`` after it is in that command's ``--help``;
- every documented ``mcengine sweep`` / ``mcengine boundary`` command passes ``--dry-run``
  (config, overrides and plan checked, nothing written);
- every repository path the docs name (configs, modules, tests, scripts) exists, and so does
  every ``python -m`` module, ``python script.py``, pytest target and pip extra;
- every relative link resolves to a file (and its #anchor to a heading there);
- README.md is at most 200 lines; no words about how the code was worked on;
- ``mcengine --help`` runs as an installed command, and ``mcengine verify`` / ``report`` run
  on a tiny dataset.
"""

from __future__ import annotations

import functools
import importlib.util
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mcengine.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
SHELL = {"bash", "sh", "shell", "console"}
FENCE = re.compile(r"^```([\w+-]*)[^\n]*\n(.*?)^```", re.M | re.S)
INLINE = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
OPTION = re.compile(r"(?<![\w-])(--?[a-zA-Z][\w-]*)")
BANNED = re.compile(r"\b(session|sessions|helper|helpers|subagent|subagents)\b", re.I)
PACKAGES = "scenario|plant|qp|control|config|rollout|results|analysis|backends|studies|bench"
REPO_PATH = re.compile(r"(?<![\w/.-])((?:mcengine|tests|benchmarks|examples|configs)/[\w./-]*[\w/])")
SHORT_PATH = re.compile(rf"(?<![\w/.-])((?:{PACKAGES})/[\w/]+\.py)\b")
runner = CliRunner()


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _blocks(text: str) -> list[tuple[str, str]]:
    return [(m.group(1).lower(), m.group(2)) for m in FENCE.finditer(text)]


def _prose(text: str) -> str:
    return FENCE.sub("", text)


def _shell_lines(block: str) -> list[str]:
    """Commands of a shell block: continuation lines joined, comments dropped, split at
    ``&&``, ``||``, ``;`` and pipes."""
    joined = re.sub(r"\\\n\s*", " ", block)
    out = []
    for line in joined.splitlines():
        try:
            tokens = shlex.split(line, comments=True)
        except ValueError:
            tokens = line.split()
        cmd: list[str] = []
        for tok in tokens + ["&&"]:
            if tok in ("&&", "||", ";", "|"):
                if cmd:
                    out.append(shlex.join(cmd))
                cmd = []
            else:
                cmd.append(tok)
    return out


def _documented_commands() -> list[tuple[str, str, str]]:
    """(file, kind, text) of every ``mcengine ...`` the docs show: kind is ``shell`` (a
    command to run), ``synopsis`` (an untyped block's usage line) or ``inline``."""
    found = []
    for path in DOCS:
        text = _text(path)
        for lang, block in _blocks(text):
            if lang in SHELL:
                found += [(_rel(path), "shell", c) for c in _shell_lines(block) if re.search(r"\bmcengine ", c)]
            elif lang == "":
                found += [
                    (_rel(path), "synopsis", ln.strip()) for ln in block.splitlines() if ln.startswith("mcengine ")
                ]
        for span in INLINE.findall(_prose(text)):
            if re.match(r"(\w+=\S+ )*mcengine [a-z-]", span):
                found.append((_rel(path), "inline", span))
    return found


COMMANDS = _documented_commands()


@functools.cache
def _help(command: str | None) -> str:
    args = [command, "--help"] if command else ["--help"]
    result = runner.invoke(app, args, env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    assert result.exit_code == 0, result.output
    return result.output


@functools.cache
def _command_names() -> frozenset[str]:
    # Command rows of the top-level help: "│ sweep    Run a Monte Carlo sweep ..."
    return frozenset(re.findall(r"^\W*([a-z][a-z-]+)\s{2,}\S", _help(None).split("Commands")[-1], re.M))


def _options(command: str) -> set[str]:
    return set(OPTION.findall(_help(command))) | {"--help", "-h"}


def _split_mcengine(text: str) -> tuple[str | None, str]:
    """(command, the rest) of ``[ENV=...] mcengine COMMAND rest``."""
    m = re.search(r"(?:^|\s)mcengine\s+(\S+)(.*)$", text)
    assert m, text
    return m.group(1), m.group(2)


def test_readme_is_short():
    lines = _text(ROOT / "README.md").count("\n")
    assert lines <= 200, f"README.md has {lines} lines; keep it at most 200 (details go in docs/)"


def test_docs_found():
    names = {_rel(p) for p in DOCS}
    for page in ("spec", "architecture", "extending", "configs", "validation", "reproducing-the-paper"):
        assert f"docs/{page}.md" in names
    assert len(COMMANDS) > 40, "the command extraction found too little: the parser is broken"


@pytest.mark.parametrize("path", DOCS, ids=_rel)
def test_no_words_about_how_it_was_worked_on(path):
    hits = [f"line {i}: {ln.strip()[:100]}" for i, ln in enumerate(_text(path).splitlines(), 1) if BANNED.search(ln)]
    assert not hits, f"{_rel(path)}: write about the code, not about how it was worked on:\n" + "\n".join(hits)


@pytest.mark.parametrize("where,kind,text", COMMANDS, ids=[f"{w}:{t[:60]}" for w, _, t in COMMANDS])
def test_documented_command_and_options_exist(where, kind, text):
    command, rest = _split_mcengine(text)
    if command.startswith("-"):  # mcengine --help, mcengine --version
        assert command in set(OPTION.findall(_help(None))) | {"--help", "-h"}, f"{where}: mcengine has no {command}"
        return
    assert command in _command_names(), f"{where}: `mcengine {command}` is not a command ({sorted(_command_names())})"
    # Options are the tokens after the command that start with a dash, outside quoted values.
    opts = [o for o in OPTION.findall(rest) if not o.startswith("--xla")]
    unknown = sorted(set(opts) - _options(command))
    assert not unknown, f"{where}: `mcengine {command}` has no option {unknown}: {text}"


SWEEPS = sorted(
    {(w, t) for w, k, t in COMMANDS if k == "shell" and _split_mcengine(t)[0] in ("sweep", "boundary")},
)


@pytest.mark.parametrize("where,text", SWEEPS, ids=[t[:70] for _, t in SWEEPS])
def test_documented_sweep_passes_its_dry_run(where, text, tmp_path, monkeypatch):
    """The config, its overrides and its plan are valid: `--dry-run` exits 0."""
    tokens = shlex.split(text)
    i = tokens.index("mcengine")
    for env in tokens[:i]:
        key, _, value = env.partition("=")
        if key == "PYTHONPATH":
            monkeypatch.syspath_prepend(str(ROOT / value))
        elif key == "XLA_FLAGS":
            pytest.skip("needs XLA_FLAGS before JAX starts")
    args = tokens[i + 1 :]
    if "--out" in args:  # write nowhere near the repository's results/
        j = args.index("--out")
        del args[j : j + 2]
    monkeypatch.chdir(ROOT)
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "out"), "--dry-run"])
    assert result.exit_code == 0, f"{where}: {text}\n{result.output}"
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def _named_paths() -> list[tuple[str, str]]:
    found = set()
    for path in DOCS:
        text = _text(path)
        for m in REPO_PATH.finditer(text):
            p = m.group(1).rstrip(".")
            if "<" in p or "*" in p or p.endswith("/NAME"):
                continue
            found.add((_rel(path), p))
        for m in SHORT_PATH.finditer(text):
            found.add((_rel(path), f"mcengine/{m.group(1)}"))
    return sorted(found)


@pytest.mark.parametrize("where,repo_path", _named_paths(), ids=lambda x: str(x)[:70])
def test_named_repository_path_exists(where, repo_path):
    target = ROOT / repo_path.split("::")[0]
    assert target.exists(), f"{where} names {repo_path}, which does not exist"


def _shell_commands() -> list[tuple[str, str]]:
    out = []
    for path in DOCS:
        for lang, block in _blocks(_text(path)):
            if lang in SHELL:
                out += [(_rel(path), c) for c in _shell_lines(block)]
    return out


@functools.cache
def _extras() -> frozenset[str]:
    project = tomllib.loads(_text(ROOT / "pyproject.toml"))["project"]
    return frozenset(project.get("optional-dependencies", {}))


@pytest.mark.parametrize("where,text", _shell_commands(), ids=lambda x: str(x)[:70])
def test_shell_command_targets_exist(where, text):
    """`python -m X` modules, `python script.py` scripts, pytest targets and pip extras."""
    tokens = shlex.split(text)
    while tokens and re.match(r"^[A-Z_]+=", tokens[0]):
        tokens = tokens[1:]
    if not tokens:
        return
    if tokens[0] in ("python", "python3") and len(tokens) > 1:
        if tokens[1] == "-m":
            module = tokens[2]
            assert importlib.util.find_spec(module) is not None, f"{where}: no module {module}"
            if module == "pytest":
                for t in tokens[3:]:
                    if t.startswith("tests/"):
                        assert (ROOT / t.split("::")[0]).exists(), f"{where}: no test file {t}"
        elif tokens[1].endswith(".py"):
            assert (ROOT / tokens[1]).exists(), f"{where}: no script {tokens[1]}"
    if tokens[0] == "pip" and "install" in tokens:
        for tok in tokens:
            m = re.match(r"^\.\[([\w,-]+)\]$", tok)
            if m:
                unknown = set(m.group(1).split(",")) - _extras()
                assert not unknown, f"{where}: pyproject.toml has no extra {sorted(unknown)}"


def _slug(heading: str) -> str:
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    return {_slug(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", _prose(_text(path)), re.M)}


def _links() -> list[tuple[str, str]]:
    return sorted({(_rel(p), m.group(1)) for p in DOCS for m in LINK.finditer(_prose(_text(p)))})


@pytest.mark.parametrize("where,link", _links(), ids=lambda x: str(x)[:70])
def test_relative_link_resolves(where, link):
    if re.match(r"^[a-z]+:", link):
        return  # http(s), mailto: not checked here
    target, _, anchor = link.partition("#")
    page = (ROOT / where).parent / target if target else ROOT / where
    assert page.exists(), f"{where}: link {link} points at {page.relative_to(ROOT)}, which does not exist"
    if anchor and page.suffix == ".md":
        assert anchor in _anchors(page), f"{where}: link {link}: no heading #{anchor} in {target or where}"


@pytest.mark.parametrize(
    "where,lang,code",
    [(_rel(p), lang, code) for p in DOCS for lang, code in _blocks(_text(p)) if lang == "python"],
    ids=lambda x: str(x)[:40],
)
def test_python_blocks_compile(where, lang, code):
    compile(code, where, "exec")


def test_installed_command_runs_help():
    exe = Path(sys.executable).parent / "mcengine"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "mcengine.cli"]
    done = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    for name in ("sweep", "run", "report", "verify", "reproduce", "bench"):
        assert name in done.stdout


def test_verify_and_report_run_on_a_tiny_dataset(tmp_path):
    from mcengine.config.schema import StudyConfig
    from mcengine.studies.sweep import run_sweep

    config = StudyConfig.model_validate(
        {
            "study": "tiny",
            "controllers": ["lab_pd", "impedance"],
            "grid": {"sensor.noise_um": [5, 10]},
            "seeds": {"start": 0, "count": 2},
            "backend": "cpu",
            "chunk_size": 3,
            "duration_s": 0.1,
        }
    )

    def fake(specs, backend):
        return [
            {"status": "ok", "t_fail_s": float("nan"), "rms_e_free_um": 1.0 + s.seed, "peak_force_contact_mN": 2.0}
            for s in specs
        ]

    out = tmp_path / "tiny"
    run_sweep(config, out, runner=fake, quiet=True, print_summary=False)
    verified = runner.invoke(app, ["verify", str(out)])
    assert verified.exit_code == 0, verified.output
    report = runner.invoke(app, ["report", str(out), "--format", "markdown"])
    assert report.exit_code == 0, report.output
    assert "lab_pd" in report.output and "impedance" in report.output
    (out / "part-00000.parquet").write_bytes(b"damaged")
    assert runner.invoke(app, ["verify", str(out)]).exit_code == 2
