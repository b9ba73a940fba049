"""The command line's start-up: --version, and answers that need no heavy import."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

import mcengine
from mcengine.cli import app

HEAVY = ("jax", "mujoco", "pandas", "matplotlib", "pyarrow")

PROBE = (
    "import json, sys\n"
    "from mcengine.cli import app\n"
    "try:\n"
    "    app(sys.argv[1:], prog_name='mcengine')\n"
    "except SystemExit as e:\n"
    "    code = e.code\n"
    f"print(json.dumps({{'code': code, 'loaded': [m for m in {HEAVY!r} if m in sys.modules]}}))\n"
)


def _probe(*args: str) -> tuple[dict, str]:
    """Run the CLI in a fresh interpreter; its exit code and which heavy modules it imported."""
    r = subprocess.run(
        [sys.executable, "-c", PROBE, *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[1],
    )
    return json.loads(r.stdout.strip().splitlines()[-1]), r.stdout + r.stderr


def test_version_prints_the_package_version():
    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0 and r.stdout.strip() == f"mcengine {mcengine.__version__}"


def test_version_help_and_missing_paths_import_nothing_heavy(tmp_path):
    got, out = _probe("--version")
    assert got == {"code": 0, "loaded": []} and f"mcengine {mcengine.__version__}" in out
    got, out = _probe("--help")
    assert got == {"code": 0, "loaded": []}, out
    for args, needle in (
        (("sweep", str(tmp_path / "none.yaml")), "config file not found"),
        (("boundary", str(tmp_path / "none.yaml")), "config file not found"),
        (("run", str(tmp_path)), "is a directory"),
        (("report", str(tmp_path / "none")), "no such results directory"),
        (("report", str(tmp_path / "none"), "--plot", "main"), "no such results directory"),
        (("verify", str(tmp_path / "none")), "no such results directory"),
        (("sensitivity", str(tmp_path / "none")), "no such results directory"),
        (("report", str(tmp_path), "--x", "a"), "--plot"),
    ):
        got, out = _probe(*args)
        assert got == {"code": 2, "loaded": []}, (args, out)
        assert needle in out and "Traceback" not in out, (args, out)


LEAVE = (
    "import atexit, sys\n"
    "from mcengine import cli\n"
    "atexit.register(lambda: print('exit handler ran', flush=True))\n"
    "sys.stdout.write('unflushed ')\n"
    "cli.leave(eval(sys.argv[1]))\n"
    "print('not reached')\n"
)


def test_leave_keeps_the_exit_code_the_exit_handlers_and_the_buffered_output():
    """The console entry ends with cli.leave: the status a SystemExit would give, the atexit
    handlers run and buffered output flushed; nothing after it runs."""
    for code, status in (("None", 0), ("0", 0), ("2", 2), ("130", 130), ("'bad: message'", 1)):
        r = subprocess.run([sys.executable, "-c", LEAVE, code], capture_output=True, text=True, timeout=60)
        assert r.returncode == status, (code, r)
        assert r.stdout == "unflushed exit handler ran\n", (code, r.stdout)
        assert ("bad: message" in r.stderr) == (status == 1), r.stderr


def test_the_console_entry_exits_with_the_commands_status(tmp_path):
    """``python -m mcengine.cli`` (main, then leave): 0 with its output, 2 on a missing config."""
    run = lambda *a: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "mcengine.cli", *a], capture_output=True, text=True, timeout=120
    )
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"mcengine {mcengine.__version__}"
    r = run("sweep", str(tmp_path / "none.yaml"))
    assert r.returncode == 2 and "config file not found" in r.stderr
