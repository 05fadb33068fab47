"""Tests run in float64 where a tolerance must be tight; float32 tests pass
float32 arrays explicitly (they stay float32 with x64 on)."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

# settings of the user's shell that change what the tests check (progress lines on stderr, a memory budget,
# a fault injected into every sweep, JAX's dtype or its random bits): the suite runs without them, in its
# own process, its workers and the CLI processes it starts (they inherit the environment). The compilation
# cache's folder (JAXTRAJ_CACHE_DIR, below) and XLA_FLAGS (an ISA a machine needs) are left as they are.
for _name in ("JAXTRAJ_PROGRESS", "JAXTRAJ_MEMORY_BUDGET", "JAXTRAJ_FAULT_AFTER_PARTS", "JAX_ENABLE_X64",
              "JAX_THREEFRY_PARTITIONABLE", "JAX_DEFAULT_PRNG_IMPL", "JAX_DEFAULT_MATMUL_PRECISION"):
    os.environ.pop(_name, None)

import shutil  # noqa: E402
import tempfile  # noqa: E402

# one persistent compilation cache for the whole run, shared with the CLI
# subprocesses and the pytest-xdist workers (through the variable: pytest
# imports this file in its main process before it starts the workers): a
# kernel with the same program is compiled once, whichever test or process
# builds it. A fresh folder per run unless JAXTRAJ_CACHE_DIR is set, so that
# a run's timing never rests on an earlier run; the process that made the
# folder removes it when the run ends (it holds about 45 MB).
_OWN_CACHE_DIR = None
if "JAXTRAJ_CACHE_DIR" not in os.environ:
    _OWN_CACHE_DIR = os.environ["JAXTRAJ_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxtraj-test-xla-")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxtraj import compile_cache  # noqa: E402

compile_cache.enable()


import json  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


def _interrupt_then_resume(argv, read, setenv, delenv):
    """``jaxtraj ARGV`` interrupted by a Ctrl-C right after its first part
    file, then run again with ``--resume``: the resumed run's ``(rc, stdout,
    stderr)``. ``read()`` returns what was printed since its last call. The
    resumed run must have read at least one part back, so that checks of its
    results are checks of a resume."""
    from jaxtraj import cli, parts

    argv = list(argv)
    out = Path(argv[argv.index("--out") + 1])
    setenv(parts.FAULT_ENV, "1:INT")
    try:
        rc = cli.main(argv)
        err = read()[1]
        assert rc == 130 and "add --resume to continue" in err, err
        assert not out.exists()
    finally:
        delenv(parts.FAULT_ENV)
    rc = cli.main(argv + ["--resume"])
    res = read()
    if rc == 0:
        m = json.loads((out / "manifest.json").read_text())
        assert m["parts"]["resumed"] and m["parts"]["reused"] >= 1, m["parts"]
    return rc, res[0], res[1]


@pytest.fixture
def interrupted_then_resumed(capsys, monkeypatch):
    """Run ``jaxtraj study ...`` interrupted (a Ctrl-C right after its first part
    file), then again with ``--resume``; return the resumed run's
    ``(rc, stdout, stderr)`` (see :func:`_interrupt_then_resume`)."""

    def go(*argv):
        return _interrupt_then_resume(argv, lambda: tuple(capsys.readouterr()), monkeypatch.setenv,
                                      monkeypatch.delenv)

    return go


@pytest.fixture(scope="session")
def shipped_quick(tmp_path_factory):
    """``jaxtraj study NAME --quick`` of a shipped study, interrupted and resumed
    as :func:`interrupted_then_resumed` does, run once per test run however
    many tests read it: ``shipped_quick(NAME)`` returns ``(rc, stdout, stderr,
    folder)``. The folder is shared, so a test only reads it. The
    pytest-xdist workers share it too, through a lock file in the run's
    common temporary folder: the first to ask runs the study, the others
    wait for it and read the result (each quick run costs 10-30 s; the
    shipped studies' tests and tests/test_units.py read the same three)."""
    import contextlib
    import io

    try:
        import fcntl
    except ImportError:  # no POSIX locks: each worker runs its own
        fcntl = None
    base = tmp_path_factory.getbasetemp()
    # a worker's temporary folder (popen-gwN) sits in the run's own one, which every worker shares
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    root = (base.parent if worker and fcntl is not None else base) / "shipped-quick"
    root.mkdir(exist_ok=True)

    def run(name):
        out, record = root / name, root / f"{name}.json"
        printed = [io.StringIO(), io.StringIO()]

        def read():
            got = tuple(p.getvalue() for p in printed)
            for p in printed:
                p.seek(0)
                p.truncate()
            return got

        with open(root / f"{name}.lock", "w") as lock:
            if fcntl is not None:
                fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
            if not record.exists():
                try:
                    with contextlib.redirect_stdout(printed[0]), contextlib.redirect_stderr(printed[1]):
                        got = _interrupt_then_resume(["study", name, "--quick", "--out", str(out), "--no-progress"],
                                                     read, os.environ.__setitem__, os.environ.pop)
                except BaseException:
                    # the next test to ask starts afresh (and fails alike): no results, no staged parts
                    for left in (out, root / f".{name}.partial"):
                        shutil.rmtree(left, ignore_errors=True)
                    raise
                record.write_text(json.dumps(got))
        return (*json.loads(record.read_text()), out)

    return run


def pytest_collection_modifyitems(config, items):
    """The tests marked ``slow`` (minute-long end-to-end checks: the quick studies,
    the README's commands, the tuning through the loop) run first. The workers
    split the list in order and take each other's queued tests when they run
    dry, so a slow test met at the end would leave a core idle while it runs.
    A stable sort: every worker sees the same order (xdist checks it), and the
    tests keep theirs within each group."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def pytest_unconfigure(config):
    """Remove the run's compilation cache if this process made it. Under
    pytest-xdist the workers inherit the folder's name, so only pytest's main
    process, which ends after every worker, removes it. A folder named by
    JAXTRAJ_CACHE_DIR is the user's and stays."""
    if _OWN_CACHE_DIR is not None:
        shutil.rmtree(_OWN_CACHE_DIR, ignore_errors=True)
