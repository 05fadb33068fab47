"""The benchmark's baselines (jaxtraj.baselines) run jaxtraj's closed loop
with the EKF: numba and NumPy in float64 equal jaxtraj to 1e-9 on its own
noise; numba in float32 really computes in float32 and agrees with jaxtraj's
float32 run within float32 rounding; numba drawing its own noise gives the
same statistics; dynamax's EKF filters the same measurements as jaxtraj's."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtraj import baselines as BL
from jaxtraj import build as B
from jaxtraj import feedback as FB
from jaxtraj import montecarlo as MC
from jaxtraj import paper_values as PV
from jaxtraj import specs as S
from jaxtraj import status

pytest.importorskip("numba")

# the loop `jaxtraj bench montecarlo` times: the paper's move, the PID fed the EKF, 2,500 steps
SPECS = S.make(move={"duration": PV.DURATION, "distance": PV.DISTANCE, "split": PV.SPLIT}, sensor={"feedback": "ekf"})
ST = B.static_of(SPECS)
EXACT_SEEDS = 4  # the first seeds of STAT_SEEDS, compared seed by seed
STAT_SEEDS = 64


def _jaxtraj(dtype, n_seeds):
    kernel = B.seed_kernel(ST, (BL.PATH,))
    fixed = B.traced_values(SPECS, dtype)
    f = jax.jit(jax.vmap(lambda seed: kernel(MC.seed_key(0, seed), {}, fixed)))
    return {k: np.asarray(v) for k, v in f(jnp.arange(n_seeds, dtype=jnp.int32)).items()}


@pytest.fixture(scope="module")
def jax64():
    return _jaxtraj(jnp.float64, STAT_SEEDS)


@pytest.fixture(scope="module")
def noise():
    return BL.jax_noise(np.arange(EXACT_SEEDS), ST.n_steps)


@pytest.fixture(scope="module")
def numba64(noise):
    return BL.numba_loop(BL.inputs(SPECS, np.float64), noise)


def _first(out, n=EXACT_SEEDS):
    return {k: v[:n] for k, v in out.items()}


def _assert_equal_metrics(got, want, rtol, what):
    assert set(got) == set(want), sorted(set(got) ^ set(want))
    np.testing.assert_array_equal(got["ekf.status"], want["ekf.status"], err_msg=f"{what}: status")
    assert np.all(want["ekf.status"] == status.OK)
    for k in want:
        assert got[k].dtype == want[k].dtype, (k, got[k].dtype, want[k].dtype)
        np.testing.assert_allclose(got[k], want[k], rtol=rtol, atol=0, equal_nan=True,
                                   err_msg=f"{what}: {k} differs from jaxtraj's beyond rel {rtol:g}")


def test_numba_float64_equals_jaxtraj_on_its_noise(numba64, jax64):
    _assert_equal_metrics(numba64, _first(jax64), 1e-9, "numba float64")


def test_numpy_vectorised_float64_equals_jaxtraj_on_its_noise(noise, jax64):
    _assert_equal_metrics(BL.numpy_vectorised(BL.inputs(SPECS, np.float64), noise), _first(jax64), 1e-9,
                          "numpy float64")


# float32: the loop's rounding errors drift apart over 2,500 steps (each run is a different float32
# rounding of the same float64 trajectory). Measured on 256 seeds, the largest |numba f32 - jaxtraj f32|
# is of the size of |jaxtraj f32 - jaxtraj f64|, i.e. float32 rounding, not a different algorithm:
# relative 1.1e-5 (rms_error), 4e-5 (nis), 6e-6 (control_effort), <= 4e-4 (estimation RMS, NEES, peaks,
# overshoot), 8e-4 (peak_acceleration, a difference quotient of the velocity); final_error (one sample)
# 6e-5 mm; the exceedance shares 2 steps in 2,500; settling_time one step. Tolerances below: 5x-15x that.
F32_RTOL = {"rms_error": 1e-4, "control_effort": 1e-4, "nis": 5e-4, "est_rms_position": 3e-3,
            "est_rms_velocity": 3e-3, "nees": 3e-3, "max_error": 3e-3, "overshoot": 3e-3, "peak_control": 3e-3,
            "peak_acceleration": 5e-3}
F32_ATOL = {"final_error": 5e-4, "nees_exceed": 10 / ST.n_steps, "nis_exceed": 10 / ST.n_steps,
            "settling_time": 5 * SPECS.loop.dt, "saturated_share": 0.0, "skipped_updates": 0.0}


def test_numba_float32_computes_in_float32_and_agrees_with_jaxtraj_float32(noise, numba64):
    inp = BL.inputs(SPECS, np.float32)
    assert inp.params.dtype == inp.Ad.dtype == inp.position.dtype == np.float32
    got = BL.numba_loop(inp, noise)
    want = _jaxtraj(jnp.float32, EXACT_SEEDS)
    assert set(got) == set(want)
    np.testing.assert_array_equal(got["ekf.status"], want["ekf.status"])
    assert set(F32_RTOL) | set(F32_ATOL) | {"residual_vibration", "status"} == set(BL.METRICS)
    for m, rtol in F32_RTOL.items():
        np.testing.assert_allclose(got[f"ekf.{m}"], want[f"ekf.{m}"], rtol=rtol, atol=0,
                                   err_msg=f"numba float32: {m} beyond rel {rtol:g} of jaxtraj float32")
    for m, atol in F32_ATOL.items():
        np.testing.assert_allclose(got[f"ekf.{m}"], want[f"ekf.{m}"], rtol=0, atol=atol,
                                   err_msg=f"numba float32: {m} beyond abs {atol:g} of jaxtraj float32")
    assert np.all(np.isnan(got["ekf.residual_vibration"]))
    # float32 arithmetic, not a float64 loop rounded at the end: rounding a float64 value to float32 moves
    # it by at most 2**-24 = 6e-8 relative, the float32 loop's drift moves these metrics by up to 1e-5 ..
    # 1e-3 (on a single seed it may happen to be small: 256 seeds' medians are 1e-6 .. 1e-4)
    for m in ("rms_error", "est_rms_position", "nees", "control_effort"):
        a, b = got[f"ekf.{m}"], numba64[f"ekf.{m}"]
        assert a.dtype == np.float32
        rel = np.abs(a.astype(np.float64) / b - 1)
        assert rel.max() > 5 * 2.0**-24 and rel.max() < 1e-3, (m, rel)
    # and no float32 value is ever widened inside the loop (numba promotes float32 op float64)
    run = BL._numba_kernel("float32")
    for ir in run.inspect_llvm().values():
        assert "atan2f" in ir and "fpext" not in ir


def test_numba_drawing_its_own_noise_has_jaxtraj_statistics(jax64):
    inp = BL.inputs(SPECS, np.float64)
    got = BL.numba_loop_drawn(inp, STAT_SEEDS)
    assert set(got) == set(jax64)
    assert np.all(got["ekf.status"] == status.OK)
    for k, v in got.items():
        if k == "ekf.settling_time":  # inf: still outside the band at the end (most of these noisy seeds)
            assert np.all((v >= 0) & ~np.isnan(v)), k
        elif k not in ("ekf.residual_vibration", "ekf.status"):
            assert np.all(np.isfinite(v)), k
    # reproducible (numba's generator is seeded per seed, whichever thread runs it); other draws than jaxtraj's
    again = BL.numba_loop_drawn(inp, STAT_SEEDS)
    np.testing.assert_array_equal(got["ekf.rms_error"], again["ekf.rms_error"])
    assert not np.any(got["ekf.rms_error"] == jax64["ekf.rms_error"])
    # the means of independent samples of the same distribution: within 5 standard errors of their
    # difference (the seed-to-seed spread is ~1 % of the mean, so this is a band of ~1 %, not 20 %)
    for m in ("rms_error", "est_rms_position", "est_rms_velocity", "nees", "nis", "control_effort"):
        a, b = got[f"ekf.{m}"], jax64[f"ekf.{m}"]
        se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
        assert abs(a.mean() - b.mean()) < 5 * se, (m, a.mean(), b.mean(), se)
        assert abs(a.mean() / b.mean() - 1) < 0.2, (m, a.mean(), b.mean())


def test_jax_noise_is_what_the_kernel_draws(noise):
    # the seed's key itself, not a key folded per path (the end-to-end equality above proves it too)
    fb = B.feedback_path(B.traced_values(SPECS, jnp.float64), ST, BL.PATH, None)
    assert noise.shape == (EXACT_SEEDS, ST.n_steps, 2) and noise.dtype == np.float32
    for s in range(EXACT_SEEDS):
        np.testing.assert_array_equal(noise[s], FB.draws(fb, MC.seed_key(0, s), ST.n_steps, jnp.float32))


@pytest.mark.parametrize("change, field", [({"sensor": {"feedback": "measurement"}}, "sensor.feedback"),
                                           ({"controller": {"form": "positional"}}, "controller.form"),
                                           ({"controller": {"feedforward": True}}, "controller.feedforward"),
                                           ({"plant": {"mode_freq": 20.0}}, "plant.mode_freq"),
                                           ({"loop": {"load_noise": 0.01}}, "loop.load_noise")])
def test_other_configurations_are_refused(change, field):
    specs = S.make(**{"sensor": {"feedback": "ekf"}, **change})
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        BL.inputs(specs, np.float64)


def test_missing_numba_says_how_to_install(monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "numba", None)
    with pytest.raises(ModuleNotFoundError, match=r"numba is not installed: pip install 'jaxtraj\[bench\]'"):
        BL._numba()


def test_dynamax_filters_the_same_measurements_as_jaxtrajs_ekf(noise):
    """The filter-only comparison (``bench montecarlo``'s ``filter only`` rows):
    dynamax's extended_kalman_filter (joint update, standard form) and
    jaxtraj's (sequential scalar Joseph updates) on the same model and the
    same measurements give the same estimates: in exact arithmetic they are
    one filter. dynamax sees the measurements in micrometres and microradians,
    where its 1e-9 diagonal boost of S is negligible (BL.dynamax_filter)."""
    pytest.importorskip("dynamax")
    inp = BL.inputs(SPECS, np.float64)
    z = BL.filter_measurements(inp, noise)
    assert z.shape == (EXACT_SEEDS, ST.n_steps, 2) and z.dtype == np.float64
    ours = np.asarray(BL.jaxtraj_filter(inp)(z))
    theirs = np.asarray(BL.dynamax_filter(inp)(z))
    assert ours.shape == theirs.shape == (EXACT_SEEDS, ST.n_steps, 2)
    np.testing.assert_allclose(theirs[..., 0], ours[..., 0], rtol=0, atol=1e-9, err_msg="position [mm]")
    np.testing.assert_allclose(theirs[..., 1], ours[..., 1], rtol=0, atol=1e-7, err_msg="velocity [mm/s]")
    # not vacuous: the estimate tracks the planned carriage the sensor read, to better than one range sigma
    rms = np.sqrt(np.mean((ours[..., 0] - inp.position) ** 2, axis=1))
    assert np.all((rms > 0) & (rms < SPECS.sensor.range_std)), rms
