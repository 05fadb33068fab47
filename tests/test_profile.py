"""Profiles of Section 2: references (the paper's linear systems, closed forms,
dense samples), invariants (end conditions, continuity, symmetry, monotonicity,
scaling), precision, transformations and bad input."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxtraj import profile as P
from jaxtraj import status

T0, D0 = 2.0, 120.0

durations = st.floats(-3, 3).map(lambda e: 10.0**e)  # 1e-3 .. 1e3 s
distances = st.floats(-3, 6).map(lambda e: 10.0**e)  # 1e-3 .. 1e6 mm
splits = st.floats(0.01, 0.5)
shapes = st.floats(0.4, 1.0)

_ev = jax.jit(P.evaluate)
_peaks = jax.jit(P.peaks)
_split = jax.jit(P.three_stage_split)


def _raw_quintic(t0, t1, start, end):
    """Solve the paper's 6x6 system (eq. 16, and its mirror for eq. 12) in raw
    time: rows y, y', y'' at t0 and t1. Returns ascending monomial coefficients
    in (t - t0)."""
    h = t1 - t0
    A = np.array(
        [
            [1, 0, 0, 0, 0, 0],
            [0, 1, 0, 0, 0, 0],
            [0, 0, 2, 0, 0, 0],
            [1, h, h**2, h**3, h**4, h**5],
            [0, 1, 2 * h, 3 * h**2, 4 * h**3, 5 * h**4],
            [0, 0, 2, 6 * h, 12 * h**2, 20 * h**3],
        ],
        dtype=float,
    )
    return np.linalg.solve(A, np.array([*start, *end], dtype=float))


def _dense(prof, n=200_001):
    """Samples on a uniform grid plus both one-sided limits at every break
    (the jerk jumps at the knots, so its supremum is a one-sided limit)."""
    b = np.asarray(prof.breaks)
    t = np.sort(np.concatenate([np.linspace(0.0, b[-1], n), b, b - 1e-13 * b[-1]]))
    return _ev(prof, t[t >= 0])


# ---------------------------------------------------------------- references


@pytest.mark.parametrize("w,shape", [(0.21, 0.5), (0.305, 0.5), (0.1, 0.8), (0.45, 0.42)])
def test_stages_equal_paper_linear_systems(w, shape):
    prof = P.three_stage_split(T0, D0, w, shape)
    kn, v = P.split_knots(T0, D0, w, shape)
    t1, p1, t2, p2 = map(float, kn)
    v = float(v)
    acc_c = _raw_quintic(0.0, t1, (0, 0, 0), (p1, v, 0))  # eq. (16)
    dec_c = _raw_quintic(t2, T0, (p2, v, 0), (D0, 0, 0))  # eq. (12) with its end conditions
    t_acc = np.linspace(0, t1, 101)
    t_dec = np.linspace(t2, T0, 101)
    got_acc = np.asarray(_ev(prof, t_acc).position)
    got_dec = np.asarray(_ev(prof, t_dec).position)
    np.testing.assert_allclose(got_acc, np.polynomial.polynomial.polyval(t_acc, acc_c), rtol=0, atol=1e-9 * D0)
    np.testing.assert_allclose(got_dec, np.polynomial.polynomial.polyval(t_dec - t2, dec_c), rtol=0, atol=1e-9 * D0)
    # cruise: eq. (11) through the knots, slope of eq. (17)
    t_cr = np.linspace(t1, t2, 11)
    np.testing.assert_allclose(np.asarray(_ev(prof, t_cr).position), p1 + v * (t_cr - t1), rtol=1e-12)
    assert v == pytest.approx((p2 - p1) / (t2 - t1), rel=1e-12)


def test_cubic_equals_eq6():
    T, D = 1.7, 33.0
    c = np.array([0.0, 0.0, 3 * D / T**2, -2 * D / T**3])  # eq. (6) with y0 = 0, ye = D
    t = np.linspace(0, T, 51)
    np.testing.assert_allclose(np.asarray(_ev(P.cubic(T, D), t).position),
                               np.polynomial.polynomial.polyval(t, c), rtol=0, atol=1e-12 * D)


@pytest.mark.parametrize("w", [0.01, 0.1, 0.21, 0.305, 0.4, 0.5])
def test_symmetric_peak_closed_form(w):
    # v = D / (T (1 - w)) reached in t1 = w T with the smooth-step peak 1.5 v / t1
    expected = 1.5 * D0 / (T0**2 * w * (1 - w))
    assert float(_peaks(P.three_stage_split(T0, D0, w)).acceleration) == pytest.approx(expected, rel=1e-12)


def test_family_closed_forms():
    T, D = 3.0, 50.0
    cu = _peaks(P.cubic(T, D))
    assert float(cu.velocity) == pytest.approx(1.5 * D / T, rel=1e-12)
    assert float(cu.acceleration) == pytest.approx(6 * D / T**2, rel=1e-12)
    assert math.isinf(float(cu.jerk))  # acceleration jumps from rest
    qu = _peaks(P.quintic(T, D))
    assert float(qu.velocity) == pytest.approx(1.875 * D / T, rel=1e-12)
    assert float(qu.acceleration) == pytest.approx(10 / math.sqrt(3) * D / T**2, rel=1e-12)
    assert float(qu.jerk) == pytest.approx(60 * D / T**3, rel=1e-12)
    w = 0.3
    tr = _peaks(P.trapezoid(T, D, w))
    v = D / (T * (1 - w))
    assert float(tr.velocity) == pytest.approx(v, rel=1e-12)
    assert float(tr.acceleration) == pytest.approx(v / (w * T), rel=1e-12)
    assert math.isinf(float(tr.jerk))


@pytest.mark.parametrize("w, rel", [(1e-9, 7e-7), (2e-9, 7e-7), (1e-12, 7e-4)])
def test_a_short_ramps_rounding_is_no_jump(w, rel):
    """A trapezoid's acceleration is v / t1, finite however short the ramp: at splits of 1e-9 to 1e-12 the
    velocity's rounding at the ramp's end (positions near 120 mm over 2e-9 s: about 1e-5 mm/s) had read as a
    jump, and the peak as "unbounded (impulsive)" (a CLI review). Within the bound the profile's warning states
    for such a ramp; the acceleration's jumps (an impulsive jerk) are still found, and a real velocity jump
    (a stage that ends short of its neighbour's start) still makes the peak infinite."""
    T, D = 2.0, 120.0
    tr = _peaks(P.trapezoid(T, D, w))
    v = D / (T * (1 - w))
    assert float(tr.acceleration) == pytest.approx(v / (w * T), rel=rel)
    assert float(tr.velocity) == pytest.approx(v, rel=rel) and math.isinf(float(tr.jerk))
    prof = P.trapezoid(T, D, w)
    c = np.asarray(prof.coeffs).copy()
    c[1:, 0] += 1e-3 * D  # the later stages shifted: a position jump, a velocity impulse
    c[2, 1] += 1e-3 * D   # and the deceleration's start velocity off its cruise: a velocity jump
    assert math.isinf(float(P.peak_acceleration(P.Profile(prof.breaks, jnp.asarray(c)))))


def test_paper_case_value():
    # Sec. 5: x3 = 2 s, y3 = 120 mm, w = 0.21 -> "270 mm/s^2" (ours 271.25)
    a = float(_peaks(P.three_stage_split(T0, D0, 0.21)).acceleration)
    assert a == pytest.approx(271.2477, abs=1e-3)
    assert abs(a - 270.0) / 270.0 < 0.005


# ---------------------------------------------------------------- exact peaks vs dense samples


def _check_dense(prof, rel=2e-6):
    pk = _peaks(prof)
    s = _dense(prof)
    for name in ("velocity", "acceleration", "jerk"):
        exact = float(getattr(pk, name))
        sampled = float(np.max(np.abs(np.asarray(getattr(s, name)))))
        if math.isinf(exact):
            continue
        # a sample never exceeds the exact peak; 2e5 samples get within rel of it
        assert sampled <= exact * (1 + 1e-12) + 1e-300, name
        assert sampled >= exact * (1 - rel), (name, sampled, exact)


@settings(max_examples=40, deadline=None)
@given(splits, st.floats(0.2, 1.0))
def test_exact_peaks_match_dense_sample_split(w, shape):
    _check_dense(_split(T0, D0, w, shape))


@settings(max_examples=40, deadline=None)
@given(st.floats(0.05, 0.45), st.floats(0.05, 0.45), st.floats(0.05, 0.95), st.floats(0.0, 1.0))
def test_exact_peaks_match_dense_sample_knots(f1, f2, g1, g2):
    # random free knots (x1, y1, x2, y2) in order
    t1 = f1 * T0
    t2 = T0 - f2 * T0
    p1 = g1 * 0.5 * D0
    p2 = p1 + g2 * (D0 - p1)
    _check_dense(P.three_stage(P.Knots(t1, p1, t2, p2), T0, D0))


@pytest.mark.parametrize("build", [lambda: P.cubic(T0, D0), lambda: P.quintic(T0, D0),
                                   lambda: P.trapezoid(T0, D0, 0.25), lambda: P.three_stage_split(T0, D0, 0.5)])
def test_exact_peaks_match_dense_sample_families(build):
    _check_dense(build())


# ---------------------------------------------------------------- invariants


def _scale_check(T, D, w, shape, tol):
    prof = _split(T, D, w, shape)
    s0, s1 = _ev(prof, jnp.array([0.0, T]))[:3], None
    pos, vel, acc = (np.asarray(x) for x in s0)
    assert abs(pos[0]) <= tol * D and abs(pos[1] - D) <= tol * D
    assert abs(vel[0]) <= tol * D / T and abs(vel[1]) <= tol * D / T
    assert abs(acc[0]) <= tol * D / T**2 and abs(acc[1]) <= tol * D / T**2
    return prof, s1


@settings(max_examples=60, deadline=None)
@given(durations, distances, splits, shapes)
def test_end_conditions_eqs_1_13_14(T, D, w, shape):
    # rest at both ends to 1e-9 relative to the move's own scales
    _scale_check(T, D, w, shape, 1e-9)


@settings(max_examples=40, deadline=None)
@given(splits, shapes)
def test_knot_continuity_and_cruise_velocity(w, shape):
    prof = _split(T0, D0, w, shape)
    kn, v = P.split_knots(T0, D0, w, shape)
    c, b = np.asarray(prof.coeffs), np.asarray(prof.breaks)
    h = np.diff(b)
    for i in range(2):
        if h[i + 1] == 0 or h[i] == 0:
            continue
        for order in range(3):
            left = np.polynomial.polynomial.polyval(1.0, np.polynomial.polynomial.polyder(c[i], order)) / h[i] ** order
            right = np.polynomial.polynomial.polyval(0.0, np.polynomial.polynomial.polyder(c[i + 1], order)) / h[i + 1] ** order
            assert left == pytest.approx(right, abs=1e-9 * D0 / T0**order), (i, order)
    # zero acceleration and the cruise velocity (eq. 17) at both knots
    s = _ev(prof, jnp.array([kn.t1, kn.t2]))
    np.testing.assert_allclose(np.asarray(s.acceleration), 0.0, atol=1e-9 * D0 / T0**2)
    np.testing.assert_allclose(np.asarray(s.velocity), float(v), rtol=1e-12)


@settings(max_examples=30, deadline=None)
@given(splits, st.floats(0.1, 1.0))
def test_time_symmetry(w, shape):
    prof = _split(T0, D0, w, shape)
    t = np.linspace(0, T0, 1001)
    a, b = _ev(prof, t), _ev(prof, T0 - t)
    np.testing.assert_allclose(np.asarray(b.position), D0 - np.asarray(a.position), atol=1e-10 * D0)
    np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity), atol=1e-10 * D0 / T0)
    np.testing.assert_allclose(np.asarray(b.acceleration), -np.asarray(a.acceleration), atol=1e-9 * D0 / T0**2)


@settings(max_examples=30, deadline=None)
@given(splits, shapes)
def test_monotone_forward_move(w, shape):
    s = _dense(_split(T0, D0, w, shape), 20001)
    assert np.all(np.diff(np.asarray(s.position)) >= -1e-12 * D0)
    assert np.min(np.asarray(s.velocity)) >= -1e-10 * D0 / T0


def test_shape_below_monotone_bound_moves_backwards():
    # the documented boundary: shape < 0.4 reverses at the start
    s = _dense(P.three_stage_split(T0, D0, 0.2, 0.3), 20001)
    assert np.min(np.asarray(s.velocity)) < 0


@settings(max_examples=30, deadline=None)
@given(durations, distances, splits, shapes)
def test_peaks_scale_with_distance_over_duration_squared(T, D, w, shape):
    ref = _peaks(_split(T0, D0, w, shape))
    pk = _peaks(_split(T, D, w, shape))
    assert float(pk.velocity) * T / D == pytest.approx(float(ref.velocity) * T0 / D0, rel=1e-9)
    assert float(pk.acceleration) * T**2 / D == pytest.approx(float(ref.acceleration) * T0**2 / D0, rel=1e-9)
    assert float(pk.jerk) * T**3 / D == pytest.approx(float(ref.jerk) * T0**3 / D0, rel=1e-9)


@settings(max_examples=40, deadline=None)
@given(durations, distances, splits, shapes)
def test_float32_agrees_with_float64_whole_envelope(T, D, w, shape):
    f32 = [np.float32(x) for x in (T, D, w, shape)]
    p32 = _split(*f32)
    p64 = _split(*(float(x) for x in f32))
    assert p32.coeffs.dtype == jnp.float32 and p64.coeffs.dtype == jnp.float64
    k32, k64 = _peaks(p32), _peaks(p64)
    # float32 tolerances on the peaks over the validity envelope (the worst of
    # 2e5 random rows was 6e-6, 1.3e-5 and 3.1e-5)
    for a, b, rel in zip(k32, k64, (2e-5, 5e-5, 1e-4)):
        assert a.dtype == jnp.float32
        assert np.isfinite(float(a))
        assert float(a) == pytest.approx(float(b), rel=rel)
    # the same (float32-representable) times for both
    t = np.linspace(0, float(f32[0]), 257).astype(np.float32)
    e32, e64 = _ev(p32, t), _ev(p64, t.astype(np.float64))
    np.testing.assert_allclose(np.asarray(e32.position, float), np.asarray(e64.position), atol=2e-6 * abs(D))
    np.testing.assert_allclose(np.asarray(e32.acceleration, float), np.asarray(e64.acceleration),
                               atol=2e-5 * float(k64.acceleration))


# ---------------------------------------------------------------- limits and edge cases


def test_split_half_has_no_cruise_and_no_nan():
    prof = P.three_stage_split(T0, D0, 0.5, 0.5)
    assert float(prof.breaks[1]) == float(prof.breaks[2]) == 1.0
    assert np.all(np.isfinite(np.asarray(prof.coeffs)))
    pk = _peaks(prof)
    assert float(pk.velocity) == pytest.approx(D0 / (0.5 * T0), rel=1e-12)  # v = D / (shape T)
    assert float(pk.acceleration) == pytest.approx(180.0, rel=1e-12)
    g = jax.grad(lambda w: P.peak_acceleration(P.three_stage_split(T0, D0, w)))(0.5)
    assert np.isfinite(float(g))


def test_zero_distance_is_the_zero_profile():
    prof = P.three_stage_split(T0, 0.0, 0.21)
    s = _dense(prof, 101)
    for x in s:
        assert np.all(np.asarray(x) == 0.0)
    assert tuple(float(x) for x in _peaks(prof)) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("build", [
    lambda D: P.three_stage_split(T0, D, 0.21, 0.6),
    lambda D: P.cubic(T0, D),
    lambda D: P.quintic(T0, D),
    lambda D: P.trapezoid(T0, D, 0.3),
])
def test_negative_distance_is_the_mirrored_move(build):
    t = np.linspace(-0.5, T0 + 0.5, 301)
    a, b = _ev(build(D0), t), _ev(build(-D0), t)
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(y), -np.asarray(x), rtol=0, atol=1e-12 * D0 / T0**3)
    assert tuple(map(float, _peaks(build(-D0)))) == tuple(map(float, _peaks(build(D0))))


def test_negative_distance_knots_form():
    kn = P.Knots(0.4, -15.0, 1.6, -105.0)
    mirrored = P.three_stage(kn, T0, -D0)
    forward = P.three_stage(P.Knots(0.4, 15.0, 1.6, 105.0), T0, D0)
    np.testing.assert_allclose(np.asarray(mirrored.coeffs), -np.asarray(forward.coeffs), rtol=1e-15)


def test_holds_end_states_outside_the_move():
    prof = P.three_stage_split(T0, D0, 0.21)
    s = _ev(prof, jnp.array([-10.0, -1e-9, T0 + 1e-9, 1e3]))
    end = float(_ev(prof, T0).position)
    # held exactly at the end state, which is the distance to rounding
    np.testing.assert_array_equal(np.asarray(s.position), [0.0, 0.0, end, end])
    assert end == pytest.approx(D0, rel=1e-14)
    for x in (s.velocity, s.acceleration, s.jerk):
        np.testing.assert_array_equal(np.asarray(x), 0.0)


def test_knots_form_equals_split_form():
    kn, _ = P.split_knots(T0, D0, 0.3, 0.7)
    a = P.three_stage(P.Knots(*map(float, kn)), T0, D0)
    b = P.three_stage_split(T0, D0, 0.3, 0.7)
    np.testing.assert_allclose(np.asarray(a.coeffs), np.asarray(b.coeffs), rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- transformations


def test_jit_vmap_equal_eager_and_loop():
    ws = np.linspace(0.02, 0.5, 17)
    f = lambda w: P.peaks(P.three_stage_split(T0, D0, w, 0.55))  # noqa: E731
    batched = jax.jit(jax.vmap(f))(jnp.asarray(ws))
    for i, w in enumerate(ws):
        one = f(float(w))
        for a, b in zip(batched, one):
            assert float(a[i]) == pytest.approx(float(b), rel=1e-13)


@pytest.mark.parametrize("w,shape", [(0.21, 0.5), (0.305, 0.6), (0.45, 0.9)])
def test_grad_matches_finite_differences(w, shape):
    def f(x):
        return P.peak_acceleration(P.three_stage_split(T0, D0, x[0], x[1]))

    g = np.asarray(jax.grad(f)(jnp.array([w, shape])))
    eps = 1e-6
    fd = [(float(f(jnp.array([w + eps, shape]))) - float(f(jnp.array([w - eps, shape])))) / (2 * eps),
          (float(f(jnp.array([w, shape + eps]))) - float(f(jnp.array([w, shape - eps])))) / (2 * eps)]
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    for name in ("velocity", "jerk"):
        gv = jax.grad(lambda x: getattr(P.peaks(P.three_stage_split(T0, D0, x[0], x[1])), name))(jnp.array([w, shape]))
        assert np.all(np.isfinite(np.asarray(gv)))


def test_grad_with_respect_to_knots():
    def f(k):
        return P.peak_acceleration(P.three_stage(P.Knots(*k), T0, D0))

    k0 = jnp.array([0.5, 20.0, 1.4, 95.0])
    g = np.asarray(jax.grad(f)(k0))
    eps = 1e-6
    fd = np.array([(float(f(k0.at[i].add(eps))) - float(f(k0.at[i].add(-eps)))) / (2 * eps) for i in range(4)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9)


# ---------------------------------------------------------------- bad input and batch status


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: P.three_stage_split(0.0, D0, 0.2), r"duration = 0: must be a finite number > 0"),
        (lambda: P.three_stage_split(-1.0, D0, 0.2), r"duration = -1"),
        (lambda: P.three_stage_split(math.nan, D0, 0.2), r"duration = nan"),
        (lambda: P.three_stage_split(math.inf, D0, 0.2), r"duration = inf"),
        (lambda: P.three_stage_split(T0, math.nan, 0.2), r"distance = nan: must be a finite number"),
        (lambda: P.three_stage_split(T0, math.inf, 0.2), r"distance = inf"),
        (lambda: P.three_stage_split(T0, D0, 0.0), r"split = 0: must be a finite number in \(0, 0.5\]"),
        (lambda: P.three_stage_split(T0, D0, 0.51), r"split = 0.51"),
        (lambda: P.three_stage_split(T0, D0, math.nan), r"split = nan"),
        (lambda: P.three_stage_split(T0, D0, 0.2, 0.0), r"shape = 0: must be a finite number in \(0, 1\]"),
        (lambda: P.three_stage_split(T0, D0, np.array([0.1, 0.7])), r"split = 0.7"),
        (lambda: P.three_stage(P.Knots(0.5, 10, 0.4, 100), T0, D0), r"knots.t1 = 0.5, knots.t2 = 0.4"),
        (lambda: P.three_stage(P.Knots(0.0, 0, 1.0, 100), T0, D0), r"^knots.t1 = 0: knots must satisfy 0 < knots.t1"),
        (lambda: P.three_stage(P.Knots(0.5, 10, 2.5, 100), T0, D0), r"knots.t2 = 2.5, duration = 2"),
        (lambda: P.three_stage(P.Knots(0.5, 50, 1.5, 40), T0, D0), r"knots.p1 = 50, knots.p2 = 40"),
        (lambda: P.three_stage(P.Knots(0.5, 10, 1.5, 130), T0, D0), r"knots.p2 = 130, distance = 120"),
        (lambda: P.three_stage(P.Knots(0.5, -1, 1.5, 100), T0, D0), r"^knots.p1 = -1: knots must satisfy 0 <= knots.p1"),
        (lambda: P.three_stage(P.Knots(0.5, math.nan, 1.5, 100), T0, D0), r"knots.p1 = nan"),
        (lambda: P.three_stage(P.Knots(0.5, 10, 1.5, 100), T0, -D0), r"knots.p2 = 100, knots.p1 = 10: knots must satisfy distance <= knots.p2"),
        (lambda: P.trapezoid(T0, D0, 0.6), r"split = 0.6"),
        (lambda: P.cubic(-2.0, D0), r"duration = -2"),
        # None had read as NaN ("duration = nan"; an API review)
        (lambda: P.three_stage_split(None, D0, 0.2), r"^duration = None: must be a finite number > 0$"),
    ],
)
def test_bad_input_raises_naming_field(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_status_flags_inside_a_batch():
    ws = jnp.array([0.2, -0.1, 0.0, 0.5, 0.6, jnp.nan])
    st_ = jax.vmap(lambda w: P.split_status(T0, D0, w))(ws)
    assert np.asarray(st_).tolist() == [status.OK, status.INFEASIBLE, status.INFEASIBLE, status.OK,
                                        status.INFEASIBLE, status.INFEASIBLE]
    assert int(P.split_status(T0, math.nan, 0.2)) == status.INFEASIBLE
    assert int(P.split_status(0.0, D0, 0.2)) == status.INFEASIBLE
    good = P.Knots(0.4, 10.0, 1.6, 110.0)
    assert int(P.knots_status(good, T0, D0)) == status.OK
    assert int(P.knots_status(P.Knots(0.4, 10.0, 0.3, 110.0), T0, D0)) == status.INFEASIBLE
    assert int(P.knots_status(P.Knots(0.4, 10.0, 1.6, 130.0), T0, D0)) == status.INFEASIBLE
    assert int(P.knots_status(P.Knots(0.4, -10.0, 1.6, -110.0), T0, -D0)) == status.OK


@pytest.mark.parametrize("split", [0.01, 1e-6, 1e-7, 1e-9, 1e-12, 1e-15])
def test_a_ramp_under_1e6_of_the_move_is_warned_of_within_its_stated_error(split):
    """The peaks of a move whose ramps are short against it lose digits (the
    breakpoints are times of the whole move, so the ramp's length is rounded to
    about eps x duration): `profile` warns below 1e-6 of the duration, with a
    bound that holds against the closed form (shape 0.5: the ramp's
    acceleration peaks at 1.5 v / t1, its jerk at 6 v / t1^2, v = D / (T - t1))."""
    from jaxtraj import answers

    T, D = 2.0, 120.0
    out = answers.profile(T, D, split=split, shape=0.5)
    t1 = split * T
    v = D / (T - t1)
    err = max(abs(out["peak_acceleration"] / (1.5 * v / t1) - 1), abs(out["peak_jerk"] / (6 * v / t1 ** 2) - 1))
    eps = np.finfo(np.float64).eps
    if split >= answers.SHORT_STAGE:
        assert out["warnings"] == [] and err <= 1e-9, err
    else:
        (w,) = out["warnings"]
        assert f"each ramp lasts {split:.3g} of the duration" in w and f"{3 * eps / split:.1g} relative" in w
        assert err <= 3 * eps / split, (err, 3 * eps / split)
    if split == 1e-12:
        assert err > 1e-9  # why it warns: this far down, the digits are lost


def test_a_ramp_below_3_eps_of_the_move_is_refused_everywhere(capsys):
    """Below :data:`jaxtraj.profile.MIN_RAMP` (3 eps) of the duration a ramp rounds away against it and the
    stated error bound passes 1: no digit of the peaks is right. A split of 1e-100 had given a null
    acceleration, called impulsive, beside a finite jerk of 9e201. Refused by the kernels' host checks, the
    CLI and the specs (a sweep row, simulate), in one line naming the field; the floor itself is taken."""
    from jaxtraj import cli, specs as S

    assert P.MIN_RAMP == 3 * np.finfo(np.float64).eps
    P.check_split(2.0, 120.0, P.MIN_RAMP)  # the floor is built
    for build in (lambda: P.three_stage_split(2.0, 120.0, 1e-100), lambda: P.trapezoid(2.0, 120.0, 1e-100),
                  lambda: P.split_knots(2.0, 120.0, 1e-100),
                  lambda: P.three_stage(P.Knots(1.0, 60.0, 2.0 - 1e-15, 120.0 - 1e-13), 2.0, 120.0)):
        with pytest.raises(ValueError, match="is rounded away against it"):
            build()
    with pytest.raises(S.ConfigError, match=r"move.split = 1e-100: a ramp of 1e-100 of the duration"):
        S.make(move={"split": 1e-100})
    # in float32 the floor is float32's 3 eps (3.6e-7): a float32 study's split of 1e-9 keeps no digit either
    assert P.min_ramp(np.float32) == 3 * np.finfo(np.float32).eps
    S.check(S.make(move={"split": 1e-9}))
    with pytest.raises(S.ConfigError, match=r"move.split = 1e-09: .* \(below 3.6e-07, 3 eps of float32"):
        S.check(S.make(move={"split": 1e-9}), precision="float32")
    with pytest.raises(ValueError, match=r"split = 1e-09: .* 3 eps of float32"):
        P.check_split(2.0, 120.0, np.float32(1e-9))
    with pytest.raises(ValueError, match=r"split = 0.7: must be"):  # a float32 value as float32 writes it
        P.check_split(2.0, 120.0, np.float32(0.7))
    for argv in (["profile", "--split", "1e-100"], ["simulate", "--split", "1e-100"],
                 ["profile", "--family", "trapezoid", "--split", "1e-20"]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--split = 1e-" in err[0] and "no digit of the peaks is right" in err[0], err
    # a split of 0.7 had given split_knots' knots out of order, without a word
    with pytest.raises(ValueError, match=r"split = 0.7: must be a finite number in \(0, 0.5\]"):
        P.split_knots(2.0, 120.0, 0.7)
    # the value that broke the bound, not six digits of it rounded onto the bound
    with pytest.raises(ValueError, match=r"split = 0.5000000001: must be"):
        P.three_stage_split(2.0, 120.0, 0.5000000001)


def test_an_array_or_half_precision_input_is_refused_not_miscomputed():
    """One move from scalars: an array split had failed deep in jnp.stack ("Cannot stack arrays with
    different numbers of dimensions"), an array duration had built peaks that `evaluate` could not use,
    and float16 had given an acceleration of 6.38 for 271.25 mm/s^2. jax.vmap builds many."""
    with pytest.raises(ValueError, match=r"an input of shape \(2,\): the profile kernels build one move"):
        P.three_stage_split(2.0, 120.0, jnp.array([0.2, 0.3]))
    with pytest.raises(ValueError, match=r"an input of shape \(2,\)"):
        P.cubic(jnp.array([1.0, 2.0]), 120.0)
    with pytest.raises(ValueError, match="an input of dtype float16: the profile kernels compute in float32 or"):
        P.three_stage_split(jnp.float16(2), jnp.float16(120), jnp.float16(0.21))
    many = jax.vmap(lambda w: P.peak_acceleration(P.three_stage_split(2.0, 120.0, w)))(jnp.array([0.2, 0.3]))
    np.testing.assert_allclose(np.asarray(many), [1.5 * 120 / (4 * w * (1 - w)) for w in (0.2, 0.3)], rtol=1e-12)


def test_knots_and_cruise_of_a_single_segment_are_refused():
    """The cubic and the quintic have one segment: no knots x1..y2 and no cruise (the CLI's null). Indexing
    their missing segments had clamped onto made-up knots and a cruise velocity of 0."""
    for prof in (P.cubic(2.0, 120.0), P.quintic(2.0, 120.0)):
        for f in (P.knots_of, P.cruise_velocity):
            with pytest.raises(ValueError, match=r"a profile of 1 segment\(s\) has no (cruise velocity|knots \(x1, y1, x2, y2\)): only the three-"):
                f(prof)
    v = D0 / (T0 * (1 - 0.3))
    assert float(P.cruise_velocity(P.trapezoid(T0, D0, 0.3))) == pytest.approx(v, rel=1e-12)


def test_a_batch_of_profiles_is_refused_where_one_move_is_taken():
    # a vmapped three_stage_split's result used outside vmap: knots_of had read another row's breaks as its
    # knots, peaks had raised an IndexError (an API review)
    batch = jax.vmap(lambda w: P.three_stage_split(T0, D0, w))(jnp.array([0.2, 0.3]))
    for f, name in ((P.knots_of, "knots_of"), (P.peaks, "peaks"), (P.cruise_velocity, "cruise_velocity"),
                    (P.peak_acceleration, "peak_acceleration"), (lambda p: P.evaluate(p, 0.5), "evaluate")):
        with pytest.raises(ValueError, match=rf"a profile of breaks \(2, 4\) and coeffs \(2, 3, 6\): {name} "
                                             r"takes one move.*jax.vmap it"):
            f(batch)
    kn = jax.vmap(P.knots_of)(batch)  # vmapped, each row is one move
    assert float(kn.t1[1]) == pytest.approx(0.3 * T0, rel=1e-12)


def test_the_cruise_velocity_is_the_peak_exactly_up_to_shape_0_6():
    """The docstring had called it the peak at split 0.5 for every shape; above shape 0.6 the ramp's
    velocity overshoots the knot's (shape 1: 90.72 against 60 mm/s), at every split."""
    ws, ss = np.meshgrid([0.05, 0.3, 0.5], np.round(np.linspace(0.05, 1.0, 96), 2))
    both = jax.jit(jax.vmap(lambda w, s: (lambda pr: (P.cruise_velocity(pr), P.peaks(pr).velocity))(
        P.three_stage_split(T0, D0, w, s, check=False))))
    cv, pk = map(np.asarray, both(jnp.asarray(ws.ravel()), jnp.asarray(ss.ravel())))
    low = ss.ravel() <= 0.6
    np.testing.assert_allclose(cv[low], pk[low], rtol=1e-12)  # the peak, to rounding
    assert (pk[~low] > cv[~low] * (1 + 1e-9)).all()  # overshot
    assert float(pk[(ws.ravel() == 0.5) & (ss.ravel() == 1.0)][0]) == pytest.approx(90.72, rel=1e-12)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_the_status_of_a_row_is_ok_exactly_where_the_checks_pass(dtype):
    """A split under min_ramp (1e-20) is refused by three_stage_split but had been OK in split_status, so a
    traced batch kept a row whose peaks have no right digit (an API review); the knots form likewise."""
    fl = P.min_ramp(dtype)
    splits = [1e-20, fl / 2, fl * 1.01, 1e-3, 0.5, 0.5000001]
    for w in splits:
        try:
            P.check_split(dtype(T0), dtype(D0), dtype(w))
            want = status.OK
        except ValueError:
            want = status.INFEASIBLE
        assert int(jax.jit(P.split_status)(dtype(T0), dtype(D0), dtype(w))) == want, (w, want)
    for t1 in (1e-20 * T0, fl / 2 * T0, 2 * fl * T0, 0.4):
        kn = P.Knots(dtype(t1), dtype(0.0), dtype(T0 - t1), dtype(D0))
        try:
            P.check_knots(kn, dtype(T0), dtype(D0))
            want = status.OK
        except ValueError:
            want = status.INFEASIBLE
        assert int(jax.jit(P.knots_status)(kn, dtype(T0), dtype(D0))) == want, (t1, want)
    assert int(P.split_status(dtype(T0), dtype(D0), dtype(1e-20))) == status.INFEASIBLE  # the case reported


def test_a_traced_bad_input_gives_nan_peaks_never_zero():
    """Inside a traced batch a NaN or out-of-range input cannot raise: split_status flags it, and its peaks
    are NaN. A segment of NaN or negative length had been skipped as if empty, so a NaN split gave peaks
    of 0 and a split of 0.7 finite numbers; the zero-length cruise at split 0.5 still adds nothing."""
    w = jnp.array([jnp.nan, 0.7, -0.1, 0.3, 0.5])
    pk = jax.vmap(lambda w: P.peaks(P.three_stage_split(T0, D0, w, check=False)))(w)
    st = jax.vmap(lambda w: P.split_status(T0, D0, w))(w)
    for k in ("velocity", "acceleration", "jerk"):
        assert np.isnan(np.asarray(getattr(pk, k))[:3]).all(), k
    assert (np.asarray(st)[:3] != status.OK).all() and (np.asarray(st)[3:] == status.OK).all()
    assert float(pk.acceleration[3]) == pytest.approx(1.5 * D0 / (T0**2 * 0.3 * 0.7), rel=1e-12)
    assert float(pk.acceleration[4]) == pytest.approx(1.5 * D0 / (T0**2 * 0.25), rel=1e-12)
    neg = jax.vmap(lambda T: P.peaks(P.three_stage_split(T, D0, 0.3, check=False)).acceleration)(jnp.array([-1.0, jnp.nan]))
    assert np.isnan(np.asarray(neg)).all()


def test_peaks_in_a_jitted_program_are_traced_once_with_the_same_bits(monkeypatch):
    """Inside a jit trace, peaks and peak_acceleration are nested jits (jaxtraj.trace_once): a program that
    calls them at several places, under vmap and grad too, traces each once per shape, and its compiled
    results are the bits of the same program traced call by call (XLA inlines the call). A solver calls
    them at its start, its steps and its answer; the L-BFGS optimum's first trace took 3.6 s, 1.6 s after."""
    from jaxtraj import trace_once

    rng = np.random.default_rng(3)
    w, s = rng.uniform(0.01, 0.5, 64), rng.uniform(0.05, 0.95, 64)

    def program(w, s):
        def one(w, s):
            acc = lambda w: P.peak_acceleration(P.three_stage_split(2.0, 120.0, w, s, check=False))  # noqa: E731
            pk = P.peaks(P.three_stage_split(2.0, 120.0, w, s, check=False))
            return pk.velocity, pk.acceleration, pk.jerk, acc(w), jax.grad(acc)(w), acc(0.5 * w)

        return jax.vmap(one)(w, s)

    nested = jax.jit(lambda *a: program(*a)).trace(w, s)
    calls = [str(e.params["name"]) for e in nested.jaxpr.eqns if "jaxpr" in e.params and "name" in e.params]
    assert "peaks" in calls and calls.count("peak_acceleration") >= 3, calls  # the grad adds its own
    monkeypatch.setattr(trace_once, "under_jit", lambda: False)
    plain = jax.jit(lambda *a: program(*a)).trace(w, s)
    assert not [e for e in plain.jaxpr.eqns if e.params.get("name") in ("peaks", "peak_acceleration")]
    for a, b in zip(nested.lower().compile()(w, s), plain.lower().compile()(w, s)):
        assert np.isfinite(a).all()
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # bit for bit
