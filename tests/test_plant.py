"""The servo of Section 4.1 and its discretisation: eq. (37) from Table 1,
scipy.signal.cont2discrete to 1e-12, step invariance, the semigroup property,
Euler and Tustin convergence orders, gradients and bad input."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.signal import cont2discrete

from jaxtraj import plant as Pl

SCIPY_NAME = {"zoh": "zoh", "tustin": "bilinear", "euler": "euler"}


def _models():
    yield "first order", Pl.state_space(Pl.paper_servo())
    yield "with inductance", Pl.state_space(Pl.paper_servo(L=2e-3, pitch=5.0), inductance=True)


def test_defaults_reproduce_eq_37():
    Hm, N1, _ = Pl.first_order(Pl.paper_servo())
    assert float(Hm) == pytest.approx(0.0236, rel=1e-12) and float(N1) == pytest.approx(1.95, rel=1e-12)
    A, B = Pl.state_space(Pl.paper_servo())
    # G(s) = 1.95 / (0.0236 s + 1) = 82.63 / (s + 42.37)
    assert float(-A[1, 1]) == pytest.approx(42.37, abs=5e-3)
    assert float(B[1, 0]) == pytest.approx(82.63, abs=5e-3)


def test_inductance_model_tends_to_first_order():
    # as L -> 0 the electrical pole runs away and the mechanical one tends to -1/Hm
    A, _ = Pl.state_space(Pl.paper_servo(L=1e-7), inductance=True)
    eig = np.sort(np.real(np.linalg.eigvals(np.asarray(A))))
    assert eig[1] == pytest.approx(-1 / 0.0236, rel=1e-4)
    assert eig[0] < -1e6


@pytest.mark.filterwarnings("ignore:dt = .*coarse")  # the inductance pole at the coarse dt: compared anyway
@pytest.mark.parametrize("method", Pl.METHODS)
@pytest.mark.parametrize("dt", [1e-4, 1e-3, 5e-3])
def test_discretisation_equals_scipy(method, dt):
    for name, (A, B) in _models():
        d = Pl.discretize(A, B, dt, method)
        n, m = B.shape
        ref = cont2discrete((np.asarray(A), np.asarray(B), np.eye(n), np.zeros((n, m))), dt, method=SCIPY_NAME[method])
        np.testing.assert_allclose(np.asarray(d.Ad), ref[0], rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(np.asarray(d.Bd), ref[1], rtol=0, atol=1e-12 * max(1, np.abs(ref[1]).max()),
                                   err_msg=name)


def test_zoh_is_step_invariant_and_a_semigroup():
    for name, (A, B) in _models():
        A_, B_ = np.asarray(A), np.asarray(B)
        dt = 1e-3
        d = Pl.discretize(A, B, dt)
        u = np.array([1.0, 0.0])  # a unit voltage step
        x = np.zeros(A_.shape[0])
        n = A_.shape[0]
        for k in range(1, 51):
            x = np.asarray(d.Ad) @ x + np.asarray(d.Bd) @ u
            # the continuous step response at t = k dt, from the augmented exponential
            M = np.zeros((n + 2, n + 2))
            M[:n, :n], M[:n, n:] = A_ * k * dt, B_ * k * dt
            exact = expm(M)[:n, n:] @ u
            np.testing.assert_allclose(x, exact, rtol=1e-10, atol=1e-12, err_msg=name)
        d2 = Pl.discretize(A, B, 2 * dt)
        np.testing.assert_allclose(np.asarray(d2.Ad), np.asarray(d.Ad @ d.Ad), rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(np.asarray(d2.Bd), np.asarray(d.Ad @ d.Bd + d.Bd), rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("method,order", [("euler", 1), ("tustin", 2)])
def test_euler_and_tustin_converge_to_zoh_at_their_orders(method, order):
    A, B = Pl.state_space(Pl.paper_servo())
    T = 0.1  # compare the state after a fixed time under a unit step
    errs = []
    for n in (100, 200, 400, 800):
        dt = T / n
        d, z = Pl.discretize(A, B, dt, method), Pl.discretize(A, B, dt, "zoh")
        x = xz = jnp.zeros(2)
        u = jnp.array([1.0, 0.0])
        for _ in range(n):
            x, xz = d.Ad @ x + d.Bd @ u, z.Ad @ xz + z.Bd @ u
        errs.append(float(jnp.max(jnp.abs(x - xz))))
    rates = [math.log2(errs[i] / errs[i + 1]) for i in range(3)]
    for r in rates:
        assert r == pytest.approx(order, abs=0.15), rates


def test_differentiable_in_parameters_and_sample_time():
    def f(theta):
        p = Pl.paper_servo()._replace(R=theta[0], Bm=theta[1])
        A, B = Pl.state_space(p)
        d = Pl.discretize(A, B, theta[2])
        return jnp.sum(d.Ad) + jnp.sum(d.Bd)

    th = jnp.array([2.1, 5.3e-3, 1e-3])
    g = np.asarray(jax.grad(f)(th))
    eps = th * 1e-6
    fd = np.array([(float(f(th.at[i].add(eps[i]))) - float(f(th.at[i].add(-eps[i])))) / (2 * float(eps[i]))
                   for i in range(3)])
    np.testing.assert_allclose(g, fd, rtol=1e-5)


@pytest.mark.parametrize("dt,match", [(0.0, "dt = 0: must be a finite number > 0"), (-1e-3, "dt = -0.001"),
                                      (math.nan, "dt = nan"), (math.inf, "dt = inf")])
def test_bad_sample_time(dt, match):
    A, B = Pl.state_space(Pl.paper_servo())
    with pytest.raises(ValueError, match=match):
        Pl.discretize(A, B, dt)


def test_bad_method_and_parameters():
    A, B = Pl.state_space(Pl.paper_servo())
    with pytest.raises(ValueError, match="method = 'rk4'"):
        Pl.discretize(A, B, 1e-3, "rk4")
    for field, value, match in (("Bm", 0.0, "plant.Bm = 0: must be a finite number > 0"),
                                ("R", -1.0, "plant.R = -1"), ("L", -1e-3, "plant.L = -0.001"),
                                ("pitch", math.nan, "plant.pitch = nan")):
        with pytest.raises(ValueError, match=match):
            Pl.check_params(Pl.paper_servo()._replace(**{field: value}))
        with pytest.raises(ValueError, match=match):  # the model checks its parameters (these had run)
            Pl.state_space(Pl.paper_servo()._replace(**{field: value}))
    # the electrical state divides by L: L = 0 with inductance=True had given an A of inf (an API review)
    with pytest.raises(ValueError, match="plant.L = 0: must be a finite number > 0"):
        Pl.state_space(Pl.paper_servo(L=0.0), inductance=True)


def test_coarse_sample_time_warns():
    A, B = Pl.state_space(Pl.paper_servo(L=2e-3), inductance=True)
    for method in ("euler", "tustin"):  # electrical pole ~ 1000 /s: Euler may be unstable, Tustin warps it
        with pytest.warns(UserWarning, match="dt is coarse"):
            Pl.discretize(A, B, 1e-3, method)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Pl.discretize(*Pl.state_space(Pl.paper_servo()), 1e-3, "euler")  # first order: fine
        Pl.discretize(A, B, 1e-3, "zoh")  # the hold is exact at any dt


def test_transfer_functions_eq_26_27_equal_the_state_space():
    """scipy's ss2tf of the first-order state space (angle, with pitch 2 pi mm:
    1 mm per rad) equals eq. (27); eq. (26) is its velocity part. Paper's
    numbers: 82.63 / (s + 42.37) (eq. 37)."""
    from scipy.signal import ss2tf

    p = Pl.paper_servo()
    tfs = Pl.transfer_functions(p)
    A, B = Pl.state_space(p)
    num, den = ss2tf(np.asarray(A), np.asarray(B)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)))
    n27, d27 = (np.asarray(v) for v in tfs["position"])
    np.testing.assert_allclose(num[0][-1] / den[-2], n27[0] / d27[1], rtol=1e-12)  # static gain of s P(s)
    np.testing.assert_allclose(den / den[0], d27 / d27[0], rtol=1e-12, atol=1e-12)
    n26, d26 = (np.asarray(v) for v in tfs["velocity"])
    assert n26[0] / d26[0] == pytest.approx(82.63, abs=0.01) and d26[1] / d26[0] == pytest.approx(42.37, abs=0.01)


def test_closed_loop_vmapped_over_plant_parameter_sets():
    """10,000 (inertia, torque constant, gain) rows in one compiled call: the
    plant is built and discretised inside the kernel; rows equal a loop."""
    from jaxtraj import closed_loop as CL, pid as PID, profile as P

    prof = P.three_stage_split(2.0, 120.0, 0.21)
    base = Pl.paper_servo()
    opts = CL.LoopOptions(dt=1e-3, n_steps=300)

    def one(bm_scale, am_scale, kp):
        p = base._replace(Bm=base.Bm * bm_scale, Am=base.Am * am_scale)
        d = Pl.discretize(*Pl.state_space(p), 1e-3)
        return CL.simulate(prof, d.Ad, d.Bd, PID.PIDGains(kp, 200.0, 0.2), PID.PIDOptions(), opts).rms_error

    rng = np.random.default_rng(1)
    n = 10_000
    rows = [jnp.asarray(rng.uniform(0.7, 1.3, n)), jnp.asarray(rng.uniform(0.8, 1.2, n)),
            jnp.asarray(10 ** rng.uniform(1, 2, n))]
    batched = np.asarray(jax.jit(jax.vmap(one))(*rows))
    assert np.isfinite(batched).all()
    single = jax.jit(one)
    for i in (0, 17, 4242, 9999):
        assert batched[i] == pytest.approx(float(single(*(r[i] for r in rows))), rel=1e-12)
    # heavier inertia, same gains: slower servo, larger lag error
    a = float(single(0.7, 1.0, 50.0))
    b = float(single(1.3, 1.0, 50.0))
    assert b > a
