"""Sweeps at scale (docs/faults.md, cases 36-43): a memory budget checked before
anything compiles, every finished chunk a part file, resume after SIGKILL,
locked and safe output folders, and a two-process ``jax.distributed`` run
equal to one process."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxtraj import memory, parts
from jaxtraj import batch as BT
from jaxtraj import build as B
from jaxtraj import specs as S
from jaxtraj.cli import main
from jaxtraj.interrupts import Terminated
from jaxtraj.results import FolderLock
from jaxtraj.study import run_study

ROOT = Path(__file__).resolve().parents[1]

# a tracking sweep of 22 rows in chunks of 4: six part files, about a second to compile
STUDY = """study = "sweep"
title = "scale test"
chunk = {chunk}
[at]
"move.duration" = 0.2
"move.distance" = 10.0
"loop.settle" = 0.05
[axes]
"controller.kp" = {{start = 100.0, stop = 400.0, num = {num}}}
[outputs]
tracking = {{}}
"""


#: the start of the note `--memory-budget` adds where the budget is above the memory free now (a loaded
#: machine): left out where a test counts the lines of a one-line error
MEMORY_NOTE = "jaxtraj: note: --memory-budget = "


def _study(tmp_path: Path, chunk: int = 4, num: int = 22, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(STUDY.format(chunk=chunk, num=num))
    return p


def _cli(*argv, env=None, cwd=None, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jaxtraj.cli", *argv], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, cwd=cwd, timeout=timeout)


def _rows(folder: Path) -> pd.DataFrame:
    return pd.read_parquet(folder / "rows.parquet")


def _same(a: Path, b: Path) -> None:
    """Bit for bit: the Parquet table, the Markdown and the figures."""
    pd.testing.assert_frame_equal(_rows(a), _rows(b), check_exact=True)
    assert (a / "rows.md").read_text() == (b / "rows.md").read_text()
    for png in a.glob("*.png"):
        assert png.read_bytes() == (b / png.name).read_bytes(), png.name


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def _cut_after_two_chunks(tmp_path: Path, monkeypatch, capsys) -> tuple[Path, Path]:
    """The small study, interrupted (SIGINT) once two chunks are parts: its file and the staging folder."""
    study = _study(tmp_path)
    monkeypatch.setenv(parts.FAULT_ENV, "2:INT")
    with pytest.raises(KeyboardInterrupt):
        run_study(str(study), out=tmp_path / "out", progress=False)
    monkeypatch.delenv(parts.FAULT_ENV)
    capsys.readouterr()
    return study, tmp_path / ".out.partial"


def test_sigkill_mid_sweep_then_resume_equals_uninterrupted(tmp_path, monkeypatch):
    study = _study(tmp_path)
    killed = _cli("study", str(study), "--out", str(tmp_path / "out"), "--no-progress",
                  env={parts.FAULT_ENV: "3:KILL"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    staging = tmp_path / ".out.partial"
    assert not (tmp_path / "out").exists() and len(list((staging / "parts").glob("*.npz"))) == 3
    # the first part cut short: its size and checksum no longer match the journal
    first = staging / "parts" / "c0000-0000000.npz"
    first.write_bytes(first.read_bytes()[:100])
    # reading a part back made slow: run time, not compile time (a resume's manifest had counted it as compiling)
    load, pause = parts.CallParts.load, 3.0  # 2 parts read back: 6 s, more than a loaded machine compiles here

    def slow_load(self, *a, **k):
        got = load(self, *a, **k)
        if got is not None:
            time.sleep(pause)
        return got

    monkeypatch.setattr(parts.CallParts, "load", slow_load)
    target, _ = run_study(str(study), out=tmp_path / "out", progress=False, resume=True)
    monkeypatch.setattr(parts.CallParts, "load", load)
    m = _manifest(target)
    assert m["parts"] == {"written": 4, "reused": 2, "recomputed": 1, "resumed": True}
    assert m["timings_s"]["run"] >= 2 * pause and m["timings_s"]["compile"] < 2 * pause, m["timings_s"]
    assert not staging.exists() and not (tmp_path / ".out.lock").exists()
    # an uninterrupted run, another chunk size and one chunk: the same tables and figures, bit for bit
    run_study(str(study), out=tmp_path / "whole", progress=False)
    run_study(str(_study(tmp_path, chunk=3, name="c3.toml")), out=tmp_path / "c3", progress=False)
    run_study(str(_study(tmp_path, chunk=64, name="c64.toml")), out=tmp_path / "one", progress=False)
    assert _manifest(tmp_path / "one")["parts"]["written"] == 1
    for other in ("whole", "c3", "one"):
        _same(target, tmp_path / other)


def test_a_resume_says_why_it_cannot_use_the_finished_chunks(tmp_path, capsys, monkeypatch):
    """An unreadable run.json had been met with "held no resumable run (no run.json)" and the finished
    chunks removed; a resume whose chunks no longer fit the budget recomputed them all without a word."""
    from jaxtraj import sweep as SW

    study, staging = _cut_after_two_chunks(tmp_path, monkeypatch, capsys)
    run_json = (staging / "run.json").read_bytes()
    (staging / "run.json").write_text("{garbage")
    argv = ["study", str(study), "--out", str(tmp_path / "out"), "--no-progress", "--resume"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "run.json is unreadable" in err and "--force instead of" in err
    assert len(list((staging / "parts").glob("*.npz"))) == 2  # kept
    assert main(argv[:-1]) == 2  # a plain run keeps them too, as another configuration's (only --force discards)
    err = capsys.readouterr().err
    assert "run.json is unreadable" in err and "pass --force to discard them" in err
    assert len(list((staging / "parts").glob("*.npz"))) == 2
    (staging / "run.json").write_bytes(run_json)
    # a budget that fits 2 rows a chunk, not the 4 of the run resumed (as a smaller --memory-budget would)
    plan = SW._plan
    monkeypatch.setattr(SW, "_plan", lambda kernel, n, size, *a, **k: plan(kernel, n, 2, *a, **k))
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "computed chunks of 4 rows, and this one's are 2 rows (they do not fit the memory budget now" in err, err
    assert "chunks are computed again" in err and _manifest(tmp_path / "out")["parts"]["reused"] == 0
    monkeypatch.setattr(SW, "_plan", plan)
    run_study(str(study), out=tmp_path / "whole", progress=False)
    _same(tmp_path / "out", tmp_path / "whole")


def test_an_out_that_is_a_file_or_cannot_be_made_or_written_is_refused_in_one_line(tmp_path, capsys, monkeypatch):
    """docs/faults.md case 32: --out an existing file, a folder under a file (its parent cannot be made)
    and a parent the user cannot write in are each refused in one line, exit 2, before anything compiles."""
    from jaxtraj import results
    from jaxtraj import sweep as SW

    study = _study(tmp_path)
    monkeypatch.setattr(SW, "_compiled", lambda entry: pytest.fail("compiled before the --out check"))
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    cases = [(a_file, f"--out {a_file}: exists and is not a folder"),
             (a_file / "sub" / "out", f"--out {a_file / 'sub' / 'out'}: cannot create {a_file / 'sub'} (")]
    for out, needle in cases:
        assert main(["study", str(study), "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and needle in err, err
    assert a_file.read_text() == "mine"
    # the working folder and a folder above it (case 30)
    monkeypatch.chdir(tmp_path)
    for out, what in ((".", "the current folder"), ("..", "a folder above the current one"),
                      (str(tmp_path.parent), "a folder above the current one")):
        assert main(["study", str(study), "--out", out, "--no-progress", "--force"]) == 2
        err = capsys.readouterr().err
        assert f"--out {out}: is {what}; name a folder of its own" in err, err
    # a parent without write permission (root may write anywhere, so the permission is what os.access says)
    real = results.os.access
    monkeypatch.setattr(results.os, "access", lambda p, mode: False if str(p) == str(tmp_path / "ro") else real(p, mode))
    (tmp_path / "ro").mkdir()
    assert main(["study", str(study), "--out", str(tmp_path / "ro" / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"cannot write in {tmp_path / 'ro'} (permission denied)" in err and not list((tmp_path / "ro").iterdir())


def test_a_part_renamed_but_never_journaled_is_recomputed(tmp_path):
    study = _study(tmp_path)
    killed = _cli("study", str(study), "--out", str(tmp_path / "out"), "--no-progress",
                  env={parts.FAULT_ENV: "2:UNJOURNALED"})
    assert killed.returncode == -signal.SIGKILL
    assert len(list((tmp_path / ".out.partial" / "parts").glob("*.npz"))) == 2
    run_study(str(study), out=tmp_path / "out", progress=False, resume=True)
    assert _manifest(tmp_path / "out")["parts"] == {"written": 5, "reused": 1, "recomputed": 1, "resumed": True}
    run_study(str(study), out=tmp_path / "whole", progress=False)
    _same(tmp_path / "out", tmp_path / "whole")


def test_resume_refuses_a_changed_config_and_force_cleans_the_leftover(tmp_path, capsys):
    study = _study(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        os.environ[parts.FAULT_ENV] = "1:INT"
        try:
            run_study(str(study), out=tmp_path / "out", progress=False)
        finally:
            del os.environ[parts.FAULT_ENV]
    assert "add --resume to continue" in capsys.readouterr().err
    study.write_text(STUDY.format(chunk=4, num=23))  # edited: another config
    rc = main(["study", str(study), "--out", str(tmp_path / "out"), "--no-progress", "--resume"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "cannot continue it" in err
    # the command that started the unfinished run is named, to tell what differs (here: the file since)
    assert f", started as `{' '.join(sys.argv)[:500]}`); this run is config" in err, err
    # the advice is what works: a run without --resume is refused too (below), --force is not
    assert "pass --force instead of --resume to discard it and start afresh" in err, err
    assert (tmp_path / ".out.partial" / "parts").is_dir()  # refused: nothing removed
    # a plain run keeps another configuration's unfinished work, as it would its finished results ...
    rc = main(["study", str(study), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "holds the unfinished run of another configuration" in err
    assert "1 finished chunk(s)" in err, err  # as the interrupt counted them: the journal is not one
    assert (tmp_path / ".out.partial" / "parts").is_dir()
    # ... and --force discards it
    rc = main(["study", str(study), "--out", str(tmp_path / "out"), "--no-progress", "--force"])
    assert rc == 0 and "removed the unfinished run of another configuration" in capsys.readouterr().err
    assert not (tmp_path / ".out.partial").exists() and len(_rows(tmp_path / "out")) == 23


def test_a_second_run_into_the_same_folder_is_refused(tmp_path, capsys):
    # 500 chunks of 4, each fsynced: the first run still holds the lock when the second, which may trace
    # its rows' kernel first, reaches it (with 50 chunks the first could end before it on a fast disk)
    study = _study(tmp_path, num=2000)
    first = subprocess.Popen([sys.executable, "-m", "jaxtraj.cli", "study", str(study), "--out",
                              str(tmp_path / "out"), "--no-progress"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    lock = tmp_path / ".out.lock"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and first.poll() is None:
        if lock.exists() and f'"pid": {first.pid}' in lock.read_text():
            break
        time.sleep(0.02)
    assert first.poll() is None, "the first run ended before the second could start"
    rc = main(["study", str(study), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    out, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "in use by another run" in err and f"pid {first.pid} on host {socket.gethostname()}" in err
    assert len(_rows(tmp_path / "out")) == 2000


def test_a_lock_left_by_a_dead_process_is_broken_and_said(tmp_path, capsys):
    study = _study(tmp_path, num=4)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / ".out.lock").write_text(json.dumps({"pid": int(dead.stdout), "host": socket.gethostname(),
                                                    "started_utc": "2026-01-01T00:00:00+00:00"}))
    assert main(["study", str(study), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    assert f"broke the lock of a run that is no longer alive (pid {int(dead.stdout)}" in capsys.readouterr().err
    # a lock held by a live run is not broken
    held = FolderLock(tmp_path / ".out.lock", "--out out")
    held.acquire()
    try:
        assert main(["study", str(study), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
        assert f"pid {os.getpid()}" in capsys.readouterr().err
    finally:
        held.release()


def test_force_never_replaces_a_folder_jaxtraj_did_not_write(tmp_path, capsys):
    study = _study(tmp_path, num=4)
    out = tmp_path / "out"
    assert main(["study", str(study), "--out", str(out), "--no-progress"]) == 0
    (out / "notes.txt").write_text("mine")
    other = _study(tmp_path, num=5, name="other.toml")
    rc = main(["study", str(other), "--out", str(out), "--no-progress", "--force"])
    err = capsys.readouterr().err
    assert rc == 2 and "'notes.txt'" in err and "not even with --force" in err
    assert (out / "notes.txt").read_text() == "mine" and len(_rows(out)) == 4
    # a folder without a manifest (like results/ itself) is never replaced
    mine = tmp_path / "mine"
    (mine / "paper").mkdir(parents=True)
    (mine / "README.md").write_text("keep")
    rc = main(["study", str(other), "--out", str(mine), "--no-progress", "--force"])
    assert rc == 2 and "without a jaxtraj manifest" in capsys.readouterr().err
    assert (mine / "README.md").read_text() == "keep" and (mine / "paper").is_dir()
    # the working folder itself is refused before anything runs
    rc = main(["study", str(other), "--out", ".", "--no-progress", "--force"])
    assert rc == 2 and "is the current folder" in capsys.readouterr().err
    # a folder jaxtraj wrote, of another config, is replaced with --force (and only then)
    (out / "notes.txt").unlink()
    assert main(["study", str(other), "--out", str(out), "--no-progress"]) == 2
    assert main(["study", str(other), "--out", str(out), "--no-progress", "--force"]) == 0
    assert len(_rows(out)) == 5 and not list(tmp_path.glob(".out.*"))


def test_a_sweep_larger_than_the_budget_is_refused_at_once(tmp_path):
    big = _study(tmp_path, num=10**9, name="big.toml")
    from jaxtraj.bench import peak_kib

    t0 = time.perf_counter()
    rc, kib = peak_kib(["study", str(big), "--out", str(tmp_path / "out"), "--memory-budget", "2G"],
                       tmp_path / "log.txt")
    took = time.perf_counter() - t0
    lines = (tmp_path / "log.txt").read_text().strip().splitlines()
    # where less than the 2G budget is free now (a loaded CI machine) a note says so first: not the error
    lines = [line for line in lines if not line.startswith(MEMORY_NOTE)]
    assert rc == 2 and len(lines) == 2, lines  # the one-line error, then the peak
    # the output columns are not traced yet: a floor, so the advice is a bound, never a count refused next
    assert "over the memory budget of 2.00 GiB" in lines[0] and "at least 1 columns" in lines[0], lines[0]
    assert "rows fit (the output columns are not counted yet)" in lines[0], lines[0]
    # refused from the axis sizes: the 10^9 rows (8 GB a column) never allocated, and before compiling
    # (a generous bound on a process that imports JAX and exits, for a loaded machine: the run's
    # compile and allocation took 32 s when the check built the axes)
    assert took < 25 and 0 < kib < 1_000_000, (took, kib)
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))


def test_run_studys_own_budget_is_named_as_its_source(tmp_path):
    """``run_study(memory_budget=...)`` pins its budget for the run: its refusal names that argument, and
    where even one row cannot fit it advises a larger budget (it had said "the largest that fits is 0")."""
    from jaxtraj import memory
    from jaxtraj.study import run_study

    with pytest.raises(memory.MemoryBudgetError) as err:
        run_study("pid_gains", out=tmp_path / "out", memory_budget=100, progress=False)
    msg = str(err.value)
    assert "over the memory budget of 100 B (set by run_study's memory_budget)" in msg, msg
    assert msg.endswith(": raise the memory budget") and "even one row needs" in msg, msg
    # the budget in force, passed on as it is, keeps its own source
    with memory.use(2048, "set by --memory-budget"), pytest.raises(memory.MemoryBudgetError) as err:
        run_study("pid_gains", out=tmp_path / "out", memory_budget=2048, progress=False)
    assert "(set by --memory-budget); the largest that fits is" in str(err.value), str(err.value)
    assert not (tmp_path / "out").exists()


def test_a_sweeps_advised_count_beside_its_chunk_or_its_seeds_is_one_that_runs(tmp_path, capsys):
    """--check had passed 9,709 tracking rows under 2M that the run then refused beside its chunk of two rows
    ("ask for fewer rows"), and a Monte Carlo sweep's advice counted rows x seeds (349,525 rows advised,
    refused with the same advice): both now advise a count of the axes' rows that --check passes and runs."""
    import re

    def check(text, budget, run=False):
        f = tmp_path / "s.toml"
        f.write_text(text)
        argv = ["study", str(f), "--memory-budget", budget, "--no-progress"]
        rc = main(argv + (["--out", str(tmp_path / "out"), "--force"] if run else ["--check"]))
        return rc, capsys.readouterr().err

    track = 'study = "sweep"\n[axes]\n"controller.kp" = {{ start = 1.0, stop = 2.0, num = {} }}\n[outputs]\ntracking = {{}}\n'
    rc, err = check(track.format(9709), "2M")
    assert rc == 2 and "for a chunk of 2 while it runs" in err, err
    most = int(re.search(r"the largest row count of the axes that fits is ([\d,]+)", err).group(1).replace(",", ""))
    assert check(track.format(most + 1), "2M")[0] == 2
    rc, err = check(track.format(most), "2M", run=True)
    assert rc == 0, err
    mc = ('study = "sweep"\n[at]\n"seeds.count" = 2000\n[axes]\n"controller.kp" = {{ start = 10.0, stop = 100.0, '
          'num = {} }}\n[outputs]\nmontecarlo = {{ paths = ["measurement"], metrics = ["rms_error"] }}\n')
    rc, err = check(mc.format(349525), "200M")
    assert rc == 2 and "axes x at.seeds.count = 349,525 x 2,000" in err, err
    most = int(re.search(r"the largest row count of the axes that fits is ([\d,]+)", err).group(1).replace(",", ""))
    assert most < 1000 and check(mc.format(most), "200M")[0] == 0 and check(mc.format(most + 1), "200M")[0] == 2
    # not one row of the axes fits with its seeds: the advice is a seed count, which --check then passes
    rc, err = check(mc.format(2).replace('"seeds.count" = 2000', '"seeds.count" = 10000000'), "200M")
    assert rc == 2 and "not one row of the axes fits with 10,000,000 seeds" in err, err
    fit = int(re.search(r"the largest at.seeds.count that fits is ([\d,]+)", err).group(1).replace(",", ""))
    assert check(mc.format(2).replace('"seeds.count" = 2000', f'"seeds.count" = {fit}'), "200M")[0] == 0
    assert check(mc.format(2).replace('"seeds.count" = 2000', f'"seeds.count" = {fit + 1}'), "200M")[0] == 2


ROW_TOO_LARGE = """study = "sweep"
[at]
{at}
[axes]
"move.duration" = [1.0, 40.0]
[outputs]
{outputs}
"""


@pytest.mark.parametrize("at, outputs, budget, named", [
    ('"move.distance" = 120.0', "optimum = { starts = 2147483647 }", "2G", "outputs.optimum.starts = 2,147,483,647"),
    # the 1 s row (1.5 s with its settling: 150,000 steps, 19 MB) fits; the 40 s row's 4,050,000 do not
    ('"loop.dt" = 1e-5', "tracking = {}", "100M", "the 4,050,000 steps of a run"),
])
def test_a_row_over_the_budget_is_refused_by_check_naming_what_sizes_it(tmp_path, capsys, at, outputs, budget,
                                                                          named):
    """A row that cannot run in any chunk (docs/faults.md, case 54) is refused by
    ``--check`` and by the run, before anything compiles, with the field that
    sizes it; it had passed ``--check`` and been refused after tracing, with
    "ask for fewer rows"."""
    f = tmp_path / "row.toml"
    f.write_text(ROW_TOO_LARGE.format(at=at, outputs=outputs))
    for extra in (["--check"], ["--out", str(tmp_path / "out")]):
        assert main(["study", str(f), "--memory-budget", budget, "--no-progress", *extra]) == 2
        # where less than a 2G budget is free now (a loaded CI machine) a note says so first: not the error
        err = [line for line in capsys.readouterr().err.strip().splitlines()
               if not line.startswith(MEMORY_NOTE)]
        assert len(err) == 1 and "one row of the kernel while it runs" in err[0], err
        assert named in err[0] and "no chunk of rows can fit" in err[0] and "fewer rows" not in err[0], err
    assert not (tmp_path / "out").exists()


def test_another_runs_work_is_kept_without_force(tmp_path, capsys, monkeypatch):
    """Nothing written is lost: the unfinished parts of another configuration
    in --out's staging folder are kept without --force (they had been removed
    with a note), and an --out inside another run's results is refused (it
    had locked that folder out of its own next run, even with --force)."""
    peaks = 'study = "sweep"\nchunk = 2\n[axes]\n"move.split" = [0.1, 0.2, 0.3, 0.4]\n[outputs]\npeaks = {{}}\n{extra}'
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(peaks.format(extra=""))
    b.write_text(peaks.format(extra='[at]\n"move.distance" = 60.0\n'))
    out = tmp_path / "out"
    monkeypatch.setenv(parts.FAULT_ENV, "1:INT")  # a Ctrl-C right after the first part file
    assert main(["study", str(a), "--out", str(out), "--no-progress"]) == 130
    monkeypatch.delenv(parts.FAULT_ENV)
    staged = tmp_path / ".out.partial"
    assert list((staged / "parts").glob("*"))
    capsys.readouterr()
    assert main(["study", str(b), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "holds the unfinished run of another configuration" in err and "--force" in err, err
    assert list((staged / "parts").glob("*")) and not out.exists()
    assert main(["study", str(a), "--out", str(out), "--no-progress", "--resume"]) == 0  # still resumable
    assert main(["study", str(b), "--out", str(out / "sub"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"--out {out / 'sub'}: lies inside {out}, the results of another run" in err, err
    assert main(["study", str(b), "--out", str(out), "--no-progress", "--force"]) == 0


def test_the_row_checked_is_a_row_of_the_sweep(tmp_path, capsys):
    """The row with the most steps is found among the rows: a base point's
    sample time that an axis replaces is no row's (100,500 steps had been
    refused where the rows run 10,050), and zipped axes pair their values
    (10 s with 1e-4 s is no row). One seed's run of a Monte Carlo output is
    checked too (it had passed --check and been told "ask for fewer rows")."""
    def check(text, budget):
        f = tmp_path / "r.toml"
        f.write_text(text)
        rc = main(["study", str(f), "--check", "--memory-budget", budget])
        return rc, capsys.readouterr().err

    rc, err = check('study = "sweep"\n[at]\n"move.duration" = 100.0\n[axes]\n"loop.dt" = [0.01, 0.02]\n'
                    "[outputs]\ntracking = {}\n", "8MB")
    assert rc == 0, err
    zipped = ('study = "sweep"\nzip = [["move.duration", "loop.dt"]]\n[axes]\n"move.duration" = [1.0, 10.0]\n'
              '"loop.dt" = [1e-4, 1e-2]\n[outputs]\ntracking = {}\n')
    assert check(zipped, "8MB")[0] == 0
    rc, err = check(zipped, "1MB")
    assert rc == 2 and "the 15,000 steps of a run" in err, err  # (1 + 0.5) / 1e-4, the 1 s row's
    rc, err = check('study = "sweep"\n[at]\n"loop.dt" = 1e-5\n"seeds.count" = 4\n"sensor.noise" = 0.01\n[axes]\n'
                    '"controller.kp" = [20.0, 50.0]\n[outputs]\nmontecarlo = { paths = ["encoder"], metrics = ["rms_error"] }\n', "10MB")
    assert rc == 2 and "one seed's run of the Monte Carlo kernel" in err and "the 250,000 steps" in err, err
    assert "fewer rows" not in err


def test_a_sensitivity_point_over_the_budget_names_its_seeds_and_steps(tmp_path, capsys):
    """A sensitivity whose every point runs 2,000 seeds, under a 1 MiB budget:
    refused before anything compiles, naming ``at.seeds.count`` and the steps,
    not advising fewer rows (its table is five rows)."""
    f = tmp_path / "sens.toml"
    f.write_text('study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["montecarlo.ekf.rms_error"]\n'
                 '[at]\n"seeds.count" = 2000\n"loop.settle" = 0.1\n')
    assert main(["study", str(f), "--memory-budget", "1M", "--no-progress", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "over the memory budget of 1.00 MiB" in err[0], err
    assert "at.seeds.count = 2,000" in err[0] and "the 2,100 steps of a run" in err[0], err
    assert "fewer rows" not in err[0] and not (tmp_path / "out").exists()


@pytest.mark.parametrize("outputs, specs", [
    (B.Outputs(tracking=True), {"loop.dt": 1e-4}),
    (B.Outputs(optimum=B.Optimum("search", "symmetric", 10**5, 0)), {}),
])
def test_the_row_estimate_is_a_floor_of_the_engines_least_chunk(outputs, specs):
    """The check of one row (``batch.one_row``) agrees with what the sweep engine
    plans by: its least chunk of two rows needs at least one row's estimate and
    at most two (a row over the budget is a chunk the engine would refuse).
    The tracking row grows with the steps as the reference it stores: linear
    to 1 % from 25,000 to 250,000 steps."""
    from jaxtraj import sweep as SW

    base = S.make(**specs)
    one = BT.one_row(base, outputs, "float64")[1]
    st = B.static_of(base)
    if not outputs.tracking:
        st = st._replace(n_steps=0, noisy=False, inductance=False, mode=False)
    fixed = SW._as_fixed({k: v for k, v in B.values_of(base).items() if k != "move.duration"}, np.float64)
    rows = SW._as_batch({"move.duration": np.array([2.0, 2.0])}, np.float64)
    two = SW._entry(B.kernel(st, outputs), 2, rows, fixed, SW._devices(1)).estimate
    assert one <= two <= 2 * one, (one, two)
    if outputs.tracking:
        ten = BT.one_row(S.replace(base, {"loop.dt": 1e-5}), outputs, "float64")[1]
        assert ten / one == pytest.approx(250_000 / 25_000, rel=0.01), (one, ten)


def test_the_chunk_shrinks_to_fit_the_budget_and_the_table_is_the_same():
    base = S.make(**{"move.duration": 0.2, "move.distance": 10.0, "loop.settle": 0.05})
    rows = {"controller.kp": np.linspace(100, 400, 64)}
    wide = BT.run(base, rows, B.Outputs(tracking=True), chunk=64, progress=False)
    least = BT.run(base, rows, B.Outputs(tracking=True), chunk=2, progress=False)
    # the host's table (the input once, the outputs twice) and a chunk between the least and 64 rows
    table = 64 * (8 + 2 * 8 * (wide.table.shape[1] - 1))
    mid = (least.chunk_bytes + wide.chunk_bytes) // 2
    with memory.use(table + mid):
        narrow = BT.run(base, rows, B.Outputs(tracking=True), chunk=64, progress=False)
    assert 2 < narrow.chunk < 64 and narrow.n_chunks >= 2 and narrow.chunk_bytes <= mid
    pd.testing.assert_frame_equal(wide.table, narrow.table, check_exact=True)
    with memory.use(10_000), pytest.raises(memory.MemoryBudgetError, match="the largest that fits is"):
        BT.run(base, rows, B.Outputs(tracking=True), chunk=64, progress=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_with_jax_distributed_equal_one(tmp_path):
    study = _study(tmp_path)
    port = _free_port()
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    procs = [subprocess.Popen([sys.executable, "-m", "jaxtraj.cli", "study", str(study), "--out",
                               str(tmp_path / "two"), "--no-progress", "--coordinator", f"127.0.0.1:{port}",
                               "--num-processes", "2", "--process-id", str(i)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    m = _manifest(tmp_path / "two")
    assert m["processes"] == 2 and m["parts"]["written"] == 3  # process 0's share of the six chunks
    journals = sorted(p.name for p in (tmp_path / "two").iterdir() if "journal" in p.name)
    assert journals == []  # the parts and journals are not part of the results
    run_study(str(study), out=tmp_path / "one", progress=False)
    _same(tmp_path / "two", tmp_path / "one")


def test_the_sensitivity_kind_resumes_to_the_same_tables(tmp_path, interrupted_then_resumed):
    p = tmp_path / "sens.toml"
    p.write_text('''study = "sensitivity"
title = "sens"
wrt = ["move.distance", "controller.kp"]
metrics = ["peaks.peak_acceleration", "tracking.rms_error"]
[at]
"move.duration" = 0.2
"move.distance" = 10.0
"loop.settle" = 0.05
''')
    rc, _, err = interrupted_then_resumed("study", str(p), "--out", str(tmp_path / "resumed"), "--no-progress")
    assert rc == 0, err
    run_study(str(p), out=tmp_path / "whole", progress=False)
    for name in ("sensitivity", "one_at_a_time"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "resumed" / f"{name}.parquet"),
                                      pd.read_parquet(tmp_path / "whole" / f"{name}.parquet"), check_exact=True)


def test_a_signal_while_xla_compiles_ends_the_process_with_its_status_not_a_crash():
    """A SIGTERM that lands while XLA compiles (sent once the compile notice says one runs) ends the command
    with 143 and its one line; the interpreter's finalisation had then died of a segmentation fault (exit
    139 or -11, one try in three here). An interrupted command now skips finalisation once its output is
    flushed (``console.finish``): checked directly, an exit that runs no atexit handler, and end to end."""
    probe = ("import atexit, sys; from jaxtraj.console import finish; atexit.register(print, 'finalised'); "
             "print('out'); sys.exit(finish(int(sys.argv[1])))")
    for rc, said in ((143, "out\n"), (130, "out\n"), (2, "out\nfinalised\n")):
        done = subprocess.run([sys.executable, "-c", probe, str(rc)], capture_output=True, text=True, timeout=60)
        assert (done.returncode, done.stdout) == (rc, said), (rc, done)
    env = {**os.environ, "JAXTRAJ_PROGRESS": "1", "PYTHONFAULTHANDLER": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "jaxtraj", "simulate", "--no-cache", "--feedback", "ekf",
                             "--seed", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    seen, sent = [], False
    for line in proc.stderr:  # the notice comes a second into a compile, from a timer while XLA works
        seen.append(line)
        if line.startswith("jaxtraj: compiling"):
            proc.send_signal(signal.SIGTERM)
            sent = True
            break
    _, rest = proc.communicate(timeout=120)
    err = "".join(seen) + rest
    assert sent, f"no compile notice to send the signal on: {err}"
    assert proc.returncode == 143 and "jaxtraj: terminated" in err and "Fatal Python error" not in err, err


def test_sigterm_keeps_the_finished_parts_and_says_how_to_resume(tmp_path):
    study = _study(tmp_path, num=2000)  # 500 chunks of 4, each fsynced: seconds of running to stop in
    proc = subprocess.Popen([sys.executable, "-m", "jaxtraj.cli", "study", str(study), "--out", str(tmp_path / "out"),
                             "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    journal = tmp_path / ".out.partial" / "parts" / "journal-p0.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.exists() and journal.read_text().count("\n") >= 2:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    # SIGTERM's own status (128 + 15), as a scheduler reads it; Ctrl-C's is 130
    assert proc.returncode == 143 and "add --resume to continue" in err and "jaxtraj: terminated" in err, err
    kept = journal.read_text().count("\n")
    target, _ = run_study(str(study), out=tmp_path / "out", progress=False, resume=True)
    m = _manifest(target)
    assert m["parts"]["reused"] == kept and m["parts"]["written"] == 500 - kept and len(_rows(target)) == 2000


def test_a_ctrl_c_python_swallows_in_a_gc_callback_is_raised_at_the_next_checkpoint(capsys):
    """Python reports a KeyboardInterrupt raised inside a garbage-collector callback as "ignored" and goes
    on: a Ctrl-C 0.6 s into `jaxtraj study` (JAX's gc callback runs at every collection while tracing) was
    lost, with a traceback printed, and the study ran to its end. The handler records the signal, and the
    next checkpoint (a JAX tracing or compile event, a sweep's next chunk) raises it again, silently."""
    import gc

    from jaxtraj import interrupts

    # Python's own SIGINT handler, as a CLI process has it (a pytest-xdist worker ignores SIGINT, and an
    # ignored signal is left ignored by install)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    restore = interrupts.install()
    try:
        def in_gc(phase, info):
            if phase == "start":
                gc.callbacks.remove(in_gc)
                os.kill(os.getpid(), signal.SIGINT)
                for _ in range(1000):  # bytecode for the handler to run in: its exception is swallowed here
                    pass

        gc.callbacks.append(in_gc)
        gc.collect()
        assert interrupts._PENDING == [signal.SIGINT]
        with pytest.raises(KeyboardInterrupt):
            interrupts.checkpoint()
        import jax

        with pytest.raises(KeyboardInterrupt):  # a JAX event is a checkpoint
            jax.jit(lambda x: x + 1.5)(2.0)
        assert "Exception ignored" not in capsys.readouterr().err
    finally:
        restore()
        signal.signal(signal.SIGINT, previous)
    interrupts.checkpoint()  # forgotten once the handlers are put back
    # a signal the parent ignores (a shell script's background job ignores SIGINT) stays ignored
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        restore = interrupts.install()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        restore()
    finally:
        signal.signal(signal.SIGINT, previous)


def test_an_interrupt_swallowed_after_the_last_jax_event_still_ends_the_command(capsys, monkeypatch):
    """A Ctrl-C swallowed after the last checkpoint (writing tables, printing) had been forgotten when the
    handlers were put back, and the command exited 0: it is raised when the command returns."""
    from jaxtraj import answers, interrupts

    real = answers.profile

    def swallowed(*a, **k):
        interrupts._PENDING.append(signal.SIGINT)  # as the handler leaves it when Python swallows its exception
        return real(*a, **k)

    monkeypatch.setattr(answers, "profile", swallowed)
    assert main(["profile", "--json"]) == 130
    assert capsys.readouterr().err.strip() == "jaxtraj: interrupted"
    monkeypatch.setattr(answers, "profile", real)
    assert interrupts._PENDING == [] and main(["profile", "--json"]) == 0  # forgotten after it was told


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_inside_a_part_write_is_raised_once_the_part_is_journaled(tmp_path, monkeypatch, signum):
    """The project CI of the stop-31 submission (7c84594) sent the SIGTERM test's signal while np.savez was
    closing a ZIP entry: the interrupt cut the writer's close, the ZIP's own close then raised "Can't close
    the ZIP file while there is an open writing handle", and the run ended as an error (exit 2), not as
    terminated (143; docs/faults.md, case 74). A part's write is now a block no signal cuts: the signal is
    raised once the part is on disk and journaled."""
    import zipfile

    from jaxtraj import interrupts

    real_close = zipfile._ZipWriteFile.close
    sent = []

    def close_then_signalled(self):
        if not sent:  # the signal arrives inside the first entry's close, where CI's did
            sent.append(signum)
            os.kill(os.getpid(), signum)
        return real_close(self)

    monkeypatch.setattr(zipfile._ZipWriteFile, "close", close_then_signalled)
    previous = {s: signal.signal(s, signal.default_int_handler) for s in (signal.SIGINT, signal.SIGTERM)}
    restore = interrupts.install()
    try:
        store = parts.PartStore(tmp_path)
        call = store.begin("k", {"x": np.arange(4.0)}, {}, 4, "float64", 1)
        arrays = {"y": np.arange(4.0) ** 2, "ok": np.ones(4, bool)}
        with pytest.raises(interrupts.Terminated if signum == signal.SIGTERM else KeyboardInterrupt):
            call.save(0, 0, 4, 4, "k", arrays)
        assert sent == [signum]
    finally:
        restore()
        for s, h in previous.items():
            signal.signal(s, h)
    # the part is whole and journaled: a resume reads it back instead of computing it again
    again = parts.PartStore(tmp_path).begin("k", {"x": np.arange(4.0)}, {}, 4, "float64", 1)
    got = again.load(0, 4)
    assert got is not None and again.store.reused == 1
    np.testing.assert_array_equal(got["y"], arrays["y"])


def test_a_part_of_a_kernel_with_other_outputs_is_computed_again_not_read(tmp_path):
    """A run interrupted under an earlier jaxtraj (the same version number) left parts of a kernel of the same
    name and inputs but fewer outputs; the resume read them as this kernel's and stopped on an internal error,
    KeyError: 'sdd0_0' (a review: the sensitivity's Jacobian pass had gained its intervals). The outputs are in
    the call's fingerprint: such a part is computed again; the same kernel's is read back."""
    from jaxtraj import parts
    from jaxtraj import sweep as SW

    def kernel(row, _):
        return {"y": row["x"] ** 2}

    def wider(row, _):
        return {"y": row["x"] ** 2, "z": row["x"] + 1}

    wider.__qualname__ = kernel.__qualname__ = "k"  # one name, as one study function across two versions
    x = {"x": np.arange(4.0)}
    with parts.use(parts.PartStore(tmp_path)):
        SW.run(kernel, x, chunk=2, progress=False)
    with parts.use(parts.PartStore(tmp_path)) as store:
        table = SW.run(wider, x, chunk=2, progress=False).table
    assert store.reused == 0 and store.recomputed == 2
    np.testing.assert_array_equal(table["z"], np.arange(4.0) + 1)
    with parts.use(parts.PartStore(tmp_path)) as store:
        again = SW.run(wider, x, chunk=2, progress=False).table
    assert store.reused == 2 and again.equals(table)


def test_the_chunks_said_to_be_kept_are_those_a_resume_can_use(tmp_path, capsys):
    """The resume hint counts the parts on disk that are journaled: not one renamed but never journaled (a
    kill between the two; a resume computes it again), nor a journal line whose file is gone (it had counted
    every .npz file)."""
    import json as _json

    from jaxtraj import parts
    from jaxtraj import study as study_mod

    store = parts.PartStore(tmp_path)
    call = store.begin("k", {"x": np.arange(4.0)}, {}, 2, "float64", 2)
    call.save(0, 0, 2, 2, "k", {"y": np.arange(2.0), "ok": np.ones(2, bool)})
    folder = tmp_path / "parts"
    (folder / "c0000-0000001.npz").write_bytes((folder / "c0000-0000000.npz").read_bytes())  # not journaled
    with open(store.journal, "a") as fh:  # journaled, its file gone
        fh.write(_json.dumps({"file": "c0001-0000000.npz"}) + "\n")
    assert len(list(folder.glob("*.npz"))) == 2 and parts.PartStore.kept(tmp_path) == 1
    study_mod._resume_hint(KeyboardInterrupt(), tmp_path)
    assert f"jaxtraj: 1 finished chunk(s) kept in {tmp_path}; add --resume" in capsys.readouterr().err
    # a resume reads back the journaled part and computes the other
    again = parts.PartStore(tmp_path).begin("k", {"x": np.arange(4.0)}, {}, 2, "float64", 2)
    assert again.load(0, 2) is not None and again.load(1, 4) is None


@pytest.fixture
def python_handlers():
    """Python's own SIGINT handler and SIGTERM's default, as a CLI process has them (a pytest-xdist worker
    ignores SIGINT, and jaxtraj leaves an ignored signal ignored)."""
    previous = {signal.SIGINT: signal.signal(signal.SIGINT, signal.default_int_handler),
                signal.SIGTERM: signal.signal(signal.SIGTERM, signal.SIG_DFL)}
    yield
    for s, h in previous.items():
        signal.signal(s, h)


def test_a_signal_while_the_results_are_swapped_in_is_raised_after_the_swap(tmp_path, capsys, monkeypatch,
                                                                             python_handlers):
    """The swap removed the parts, then run.json, then renamed the folder: a Ctrl-C between left a staging
    folder without its run.json, which the next run removes, the finished results with it. It is one
    block now: the signal is raised once the results are in place (exit 130, no resume hint, no staging)."""
    from jaxtraj import results

    real = results.OutputFolder._commit

    def signalled(self):
        os.kill(os.getpid(), signal.SIGINT)  # inside the swap, before the parts are removed
        return real(self)

    monkeypatch.setattr(results.OutputFolder, "_commit", signalled)
    assert main(["study", str(_study(tmp_path)), "--out", str(tmp_path / "out"), "--no-progress"]) == 130
    assert capsys.readouterr().err.strip() == "jaxtraj: interrupted"
    assert len(_rows(tmp_path / "out")) == 22 and (tmp_path / "out" / "manifest.json").is_file()
    assert not list(tmp_path.glob(".out*"))  # no staging folder, no lock


def test_a_signal_while_the_tables_are_written_keeps_the_chunks_and_the_lock_is_released(tmp_path, capsys,
                                                                                       monkeypatch):
    """An interrupt after the sweep, while the tables are written, keeps the finished chunks and says how
    to resume, as one during the sweep does (it had said nothing); the folder's lock is released."""
    import jaxtraj.study as study_mod

    def cut(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(study_mod, "write_table", cut)
    study = _study(tmp_path)
    assert main(["study", str(study), "--out", str(tmp_path / "out"), "--no-progress"]) == 130
    err = capsys.readouterr().err
    assert "6 finished chunk(s) kept in" in err and "add --resume to continue" in err, err
    assert not (tmp_path / ".out.lock").exists() and not (tmp_path / "out").exists()
    monkeypatch.undo()
    target, _ = run_study(str(study), out=tmp_path / "out", progress=False, resume=True)
    m = _manifest(target)
    assert m["parts"]["reused"] == 6 and m["parts"]["written"] == 0 and len(_rows(target)) == 22


def test_a_sigterm_while_jax_loads_ends_the_command_as_terminated(capsys, monkeypatch, python_handlers):
    """The handlers were installed after JAX was loaded and the compilation cache set up: a SIGTERM there
    (1-3 s of every first call) met the signal's default action. They come first now: exit 143."""
    from jaxtraj import compile_cache, interrupts

    def signalled(*a, **k):
        # with the old order the signal met its default action here and killed the process (the worker)
        assert signal.getsignal(signal.SIGTERM) is interrupts._handler, "handlers installed after JAX loads"
        os.kill(os.getpid(), signal.SIGTERM)
        return None

    monkeypatch.setattr(compile_cache, "enable", signalled)
    assert main(["profile", "--json"]) == 143
    assert capsys.readouterr().err.strip() == "jaxtraj: terminated"


def test_a_deferred_block_raises_its_signal_at_its_end_or_from_its_own_error(python_handlers):
    """A signal inside nested deferred blocks is raised as the outermost ends (a checkpoint inside is
    quiet); where the block fails on its own meanwhile (a full disk under a part's write), the signal is
    raised from that error, so that the run ends as the interrupt asked for (143), not as a disk error."""
    from jaxtraj import interrupts

    restore = interrupts.install()
    try:
        with pytest.raises(KeyboardInterrupt):
            with interrupts.deferred():
                with interrupts.deferred():
                    os.kill(os.getpid(), signal.SIGINT)
                    interrupts.checkpoint()  # inside the block: not raised here
                reached = True  # the inner block's end is not the outermost's
        assert reached
        interrupts._PENDING.clear()
        with pytest.raises(Terminated) as got:
            with interrupts.deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                raise OSError(28, "No space left on device")
        assert isinstance(got.value.__cause__, OSError) and interrupts._DEFERRED == [0]
        interrupts._PENDING.clear()
        with pytest.raises(OSError):  # an error with no signal is the error
            with interrupts.deferred():
                raise OSError(28, "No space left on device")
    finally:
        restore()


@pytest.mark.parametrize("exc, rc, said", [(KeyboardInterrupt, 130, "interrupted"),
                                           (Terminated, 143, "terminated")])
def test_an_interrupt_a_library_turned_into_an_error_is_reported_as_the_interrupt(capsys, monkeypatch, tmp_path, exc,
                                                                                   rc, said):
    """An interrupt that library code turns into another error on its way out (the ZIP writer's "Can't
    close the ZIP file ..." above, with the interrupt as its context) ends the command as the interrupt, and the
    error's traceback is logged (it had been dropped)."""
    from jaxtraj import answers

    def cut(*a, **k):
        try:
            raise exc
        except KeyboardInterrupt:
            raise ValueError("Can't close the ZIP file while there is an open writing handle on it.")

    monkeypatch.setattr(answers, "profile", cut)
    monkeypatch.setenv("JAXTRAJ_LOG_DIR", str(tmp_path))
    assert main(["profile", "--json"]) == rc
    err = capsys.readouterr().err.strip()
    # the error itself is not lost: its traceback is in the log the line names
    log = next(tmp_path.glob("jaxtraj-*.log"))
    assert err == f"jaxtraj: {said} (an error raised while it stopped is in {log})", err
    text = log.read_text()
    assert "Can't close the ZIP file" in text and getattr(exc, "__name__", type(exc).__name__) in text, text


def test_a_disk_that_fills_mid_run_is_named_and_the_finished_chunks_resume(tmp_path, capsys, monkeypatch):
    """A disk that fills while a part is written had given "No space left on device; nothing already written
    was changed": no file (a failed write names none), no word of the finished chunks, and the cut part's
    temporary file left holding the space. The line now names the part and says how to go on; the cut file
    goes, and the resume completes from the kept chunks."""
    import builtins
    import errno

    study = _study(tmp_path)
    opened = []

    class Full:  # a file on a disk that fills halfway through the third part
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            self.fh.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):
            return getattr(self.fh, name)

    def full_on_the_third_part(path, mode="r", *a, **k):
        fh = builtins.open(path, mode, *a, **k)
        if str(path).endswith(".tmp"):
            opened.append(path)
            if len(opened) == 3:
                return Full(fh)
        return fh

    monkeypatch.setattr(parts, "open", full_on_the_third_part, raising=False)
    argv = ["study", str(study), "--out", str(tmp_path / "out"), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    part = tmp_path / ".out.partial" / "parts" / "c0000-0000002.npz"
    assert err == (f"jaxtraj: error: --out {tmp_path / 'out'}: No space left on device ({part}); nothing already "
                   f"written was changed; 2 finished chunk(s) kept in {tmp_path / '.out.partial'}: free the space and "
                   "add --resume to continue"), err
    assert not Path(opened[2]).exists() and not part.exists()  # the cut file is gone with its space
    monkeypatch.undo()
    target, _ = run_study(str(study), out=tmp_path / "out", progress=False, resume=True)
    assert _manifest(target)["parts"] == {"written": 4, "reused": 2, "recomputed": 0, "resumed": True}
    run_study(str(study), out=tmp_path / "whole", progress=False)
    _same(target, tmp_path / "whole")


def test_a_run_that_cannot_fit_the_free_disk_is_refused_before_compiling(tmp_path, capsys, monkeypatch):
    import collections
    import shutil

    from jaxtraj import sweep

    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**6, 10**6 - 2000, 2000))
    monkeypatch.setattr(sweep, "_compiled", lambda entry: pytest.fail("compiled before the disk check"))
    rc = main(["study", str(_study(tmp_path)), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "on disk, 1.95 KiB are free; the largest that fits is" in err
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))  # no lock, no staging left


# ---------------------------------------------------------------- the swap, checked again (a faults review)


def test_a_resume_refuses_the_finished_chunks_of_other_source_code(tmp_path, capsys, monkeypatch):
    """A resume after the code changed had been accepted: the old code's chunks and the new code's went into
    one table under the new commit's name (docs/faults.md, case 138). run.json records the source digest."""
    from jaxtraj import results

    study, staging = _cut_after_two_chunks(tmp_path, monkeypatch, capsys)
    assert json.loads((staging / "run.json").read_text())["source"] == results.source_digest()
    monkeypatch.setattr(results, "source_digest", lambda: "f" * 64)  # the code edited since
    argv = ["study", str(study), "--out", str(tmp_path / "out"), "--no-progress"]
    assert main([*argv, "--resume"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "was computed by other jaxtraj source code" in err, err
    assert "this code's ffffffffffff" in err and "run without --resume to start afresh" in err, err
    assert len(list((staging / "parts").glob("*.npz"))) == 2  # refused: nothing removed
    assert main(argv) == 0  # the advice works: afresh, every chunk this code's
    assert _manifest(tmp_path / "out")["parts"] == {"written": 6, "reused": 0, "recomputed": 0, "resumed": False}


def test_a_file_put_in_the_target_while_the_run_ran_is_never_removed(tmp_path, capsys, monkeypatch):
    """The target was checked only when the run began: a file put there meanwhile went with the old results
    at the swap (docs/faults.md, case 137). The swap is refused, the run's work kept for --resume."""
    from jaxtraj import results

    study, out = _study(tmp_path), tmp_path / "out"
    argv = ["study", str(study), "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    before = (out / "rows.parquet").read_bytes()
    real = results.OutputFolder._commit

    def meanwhile(self):
        (out / "notes.txt").write_text("mine")
        return real(self)

    monkeypatch.setattr(results.OutputFolder, "_commit", meanwhile)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "holds 'notes.txt', which its manifest does not list" in err and "(it changed while this run ran)" \
        in err and "--resume to write them" in err, err
    assert (out / "notes.txt").read_text() == "mine" and (out / "rows.parquet").read_bytes() == before
    assert (tmp_path / ".out.partial" / "run.json").is_file()  # the work kept
    # a file that slips in between the check and the swap: the previous results are kept aside, and said
    monkeypatch.setattr(results, "check_target", lambda *a, **k: None)
    assert main([*argv, "--resume"]) == 0
    err = capsys.readouterr().err
    kept = list(tmp_path.glob(".out.old-*"))
    assert len(kept) == 1 and (kept[0] / "notes.txt").read_text() == "mine" and "kept the previous results" in err
    assert _manifest(out)["parts"]["reused"] == 6 and not (out / "notes.txt").exists()


def test_a_finished_swaps_leftover_is_never_restored_over_a_folder_removed_since(tmp_path, capsys):
    """An old copy whose removal failed had been "restored" as stale results once the user removed the
    folder (docs/faults.md, case 136); a swap cut between its renames is still undone."""
    import shutil

    study, out = _study(tmp_path), tmp_path / "out"
    argv = ["study", str(study), "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    leftover = tmp_path / ".out.old-99999"
    shutil.copytree(out, leftover)
    (leftover / "rows.md").write_text("stale")
    shutil.rmtree(out)
    capsys.readouterr()
    assert main(argv) == 0
    assert "restored" not in capsys.readouterr().err and not leftover.exists()
    assert (out / "rows.md").read_text() != "stale"
    # cut between the two renames: the target moved aside, the finished staging folder beside it
    shutil.copytree(out, tmp_path / ".out.partial")
    out.rename(leftover)
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "restored" in err and "from .out.old-99999 (a run was cut while replacing it)" in err, err
    assert not leftover.exists() and len(_rows(out)) == 22


def test_a_read_only_target_is_refused_and_a_linked_one_is_written_where_it_points(tmp_path, capsys,
                                                                                  monkeypatch):
    from jaxtraj import results

    study = _study(tmp_path)
    real = tmp_path / "scratch" / "out"
    real.parent.mkdir()
    link = tmp_path / "out"
    link.symlink_to(real, target_is_directory=True)
    argv = ["study", str(study), "--out", str(link), "--no-progress"]
    assert main(argv) == 0 and main(argv) == 0  # the second replaces the first, through the link
    assert link.is_symlink() and (real / "rows.parquet").is_file()
    assert not list(tmp_path.glob(".out*")) and not list(real.parent.glob(".out*"))  # no leftover
    capsys.readouterr()
    # a read-only target (as a user without root sees it): its files could not be removed once swapped aside
    access, resolved = os.access, real.resolve()
    monkeypatch.setattr(results.os, "access", lambda p, mode: False if Path(p) == resolved else access(p, mode))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"--out {resolved}: is read-only" in err and "make it writable or choose another --out" in err, err


def test_every_file_is_flushed_before_its_rename(tmp_path, monkeypatch):
    """A table or manifest was renamed into place unflushed: a power cut after the swap could leave it empty
    with the old results already removed (a faults review)."""
    from jaxtraj import tables

    calls = []
    monkeypatch.setattr(tables.os, "fsync", lambda fd: calls.append(("fsync", fd)))
    replace = os.replace
    monkeypatch.setattr(tables.os, "replace", lambda a, b: (calls.append(("replace", b)), replace(a, b)))
    tables.atomic_write_text(tmp_path / "t.md", "x")
    assert [c[0] for c in calls] == ["fsync", "replace"] and (tmp_path / "t.md").read_text() == "x"


def test_a_table_write_on_a_full_disk_names_the_table_and_leaves_no_temporary_file(tmp_path, monkeypatch):
    """A failed write or fsync names no file; the error names the table written, and its cut temporary goes."""
    import errno

    from jaxtraj import tables

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tables.os, "fsync", full)
    with pytest.raises(OSError) as info:
        tables.atomic_write_text(tmp_path / "t.md", "x" * 1000)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(tmp_path / "t.md")
    assert list(tmp_path.iterdir()) == []


def test_a_resumed_split_sweep_gives_no_rate(tmp_path, monkeypatch, capsys):
    # its summary had given rows/s over the seconds of the chunks it ran, the others read back
    toml = tmp_path / "ss.toml"
    toml.write_text('study = "split_sweep"\n[sweep]\nsplit = { start = 0.005, stop = 0.5, num = 600 }\nchunk = 128\n')
    monkeypatch.setenv(parts.FAULT_ENV, "2:INT")
    with pytest.raises(KeyboardInterrupt):
        run_study(str(toml), out=tmp_path / "out", progress=False)
    monkeypatch.delenv(parts.FAULT_ENV)
    _, output = run_study(str(toml), out=tmp_path / "out", progress=False, resume=True)
    assert "resumed: 2 of the 5 chunks read back" in output.summary[0] and "rows/s" not in output.summary[0]
    _, fresh = run_study(str(toml), out=tmp_path / "fresh", progress=False)
    assert "rows/s" in fresh.summary[0]


def test_the_budget_counts_the_copies_a_study_holds(tmp_path, capsys):
    """A split_sweep of 1.5M splits was estimated at 126 MiB and accepted under 150M; its peak resident
    memory grew by 611 MiB (the chunks, the assembled table, the DataFrame, the study's table, the writer's
    Arrow copy, the figure). The table is counted as memory.TABLE_COPIES copies of its values (case 139),
    and the advice is a count that passes."""
    from jaxtraj import memory as M

    toml = tmp_path / "ss.toml"
    body = 'study = "split_sweep"\n[sweep]\nsplit = {{ start = 0.005, stop = 0.5, num = {n} }}\nchunk = 65536\n'
    toml.write_text(body.format(n=1_500_000))
    assert main(["study", str(toml), "--check", "--memory-budget", "150M"]) == 2
    err = capsys.readouterr().err
    need = 1_500_000 * M.TABLE_COPIES * 8 * 6  # the split and the 5 peak columns, 8 copies
    assert f"a table of 1,500,000 rows x 6 columns: needs an estimated {M.format_bytes(need)}" in err, err
    most = int(err.split("the largest that fits is ")[1].split(" rows")[0].replace(",", ""))
    assert 100_000 < most and most * M.TABLE_COPIES * 48 <= 150 * 2**20, most
    toml.write_text(body.format(n=most))
    assert main(["study", str(toml), "--check", "--memory-budget", "150M"]) == 0, capsys.readouterr().err
