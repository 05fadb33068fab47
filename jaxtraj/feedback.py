r"""What the PID is fed: the sensor and estimator part of the loop step
(Section 4.2, Remark 4: PID on the measurement vs PID on the EKF estimate).

A :class:`Feedback` is a set of pure functions that the closed loop calls at
every step ``k``:

* ``width``: how many standard normals a step draws (1 or 2). Step ``k``
  of a run with key ``key`` sees row ``k`` of ``jax.random.normal(key, (n,
  width), float32)``, cast to the loop's dtype (one key, no per-step
  splitting; drawn in float32 so that a seed's noise is the same in a float32
  and a float64 run). The loop computes that row inside the step
  (:func:`jaxtraj.noise.normal_block`); :func:`draws` gives all ``n`` rows;
* ``init(dtype) -> (state, sums)``: the estimator state and zeroed per-run sums;
* ``read(state, x_k, w_k) -> (state, y_k, terms)``: sense the true plant
  state ``x_k`` with the step's noise ``w_k`` (a tuple of ``width``
  scalars) and return what the controller sees;
  ``terms`` are per-step quantities the loop adds up;
* ``advance(state, u_k) -> state``: the time update once ``u_k`` is known;
* ``finish(sums, n) -> (metrics, bad)``: per-run estimation metrics and a
  flag for a diverged estimator.

Three paths: :func:`encoder` (exact, or with Gaussian position noise: issue 4's
sensor), :func:`measurement` (range/azimuth sensor, the position recovered
from each measurement directly) and :func:`ekf` (the same sensor through the
extended Kalman filter, optionally model-based). ``measurement`` and ``ekf``
with the same sensor draw identical noise from the same key, so the two paths
of one seed see the same realisation (common random numbers) and their
difference is a paired comparison.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from jaxtraj import ekf as E
from jaxtraj._checks import check_real

__all__ = ["Feedback", "EKFConfig", "encoder", "measurement", "ekf", "check_ekf_config", "draws",
           "ESTIMATION_METRICS", "DEFINED_METRICS"]

#: the estimation metrics every range/azimuth path reports (NaN where not defined)
ESTIMATION_METRICS = ("est_rms_position", "est_rms_velocity", "nees", "nees_exceed", "nis", "nis_exceed",
                      "skipped_updates")
#: the estimation metrics each path defines: the measurement path has no velocity, covariance or
#: innovation (those are NaN) and skips no update; the encoder path reports none
DEFINED_METRICS = {"encoder": (), "measurement": ("est_rms_position", "skipped_updates"),
                   "ekf": ESTIMATION_METRICS, "ekf_model": ESTIMATION_METRICS}


class Feedback(NamedTuple):
    name: str
    width: int
    init: Callable
    read: Callable
    advance: Callable
    finish: Callable


def draws(fb: Feedback, key, n: int, dtype) -> jax.Array:
    """All ``n`` steps' noise of a run at once, ``(n, fb.width)``: what the
    loop draws step by step (``tests/test_noise.py``: the same bits). Drawn
    in float32 whatever the loop's precision, so that a float32 and a float64
    run of one seed see the same noise (and float32 bits are half the cost)."""
    return jax.random.normal(key, (n, fb.width), jnp.float32).astype(dtype)


def encoder(noise_std=0.0) -> Feedback:
    """An encoder reading the carriage position with Gaussian noise [mm]."""

    def init(dtype):
        return (), {}

    def read(state, x, w):
        return state, x[0] + jnp.asarray(noise_std, x.dtype) * w[0], {}

    return Feedback("encoder", 1, init, read, lambda s, u: s, lambda sums, n: ({}, jnp.zeros((), bool)))


def _sense(sensor: E.Sensor, x, w):
    """The noisy measurement ``[range, azimuth]`` of the true carriage state."""
    h = E.observe(sensor, x[:2])
    z = h + jnp.stack([jnp.asarray(sensor.range_std, x.dtype) * w[0], jnp.asarray(sensor.azimuth_std, x.dtype) * w[1]])
    # the sensor reports angles in [-pi, pi): noise can carry one across the cut
    return jnp.stack([z[0], E.wrap_angle(z[1])])


def _zeros(dtype, names):
    return {k: jnp.zeros((), dtype) for k in names}


def measurement(sensor: E.Sensor) -> Feedback:
    """The PID fed the position recovered from each range/azimuth measurement."""
    E.check_sensor(sensor)  # a sensor on the axis or a negative noise level had run (docs/faults.md, case 129)

    def init(dtype):
        return (), _zeros(dtype, ("pos_sq",))

    def read(state, x, w):
        y = E.position_from_measurement(sensor, _sense(sensor, x, w))
        return state, y, {"pos_sq": (y - x[0]) ** 2}

    def finish(sums, n):
        m = {k: jnp.full_like(sums["pos_sq"], jnp.nan) for k in ESTIMATION_METRICS}  # DEFINED_METRICS: these two
        m.update(est_rms_position=jnp.sqrt(sums["pos_sq"] / n), skipped_updates=jnp.zeros_like(sums["pos_sq"]))
        return m, jnp.zeros((), bool)

    return Feedback("measurement", 2, init, read, lambda s, u: s, finish)


class EKFConfig(NamedTuple):
    """Traced settings of the filter path."""

    q: float  # velocity process noise variance per step [(mm/s)^2]
    P0: jax.Array  # (2, 2) initial covariance of [position, velocity]
    x0: jax.Array = (0.0, 0.0)  # initial estimate (the move starts at rest at 0)
    nees_limit: float = 100.0  # time-averaged NEES above this: the filter is flagged diverged


def ekf(sensor: E.Sensor, dt, cfg: EKFConfig, model=None) -> Feedback:
    """The PID fed the EKF's position estimate.

    ``model=None`` is the paper's constant-velocity prediction (eq. 31);
    ``model=(Ad, b)`` predicts with the discretised two-state servo and the
    known control voltage ``u`` (``b`` the voltage column of ``Bd``).
    The filter starts from ``cfg.x0`` with covariance ``cfg.P0`` as the
    prior of step 0. A run is flagged (``bad``) when its covariance turns
    non-finite, an update fails (innovation covariance not positive definite
    or a non-finite result, with a valid geometry), or its time-averaged NEES
    exceeds ``cfg.nees_limit`` (the consistent value is 2). Updates skipped
    at zero range are counted (``skipped_updates``), not flagged.
    """
    E.check_sensor(sensor)  # docs/faults.md, case 129: checked here as the specs check a sweep's rows
    check_ekf_config(cfg)
    check_real("dt", dt, lo=0.0, lo_open=True)
    if model is not None and (jnp.shape(model[0]) != (2, 2) or jnp.shape(model[1]) != (2,)):
        raise ValueError(f"model: the model-based filter predicts the two-state servo [position, velocity]; got Ad "
                         f"of shape {jnp.shape(model[0])} and b of shape {jnp.shape(model[1])} (use "
                         "plant.state_space without inductance or flexible mode)")
    names = ("pos_sq", "vel_sq", "nees", "nees_exc", "nis", "nis_exc", "skipped", "failed", "nonfinite")

    def init(dtype):
        x0 = jnp.asarray(cfg.x0, dtype)
        P0 = jnp.asarray(cfg.P0, dtype)
        # scalars (p, v) and (a, b, c) of [[a, b], [b, c]]: the closed-form 2x2 algebra XLA runs fast
        return ((x0[0], x0[1]), (P0[0, 0], 0.5 * (P0[0, 1] + P0[1, 0]), P0[1, 1])), _zeros(dtype, names)

    def read(state, x, w):
        z = _sense(sensor, x, w)
        xs, Ps, nis, skipped, failed = E.update_scalars(state[0], state[1], z, sensor)
        ep, ev = xs[0] - x[0], xs[1] - x[1]
        ne = E.nees_scalars(xs, Ps, (x[0], x[1]))
        one = jnp.ones((), x.dtype)
        terms = {"pos_sq": ep * ep, "vel_sq": ev * ev, "nees": ne, "nees_exc": jnp.where(ne > E.CHI2_99_2DOF, one, 0.0),
                 "nis": jnp.where(skipped, 0.0, nis), "nis_exc": jnp.where(nis > E.CHI2_99_2DOF, one, 0.0),
                 "skipped": jnp.where(skipped, one, 0.0), "failed": jnp.where(failed, one, 0.0),
                 "nonfinite": jnp.where(jnp.isfinite(Ps[0]) & jnp.isfinite(Ps[1]) & jnp.isfinite(Ps[2]), 0.0, one)}
        return (xs, Ps), xs[0], terms

    def advance(state, u):
        xs, Ps = state
        dtype = xs[0].dtype
        q = jnp.asarray(cfg.q, dtype)
        if model is None:
            F = ((1.0, jnp.asarray(dt, dtype)), (0.0, 1.0))
            return E.predict_scalars(xs, Ps, F, q)
        Ad, b = model
        Ad, b = jnp.asarray(Ad, dtype), jnp.asarray(b, dtype)
        F = ((Ad[0, 0], Ad[0, 1]), (Ad[1, 0], Ad[1, 1]))
        return E.predict_scalars(xs, Ps, F, q, (b[0] * u, b[1] * u))

    def finish(sums, n):
        used = jnp.maximum(n - sums["skipped"], 1.0)
        m = {"est_rms_position": jnp.sqrt(sums["pos_sq"] / n), "est_rms_velocity": jnp.sqrt(sums["vel_sq"] / n),
             "nees": sums["nees"] / n, "nees_exceed": sums["nees_exc"] / n, "nis": sums["nis"] / used,
             "nis_exceed": sums["nis_exc"] / used, "skipped_updates": sums["skipped"]}
        bad = (sums["nonfinite"] > 0) | (sums["failed"] > 0) | ~jnp.isfinite(m["nees"]) | (m["nees"] > cfg.nees_limit)
        return m, bad

    return Feedback("ekf" if model is None else "ekf_model", 2, init, read, advance, finish)


def check_ekf_config(cfg: EKFConfig) -> None:
    """Host-side check of the filter settings (before compiling)."""
    check_real("filter.q", cfg.q, lo=0.0)
    E.check_covariance("filter.P0", cfg.P0)
    check_real("filter.x0", cfg.x0)
    check_real("filter.nees_limit", cfg.nees_limit, lo=0.0, lo_open=True)
