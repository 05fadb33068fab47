r"""The extended Kalman filter of Section 4.2 (eqs. 28-33).

State ``s = [position, velocity]`` [mm, mm/s]. The paper's constant-velocity
model (eqs. 28-31), with ``Delta`` the sample time:

.. math:: s_n = F s_{n-1} + [0, u_n]^T,\qquad F = [[1, \Delta], [0, 1]],
          \qquad u_n \sim N(0, q)

so the process noise covariance is ``Q = diag(0, q)``: ``q`` [(mm/s)^2] is
the variance of the velocity's change over one step. The model-based variant
(beyond the paper) predicts with the discretised servo instead,
``s_n = Ad s_{n-1} + b u_{n-1}`` with the known control voltage ``u``.

Observation (eq. 32): range and azimuth of the carriage, at ``(position, 0)``
on the axis of motion, seen from a sensor at ``(x, y)`` with ``y != 0`` (off
the axis). The azimuth is measured from the sensor's boresight ``heading``
and wrapped to ``[-pi, pi)``:

.. math:: h(s) = [\sqrt{(p - x)^2 + y^2},\ \mathrm{wrap}(\mathrm{atan2}(-y, p - x) - \mathrm{heading})]

The Jacobian of eq. (33) is taken by ``jax.jacfwd`` (:func:`jacobian` is the
analytic one, equal in the tests). Choices made where the paper is silent,
each a trap its users would otherwise meet (``docs/faults.md``):

* the covariance update is the Joseph form ``(I - K H) P (I - K H)^T + K R
  K^T``, symmetrised after every update, which stays positive definite in
  float32 where the short form ``(I - K H) P`` does not;
* the azimuth residual is wrapped to ``[-pi, pi)``, so a measurement that
  crosses the branch cut is a small residual, not one of ``2 pi``;
* the range is guarded: where it is (numerically) zero the Jacobian would be
  0/0, so the update is skipped and counted instead of producing NaN (the
  double-``where`` guard keeps the gradient finite too). An innovation
  covariance that is not positive definite also skips the update;
* all 2x2 algebra is written elementwise (no batched tiny matmuls, inverses
  or solves), which is what XLA runs fast when thousands of filters are
  vmapped.

Default sensor (:class:`Sensor`), chosen as plausible for a wafer-transport
axis because the paper gives no numbers: the sensor sits 150 mm beside the
middle of the 120 mm travel and looks at it square-on (so the line of sight
sweeps about +-22 degrees); range noise 0.05 mm (a triangulating laser
rangefinder of this class), azimuth noise 0.3 mrad (about 0.045 mm across the
line of sight at 150 mm, an optical angle sensor of modest cost). Those noise
levels are a few times the tracking error of a good PID on an exact sensor,
the regime where filtering the feedback matters. The default ``q`` takes the
standard deviation of the velocity change per step as the plan's peak
acceleration times the sample time, 0.3 mm/s at 1 ms (:func:`default_q`).

NEES ``e^T P^{-1} e`` (``e`` the error of the posterior) and NIS ``r^T S^{-1}
r`` (``r`` the innovation) are chi-square with 2 degrees of freedom for a
consistent filter; :data:`CHI2_99_2DOF` is the 99 % quantile used to count
exceedances.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtraj._checks import check_real, is_traced

__all__ = ["Sensor", "EKFState", "UpdateInfo", "observe", "observe_position", "jacobian", "update_scalars",
           "predict_scalars", "nees_scalars", "position_from_measurement", "wrap_angle",
           "cv_model", "default_q", "predict", "update", "update_range_azimuth", "nees", "check_sensor",
           "check_covariance", "CHI2_99_2DOF", "chi2_2dof_quantile"]


def chi2_2dof_quantile(p: float) -> float:
    """Quantile of the chi-square distribution with 2 degrees of freedom,
    exact (closed form: it is an exponential with mean 2, ``-2 ln(1 - p)``).

    The other quantiles (any dof, Student's t) are :mod:`jaxtraj.montecarlo`'s,
    from ``scipy.stats``."""
    # exact, not an approximation: the CDF 1 - exp(-x/2) inverts in closed form, so this core
    # kernel needs no scipy; log1p keeps small p accurate (tests/test_ekf.py: scipy to 1e-12)
    return -2.0 * math.log1p(-p)


CHI2_99_2DOF = chi2_2dof_quantile(0.99)

#: ranges below this [mm] count as zero: the observation's Jacobian is undefined there
MIN_RANGE = 1e-9


class Sensor(NamedTuple):
    """Range/azimuth sensor at ``(x, y)`` [mm], ``y`` off the axis of motion."""

    x: float = 60.0
    y: float = 150.0
    heading: float = -math.pi / 2  # boresight direction [rad]: square-on to the axis when y > 0
    range_std: float = 0.05  # [mm]
    azimuth_std: float = 3e-4  # [rad]

    @property
    def R(self):
        """Measurement noise covariance ``diag(range_std^2, azimuth_std^2)``."""
        return jnp.diag(jnp.stack([jnp.asarray(self.range_std) ** 2, jnp.asarray(self.azimuth_std) ** 2]))


class EKFState(NamedTuple):
    x: jax.Array  # (2,) [position, velocity]
    P: jax.Array  # (2, 2)


class UpdateInfo(NamedTuple):
    innovation: jax.Array  # (m,), azimuth wrapped
    S: jax.Array  # (m, m) innovation covariance
    nis: jax.Array
    skipped: jax.Array  # bool: update not applied (zero range, S not PD or not finite)
    failed: jax.Array  # bool: skipped although the geometry was valid (S not PD, non-finite result)


def wrap_angle(a):
    """``a`` wrapped to ``[-pi, pi)``.

    Not ``jnp.mod(a + pi, 2 pi) - pi``: XLA's float64 remainder is a library
    call per element, the largest cost of a vmapped loop step that wraps
    three angles (float64: 3.3 s -> 2.2 s for 10,000 seeds of 2,500 steps).
    The floor form gives the same bits (``tests/test_ekf.py``), except where
    the remainder rounds up to ``2 pi`` and ``jnp.mod``'s form returns ``pi``,
    outside the range; the guards return ``-pi`` there."""
    b = a + jnp.pi
    two_pi = jnp.asarray(2.0 * jnp.pi, b.dtype)
    r = b - jnp.floor(b * jnp.asarray(1.0 / (2.0 * jnp.pi), b.dtype)) * two_pi
    r = jnp.where(r < 0, r + two_pi, jnp.where(r >= two_pi, r - two_pi, r))
    return r - jnp.pi


def _geometry(sensor: Sensor, position):
    dx = position - sensor.x
    dy = -jnp.asarray(sensor.y, jnp.result_type(dx))
    r2 = dx * dx + dy * dy
    ok = r2 > MIN_RANGE**2
    # double where: the unsafe branch never sees 0/0, so values and gradients stay finite
    dx_s = jnp.where(ok, dx, 1.0)
    dy_s = jnp.where(ok, dy, 0.0)
    return dx_s, dy_s, ok


def observe(sensor: Sensor, s):
    """``h(s) = [range, azimuth]`` of eq. (32) for the state ``s = [p, v]``
    (a zero range gives ``[0, 0]``, flagged by the caller)."""
    return observe_position(sensor, s[0])


def jacobian(sensor: Sensor, s):
    """The analytic Jacobian of :func:`observe` (eq. 33):
    ``[[dx/r, 0], [-dy/r^2, 0]]`` with ``(dx, dy)`` from the sensor to the carriage."""
    dx, dy, ok = _geometry(sensor, s[0])
    r2 = dx * dx + dy * dy
    z = jnp.zeros_like(dx)
    h0 = jnp.where(ok, dx / jnp.sqrt(r2), 0.0)
    h1 = jnp.where(ok, -dy / r2, 0.0)
    return jnp.stack([jnp.stack([h0, z]), jnp.stack([h1, z])])


def position_from_measurement(sensor: Sensor, z):
    """The carriage position recovered directly from one measurement
    ``z = [range, azimuth]``: the along-axis component of the line of sight.
    This is what the "measurement" feedback path feeds the PID."""
    return sensor.x + z[0] * jnp.cos(z[1] + sensor.heading)


def cv_model(dt, q):
    """``(F, Q)`` of the paper's constant-velocity model (eq. 31)."""
    dt = jnp.asarray(dt)
    if not jnp.issubdtype(dt.dtype, jnp.inexact):
        # an integer sample time (dt = 1) had truncated q to an integer (docs/faults.md, case 128)
        dt = dt.astype(jnp.result_type(dt, q, float))
    q = jnp.asarray(q, dt.dtype)
    z = jnp.zeros_like(q)
    F = jnp.stack([jnp.stack([1.0 + z, dt + z]), jnp.stack([z, 1.0 + z])])
    Q = jnp.stack([jnp.stack([z, z]), jnp.stack([z, q])])
    return F, Q


def default_q(peak_acceleration: float, dt: float) -> float:
    """Velocity process noise variance [(mm/s)^2]: the velocity can change by
    about the plan's peak acceleration times the sample time in one step."""
    return float((peak_acceleration * dt) ** 2)


# --- small-matrix algebra, elementwise (fuses under vmap; no batched dots) ---

def _mm(a, b):
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def _mv(a, v):
    return jnp.sum(a * v[None, :], axis=1)


def _inv_pd(S):
    """Inverse of a 1x1 or 2x2 matrix in closed form, and whether it is
    positive definite and finite."""
    m = S.shape[0]
    if m == 1:
        s = S[0, 0]
        ok = (s > 0) & jnp.isfinite(s)
        return jnp.where(ok, 1.0 / jnp.where(ok, s, 1.0), 0.0)[None, None], ok
    if m != 2:
        raise ValueError(f"observation dimension = {m}: the closed-form update handles 1 or 2")
    a, b, d = S[0, 0], 0.5 * (S[0, 1] + S[1, 0]), S[1, 1]
    det = a * d - b * b
    ok = (a > 0) & (det > 0) & jnp.all(jnp.isfinite(S))
    inv_det = 1.0 / jnp.where(ok, det, 1.0)
    inv = jnp.stack([jnp.stack([d, -b]), jnp.stack([-b, a])]) * inv_det
    return jnp.where(ok, inv, 0.0), ok


def _symmetrise(P):
    return 0.5 * (P + P.T)


def predict(state: EKFState, F, Q, Bu=0.0) -> EKFState:
    """``x <- F x + Bu``, ``P <- F P F^T + Q`` (symmetrised)."""
    x = _mv(F, state.x) + Bu
    P = _symmetrise(_mm(_mm(F, state.P), F.T) + Q)
    return EKFState(x, P)


def update(state: EKFState, z, hx, H, R, residual: Callable = jnp.subtract, valid=True):
    """The measurement update for a general observation (EKF or, with a
    linear ``hx = H x``, the linear Kalman filter).

    ``hx`` is ``h`` at the prior, ``H`` the Jacobian there, ``R`` the noise
    covariance; ``residual(z, hx)`` the innovation (wrapped for angles). The
    covariance is updated in Joseph form and symmetrised. Where ``valid`` is
    false or ``S`` is not positive definite, the prior is returned unchanged
    and ``UpdateInfo.skipped`` is set.
    """
    P = state.P
    PHt = _mm(P, H.T)
    S = _symmetrise(_mm(H, PHt) + R)
    Si, ok = _inv_pd(S)
    ok = ok & valid
    K = _mm(PHt, Si)
    r = residual(z, hx)
    x_new = state.x + _mv(K, r)
    IKH = jnp.eye(P.shape[0], dtype=P.dtype) - _mm(K, H)
    P_new = _symmetrise(_mm(_mm(IKH, P), IKH.T) + _mm(_mm(K, R), K.T))
    nis = jnp.sum(r * _mv(Si, r))
    good = ok & jnp.all(jnp.isfinite(x_new)) & jnp.all(jnp.isfinite(P_new))
    out = EKFState(jnp.where(good, x_new, state.x), jnp.where(good, P_new, P))
    return out, UpdateInfo(r, S, jnp.where(good, nis, jnp.nan), ~good, valid & ~good)


def observe_position(sensor: Sensor, position):
    """``(range, azimuth)`` of the carriage at ``position`` (eq. 32 as a
    function of the position alone: the velocity is not observed)."""
    dx, dy, ok = _geometry(sensor, position)
    rng = jnp.where(ok, jnp.sqrt(dx * dx + dy * dy), 0.0)
    az = jnp.where(ok, wrap_angle(jnp.arctan2(dy, dx) - sensor.heading), 0.0)
    return jnp.stack([rng, az])


def _scalar_update(x, P, r, h, R, valid):
    """One scalar measurement with ``H = [h, 0]`` on ``x = (p, v)``, ``P =
    (a, b, c)`` for ``[[a, b], [b, c]]``: Kalman gain and Joseph form in
    closed form (symmetric by construction)."""
    p, v = x
    a, b, c = P
    s = h * h * a + R
    ok = valid & (s > 0) & jnp.isfinite(s)
    si = 1.0 / jnp.where(ok, s, 1.0)
    k0, k1 = a * h * si, b * h * si
    g0, g1 = 1.0 - k0 * h, -k1 * h
    t = g1 * a + b
    new_x = (p + k0 * r, v + k1 * r)
    new_P = (g0 * g0 * a + R * k0 * k0, g0 * t + R * k0 * k1, g1 * t + g1 * b + c + R * k1 * k1)
    # one reduction, not a chain of ands: XLA computes a reduction once, whereas
    # it would copy the chain (and the whole update it reads) into each of the
    # update's consumers, about 18 times per step of a vmapped loop
    good = ok & jnp.all(jnp.isfinite(jnp.stack([*new_x, *new_P])), axis=0)
    x_out = tuple(jnp.where(good, n, o) for n, o in zip(new_x, x))
    P_out = tuple(jnp.where(good, n, o) for n, o in zip(new_P, P))
    return x_out, P_out, jnp.where(good, r * r * si, 0.0), good


def update_scalars(x, P, z, sensor: Sensor):
    """The range/azimuth update on scalars: ``x = (p, v)``, ``P = (a, b, c)``
    (``[[a, b], [b, c]]``). Returns ``(x, P, nis, skipped, failed)``; see
    :func:`update_range_azimuth`, which is this function on arrays."""
    p0 = x[0]
    hx = observe_position(sensor, p0)
    dh = jax.jacfwd(lambda q: observe_position(sensor, q))(p0)  # eq. (33); the velocity column is 0
    _, _, valid = _geometry(sensor, p0)
    dtype = jnp.result_type(p0)
    R = (jnp.asarray(sensor.range_std, dtype) ** 2, jnp.asarray(sensor.azimuth_std, dtype) ** 2)
    r = (z[0] - hx[0], wrap_angle(z[1] - hx[1]))
    nis, skipped, failed = jnp.zeros((), dtype), jnp.zeros((), bool), jnp.zeros((), bool)
    for i in range(2):
        # the linearised residual at the current (partly updated) estimate
        ri = r[i] - dh[i] * (x[0] - p0)
        x, P, nis_i, good = _scalar_update(x, P, ri, dh[i], R[i], valid)
        nis = nis + nis_i
        skipped = skipped | ~good
        failed = failed | (valid & ~good)
    return x, P, jnp.where(skipped, jnp.nan, nis), skipped, failed


def predict_scalars(x, P, F, q, Bu=(0.0, 0.0)):
    """``x <- F x + Bu``, ``P <- F P F^T + diag(0, q)`` on scalars
    (``F = ((f00, f01), (f10, f11))``)."""
    (f00, f01), (f10, f11) = F
    p, v = x
    a, b, c = P
    x = (f00 * p + f01 * v + Bu[0], f10 * p + f11 * v + Bu[1])
    P = (f00 * (f00 * a + f01 * b) + f01 * (f00 * b + f01 * c),
         f10 * (f00 * a + f01 * b) + f11 * (f00 * b + f01 * c),
         f10 * (f10 * a + f11 * b) + f11 * (f10 * b + f11 * c) + q)
    return x, P


def nees_scalars(x, P, truth):
    """``e^T P^{-1} e`` on scalars (NaN where P is not PD)."""
    a, b, c = P
    ep, ev = truth[0] - x[0], truth[1] - x[1]
    det = a * c - b * b
    ok = (a > 0) & (det > 0)
    return jnp.where(ok, (c * ep * ep - 2 * b * ep * ev + a * ev * ev) / jnp.where(ok, det, 1.0), jnp.nan)


def update_range_azimuth(state: EKFState, z, sensor: Sensor):
    """The update of eqs. (32)-(33): Jacobian by ``jax.jacfwd`` at the prior,
    azimuth residual wrapped, skipped (and flagged) at zero range.

    Range and azimuth noise are independent (``R`` diagonal), so the update
    is applied as two scalar updates with the Jacobian of the prior, which in
    exact arithmetic equals the joint update (and filterpy's, to 1e-8 in the
    tests) but needs no 2x2 inverse: with a small ``R`` the joint ``S`` is
    nearly singular (``H`` has rank one) and its determinant cancels to zero
    in float32, whereas each scalar ``s_i = H_i P H_i^T + R_ii`` stays
    positive. The NIS is the sum of the normalised sequential innovations,
    equal to ``r^T S^{-1} r`` of the joint update. The arithmetic is
    :func:`update_scalars` (closed form, what the closed loop runs).
    """
    P = state.P
    x, (a, b, c), nis, skipped, failed = update_scalars(
        (state.x[0], state.x[1]), (P[0, 0], 0.5 * (P[0, 1] + P[1, 0]), P[1, 1]), z, sensor)
    hx = observe(sensor, state.x)
    H = jax.jacfwd(lambda s: observe(sensor, s))(state.x)
    dtype = P.dtype
    R = jnp.diag(jnp.stack([jnp.asarray(sensor.range_std, dtype) ** 2, jnp.asarray(sensor.azimuth_std, dtype) ** 2]))
    r = jnp.stack([z[0] - hx[0], wrap_angle(z[1] - hx[1])])
    S = _symmetrise(_mm(H, _mm(P, H.T)) + R)
    post = EKFState(jnp.stack(x), jnp.stack([jnp.stack([a, b]), jnp.stack([b, c])]))
    return post, UpdateInfo(r, S, nis, skipped, failed)


def nees(state: EKFState, truth):
    """``e^T P^{-1} e`` with ``e = truth - x`` (NaN where P is not PD)."""
    e = truth - state.x
    Pi, ok = _inv_pd(state.P)
    return jnp.where(ok, jnp.sum(e * _mv(Pi, e)), jnp.nan)


# --- host-side checks (before anything compiles) ---

def check_sensor(sensor: Sensor) -> None:
    """Raise ``ValueError`` for a sensor on the axis or bad noise levels."""
    check_real("sensor.x", sensor.x)
    check_real("sensor.y", sensor.y)
    check_real("sensor.heading", sensor.heading)
    if not is_traced(sensor.y) and np.min(np.abs(np.asarray(sensor.y, float))) < MIN_RANGE * 1e3:
        y = np.asarray(sensor.y, float).flat[np.argmin(np.abs(np.asarray(sensor.y, float)))]
        raise ValueError(f"sensor.y = {y:g}: the sensor must be off the axis of motion "
                         "(|y| > 0), or the carriage passes through it and the azimuth is undefined")
    check_real("sensor.range_std", sensor.range_std, lo=0.0, lo_open=True)
    check_real("sensor.azimuth_std", sensor.azimuth_std, lo=0.0, lo_open=True)


def check_covariance(name: str, P) -> None:
    """Raise ``ValueError`` unless ``P`` is a finite, symmetric, positive
    definite square matrix."""
    if is_traced(P):
        return
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.shape[0] != P.shape[1]:
        raise ValueError(f"{name}: must be a square matrix, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name} = {P.tolist()}: must be finite")
    if not np.allclose(P, P.T, rtol=1e-12, atol=0.0):
        raise ValueError(f"{name} = {P.tolist()}: must be symmetric")
    eig = np.linalg.eigvalsh(P)
    if eig.min() <= 0:
        raise ValueError(f"{name} = {P.tolist()}: must be positive definite (smallest eigenvalue {eig.min():.3g})")
