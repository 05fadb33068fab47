"""The persistent compilation cache (jaxtraj.compile_cache): where it lives,
that a kept program is reused without tracing and computes what a fresh
compile does, that a repeated CLI call loads everything from it, and the
compile notice."""

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtraj import compile_cache as CC
from jaxtraj import memory

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("value", ["off", "0", "", "none", "OFF", " no "])
def test_the_variable_turns_the_cache_off(monkeypatch, value):
    monkeypatch.setenv(CC.ENV_VAR, value)
    assert CC.folder() is None and CC.enable() is None


def test_where_the_cache_lives(monkeypatch, tmp_path):
    monkeypatch.setenv(CC.ENV_VAR, str(tmp_path / "c"))
    assert CC.folder() == tmp_path / "c"
    assert CC.folder(no_cache=True) is None
    monkeypatch.delenv(CC.ENV_VAR)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert CC.folder() == tmp_path / "xdg" / "jaxtraj" / "xla"


def test_a_folder_that_cannot_be_made_turns_it_off_with_a_note(monkeypatch, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(CC.ENV_VAR, str(blocker / "cache"))
    assert CC.enable() is None
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxtraj: note: compilation cache off:") and len(err.splitlines()) == 1


def test_a_kept_program_is_reused_without_tracing_and_computes_the_same(monkeypatch, tmp_path):
    monkeypatch.setattr(CC, "_ACTIVE", [tmp_path])  # the traced programs' half of the cache, in a fresh folder
    monkeypatch.setattr(CC, "_PROGRAMS", {})
    traces = []

    def make():  # a new function object each time, as a new process would have
        def f(x, p):
            traces.append(1)
            y = jnp.cumsum(jnp.sin(x) * p["scale"])
            return {"y": y, "total": jnp.sum(y)}

        return f

    x = jnp.linspace(0.0, 3.0, 257)
    p = {"scale": jnp.asarray(1.7)}
    name = "test/kept"
    call1, need1 = CC.program(name, make(), x, p)
    out1 = call1(x, p)
    n_traced = len(traces)
    assert n_traced >= 1
    assert CC.program(name, make(), x, p)[0] is call1  # within a process: the same compiled call
    CC._PROGRAMS.clear()  # as a new process: from the folder
    call2, need2 = CC.program(name, make(), x, p)
    out2 = call2(x, p)
    assert len(traces) == n_traced  # loaded: not traced again
    assert need1 == need2 == memory.estimate(make(), x, p)
    ref = jax.jit(make())(x, p)
    for k in ("y", "total"):  # bit for bit what a plain jit computes
        assert np.array_equal(np.asarray(out1[k]), np.asarray(ref[k]))
        assert np.array_equal(np.asarray(out2[k]), np.asarray(ref[k]))
    # other shapes are another program
    call3, _ = CC.program(name, make(), x[:100], p)
    assert len(traces) > n_traced and call3(x[:100], p)["y"].shape == (100,)
    assert len(list((tmp_path / "export").glob("*.bin"))) == 2


def _cli(cache, *argv):
    env = {**os.environ, CC.ENV_VAR: str(cache)}
    r = subprocess.run([sys.executable, "-m", "jaxtraj.cli", *argv], capture_output=True, text=True, cwd=ROOT,
                       timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    return r.stdout


def _entries(folder: Path) -> dict:
    return {p.relative_to(folder): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def test_a_repeated_cli_call_loads_everything_from_the_cache(tmp_path):
    cache = tmp_path / "cache"
    argv = ("optimize", "--duration", "1.5", "--distance", "80", "--starts", "4", "--json")
    first = json.loads(_cli(cache, *argv))
    kept = _entries(cache)
    assert any(p.parts[0] == "export" for p in kept)  # the traced programs
    assert any(p.parts[0] != "export" for p in kept)  # XLA's executables
    second = json.loads(_cli(cache, *argv))
    assert second == first
    assert _entries(cache) == kept  # nothing traced or compiled afresh: no entry added or rewritten
    # --no-cache computes the same and leaves the folder alone
    assert json.loads(_cli(cache, *argv, "--no-cache")) == first
    assert _entries(cache) == kept


def test_the_compile_notice(capsys):
    stream = io.StringIO()
    with CC.CompileNotice(stream, after=0.0, always=True):
        jax.jit(lambda v: jnp.tanh(v) * 3.0 + jnp.arange(11.0))(jnp.ones(11)).block_until_ready()
    lines = stream.getvalue().splitlines()
    assert lines and lines[0].startswith("jaxtraj: compiling ") and lines[0].endswith(" ...")
    assert lines[-1].startswith("jaxtraj: ") and lines[-1].endswith(" s")
    quiet = io.StringIO()  # not a terminal: silent unless asked
    with CC.CompileNotice(quiet, after=0.0):
        jax.jit(lambda v: jnp.cosh(v) - 2.0)(jnp.ones(5)).block_until_ready()
    assert quiet.getvalue() == ""


def test_a_named_sweep_kernel_is_traced_once_per_machine(monkeypatch, tmp_path):
    """A sweep of a kernel with a name (the builder's and tune's) keeps its
    traced chunk program: a new process loads it without tracing, and it
    computes bit for bit what the unnamed kernel's fresh trace does."""
    import pandas as pd

    from jaxtraj import sweep

    monkeypatch.setattr(CC, "_ACTIVE", [tmp_path])
    monkeypatch.setattr(CC, "_PROGRAMS", {})
    monkeypatch.setattr(sweep, "_CACHE", {})
    traces = []

    def make(name="test/sweep"):  # a new function object each time, as a new process would have
        def k(row, fixed):
            traces.append(1)
            y = jnp.cumsum(jnp.sin(row["x"] * jnp.arange(1.0, 9.0)) * fixed["a"])
            return {"y": y[-1], "z": row["x"] ** 2 + fixed["a"]}

        return k if name is None else CC.named(k, name)

    rows, fixed = {"x": np.linspace(0.0, 2.0, 11)}, {"a": 1.5}
    first = sweep.run(make(), rows, fixed, chunk=4, progress=False)  # 3 chunks, the last padded
    n = len(traces)
    assert n >= 1 and len(list((tmp_path / "export").glob("*.bin"))) == 1
    sweep._CACHE.clear()
    CC._PROGRAMS.clear()  # as a new process
    second = sweep.run(make(), rows, fixed, chunk=4, progress=False)
    assert len(traces) == n  # loaded, not traced
    assert second.chunk_bytes == first.chunk_bytes > 0  # the memory estimate is kept with it
    pd.testing.assert_frame_equal(second.table, first.table, check_exact=True)
    plain = sweep.run(make(None), rows, fixed, chunk=4, progress=False)
    assert len(traces) > n  # an unnamed kernel is traced
    pd.testing.assert_frame_equal(plain.table, first.table, check_exact=True)
    # another chunk shape is another program
    sweep.run(make(), rows, fixed, chunk=8, progress=False)
    assert len(list((tmp_path / "export").glob("*.bin"))) == 2


def test_the_builders_kernels_are_named_by_all_they_close_over():
    from jaxtraj import build as B
    from jaxtraj import specs as S

    st = B.static_of(S.make(sensor={"feedback": "ekf"}))
    a = CC.name_of(B.kernel(st, B.Outputs(tracking=True)))
    assert a == f"build.kernel/{st!r}/{B.Outputs(tracking=True)!r}"
    assert a != CC.name_of(B.kernel(st, B.Outputs(tracking=True, poles=True)))
    assert a != CC.name_of(B.kernel(st._replace(n_steps=st.n_steps + 1), B.Outputs(tracking=True)))
    assert CC.name_of(B.seed_kernel(st, ("ekf",))) != CC.name_of(B.seed_kernel(st, ("ekf", "measurement")))


def test_the_search_vs_gradient_kernels_are_named_by_all_they_close_over():
    """Two kernels of one name would be one program: a repeated run would load
    another method's, form's or option's solver."""
    from jaxtraj import optimize as Opt
    from jaxtraj.study import search_vs_gradient as SvG

    opts = Opt.Options((0.1, 0.01, 0.001), 200, 500, 0.3, 0.99, 100)
    variants = [("lbfgs", "symmetric", opts, False), ("adam", "symmetric", opts, False),
                ("search", "symmetric", opts, False), ("lbfgs", "knots", opts, False),
                ("lbfgs", "symmetric", opts._replace(lbfgs_iters=40), False),
                ("lbfgs", "symmetric", opts._replace(steps=(0.1, 0.01)), False), ("lbfgs", "symmetric", opts, True)]
    names = [CC.name_of(SvG._kernel(*v)) for v in variants]
    assert None not in names and len(set(names)) == len(variants), names


def test_mintime_keeps_its_grid_search_traced_and_answers_as_min_duration(monkeypatch, tmp_path):
    """``jaxtraj mintime`` keeps the traced grid search as optimize keeps its
    solvers: a new process (here: an emptied program table) loads it without
    tracing, and the answer is bounds.min_duration's bit for bit."""
    from jaxtraj import answers
    from jaxtraj import bounds as Bd

    monkeypatch.setattr(CC, "_ACTIVE", [tmp_path])
    monkeypatch.setattr(CC, "_PROGRAMS", {})
    traces, search = [], Bd.min_time_grid

    def counted(*a):  # runs only while the program is traced
        traces.append(1)
        return search(*a)

    monkeypatch.setattr(Bd, "min_time_grid", counted)
    case = (120.0, 200.0, 80.0, 2000.0)
    first = answers.mintime(*case)
    kept = _entries(tmp_path)
    assert len(traces) == 1 and any(p.parts[0] == "export" for p in kept)
    monkeypatch.setattr(CC, "_PROGRAMS", {})  # as a new process
    second = answers.mintime(*case)
    assert len(traces) == 1 and _entries(tmp_path) == kept  # loaded, not traced again
    assert second == first
    ref = Bd.min_duration(*case)  # the plain jax.jit path the studies take
    assert {k: first[k] for k in ref._fields} == ref._asdict()


def test_a_damaged_xla_entry_is_replaced_and_entries_are_written_whole(tmp_path, capsys):
    """JAX writes an XLA cache entry in place and never over one that exists: an entry cut short by a kill
    stayed, and every later call warned in two lines, compiled afresh and kept it. The cache JAX makes is
    now one that writes each entry whole (a temporary file renamed) and over a damaged one, saying so."""
    import warnings

    from jax._src import compilation_cache as cc

    assert CC._atomic_xla_entries()  # this JAX has the hook (jax._src), so the cache in use is the mended one
    cache, _ = cc.get_file_cache(str(tmp_path))
    value = cc.compress_executable(b"an executable " * 1000)
    cache.put("jit_probe-0a1b", value)
    entry = tmp_path / "jit_probe-0a1b-cache"
    assert entry.read_bytes() == value and sorted(p.name for p in tmp_path.iterdir()) == [entry.name]
    entry.write_bytes(value[: len(value) // 2])  # cut short, as by a process killed while it wrote
    cache.put("jit_probe-0a1b", value)
    assert entry.read_bytes() == value
    assert capsys.readouterr().err == f"jaxtraj: note: compilation cache: replaced a damaged entry ({entry.name})\n"
    cache.put("jit_probe-0a1b", value)  # a whole entry (another process's) is written over without a word
    assert entry.read_bytes() == value and capsys.readouterr().err == ""

    # end to end, in this process's own cache: the damaged entry of a program is read, compiled afresh and
    # replaced, with the one-line note and without JAX's warning
    if CC.active() is None:
        pytest.skip("the compilation cache is off in this run")  # JAXTRAJ_CACHE_DIR=off

    def cache_probe(x):
        return x * 1.2345678901 + 0.5

    x = jnp.arange(3.0)
    want = np.asarray(jax.jit(cache_probe)(x))
    # this run's entry: the newest (a user's own JAXTRAJ_CACHE_DIR may hold others, of other versions)
    probe = max(CC.active().glob("jit_cache_probe-*-cache"), key=lambda p: p.stat().st_mtime_ns)
    probe.write_bytes(probe.read_bytes()[:40])
    jax.clear_caches()
    with warnings.catch_warnings(record=True) as seen:
        CC._atomic_xla_entries()  # its filter, as the CLI has it (pytest restores the filters of each test)
        np.testing.assert_array_equal(np.asarray(jax.jit(cache_probe)(x)), want)
    assert not [w for w in seen if "persistent compilation cache" in str(w.message)], [str(w.message) for w in seen]
    assert capsys.readouterr().err == f"jaxtraj: note: compilation cache: replaced a damaged entry ({probe.name})\n"
    cc.decompress_executable(probe.read_bytes())  # whole again


def test_a_sensitivity_study_keeps_its_programs_named_by_all_they_close_over(monkeypatch, tmp_path):
    """The sensitivity kind's two kernels (the points, the Jacobian) are kept as the sweep kind's are: run
    again (a new process's state), the study traces nothing and writes the same tables, bit for bit. Every
    value the kernels hold as a constant is in their name, so another base value of a field that is not
    differentiated is another program, not the first one loaded."""
    import pandas as pd

    from jaxtraj import build as B
    from jaxtraj import study as St
    from jaxtraj import sweep
    from jaxtraj.study import sensitivity as Sn

    monkeypatch.setattr(CC, "_ACTIVE", [tmp_path / "cache"])
    monkeypatch.setattr(CC, "_PROGRAMS", {})
    monkeypatch.setattr(sweep, "_CACHE", {})
    traces, made = [], Sn.metric_function

    def counted(*args):
        f = made(*args)

        def g(theta, n_active=None):  # runs only while a program is traced
            traces.append(1)
            return f(theta, n_active)

        return g

    monkeypatch.setattr(Sn, "metric_function", counted)

    def run(duration, tag):
        p = tmp_path / f"{tag}.toml"
        p.write_text('study = "sensitivity"\nwrt = ["move.distance"]\nmetrics = ["peaks.peak_acceleration"]\n'
                     f'[at]\n"move.duration" = {duration}\n')
        sweep._CACHE.clear()
        CC._PROGRAMS.clear()  # as a new process
        return St.run_study(str(p), out=tmp_path / tag, progress=False)[1].tables["sensitivity"][0]

    first = run(2.0, "a")
    n = len(traces)
    assert n >= 2 and len(list((tmp_path / "cache" / "export").glob("*.bin"))) == 2
    pd.testing.assert_frame_equal(run(2.0, "b"), first, check_exact=True)
    assert len(traces) == n  # loaded, not traced
    other = run(1.0, "c")  # the duration is a constant of the program: traced afresh, its own values
    assert len(traces) > n and len(list((tmp_path / "cache" / "export").glob("*.bin"))) == 4
    acc = other.set_index(["metric", "parameter"])
    assert acc.loc[("peaks.peak_acceleration", "move.distance"), "value"] == \
        pytest.approx(4 * first.set_index(["metric", "parameter"]).loc[
            ("peaks.peak_acceleration", "move.distance"), "value"], rel=1e-12)  # a ~ D / T^2
    # the name, field by field: any value, the static options, the metrics, parameters, seeds and masking
    st = B.static_of(Sn.SF.specs_of(St.load_study(str(tmp_path / "a.toml"))[1]))
    fixed = {"move.duration": jnp.asarray(2.0), "seeds.first": jnp.asarray(0, jnp.int32)}
    args = (st, ["peaks.peak_acceleration"], ["move.distance"], fixed, np.arange(3), False)
    base = Sn._program_name(*args)
    variants = [(st._replace(n_steps=st.n_steps + 1), *args[1:]),
                (st, ["peaks.peak_jerk"], *args[2:]), (st, args[1], ["move.split"], *args[3:]),
                (*args[:3], {**fixed, "move.duration": jnp.asarray(2.0 + 2 ** -40)}, *args[4:]),
                (*args[:3], {**fixed, "move.duration": jnp.asarray(2.0, jnp.float32)}, *args[4:]),
                (*args[:3], {**fixed, "seeds.first": jnp.asarray(1, jnp.int32)}, *args[4:]),
                (*args[:4], np.arange(1, 4), False), (*args[:5], True)]
    names = {Sn._program_name(*v) for v in variants}
    assert base not in names and len(names) == len(variants)


def test_the_paper_comparisons_grids_are_computed_once_per_process(monkeypatch):
    """The comparison's root searches ask for the same 32 refined grids at every run on the paper's case: a
    grid already computed in this process is not computed again, and another cap, cruise or x64 setting
    is another grid."""
    from types import SimpleNamespace

    from jaxtraj import answers
    from jaxtraj.study import paper_comparison as PC

    PC._best_at.cache_clear()
    calls = []

    def grid(prob, velocity=False):
        calls.append((float(prob.vmax), velocity))
        return SimpleNamespace(value=100.0 + len(calls), x=np.array([0.25, 0.5]))

    monkeypatch.setattr(answers, "grid_optimum", grid)
    try:
        a = PC.best_at(2.0, 120.0, vmax=80.0)
        assert PC.best_at(2.0, 120.0, vmax=80.0) == a == (101.0, 0.25, 0.5) and len(calls) == 1
        # arrays and NumPy scalars are the same grid (make_problem casts them alike), not unhashable
        assert PC.best_at(jnp.asarray(2.0), np.float64(120.0), vmax=np.array(80.0)) == a and len(calls) == 1
        assert PC.best_at(2.0, 120.0, vmax=81.0)[0] == 102.0 and calls[-1] == (81.0, True)
        assert PC.best_at(2.0, 120.0, min_cruise=0.5)[0] == 103.0 and calls[-1][1] is False
        jax.config.update("jax_enable_x64", False)
        assert PC.best_at(2.0, 120.0, vmax=80.0)[0] == 104.0 and len(calls) == 4
    finally:
        jax.config.update("jax_enable_x64", True)
        PC._best_at.cache_clear()  # the fake's values are not kept for later tests
