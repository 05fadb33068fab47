"""Monte Carlo over seeds and the EKF in the closed loop: the loop equals a
plain filterpy loop to 1e-9; keys by fold_in (chunked = one call, order does
not matter); common random numbers; statistics against scipy; flagged seeds
counted and excluded; bad seeds refused."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from jaxtraj import bench
from jaxtraj import closed_loop as CL
from jaxtraj import ekf as E
from jaxtraj import feedback as FB
from jaxtraj import montecarlo as MC
from jaxtraj import pid as PID
from jaxtraj import plant as Pl
from jaxtraj import profile as P
from jaxtraj import status

DT = 1e-3
A, B = Pl.state_space(Pl.paper_servo())
DISC = Pl.discretize(A, B, DT)
PROF = P.three_stage_split(2.0, 120.0, 0.21)
GAINS = PID.PIDGains(jnp.asarray(50.0), jnp.asarray(200.0), jnp.asarray(0.2))
SENSOR = E.Sensor()
CFG = FB.EKFConfig(q=0.0736, P0=jnp.diag(jnp.array([0.0025, 1.0])))


def test_closed_loop_with_ekf_equals_a_filterpy_loop():
    """profile -> range/azimuth sensor -> EKF -> incremental PID -> ZOH plant,
    against the benchmark's plain loop with filterpy on the same noise."""
    n = 2500
    key = MC.seed_key(0, 7)
    opts = CL.LoopOptions(dt=DT, n_steps=n)
    fb = FB.ekf(SENSOR, DT, CFG)
    m, est, tr = jax.jit(lambda k: CL.track(PROF, DISC.Ad, DISC.Bd, GAINS, fb, PID.PIDOptions(), opts, k,
                                            record="trajectory"))(key)
    noise = np.asarray(FB.draws(fb, key, n, jnp.float64))
    ref = np.asarray(P.evaluate(PROF, np.arange(n) * DT).position)
    pos, y, u = bench.filterpy_loop(ref, DISC.Ad, DISC.Bd, (50.0, 200.0, 0.2), SENSOR, CFG.q, np.asarray(CFG.P0),
                                    noise, DT)
    np.testing.assert_allclose(np.asarray(tr.position), pos, rtol=0, atol=1e-9)  # mm
    np.testing.assert_allclose(np.asarray(tr.feedback), y, rtol=0, atol=1e-9)  # mm
    np.testing.assert_allclose(np.asarray(tr.control), u, rtol=1e-9, atol=1e-9)  # V
    assert int(m.status) == status.OK
    assert float(m.rms_error) == pytest.approx(math.sqrt(np.mean((ref - pos) ** 2)), rel=1e-9)
    assert float(est["est_rms_position"]) == pytest.approx(math.sqrt(np.mean((y - pos) ** 2)), rel=1e-7)


def test_measurement_and_ekf_paths_see_the_same_noise():
    key = MC.seed_key(3, 11)
    a = FB.draws(FB.measurement(SENSOR), key, 100, jnp.float64)
    b = FB.draws(FB.ekf(SENSOR, DT, CFG), key, 100, jnp.float64)
    np.testing.assert_array_equal(a, b)
    # and the measurement path feeds the PID the position recovered from that noise
    opts = CL.LoopOptions(dt=DT, n_steps=100)
    _, est, tr = CL.track(PROF, DISC.Ad, DISC.Bd, GAINS, FB.measurement(SENSOR), PID.PIDOptions(), opts, key,
                          record="trajectory")
    _, est_ekf = CL.track(PROF, DISC.Ad, DISC.Bd, GAINS, FB.ekf(SENSOR, DT, CFG), PID.PIDOptions(), opts, key)
    assert set(est) == set(est_ekf) == set(FB.ESTIMATION_METRICS)
    z = jax.vmap(lambda p, w: E.observe(SENSOR, jnp.stack([p, 0.0])) + jnp.array([0.05, 3e-4]) * w)(tr.position, a)
    np.testing.assert_allclose(tr.feedback, jax.vmap(lambda zz: E.position_from_measurement(SENSOR, zz))(z),
                               rtol=0, atol=1e-12)


def _kernel(key, row, fixed):
    sensor = SENSOR._replace(range_std=row["range_std"])
    opts = CL.LoopOptions(dt=DT, n_steps=300)
    out = {}
    for name, fb in (("measurement", FB.measurement(sensor)), ("ekf", FB.ekf(sensor, DT, CFG))):
        m, est = CL.track(PROF, DISC.Ad, DISC.Bd, GAINS, fb, PID.PIDOptions(), opts, key)
        out.update({f"{name}_{k}": v for k, v in {**m._asdict(), **est}.items()})
    return out


def test_chunked_equals_one_call_and_order_does_not_matter():
    seeds = np.arange(20)
    one = MC.run(_kernel, seeds, {"range_std": [0.05]}, chunk=64, progress=False).table
    chunked = MC.run(_kernel, seeds, {"range_std": [0.05]}, chunk=7, progress=False).table
    pd.testing.assert_frame_equal(one, chunked, check_exact=False, rtol=1e-13, atol=0)
    shuffled = MC.run(_kernel, seeds[::-1].copy(), {"range_std": [0.05]}, chunk=7, progress=False).table
    pd.testing.assert_frame_equal(one, shuffled.iloc[::-1].reset_index(drop=True), check_exact=False, rtol=1e-13,
                                  atol=0)
    # another root gives other noise
    other = MC.run(_kernel, seeds, {"range_std": [0.05]}, root=1, chunk=64, progress=False).table
    assert not np.allclose(one["measurement_rms_error"], other["measurement_rms_error"])
    np.testing.assert_array_equal(MC.seed_key(5, 9), jax.random.fold_in(jax.random.PRNGKey(5), 9))


def test_a_nan_seed_is_flagged_and_leaves_the_others_alone():
    seeds = np.arange(12)
    clean = MC.run(_kernel, seeds, {"range_std": [0.05]}, chunk=8, progress=False).table
    mixed = MC.run(_kernel, seeds, {"range_std": [0.05, float("nan")]}, chunk=8, progress=False).table
    good = mixed[mixed["range_std"] == 0.05].reset_index(drop=True)
    pd.testing.assert_frame_equal(clean, good, check_exact=False, rtol=1e-13, atol=0)
    bad = mixed[mixed["range_std"].isna()]
    assert len(bad) == 12
    assert (bad["measurement_status"] != status.OK).all() and (bad["ekf_status"] != status.OK).all()
    st = MC.statistics(mixed, ("measurement", "ekf"), ("rms_error",), by=[])
    for _, r in st.iterrows():
        assert r["n"] == 12 and r["flagged"] == 12 and r["excluded"] == 12 and math.isfinite(r["mean"])
        assert r["mean"] == pytest.approx(clean[f"{r['path']}_rms_error"].mean(), rel=1e-12)


def test_paired_difference_with_common_random_numbers():
    """The paired CI equals scipy's t interval of the differences, and it is
    far narrower than the one of two independent means would be."""
    seeds = np.arange(40)
    df = MC.run(_kernel, seeds, {"range_std": [0.05]}, chunk=40, progress=False).table
    pr = MC.paired(df, "measurement", ("ekf",), ("rms_error",), by=[]).iloc[0]
    d = (df["ekf_rms_error"] - df["measurement_rms_error"]).to_numpy()
    lo, hi = sps.t.interval(0.95, len(d) - 1, loc=d.mean(), scale=sps.sem(d))
    assert pr["pairs"] == 40 and pr["mean_diff"] == pytest.approx(d.mean(), rel=1e-12)
    assert pr["ci_lo"] == pytest.approx(lo, rel=1e-9) and pr["ci_hi"] == pytest.approx(hi, rel=1e-9)
    assert pr["share_better"] == pytest.approx(np.mean(d < 0))
    independent = math.sqrt(df["ekf_rms_error"].var() + df["measurement_rms_error"].var())
    assert d.std(ddof=1) < 0.5 * independent


def test_summarise_against_numpy_and_scipy():
    rng = np.random.default_rng(0)
    v = rng.normal(3.0, 2.0, 500)
    v[7] = np.nan  # a non-finite value among OK rows: excluded and counted
    ok = np.ones(500, bool)
    ok[:10] = False
    s = MC.summarise(v, ok)
    used = v[10:]
    assert s["n"] == 490 and s["excluded"] == 10
    assert s["mean"] == pytest.approx(used.mean(), rel=1e-12)
    assert s["std"] == pytest.approx(used.std(ddof=1), rel=1e-12)
    assert (s["p5"], s["median"], s["p95"]) == pytest.approx(tuple(np.percentile(used, [5, 50, 95])), rel=1e-12)
    lo, hi = sps.t.interval(0.95, len(used) - 1, loc=used.mean(), scale=sps.sem(used))
    assert s["ci_lo"] == pytest.approx(lo, rel=1e-9) and s["ci_hi"] == pytest.approx(hi, rel=1e-9)
    s["nan"] = MC.summarise(v, np.zeros(500, bool))
    assert s["nan"]["n"] == 0 and s["nan"]["excluded"] == 500 and math.isnan(s["nan"]["mean"])


@pytest.mark.parametrize("df", [1, 2, 5, 10, 11, 20, 30, 100, 1000, 10**5])
def test_t_quantile(df):
    assert MC.t_quantile_975(df) == pytest.approx(sps.t.ppf(0.975, df), rel=1e-5)


@pytest.mark.parametrize("k", [30, 40, 200, 2000, 20000])
def test_chi2_quantile_and_nees_band(k):
    for p in (0.025, 0.975):
        assert MC.chi2_quantile(p, k) == pytest.approx(sps.chi2.ppf(p, k), rel=1e-3)
    lo, hi = MC.nees_band(k)  # k seeds: 2 k degrees of freedom
    assert lo == pytest.approx(sps.chi2.ppf(0.025, 2 * k) / k, rel=5e-4)
    assert hi == pytest.approx(sps.chi2.ppf(0.975, 2 * k) / k, rel=5e-4)


@pytest.mark.parametrize("seeds,match", [
    ([], "must be a non-empty"),
    ([1, 2, 2], "seed 2 appears 2 times"),
    ([-1, 3], "seed -1 is out of range"),
    ([0.5, 1.0], "must be integers"),
])
def test_bad_seeds(seeds, match):
    with pytest.raises(ValueError, match=match):
        MC.check_seeds(np.asarray(seeds))


def test_bad_root():
    with pytest.raises(ValueError, match="root = -1"):
        MC.run(_kernel, [0], {"range_std": [0.05]}, root=-1)


def test_diverged_filter_is_flagged_not_raised():
    """The paper's constant-velocity EKF in a stiff loop: its lag destabilises
    the loop; the row is flagged DIVERGED and the run goes on."""
    stiff = PID.PIDGains(jnp.asarray(1000.0), jnp.asarray(10000.0), jnp.asarray(3.0))
    opts = CL.LoopOptions(dt=DT, n_steps=2500)
    m, est = jax.jit(lambda k: CL.track(PROF, DISC.Ad, DISC.Bd, stiff, FB.ekf(SENSOR, DT, CFG), PID.PIDOptions(),
                                        opts, k))(MC.seed_key(0, 0))
    assert int(m.status) == status.DIVERGED and math.isnan(float(m.rms_error))
    m2, est2 = jax.jit(lambda k: CL.track(PROF, DISC.Ad, DISC.Bd, stiff,
                                          FB.ekf(SENSOR, DT, CFG, model=(DISC.Ad, DISC.Bd[:, 0])),
                                          PID.PIDOptions(), opts, k))(MC.seed_key(0, 0))
    assert int(m2.status) == status.OK and 0.5 < float(est2["nees"]) < 2.0


def test_the_nees_limit_alone_flags_an_inconsistent_filter():
    """The NEES criterion by itself (the stiff loop above diverges whatever the limit): the paper's loop with
    its filter (time-averaged NEES 5.94 on seed 0) is ok under the default limit of 100 and flagged diverged,
    its tracking metrics NaN, under a limit of 5; nothing else differs (the limit is traced: one compile)."""
    run = jax.jit(lambda lim, k: CL.track(PROF, DISC.Ad, DISC.Bd, GAINS, FB.ekf(SENSOR, DT, CFG._replace(nees_limit=lim)),
                                          PID.PIDOptions(), CL.LoopOptions(dt=DT, n_steps=2500), k))
    m, est = run(jnp.asarray(CFG.nees_limit), MC.seed_key(0, 0))
    assert CFG.nees_limit == 100.0 and int(m.status) == status.OK and 5.0 < float(est["nees"]) < 7.0
    m5, est5 = run(jnp.asarray(5.0), MC.seed_key(0, 0))
    assert int(m5.status) == status.DIVERGED and math.isnan(float(m5.rms_error))
    assert float(est5["nees"]) == float(est["nees"])  # the estimation metrics kept for diagnosis


def test_float32_agrees_with_float64_on_the_same_noise():
    """A seed's noise is drawn in float32 for both precisions, so the two runs
    are comparable seed by seed: RMS errors agree to 1e-3, NEES to 1e-2."""
    out = {}
    for dtype in (jnp.float64, jnp.float32):
        d = Pl.discretize(A, B, DT)
        Ad, Bd = d.Ad.astype(dtype), d.Bd.astype(dtype)
        prof = P.three_stage_split(jnp.asarray(2.0, dtype), jnp.asarray(120.0, dtype), jnp.asarray(0.21, dtype))
        g = PID.PIDGains(*(jnp.asarray(v, dtype) for v in (50.0, 200.0, 0.2)))
        cfg = FB.EKFConfig(q=0.0736, P0=jnp.diag(jnp.array([0.0025, 1.0], dtype)))
        res = {}
        for name, fb in (("measurement", FB.measurement(SENSOR)), ("ekf", FB.ekf(SENSOR, DT, cfg)),
                         ("ekf_model", FB.ekf(SENSOR, DT, cfg, model=(Ad, Bd[:, 0])))):
            f = jax.jit(jax.vmap(lambda s, fb=fb: CL.track(prof, Ad, Bd, g, fb, PID.PIDOptions(),
                                                           CL.LoopOptions(dt=DT, n_steps=2500), MC.seed_key(0, s))))
            m, est = f(jnp.arange(8, dtype=jnp.int32))
            assert m.rms_error.dtype == dtype
            res[name] = (np.asarray(m.rms_error, float), np.asarray(est["nees"], float), np.asarray(m.status))
        out[dtype] = res
    for name in out[jnp.float64]:
        r64, n64, s64 = out[jnp.float64][name]
        r32, n32, s32 = out[jnp.float32][name]
        np.testing.assert_array_equal(s32, s64)
        np.testing.assert_allclose(r32, r64, rtol=1e-3)
        if name != "measurement":
            np.testing.assert_allclose(n32, n64, rtol=1e-2)


def test_study_plant_runs_in_the_study_precision():
    # the builder (every study's loop) discretises in float64 and runs in the study's precision
    from jaxtraj import build as B
    from jaxtraj import specs as S

    sp = S.make(sensor={"feedback": "ekf"})
    d = B.discrete_plant(B.traced_values(sp, jnp.float32), B.static_of(sp), jnp.float32)
    assert d.Ad.dtype == jnp.float32 and d.Bd.dtype == jnp.float32
    m, est = B.run_one(sp, dtype=jnp.float32)
    assert m.rms_error.dtype == np.float32 and est["nees"].dtype == np.float32


@pytest.mark.parametrize("cfg,match", [
    (CFG._replace(q=-1.0), "filter.q = -1: must be a finite number >= 0"),
    (CFG._replace(P0=jnp.array([[1.0, 2.0], [2.0, 1.0]])), "filter.P0 = .*must be positive definite"),
    (CFG._replace(nees_limit=float("inf")), "filter.nees_limit = inf"),
])
def test_bad_ekf_config(cfg, match):
    with pytest.raises(ValueError, match=match):
        FB.check_ekf_config(cfg)
    FB.check_ekf_config(CFG)  # the good one passes


def test_model_based_filter_needs_the_two_state_servo():
    A3, B3 = Pl.state_space(Pl.paper_servo(L=0.002), inductance=True)
    d3 = Pl.discretize(A3, B3, DT)
    with pytest.raises(ValueError, match=r"model: the model-based filter predicts the two-state servo"):
        FB.ekf(SENSOR, DT, CFG, model=(d3.Ad, d3.Bd[:, 0]))


@pytest.mark.parametrize("impl, partitionable", [("threefry2x32", True), ("rbg", True), ("threefry2x32", False)])
def test_the_loop_sees_row_k_of_the_runs_noise_whatever_the_generator(impl, partitionable):
    """The measurement path feeds the PID the position recovered from the
    true state and step k's noise: row k of feedback.draws (jax.random.normal).
    A threefry key's numbers are computed in the step (jaxtraj.noise); a key
    of another generator's, or threefry's with the partitionable layout off,
    are drawn before the scan."""
    n, sensor = 300, SENSOR
    fb = FB.measurement(sensor)
    opts = CL.LoopOptions(dt=DT, n_steps=n)
    with jax.threefry_partitionable(partitionable):
        key = jax.random.key(5, impl=impl)
        _, _, tr = jax.jit(lambda k: CL.track(PROF, DISC.Ad, DISC.Bd, GAINS, fb, PID.PIDOptions(), opts, k,
                                              record="trajectory"))(key)
        w = FB.draws(fb, key, n, jnp.float64)
    x = jnp.stack([tr.position, tr.velocity], axis=1)
    want = jax.vmap(lambda xk, wk: E.position_from_measurement(sensor, FB._sense(sensor, xk, wk)))(x, w)
    np.testing.assert_allclose(np.asarray(tr.feedback), np.asarray(want), rtol=0, atol=1e-12)  # mm
    assert float(jnp.std(w)) == pytest.approx(1.0, rel=0.1)
