"""The EKF of Section 4.2 (eqs. 28-33) against filterpy and closed forms:
Jacobian by jacfwd = analytic; estimates = filterpy's ExtendedKalmanFilter to
1e-8; linear observation = the linear Kalman filter; P symmetric and PD every
step (float64 and float32); NEES/NIS within chi-square bounds for a correctly
tuned filter; the azimuth branch cut; the zero-range guard; bad input."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter
from scipy.stats import chi2

from jaxtraj import ekf as E
from jaxtraj import feedback as FB
from jaxtraj import plant as Pl

DT = 1e-3
SENSOR = E.Sensor()
Q_VAR = E.default_q(271.25, DT)


def _truth_and_measurements(n, key, sensor=SENSOR, q=Q_VAR, v0=60.0, runs=None):
    """A constant-velocity truth (eq. 31, the filter's own model) and its noisy
    range/azimuth measurements (``runs`` of them stacked on a leading axis)."""
    m = 1 if runs is None else runs
    k1, k2 = jax.random.split(key)
    dv = math.sqrt(q) * np.asarray(jax.random.normal(k1, (n, m)))
    x = np.zeros((n, m, 2))
    s = np.zeros((m, 2))
    s[:, 1] = v0
    for k in range(n):
        x[k] = s
        s = np.stack([s[:, 0] + s[:, 1] * DT, s[:, 1] + dv[k]], axis=1)
    w = np.asarray(jax.random.normal(k2, (n, m, 2)))
    z = np.array(jax.vmap(jax.vmap(lambda xi: E.observe(sensor, xi)))(jnp.asarray(x)))
    z[..., 0] += sensor.range_std * w[..., 0]
    z[..., 1] = np.asarray(E.wrap_angle(jnp.asarray(z[..., 1] + sensor.azimuth_std * w[..., 1])))
    x, z = np.moveaxis(x, 1, 0), np.moveaxis(z, 1, 0)
    return (x[0], z[0]) if runs is None else (x, z)


@functools.partial(jax.jit, static_argnames=("sensor", "with_model"))
def _scan_filter(z, u, x0, P0, Ad, b, q, sensor, with_model):
    F, Q = E.cv_model(jnp.asarray(DT, z.dtype), q)

    def step(state, inp):
        zk, uk = inp
        post, info = E.update_range_azimuth(state, zk, sensor)
        prior = E.predict(post, Ad, Q, b * uk) if with_model else E.predict(post, F, Q)
        return prior, (post.x, post.P, info.nis, info.skipped)

    return jax.lax.scan(step, E.EKFState(x0, P0), (z, u))[1]


def _jax_filter(z, q=Q_VAR, P0=np.diag([1.0, 100.0]), x0=(0.0, 0.0), sensor=SENSOR, model=None, u=None,
                dtype=jnp.float64):
    n = len(z)
    u = np.zeros(n) if u is None else u
    Ad, b = (np.eye(2), np.zeros(2)) if model is None else (np.asarray(model[0]), np.asarray(model[1]))
    arr = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    out = _scan_filter(arr(z), arr(u), arr(x0), arr(P0), arr(Ad), arr(b), arr(q), sensor, model is not None)
    return [np.asarray(o) for o in out]


def _wrapped_residual(a, b):
    d = a - b
    d[1] = (d[1] + np.pi) % (2 * np.pi) - np.pi
    return d


def _filterpy(z, q=Q_VAR, P0=np.diag([1.0, 100.0]), x0=(0.0, 0.0), sensor=SENSOR, model=None, u=None):
    f = ExtendedKalmanFilter(dim_x=2, dim_z=2, dim_u=1 if model is not None else 0)
    f.x = np.array(x0, float).reshape(2, 1)
    f.P = np.array(P0, float)
    f.R = np.diag([sensor.range_std**2, sensor.azimuth_std**2])
    f.Q = np.diag([0.0, q])
    if model is None:
        f.F = np.array([[1.0, DT], [0.0, 1.0]])
    else:
        f.F = np.asarray(model[0])
        f.B = np.asarray(model[1]).reshape(2, 1)

    def hx(x):
        return np.asarray(E.observe(sensor, jnp.asarray(x.ravel()))).reshape(2, 1)

    def H(x):
        return np.asarray(E.jacobian(sensor, jnp.asarray(x.ravel())))

    def resid(a, b):
        return _wrapped_residual(a.ravel(), b.ravel()).reshape(2, 1)

    xs, Ps = [], []
    for k in range(len(z)):
        f.update(z[k].reshape(2, 1), H, hx, residual=resid)
        xs.append(f.x.ravel().copy())
        Ps.append(f.P.copy())
        f.predict(u=np.array([[u[k]]]) if model is not None else 0)
    return np.array(xs), np.array(Ps)


@pytest.mark.parametrize("sensor", [SENSOR, E.Sensor(x=-40.0, y=-80.0, heading=0.3),
                                    E.Sensor(x=200.0, y=20.0, heading=3.0)])
def test_jacobian_by_jacfwd_equals_analytic(sensor):
    for p in np.linspace(-100.0, 300.0, 41):
        s = jnp.array([p, 12.0])
        Hj = jax.jacfwd(lambda v: E.observe(sensor, v))(s)
        np.testing.assert_allclose(Hj, E.jacobian(sensor, s), rtol=1e-12, atol=1e-15)
    # and against a central difference of the closed form, to 1e-7 relative
    p, h = 37.0, 1e-5
    fd = (np.asarray(E.observe(sensor, jnp.array([p + h, 0.0]))) - np.asarray(E.observe(sensor, jnp.array([p - h, 0.0])))) / (2 * h)
    np.testing.assert_allclose(np.asarray(E.jacobian(sensor, jnp.array([p, 0.0])))[:, 0], fd, rtol=1e-7)


def test_position_from_measurement_inverts_the_observation():
    for p in (-50.0, 0.0, 60.0, 119.0, 500.0):
        z = E.observe(SENSOR, jnp.array([p, 0.0]))
        assert float(E.position_from_measurement(SENSOR, z)) == pytest.approx(p, abs=1e-10)


@pytest.mark.parametrize("model", [False, True])
def test_estimates_equal_filterpy(model):
    n = 600
    x, z = _truth_and_measurements(n, jax.random.PRNGKey(3))
    kw = {}
    if model:
        A, B = Pl.state_space(Pl.paper_servo())
        d = Pl.discretize(A, B, DT)
        kw = {"model": (d.Ad, d.Bd[:, 0]), "u": np.sin(np.arange(n) * 0.01) * 30.0}
    xs, Ps, _, skipped = _jax_filter(z, **kw)
    ref_x, ref_P = _filterpy(z, **{k: (tuple(np.asarray(m) for m in v) if k == "model" else v) for k, v in kw.items()})
    assert not skipped.any()
    np.testing.assert_allclose(xs, ref_x, rtol=0, atol=1e-8)  # mm and mm/s
    np.testing.assert_allclose(Ps, ref_P, rtol=1e-8, atol=1e-14)


def test_linear_observation_equals_the_linear_kalman_filter():
    """The general update with a linear h(x) = H x is filterpy's KalmanFilter."""
    n = 400
    x, _ = _truth_and_measurements(n, jax.random.PRNGKey(5))
    r = 0.03**2
    z = x[:, 0] + 0.03 * np.asarray(jax.random.normal(jax.random.PRNGKey(6), (n,)))
    Hm = jnp.array([[1.0, 0.0]])
    F, Q = E.cv_model(jnp.asarray(DT), Q_VAR)

    def step(s, zk):
        post, info = E.update(s, zk[None], Hm @ s.x, jax.jacfwd(lambda v: Hm @ v)(s.x), jnp.array([[r]]))
        return E.predict(post, F, Q), (post.x, post.P)

    _, (xs, Ps) = jax.lax.scan(step, E.EKFState(jnp.zeros(2), jnp.diag(jnp.array([1.0, 100.0]))), jnp.asarray(z))
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.zeros((2, 1))
    kf.P = np.diag([1.0, 100.0])
    kf.F, kf.Q, kf.H, kf.R = np.asarray(F), np.asarray(Q), np.asarray(Hm), np.array([[r]])
    ref = []
    for zk in z:
        kf.update(np.array([[zk]]))
        ref.append((kf.x.ravel().copy(), kf.P.copy()))
        kf.predict()
    np.testing.assert_allclose(np.asarray(xs), np.array([a for a, _ in ref]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(Ps), np.array([b for _, b in ref]), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("dtype,sensor", [(jnp.float64, SENSOR),
                                          (jnp.float32, E.Sensor(range_std=1e-4, azimuth_std=1e-7))])
def test_covariance_symmetric_and_positive_definite_every_step(dtype, sensor):
    """Joseph form + symmetrising: P stays exactly symmetric and PD, also in
    float32 with a very small R (where the short form loses definiteness)."""
    x, z = _truth_and_measurements(2000, jax.random.PRNGKey(7), sensor=sensor)
    xs, Ps, _, skipped = _jax_filter(z, sensor=sensor, dtype=dtype, P0=np.diag([100.0, 1e4]))
    assert Ps.dtype == np.dtype(dtype)
    assert not skipped.any()
    assert np.array_equal(Ps[:, 0, 1], Ps[:, 1, 0])
    assert (Ps[:, 0, 0] > 0).all() and (Ps[:, 0, 0] * Ps[:, 1, 1] - Ps[:, 0, 1] ** 2 > 0).all()
    assert np.isfinite(xs).all()
    # and the estimate is still a good one: within 5 sigma of the measurement noise after the transient
    assert np.abs(xs[200:, 0] - x[200:, 0]).max() < 5 * 0.05 + 1e-3


def test_nees_and_nis_within_chi_square_bounds():
    """A correctly tuned filter (truth from the filter's own model and noise):
    the 100-run average NEES and NIS at each step lie inside the two-sided 95 %
    chi-square band of 2 x 100 degrees of freedom on at least 90 % of the steps,
    and their grand means are 2 +- 0.1."""
    runs, n = 100, 300
    x, z = _truth_and_measurements(n, jax.random.PRNGKey(1000), v0=40.0, runs=runs)
    # each run starts from the truth's distribution: x0 ~ N(truth, P0)
    P0 = np.diag([0.05**2, 1.0])
    x0 = x[:, 0] + np.sqrt(np.diag(P0)) * np.asarray(jax.random.normal(jax.random.PRNGKey(5000), (runs, 2)))
    run = jax.vmap(lambda zz, xx0: _scan_filter(zz, jnp.zeros(n), xx0, jnp.asarray(P0), jnp.eye(2), jnp.zeros(2),
                                                 jnp.asarray(Q_VAR), SENSOR, False))
    xs, Ps, nis, _ = (np.asarray(o) for o in run(jnp.asarray(z), jnp.asarray(x0)))
    e = x - xs
    nees = np.einsum("rki,rkij,rkj->rk", e, np.linalg.inv(Ps), e)
    lo, hi = chi2.ppf([0.025, 0.975], 2 * runs) / runs
    for stat in (np.mean(nees, axis=0), np.mean(nis, axis=0)):
        inside = np.mean((stat > lo) & (stat < hi))
        assert inside >= 0.90, inside
        assert abs(stat.mean() - 2.0) < 0.1, stat.mean()


def test_azimuth_branch_cut():
    """A boresight turned by pi puts the branch cut of the azimuth in the
    middle of the move; with the residual wrapped the filter is the same one."""
    sensor = SENSOR._replace(x=20.0)  # the carriage passes square-on to the sensor at 20 mm
    x, z = _truth_and_measurements(800, jax.random.PRNGKey(11), sensor=sensor)
    turned = sensor._replace(heading=sensor.heading + math.pi)
    z_turned = z.copy()
    z_turned[:, 1] = np.asarray(E.wrap_angle(jnp.asarray(z[:, 1] - math.pi)))
    crosses = np.abs(np.diff(z_turned[:, 1])) > math.pi
    assert crosses.any()  # the measured azimuth does jump from -pi to pi
    xs, *_ = _jax_filter(z, sensor=sensor)
    xt, *_ = _jax_filter(z_turned, sensor=turned)
    np.testing.assert_allclose(xt, xs, rtol=0, atol=1e-8)
    # one update across the cut: the innovation is the short way round
    s = E.EKFState(jnp.array([sensor.x - 1e-3, 0.0]), jnp.eye(2))
    zc = jnp.array([150.0, -math.pi + 1e-6])
    _, info = E.update_range_azimuth(s, zc, turned)
    assert abs(float(info.innovation[1])) < 1e-4


def test_zero_range_is_guarded():
    """A sensor on the axis (allowed only inside a kernel: the host check
    refuses it) at the carriage's position: no NaN, the update is skipped."""
    on_axis = E.Sensor(x=10.0, y=0.0)
    s = E.EKFState(jnp.array([10.0, 5.0]), jnp.eye(2))
    post, info = E.update_range_azimuth(s, jnp.array([0.1, 0.0]), on_axis)
    assert bool(info.skipped)
    np.testing.assert_array_equal(post.x, s.x)
    np.testing.assert_array_equal(post.P, s.P)
    g = jax.grad(lambda p: jnp.sum(E.observe(on_axis, jnp.array([p, 0.0]))))(10.0)
    assert np.isfinite(g)
    assert np.isfinite(np.asarray(E.jacobian(on_axis, s.x))).all()


def test_innovation_covariance_not_pd_skips_the_update():
    s = E.EKFState(jnp.array([1.0, 0.0]), jnp.eye(2))
    post, info = E.update(s, jnp.array([2.0]), jnp.array([1.0]), jnp.array([[1.0, 0.0]]), jnp.array([[-5.0]]))
    assert bool(info.skipped) and np.isnan(float(info.nis))
    np.testing.assert_array_equal(post.x, s.x)


def test_nees_of_non_pd_covariance_is_nan():
    assert np.isnan(float(E.nees(E.EKFState(jnp.zeros(2), jnp.array([[1.0, 2.0], [2.0, 1.0]])), jnp.ones(2))))
    assert float(E.nees(E.EKFState(jnp.zeros(2), jnp.diag(jnp.array([4.0, 1.0]))), jnp.array([2.0, 1.0]))) == 2.0


def test_chi2_quantile_closed_form():
    for p in (0.5, 0.95, 0.99):
        assert E.chi2_2dof_quantile(p) == pytest.approx(chi2.ppf(p, 2), rel=1e-12)


@pytest.mark.parametrize("sensor,match", [
    (E.Sensor(y=0.0), r"sensor.y = 0: the sensor must be off the axis"),
    (E.Sensor(range_std=-1.0), r"sensor.range_std = -1: must be a finite number > 0"),
    (E.Sensor(azimuth_std=float("nan")), r"sensor.azimuth_std = nan"),
    (E.Sensor(x=float("inf")), r"sensor.x = inf"),
])
def test_bad_sensor(sensor, match):
    with pytest.raises(ValueError, match=match):
        E.check_sensor(sensor)
    # the feedback paths check their sensor as the specs check a sweep's: these had run (an API review)
    with pytest.raises(ValueError, match=match):
        FB.measurement(sensor)
    with pytest.raises(ValueError, match=match):
        FB.ekf(sensor, DT, FB.EKFConfig(q=Q_VAR, P0=jnp.eye(2)))


def test_a_batch_of_sensors_is_checked_row_by_row():
    ys = jnp.array([80.0, 0.0, -40.0])
    with pytest.raises(ValueError, match=r"sensor.y = 0: the sensor must be off the axis"):
        E.check_sensor(E.Sensor(y=ys))
    E.check_sensor(E.Sensor(y=ys.at[1].set(10.0)))  # every row off the axis: no error


@pytest.mark.parametrize("dt,cfg,match", [
    (DT, FB.EKFConfig(q=-1.0, P0=jnp.eye(2)), r"filter.q = -1: must be a finite number >= 0"),
    (DT, FB.EKFConfig(q=Q_VAR, P0=-jnp.eye(2)), r"filter.P0 = .*must be positive definite"),
    (DT, FB.EKFConfig(q=Q_VAR, P0=jnp.eye(2), nees_limit=0.0), r"filter.nees_limit = 0: must be a finite number > 0"),
    (-DT, FB.EKFConfig(q=Q_VAR, P0=jnp.eye(2)), r"dt = -0.001: must be a finite number > 0"),
])
def test_the_filter_path_refuses_bad_settings_naming_them(dt, cfg, match):
    with pytest.raises(ValueError, match=match):
        FB.ekf(SENSOR, dt, cfg)


def test_an_integer_sample_time_keeps_the_process_noise():
    """cv_model(1, 0.5) had cast q to dt's integer dtype: Q = 0, a filter that trusts its model fully."""
    F, Q = E.cv_model(1, 0.5)
    assert float(Q[1, 1]) == 0.5 and float(F[0, 1]) == 1.0 and jnp.issubdtype(Q.dtype, jnp.floating)
    F32, Q32 = E.cv_model(jnp.float32(1e-3), 0.5)
    assert Q32.dtype == F32.dtype == jnp.float32  # a floating dt keeps its dtype


@pytest.mark.parametrize("P,match", [
    ([[1.0, 0.1], [0.2, 1.0]], "must be symmetric"),
    ([[1.0, 2.0], [2.0, 1.0]], "must be positive definite"),
    ([[1.0, 0.0], [0.0, float("nan")]], "must be finite"),
    ([1.0, 2.0], "must be a square matrix"),
])
def test_bad_covariance(P, match):
    with pytest.raises(ValueError, match=match):
        E.check_covariance("filter.P0", P)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_wrap_angle_is_the_remainder_form_and_stays_in_range(dtype):
    """The floor form of the wrap gives jnp.mod's bits wherever jnp.mod's form
    is in [-pi, pi), and -pi where that form rounds to +pi; random angles up
    to 1e6 rad, and the multiples of pi with their neighbours."""
    rng = np.random.default_rng(5)
    m = np.arange(-60, 61) * np.pi
    a = np.concatenate([rng.uniform(-1, 1, 200_000) * s for s in (1.0, 4.0, 30.0, 1e6)]
                       + [m, np.nextafter(m, np.inf), np.nextafter(m, -np.inf)]).astype(dtype)
    got = np.asarray(jax.jit(E.wrap_angle)(a))
    mod = np.asarray(jax.jit(lambda x: jnp.mod(x + jnp.pi, 2.0 * jnp.pi) - jnp.pi)(a))
    assert got.dtype == dtype
    pi = dtype(np.pi)
    assert np.all(got >= -pi) and np.all(got < pi)
    same = mod < pi
    np.testing.assert_array_equal(got[same], mod[same])
    np.testing.assert_array_equal(got[~same], -pi)
    assert (~same).sum() <= 4  # the rounding case is rare (float64: one of these angles; float32: none)
    # and it is an angle wrap: a whole number of turns away from the input (to the rounding of the turns)
    turns = (a.astype(np.float64) - got) / (2 * np.pi)
    small = np.abs(a) < 100
    np.testing.assert_allclose(turns[small], np.round(turns[small]), rtol=0, atol=1e-4 if dtype == np.float32 else 1e-12)
