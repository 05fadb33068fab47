"""Honest numbers at the edges (docs/faults.md): every CLI run either exits 2
with one line naming what is wrong, or exits 0 with finite numbers that
satisfy the invariants of its output. Flag values are drawn from the edges
(0, negative, NaN, inf, 1e-300, 1e300, huge integers) by hypothesis."""

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxtraj import cli

EDGE = st.sampled_from(["0", "-1", "1e-300", "-1e-300", "1e300", "-1e300", "nan", "inf", "-inf",
                        str(2**64), str(-(2**64)), "0.5", "3", "1e-3", "7"])
SETTINGS = settings(max_examples=20, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _run(capsys, argv):
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse's --help/--version only
        rc = e.code
    out = capsys.readouterr()
    if rc == 2:
        lines = out.err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in out.err and "error" in lines[0], (argv, out.err)
        return None
    assert rc == 0, (argv, rc, out.err)
    return json.loads(out.out)


def _finite(d, path=""):
    """Every number in the JSON is finite (None stands for 'not defined')."""
    if isinstance(d, dict):
        for k, v in d.items():
            _finite(v, f"{path}.{k}")
    elif isinstance(d, list):
        for i, v in enumerate(d):
            _finite(v, f"{path}[{i}]")
    elif isinstance(d, float):
        assert math.isfinite(d), path


def _flags(names):
    return st.lists(st.tuples(st.sampled_from(names), EDGE), min_size=1, max_size=3,
                    unique_by=lambda t: t[0]).map(lambda kv: [x for k, v in kv for x in (k, v)])


@SETTINGS
@given(_flags(["--duration", "--distance", "--split", "--shape"]))
def test_profile_edges(capsys, flags):
    d = _run(capsys, ["profile", *flags, "--json"])
    if d is None:
        return
    _finite(d)
    t, p = d["knots"]["t"], d["knots"]["position"]
    assert t[0] == 0 and all(a <= b for a, b in zip(t, t[1:])) and t[-1] == pytest.approx(d["duration"], rel=1e-12)
    assert p[0] == 0 and p[-1] == pytest.approx(d["distance"], rel=1e-9, abs=1e-12)  # end conditions
    assert d["peak_acceleration"] >= 0 and d["peak_velocity"] >= abs(d["cruise_velocity"]) * (1 - 1e-9)
    # the symmetric ramp's closed form where it applies (shape 0.5)
    if d["shape"] == 0.5:
        w, T, D = d["split"], d["duration"], d["distance"]
        assert d["peak_acceleration"] == pytest.approx(1.5 * abs(D) / (T**2 * w * (1 - w)), rel=1e-9, abs=1e-300)


@SETTINGS
@given(_flags(["--duration", "--distance", "--vmax", "--starts", "--seed"]))
def test_optimize_edges(capsys, flags):
    if "--starts" not in flags:
        flags = [*flags, "--starts", "4"]
    d = _run(capsys, ["optimize", *flags, "--json"])
    if d is None:
        return
    _finite(d)
    T, D = d["duration"], d["distance"]
    if d["status"] == "ok":
        # never below the family's optimum (caps can only raise it); a cap is met
        assert d["peak_acceleration"] >= 144 / 25 * abs(D) / T**2 * (1 - 1e-6)
        if d["constraints"]["vmax"] is not None:
            assert d["peak_velocity"] <= d["constraints"]["vmax"] * (1 + 1e-9)


@SETTINGS
@given(_flags(["--distance", "--amax", "--vmax", "--jmax"]))
def test_mintime_edges(capsys, flags):
    if "--amax" not in flags:
        flags = [*flags, "--amax", "200"]
    d = _run(capsys, ["mintime", *flags, "--json"])
    if d is None:
        return
    _finite(d)
    amax = float(flags[flags.index("--amax") + 1])
    # at or below each limit, exactly (the duration had met them to rounding: 200.00000000000009)
    assert d["duration"] > 0 and d["peak_acceleration"] <= amax
    for flag, key in (("--vmax", "peak_velocity"), ("--jmax", "peak_jerk")):
        if flag in flags:
            assert d[key] <= float(flags[flags.index(flag) + 1]), (flag, d)
    assert d["duration"] >= d["bang_bang_duration"] * (1 - 1e-9)


@SETTINGS
@given(_flags(["--kp", "--ki", "--kd", "--dt", "--settle", "--split", "--u-limit", "--load", "--load-step",
               "--noise", "--mode-freq", "--inductance", "--tf", "--seed"]))
def test_simulate_edges(capsys, flags):
    d = _run(capsys, ["simulate", *flags, "--json"])
    if d is None:
        return
    _finite(d)
    assert d["status"] in ("ok", "diverged", "unstable", "nonfinite")
    # the status agrees with the poles: an unstable loop is never "ok"
    if not d["stable"]:
        assert d["status"] != "ok"
    if d["status"] == "ok":
        assert 0 <= d["rms_error"] <= d["max_error"] * (1 + 1e-12)
        assert d["margins_defined"]


@SETTINGS
@given(st.sampled_from(["move.duration", "move.distance", "move.split", "controller.kp", "loop.dt",
                        "loop.settle", "plant.inertia_scale", "sensor.range_std", "filter.q"]),
       st.sampled_from(["0.0", "-1.0", "1e-300", "1e300", "nan", "inf", "-inf", "0.5", "3.0"]))
def test_study_file_edges_check_refuses_or_accepts_in_one_line(tmp_path_factory, capsys, field, value):
    p = tmp_path_factory.mktemp("edge") / "s.toml"
    p.write_text(f'study = "sweep"\n[at]\n"{field}" = {value}\n[axes]\n"controller.ki" = [1.0, 2.0]\n'
                 "[outputs]\ntracking = {}\n")
    rc = cli.main(["study", str(p), "--check"])
    out = capsys.readouterr()
    assert rc in (0, 2), out.err
    if rc == 2:
        assert len(out.err.strip().splitlines()) == 1 and "Traceback" not in out.err
        assert field.split(".")[1] in out.err or "envelope" in out.err  # names the field
    else:
        assert "valid" in out.out


@pytest.mark.parametrize("argv,needle", [
    # beyond the validity envelope: refused, never a wrong number (a 1e200 mm move's peaks overflowed before)
    (["profile", "--distance", "1e200"], "--distance = 1e+200: outside the validity envelope"),
    (["profile", "--duration", "1e-300"], "--duration = 1e-300, --distance = 120: outside the validity envelope"),
    (["optimize", "--seed", str(2**70)], f"--seed = {2**70}: must be an integer in [0, 2**63)"),
    # beyond the memory budget: refused from traced shapes, before compiling or allocating, with what fits
    (["optimize", "--starts", "1000000000"], "--starts = 1,000,000,000: needs an estimated"),
    (["optimize", "--starts", "100000", "--memory-budget", "10M"], "over the memory budget of 10.0 MiB (set by --memory-budget"),
    (["simulate", "--dt", "1e-8", "--memory-budget", "4G"], "250,000,000 steps for 2.5 s: needs an estimated"),
    # no sample time the specs take fits: the advice is a larger budget, not a --dt the specs refuse
    (["simulate", "--memory-budget", "1K"], "fewer than the 25 of the coarsest --dt, 0.1 (20 samples per move): raise"),
    # --seeds set the count: the refusal names the flag typed, not the file's seeds.count (it had)
    (["study", "montecarlo", "--seeds", "100000000", "--memory-budget", "4G"],
     "montecarlo.toml: --seeds = 100,000,000 (x 4 plans and gain sets): a table of"),
    (["study", "montecarlo", "--seeds", "100000000", "--memory-budget", "4G"], "the largest --seeds that fits is"),
    # not even one seed fits: the advice is a larger budget (it had said "the largest seeds.count that fits is 0")
    (["study", "montecarlo", "--memory-budget", "1K"],
     "(set by --memory-budget); even seeds.count = 1 needs 16.5 KiB: raise the memory budget"),
    (["study", "montecarlo", "--memory-budget", "1K", "--seeds", "5"], "even --seeds = 1 needs 16.5 KiB: raise"),
    # a study's run pins the default budget: its refusal names the default, not --memory-budget (it had)
    (["study", "montecarlo", "--seeds", "1000000000"], "(--memory-budget, default 50% of the available memory)"),
    (["study", "pid_gains", "--memory-budget", "1M"], "the gain grid: a table of"),
    (["simulate", "--memory-budget", "4X"], "--memory-budget = '4X': must be a size such as 512M"),
    (["simulate", "--memory-budget", "-1G"], "--memory-budget = '-1G': must be a size such as 512M"),  # not a flag
    (["simulate", "--memory-budget", "1e308"], "--memory-budget = '1e308': at most 2**63 - 1 bytes (8 EiB)"),
    # training or held-out seeds no memory holds: refused before their lists are built (they had filled it)
    (["tune", "--feedback", "ekf", "--holdout", "1000000000"],
     "--holdout = 1,000,000,000: every seed's loop at once, at least 128 B a seed: needs an estimated"),
    (["tune", "--feedback", "ekf", "--seeds", "100000000", "--memory-budget", "4G"],
     "--seeds = 100,000,000: every seed's loop at once, at least 19.5 KiB a seed: needs an estimated 1.82 TiB, "
     "over the memory budget of 4.00 GiB (set by --memory-budget); --seeds must be at most 214,748"),
    # past that floor, a start whose descent does not fit: the sweep names the flag that sizes a row
    (["tune", "--feedback", "ekf", "--seeds", "4000", "--starts", "1", "--memory-budget", "200M"],
     "tune: 1 row, with 13.9 GiB for a chunk of 2 while it runs: needs an estimated 13.9 GiB, over the memory budget "
     "of 200 MiB (set by --memory-budget); no chunk of rows can fit; what sets a row's size: --seeds = 4,000"),
    (["mintime", "--amax", "1e-300"], "--distance = 120, --amax = 1e-300: the shortest move would lie outside the validity"),
    (["mintime", "--amax", "200", "--vmax", "1e-9"],
     "--distance = 120, --amax = 200, --vmax = 1e-09: the shortest move would lie outside the validity"),
    # too coarse a sample time for the move: refused, not 5 steps with margins
    (["simulate", "--dt", "0.5"], "--dt = 0.5: only 4 samples per move of 2 s; at least 20 are needed"),
    (["simulate", "--settle", "1e300"], "a run counts at most 2**31 - 1 steps"),
    # a zero move's optimum: whichever split the search met first, called ok
    (["simulate", "--plan", "optimum", "--distance", "0"],
     "--distance = 0: a zero move has no optimum (every split gives it a peak of 0); track it with --plan = 'split'"),
    # flags that would have no effect
    (["optimize", "--method", "grid", "--optimizer", "adam"], "--optimizer = 'adam': only for --method gradient"),
    (["optimize", "--method", "grid", "--starts", "5"], "--starts = 5: the grid has no starts"),
    (["profile", "--family", "cubic", "--split", "0.3"], "--split = 0.3: the cubic move has no split ratio"),
    # a zero cruise in the knots form: optimize's own knots at split 0.5, which every ramp shape passes through
    (["profile", "--knots", "1", "60", "1", "60"], "--knots T1 = 1, --knots T2 = 1: a cruise of zero length (p1 = p2 = 60) leaves"),
    # given is given, the default's value too (it had been refused only when it differed from 0.5)
    (["profile", "--family", "trapezoid", "--shape", "0.5"], "--shape = 0.5: only the three-stage move has a ramp"),
    (["profile", "--knots", "0.42", "15.95", "1.58", "104.05", "--shape", "0.5"], "--shape = 0.5: the knots set"),
    # the default loop (an exact encoder) draws nothing: a seed would be silently ignored
    (["simulate", "--seed", "3"], "--seed = 3: has no effect on a loop that draws no noise"),
    (["tune", "--seed", "3"], "--seed = 3: has no effect on a loop that draws no noise"),
    (["study", "split_sweep", "--quick", "--out", ""], "--out = '': must name a folder"),
    # a tracked optimum under caps no move meets: refused as optimize refuses them (it had run, every metric n/a)
    (["simulate", "--plan", "optimum", "--vmax", "50"], "--vmax = 50: the velocity cap cannot be met; every move"),
    (["simulate", "--plan", "optimum", "--min-cruise", "1.99"], "--min-cruise = 1.99: must be a finite number in [0, 1.96]"),
    (["tune", "--plan", "optimum", "--vmax", "50"], "--vmax = 50: the velocity cap cannot be met"),
    # beside --describe or --check, a flag that would do nothing: refused, not silently dropped
    (["study", "paper", "--describe"], "the study 'paper': no effect with --describe"),
    (["study", "--describe", "sweep", "--quick", "--seeds", "4"], "--quick, --seeds: no effect with --describe"),
    (["study", "--describe", "--no-cache"], "--no-cache: no effect with --describe"),
    (["study", "--describe", "sweep", "--no-progress"], "--no-progress: no effect with --describe"),
    (["study", "--describe", "-q", "--no-cache"], "--no-cache, -q: no effect with --describe"),
    (["study", "--describe", "--no-p"], "--no-progress: no effect with --describe"),  # the spelling typed
    (["study", "paper", "--check", "--out", "x", "--resume", "--format", "svg"],
     "--out, --resume, --format: no effect with --check, which validates the file without running it"),
    (["study", "paper", "--check", "--format", "png"], "--format: no effect with --check"),  # given is given
    (["study", "sweep", "--describe"], "(the keys of the kind 'sweep': jaxtraj study --describe sweep)"),
    # a flag given twice: refused, not the last value kept (a 3 s move had run for `--duration 2 ... --duration 3`)
    (["optimize", "--duration", "2", "--starts", "4", "--duration", "3"],
     "jaxtraj optimize: error: --duration = 3: given again (first --duration = 2); give each flag once"),
    (["optimize", "--dur", "2", "--duration=2"], "--duration = 2: given again (first --duration = 2)"),  # abbreviated
    (["simulate", "--dt", "1e-3", "--dt", "-1e-3"], "--dt = -1e-3: given again (first --dt = 1e-3)"),  # as typed
    (["simulate", "--memory-budget", "1G", "--memory-budget", "2G"], "--memory-budget = 2G: given again (first "
                                                                      "--memory-budget = 1G)"),
    (["study", "--describe", "--describe", "sweep"], "--describe = sweep: given again (first --describe)"),
    (["simulate", "--kp", "3", "--ki", "1", "--kp", "4"], "--kp = 4: given again (first --kp = 3)"),  # a spec flag
    (["profile", "--knots", "0.5", "10", "1.5", "110", "--knots", "1", "2", "3", "4"],
     "--knots = 1 2 3 4: given again (first --knots = 0.5 10 1.5 110)"),
    (["optimize", "--steps", "0.1", "--steps", "0.2", "0.3"], "--steps = 0.2 0.3: given again (first --steps = 0.1)"),
    (["study", "paper", "--out", "v1.0", "--out", "b"], "--out = b: given again (first --out = v1.0)"),
])
def test_edge_inputs_one_line_exit_2(capsys, argv, needle):
    rc = cli.main(argv)
    err = capsys.readouterr().err
    # the note that a --memory-budget is above the memory free now comes first where the machine has less
    # free than the budget (a loaded CI machine): it is not part of the error
    lines = [line for line in err.strip().splitlines() if not line.startswith(MEMORY_NOTE)]
    assert rc == 2 and needle in err and len(lines) == 1, err


#: the start of the note `jaxtraj --memory-budget` prints when the budget is above the memory free now
MEMORY_NOTE = "jaxtraj: note: --memory-budget = "


def test_a_memory_refusals_advice_is_a_count_that_fits(capsys):
    """The montecarlo refusal counted the per-seed table's 12 input columns only (its 54 outputs need a
    trace), so its "largest that fits" of 44,739,242 rows was refused in turn: it now counts every column
    and names the count that fits (as --seeds, the flag typed), which --check passes and one more it
    refuses."""
    import re

    argv = ["study", "montecarlo", "--check", "--memory-budget", "4G", "--seeds"]
    assert cli.main(argv + ["100000000"]) == 2
    err = capsys.readouterr().err
    most = int(re.search(r"the largest --seeds that fits is ([\d,]+)", err).group(1).replace(",", ""))
    assert cli.main(argv + [str(most)]) == 0, capsys.readouterr().err
    capsys.readouterr()
    assert cli.main(argv + [str(most + 1)]) == 2
    assert f"the largest --seeds that fits is {most:,}" in capsys.readouterr().err


def test_a_count_or_sample_time_advised_by_a_refusal_fits():
    """`optimize --starts 100000 --memory-budget 10M` advised "about 15,348 starts", which was refused in
    turn advising 15,346, and so on; `simulate --dt 1e-8 --memory-budget 100M` advised --dt >= 3.05e-06,
    rounded down, which was refused too. The count advised is now checked against the estimate, and the
    sample time rounded up."""
    import re

    import jax
    import jax.numpy as jnp

    from jaxtraj import answers, memory

    def fn(x):
        return jnp.cumsum(jnp.sin(x) * x)

    def args_of(n):
        return (jax.ShapeDtypeStruct((n,), jnp.float64),)

    with memory.use("100K"):
        with pytest.raises(memory.MemoryBudgetError) as err:
            answers._fitting("test/advised-count", fn, 10**6, args_of, "--n = 1,000,000", "items")
        most = int(re.search(r"about ([\d,]+) items", str(err.value)).group(1).replace(",", ""))
        assert memory.estimate(fn, *args_of(most)) <= memory.budget()  # it runs
        assert memory.estimate(fn, *args_of(int(most * 1.01) + 1)) > memory.budget()  # and is about the most
    assert [answers._round_up(x) for x in (3.0518e-6, 3.05e-6, 0.1, 1.2341, 999.1)] == \
        ["3.06e-06", "3.05e-06", "0.1", "1.24", "1e+03"]


def test_a_stiff_mode_is_discretised_exactly_not_nan(capsys):
    # a 10 kHz arm mode at 1 ms needs about 20 squarings of the matrix exponential; 16 gave NaN and "inf margins"
    import numpy as np
    import scipy.signal

    from jaxtraj import plant as Pl

    A, B = Pl.state_space(Pl.paper_servo(), mode=Pl.FlexMode(1e4, 0.02))
    d = Pl.discretize(A, B, 1e-3)
    Ad, Bd, *_ = scipy.signal.cont2discrete((np.asarray(A), np.asarray(B), np.eye(4), np.zeros((4, 2))), 1e-3)
    # normwise: the largest entry is k dt ~ 4e6 times the smallest; balancing brought 1.5e-5 down to 4e-9
    assert np.abs(np.asarray(d.Ad) - Ad).max() <= 1e-8 * np.abs(Ad).max()
    assert np.abs(np.asarray(d.Bd) - Bd).max() <= 1e-8 * np.abs(Bd).max()
    d = _run(capsys, ["simulate", "--mode-freq", "10000", "--json"])
    assert d["status"] == "ok" and d["margins_defined"] and d["gain_margin"] is not None


@pytest.mark.parametrize("freq,damping,dt", [(1e4, 0.0, 1e-2), (1e4, 0.0, 1e-3), (5e3, 0.0, 1e-2), (1e4, 0.02, 1e-2)])
def test_an_undamped_mode_far_above_nyquist_is_discretised_to_scipys_digits(freq, damping, dt):
    """JAX's expm scales by 2^floor(log2(|M| / theta)), leaving the norm up to twice its Pade bound: an undamped
    10 kHz mode at 10 ms (balanced norm 655) had come out 5.7e-3 of the largest entry off (a review, against a
    60-digit reference). Scaled by the ceiling it is 5.2e-9 off that reference (scipy: 1.7e-9), and within
    3e-8 of scipy's cont2discrete here (measured 1.05e-8 at most)."""
    import numpy as np
    import scipy.signal

    from jaxtraj import plant as Pl

    A, B = Pl.state_space(Pl.paper_servo(), mode=Pl.FlexMode(freq, damping))
    d = Pl.discretize(A, B, dt)
    Ad, Bd, *_ = scipy.signal.cont2discrete((np.asarray(A), np.asarray(B), np.eye(4), np.zeros((4, 2))), dt)
    assert np.abs(np.asarray(d.Ad) - Ad).max() <= 3e-8 * np.abs(Ad).max()
    assert np.abs(np.asarray(d.Bd) - Bd).max() <= 3e-8 * np.abs(Bd).max()


def test_study_file_problems_are_one_line(tmp_path, capsys):
    cases = {
        "tiny.toml": ('study = "split_sweep"\n[move]\nduration = 1e-300\n[sweep]\nsplit = [0.2, 0.3]\n',
                      "move.duration = 1e-300"),
        "binary.toml": (b"\x00\xff\xfe study", "not a UTF-8 text file"),
        "folder.toml": (None, "is a folder, not a study file"),
    }
    for name, (content, needle) in cases.items():
        p = tmp_path / name
        if content is None:
            p.mkdir()
        elif isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
        rc = cli.main(["study", str(p), "--out", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, (name, err)
    assert not (tmp_path / "o").exists()


def test_an_unexpected_error_is_one_line_and_a_log(tmp_path, capsys, monkeypatch):
    from jaxtraj import answers

    def boom(*a, **k):
        raise RuntimeError("a bug\nover two lines")

    monkeypatch.setenv("JAXTRAJ_LOG_DIR", str(tmp_path))
    monkeypatch.setattr(answers, "profile", boom)
    rc = cli.main(["profile"])
    err = capsys.readouterr().err
    assert rc == 1 and len(err.strip().splitlines()) == 1 and "internal error: RuntimeError: a bug over two lines" in err
    (log,) = tmp_path.glob("jaxtraj-*.log")
    assert str(log) in err and "Traceback" in log.read_text() and "a bug" in log.read_text()


@pytest.mark.parametrize("exc,needle", [
    (MemoryError(), "out of memory"),
    (OSError(28, "No space left on device", "results/x/table.parquet"), "No space left on device (results/x/table"),
])
def test_resource_errors_are_one_line_exit_2(capsys, monkeypatch, exc, needle):
    from jaxtraj import answers

    def raise_it(*a, **k):
        raise exc

    monkeypatch.setattr(answers, "profile", raise_it)
    rc = cli.main(["profile"])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("argv,needle", [
    (["bench", "peaks", "--n", "0"], "--n = 0: must be an integer in [1, 100,000,000]"),
    (["bench", "peaks", "--n", str(10**12)], f"--n = {10**12}: must be an integer in [1, 100,000,000]"),
    (["bench", "loop", "--batches", "10", "-5"], "--batches = -5: must be an integer in [1, 10,000,000]"),
    (["bench", "loop", "--batches", "2", "2"], "--batches = 2 2: give each size once"),
    (["bench", "montecarlo", "--repeats", "0"], "--repeats = 0: must be an integer in [1, 1,000]"),
    (["bench", "optimize", "--starts", str(2**40)], f"--starts = {2**40}: must be an integer in [1, 10,000,000]"),
    # a flag another benchmark reads has no effect here
    (["bench", "cli", "--batches", "5"], "--batches = 5: has no effect on bench cli (it takes none of these flags)"),
    (["bench", "peaks", "--starts", "5"],
     "--starts = 5: has no effect on bench peaks (it takes --n, --repeats, --loop-n, --precision)"),
    (["bench", "memory", "--repeats", "2"], "--repeats = 2: has no effect on bench memory (it takes --batches)"),
    # more loop rows than the batch: they had been cut to --n without a word
    (["bench", "peaks", "--n", "10", "--loop-n", "50"], "--loop-n = 50: at most --n = 10 (the Python loop reruns"),
    (["bench", "montecarlo", "--precision", "float32"], "--precision = float32: has no effect on bench montecarlo"),
])
def test_bench_edges_one_line_exit_2(capsys, argv, needle):
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
