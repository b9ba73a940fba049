"""Stored executables (mcengine/rollout/executables.py): a rollout compiled once is loaded by
the next process without tracing, lowering or compiling, runs bit for bit as the compiled
one, and an entry is only ever found under the exact key it was written for."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading

import jax
import numpy as np
import pytest

from mcengine.config.plan import make_plan
from mcengine.config.schema import StudyConfig
from mcengine.rollout import batched, executables
from mcengine.rollout.compiled import release_compiled

SHORT = {"duration_s": 0.2, "task": {"contact_window_s": (0.1, 0.2)}}


def _specs(controller: str = "preview_mpc", count: int = 2, short: dict = SHORT):
    config = StudyConfig.model_validate({"study": "t", "controllers": [controller], "seeds": {"count": count}, **short})
    return list(make_plan(config).episodes)


def _prep(specs):
    with jax.enable_x64(True):
        return batched.prepare_group(specs, specs[0].params)


@pytest.fixture
def store_dir(tmp_path, monkeypatch):
    """Entries in a directory of the test's own, keyed by one source file: the package's
    other files may change while the tests run (an edit in a working tree)."""
    monkeypatch.setattr(executables, "directory", lambda: tmp_path)
    monkeypatch.setattr(executables, "_package_files", lambda: (executables.__file__,))
    return tmp_path


def _leaves(out):
    return [np.asarray(x) for x in jax.tree.leaves(out)]


def test_a_compiled_rollout_is_stored_and_loaded_bit_for_bit(store_dir):
    prep = _prep(_specs())
    release_compiled()
    batched.stats.reset()
    compiled = batched.program(prep)
    assert batched.stats.compiles == 1 and batched.stats.loaded == 0
    assert len(list(store_dir.glob("*.bin"))) == 1
    release_compiled()  # a new process: nothing in memory
    batched.stats.reset()
    loaded = batched.program(prep)
    assert batched.stats.loaded == 1 and batched.stats.compiles == 0 and batched.stats.lower_s == 0.0
    for a, b in zip(_leaves(compiled(*prep.args)), _leaves(loaded(*prep.args))):
        np.testing.assert_array_equal(a, b)


def test_several_stored_programs_load_side_by_side_bit_for_bit(store_dir, monkeypatch):
    """A sweep's structures load their stored programs in threads (_load_all), each under the
    caller's precision, and run as the compiled ones."""
    own = {"duration_s": 0.15, "task": {"contact_window_s": (0.1, 0.15)}}  # programs no other test compiles
    preps = [_prep(_specs("preview_mpc", short=own)), _prep(_specs("impedance", short=own))]
    release_compiled()
    with jax.enable_x64(True):
        compiled = [batched._Programs(preps).get(i) for i in range(2)]
    assert len(list(store_dir.glob("*.bin"))) == 2
    release_compiled()
    batched.stats.reset()
    threads = set()
    load = batched._load
    monkeypatch.setattr(batched, "_load", lambda p, d: threads.add(threading.get_ident()) or load(p, d))
    with jax.enable_x64(True):
        programs = batched._Programs(preps)
        loaded = [programs.get(i) for i in range(2)]
    assert batched.stats.loaded == 2 and batched.stats.compiles == 0
    assert threading.get_ident() not in threads  # loaded by the workers
    for prep, c, lo in zip(preps, compiled, loaded):
        for a, b in zip(_leaves(c(*prep.args)), _leaves(lo(*prep.args))):
            np.testing.assert_array_equal(a, b)


def test_a_program_from_jax_s_own_cache_is_not_stored_again(store_dir, monkeypatch, tmp_path):
    """A rollout that JAX takes from its persistent cache (the test run shares one) is run but
    not written as an entry: on XLA:CPU such an executable, serialised again, loads and then
    fails when run ("Function ... not found")."""
    assert jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir
    own = {"duration_s": 0.25, "task": {"contact_window_s": (0.1, 0.25)}}
    prep = _prep(_specs(short=own))
    release_compiled()
    first = batched.program(prep)  # compiled by XLA (into JAX's cache too) and stored
    assert len(list(store_dir.glob("*.bin"))) == 1
    other = tmp_path / "other"
    monkeypatch.setattr(executables, "directory", lambda: other)
    release_compiled()
    batched.stats.reset()
    again = batched.program(prep)  # no entry here: compiled, i.e. taken from JAX's cache
    assert batched.stats.compiles == 1 and batched.stats.loaded == 0
    assert not list(other.glob("*.bin"))
    for a, b in zip(_leaves(first(*prep.args)), _leaves(again(*prep.args))):
        np.testing.assert_array_equal(a, b)


def test_a_torn_entry_is_dropped_and_compiled_again(store_dir):
    # a program no other test compiles: XLA compiles it here (not JAX's cache), so it is stored
    prep = _prep(_specs(short={"duration_s": 0.3, "task": {"contact_window_s": (0.1, 0.3)}}))
    digest = batched._digest(prep)
    (store_dir / f"{digest}.bin").write_bytes(b"not an executable")
    release_compiled()
    batched.stats.reset()
    batched.program(prep)
    assert batched.stats.loaded == 0 and batched.stats.compiles == 1
    assert (store_dir / f"{digest}.bin").read_bytes() != b"not an executable"  # rewritten by the compile


def test_the_key_names_what_the_program_depends_on(store_dir, monkeypatch):
    base = _prep(_specs())
    d = batched._digest(base)
    assert d is not None and d == batched._digest(_prep(_specs()))  # the same structure, rebuilt
    assert batched._digest(_prep(_specs(count=3))) != d  # another batch shape
    assert batched._digest(_prep(_specs("impedance"))) != d  # another structure
    # another source of the package (an edit), or of the family's module: another entry
    monkeypatch.setattr(executables, "_package_files", lambda: (__file__,))
    assert batched._digest(base) != d


def test_no_entries_without_a_local_persistent_cache():
    assert executables.directory_of(True, "/tmp/cache") == executables.Path("/tmp/cache") / executables.SUBDIR
    assert executables.directory_of(True, "gs://bucket/cache") is None  # not a local directory
    assert executables.directory_of(True, None) is None
    assert executables.directory_of(False, "/tmp/cache") is None


def test_the_key_is_the_same_in_another_process(store_dir):
    """Pickling the key is deterministic: a second process names the same entry."""
    code = textwrap.dedent(
        """
        import json, jax
        from tests.test_executables import _prep, _specs
        from mcengine.rollout import batched, executables
        executables._package_files = lambda: (executables.__file__,)
        print(json.dumps(batched._digest(_prep(_specs()))))
        """
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=os.getcwd(), check=True
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == batched._digest(_prep(_specs()))


def _run(specs):
    with jax.enable_x64(True):
        return batched.run_batch(specs)


def test_a_stored_program_loads_while_its_group_is_set_up(store_dir, monkeypatch):
    """run_batch names each group's program before its set-up (its hint) and loads the entry
    the hint last named beside the set-up: the next process takes that load, not a late one,
    and its rows are the compiled program's."""
    specs = _specs(short={"duration_s": 0.35, "task": {"contact_window_s": (0.1, 0.35)}})
    release_compiled()
    first = _run(specs)
    (hint,) = [p.name for p in (store_dir / executables.HINTS).iterdir()]
    (entry,) = store_dir.glob("*.bin")
    assert executables.recall(hint) == entry.stem
    release_compiled()
    batched.stats.reset()
    order = []
    late, prepare, early = batched._load, batched.prepare_group, batched._load_early
    monkeypatch.setattr(batched, "_load", lambda p, d: order.append("late") or late(p, d))
    monkeypatch.setattr(batched, "prepare_group", lambda *a, **k: order.append("set-up") or prepare(*a, **k))

    def early_loads(hints):
        loads, pool = early(hints)
        order.append(f"early {len(loads)}")
        return loads, pool

    monkeypatch.setattr(batched, "_load_early", early_loads)
    again = _run(specs)
    assert order == ["early 1", "set-up"]  # no late load
    assert batched.stats.loaded == 1 and batched.stats.compiles == 0 and batched.stats.lower_s == 0.0
    np.testing.assert_equal(again, first)  # NaN equal to NaN
    order.clear()
    _run(specs)  # the next chunk: its program is in memory, nothing loads
    assert order == ["early 0", "set-up"] and batched.stats.loaded == 1


def test_a_hint_that_names_another_program_is_not_used(store_dir):
    """The early load is used only where the program's own key names its entry: a hint left
    pointing at another structure's entry loads that one for nothing, and the group's own
    program is loaded as before."""
    own = {"duration_s": 0.4, "task": {"contact_window_s": (0.1, 0.4)}}
    specs, other = _specs(short=own), _specs("impedance", short=own)
    release_compiled()
    first = _run(specs)
    _run(other)
    hints = {executables.recall(p.name): p.name for p in (store_dir / executables.HINTS).iterdir()}
    mine = hints[batched._digest(_prep(specs))]
    theirs = next(d for d in hints if d != batched._digest(_prep(specs)))
    (store_dir / executables.HINTS / mine).write_text(theirs)
    release_compiled()
    batched.stats.reset()
    again = _run(specs)
    assert batched.stats.loaded == 1 and batched.stats.compiles == 0
    np.testing.assert_equal(again, first)  # NaN equal to NaN
    assert executables.recall(mine) == batched._digest(_prep(specs))  # the hint is put right


def test_the_set_up_s_programs_are_stored_and_loaded_bit_for_bit(store_dir):
    """A group's set-up (initial states, the fresh mjx.Data, the solver's factors) runs its
    small programs from entries in the next process: nothing compiled, the same arguments
    bit for bit, and so the same name for the rollout's own entry."""
    specs = _specs(short={"duration_s": 0.45, "task": {"contact_window_s": (0.1, 0.45)}})
    release_compiled()
    executables.counts.clear()
    first = _prep(specs)
    compiled, stored = executables.counts["compiled"], executables.counts["stored"]
    assert compiled >= 6 and executables.counts["loaded"] == 0
    # those XLA compiled here are stored; those JAX took from the test run's cache are not
    assert stored >= 1 and len(list((store_dir / executables.SETUP).glob("*.bin"))) == stored
    release_compiled()  # a new process: nothing in memory
    executables.counts.clear()
    again = _prep(specs)
    assert executables.counts["loaded"] == stored and executables.counts["compiled"] == compiled - stored
    for a, b in zip(_leaves(first.args), _leaves(again.args), strict=True):
        np.testing.assert_array_equal(a, b)
    assert batched._digest(again) == batched._digest(first)


def test_a_key_is_pickled_without_the_memo():
    """Equal keys are equal bytes whether or not their parts are one object (an mjx.Data's
    tree shares its NumPy fields differently when a loaded program built it)."""
    a = np.arange(3.0)
    assert executables._canonical_pickle((a, a)) == executables._canonical_pickle((a, a.copy()))
    assert executables._canonical_pickle((a, a)) != executables._canonical_pickle((a, a + 1))


def test_a_stored_program_is_the_jitted_one_inside_a_trace_or_off_the_default_device(store_dir):
    program = executables.stored(jax.jit(lambda x: 2 * x), ("double",))
    x = np.arange(4.0)
    executables.counts.clear()
    np.testing.assert_array_equal(program(x), 2 * x)
    assert executables.counts["compiled"] == 1
    assert len(list((store_dir / executables.SETUP).glob("*.bin"))) == 1
    executables.counts.clear()
    np.testing.assert_array_equal(jax.jit(lambda y: program(y) + 1)(x), 2 * x + 1)  # traced through
    with jax.default_device(jax.devices()[0]):
        np.testing.assert_array_equal(program(x + 1), 2 * x + 2)
    np.testing.assert_array_equal(program(jax.numpy.arange(3.0)), [0.0, 2.0, 4.0])  # another layout
    assert executables.counts == {"compiled": 1, "stored": 1}  # only the last, outside both
    assert len(list((store_dir / executables.SETUP).glob("*.bin"))) == 2


def test_a_load_that_fails_once_is_tried_again_and_an_entry_that_fails_twice_is_dropped(store_dir, monkeypatch):
    """A load beside others can fail where the entry is sound: it is tried again, alone,
    and the entry kept; one that fails again is deleted and the program compiled."""
    from jax.experimental import serialize_executable

    program = executables.stored(jax.jit(lambda x: 3 * x), ("triple",))
    x = np.arange(4.0)
    program(x)
    (entry,) = (store_dir / executables.SETUP).glob("*.bin")
    real, failures, limit = serialize_executable.deserialize_and_load, [], [0]

    def failing(*a, **kw):
        if len(failures) < limit[0]:
            failures.append(1)
            raise RuntimeError("met half-way")
        return real(*a, **kw)

    monkeypatch.setattr(serialize_executable, "deserialize_and_load", failing)
    for fail, counts in ((1, {"failed": 1, "loaded": 1}), (2, {"failed": 2, "compiled": 1, "stored": 1})):
        failures.clear()
        limit[0] = fail
        executables._stored.clear()  # a new process
        executables.counts.clear()
        np.testing.assert_array_equal(program(x), 3 * x)
        assert executables.counts == counts  # twice: deleted, compiled and written anew
        assert entry.exists()


_LAPACK_CHILD = textwrap.dedent(
    """
    import sys
    import jax
    import numpy as np
    from pathlib import Path
    from mcengine.qp import solvers
    from mcengine.rollout import executables
    jax.config.update("jax_enable_x64", True)
    executables.directory = lambda: Path(sys.argv[1])
    executables._package_files = lambda: (executables.__file__,)
    rng = np.random.default_rng(0)
    M = rng.standard_normal((6, 6))
    P, A = M @ M.T + 6 * np.eye(6), rng.standard_normal((4, 6))
    out = solvers.setup(P, A, "admm", 0.1, None, executables.stored)
    print(executables.counts["loaded"], executables.counts["compiled"], float(np.asarray(out.admm.K_inv).sum()))
    """
)


def test_a_process_runs_a_loaded_lapack_program_before_lowering_any(tmp_path):
    """XLA:CPU's LAPACK kernels get their routines when JAX lowers a linear-algebra op; the
    solver's set-up program (a Cholesky factorisation), loaded and run in a process that has
    lowered none, must not call through null pointers (it ended the process before)."""
    run = lambda: subprocess.run(  # noqa: E731
        [sys.executable, "-c", _LAPACK_CHILD, str(tmp_path)], capture_output=True, text=True, cwd=os.getcwd()
    )
    first, second = run(), run()
    assert first.returncode == 0, first.stderr
    assert second.returncode == 0, second.stderr  # a segmentation fault is -11
    (loaded_1, compiled_1, sum_1), (loaded_2, compiled_2, sum_2) = (r.stdout.split() for r in (first, second))
    assert (loaded_1, compiled_1, loaded_2, compiled_2) == ("0", "1", "1", "0")
    assert sum_1 == sum_2


def test_a_command_starts_loading_the_programs_it_ran_last_time(store_dir):
    """A command notes the entries it ran under its name (executables.remember_command), its
    rollout's and its set-up programs'; run again, it starts loading them before anything
    else (preload), the rollout first, and the group and its set-up take those loads:
    nothing compiled, the same rows. Another command's name preloads nothing."""
    specs = _specs(short={"duration_s": 0.5, "task": {"contact_window_s": (0.1, 0.5)}})
    release_compiled()
    executables._used.clear()
    name = executables.command_name("sweep", "a config")
    first = _run(specs)
    executables.remember_command(name)
    (entry,) = store_dir.glob("*.bin")
    # the set-up programs stored here (those JAX's own cache held are neither stored nor named)
    setup = {f"{executables.SETUP}/{f.stem}" for f in (store_dir / executables.SETUP).glob("*.bin")}
    lines = (store_dir / executables.COMMANDS / name).read_text().splitlines()
    assert sorted(lines) == sorted([f"{entry.stem} 1"] + [f"{d} 1" for d in setup])
    release_compiled()  # a new process
    batched.stats.reset()
    executables.counts.clear()
    assert executables.preload(executables.command_name("sweep", "another config")) == 0
    assert executables.preload(name) == 1 + len(setup)
    assert list(executables._preloads)[0] == entry.stem and set(executables._preloads) == {entry.stem} | setup
    again = _run(specs)
    assert not executables._preloads  # handed out to the group and its set-up
    assert batched.stats.loaded == 1 and batched.stats.compiles == 0 and batched.stats.lower_s == 0.0
    assert executables.counts["loaded"] >= len(setup) and not executables.counts["stored"]
    np.testing.assert_equal(again, first)  # NaN equal to NaN


def test_a_command_names_itself_and_starts_its_loads_in_a_thread(store_dir, monkeypatch):
    """executables.preload_command: the same name as command_name, found in a thread, whose
    loads the groups take (preloaded waits for that thread to have started them). A program
    of its own shape: one from JAX's persistent cache is not stored (compile_fresh)."""
    specs = _specs(count=3, short={"duration_s": 0.4, "task": {"contact_window_s": (0.1, 0.4)}})
    release_compiled()
    executables._used.clear()
    name = executables.command_name("sweep", "a config")
    first = _run(specs)
    executables.remember_command(name)
    release_compiled()  # a new process
    batched.stats.reset()
    started = threading.Event()
    preload = executables.preload

    def slow_preload(n):  # the thread starts its loads only after the caller has gone on
        started.wait(5)
        return preload(n)

    monkeypatch.setattr(executables, "preload", slow_preload)
    command = executables.preload_command("sweep", "a config")
    assert not command.done()
    started.set()
    again = _run(specs)
    assert command.result() == name
    assert not executables._preloads  # the group waited for the thread, then took its load
    assert batched.stats.loaded == 1 and batched.stats.compiles == 0
    np.testing.assert_equal(again, first)
