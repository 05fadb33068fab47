"""PID (eqs. 34-36) and the closed loop: a plain NumPy simulation of the same
discrete loop to 1e-9, incremental = positional while unsaturated, the output
band, anti-windup, vmap = loop, divergence flagged, bad input."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import cont2discrete

from jaxtraj import closed_loop as CL
from jaxtraj import pid as PID
from jaxtraj import plant as Pl
from jaxtraj import profile as P
from jaxtraj import status

DT = 1e-3
PROF = P.three_stage_split(2.0, 120.0, 0.21)
A, B = Pl.state_space(Pl.paper_servo())
DISC = Pl.discretize(A, B, DT)
GAINS = PID.PIDGains(jnp.asarray(2.0), jnp.asarray(5.0), jnp.asarray(0.02))
OPTS = CL.LoopOptions(dt=DT, n_steps=2500)
_sim = jax.jit(CL.simulate, static_argnames=("pid_opts", "opts", "record"))


def _numpy_loop(gains, form="incremental", u_min=-np.inf, u_max=np.inf, n=2500, tf=0.0):
    """The same loop written plainly: positional or incremental PID, ZOH plant."""
    Ad, Bd = np.asarray(DISC.Ad), np.asarray(DISC.Bd)
    kp, ki, kd = (float(g) for g in gains)
    t = np.arange(n) * DT
    r = np.asarray(P.evaluate(PROF, t).position)
    x = np.zeros(2)
    integral = e1 = d_prev = u_prev = 0.0
    es, us = [], []
    for k in range(n):
        e = r[k] - x[0]
        d = (tf * d_prev + kd * (e - e1)) / (tf + DT)
        if form == "positional":
            integral += ki * DT * e
            u = kp * e + integral + d
        else:
            u = u_prev + kp * (e - e1) + ki * DT * e + (d - d_prev)
        u = min(max(u, u_min), u_max)
        u_prev, e1, d_prev = u, e, d
        x = Ad @ x + Bd @ np.array([u, 0.0])
        es.append(e)
        us.append(u)
    return np.array(es), np.array(us)


@pytest.mark.parametrize("form", PID.FORMS)
def test_closed_loop_equals_plain_numpy_loop(form):
    m, tr = _sim(PROF, DISC.Ad, DISC.Bd, GAINS, PID.PIDOptions(form=form, tf=0.002), OPTS, record="trajectory")
    e, u = _numpy_loop(GAINS, form, tf=0.002)
    np.testing.assert_allclose(np.asarray(tr.error), e, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(tr.control), u, rtol=0, atol=1e-9)
    assert float(m.rms_error) == pytest.approx(math.sqrt(np.mean(e**2)), rel=1e-9)
    assert float(m.max_error) == pytest.approx(np.max(np.abs(e)), rel=1e-9)
    assert float(m.peak_control) == pytest.approx(np.max(np.abs(u)), rel=1e-9)
    assert float(m.control_effort) == pytest.approx(np.sum(u**2) * DT, rel=1e-9)
    assert int(m.status) == status.OK


@pytest.mark.parametrize("gains,n,case", [((2.0, 5.0, 0.02), 2500, "unsettled"), ((50.0, 200.0, 0.2), 4000, "settled"),
                                          ((2.0, 5.0, 0.02), 2000, "no sample after the move")])
def test_settling_time_is_when_the_error_last_came_into_the_band_or_inf(gains, n, case):
    """The plain loop's settling time: after the move, the time at which |e| came into the 0.01 mm band
    for the last time; inf when it is still outside at the last sample (not the window's length, which
    would read as a settling time), also when no sample follows the move."""
    gains = PID.PIDGains(*(jnp.asarray(g) for g in gains))
    opts = CL.LoopOptions(dt=DT, n_steps=n)
    m, _ = _sim(PROF, DISC.Ad, DISC.Bd, gains, PID.PIDOptions(), opts, record="trajectory")
    e, _ = _numpy_loop(gains, n=n)
    t = np.arange(n) * DT
    out = (t > 2.0) & (np.abs(e) > opts.settle_band)
    # the last sample decides, after the move or not: with none after it, a loop off the band at the
    # move's end has not settled either (it read 0, "settled at once")
    off = np.abs(e[-1]) > opts.settle_band
    want = math.inf if off else t[np.flatnonzero(out)[-1]] + DT - 2.0 if out.any() else 0.0
    assert float(m.settling_time) == pytest.approx(want, rel=0, abs=1e-12)
    assert int(m.status) == status.OK
    # each case is the one it is named for
    assert {"unsettled": want == math.inf, "settled": 0 < want < 2.0,
            "no sample after the move": not (t > 2.0).any() and want == math.inf}[case]


def test_incremental_equals_positional_while_unsaturated():
    a = _sim(PROF, DISC.Ad, DISC.Bd, GAINS, PID.PIDOptions(form="positional"), OPTS, record="trajectory")[1]
    b = _sim(PROF, DISC.Ad, DISC.Bd, GAINS, PID.PIDOptions(form="incremental"), OPTS, record="trajectory")[1]
    np.testing.assert_allclose(np.asarray(a.control), np.asarray(b.control), rtol=0, atol=1e-9)


@pytest.mark.parametrize("form", PID.FORMS)
@pytest.mark.parametrize("aw", PID.ANTIWINDUP)
def test_output_never_leaves_the_band(form, aw):
    o = PID.PIDOptions(form=form, antiwindup=aw, u_min=-1.0, u_max=1.5, kb=50.0)
    g = PID.PIDGains(jnp.asarray(20.0), jnp.asarray(50.0), jnp.asarray(0.1))
    m, tr = _sim(PROF, DISC.Ad, DISC.Bd, g, o, OPTS, record="trajectory")
    u = np.asarray(tr.control)
    assert u.min() >= -1.0 and u.max() <= 1.5
    assert float(m.saturated_share) > 0


@pytest.mark.parametrize("form,aw", [("positional", "clamp"), ("positional", "backcalc"), ("incremental", "clamp")])
def test_antiwindup_lowers_overshoot_after_saturation(form, aw):
    g = PID.PIDGains(jnp.asarray(5.0), jnp.asarray(40.0), jnp.asarray(0.0))
    opts = CL.LoopOptions(dt=DT, n_steps=4000)
    lim = dict(u_min=-36.0, u_max=36.0)  # the cruise needs about 39 V: saturates for most of the move
    wound = _sim(PROF, DISC.Ad, DISC.Bd, g, PID.PIDOptions(form=form, antiwindup="none", **lim), opts)
    saved = _sim(PROF, DISC.Ad, DISC.Bd, g, PID.PIDOptions(form=form, antiwindup=aw, kb=20.0, **lim), opts)
    assert float(wound.saturated_share) > 0.3
    assert float(saved.overshoot) < 0.5 * float(wound.overshoot), (float(saved.overshoot), float(wound.overshoot))


def test_vmap_over_gains_equals_python_loop():
    kps = jnp.array([0.5, 2.0, 8.0])
    kis = jnp.array([0.0, 5.0, 20.0])
    kds = jnp.array([0.0, 0.02, 0.05])
    f = lambda kp, ki, kd: _sim(PROF, DISC.Ad, DISC.Bd, PID.PIDGains(kp, ki, kd), PID.PIDOptions(), OPTS)  # noqa: E731
    batched = jax.jit(jax.vmap(f))(kps, kis, kds)
    for i in range(3):
        one = f(kps[i], kis[i], kds[i])
        for a, b in zip(batched, one):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(b), rtol=1e-12, atol=1e-15)


def test_unstable_gains_are_flagged_and_the_batch_goes_on():
    # a huge proportional gain with this sample time is unstable
    kps = jnp.array([2.0, 5e4])
    f = lambda kp: _sim(PROF, DISC.Ad, DISC.Bd, PID.PIDGains(kp, jnp.asarray(0.0), jnp.asarray(0.0)),  # noqa: E731
                        PID.PIDOptions(), OPTS)
    m = jax.jit(jax.vmap(f))(kps)
    assert np.asarray(m.status).tolist() == [status.OK, status.DIVERGED]
    assert np.isfinite(float(m.rms_error[0])) and math.isnan(float(m.rms_error[1]))


def test_nan_parameter_is_flagged_nonfinite_not_diverged():
    """A NaN gain inside a batch never leaves a bound (NaN compares false):
    status 2 (non-finite), metrics NaN, the other rows untouched."""
    f = lambda kp: CL.simulate(PROF, DISC.Ad, DISC.Bd, PID.PIDGains(kp, 5.0, 0.02), PID.PIDOptions(), OPTS)  # noqa: E731
    m = jax.jit(jax.vmap(f))(jnp.array([2.0, jnp.nan]))
    assert np.asarray(m.status).tolist() == [status.OK, status.NONFINITE]
    assert np.isfinite(float(m.rms_error[0])) and np.isnan(float(m.rms_error[1]))


def test_encoder_noise_uses_the_key_and_feedforward_tracks_better():
    opts = dict(pid_opts=PID.PIDOptions(), record="metrics")
    noisy = CL.LoopOptions(dt=DT, n_steps=2500, noise=0.05)
    a = _sim(PROF, DISC.Ad, DISC.Bd, GAINS, opts=noisy, key=jax.random.PRNGKey(0), **opts)
    b = _sim(PROF, DISC.Ad, DISC.Bd, GAINS, opts=noisy, key=jax.random.PRNGKey(0), **opts)
    c = _sim(PROF, DISC.Ad, DISC.Bd, GAINS, opts=noisy, key=jax.random.PRNGKey(1), **opts)
    assert float(a.rms_error) == float(b.rms_error) != float(c.rms_error)
    Hm, N1, _ = Pl.first_order(Pl.paper_servo())
    kv, ka = PID.inverse_model_feedforward(Hm, N1)
    base = _sim(PROF, DISC.Ad, DISC.Bd, GAINS, PID.PIDOptions(), OPTS)
    ff = _sim(PROF, DISC.Ad, DISC.Bd, GAINS, PID.PIDOptions(kv=float(kv), ka=float(ka)), OPTS)
    assert float(ff.rms_error) < 0.2 * float(base.rms_error)


@pytest.mark.parametrize("gains,opts,match", [
    (PID.PIDGains(math.nan, 1.0, 0.0), PID.PIDOptions(), "gains.kp = nan"),
    (PID.PIDGains(1.0, math.inf, 0.0), PID.PIDOptions(), "gains.ki = inf"),
    (PID.PIDGains(1.0, 1.0, 0.0), PID.PIDOptions(u_min=2.0, u_max=1.0), "u_min = 2, u_max = 1: the saturation band"),
    (PID.PIDGains(1.0, 1.0, 0.0), PID.PIDOptions(tf=-1.0), "tf = -1"),
    (PID.PIDGains(1.0, 1.0, 0.0), PID.PIDOptions(form="velocity"), "form = 'velocity'"),
    (PID.PIDGains(1.0, 1.0, 0.0), PID.PIDOptions(antiwindup="reset"), "antiwindup = 'reset'"),
])
def test_bad_gains_and_options(gains, opts, match):
    with pytest.raises(ValueError, match=match):
        PID.check_gains(gains, opts, DT)
    with pytest.raises(ValueError, match="dt = 0"):
        PID.check_gains(PID.PIDGains(1.0, 1.0, 0.0), PID.PIDOptions(), 0.0)


@pytest.mark.parametrize("pid_opts,opts,match", [
    # a misspelt option had run another controller without a word (the measurement's derivative here)
    (PID.PIDOptions(derivative="Error"), OPTS, "derivative = 'Error': must be one of"),
    (PID.PIDOptions(form="Positional"), OPTS, "form = 'Positional': must be one of"),
    (PID.PIDOptions(antiwindup="clamped"), OPTS, "antiwindup = 'clamped': must be one of"),
    (PID.PIDOptions(u_min=10.0, u_max=-10.0), OPTS, "u_min = 10, u_max = -10: the saturation band"),
    # these had given metrics with status OK (an RMS of 0 for a negative dt, NaN for no step)
    (PID.PIDOptions(), CL.LoopOptions(dt=-1e-3), "dt = -0.001: must be a finite number > 0"),
    (PID.PIDOptions(), CL.LoopOptions(n_steps=0), "n_steps = 0: must be a whole number >= 1"),
    (PID.PIDOptions(), CL.LoopOptions(n_steps=2500.7), "n_steps = 2500.7: must be a whole number >= 1"),
    (PID.PIDOptions(), CL.LoopOptions(n_steps=jnp.asarray(-3)), r"n_steps = -3.0: must be a whole number >= 1"),
    # a string had been read as a number ("2500") or failed in Python's words ("could not convert string")
    (PID.PIDOptions(), CL.LoopOptions(n_steps="2500"), "n_steps = '2500': must be a whole number >= 1"),
    (PID.PIDOptions(), CL.LoopOptions(n_steps="abc"), "n_steps = 'abc': must be a whole number >= 1"),
    (PID.PIDOptions(), CL.LoopOptions(n_steps=[2500]), r"n_steps = \[2500\]: must be a whole number >= 1"),
    (PID.PIDOptions(), CL.LoopOptions(noise=-0.1), "noise = -0.1: must be a finite number >= 0"),
    (PID.PIDOptions(), CL.LoopOptions(diverge=0.0), "diverge = 0: must be a finite number > 0"),
])
def test_a_direct_call_with_a_bad_option_fails_at_once_naming_it(pid_opts, opts, match):
    with pytest.raises(ValueError, match=match):
        CL.simulate(PROF, DISC.Ad, DISC.Bd, GAINS, pid_opts, opts)


@pytest.mark.parametrize("f", [CL.margins, CL.stability, CL.open_loop])
def test_the_frequency_tools_refuse_a_sample_time_that_is_not_positive(f):
    # margins at dt = 0 had raised ZeroDivisionError (pi / dt) and a negative dt had given margins
    for dt, match in ((0.0, "dt = 0: must be a finite number > 0"), (-1e-3, "dt = -0.001"), (math.nan, "dt = nan")):
        with pytest.raises(ValueError, match=match):
            f(DISC.Ad, DISC.Bd, GAINS, dt)
    with pytest.raises(ValueError, match="tf = -0.1: must be a finite number >= 0"):
        f(DISC.Ad, DISC.Bd, GAINS, 1e-3, tf=-0.1)


def test_the_loop_runs_in_the_plants_dtype_whatever_the_plans_and_gains():
    """A float64 plan with a float32 plant (or float32 gains with a float64 one) had met a scan carry of two
    dtypes, a cryptic TypeError; the plan, the input matrix and the gains take the plant's dtype (a first
    fix had refused a float32 plan with a float64 plant, which ran before: a diff review)."""
    prof32 = P.three_stage_split(jnp.float32(2.0), jnp.float32(120.0), jnp.float32(0.21))
    Ad32, Bd32 = DISC.Ad.astype(jnp.float32), DISC.Bd.astype(jnp.float32)
    ref = CL.simulate(PROF, DISC.Ad, DISC.Bd, GAINS, opts=OPTS)
    for prof, Ad, Bd, gains, dtype, rel in (
            (prof32, Ad32, Bd32, PID.PIDGains(2.0, 5.0, 0.02), jnp.float32, 1e-3),  # Python gains
            (PROF, Ad32, Bd32, GAINS, jnp.float32, 1e-3),  # a float64 plan, float64 gains, a float32 plant
            (prof32, DISC.Ad, DISC.Bd, PID.PIDGains(*(jnp.float32(g) for g in GAINS)), jnp.float64, 1e-6),
            (PROF, DISC.Ad, Bd32, GAINS, jnp.float64, 1e-6)):  # the input matrix takes the plant's dtype too
        m = CL.simulate(prof, Ad, Bd, gains, opts=OPTS)
        assert m.rms_error.dtype == dtype and int(m.status) == status.OK
        assert float(m.rms_error) == pytest.approx(float(ref.rms_error), rel=rel)  # rounding of the inputs only
    # a step count in any whole spelling is the same run
    for n in (2500.0, np.int64(2500), jnp.asarray(2500)):
        m = CL.simulate(PROF, DISC.Ad, DISC.Bd, GAINS, opts=OPTS._replace(n_steps=n))
        assert float(m.rms_error) == float(CL.simulate(PROF, DISC.Ad, DISC.Bd, GAINS,
                                                       opts=OPTS._replace(n_steps=2500)).rms_error)


def test_integer_gains_become_floats():
    m = _sim(PROF, DISC.Ad, DISC.Bd, PID.PIDGains(10, 20, 0), PID.PIDOptions(), OPTS)
    assert int(m.status) == status.OK and np.isfinite(float(m.rms_error))


@pytest.mark.parametrize("kp,ki,kd,tf", [(2.0, 5.0, 0.02, 0.0), (20.0, 50.0, 0.1, 0.002), (5e4, 0.0, 0.0, 0.0),
                                         (3.0, 0.0, 0.01, 0.001), (400.0, 2000.0, 0.0, 0.0),
                                         # no derivative action beside a filter: its mode is no pole of the loop
                                         # (it had been 0.998 = tf / (tf + dt), the loop's slowest)
                                         (5.0, 0.0, 0.0, 0.5), (20.0, 50.0, 0.0, 0.002)])
def test_closed_loop_poles_equal_python_control(kp, ki, kd, tf):
    control = pytest.importorskip("control")  # a test extra: installed by `pip install -e .[test]`
    st = CL.stability(DISC.Ad, DISC.Bd, PID.PIDGains(kp, ki, kd), DT, tf)
    Gp = control.ss(np.asarray(DISC.Ad), np.asarray(DISC.Bd)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)), DT)
    # the terms the controller has (a zero term's denominator would add its pole to the reference's realisation)
    Cz = control.tf([kp], [1], DT)
    Cz = Cz + control.tf([ki * DT, 0], [1, -1], DT) if ki else Cz
    Cz = Cz + control.tf([kd, -kd], [tf + DT, -tf], DT) if kd else Cz
    ref = np.asarray(control.poles(control.feedback(Cz * Gp, 1)))
    got = np.asarray(st.poles)
    ref = ref[np.abs(ref) > 1e-9]  # python-control keeps or drops the poles at 0 by its own realisation
    for p in ref:  # every pole of 1 + C G = 0 is ours
        assert np.min(np.abs(got - p)) < 1e-7, (p, got)
    extra = [g for g in got if np.min(np.abs(ref - g)) > 1e-7] if len(ref) else list(got)
    assert all(abs(g) < 1e-9 for g in extra), extra  # and the rest lie at 0
    assert float(st.spectral_radius) == pytest.approx(np.max(np.abs(ref)), rel=1e-9)
    # stable exactly when a simulation stays bounded
    m = _sim(PROF, DISC.Ad, DISC.Bd, PID.PIDGains(kp, ki, kd), PID.PIDOptions(tf=tf), OPTS)
    assert bool(st.stable) == (int(m.status) == status.OK)


@pytest.mark.filterwarnings("ignore:stability_margins")  # python-control's own method switch
@pytest.mark.parametrize("kp,ki,kd,tf", [(2.0, 0.0, 0.02, 0.0), (50.0, 0.0, 0.2, 0.0), (20.0, 50.0, 0.1, 0.002),
                                         (50.0, 200.0, 0.2, 0.0), (200.0, 1000.0, 1.0, 0.0)])
def test_margins_equal_python_control(kp, ki, kd, tf):
    control = pytest.importorskip("control")
    mg = jax.jit(CL.margins)(DISC.Ad, DISC.Bd, PID.PIDGains(kp, ki, kd), DT, tf)
    Gp = control.ss(np.asarray(DISC.Ad), np.asarray(DISC.Bd)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)), DT)
    Cz = (control.tf([kp], [1], DT) + control.tf([ki * DT, 0], [1, -1], DT)
          + control.tf([kd, -kd], [tf + DT, -tf], DT))
    gm, pm, _, wpc, wgc, _ = control.stability_margins(Cz * Gp)
    assert float(mg.gain_margin) == pytest.approx(gm, rel=1e-7)
    assert float(mg.phase_margin) == pytest.approx(pm, rel=1e-7)
    assert float(mg.phase_crossover) == pytest.approx(wpc, rel=1e-7)
    assert float(mg.gain_crossover) == pytest.approx(wgc, rel=1e-7)


@pytest.mark.filterwarnings("ignore:stability_margins")
@pytest.mark.parametrize("dt,kp", [(1e-5, 0.1), (1e-4, 0.1), (1e-3, 1e-5), (1e-3, 1e-8)])
def test_a_gain_crossover_below_the_grid_is_found(dt, kp):
    """The plant integrates, so |L| grows without bound as w -> 0 and a low gain's crossover (about
    1.95 kp rad/s here) can lie below the grid's first frequency, 1e-6 of Nyquist: it had read "no
    crossover", an infinite phase margin, for a stable loop (kp 0.1 at dt = 1e-5, a kernel review).
    python-control misses it too; the reference is the definition, |L| = 1 by brentq on L evaluated
    directly, (e^{jw dt} I - Ad)^{-1} b, with the phase margin 180 + arg L there."""
    from scipy.optimize import brentq

    d = Pl.discretize(*Pl.state_space(Pl.paper_servo()), dt)
    mg = jax.jit(CL.margins)(d.Ad, d.Bd, PID.PIDGains(kp, 0.0, 0.0), dt)
    Ad, b = np.asarray(d.Ad), np.asarray(d.Bd)[:, 0]

    def L(w):
        return kp * np.linalg.solve(np.exp(1j * w * dt) * np.eye(len(b)) - Ad, b)[0]

    wgc = brentq(lambda w: abs(L(w)) - 1.0, 1e-12, np.pi / dt * 1e-3, xtol=1e-300, rtol=4 * np.finfo(float).eps)
    assert float(mg.gain_crossover) == pytest.approx(wgc, rel=1e-9)
    assert float(mg.phase_margin) == pytest.approx(np.degrees(np.angle(L(wgc))) + 180.0, rel=1e-9)


@pytest.mark.parametrize("dt,inertia,kp,ki,kd", [(1e-2, 0.1, 187.0, 374.0, 0.0), (1e-2, 0.1, 97.7, 4196.0, 0.0),
                                                 (1e-3, 0.01, 30.0, 60.0, 0.0), (1e-3, 1.0, 50.0, 200.0, 0.2)])
def test_the_gain_margin_is_where_scaled_gains_go_unstable_a_crossover_at_nyquist_included(dt, inertia, kp, ki, kd):
    """With a sample time slow against the servo, the phase reaches -180 deg only at Nyquist, z = -1, where L is
    real and negative: no sign change of Im L inside the band, and the margin had been inf for a loop 0.3 %
    from unstable (a review: dt 1e-2 at a tenth of the inertia). The reference is the definition: the gains
    times the margin put a closed-loop pole on the unit circle (the spectral radius of the poles crosses 1
    there, to 1e-6), and at Nyquist the margin is 1/|L(-1)| of python-control's own transfer function.
    python-control's stability_margins leaves z = -1 out of its crossings (an angle in [0, pi)), so it is
    not the reference here; the last case, whose crossover lies inside the band, is as it reports."""
    control = pytest.importorskip("control")
    A, B = Pl.state_space(Pl.paper_servo()._replace(Bm=Pl.paper_servo().Bm * inertia))
    d = Pl.discretize(A, B, dt)
    g = PID.PIDGains(kp, ki, kd)
    mg = jax.jit(CL.margins)(d.Ad, d.Bd, g, dt)
    gm = float(mg.gain_margin)
    assert np.isfinite(gm) and gm > 1

    def radius(k):
        return float(CL.stability(d.Ad, d.Bd, PID.PIDGains(kp * k, ki * k, kd * k), dt).spectral_radius)

    assert radius(1.0) < 1 and radius(gm * (1 - 1e-6)) < 1 < radius(gm * (1 + 1e-6)), (gm, radius(gm))
    Gp = control.ss(np.asarray(d.Ad), np.asarray(d.Bd)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)), dt)
    Cz = control.tf([kp], [1], dt) + control.tf([ki * dt, 0], [1, -1], dt) + control.tf([kd, -kd], [dt, 0], dt)
    at_nyquist = complex(control.evalfr(Cz * Gp, -1.0))
    if float(mg.phase_crossover) == pytest.approx(math.pi / dt, rel=1e-12):
        assert at_nyquist.real < 0 and gm == pytest.approx(1 / abs(at_nyquist), rel=1e-9)
    else:
        assert gm == pytest.approx(control.stability_margins(Cz * Gp)[0], rel=1e-7)


@pytest.mark.parametrize("kp,ki", [(0.1, 5.0), (0.1, 50.0), (50.0, 200.0)])
def test_a_tustin_plants_zero_at_nyquist_is_no_phase_crossover(kp, ki):
    """The bilinear plant has its zeros at z = -1: L(-1) is 0, in floating point +-1e-18, and the sign of that
    rounding had made Nyquist a phase crossover with a gain margin of 2.6e21 (a review). A rounding of 0 is
    no crossover: the margin is the in-band one, or inf (python-control's too) where there is none."""
    control = pytest.importorskip("control")
    d = Pl.discretize(A, B, DT, "tustin")
    mg = jax.jit(CL.margins)(d.Ad, d.Bd, PID.PIDGains(kp, ki, 0.0), DT)
    assert float(mg.phase_crossover) != pytest.approx(math.pi / DT, rel=1e-9)
    Gp = control.ss(np.asarray(d.Ad), np.asarray(d.Bd)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)), DT)
    Cz = control.tf([kp], [1], DT) + control.tf([ki * DT, 0], [1, -1], DT)
    assert abs(complex(control.evalfr(Cz * Gp, -1.0))) < 1e-12  # the zero, as python-control finds it
    gm = float(mg.gain_margin)
    assert gm < 1e6 or gm == np.inf, gm  # never the reciprocal of a rounding


@pytest.mark.filterwarnings("ignore:stability_margins")
def test_margins_with_several_phase_crossings_pick_as_python_control():
    """Kp 1, Ki 44.6, Kd 0.886 has two phase crossovers (GM 0.029 and 28.07):
    python-control reports the one nearest 1 on a log scale, and so do we."""
    control = pytest.importorskip("control")
    kp, ki, kd = 1.0, 44.613441420561614, 0.8858667904100823
    mg = jax.jit(CL.margins)(DISC.Ad, DISC.Bd, PID.PIDGains(kp, ki, kd), DT)
    Gp = control.ss(np.asarray(DISC.Ad), np.asarray(DISC.Bd)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)), DT)
    Cz = control.tf([kp], [1], DT) + control.tf([ki * DT, 0], [1, -1], DT) + control.tf([kd, -kd], [DT, 0], DT)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(Cz * Gp)
    assert float(mg.gain_margin) == pytest.approx(gm, rel=1e-6) and gm == pytest.approx(28.07, rel=1e-3)
    assert float(mg.phase_crossover) == pytest.approx(wpc, rel=1e-6)
    # here python-control falls back to its frequency-grid method, whose gain crossover is off (|L| = 0.9964
    # there): ours sits where |L| = 1 to 1e-9, and the phase margin is the angle there
    L = CL.open_loop(DISC.Ad, DISC.Bd, PID.PIDGains(kp, ki, kd), DT)(mg.gain_crossover)
    assert abs(abs(complex(L)) - 1.0) < 1e-9
    assert float(mg.phase_margin) == pytest.approx(np.degrees(np.angle(complex(L))) % 360 - 180, abs=1e-9)
    assert float(mg.phase_margin) == pytest.approx(pm, rel=1e-2)


@pytest.mark.filterwarnings("ignore:stability_margins")
def test_margins_of_the_three_state_plant_equal_python_control():
    """With the inductance (x = [p, w, I]); G(z) by Cramer's rule."""
    control = pytest.importorskip("control")
    A3, B3 = Pl.state_space(Pl.paper_servo(L=0.002), inductance=True)
    d = Pl.discretize(A3, B3, DT)
    kp, ki, kd = 50.0, 200.0, 0.2
    mg = jax.jit(CL.margins)(d.Ad, d.Bd, PID.PIDGains(kp, ki, kd), DT)
    Gp = control.ss(np.asarray(d.Ad), np.asarray(d.Bd)[:, :1], np.array([[1.0, 0.0, 0.0]]), np.zeros((1, 1)), DT)
    Cz = control.tf([kp], [1], DT) + control.tf([ki * DT, 0], [1, -1], DT) + control.tf([kd, -kd], [DT, 0], DT)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(Cz * Gp)
    assert float(mg.gain_margin) == pytest.approx(gm, rel=1e-6)
    assert float(mg.phase_margin) == pytest.approx(pm, rel=1e-6)
    assert float(mg.phase_crossover) == pytest.approx(wpc, rel=1e-6)
    assert float(mg.gain_crossover) == pytest.approx(wgc, rel=1e-6)


def test_flexible_mode_residual_vibration_smooth_profile_rings_less():
    mode = Pl.FlexMode(8.0, 0.02)
    A4, B4 = Pl.state_space(Pl.paper_servo(), mode=mode)
    ref = cont2discrete((np.asarray(A4), np.asarray(B4), np.eye(4), np.zeros((4, 2))), DT)
    d4 = Pl.discretize(A4, B4, DT)
    np.testing.assert_allclose(np.asarray(d4.Ad), ref[0], atol=1e-12)
    # the motor side is the paper's servo unchanged
    np.testing.assert_allclose(np.asarray(A4[:2, :2]), np.asarray(A[:2, :2]), rtol=1e-15)
    g = PID.PIDGains(50.0, 200.0, 0.2)
    o = CL.LoopOptions(dt=DT, n_steps=3000)
    smooth = _sim(PROF, d4.Ad, d4.Bd, g, PID.PIDOptions(), o)
    trap = _sim(P.trapezoid(2.0, 120.0, 0.21), d4.Ad, d4.Bd, g, PID.PIDOptions(), o)
    # the trapezoid's acceleration jumps excite the arm more than the three-stage move does
    assert float(smooth.residual_vibration) < 0.8 * float(trap.residual_vibration)
    assert math.isnan(float(_sim(PROF, DISC.Ad, DISC.Bd, g, PID.PIDOptions(), OPTS).residual_vibration))
    with pytest.raises(ValueError, match="mode.freq = 0"):
        Pl.state_space(Pl.paper_servo(), mode=Pl.FlexMode(0.0, 0.02))
    with pytest.raises(ValueError, match="first-order servo"):
        Pl.state_space(Pl.paper_servo(L=1e-3), inductance=True, mode=mode)


def _plain_loop_with_load(gains, load, n):
    """Incremental PID (no filter), ZOH plant, exact sensor, a given load sequence."""
    Ad, Bd = np.asarray(DISC.Ad), np.asarray(DISC.Bd)
    kp, ki, kd = (float(g) for g in gains)
    r = np.asarray(P.evaluate(PROF, np.arange(n) * DT).position)
    x, u, e1, d1 = np.zeros(2), 0.0, 0.0, 0.0
    es = []
    for k in range(n):
        e = r[k] - x[0]
        d = kd * (e - e1) / DT
        u = u + kp * (e - e1) + ki * DT * e + (d - d1)
        e1, d1 = e, d
        x = Ad @ x + Bd @ np.array([u, load[k]])
        es.append(e)
    return np.array(es)


def test_load_step_steady_state_error_closed_form():
    """After a load step Fc the P-controlled servo rests where the voltage
    cancels the torque: e = N2 Fc / (N1 Kp) (eq. 23 at rest); with integral
    action the error goes to zero."""
    Hm, N1, N2 = (float(v) for v in Pl.first_order(Pl.paper_servo()))
    fc, kp = 0.05, 20.0
    opts = CL.LoopOptions(dt=DT, n_steps=6000, load_step=fc, load_step_time=3.0)
    m = _sim(PROF, DISC.Ad, DISC.Bd, PID.PIDGains(jnp.asarray(kp), jnp.asarray(0.0), jnp.asarray(0.05)),
             PID.PIDOptions(), opts)
    assert float(m.final_error) == pytest.approx(N2 * fc / (N1 * kp), rel=1e-6)
    m = _sim(PROF, DISC.Ad, DISC.Bd, PID.PIDGains(jnp.asarray(kp), jnp.asarray(200.0), jnp.asarray(0.05)),
             PID.PIDOptions(), opts)
    assert abs(float(m.final_error)) < 1e-3 * N2 * fc / (N1 * kp)


def test_random_and_step_load_equal_a_plain_loop():
    n, key = 2500, jax.random.PRNGKey(4)
    opts = CL.LoopOptions(dt=DT, n_steps=n, load=0.01, load_step=-0.03, load_step_time=1.0, load_noise=0.02)
    t = jnp.arange(n) * DT
    fc = np.asarray(CL.load_torque(opts, t, key))
    assert fc[:1000].mean() == pytest.approx(0.01, abs=3 * 0.02 / math.sqrt(1000))
    assert fc[1000:].mean() == pytest.approx(-0.02, abs=3 * 0.02 / math.sqrt(1500))
    assert np.std(fc[1000:]) == pytest.approx(0.02, rel=0.1)
    _, tr = _sim(PROF, DISC.Ad, DISC.Bd, GAINS, PID.PIDOptions(), opts, key=key, record="trajectory")
    np.testing.assert_allclose(np.asarray(tr.error), _plain_loop_with_load(GAINS, fc, n), rtol=0, atol=1e-9)
    # without a key only the deterministic part acts
    np.testing.assert_allclose(CL.load_torque(opts, t), np.where(np.asarray(t) >= 1.0, -0.02, 0.01), rtol=0,
                               atol=1e-15)


def test_n_active_gives_the_metrics_of_a_shorter_run_on_the_same_noise():
    """The metrics over the first n_active steps of a longer run are those of a
    run of n_active steps (every metric, the EKF's too), to 1e-14 relative (a
    division by a traced count against one by a constant: the last bit); a count
    outside 1 ... n_steps is clipped to it."""
    from jaxtraj import ekf as E
    from jaxtraj import feedback as FB

    fb = FB.ekf(E.Sensor(), DT, FB.EKFConfig(q=0.0736, P0=jnp.diag(jnp.array([0.0025, 1.0]))))
    key = jax.random.PRNGKey(3)

    @jax.jit
    def masked(n_active):
        return CL.track(PROF, DISC.Ad, DISC.Bd, GAINS, fb, PID.PIDOptions(), CL.LoopOptions(dt=DT, n_steps=2100,
                                                                                              noise=0.01), key,
                        n_active=n_active)

    def plain(n):
        return jax.jit(lambda: CL.track(PROF, DISC.Ad, DISC.Bd, GAINS, fb, PID.PIDOptions(),
                                        CL.LoopOptions(dt=DT, n_steps=n, noise=0.01), key))()

    for n_active, n in ((1700, 1700), (2100, 2100), (5000, 2100)):
        (m, est), (m0, est0) = masked(n_active), plain(n)
        for k in CL.Metrics._fields:
            np.testing.assert_allclose(getattr(m, k), getattr(m0, k), rtol=1e-14, err_msg=f"{k} at {n_active}")
        for k in est0:
            np.testing.assert_allclose(est[k], est0[k], rtol=1e-14, err_msg=f"{k} at {n_active}")
    assert np.isfinite(float(masked(0)[0].rms_error))  # clipped to one step, not 0 / 0


def test_step_acceleration_is_the_one_the_peak_metric_takes():
    """The figures' acceleration (Fig. 6, the pid_gains tracking panels) is the
    metric's: a loop fed the raw range/azimuth measurement, whose voltage and
    so acceleration jump from step to step, has its ``peak_acceleration`` as
    the drawn peak (to 1e-9 relative). ``np.gradient``'s central difference,
    drawn before, showed about half of it."""
    from jaxtraj import build as B
    from jaxtraj import specs as S

    specs = S.make(sensor={"feedback": "measurement"}, loop={"settle": 0.2})
    m, _, tr = B.run_one(specs, record="trajectory")
    a = CL.step_acceleration(tr.velocity, specs.loop.dt)
    assert a.shape == tr.velocity.shape and np.isnan(a[-1]) and np.isfinite(a[:-1]).all()
    np.testing.assert_allclose(np.nanmax(np.abs(a)), float(m.peak_acceleration), rtol=1e-9)
    smoothed = np.max(np.abs(np.gradient(np.asarray(tr.velocity), np.asarray(tr.t))))
    assert smoothed < 0.75 * float(m.peak_acceleration), (smoothed, float(m.peak_acceleration))
