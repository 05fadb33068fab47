"""The command line and the study runner end to end: output, one-line errors
with exit status 2, results folders that are never lost by accident."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxtraj import cli

ROOT = Path(__file__).resolve().parents[1]


def _main(capsys, *argv):
    rc = cli.main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


LEGACY = ROOT / "tests" / "data" / "legacy_quick"


def _same_as_legacy(out: Path, study: str, tables: tuple, rel: float = 1e-9, changed: tuple = ()) -> None:
    """The quick form's tables equal those the code before the spec layer wrote
    (tests/data/legacy_quick/, made by the commit before the builder), column by column:
    numbers to ``rel`` relative to the entry or to the column's largest entry (and NaN
    where NaN), everything else exactly."""
    for name in tables:
        old = pd.read_parquet(LEGACY / f"{study}__{name}.parquet")
        new = pd.read_parquet(out / f"{name}.parquet")
        if "stable" in old and "status" in old:  # since then, a loop unstable by its poles is flagged (status 4)
            old = old.assign(status=old["status"].where(old["stable"] | (old["status"] != 0), 4))
        for c in [c for c in old.columns if c.endswith("settling_time") and c in new.columns]:
            # since then, a loop still outside the band at its last sample has settling_time inf; the
            # legacy value there was the window's length, the column's largest (no loop settles later)
            a, unsettled = old[c].to_numpy(float), np.isinf(new[c].to_numpy(float))
            assert (a[unsettled] == np.nanmax(a)).all(), (study, name, c)
            old = old.assign(**{c: np.where(unsettled, np.inf, a)})
        # columns may be added since; ``changed`` ones changed meaning on purpose (see the caller)
        assert [c for c in new.columns if c in old.columns] == list(old.columns) and len(new) == len(old), (study, name)
        for c in old.columns:
            if c in changed:
                continue
            a, b = old[c].to_numpy(), new[c].to_numpy()
            if a.dtype.kind in "fiub":
                a, b = a.astype(float), b.astype(float)
                assert np.array_equal(np.isnan(a), np.isnan(b)), (study, name, c)
                m = np.isfinite(a)
                assert np.array_equal(a[~m & ~np.isnan(a)], b[~m & ~np.isnan(b)]), (study, name, c)
                # relative to the entry, or to the column's scale for signed entries near 0 (final errors)
                scale = float(np.abs(a[m]).max()) if m.any() else 0.0
                # an interval's bounds: the legacy Student-t quantile beyond 10 dof was a series good to
                # 1e-5 relative (4.8e-7 at the quick forms' 15 dof); it is scipy's now (montecarlo.t_quantile_975)
                tol = max(rel, 1e-5) if c.endswith(("ci_lo", "ci_hi")) else rel
                np.testing.assert_allclose(b[m], a[m], rtol=tol, atol=tol * scale, err_msg=f"{study}/{name}.{c}")
            else:
                assert (a == b).all(), (study, name, c)


def _proc(*argv, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "jaxtraj.cli", *argv], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def test_a_ctrl_c_while_the_cli_loads_is_one_line_and_130(monkeypatch, capsys):
    """The console script (`jaxtraj.console`) guards the CLI's import and its parser's
    build, before `cli.main` installs its handlers: a Ctrl-C there had printed Python's
    traceback. Cut here inside the import of jaxtraj.cli (a fresh process) and inside
    the parser's build."""
    code = ("import sys\n"
            "class Cut:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'jaxtraj.cli':\n"
            "            raise KeyboardInterrupt\n"
            "sys.meta_path.insert(0, Cut())\n"
            "from jaxtraj import console\n"
            "sys.exit(console.main())\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert (r.returncode, r.stdout, r.stderr) == (130, "", "jaxtraj: interrupted\n"), r.stderr
    from jaxtraj import console

    def cut():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", cut)
    # in this process: its status returned (an interrupted command's process ends at once: console.finish,
    # checked in a subprocess by test_a_signal_while_xla_compiles_ends_the_process_with_its_status_not_a_crash)
    monkeypatch.setattr(console, "finish", lambda rc: rc)
    assert console.main() == 130 and capsys.readouterr().err == "jaxtraj: interrupted\n"
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"jaxtraj": "jaxtraj.console:main"}


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith("jaxtraj ")
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    helptext = capsys.readouterr().out
    for cmd in ("profile", "optimize", "mintime", "simulate", "study", "list", "bench"):
        assert cmd in helptext


def test_every_subcommand_prints_its_help(capsys):
    # argparse %-formats every help string: a bare "%" in one crashes that subcommand's --help
    import argparse

    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert {"profile", "optimize", "mintime", "simulate", "tune", "study", "list", "bench"} <= set(sub.choices)
    for name in sub.choices:
        with pytest.raises(SystemExit) as e:
            cli.main([name, "--help"])
        assert e.value.code == 0, name
        out = capsys.readouterr().out
        assert out.startswith(f"usage: jaxtraj {name}"), (name, out[:80])
        if name == "study":
            assert "(default 50% of the available memory" in " ".join(out.split())


def test_profile_json_paper_case(capsys):
    rc, out, _ = _main(capsys, "profile", "--duration", "2", "--distance", "120", "--split", "0.21", "--json")
    assert rc == 0
    d = json.loads(out)
    for key in ("peak_velocity", "peak_acceleration", "peak_jerk", "cruise_velocity", "knots"):
        assert key in d
    assert d["peak_acceleration"] == pytest.approx(1.5 * 120 / (4 * 0.21 * 0.79), rel=1e-12)
    assert d["cruise_velocity"] == pytest.approx(120 / (2 * 0.79), rel=1e-12)
    assert d["knots"]["t1"] == pytest.approx(0.42) and d["knots"]["t2"] == pytest.approx(1.58)


def test_profile_knots_form_and_families(capsys):
    rc, out, _ = _main(capsys, "profile", "--knots", "0.42", "15.95", "1.58", "104.05", "--json")
    d = json.loads(out)
    assert rc == 0 and d["cruise_velocity"] == pytest.approx((104.05 - 15.95) / 1.16, rel=1e-12)
    rc, out, _ = _main(capsys, "profile", "--family", "cubic", "--json")
    d = json.loads(out)
    assert d["peak_jerk"] is None and d["cruise_velocity"] is None  # impulsive jerk, no cruise
    assert d["peak_acceleration"] == pytest.approx(180.0)
    rc, out, _ = _main(capsys, "profile", "--split", "0.3")
    assert rc == 0 and "peak acceleration" in out and "cruise velocity" in out


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["profile", "--split", "0.7"], "split = 0.7: must be a finite number in (0, 0.5]"),
        (["profile", "--duration", "0"], "--duration = 0.0: must be a finite number > 0"),
        (["profile", "--duration", "nan"], "duration = nan"),
        (["profile", "--distance", "inf"], "distance = inf"),
        (["profile", "--knots", "1.5", "10", "1.0", "100"], "error: --knots T1 = 1.5, --knots T2 = 1: knots must"),
        (["profile", "--knots", "0.42", "-1", "1.58", "104.05"], "error: --knots P1 = -1: knots must satisfy"),
        (["profile", "--split", "abc"], "invalid float value: 'abc'"),
        (["profile", "--knots", "0.42", "15.95", "1.58", "104.05", "--shape", "0.6"],
         "--shape = 0.6: the knots set the ramps"),
        (["study", "nope"], "study = 'nope': no studies/nope.toml"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        # checked before gRPC sees it: 'localhost:abc' crashed the process, port 0 or no host hung
        *[(["study", "paper", "--quick", "--coordinator", addr, "--num-processes", "1", "--process-id", "0"],
           f"--coordinator = {addr!r}: must be host:port, a host name or address and a port in [1, 65535]")
          for addr in ("localhost:abc", ":", "localhost:0", "localhost:99999", ":8476", "localhost")],
    ],
)
def test_bad_input_one_line_exit_2_no_traceback(argv, needle, capsys):
    _refused(capsys, argv, needle)


def _refused(capsys, argv, needle):
    """In this process (a fresh one per case costs 2 s of importing JAX;
    test_the_console_script_refuses_in_one_line checks the console script)."""
    try:
        rc = cli.main(list(argv))
    except SystemExit as exc:  # argparse's own refusals (an invalid choice or float)
        rc = exc.code
    r = capsys.readouterr()
    assert rc == 2, r.err
    assert needle in r.err and "Traceback" not in r.err, r.err
    assert len(r.err.strip().splitlines()) == 1, r.err
    assert r.out == ""


@pytest.mark.parametrize("argv,needle", [
    (["profile", "--split", "abc"], "invalid float value: 'abc'"),
    (["simulate", "--dt", "-1e-3"], "--dt = -0.001: must be a finite number > 0"),
    (["mintime", "--amax", "-3"], "error: --amax = -3"),
])
def test_the_console_script_refuses_in_one_line(argv, needle):
    r = _proc(*argv)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and r.stdout == ""


def test_list(capsys):
    rc, out, _ = _main(capsys, "list")
    assert rc == 0 and "split_sweep" in out


def test_list_shows_a_broken_study_file_beside_the_others(tmp_path, capsys, monkeypatch):
    """One malformed file in ./studies/ is listed as not valid, and the others still are
    (it had made `jaxtraj list` fail with nothing listed)."""
    (tmp_path / "studies").mkdir()
    (tmp_path / "studies" / "broken.toml").write_text('study = "sweep\n')
    (tmp_path / "studies" / "nope.toml").write_text('study = "nope"\ntitle = "mine"\n')
    (tmp_path / "studies" / "listed.toml").write_text('study = ["sweep"]\n')  # not a name: it had crashed
    (tmp_path / "studies" / "untitled.toml").write_text('study = "split_sweep"\n')  # described by its kind
    monkeypatch.chdir(tmp_path)
    rc, out, _ = _main(capsys, "list")
    lines = {ln.split()[0]: ln for ln in out.splitlines()}
    assert rc == 0 and "split_sweep" in lines and "paper" in lines
    from jaxtraj.study import STUDIES

    assert f"./studies  {STUDIES['split_sweep'].description}  [studies/untitled.toml]" in lines["untitled"]
    assert "(not a valid study file: not valid TOML" in lines["broken"]
    assert "(not a valid study file: study = 'nope' is not a study kind)" in lines["nope"]
    assert "(not a valid study file: study = ['sweep'] is not a study kind)" in lines["listed"]


def test_the_built_in_kinds_are_the_modules_of_their_names():
    """`jaxtraj list` knows the built-in kinds without importing them (and JAX): each is
    registered by the module ``jaxtraj.study.<kind>``, and no other module of the package
    registers one."""
    from jaxtraj import catalog
    from jaxtraj.study import STUDIES

    import pkgutil

    import jaxtraj.study

    ours = {k for k, st in STUDIES.items() if st.run.__module__.startswith("jaxtraj.")}
    assert ours == set(catalog.BUILTIN_KINDS)
    # a new kind's module left out of BUILTIN_KINDS would not be registered at all: every module of the
    # package is a kind, or one of the helpers that register none
    helpers = {"base", "paper_comparison", "specfile"}
    assert {m.name for m in pkgutil.iter_modules(jaxtraj.study.__path__)} - helpers == ours
    assert all(STUDIES[k].run.__module__ == f"jaxtraj.study.{k}" for k in ours), \
        {k: STUDIES[k].run.__module__ for k in ours}


def _small_study(tmp_path, num=40, name="mini.toml"):
    p = tmp_path / name
    p.write_text(
        'study = "split_sweep"\n[move]\nduration = 2.0\ndistance = 120.0\n'
        f"[sweep]\nsplit = {{ start = 0.01, stop = 0.5, num = {num} }}\nchunk = 16\n"
        "[figure]\nsamples = 51\n"
    )
    return p


def test_study_writes_tables_figures_manifest(tmp_path, capsys):
    out = tmp_path / "res"
    rc, text, _ = _main(capsys, "study", str(_small_study(tmp_path)), "--out", str(out), "--no-progress")
    assert rc == 0 and "paper 270" in text
    names = {p.name for p in out.iterdir()}
    for stem in ("peaks_vs_split", "paper_comparison", "families"):
        assert {f"{stem}.csv", f"{stem}.parquet", f"{stem}.md"} <= names
    assert {"peaks_vs_split.png", "fig4_profile_w0.21.png", "families.png", "manifest.json"} <= names
    m = json.loads((out / "manifest.json").read_text())
    for key in ("config", "config_hash", "jaxtraj", "git", "jax", "backend", "devices", "precision", "timings_s"):
        assert key in m
    assert m["precision"] == {"requested": "float64", "jax_enable_x64": True}
    assert m["timings_s"]["compile"] > 0 and m["timings_s"]["run"] >= 0
    # what a reader needs to make the same numbers again: the command, every version that shapes a
    # number, the machine, and the flags that change the random draws
    assert m["command"] == f"jaxtraj study {_small_study(tmp_path)} --out {out} --no-progress"
    assert set(m["versions"]) == {"optax", "scipy", "pandas", "pyarrow", "matplotlib"}
    assert all(m["versions"].values()) and m["cpu"] and "xla_flags" in m
    assert m["prng"] == {"default_prng_impl": "threefry2x32", "jax_threefry_partitionable": True}
    df = pd.read_parquet(out / "peaks_vs_split.parquet")
    assert len(df) == 40 and (df["status"] == 0).all()
    pc = pd.read_csv(out / "paper_comparison.csv")
    assert pc["paper"][0] == 270 and pc["jaxtraj"][0] == pytest.approx(271.2477, abs=1e-3)
    assert not list(tmp_path.glob(".res.*")), "staging folders left behind"


def test_the_manifests_cpu_tells_two_generations_of_one_name_apart(tmp_path):
    """Two hosts both named "AMD EPYC" (a Zen 4 and a Zen 5 virtual machine) gave a committed study
    other last bits: the manifest names the family, the model and the widest vector extension too."""
    from jaxtraj import results as R

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n"
                    "flags\t\t: fpu sse4_2 avx avx2 avx512f\n\nprocessor\t: 1\ncpu family\t: 99\n")
    assert R._cpu_model(info) == "AMD EPYC (family 26, model 2, avx512f)"
    info.write_text("processor\t: 0\nmodel name\t: Some CPU\n")
    assert R._cpu_model(info) == "Some CPU"


def test_results_of_another_config_are_refused_and_kept(tmp_path, capsys):
    out = tmp_path / "res"
    assert _main(capsys, "study", str(_small_study(tmp_path)), "--out", str(out), "--no-progress")[0] == 0
    before = (out / "peaks_vs_split.csv").read_bytes()
    # the same config may regenerate its own folder
    assert _main(capsys, "study", str(_small_study(tmp_path)), "--out", str(out), "--no-progress")[0] == 0
    other = _small_study(tmp_path, num=41, name="other.toml")
    rc, _, err = _main(capsys, "study", str(other), "--out", str(out), "--no-progress")
    assert rc == 2 and "holds results of another configuration" in err
    assert (out / "peaks_vs_split.csv").read_bytes() == before
    rc, _, _ = _main(capsys, "study", str(other), "--out", str(out), "--no-progress", "--force")
    assert rc == 0 and len(pd.read_csv(out / "peaks_vs_split.csv")) == 41
    # a folder of foreign files is refused too
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    rc, _, err = _main(capsys, "study", str(other), "--out", str(foreign), "--no-progress")
    assert rc == 2 and "files without a jaxtraj manifest" in err
    assert (foreign / "notes.txt").read_text() == "mine"


def test_bad_config_fails_before_compiling(tmp_path, capsys, monkeypatch):
    p = tmp_path / "bad.toml"
    p.write_text('study = "split_sweep"\n[sweep]\nsplit = { start = 0.01, stop = 0.9, num = 4 }\n')
    import jaxtraj.sweep

    def boom(*a, **k):
        raise AssertionError("traced a kernel despite a bad config")

    monkeypatch.setattr(jaxtraj.sweep, "_entry", boom)
    rc, _, err = _main(capsys, "study", str(p), "--out", str(tmp_path / "x"))
    assert rc == 2 and "sweep.split.stop = 0.9" in err
    assert not (tmp_path / "x").exists()


def test_shipped_study_quick_form_runs(shipped_quick):
    # interrupted after its first part and resumed: the tables equal the legacy ones all the same
    rc, text, _, out = shipped_quick("split_sweep")
    assert rc == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["quick"] is True and m["counts"]["rows"] == 500
    _same_as_legacy(out, "split_sweep", ("peaks_vs_split",))


def test_bench_keeps_an_earlier_report_unless_forced(tmp_path, capsys):
    earlier = json.dumps({"rows": [], "environment": {}})
    (tmp_path / "peaks.json").write_text(earlier)
    (tmp_path / "README.md").write_text("notes")
    rc, out, err = _main(capsys, "bench", "peaks", "--n", "2000", "--out", str(tmp_path))
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "earlier bench peaks report (peaks.json); add --force" in err
    # a file of the same name that no benchmark wrote is never replaced
    (tmp_path / "peaks.json").write_text("[1, 2]")
    rc, out, err = _main(capsys, "bench", "peaks", "--n", "2000", "--out", str(tmp_path), "--force")
    assert rc == 2 and "no jaxtraj benchmark wrote" in err and "not even with --force" in err
    assert (tmp_path / "peaks.json").read_text() == "[1, 2]"
    rc, out, err = _main(capsys, "bench", "peaks", "--out", ".")
    assert rc == 2 and "is the current folder" in err
    # nor is a study's folder written into (its next `study --force` would refuse the extra files)
    study = tmp_path / "study"
    study.mkdir()
    (study / "manifest.json").write_text("{}")
    rc, out, err = _main(capsys, "bench", "peaks", "--n", "2000", "--out", str(study), "--force")
    assert rc == 2 and "holds a study's results (manifest.json)" in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in study.iterdir()) == ["manifest.json"]
    # a folder that cannot be made is refused before the benchmark runs (it had run in full, then failed)
    (tmp_path / "afile").write_text("x")
    rc, out, err = _main(capsys, "bench", "peaks", "--n", "2000", "--out", str(tmp_path / "afile" / "x"))
    assert rc == 2 and out == "" and "afile/x: cannot create it (Not a directory)" in err, (out, err)


def test_bench_small(tmp_path, capsys):
    (tmp_path / "peaks.json").write_text(json.dumps({"environment": {}}))  # an earlier report: --force replaces it
    (tmp_path / "README.md").write_text("notes")
    rc, text, _ = _main(capsys, "bench", "peaks", "--n", "2000", "--repeats", "2", "--loop-n", "50",
                        "--out", str(tmp_path), "--force")
    assert rc == 0 and "evaluations/s" in text
    assert (tmp_path / "README.md").read_text() == "notes"  # the folder's other files are left alone
    r = json.loads((tmp_path / "peaks.json").read_text())
    assert r["environment"]["versions"]["optax"]
    # the baselines compute the same numbers
    assert r["max_relative_difference"]["numpy_vectorised"] < 1e-10
    assert r["max_relative_difference"]["python_loop"] < 1e-8
    assert r["evaluations_per_s"]["jax"] > 0
    # the report names the command that made it, with its flags
    assert "Command: `jaxtraj bench peaks --n 2000 --repeats 2 --loop-n 50`" in (tmp_path / "peaks.md").read_text()


@pytest.mark.slow
def test_optimize_json(capsys):
    # 4 starts, as the suite's other `optimize` calls of the search (the plan-file tests): one program for all
    rc, out, _ = _main(capsys, "optimize", "--duration", "2", "--distance", "120", "--starts", "4", "--json")
    assert rc == 0
    d = json.loads(out)
    for key in ("peak_acceleration", "knots", "split", "evaluations", "method"):
        assert key in d
    assert d["method"] == "search" and d["status"] == "ok"
    assert d["peak_acceleration"] == pytest.approx(172.8, rel=1e-3)
    assert d["split"] == pytest.approx(0.5, abs=1e-3) and d["warnings"] == []
    # how the starts ended: the search converges on this move long before its 200 sweeps
    assert (d["converged_starts"], d["capped_starts"], d["nonfinite_starts"], d["iteration_cap"]) == (4, 0, 0, 200), d
    rc, out, _ = _main(capsys, "optimize", "--method", "grid", "--vmax", "80", "--json")
    d = json.loads(out)
    assert rc == 0 and d["peak_velocity"] <= 80.0 * (1 + 1e-12)
    assert d["starts"] == 1 and d["iteration_cap"] is None and d["converged_starts"] is d["capped_starts"] is None
    # the text: the grid has no starts to count; the search's starts say how they ended
    rc, out, _ = _main(capsys, "optimize", "--method", "grid", "--vmax", "80")
    assert rc == 0 and out.splitlines()[-1] == f"  {d['evaluations']} objective evaluations", out
    rc, out, _ = _main(capsys, "optimize", "--duration", "2", "--distance", "120", "--starts", "4")
    assert rc == 0 and out.splitlines()[-1].endswith("per start); 4 converged, 0 at the 200-sweep cap"), out


@pytest.mark.parametrize(
    "argv,needle",
    [
        # the kernels' errors name the flag (--vmax), not the parameter (vmax)
        (["optimize", "--vmax", "50"], "error: --vmax = 50: the velocity cap cannot be met"),
        (["optimize", "--min-cruise", "2"], "error: --min-cruise = 2: must be a finite number in [0, 1.96]"),
        (["optimize", "--distance", "0"], "error: --distance = 0: a zero move has nothing to optimise"),
        (["optimize", "--steps", "0.1", "0"], "error: --steps[1] = 0: must be a finite step length"),
        (["optimize", "--steps", "0.1", "1e-300"], "error: --steps[1] = 1e-300: below float64's resolution"),
        (["optimize", "--starts", "0"], "--starts = 0: must be an integer in [1, 2**31 - 1]"),
        (["optimize", "--method", "grid", "--form", "knots"], "the grid covers the symmetric form only"),
        (["mintime", "--amax", "-3"], "error: --amax = -3"),
        (["optimize", "--method", "gradient", "--steps", "0.1"],
         "--steps = 0.1: the subsection search's step lengths, not used by --method gradient"),
        (["optimize", "--method", "grid", "--seed", "3"], "--seed = 3: the grid has no random starts"),
    ],
)
def test_optimize_bad_input_exit_2(argv, needle, capsys):
    _refused(capsys, argv, needle)


def test_mintime_json(capsys):
    rc, out, _ = _main(capsys, "mintime", "--distance", "120", "--amax", "200", "--json")
    d = json.loads(out)
    assert rc == 0 and d["peak_acceleration"] == pytest.approx(200.0, rel=1e-9) and d["peak_acceleration"] <= 200.0
    assert d["bang_bang_duration"] < d["scurve_duration_same_peak_jerk"] < d["duration"] and d["warnings"] == []
    # a tight velocity cap: the shortest move found sits on the search box's least split, said as such
    # (120.96 s against a bang-bang bound of 120.005 s: shorter ramps would be shorter)
    rc, out, _ = _main(capsys, "mintime", "--distance", "120", "--amax", "200", "--vmax", "1", "--json")
    d = json.loads(out)
    assert rc == 0 and d["split"] == pytest.approx(0.01) and len(d["warnings"]) == 1, d
    assert "the least split searched (0.01" in d["warnings"][0] and d["duration"] > d["bang_bang_duration"]


@pytest.mark.slow
def test_search_vs_gradient_quick_study(tmp_path, interrupted_then_resumed):
    rc, text, _ = interrupted_then_resumed("study", "search_vs_gradient", "--quick", "--out", str(tmp_path / "s"),
                                           "--no-progress")
    assert rc == 0
    out = tmp_path / "s"
    for stem in ("by_move", "by_method", "timings", "paper_comparison", "bounds", "paper_case_runs"):
        assert (out / f"{stem}.parquet").is_file()
    for fig in ("landscape.png", "convergence.png", "fig4_fig5_optimum.png"):
        assert (out / fig).is_file()
    bm = pd.read_parquet(out / "by_move.parquet")
    sym = bm[(bm["form"] == "symmetric") & (bm["instance"] == "paper")]
    assert set(sym["method"]) == {"search", "adam", "lbfgs"}
    assert (sym["gap_to_grid_pct"] < 0.1).all()
    assert (bm["worse_than_start"] == 0).all()
    pc = pd.read_csv(out / "paper_comparison.csv")
    assert pc["jaxtraj"][0] == pytest.approx(271.2477, abs=1e-3)


def test_simulate_json(capsys):
    rc, out, _ = _main(capsys, "simulate", "--split", "0.21", "--kp", "50", "--ki", "200", "--kd", "0.2", "--json")
    d = json.loads(out)
    assert rc == 0
    for key in ("rms_error", "max_error", "final_error", "peak_control", "status"):
        assert key in d
    assert d["status"] == "ok" and d["stable"] and 0 < d["rms_error"] < d["max_error"] < 1.0
    rc, out, _ = _main(capsys, "simulate", "--form", "positional", "--u-limit", "36", "--antiwindup", "clamp",
                       "--json")
    d = json.loads(out)
    assert rc == 0 and d["peak_control"] <= 36.0 and d["saturated_share"] > 0
    rc, out, _ = _main(capsys, "simulate", "--kp", "5e4", "--ki", "0", "--kd", "0", "--json")
    d = json.loads(out)
    assert d["status"] == "diverged" and not d["stable"] and d["rms_error"] is None and not d["settled"]
    # a model that is not finite: no spectral radius, null and never NaN (which is not JSON)
    rc, out, _ = _main(capsys, "simulate", "--inertia-scale", "1e-300", "--json")
    d = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert rc == 0 and d["status"] == "nonfinite" and d["spectral_radius"] is None and not d["stable"]


def test_an_unstable_loop_without_crossovers_has_no_margins_not_inf(capsys):
    """At dt = 0.1 s the default loop is unstable (spectral radius 9.17) with |L| > 1 at every frequency:
    no gain crossover, which for a stable loop is an infinite margin, here none. The text and the figures'
    titles had said "gain margin inf, phase margin inf" beside the spectral radius. Its one phase
    crossover is at Nyquist (L(-1) = -3.38): a lower gain margin, 0.296, below which the loop is stable."""
    from jaxtraj import plots

    rc, out, _ = _main(capsys, "simulate", "--dt", "0.1")
    line = out.splitlines()[1]
    assert rc == 0 and "(unstable)" in line and "inf" not in line, line
    assert "gain margin 0.296, phase margin none (no gain crossover)" in line, line
    assert plots._margin_text(np.inf, np.inf) == "gain margin inf (no phase crossover), phase margin inf (no gain crossover)"
    assert plots._margin_text(1.00295, 0.41).startswith("gain margin 1.003 (0.03 dB)")  # had been "1 (0.0 dB)"
    assert plots._margin_text(np.inf, 30.0, stable=False) == \
        "gain margin none (no phase crossover), phase margin 30.0 deg; the closed loop is unstable"


def test_simulate_says_when_the_loop_has_not_settled(capsys):
    # the defaults end 0.042 mm off, outside the 0.01 mm band: no settling time (it had printed the
    # window's 0.5 s); a window of 1 s shows the real one
    rc, out, _ = _main(capsys, "simulate", "--json")
    d = json.loads(out)
    assert rc == 0 and d["status"] == "ok" and abs(d["final_error"]) > d["settle_band"] == 0.01
    assert d["settling_time"] is None and not d["settled"]
    rc, out, _ = _main(capsys, "simulate")
    assert "settling time      none: outside the +-0.01 mm band at the end of the 0.5 s after the move" in out
    rc, out, _ = _main(capsys, "simulate", "--settle", "1", "--json")
    d = json.loads(out)
    assert d["settled"] and 0.5 < d["settling_time"] < 1.0


@pytest.mark.parametrize("argv,needle", [
    (["simulate", "--dt", "3"], "--dt = 3: must be below --duration (2 s)"),
    (["simulate", "--dt", "0"], "--dt = 0.0: must be a finite number > 0"),
    (["simulate", "--dt", "-1e-3"], "--dt = -0.001: must be a finite number > 0"),
    (["simulate", "--kp", "nan"], "--kp = nan: must be a finite number >= 0"),
    (["simulate", "--u-limit", "-1"], "--u-limit = -1.0: must be a finite number >= 0"),
    (["simulate", "--split", "0.6"], "--split = 0.6: must be a finite number in (0, 0.5]"),
    (["simulate", "--antiwindup", "clamp"], "--antiwindup = 'clamp': needs a voltage limit (--u-limit > 0)"),
    (["simulate", "--feedback", "ekf", "--noise", "0.1"], "--noise = 0.1: has no effect without --feedback encoder"),
    (["simulate", "--range-std", "0.1"], "--range-std = 0.1: has no effect without --feedback"),
    (["simulate", "--load-step", "1", "--load-step-time", "9"],
     "--load-step-time = 9: after the last sample, at 2.499 s"),
    (["simulate", "--plan", "nope.json"], "--plan = 'nope.json': no such file"),
    # no flag without an effect in the combination given
    (["simulate", "--load-step-time", "1"], "--load-step-time = 1.0: has no effect without a nonzero --load-step"),
    (["simulate", "--family", "cubic", "--split", "0.3"], "--split = 0.3: has no effect on the cubic family"),
    (["simulate", "--family", "cubic", "--shape", "0.6"], "--shape = 0.6: has no effect on the cubic family"),
    (["simulate", "--plan", "optimum", "--split", "0.3"], "--split = 0.3: --plan = 'optimum' sets the split and shape"),
    # the derivative term's filter and input act on the kd term only (they had given the run of --kd 0 itself)
    (["simulate", "--kd", "0", "--tf", "0.01"], "--tf = 0.01: has no effect without a nonzero --kd"),
    (["simulate", "--kd", "0", "--derivative", "measurement"],
     "--derivative = measurement: has no effect without a nonzero --kd"),
    (["tune", "--tune", "kp", "--kd", "0", "--tf", "0.01"], "--tf = 0.01: has no effect without a nonzero --kd"),
    # the robust variants set the field: a base value given beside them had been dropped without a word
    (["tune", "--robust", "inertia=0.7,1", "--inertia-scale", "5"],
     "--inertia-scale = 5.0: has no effect with --robust inertia=0.7,1 (each variant sets --inertia-scale)"),
    (["tune", "--robust", "friction=1,2", "--friction-scale", "0.5"], "--friction-scale = 0.5: has no effect with"),
    (["tune", "--tune", "kp,tf", "--kd", "0"], "--tune = kp,tf: tf is the derivative term's filter; it has no effect "
                                               "with --kd 0 (tune kd too"),
])
def test_simulate_bad_input_exit_2(argv, needle, capsys):
    _refused(capsys, argv, needle)


def test_optimize_warns_of_a_knots_optimum_that_is_no_symmetric_move(capsys):
    """A knots-form optimum whose stages are not mirror images has a split and
    shape of its first stage only (the docs give the symmetric form's (0, 0.5]
    and (0, 1]; L-BFGS on this move with --vmax 100 gave 0.997 and 521): said
    in `warnings` and in the text, exactly where the plan reader would refuse it."""
    from jaxtraj import specs as S

    assert S.knots_mirrored(0.5, 10.0, 1.5, 110.0, 2.0, 120.0) and not S.knots_mirrored(0.5, 10.0, 1.4, 110.0, 2.0, 120.0)
    # 4 starts, as the suite's other calls of the search (one program per form)
    rc, out, _ = _main(capsys, "optimize", "--form", "knots", "--starts", "4", "--distance", "60", "--vmax", "100",
                       "--json")
    d = json.loads(out)
    k = d["knots"]
    assert rc == 0 and not S.knots_mirrored(k["t1"], k["p1"], k["t2"], k["p2"], 2.0, 60.0), k
    assert len(d["warnings"]) == 1 and "stages are not mirror images" in d["warnings"][0], d
    rc, out, _ = _main(capsys, "optimize", "--form", "knots", "--starts", "4", "--distance", "60", "--vmax", "100")
    assert rc == 0 and "  warning: the knots-form optimum's stages are not mirror images" in out, out


def test_a_knots_optimum_heading_for_a_zero_cruise_says_the_form_cannot_reach_it():
    """The uncapped optimum has no cruise (split 0.5), which the knots form cannot
    express (its cruise velocity is (p2 - p1) / (t2 - t1)): `optimize --form knots`
    with L-BFGS on the default move ended at t1 = 0.999986, t2 = 0.999988 s, and
    had warned only that its stages were not mirror images."""
    from jaxtraj import answers

    near = {"t1": 0.999986, "p1": 59.9984, "t2": 0.999988, "p2": 59.9986, "split": 0.499993, "shape": 0.545483}
    w = answers.knots_warnings(near, 2.0, 120.0)
    assert len(w) == 2 and w[0].startswith("the knots-form optimum's cruise lasts 2e-06 s of 2 s: it heads for a "
                                           "cruise of zero length"), w
    assert "stages are not mirror images" in w[1]
    # a cruise the problem asks for is met exactly, not approached; a long cruise of mirrored stages says nothing
    assert len(answers.knots_warnings(near | {"t2": 1.499986}, 2.0, 120.0, min_cruise=0.5)) == 1
    assert answers.knots_warnings({"t1": 0.5, "p1": 10.0, "t2": 1.5, "p2": 110.0, "split": 0.25, "shape": 0.5},
                                  2.0, 120.0) == []
    edge = {"t1": 1.0, "p1": 60.0, "t2": 1.0 + 1.999e-3, "p2": 60.1, "split": 0.5, "shape": 0.5}
    assert len(answers.knots_warnings(edge, 2.0, 120.0)) == 2  # just under the threshold, 1e-3 of the duration
    assert len(answers.knots_warnings(edge | {"t2": 1.0 + 2.001e-3}, 2.0, 120.0)) == 1


def test_a_ramp_shape_below_the_monotone_bound_is_warned_of(capsys):
    """`profile --shape 0.1` moved the carriage backwards (its velocity down to -33 mm/s) without
    a word: a shape in (0, 0.4) is allowed, but the position is monotone from 0.4 on only
    (profile.MONOTONE_SHAPE; a dense sample of the velocity says the same)."""
    import jax.numpy as jnp

    from jaxtraj import profile as P

    t = jnp.linspace(0.0, 2.0, 20001)
    for shape, warned in ((0.1, True), (0.39, True), (0.4, False), (0.5, False)):
        rc, out, _ = _main(capsys, "profile", "--shape", str(shape), "--json")
        w = json.loads(out)["warnings"]
        assert rc == 0 and len(w) == (2 if warned else 0), (shape, w)
        v = P.evaluate(P.three_stage_split(2.0, 120.0, 0.21, shape), t).velocity
        assert (float(v.min()) < -1e-9) == warned, (shape, float(v.min()))
    assert "the acceleration ramp's shape 0.1 is below 0.4: the position is not monotone there" in \
        json.loads(_main(capsys, "profile", "--shape", "0.1", "--json")[1])["warnings"][0]
    # a knots move: each ramp's own shape (5 / (105 x 0.5) = 0.0952 and 10 / (105 x 0.5) = 0.19)
    rc, out, _ = _main(capsys, "profile", "--knots", "0.5", "5", "1.5", "110", "--json")
    w = json.loads(out)["warnings"]
    assert [x.split(" is below")[0] for x in w] == ["the acceleration ramp's shape 0.0952",
                                                    "the deceleration ramp's shape 0.19"], w
    rc, out, _ = _main(capsys, "simulate", "--shape", "0.3", "--json")
    assert rc == 0 and any(x.startswith("the ramps' shape 0.3 is below 0.4") for x in json.loads(out)["warnings"])


def test_a_huge_spectral_radius_is_printed_in_four_digits(capsys):
    """`simulate --kp 1e300` had printed a 135-digit spectral radius (its six decimals)."""
    rc, out, _ = _main(capsys, "simulate", "--kp", "1e300")
    line = next(ln for ln in out.splitlines() if "spectral radius" in ln)
    assert rc == 0 and "closed-loop spectral radius 7.495e+134 (unstable)" in line, line


def test_a_memory_budget_above_the_machine_is_said_to_be(capsys):
    """``--memory-budget 1P`` lets through a run that the machine cannot hold (an
    optimize of 2^31 starts was killed for memory): a note on stderr says so."""
    rc, _, err = _main(capsys, "optimize", "--starts", "4", "--memory-budget", "1P", "--json")
    assert rc == 0 and "jaxtraj: note: --memory-budget = 1.00 PiB is above the memory available now" in err, err


def test_a_reader_that_left_the_pipe_gets_no_error_line():
    """``jaxtraj profile | head -1`` with the reader gone before the answer is
    printed: SIGPIPE's status (141) and nothing on stderr, not "jaxtraj: error:
    Broken pipe; nothing already written was changed" and exit 2."""
    import os

    # show too: it had its own handler, and exited 0
    for argv in (["profile"], ["show", str(ROOT / "results" / "paper")]):
        r, w = os.pipe()
        os.close(r)
        try:
            p = subprocess.run([sys.executable, "-m", "jaxtraj.cli", *argv], stdout=w, stderr=subprocess.PIPE,
                               text=True, timeout=120)
        finally:
            os.close(w)
        assert p.returncode == 141 and p.stderr == "", (argv, p.returncode, p.stderr)


def test_simulate_names_the_family_it_tracks(capsys):
    """The cubic has neither split nor shape, the trapezoid no shape: null in the
    JSON (they had been 0.21 and 0.5), and the text names the family (it had
    said "the three-stage move (w = 0.21)")."""
    for family, split in (("cubic", None), ("trapezoid", 0.21)):
        rc, out, _ = _main(capsys, "simulate", "--family", family, "--settle", "0.1", "--json")
        d = json.loads(out)
        assert rc == 0 and (d["family"], d["split"], d["shape"]) == (family, split, None), d
        rc, out, _ = _main(capsys, "simulate", "--family", family, "--settle", "0.1")
        want = "tracking the cubic move of 120 mm" if family == "cubic" else "tracking the trapezoid move (w = 0.21)"
        assert rc == 0 and want in out.splitlines()[0], out


def test_a_flag_that_needs_a_tuned_field_is_taken(capsys, monkeypatch):
    """``tune --tune kp,kd --kd 0 --tf T`` (and ``--tune kd,tf``): the descent
    moves kd off 0, so its filter has an effect; through the command itself,
    the descent replaced by a stub that records what it was given."""
    from jaxtraj import answers

    got = []

    def stub(specs, names, *a, **k):
        got.append((specs, names))
        raise ValueError("stub: not run")

    monkeypatch.setattr(answers, "tune", stub)
    for argv in (["--tune", "kp,kd", "--kd", "0", "--tf", "0.01"], ["--tune", "kd,tf", "--kd", "0"]):
        rc, _, err = _main(capsys, "tune", *argv)
        assert rc == 2 and "stub: not run" in err, err  # it reached the descent
    assert got[0][0].controller.tf == 0.01 and got[0][1] == ("kp", "kd") and got[1][1] == ("kd", "tf")


def test_pid_gains_quick_study(shipped_quick):
    rc, _, _, out = shipped_quick("pid_gains")
    assert rc == 0
    g = pd.read_parquet(out / "gains.parquet")
    assert len(g) == 2 * 2 * 4 * 3 * 3 and set(g["status"]) <= {0, 3, 4}  # plans x inertia sets x gains
    # a loop unstable by its poles is never "ok", whether or not it left its bound yet
    assert not ((g["spectral_radius"] >= 1) & (g["status"] == 0)).any() and (g["status"] == 4).any()
    assert set(g["inertia_scale"]) == {0.7, 1.0}
    rob = pd.read_csv(out / "robust_gains.csv")
    assert len(rob) == 2 and (rob["flagged"] == 0).all() and (rob["plant_sets"] == 2).all()
    assert (rob["worst_rms_error"] >= rob["nominal_rms_error"]).all()
    for _, r in rob.iterrows():  # the worst case is the max over the plant sets of that gain set
        sel = g[(g["split"] == r["split"]) & (g["kp"] == r["kp"]) & (g["ki"] == r["ki"]) & (g["kd"] == r["kd"])]
        assert r["worst_rms_error"] == pytest.approx(sel["rms_error"].max(), rel=1e-12)
    # a loop stable by its poles never diverges in the simulation
    assert not ((g["stable"]) & (g["status"] != 0)).any()
    b = pd.read_csv(out / "best_gains.csv")
    assert {"rms_error", "max_error"} <= set(b["best_by"]) and (b["rms_error"] > 0).all()
    robust = b[b["best_by"].str.contains("GM >= 2")]
    # the gain margin a factor either way (below 1: a lower margin, the loop unstable when the gains fall)
    assert ((np.abs(np.log(robust["gain_margin"])) >= np.log(2)) & (robust["phase_margin"] >= 30)).all()
    # the margins of a row are those of the sampled open loop (checked against python-control elsewhere)
    import jax
    from jaxtraj import closed_loop as CL, pid as PID, plant as Pl
    r = g[(g["status"] == 0) & (g["inertia_scale"] == 1.0)].iloc[5]
    A, B = Pl.state_space(Pl.paper_servo())
    d = Pl.discretize(A, B, 1e-3)
    mg = jax.jit(CL.margins)(d.Ad, d.Bd, PID.PIDGains(r["kp"], r["ki"], r["kd"]), 1e-3)
    assert r["gain_margin"] == pytest.approx(float(mg.gain_margin), rel=1e-12)
    assert r["phase_margin"] == pytest.approx(float(mg.phase_margin), rel=1e-12)
    for fig in ("fig6_pid_tracking.png", "rms_heatmap_w0.21.png", "rms_heatmap_w0.5.png"):
        assert (out / fig).is_file()
    # stable_share counts status 0 rows, which no longer include loops unstable by their poles; the
    # constrained best's label names the lower margin it takes since stop 34 (a gain margin as a factor)
    assert set(b["best_by"]) == {"rms_error", "max_error",
                                 "rms_error, GM >= 2 (or a lower GM <= 1/2) and PM >= 30 deg"}, set(b["best_by"])
    _same_as_legacy(out, "pid_gains", ("gains", "best_gains"), changed=("stable_share", "best_by"))


def test_pid_gains_voltage_limited_variant(tmp_path, capsys):
    rc, _, _ = _main(capsys, "study", "pid_gains_limited", "--quick", "--out", str(tmp_path / "l"), "--no-progress")
    assert rc == 0
    g = pd.read_parquet(tmp_path / "l" / "gains.parquet")
    ok = g[g["status"] == 0]
    assert (ok["peak_control"] <= 48.0 + 1e-9).all() and (ok["saturated_share"] > 0).any()


def test_bench_cli_times_only_calls_the_cli_accepts(tmp_path, monkeypatch):
    """Each of bench cli's calls gets past the CLI's checks to the answer it times (its tune call had kept
    --holdout 4 after a noiseless loop came to refuse it, so bench cli stopped there with an internal error).
    The answers are stubbed: the check is of the command lines, not a second run of each."""
    import shlex

    from jaxtraj import answers, bench
    from jaxtraj import study as St

    class Reached(BaseException):  # not an Exception: main's handlers let it through
        pass

    def reached(*args, **kwargs):
        raise Reached

    for name in ("profile", "optimize", "mintime", "simulate", "tune"):
        monkeypatch.setattr(answers, name, reached)
    monkeypatch.setattr(St, "run_study", reached)
    assert len(bench.CLI_CALLS) >= 10
    for _, line in bench.CLI_CALLS:
        with pytest.raises(Reached):
            cli.main(shlex.split(line.format(tmp=tmp_path)))


def test_bench_loop_small(tmp_path, capsys):
    rc, text, _ = _main(capsys, "bench", "loop", "--batches", "1", "8", "--repeats", "1", "--loop-n", "2",
                        "--out", str(tmp_path))
    assert rc == 0 and "steps/s" in text
    r = json.loads((tmp_path / "loop.json").read_text())
    assert set(r["batches"]) == {"1", "8"} and r["python_control"]["steps_per_s"] > 0
    assert "Command: `jaxtraj bench loop --batches 1 8 --repeats 1 --loop-n 2`" in (tmp_path / "loop.md").read_text()


@pytest.mark.slow
def test_bench_montecarlo_small(tmp_path, capsys):
    rc, text, _ = _main(capsys, "bench", "montecarlo", "--batches", "4", "--repeats", "1", "--loop-n", "1",
                        "--out", str(tmp_path))
    assert rc == 0 and "filterpy" in text and "Where jaxtraj's step spends its time" in text
    r = json.loads((tmp_path / "montecarlo.json").read_text())
    got = {(row["impl"], row["dtype"], row["noise"].split()[0]) for row in r["rows"]}
    for dtype in ("float64", "float32"):
        assert {("jaxtraj", dtype, "drawn"), ("numba", dtype, "drawn"), ("numba", dtype, "fed"),
                ("numpy", dtype, "fed")} <= got
    assert ("filterpy", "float64", "fed") in got
    alone = {row["impl"] for row in r["rows"] if row["part"] == "filter only"}
    assert alone == {"jaxtraj", "dynamax"} and "The filtering part alone" in text
    assert all(row["steps_per_s"] > 0 and row["seeds"] >= 1 for row in r["rows"])
    for prof in r["profile"].values():  # the parts add up to the whole loop (differences of medians)
        assert sum(prof["parts_s"].values()) == pytest.approx(prof["full_s"], rel=1e-9)


def test_bench_montecarlo_compares_a_batch_beyond_numbas_with_its_largest_run():
    """numba runs on at most bench.NUMBA_SEEDS seeds (10^6 would take minutes a run):
    a larger jaxtraj batch is compared with numba's rate there, and the report says so."""
    from types import SimpleNamespace

    from jaxtraj import bench

    big, cap = 10 * bench.NUMBA_SEEDS, bench.NUMBA_SEEDS

    def row(impl, seeds, rate, noise="drawn (threefry)"):
        return {"impl": impl, "part": "closed loop", "dtype": "float64", "seeds": seeds, "noise": noise,
                "median_s": seeds * 2500 / rate, "steps_per_s": rate, "compile_s": 0.0}

    rows = [row("jaxtraj", 10_000, 3e7), row("jaxtraj", big, 4e7), row("numba", 10_000, 1e7, "drawn (numba)"),
            row("numba", cap, 2e7, "drawn (numba)")]
    prof = {"float64": {"full_s": 1.0, "parts_s": {"a": 1.0}, "draws_alone_s": 0.1}}
    args = SimpleNamespace(repeats=5, batches=[10_000, big], bench_command="jaxtraj bench montecarlo")
    lines = bench._montecarlo_lines(rows, prof, args, 1e-3, 2500, {"backend": "cpu", "cpu_count": 2})
    table = [ln for ln in lines if ln.startswith("| jaxtraj |")]
    assert "| 3.00x |" in table[0] and "| 2.00x |" in table[1], table  # 3e7 / 1e7; 4e7 / 2e7 at the cap
    assert any(f"at most {cap:,} seeds" in ln for ln in lines)


def test_bench_without_its_extra_says_which_in_one_line(capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "numba" else real(name, *a))
    rc, out, err = _main(capsys, "bench", "montecarlo", "--batches", "4")
    assert rc == 2 and out == ""
    assert err.strip() == ("jaxtraj: error: bench montecarlo needs numba, which is not installed: pip install "
                           "'jaxtraj[bench]' (or -e '.[bench]' in a clone)")


@pytest.mark.parametrize("extra", [["--mode-freq", "8"], ["--inductance", "0.002"]])
def test_simulate_flexible_and_inductance(extra):
    r = subprocess.run([sys.executable, "-m", "jaxtraj.cli", "simulate", "--json", *extra], capture_output=True,
                       text=True, cwd=ROOT, timeout=240)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["status"] == "ok" and d["stable"]
    if "--mode-freq" in extra:
        assert d["residual_vibration"] > 0 and d["gain_margin"] == pytest.approx(97.42, rel=1e-3)
    else:  # the three-state loop's margins (checked against python-control in test_closed_loop)
        assert d["residual_vibration"] is None and d["gain_margin"] == pytest.approx(45.95, rel=1e-3)


@pytest.mark.slow
def test_montecarlo_quick_study(tmp_path, capsys, interrupted_then_resumed):
    out = tmp_path / "mc"
    rc, text, _ = interrupted_then_resumed("study", "montecarlo", "--quick", "--out", str(out), "--no-progress")
    assert rc == 0 and "ekf - measurement RMS error" in text
    # a resumed run's seconds ran only the chunks it computed: no rate over every step (it read 2.5x too fast)
    m = json.loads((out / "manifest.json").read_text())
    told = f"resumed: {m['parts']['reused']} of the "
    assert told in text and told in (out / "runs.md").read_text() and "steps/s" not in (out / "runs.md").read_text()
    runs = pd.read_parquet(out / "runs.parquet")
    n_seeds, paths = 48, ("measurement", "ekf", "ekf_model")
    assert len(runs) == 2 * 2 * n_seeds and runs.groupby(["plan", "gain_set"])["seed"].nunique().eq(n_seeds).all()
    st = pd.read_csv(out / "statistics.csv")
    assert set(st["path"]) == set(paths)
    # flagged seeds are excluded and counted, never averaged in
    for _, r in st[st["metric"] == "rms_error"].iterrows():
        assert r["n"] + r["excluded"] == n_seeds and r["flagged"] <= r["excluded"]
        assert (r["n"] == 0) == np.isnan(r["mean"])
        if r["n"] > 1:
            assert r["ci_lo"] < r["mean"] < r["ci_hi"] and r["p5"] <= r["median"] <= r["p95"]
    pr = pd.read_csv(out / "paired.csv")
    assert set(pr["comparison"]) == {"ekf - measurement", "ekf_model - measurement"}
    cons = pd.read_csv(out / "consistency.csv")
    assert set(cons["path"]) == {"ekf", "ekf_model"}
    ok_rows = cons[cons["seeds"] > 0]
    assert (ok_rows["band_lo"] < 2).all() and (ok_rows["band_hi"] > 2).all()
    # a case with flagged seeds is never called consistent (the NEES of the rest is cut at the limit)
    assert not cons.loc[cons["diverged"] > 0, ["nees_consistent", "nis_consistent"]].to_numpy().any()
    # consistent needs the mean's own 95 % CI to hold 2, not only the one-step band of an N-seed average: the
    # paper's filter at split 0.21, Kp 50 has NIS 2.2765, CI [2.2616, 2.2913], inside the band [1.4746, 2.6042],
    # and had been called consistent (a review)
    for stat in ("nees", "nis"):
        holds = (cons[f"{stat}_ci_lo"] <= 2) & (2 <= cons[f"{stat}_ci_hi"])
        inside = (cons["band_lo"] <= cons[f"{stat}_mean"]) & (cons[f"{stat}_mean"] <= cons["band_hi"])
        assert not (cons[f"{stat}_consistent"] & ~(holds & inside)).any(), cons
    assert (~cons["nis_consistent"] & cons["nis_mean"].between(cons["band_lo"], cons["band_hi"])).any(), cons
    sens = pd.read_csv(out / "sensitivity.csv")
    assert list(sens["factor"]) == ["range_std", "range_std", "azimuth_std", "q"]
    # signed final errors near 0 and CI bounds of near-zero differences are the least exact: 1e-9 relative
    _same_as_legacy(out, "montecarlo", ("runs", "statistics", "paired", "sensitivity"))
    for fig in ("fig6_tracking.png", "error_bands_gains0.png", "error_bands_gains1.png", "rms_histogram_gains0.png",
                "rms_histogram_gains1.png"):
        assert (out / fig).is_file()
    # `simulate --seed K` is row K of the study (same fold_in key)
    rc, js, _ = _main(capsys, "simulate", "--feedback", "ekf", "--seed", "5", "--settle", "0.1", "--json")
    d = json.loads(js)
    row = runs[(runs["plan"] == 0) & (runs["gain_set"] == 0) & (runs["seed"] == 5)].iloc[0]
    assert d["rms_error"] == pytest.approx(row["ekf_rms_error"], rel=1e-12)
    assert d["est_rms_position"] == pytest.approx(row["ekf_est_rms_position"], rel=1e-12)


@pytest.mark.parametrize("feedback", ["measurement", "ekf", "ekf-model"])
def test_simulate_feedback_json(capsys, feedback):
    rc, out, _ = _main(capsys, "simulate", "--feedback", feedback, "--seed", "3", "--json")
    d = json.loads(out)
    assert rc == 0 and d["status"] == "ok" and d["feedback"] == feedback.replace("-", "_")
    assert 0 < d["est_rms_position"] < 0.1 and d["rms_error"] > 0
    if feedback == "measurement":
        assert d["nees"] is None and d["est_rms_velocity"] is None
    else:
        assert d["nees"] > 0 and d["skipped_updates"] == 0


@pytest.mark.parametrize("argv,needle", [
    (["simulate", "--feedback", "ekf", "--range-std", "-1"], "--range-std = -1.0: must be a finite number > 0"),
    (["simulate", "--feedback", "ekf", "--sensor-y", "0"], "--sensor-y = 0: the sensor must be off the axis"),
    (["simulate", "--feedback", "ekf", "--q", "nan"], "--q = nan: must be a finite number >= 0"),
    (["simulate", "--feedback", "ekf-model", "--inductance", "0.002"], "--feedback = 'ekf-model': the model-based"),
    (["simulate", "--feedback", "ekf", "--seed", "-1"], "--seed = -1: must be an integer in [0, 2147483647]"),
    (["study", "montecarlo", "--seeds", "0"], "--seeds = 0: must be an integer in [1, 2**31)"),
    (["study", "pid_gains", "--seeds", "10"], "--seeds sets the seed count of a study that draws them"),
])
def test_montecarlo_bad_input_exit_2(capsys, argv, needle):
    # in-process (the subprocess tests above show the same path prints no traceback)
    rc, _, err = _main(capsys, *argv)
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("edit,needle", [
    ("[filter]\np0 = [[1.0, 0.5], [0.1, 1.0]]\n", "filter.p0 = [[1.0, 0.5], [0.1, 1.0]]: must be symmetric"),
    ("[filter]\np0 = [[1.0, 2.0], [2.0, 1.0]]\n", "must be positive definite"),
    ("[filter]\np0 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n", "filter.p0: must be 2 x 2"),
    ("[filter]\nq = -1.0\n", "filter.q = -1.0: must be a finite number >= 0"),
    ("[sensor]\ny = 0.0\n", "sensor.y = 0: the sensor must be off the axis"),
    ("[sensor]\nrange_std = 0.0\n", "sensor.range_std = 0.0: must be a finite number > 0"),
    ("[seeds]\ncount = 0\n", "seeds.count = 0: must be an integer in [1, 2147483647]"),
    ("[gains]\nkp = [1.0, 2.0]\nki = [1.0]\nkd = [1.0]\n", "gains.kp, gains.ki, gains.kd: must have equal lengths"),
])
def test_montecarlo_bad_config_exit_2(tmp_path, capsys, edit, needle):
    base = (ROOT / "studies" / "montecarlo.toml").read_text()
    section = edit.split("\n")[0]
    # replace the named keys inside their section of the shipped file
    lines, out, cur = base.splitlines(), [], None
    keys = {ln.split("=")[0].strip() for ln in edit.splitlines()[1:] if "=" in ln}
    for ln in lines:
        if ln.startswith("["):
            cur = ln.split("]")[0] + "]"
        if cur == section and "=" in ln and ln.split("=")[0].strip() in keys:
            continue
        out.append(ln)
        if ln.startswith(section):
            out.extend(edit.splitlines()[1:])
    p = tmp_path / "mc.toml"
    p.write_text("\n".join(out) + "\n")
    rc, _, err = _main(capsys, "study", str(p), "--out", str(tmp_path / "o"))
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_paper_quick_study(shipped_quick):
    rc, text, _, out = shipped_quick("paper")
    assert rc == 0 and "reproduced" in text
    c = pd.read_csv(out / "paper_claims.csv")
    first = c.iloc[0]
    assert first["paper"] == 270 and first["jaxtraj"] == pytest.approx(271.2477, abs=1e-3)
    assert first["verdict"] == "reproduced"  # within the 1 % tolerance
    assert c.iloc[1]["verdict"] == "not reproduced" and c.iloc[1]["jaxtraj"] == pytest.approx(212.289, abs=1e-3)
    track = c[c["claim"].str.startswith("the Kalman filter")]
    assert len(track) == 4
    moderate = track[track["claim"].str.contains("Kp 50 ")]
    stiff = track[track["claim"].str.contains("Kp 300 ")]
    # the paper's EKF helps at moderate gains (about -7 %) and diverges at stiff ones
    assert (moderate["verdict"] == "holds").all() and moderate["jaxtraj"].between(-10, -5).all()
    assert stiff["verdict"].str.startswith("fails: the filter-fed loop diverged").all()
    for fig in ("fig4_profile.png", "fig5_profile.png", "fig6_tracking.png"):
        assert (out / fig).is_file()
    _same_as_legacy(out, "paper", ("tracking",))
    # every row that names a split names its ramp shape (the best shape's split had NaN); at that split and
    # shape the peak is the paper's optimised value
    pc = pd.read_csv(out / "paper_comparison.csv")
    assert pc["shape"].notna().all(), pc[["quantity", "split", "shape"]]
    r = pc[pc["quantity"] == "split at which the best ramp shape gives the paper's value"].iloc[0]
    from jaxtraj import profile as P

    got = float(P.peak_acceleration(P.three_stage_split(2.0, 120.0, float(r["split"]), float(r["shape"]))))
    assert got == pytest.approx(200.0, rel=1e-6), (got, r.to_dict())


def test_a_knots_form_plan_that_is_not_symmetric_is_refused(tmp_path, capsys):
    """A knots-form optimum's split and shape describe its first stage only: tracking them would
    track another move, so such a plan file is refused unless its stages mirror each other."""
    plan = {"form": "knots", "duration": 2.0, "distance": 120.0, "split": 0.39114, "shape": 0.51999,
            "status": "ok", "knots": {"t1": 0.78228, "p1": 15.9, "t2": 1.19919, "p2": 100.2}}
    f = tmp_path / "knots.json"
    f.write_text(json.dumps(plan))
    _refused(capsys, ["simulate", "--plan", str(f), "--json"],
             "holds a 'knots'-form optimum whose stages are not mirror images (knots t1 = 0.78228, t2 = 1.19919")
    for broken in ({"t1": "x"}, None, {"t1": float("nan"), "p1": 1, "t2": 1, "p2": 1}):
        f.write_text(json.dumps({**plan, "knots": broken}))
        _refused(capsys, ["simulate", "--plan", str(f)], "stages are not mirror images")
    # mirrored stages are the symmetric move: accepted by the plan reader
    from jaxtraj import specs as S

    f.write_text(json.dumps({**plan, "knots": {"t1": 0.78228, "p1": 15.9, "t2": 2.0 - 0.78228, "p2": 120.0 - 15.9}}))
    assert S.read_plan(str(f))["split"] == 0.39114


def test_a_profile_is_not_a_plan_file(tmp_path, capsys):
    """``profile --json`` writes a split, a shape, a duration and a distance too: it had been tracked as if it
    were an optimum (a CLI review)."""
    rc, out, _ = _main(capsys, "profile", "--json", "--split", "0.3", "--shape", "0.9")
    assert rc == 0
    f = tmp_path / "p.json"
    f.write_text(out)
    _refused(capsys, ["simulate", "--plan", str(f), "--json"],
             "holds a 'jaxtraj profile --json' output (its family key), not an optimum")


@pytest.mark.slow
def test_simulate_tracks_a_plan_file_from_optimize_and_its_own_optimum(tmp_path, capsys, monkeypatch):
    # `optimize --json > plan.json` hands its split and shape to `simulate --plan` without copying by hand
    rc, out, _ = _main(capsys, "optimize", "--starts", "4", "--json")
    assert rc == 0
    plan = tmp_path / "plan.json"
    plan.write_text(out)
    opt = json.loads(out)
    rc, out, _ = _main(capsys, "simulate", "--plan", str(plan), "--json")
    by_file = json.loads(out)
    assert rc == 0 and by_file["split"] == opt["split"] and by_file["shape"] == opt["shape"]
    rc, out, _ = _main(capsys, "simulate", "--split", repr(opt["split"]), "--shape", repr(opt["shape"]), "--json")
    by_hand = json.loads(out)
    assert by_file["rms_error"] == pytest.approx(by_hand["rms_error"], rel=1e-12)
    # "--plan optimum": the loop tracks the optimum the search finds inside the kernel (the same family optimum)
    rc, out, _ = _main(capsys, "simulate", "--plan", "optimum", "--json")
    own = json.loads(out)
    assert rc == 0 and own["status"] == "ok"
    assert own["rms_error"] == pytest.approx(by_hand["rms_error"], rel=1e-4)
    # and says which split and shape it tracked (they had been null): that plan by hand is the same loop
    assert own["plan"] == "optimum" and own["split"] == pytest.approx(opt["split"], abs=1e-6)
    # the optimum is found by its own program and tracked as a given plan: the same loop to the bit
    rc, out, _ = _main(capsys, "simulate", "--split", repr(own["split"]), "--shape", repr(own["shape"]), "--json")
    same = json.loads(out)
    assert rc == 0 and {k: same[k] for k in ("rms_error", "max_error", "peak_control")} == \
        {k: own[k] for k in ("rms_error", "max_error", "peak_control")}
    rc, out, _ = _main(capsys, "simulate", "--plan", "optimum")
    assert rc == 0 and f"(its optimum, w = {own['split']:g})" in out.splitlines()[0], out
    # an optimum that finds no feasible move (`--jmax 720`, the cap's infimum, reaches it after 16 s of
    # compiling the caps' grid; its answer was checked equal, key for key, to the kernel path's of the plan):
    # the loop built at the harmless point and flagged, its metrics n/a, its poles still given
    from jaxtraj import answers, status

    monkeypatch.setattr(answers, "_tracked_optimum", lambda st, values: (None, None, status.INFEASIBLE))
    rc, out, _ = _main(capsys, "simulate", "--plan", "optimum", "--json")
    bad = json.loads(out)
    assert rc == 0 and bad["status"] == "infeasible" and bad["split"] is None and bad["rms_error"] is None
    assert bad["max_error"] is None and bad["settling_time"] is None and not bad["settled"]
    assert bad["spectral_radius"] == own["spectral_radius"] and bad["stable"]
    # a plan file and a split together are refused: the file sets the split
    rc, _, err = _main(capsys, "simulate", "--plan", str(plan), "--split", "0.3")
    assert rc == 2 and "--plan" in err and len(err.strip().splitlines()) == 1
    # a plan of another move: the line says which flag to give (the move is not read from the plan)
    rc, _, err = _main(capsys, "simulate", "--plan", str(plan), "--duration", "3")
    assert rc == 2 and "its move has duration 2, this one --duration = 3" in err and "give --duration = 2 too" in err


@pytest.mark.parametrize("argv, unknown, near", [(("simulate", "--kpp", "3"), "--kpp 3", "--kp"),
                                                 (("profile", "--duraton", "2"), "--duraton 2", "--duration"),
                                                 (("study", "paper", "--quik"), "--quik", "--quick"),
                                                 (("profile", "--zzz"), "--zzz", None)])
def test_a_misspelt_flag_is_refused_naming_the_nearest_of_its_commands(capsys, argv, unknown, near):
    """argparse names an unknown flag but suggests none, where a study file's misspelt key gets a
    "did you mean" (a review): the nearest long flag of the same subcommand is named, in the one line."""
    rc, out, err = _main(capsys, *argv)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and f"unrecognized arguments: {unknown}" in err, err
    assert (f"(did you mean '{near}'?)" in err) if near else "did you mean" not in err, err


def test_a_command_pins_the_default_memory_budget_once(monkeypatch, capsys):
    """The default budget is a share of the memory free at each read: a command pins it once, so that its checks
    agree and a refusal names its source (a tune start's refusal had read the budget twice, 11.1 and 11.0 GiB, and
    called the default "the budget given")."""
    from jaxtraj import memory

    monkeypatch.delenv(memory.ENV_VAR, raising=False)
    reads = iter(range(10**9, 0, -10**6))  # the memory free falls between reads
    monkeypatch.setattr(memory, "default_budget", lambda: next(reads))
    seen = []
    monkeypatch.setattr(cli, "_cmd_profile", lambda args: seen.append(
        (memory.budget(), memory.budget(), memory.budget_source())) or 0)
    assert cli.main(["profile"]) == 0
    assert seen == [(10**9, 10**9, "--memory-budget, default 50% of the available memory")], seen
    seen.clear()
    monkeypatch.setattr(cli, "_cmd_simulate", lambda args: seen.append(
        (memory.budget(), memory.budget(), memory.budget_source())) or 0)
    assert cli.main(["simulate", "--memory-budget", "2G"]) == 0
    assert seen == [(2 * 2**30, 2 * 2**30, "set by --memory-budget")], seen
