r"""Minimum time of the three-stage family, and the physical bounds it is held to.

By the scaling of the profiles (velocity ~ y3/x3, acceleration ~ y3/x3^2,
jerk ~ y3/x3^3 at fixed split and shape), the shortest duration in which a
three-stage move of shape ``(split, shape)`` meets the limits is

.. math:: x_3 = \max\Big(\sqrt{c_a |y_3| / a_{max}},\; c_v |y_3| / v_{max},\;
                        \sqrt[3]{c_j |y_3| / j_{max}}\Big),

with ``c_a, c_v, c_j`` its peaks for a unit move in unit time.
:func:`min_duration` minimises that over the symmetric form on the refined
grid of :mod:`jaxtraj.grid`. (A minimum cruise duration is not a limit here:
it would make the box depend on the unknown duration.)

The bounds, for the same move (closed forms, NumPy):

* :func:`bang_bang_duration`: the fastest move with ``|a| <= amax`` (and
  ``|v| <= vmax``): full acceleration, then full deceleration (with a cruise at
  ``vmax`` when it is reached). For a given time the least peak acceleration
  of any move is ``4 |y3| / x3^2``.
* :func:`scurve_duration`: the fastest move with ``|j| <= jmax`` too, the
  seven-segment jerk-limited S-curve that time-optimal generators such as
  Ruckig produce for a rest-to-rest move.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtraj import grid as _grid
from jaxtraj import objective as O
from jaxtraj import profile as P
from jaxtraj._checks import check_real

__all__ = ["MinTime", "min_duration", "min_time_grid", "bang_bang_duration", "scurve_duration",
           "scurve_peak_acceleration"]


class MinTime(NamedTuple):
    duration: float
    split: float
    shape: float
    peak_velocity: float
    peak_acceleration: float
    peak_jerk: float


def min_time_grid(amax, vmax, jmax, distance):
    """The grid search of :func:`min_duration` on arrays (``inf`` for an
    absent limit): ``(x, duration)``, ``x = (split, shape)``. Unjitted, so
    that a caller can keep its traced program (:mod:`jaxtraj.answers`)."""
    unit = O.make_problem(1.0, 1.0, dtype=amax.dtype)
    D = jnp.abs(distance)

    def duration(x):
        pk = P.peaks(O.SYMMETRIC.profile(x, unit))
        return jnp.maximum(jnp.maximum(jnp.sqrt(pk.acceleration * D / amax), pk.velocity * D / vmax),
                           jnp.cbrt(pk.jerk * D / jmax))

    # the shortest move lies where two of the three terms meet, along which the 2-D zoom goes astray
    g = _grid.optimum(unit, 101, 4, fn=duration, boundary=True)
    return g.x, g.value


_min_time_grid = jax.jit(min_time_grid)


_EPS = 2.0**-52


def min_duration(distance, amax, vmax=None, jmax=None, *, grid=None) -> MinTime:
    """Shortest duration of a three-stage move of ``distance`` within the limits.

    Args:
      distance: y3 [mm], finite, non-zero.
      amax: acceleration limit [mm/s^2], > 0.
      vmax, jmax: optional velocity [mm/s] and jerk [mm/s^3] limits, > 0.
      grid: the compiled :func:`min_time_grid` to call (default: its
        ``jax.jit``); the CLI passes the one it keeps traced across calls.

    Returns:
      :class:`MinTime` with the duration, the split ratio and ramp shape that
      achieve it, and the resulting peaks (each at or below its limit).
    """
    check_real("distance", distance)
    if float(distance) == 0:
        raise ValueError("distance = 0: a zero move takes no time; give a non-zero distance")
    check_real("amax", amax, lo=0.0, lo_open=True)
    for name, v in (("vmax", vmax), ("jmax", jmax)):
        if v is not None:
            check_real(name, v, lo=0.0, lo_open=True)
    if not P.DISTANCE_RANGE[0] <= abs(float(distance)) <= P.DISTANCE_RANGE[1]:
        # named here: the profile's check had named a duration the caller never gave (docs/faults.md, case 135)
        raise ValueError(f"distance = {float(distance):g}: outside the validity envelope; |distance| must be in "
                         f"[{P.DISTANCE_RANGE[0]:g}, {P.DISTANCE_RANGE[1]:g}] mm")
    dt = jnp.result_type(float)
    arr = lambda v: jnp.asarray(jnp.inf if v is None else v, dt)  # noqa: E731
    x, T = (grid or _min_time_grid)(arr(amax), arr(vmax), arr(jmax), arr(distance))
    T, w, s, D = float(T), float(x[0]), float(x[1]), float(distance)
    if P.outside_envelope(T, D):
        given = ", ".join(f"{n} = {float(v):g}" for n, v in (("amax", amax), ("vmax", vmax), ("jmax", jmax))
                          if v is not None)
        raise ValueError(f"{given}: the shortest move of {D:g} mm within these limits takes {T:.3g} s, outside the "
                         f"validity envelope (durations in [{P.DURATION_RANGE[0]:g}, {P.DURATION_RANGE[1]:g}] s)")
    pk = P.peaks(P.three_stage_split(T, D, w, s))
    # the grid's duration meets the limits up to rounding (200 mm/s^2 had come out 200.00000000000009): a
    # peak scales as T^-1 (velocity), T^-2 (acceleration), T^-3 (jerk), so T is raised by the largest
    # excess's root and 8 eps more (the peaks' own rounding is a few eps), until every peak is at or
    # below its limit, as promised
    limits = [(float(amax), 2)] + [(float(v), k) for v, k in ((vmax, 1), (jmax, 3)) if v is not None]
    for _ in range(4):
        got = {2: float(pk.acceleration), 1: float(pk.velocity), 3: float(pk.jerk)}
        if all(got[k] <= lim for lim, k in limits):
            break
        T = T * max(1.0, max((got[k] / lim) ** (1 / k) for lim, k in limits)) * (1 + 8 * _EPS)
        pk = P.peaks(P.three_stage_split(T, D, w, s))
    return MinTime(T, w, s, float(pk.velocity), float(pk.acceleration), float(pk.jerk))


def _check_limits(distance, amax=None, caps=(), duration=None) -> None:
    """A finite distance, a positive acceleration limit, caps ``(name, value)`` > 0 or inf (no cap, as
    :func:`jaxtraj.objective.make_problem` spells it) and a duration >= 0 (a limit of 0 had divided by zero,
    a negative one had given a duration; docs/faults.md, case 127)."""
    check_real("distance", distance)
    if amax is not None:
        check_real("amax", amax, lo=0.0, lo_open=True)
    for name, v in caps:
        if v is not None and not (np.ndim(v) == 0 and float(v) == math.inf):
            check_real(name, v, lo=0.0, lo_open=True)
    if duration is not None:
        check_real("duration", duration, lo=0.0)


def bang_bang_duration(distance, amax, vmax=None) -> float:
    """Fastest rest-to-rest time with ``|a| <= amax`` (and ``|v| <= vmax``)."""
    _check_limits(distance, amax, (("vmax", vmax),))
    D, a = abs(float(distance)), float(amax)
    if vmax is None or vmax * vmax / a >= D:
        return 2.0 * math.sqrt(D / a)
    v = float(vmax)
    return D / v + v / a


def _accel_phase(v, a, j):
    """Duration of the jerk-limited rise from rest to velocity v."""
    if v >= a * a / j:
        return v / a + a / j
    return 2.0 * math.sqrt(v / j)


def scurve_duration(distance, amax, jmax, vmax=None) -> float:
    """Fastest rest-to-rest time with ``|j| <= jmax``, ``|a| <= amax`` (and
    ``|v| <= vmax``): the seven-segment S-curve.

    The peak velocity ``v`` is the largest that the distance allows
    (``v * t_a(v) <= |distance|``, ``t_a`` the rise time) or ``vmax``; the
    duration is ``t_a(v) + |distance| / v``.
    """
    _check_limits(distance, amax, (("jmax", jmax), ("vmax", vmax)))
    D, a, j = abs(float(distance)), float(amax), float(jmax)
    if D == 0:
        return 0.0
    # largest v with v * t_a(v) = D, acceleration limit reached or not: the root a/2 (-r + sqrt(r^2 + 4 D / a))
    # of v^2 / a + v r = D, r = a / j, written without the cancellation and without squaring r (a limit of
    # 1e300 with vmax 0.5 had overflowed)
    r = a / j
    v = 2.0 * D / (r + math.hypot(r, 2.0 * math.sqrt(D / a)))
    if v < a * a / j:
        v = (D * math.sqrt(j) / 2.0) ** (2.0 / 3.0)
    if vmax is not None:
        v = min(v, float(vmax))
    return _accel_phase(v, a, j) + D / v


def scurve_peak_acceleration(distance, duration, jmax) -> float:
    """Least acceleration limit with which an S-curve of jerk limit ``jmax``
    does the move in ``duration`` (bisection on the monotone duration);
    ``inf`` when even an unlimited acceleration is too slow."""
    _check_limits(distance, caps=(("jmax", jmax),), duration=duration)
    D, T, j = abs(float(distance)), float(duration), float(jmax)
    if scurve_duration(D, 1e30, j) > T:
        return math.inf
    lo, hi = 4.0 * D / T**2 * (1 - 1e-12), 1e30
    for _ in range(200):
        mid = math.sqrt(lo * hi) if hi / lo > 1 + 1e-13 else 0.5 * (lo + hi)
        if scurve_duration(D, mid, j) > T:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return hi

