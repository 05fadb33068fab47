"""Tuning by gradient through the closed loop (jaxtraj.tune, `jaxtraj tune`):
the gradients it descends checked against central finite differences, the
implicitly differentiated margins against those of the exact margins, and
its result checked by `simulate` and by python-control."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtraj import answers, build as B, cli, closed_loop as CL, pid as PID, specs as S, tune as Tn

SHORT = {"move": {"duration": 0.3, "distance": 20.0}, "loop": {"settle": 0.05}}


@pytest.mark.slow
@pytest.mark.parametrize("case", ["encoder", "ekf", "near_saturation", "plan"])
def test_objective_gradient_equals_central_differences(case):
    """The Monte Carlo objective (mean over seeds, common random numbers) and
    the constraints, with respect to every tuned parameter."""
    names = {"encoder": ("kp", "ki", "kd", "tf"), "ekf": ("kp", "ki", "kd", "q"),
             "near_saturation": ("kp", "ki", "kd"), "plan": ("kp", "split", "shape")}[case]
    spec = {**SHORT, "controller": {"kp": 60.0, "ki": 300.0, "kd": 0.3, "tf": 1e-3}}
    if case == "ekf":  # the paper's move and gains, the PID fed the EKF's estimate (every seed OK there)
        spec = {"loop": {"settle": 0.1}, "controller": {"kp": 50.0, "ki": 200.0, "kd": 0.2},
                "sensor": {"feedback": "ekf"}}
    base = S.parse(spec, checks=False)
    st = B.static_of(base)
    tun = Tn.Tuning(st, names, train=(0, 1, 2) if case == "ekf" else (0,))
    v0 = B.traced_values(base, jnp.float64)
    x = jnp.array([float(v0[Tn.PARAMS[n].field]) for n in names])
    if case == "near_saturation":
        # a loop that saturates: the limit 3 % above the unsaturated run's peak, so no sample touches it
        peak = float(jax.jit(lambda x: Tn.evaluate(tun, v0, x, tun.train)["peak_control"])(x))
        base = S.replace(base, {"controller.u_limit": 1.03 * peak, "controller.antiwindup": "clamp"})
        st = B.static_of(base)
        tun = tun._replace(st=st)
        v0 = B.traced_values(base, jnp.float64)
    keys = ("objective", "gain_margin", "phase_margin", "spectral_radius", "peak_control")

    def f(x):
        ev = Tn.evaluate(tun, v0, x, tun.train)
        return jnp.stack([ev[k] for k in keys]), ev

    # one compile: the reverse-mode Jacobian (the mode the tuner descends by) with the values beside it, also
    # at the differences' points (the runs take milliseconds; a second program would take seconds to compile)
    jac = jax.jit(jax.jacrev(f, has_aux=True))
    J, ev = jac(x)
    assert bool(ev["runs_ok"]) and np.isfinite(float(ev["objective"]))
    J = np.asarray(J)
    assert np.all(np.isfinite(J)), J

    def values(x):
        ev = jac(x)[1]
        return np.array([float(ev[k]) for k in keys])

    for i, n in enumerate(names):
        h = 1e-5 * abs(float(x[i]))
        fd = (values(x.at[i].add(h)) - values(x.at[i].add(-h))) / (2 * h)
        for j, key in enumerate(keys):
            # central differences at a relative step of 1e-5 (truncation ~1e-10, rounding of the eigenvalue
            # solver and of the scan ~1e-9 over the step): agreement to 1e-5
            assert J[j, i] == pytest.approx(fd[j], rel=1e-5, abs=1e-9 * max(1.0, abs(fd[j]))), (case, key, n)


def test_differentiable_margins_have_the_exact_margins_values():
    d = B.discrete_plant(B.traced_values(S.make(), jnp.float64), B.static_of(S.make()), jnp.float64)
    for gains in [(50.0, 200.0, 0.2), (1000.0, 3e4, 5.0), (2.0, 0.0, 0.02)]:
        g = PID.PIDGains(*gains)
        exact = jax.jit(CL.margins)(d.Ad, d.Bd, g, 1e-3, 0.0)
        gm, pm = jax.jit(Tn.margins)(d.Ad, d.Bd, g, 1e-3, 0.0)
        assert float(gm) == pytest.approx(float(exact.gain_margin), rel=1e-12)
        assert float(pm) == pytest.approx(float(exact.phase_margin), rel=1e-12)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:stability_margins")
def test_tune_json_meets_the_margins_exactly_by_simulate_and_python_control(capsys):
    control = pytest.importorskip("control")
    rc = cli.main(["tune", "--split", "0.21", "--starts", "3", "--iters", "15", "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    r = json.loads(out.out)
    for k in ("kp", "ki", "kd", "objective", "holdout_objective", "gain_margin", "phase_margin_deg",
              "spectral_radius", "stable", "evaluations", "status"):
        assert k in r
    # the gain margin a factor either way (below 1: a lower margin)
    assert r["status"] == "ok" and r["stable"] and float(Tn.margin_factor(r["gain_margin"])) >= 2.0
    assert r["phase_margin_deg"] >= 30.0
    assert r["objective"] < r["base_objective"]  # better than where it started (the paper's default gains)
    # a noiseless loop holds nothing out: no held-out value (it had repeated the training objective)
    assert r["holdout"] == 0 and r["holdout_objective"] is None and r["objective_metric"] == "rms_error"
    assert r["holdout_peak_control"] is None and r["holdout_feasible"] is None
    assert r["warnings"] == []  # the default gains are inside the search box
    # simulate, with the tuned gains: the same margins, the same objective (a noiseless loop)
    sim = answers.simulate(S.make(move={"split": 0.21}, controller={"kp": r["kp"], "ki": r["ki"], "kd": r["kd"]}))
    assert sim["gain_margin"] == pytest.approx(r["gain_margin"], rel=1e-9)
    assert sim["phase_margin_deg"] == pytest.approx(r["phase_margin_deg"], rel=1e-9)
    assert sim["rms_error"] == pytest.approx(r["objective"], rel=1e-9)
    # python-control, on the same sampled open loop
    d = B.discrete_plant(B.traced_values(S.make(), jnp.float64), B.static_of(S.make()), jnp.float64)
    DT = 1e-3
    Gp = control.ss(np.asarray(d.Ad), np.asarray(d.Bd)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)), DT)
    kp, ki, kd = r["kp"], r["ki"], r["kd"]
    Cz = control.tf([kp], [1], DT) + control.tf([ki * DT, 0], [1, -1], DT) + control.tf([kd, -kd], [DT, 0], DT)
    gm, pm, *_ = control.stability_margins(Cz * Gp)
    assert max(gm, 1 / gm) >= 2.0 and pm >= 30.0
    assert gm == pytest.approx(r["gain_margin"], rel=1e-6) and pm == pytest.approx(r["phase_margin_deg"], rel=1e-6)
    poles = np.asarray(control.poles(control.feedback(Cz * Gp, 1)))
    assert np.max(np.abs(poles)) == pytest.approx(r["spectral_radius"], rel=1e-7)


@pytest.mark.filterwarnings("ignore:stability_margins")
def test_a_lower_gain_margin_is_a_factor_down_and_meets_the_constraint_as_such():
    """A conditionally stable loop (the EKF case's tuned gains of results/tuning, stop 33) has two phase
    crossovers, a lower margin of 0.0506 and an upper one of 19.75: the loop is stable for gains scaled by a
    factor between them (checked by its poles, and against python-control's list of margins). The margin
    reported is the one nearest 1 on a log scale, as python-control's; the constraint takes it as a factor
    either way: a lower margin of 0.0506 is a 19.75x drop, which meets gm >= 2 (read as gm >= 2 alone it had
    been a violation, and the tuner's descent had stopped where the two margins tied)."""
    control = pytest.importorskip("control")
    specs = S.make()
    d = B.discrete_plant(B.traced_values(specs, jnp.float64), B.static_of(specs), jnp.float64)
    DT, gains = 1e-3, (36.70829899438045, 1749.3380153798425, 1.2231525407922401)
    Gp = control.ss(np.asarray(d.Ad), np.asarray(d.Bd)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)), DT)
    kp, ki, kd = gains
    Cz = control.tf([kp], [1], DT) + control.tf([ki * DT, 0], [1, -1], DT) + control.tf([kd, -kd], [DT, 0], DT)
    every = np.sort(np.asarray(control.stability_margins(Cz * Gp, returnall=True)[0]))
    lower, upper = every[(every > 1e-3) & (every < 1)].max(), every[every > 1].min()
    assert lower == pytest.approx(0.0506, rel=2e-3) and upper == pytest.approx(19.75, rel=2e-3), every

    def radius(scale):
        g = PID.PIDGains(*(scale * np.asarray(gains)))
        return float(CL.stability(d.Ad, d.Bd, g, DT, 0.0).spectral_radius)

    # the margins are where the loop turns unstable, scaling every gain by one factor (L scales with it)
    assert radius(1.0) < 1 and radius(1.01 * lower) < 1 < radius(0.99 * lower)
    assert radius(0.99 * upper) < 1 < radius(1.01 * upper)
    mg = CL.margins(d.Ad, d.Bd, PID.PIDGains(*gains), DT, 0.0)
    assert float(mg.gain_margin) in (pytest.approx(lower, rel=1e-6), pytest.approx(upper, rel=1e-6))
    # as a factor either way both read 19.75, and meet the constraint; a lower margin of 0.7 (a 1.43x drop)
    # does not, nor does an upper one of 1.5
    tun = Tn.Tuning(B.static_of(specs), ("kp", "ki", "kd"), min_gain_margin=2.0, min_phase_margin=0.0)
    ev = {"spectral_radius": jnp.float64(0.99), "phase_margin": jnp.float64(60.0), "peak_control": 0.0,
          "runs_ok": True}
    for gm, ok in ((lower, True), (upper, True), (0.7, False), (1.5, False), (0.45, True), (np.inf, True)):
        assert bool(Tn.feasible(tun, {**ev, "gain_margin": jnp.float64(gm)})) is ok, gm
    assert float(Tn.margin_factor(lower)) == pytest.approx(1 / lower)
    # the worst over robust variants is the margin nearest 1 (the smallest would call 0.05 worse than 2.5)
    assert float(Tn.nearest_one(jnp.array([0.05, 2.5, 30.0]))) == 2.5
    assert float(Tn.nearest_one(jnp.array([0.6, 2.5]))) == 0.6
    assert np.isnan(float(Tn.nearest_one(jnp.array([2.5, np.nan]))))


def test_a_start_outside_the_search_box_is_moved_onto_it_with_a_warning():
    """The first start is the given point; a value outside the box (``--kd 0``
    in log space, a huge ``--kp``) starts on the box's edge, and the report
    says so: it had started there without a word."""
    xs, warnings = answers.tune_starts(("kp", "ki", "kd"), np.array([2e6, 200.0, 0.0]), 4, seed=0)
    lo, hi = np.array([Tn.PARAMS[n].box for n in ("kp", "ki", "kd")]).T
    np.testing.assert_array_equal(xs[0], [1e6, 200.0, 1e-5])
    assert xs.shape == (4, 3) and np.all((xs >= lo) & (xs <= hi))
    assert warnings == [
        "the first start is not the given --kp 2e+06: it is outside kp's search box [0.01, 1e+06] (log-spaced), so "
        "that start is at 1e+06",
        "the first start is not the given --kd 0: it is outside kd's search box [1e-05, 1000] (log-spaced), so that "
        "start is at 1e-05"]
    # inside the box: the given point itself, no warning; the drawn starts do not depend on the first
    xs2, w2 = answers.tune_starts(("kp", "ki", "kd"), np.array([50.0, 200.0, 0.2]), 4, seed=0)
    assert w2 == [] and xs2[0].tolist() == [50.0, 200.0, 0.2]
    np.testing.assert_array_equal(xs2[1:], xs[1:])


def test_a_signed_objective_is_minimised_by_its_magnitude():
    """final_error is signed (-0.042 mm for the paper's move and gains): the tuner's objective is the
    mean of its magnitude. The signed mean had ranked by log of a negative number (NaN) and its
    multiplicative penalty had rewarded a violated constraint: `tune --objective final_error` ended at
    its start with status ok."""
    base = S.make()
    sim = answers.simulate(base)
    assert sim["final_error"] < 0
    tun = Tn.Tuning(B.static_of(base), ("kp", "ki", "kd"), objective="final_error", train=(0,))
    v0 = B.traced_values(base, jnp.float64)
    x = jnp.array([float(v0[Tn.PARAMS[n].field]) for n in ("kp", "ki", "kd")])
    obj = float(jax.jit(lambda x: Tn.evaluate(tun, v0, x, tun.train)["objective"])(x))
    assert obj == pytest.approx(abs(sim["final_error"]), rel=1e-12)
    assert Tn.objective_label("final_error") == "|final_error|" and Tn.objective_label("rms_error") == "rms_error"


@pytest.mark.parametrize("argv,needle", [
    (["tune", "--tune", "kp,zz"], "'zz' must be one of kp, ki, kd, tf, q, split, shape"),
    (["tune", "--tune", "q"], "q is the EKF's; it has no effect without --feedback ekf"),
    (["tune", "--robust", "mass=1,2"], "--robust = 'mass=1,2': must be NAME=V1,V2,..."),
    (["tune", "--robust", "inertia=0,1"], "--robust inertia = 0.0: must be a finite number > 0"),
    (["tune", "--min-gain-margin", "0.5"], "--min-gain-margin = 0.5: must be > 1"),
    (["tune", "--objective", "settling_time"], "--objective = 'settling_time': must be one of"),
    (["tune", "--starts", "0"], "--starts = 0: must be an integer in [1, 2**31)"),
    (["tune", "--u-limit", "-1"], "--u-limit = -1.0: must be a finite number >= 0"),
    (["tune", "--plan", "optimum", "--tune", "kp,split"], "split and shape are the three-stage plan's (--family "
                                                          "three-stage, --plan split); --plan = 'optimum' fixes them"),
    # the family named, not the plan (the default, split, had been advised)
    (["tune", "--family", "trapezoid", "--tune", "split"], "--family = 'trapezoid' has none"),
    (["tune", "--robust-mode", "mean"], "--robust-mode = 'mean': has no effect without --robust"),
    (["tune", "--start-seed", "-1"], "--start-seed = -1: must be an integer in [0, 2**63)"),
    (["tune", "--robust", "inertia=1,1"], "--robust inertia = 1,1: name each variant once"),
    # seeds have no effect on the default loop (an exact encoder): one run stands for every seed
    (["tune", "--seeds", "8"], "--seeds = 8: has no effect on a loop that draws no noise"),
    (["tune", "--holdout", "4"], "--holdout = 4: has no effect on a loop that draws no noise"),
    # out of range is said as such, with or without noise (it had read "has no effect")
    (["tune", "--seeds", "-2"], "--seeds = -2: must be an integer in [1, 2**31)"),
    (["tune", "--holdout", "-1"], "--holdout = -1: must be an integer in [0, 2**31)"),
    # one variant is a plant, not a range: worst and mean over it are its run
    (["tune", "--robust", "inertia=0.7"], "--robust inertia = 0.7: one variant is a plant, not a range: give "
                                          "--inertia-scale 0.7 instead"),
    (["tune", "--starts", "1", "--start-seed", "5"], "--start-seed = 5: has no effect with --starts 1"),
    (["tune", "--distance", "0"], "--distance = 0: a zero move without a load or noise leaves every tracking"),
])
def test_tune_bad_input_one_line_exit_2(capsys, argv, needle):
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
def test_tuning_quick_study(tmp_path, interrupted_then_resumed):
    """The tuning study's quick form, interrupted after its first part and resumed: the
    gradient-tuned gains and the grid's best on the same objective and constraints."""
    import pandas as pd

    out = tmp_path / "t"
    rc, text, err = interrupted_then_resumed("study", "tuning", "--quick", "--out", str(out), "--no-progress")
    assert rc == 0, err
    cases = pd.read_csv(out / "cases.csv")
    assert set(zip(cases["case"], cases["method"])) == {("encoder", "gradient"), ("encoder", "grid"),
                                                         ("joint", "gradient")}
    assert cases["feasible"].all()
    # the gain margin a factor either way (below 1: a lower margin)
    assert (np.abs(np.log(cases["gain_margin"])) >= np.log(2.0)).all() and (cases["phase_margin"] >= 30.0).all()
    assert (cases["spectral_radius"] < 1.0).all()
    # both quick cases feed the PID the encoder: no noise, so nothing is held out (as tune reports it); the
    # column had repeated the training run's objective
    assert cases["holdout_objective"].isna().all() and "nothing held out: no noise" in text, text
    assert cases["q"].isna().all()  # neither quick case has a filter
    starts = pd.read_csv(out / "starts.csv")
    tuned = starts[(starts["status"] == 0) & starts["start_feasible"]]
    assert len(tuned) >= 2  # the base point of each case is feasible
    # a start that was feasible ends no worse (the merit keeps the best iterate; an infeasible start may end
    # higher, where the constraints are met)
    assert (tuned["objective"] <= tuned["start_objective"] * (1 + 1e-12)).all()
    pareto = pd.read_csv(out / "pareto.csv")
    assert list(pareto["split"]) == [0.2, 0.4] and (pareto["peak_acceleration"].diff().dropna() < 0).all()
    for fig in ("convergence_encoder.png", "grid_encoder.png", "pareto.png"):
        assert (out / fig).is_file()


def test_the_tuning_studys_judges_evaluate_the_tuned_loop_its_q_included():
    """The ekf case tunes the filter's q beside the gains: the held-out objective of its `cases` row is the
    tuned loop's, q included, as plain loops over the held-out seeds give it (it had been computed with the
    default q, a loop that no start tuned: 0.0182 mm where the tuned loop's is 0.0149 in results/tuning). The
    joint case's split goes to the judges the same way; the encoder case tunes the gains alone."""
    from jaxtraj import study as St
    from jaxtraj.study import tuning as TS

    _, cfg, _ = St.load_study("tuning", quick=True)
    rep = {"kp": 60.0, "ki": 250.0, "kd": 0.3, "q": 0.03, "split": 0.3}
    assert TS._tuned_fields("ekf", rep) == ((60.0, 250.0, 0.3), {"filter.q": [0.03]})
    assert TS._tuned_fields("joint", rep) == ((60.0, 250.0, 0.3), {"move.split": [0.3]})
    assert TS._tuned_fields("encoder", rep) == ((60.0, 250.0, 0.3), None)
    specs = TS._specs(cfg, "ekf")
    _, hold = TS._seeds(cfg, specs)
    assert len(hold) == cfg["tune"]["holdout"] >= 2

    def plain(q):  # the mean RMS error of the EKF-fed loop over the held-out seeds, one loop each
        at = {"controller.kp": 60.0, "controller.ki": 250.0, "controller.kd": 0.3, "filter.q": q}
        return np.mean([float(B.run_one(S.replace(specs, {**at, "seeds.first": k}), paths=("ekf",))["ekf"][0]
                              .rms_error) for k in hold])

    gains, extra = TS._tuned_fields("ekf", rep)
    h, _ = TS._judge(cfg, "ekf", [gains], extra)
    want = plain(0.03)
    assert h[0] == pytest.approx(want, rel=1e-12)
    assert abs(plain(float(S.get(specs, "filter.q"))) - want) > 1e-3 * want  # the default q's loop is another one


def test_where_no_start_is_feasible_the_least_bad_is_the_end_nearest_feasibility():
    """``tune --objective peak_control --u-limit 5`` had reported as "the least bad" start 4, an unstable loop
    (spectral radius 1.02) with no objective, picked by its objective at the start of its descent; the base
    point's stable end was nearer. The ends rank: finite, then stable, then the least sum of exact violations
    (the descent's merit), then the objective."""
    import pandas as pd

    from jaxtraj import status

    tun = Tn.Tuning(B.static_of(S.make()), ("kp", "ki", "kd"), "peak_control", 2.0, 30.0, 5.0)
    table = pd.DataFrame({
        "start_objective": [1.0, 40.0, 40.0, 40.0, 2.0],
        "objective": [np.nan, 5.29, 6.0, 5.29, np.nan],
        "spectral_radius": [1.02, 0.99997, 0.9, 0.99997, np.nan],
        "gain_margin": [0.46, 1823.7, 3.0, 1823.7, np.nan],
        "phase_margin": [-6.25, 28.9, 40.0, 20.0, np.nan],
        "peak_control": [40.0, 5.29, 6.0, 5.29, np.nan],
        "status": [status.UNSTABLE, status.INFEASIBLE, status.INFEASIBLE, status.INFEASIBLE, status.NONFINITE],
    })
    # row 1: 5.8 % over the limit, 3.7 % short of the phase margin (0.095); row 2: 20 % over (0.2); row 3: 5.8 %
    # and 33 % (0.39); row 0 unstable, row 4 not finite
    assert answers._least_bad(tun, table) == 1
    assert answers._least_bad(tun, table.iloc[[0, 2, 4]].reset_index(drop=True)) == 1  # stable before unstable
    assert answers._least_bad(tun, table.iloc[[0, 4]].reset_index(drop=True)) == 0  # unstable before non-finite
    assert int(np.argmin(table["start_objective"])) == 0  # the old pick
