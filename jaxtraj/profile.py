r"""Trajectory profiles of Section 2 of the paper, eqs (1)-(17).

The paper plans a rest-to-rest move from position 0 at time 0 to the distance
``y3`` at the duration ``x3`` in three stages: a quintic acceleration stage
(eq. 10) up to the knot ``(x1, y1)``, a linear cruise (eq. 11) to ``(x2, y2)``
and a quintic deceleration stage (eq. 12) to ``(x3, y3)``. The ends are at rest
(zero velocity and acceleration, eqs. 13-14), the acceleration is zero at both
knots, and the velocity at both knots equals the cruise velocity of eq. (17),
``(y2 - y1) / (x2 - x1)``. The code says ``t`` for the paper's ``x`` and
``position`` for its ``y``.

Every family is a :class:`Profile`: a piecewise polynomial of degree <= 5 whose
coefficients are stored per segment in *normalised* time ``s = (t - t_i) / h_i``
in ``[0, 1]``. Coefficients then have the magnitude of the distance whatever the
duration, which keeps durations from 1e-3 s to 1e3 s accurate in float32 (raw
time monomials are ill-conditioned for very short or long moves).

Besides the three-stage move (:func:`three_stage`, :func:`three_stage_split`)
the module offers the single-segment cubic of eqs. (2)-(6), the single-segment
quintic (eq. 7 with rest at both ends) and the trapezoidal velocity profile
that the paper's introduction names as the classical choice.

Exact peaks (:func:`peaks`, :func:`peak_acceleration`) come from the
polynomials' critical points, not from sampling. They are differentiable with
respect to the parameters almost everywhere: the critical points are computed
under ``stop_gradient``, which is exact because the derivative of the extremal
value with respect to the location of an interior extremum is zero (envelope
theorem), and it keeps root-finding branches out of the gradient.

All functions are pure and written for one profile; ``vmap`` them for batches.
Values that are concrete (not traced) are checked at call time and a bad one
raises ``ValueError``; in a traced batch use :func:`split_status` or
:func:`knots_status` to flag infeasible rows.

Negative distance: every family is linear in the distance, so a negative
distance gives the mirrored move (positions, velocities, accelerations and
jerks change sign; peaks, which are magnitudes, are unchanged). In the knots
form the knot positions must then lie in ``[distance, 0]`` in mirrored order.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtraj import status as _status
from jaxtraj import trace_once as _trace_once
from jaxtraj._checks import _fmt, check_order, check_real, is_traced

__all__ = [
    "Profile",
    "Sample",
    "Peaks",
    "UNDEFINED_PEAKS",
    "Knots",
    "three_stage",
    "three_stage_split",
    "split_knots",
    "cubic",
    "quintic",
    "trapezoid",
    "evaluate",
    "peaks",
    "peak_acceleration",
    "cruise_velocity",
    "knots_of",
    "split_status",
    "knots_status",
    "check_move",
    "check_split",
    "check_knots",
    "DEFAULT_SHAPE",
    "MONOTONE_SHAPE",
    "MIN_RAMP",
    "min_ramp",
    "short_ramp_text",
]

#: ramp shape of the symmetric ramp: the acceleration stage covers half the
#: distance it would cover at the cruise velocity, y1 = v * x1 / 2.
DEFAULT_SHAPE = 0.5
#: position is monotone (velocity never negative) for shape >= 0.4; below that
#: the carriage first moves backwards. The shape's allowed range is (0, 1].
MONOTONE_SHAPE = 0.4
_SHAPE_MAX = 1.0


def min_ramp(dtype=None) -> float:
    """The shortest ramp, as a share of the duration, that a profile is built for in ``dtype`` (default:
    JAX's default float, float64 with x64): 3 eps, 6.7e-16 in float64 and 3.6e-7 in float32.

    The breakpoints are times of the whole move, so a ramp's length is rounded to about eps x duration,
    and the peaks, which divide by its square and cube, are off by about 3 eps / share relative: below
    3 eps not one digit of them is right (a split of 1e-100 had given a null acceleration beside a
    finite jerk of 9e201)."""
    return 3 * float(jnp.finfo(_dtype_or_default(dtype)).eps)


def _dtype_or_default(dtype):
    return jnp.result_type(float) if dtype is None else dtype


#: :func:`min_ramp` in float64, jaxtraj's working precision
MIN_RAMP = min_ramp(np.float64)


class Profile(NamedTuple):
    """A piecewise polynomial move in normalised time.

    Attributes:
      breaks: ``(n + 1,)`` segment boundaries in seconds, ``breaks[0] = 0``,
        ``breaks[-1]`` = the duration. A segment may have zero length (the
        cruise of the three-stage move at split ratio 0.5).
      coeffs: ``(n, 6)`` coefficients ``c_k`` of
        ``position = sum_k c_k s**k`` with ``s = (t - breaks[i]) / h_i``.
    """

    breaks: jax.Array
    coeffs: jax.Array


class Sample(NamedTuple):
    """Position and its first three time derivatives, shaped like the times."""

    position: jax.Array
    velocity: jax.Array
    acceleration: jax.Array
    jerk: jax.Array


class Peaks(NamedTuple):
    """Exact maxima of |velocity|, |acceleration| and |jerk| over the move.

    A value is ``inf`` where the next-lower derivative jumps (the cubic's and
    the trapezoid's acceleration jump at rest, so their jerk is impulsive).
    """

    velocity: jax.Array
    acceleration: jax.Array
    jerk: jax.Array


class Knots(NamedTuple):
    """The paper's knots (x1, y1, x2, y2): end of the acceleration stage and
    start of the deceleration stage, in seconds and millimetres."""

    t1: jax.Array
    p1: jax.Array
    t2: jax.Array
    p2: jax.Array


# --------------------------------------------------------------------------
# polynomial helpers: a polynomial is a Python list of arrays (ascending
# powers), so that under vmap every operation is elementwise on the batch axis
# and XLA vectorises that axis instead of tiny (3, 6) inner arrays


def _pderiv(c: list) -> list:
    return [k * c[k] for k in range(1, len(c))]


def _pval(c: list, s):
    out = c[-1]
    for ck in reversed(c[:-1]):
        out = out * s + ck
    return out


def _float(x) -> jax.Array:
    """A scalar of the move in float32 or float64 (ints become the default float). A kernel builds one
    move, so an array is refused (``jax.vmap`` builds many); so is half precision, whose 3 digits lose
    the peaks silently (float16 had given 6.38 mm/s^2 for 271.25)."""
    x = jnp.asarray(x)
    if x.ndim:
        raise ValueError(f"an input of shape {x.shape}: the profile kernels build one move from scalars; "
                         "jax.vmap them over many (README, 'Python API')")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    elif jnp.finfo(x.dtype).bits < 32:
        raise ValueError(f"an input of dtype {x.dtype}: the profile kernels compute in float32 or float64 "
                         "(half precision keeps 3 digits, too few for the peaks)")
    return x


# --------------------------------------------------------------------------
# families


def _ramp_up(h, p_end, v_end):
    """Quintic of eqs. (15)-(16) in normalised time: rest at s = 0, position
    ``p_end``, velocity ``v_end`` and zero acceleration at s = 1."""
    Y, V = p_end, v_end * h
    zero = jnp.zeros_like(Y)
    return jnp.stack([zero, zero, zero, 10 * Y - 4 * V, 7 * V - 15 * Y, 6 * Y - 3 * V])


def _ramp_down(h, p_start, v_start, remaining):
    """Deceleration quintic (eq. 12): position ``p_start``, velocity
    ``v_start`` and zero acceleration at s = 0, rest after ``remaining`` more
    millimetres at s = 1. Taking the remaining distance rather than the end
    position avoids the cancellation ``distance - p_start`` for short ramps."""
    V = v_start * h
    d = remaining - V
    zero = jnp.zeros_like(d)
    return jnp.stack([p_start, V, zero, 10 * d + 4 * V, -15 * d - 7 * V, 6 * d + 3 * V])


def _line(h, p_start, v):
    zero = jnp.zeros_like(p_start)
    return jnp.stack([p_start, v * h, zero, zero, zero, zero])


def _three_stage(knots: Knots, duration, distance, velocity, remaining=None) -> Profile:
    t1, p1, t2, p2 = knots
    if remaining is None:
        remaining = distance - p2
    breaks = jnp.stack([jnp.zeros_like(t1), t1, t2, duration])
    coeffs = jnp.stack(
        [
            _ramp_up(t1, p1, velocity),
            _line(t2 - t1, p1, velocity),
            _ramp_down(duration - t2, p2, velocity, remaining),
        ]
    )
    return Profile(breaks, coeffs)


#: the validity envelope (tested: no NaN, end conditions to 1e-9, peaks equal to the closed forms): a
#: concrete move outside it is refused on the host rather than computed wrongly (the peaks' root
#: formulas square the coefficients, which overflow or underflow far outside it)
DURATION_RANGE = (1e-3, 1e3)  # [s]
DISTANCE_RANGE = (1e-3, 1e6)  # |distance| [mm], or exactly 0 (the zero move)


def outside_envelope(duration, distance):
    """Elementwise: the move lies outside :data:`DURATION_RANGE` x :data:`DISTANCE_RANGE`."""
    T, D = np.asarray(duration, dtype=float), np.abs(np.asarray(distance, dtype=float))
    return (~(T >= DURATION_RANGE[0]) | ~(T <= DURATION_RANGE[1])
            | ((D != 0) & (~(D >= DISTANCE_RANGE[0]) | ~(D <= DISTANCE_RANGE[1]))))


def envelope_text(names=("duration", "distance")) -> str:
    return (f"{names[0]} in [{DURATION_RANGE[0]:g}, {DURATION_RANGE[1]:g}] s and |{names[1]}| 0 or in "
            f"[{DISTANCE_RANGE[0]:g}, {DISTANCE_RANGE[1]:g}] mm (the tested validity envelope)")


def check_move(duration, distance, names=("duration", "distance")) -> None:
    """Raise ``ValueError`` for a concrete non-positive or non-finite duration,
    a non-finite distance, or a move outside the validity envelope (traced
    values pass)."""
    check_real(names[0], duration, lo=0.0, lo_open=True)
    check_real(names[1], distance)
    if not (is_traced(duration) or is_traced(distance)):
        bad = outside_envelope(duration, distance)
        if np.any(bad):
            T = np.broadcast_to(np.asarray(duration, float), bad.shape)[bad].flat[0] if bad.ndim else float(duration)
            D = np.broadcast_to(np.asarray(distance, float), bad.shape)[bad].flat[0] if bad.ndim else float(distance)
            raise ValueError(f"{names[0]} = {T:g}, {names[1]} = {D:g}: outside the validity envelope; must be "
                             + envelope_text(names))


def check_split(duration, distance, split, shape=DEFAULT_SHAPE) -> None:
    """The checks of :func:`three_stage_split`, without building the profile."""
    check_move(duration, distance)
    check_real("split", split, lo=0.0, hi=0.5, lo_open=True)
    _check_ramp("split", split, dtype=_working_dtype(duration, split))
    check_real("shape", shape, lo=0.0, hi=_SHAPE_MAX, lo_open=True)


def _working_dtype(*xs):
    """The float dtype a kernel builds concrete ``xs`` in (Python floats: JAX's default float)."""
    arrays = (x for x in xs if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating))
    return jnp.result_type(float, *arrays)


def _check_ramp(name: str, share, value=None, dtype=None) -> None:
    """A concrete ramp ``share`` of the duration of at least :func:`min_ramp` of ``dtype`` (``value``: what
    ``name`` holds, where the share is derived from it)."""
    if is_traced(share):
        return
    floor = min_ramp(dtype)
    arr = np.asarray(share, dtype=float)
    bad = arr < floor
    if np.any(bad):
        i = int(np.argmax(bad.reshape(-1))) if arr.ndim else 0
        shown = float(arr.reshape(-1)[i])
        v = shown if value is None else float(np.asarray(value, dtype=float).reshape(-1)[i])
        raise ValueError(f"{name} = {_fmt(v)}: {short_ramp_text(shown, dtype)}")


def short_ramp_text(share: float, dtype=None) -> str:
    """Why a ramp ``share`` under :func:`min_ramp` of ``dtype`` is refused (the kernels' and the specs' words)."""
    precision = np.dtype(_dtype_or_default(dtype)).name
    return (f"a ramp of {share:.3g} of the duration is rounded away against it (below {min_ramp(dtype):.2g}, "
            f"3 eps of {precision}, no digit of the peaks is right)")


def check_knots(knots: Knots, duration, distance) -> None:
    """The checks of :func:`three_stage`, without building the profile."""
    check_move(duration, distance)
    t1, p1, t2, p2 = knots
    for n, v in (("knots.t1", t1), ("knots.p1", p1), ("knots.t2", t2), ("knots.p2", p2)):
        check_real(n, v)
    if not any(is_traced(x) for x in (t1, p1, t2, p2)):
        same = (np.asarray(t1, float) == np.asarray(t2, float)) & (np.asarray(p1, float) == np.asarray(p2, float))
        if np.any(same):
            # the cruise velocity is (p2 - p1) / (t2 - t1) = 0 / 0: the knots do not fix the velocity where
            # the ramps meet (optimize's knots at split 0.5, (1, 60, 1, 60), stand for every ramp shape)
            i = int(np.argmax(same.reshape(-1))) if same.ndim else 0
            tt, pp = (float(np.asarray(x, float).reshape(-1)[i]) for x in (t1, p1))
            raise ValueError(f"knots.t1 = {_fmt(tt)}, knots.t2 = {_fmt(tt)}: a cruise of zero length (p1 = p2 = "
                             f"{_fmt(pp)}) leaves the knots form without the velocity where the ramps meet; give "
                             "the split form (split 0.5 and a shape for the symmetric move)")
    check_order(("0", "knots.t1", "knots.t2", "duration"), (0.0, t1, t2, duration), (True,) * 3)
    if not any(is_traced(x) for x in (t1, t2, duration)):
        T, dt_ = np.asarray(duration, float), _working_dtype(t1, t2, duration)
        _check_ramp("knots.t1", np.asarray(t1, float) / T, t1, dt_)
        _check_ramp("knots.t2", (T - np.asarray(t2, float)) / T, t2, dt_)
    if not any(is_traced(x) for x in (distance, p1, p2)):
        # the position chain runs along the direction of the move
        if np.all(np.asarray(distance, dtype=float) < 0):
            names, values = ("distance", "knots.p2", "knots.p1", "0"), (distance, p2, p1, 0.0)
        else:
            names, values = ("0", "knots.p1", "knots.p2", "distance"), (0.0, p1, p2, distance)
        check_order(names, values, (False,) * 3)


def three_stage(knots: Knots, duration, distance, check: bool = True) -> Profile:
    r"""The paper's three-stage move from its free knots (x1, y1, x2, y2).

    Eqs. (10)-(17): quintic acceleration stage from rest at 0 to ``(t1, p1)``,
    cruise at ``v = (p2 - p1) / (t2 - t1)`` (eq. 17) to ``(t2, p2)``, quintic
    deceleration stage to rest at ``(duration, distance)``.

    Args:
      knots: :class:`Knots` with ``0 < t1 < t2 < duration`` and positions
        ``0 <= p1 <= p2 <= distance`` (mirrored for a negative distance).
      duration: move time x3 in seconds, > 0.
      distance: move length y3 in millimetres, finite.
      check: run the host-side checks on concrete values (optimisers pass
        False for trial points, which may be infeasible; flag those with
        :func:`knots_status`). Traced values are never checked.

    Returns:
      The :class:`Profile` (three segments).

    Example:
      >>> from jaxtraj.profile import Knots, three_stage, peak_acceleration
      >>> p = three_stage(Knots(0.42, 15.95, 1.58, 104.05), 2.0, 120.0)
      >>> round(float(peak_acceleration(p)), 1)
      271.2
    """
    if check:
        check_knots(knots, duration, distance)
    t1, p1, t2, p2 = (_float(k) for k in knots)
    duration, distance = _float(duration), _float(distance)
    dt = t2 - t1
    velocity = (p2 - p1) / jnp.where(dt > 0, dt, 1.0)
    return _three_stage(Knots(t1, p1, t2, p2), duration, distance, velocity)


def split_knots(duration, distance, split, shape=DEFAULT_SHAPE, check: bool = True) -> tuple[Knots, jax.Array]:
    r"""Knots and cruise velocity of the symmetric three-stage move.

    The acceleration and deceleration stages both last ``split * duration``
    (the paper's w = x1 / x3) and each covers ``shape * v * t1`` of the
    distance, where ``v`` is the cruise velocity. The distance condition
    ``2 * shape * v * t1 + v * (duration - 2 * t1) = distance`` gives

    .. math:: v = \frac{y_3}{x_3 - 2 x_1 (1 - \sigma)}.

    ``shape = 0.5`` is the symmetric ramp (y1 = v * x1 / 2). At ``split = 0.5``
    the cruise vanishes and ``v`` stays finite.

    ``check``: run :func:`check_split` on concrete values (a split of 0.7 had given knots out of order).

    Returns:
      ``(Knots(t1, p1, t2, p2), v)``.
    """
    if check:
        check_split(duration, distance, split, shape)
    duration, distance = _float(duration), _float(distance)
    split, shape = _float(split), _float(shape)
    t1 = split * duration
    velocity = distance / (duration - 2.0 * t1 * (1.0 - shape))
    ramp = shape * velocity * t1
    return Knots(t1, ramp, duration - t1, distance - ramp), velocity


def three_stage_split(duration, distance, split, shape=DEFAULT_SHAPE, check: bool = True) -> Profile:
    r"""The symmetric three-stage move, parametrised by the split ratio.

    Args:
      duration: move time x3 in seconds, > 0.
      distance: move length y3 in millimetres, finite (negative: mirrored move).
      split: share w = x1 / x3 of the duration spent accelerating, in (0, 0.5].
        At 0.5 the cruise stage has zero length.
      shape: ramp shape sigma in (0, 1]: the acceleration stage covers
        ``sigma * v * x1`` (default 0.5, the symmetric ramp). Position is
        monotone for sigma >= 0.4 (:data:`MONOTONE_SHAPE`).
      check: run the host-side checks on concrete values (see :func:`three_stage`).

    Returns:
      The :class:`Profile` (three segments; see :func:`split_knots`).

    Example:
      >>> from jaxtraj.profile import three_stage_split, peak_acceleration
      >>> round(float(peak_acceleration(three_stage_split(2.0, 120.0, 0.21))), 1)
      271.2
    """
    if check:
        check_split(duration, distance, split, shape)
    knots, velocity = split_knots(duration, distance, split, shape, check=False)
    # the deceleration ramp covers the same distance as the acceleration ramp
    return _three_stage(knots, _float(duration), _float(distance), velocity, remaining=knots.p1)


def cubic(duration, distance) -> Profile:
    r"""Single-segment cubic of eqs. (2)-(6): rest-to-rest in position and
    velocity only, ``y = y3 (3 s^2 - 2 s^3)``. Its acceleration jumps at both
    ends, so its peak jerk is ``inf``."""
    check_move(duration, distance)
    duration, distance = _float(duration), _float(distance)
    z = jnp.zeros_like(distance)
    coeffs = jnp.stack([z, z, 3 * distance, -2 * distance, z, z])[None]
    return Profile(jnp.stack([jnp.zeros_like(duration), duration]), coeffs)


def quintic(duration, distance) -> Profile:
    r"""Single-segment quintic (eq. 7) at rest at both ends (zero velocity and
    acceleration): ``y = y3 (10 s^3 - 15 s^4 + 6 s^5)``, the minimum-jerk move."""
    check_move(duration, distance)
    duration, distance = _float(duration), _float(distance)
    z = jnp.zeros_like(distance)
    coeffs = jnp.stack([z, z, z, 10 * distance, -15 * distance, 6 * distance])[None]
    return Profile(jnp.stack([jnp.zeros_like(duration), duration]), coeffs)


def trapezoid(duration, distance, split=1.0 / 3.0) -> Profile:
    r"""Trapezoidal velocity profile: constant acceleration for
    ``split * duration``, cruise, constant deceleration for the same time.

    Cruise velocity ``v = distance / (duration * (1 - split))``, acceleration
    ``v / (split * duration)``. The acceleration jumps at four instants, so the
    peak jerk is ``inf``. ``split`` in (0, 0.5].
    """
    check_move(duration, distance)
    check_real("split", split, lo=0.0, hi=0.5, lo_open=True)
    _check_ramp("split", split, dtype=_working_dtype(duration, split))
    duration, distance, split = _float(duration), _float(distance), _float(split)
    ta = split * duration
    v = distance / (duration - ta)
    z = jnp.zeros_like(distance)
    ramp = v * ta / 2
    coeffs = jnp.stack(
        [
            jnp.stack([z, z, ramp, z, z, z]),
            _line(duration - 2 * ta, ramp, v),
            jnp.stack([distance - ramp, v * ta, -ramp, z, z, z]),
        ]
    )
    breaks = jnp.stack([jnp.zeros_like(ta), ta, duration - ta, duration])
    return Profile(breaks, coeffs)


# --------------------------------------------------------------------------
# evaluation


def evaluate(profile: Profile, t) -> Sample:
    """Position, velocity, acceleration and jerk at times ``t`` (any shape).

    Before 0 and after the duration the move is at rest at its end states
    (velocity, acceleration and jerk zero). At an interior break the segment
    that starts there is used; at the duration the last segment's left limit.
    """
    _one_profile(profile, "evaluate")
    breaks, coeffs = profile
    t = jnp.asarray(t, dtype=coeffs.dtype)
    duration = breaks[-1]
    tc = jnp.clip(t, breaks[0], duration)
    # number of interior breaks at or before t: never selects a zero-length
    # segment, because t >= its start implies t >= its (equal) end
    idx = jnp.sum(tc[..., None] >= breaks[1:-1], axis=-1)
    start = breaks[idx]
    h = breaks[idx + 1] - start
    h = jnp.where(h > 0, h, 1.0)
    s = (tc - start) / h
    rows = coeffs[idx]
    c = [rows[..., k] for k in range(coeffs.shape[1])]
    inside = (t >= breaks[0]) & (t <= duration)
    out = [_pval(c, s)]
    for order in (1, 2, 3):
        c = _pderiv(c)
        out.append(jnp.where(inside, _pval(c, s) / h**order, 0.0))
    return Sample(*out)


#: the peaks a family does not have: no cruise (NaN) or a jump in the acceleration (an impulsive jerk, inf)
UNDEFINED_PEAKS = {"three-stage": (), "cubic": ("cruise_velocity", "peak_jerk"), "quintic": ("cruise_velocity",),
                   "trapezoid": ("peak_jerk",)}


def _one_profile(profile: Profile, what: str) -> None:
    # shapes are static: a batch (three_stage_split vmapped, its result used outside) is refused at trace
    # time; knots_of had read another row's breaks as its knots and peaks had raised an IndexError
    # (docs/faults.md, case 133)
    b, c = jnp.shape(profile.breaks), jnp.shape(profile.coeffs)
    if len(b) != 1 or len(c) != 2 or c[0] != b[0] - 1:
        raise ValueError(f"a profile of breaks {b} and coeffs {c}: {what} takes one move, breaks (n + 1,) and "
                         "coeffs (n, 6); jax.vmap it over a batch of profiles")


def _three_segments(profile: Profile, what: str, name: str) -> None:
    _one_profile(profile, name)
    # the segment count is static: a one-segment move (cubic, quintic) is refused at trace time, where
    # indexing its missing segments would have clamped onto made-up knots or a velocity of 0
    if profile.coeffs.shape[0] != 3:
        raise ValueError(f"a profile of {profile.coeffs.shape[0]} segment(s) has no {what}: only the three-"
                         "segment moves (three-stage, trapezoid) have one")


def cruise_velocity(profile: Profile) -> jax.Array:
    """Velocity at the end of the first segment: the cruise velocity of a
    three-stage or trapezoidal move, where the ramps meet at split 0.5.

    It is the peak velocity only where the ramp's velocity rises
    monotonically, shape <= 0.6 (the symmetric ramp, 0.5, included); a
    fuller ramp overshoots it (shape 1 at the paper's move: a peak of
    90.72 mm/s against 60 at the knot). :func:`peaks` gives the peak."""
    _three_segments(profile, "cruise velocity", "cruise_velocity")
    return evaluate(profile, profile.breaks[1]).velocity


def knots_of(profile: Profile) -> Knots:
    """The knots (x1, y1, x2, y2) of a three-segment profile."""
    _three_segments(profile, "knots (x1, y1, x2, y2)", "knots_of")
    return Knots(profile.breaks[1], profile.coeffs[1, 0], profile.breaks[2], profile.coeffs[2, 0])


# --------------------------------------------------------------------------
# exact peaks (segments unrolled too: their number is static and small)


def _segments(profile: Profile) -> list:
    """``(h, c)`` of every segment: its length and its coefficients as a
    list of scalars (:func:`_pval`'s form), by :func:`_scalars`."""
    breaks, coeffs = profile
    m = coeffs.shape[1]
    cs, bs = _scalars(coeffs), _scalars(breaks)
    return [(bs[i + 1] - bs[i], cs[i * m:(i + 1) * m]) for i in range(coeffs.shape[0])]


@jax.custom_jvp
def _scalars(x: jax.Array) -> list:
    """The elements of ``x`` (row-major) as scalars, each by its index; their
    tangents by one split of ``x``'s tangent.

    Differentiated as indices, each element's gradient was a pad of its
    cotangent into zeros the size of ``x``, and XLA summed a profile's pads
    in one fused kernel that held them all at once: 64 rows of the 16-start
    Adam optimum took 4.9 MB, above what :mod:`jaxtraj.memory` estimates
    (0.32 of it). The transpose of a split is one concatenate. The values
    stay indices: a split of the values had made the programs that only
    evaluate the peaks (the search, the grid) larger by a seventh
    (docs/faults.md, case 150)."""
    return [x[idx] for idx in np.ndindex(*x.shape)]


@_scalars.defjvp
def _scalars_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    flat = jnp.reshape(t, (-1,))
    return _scalars(x), [jnp.reshape(p, ()) for p in jnp.split(flat, flat.shape[0])]


def _quadratic_roots(c0, c1, c2):
    """Real roots of c0 + c1 s + c2 s^2, NaN where absent; stable for c2 -> 0."""
    disc = c1 * c1 - 4.0 * c2 * c0
    real = disc >= 0
    sq = jnp.sqrt(jnp.where(real, disc, 0.0))
    q = -0.5 * (c1 + jnp.where(c1 >= 0, sq, -sq))
    r1 = jnp.where((c2 != 0) & real, q / jnp.where(c2 != 0, c2, 1.0), jnp.nan)
    r2 = jnp.where((q != 0) & real, c0 / jnp.where(q != 0, q, 1.0), jnp.nan)
    return r1, r2


def _in_unit(r):
    """Candidates in [0, 1]; a missing root becomes 0, which is a candidate anyway."""
    return jnp.where(jnp.isfinite(r) & (r >= 0) & (r <= 1), r, 0.0)


def _cubic_unit_roots(c: list) -> list:
    """Points in [0, 1] that include every root of the cubic ``c`` (4 coefficients).

    The cubic is monotone between consecutive critical points (roots of its
    derivative, a quadratic), so bisection in each of the three intervals
    finds the root it may hold; an interval without a sign change returns an
    interior point, which is harmless as an extra candidate.
    """
    r1, r2 = (_in_unit(r) for r in _quadratic_roots(c[1], 2 * c[2], 3 * c[3]))
    a, b = jnp.minimum(r1, r2), jnp.maximum(r1, r2)
    lo = [jnp.zeros_like(a), a, b]
    hi = [a, b, jnp.ones_like(b)]
    f_lo = [_pval(c, x) for x in lo]
    iters = 48 if c[0].dtype == jnp.float64 else 26

    def body(_, carry):
        lo, hi, f_lo = carry
        new = ([], [], [])
        for l_, h_, f_ in zip(lo, hi, f_lo):
            mid = 0.5 * (l_ + h_)
            f_mid = _pval(c, mid)
            same = jnp.sign(f_mid) == jnp.sign(f_)
            new[0].append(jnp.where(same, mid, l_))
            new[1].append(jnp.where(same, h_, mid))
            new[2].append(jnp.where(same, f_mid, f_))
        return new

    lo, hi, _ = jax.lax.fori_loop(0, iters, body, (lo, hi, f_lo))
    return [0.5 * (l_ + h_) for l_, h_ in zip(lo, hi)]


def _candidates(c: list, order: int) -> list:
    """Points in [0, 1] where |d^order p / ds^order| may peak on a segment.

    Critical points move with the parameters, but the derivative of the
    extremal value with respect to their location is zero (envelope theorem),
    so they are computed without gradient: exact, and no root-finding branch
    can put a NaN into a gradient."""
    c = [jax.lax.stop_gradient(x) for x in c]
    nxt = c
    for _ in range(order + 1):
        nxt = _pderiv(nxt)
    if order == 1:
        inner = _cubic_unit_roots(nxt[:4])
    elif order == 2:
        inner = [_in_unit(r) for r in _quadratic_roots(nxt[0], nxt[1], nxt[2])]
    else:
        lin = nxt[1]
        inner = [jnp.where(lin != 0, _in_unit(-nxt[0] / jnp.where(lin != 0, lin, 1.0)), 0.0)]
    zero = jnp.zeros_like(c[0])
    return [zero, zero + 1.0, *inner]


def _largest(vals: list) -> jax.Array:
    """The largest of ``vals`` (NaN if any is NaN), differentiated as the one
    chosen (the first largest): a chain of selects, each decided once.

    A chain of ``jnp.maximum`` has the same value, but JAX differentiates it
    by equality tests between each value and the running maximum. Inside a
    vmapped ``while_loop`` XLA's CPU backend (jaxlib 0.8.3 to 0.10.2, AVX2
    and up; right at AVX, where there is no FMA) then got the peak velocity's
    gradient wrong for 102 of 400 random capped moves of the symmetric form,
    as if a value were computed twice with other rounding and matched nothing
    (docs/faults.md, "Known traps"; tests/test_optimize.py,
    test_the_peak_velocitys_gradient_is_the_same_inside_a_vmapped_while_loop).
    Elementwise, so that a batch computes each row's bits as one row does
    (a stacked ``argmax`` changed last bits with the chunk size).
    """
    m = vals[0]
    for v in vals[1:]:
        m = jnp.where((v > m) | jnp.isnan(v), v, m)
    return m


def _segment_peak(profile: Profile, order: int) -> jax.Array:
    out = [jnp.zeros((), profile.coeffs.dtype)]
    for h, c in _segments(profile):
        live = h > 0
        d = c
        for _ in range(order):
            d = _pderiv(d)
        m = _largest([jnp.abs(_pval(d, s)) for s in _candidates(c, order)])
        # a segment of zero length (the cruise at split 0.5) adds nothing; one of NaN or negative length
        # (a traced NaN or negative input, flagged by split_status) makes the peak NaN, never a peak of 0
        out.append(jnp.where(live, m / jnp.where(live, h, 1.0) ** order, jnp.where(h == 0, 0.0, jnp.nan)))
    return _largest(out)


def _ends(profile: Profile, order: int) -> list:
    """(live, start, end, rounding) of derivative ``order`` on every segment,
    in time units; ``rounding`` bounds what the coefficients' own rounding
    (eps of their largest, times the derivative's factors) makes of it."""
    coeffs = profile.coeffs
    eps = jnp.finfo(coeffs.dtype).eps
    out = []
    for i, (h, c) in enumerate(_segments(profile)):
        live = h > 0
        d = c
        for _ in range(order):
            d = _pderiv(d)
        hs = jnp.where(live, h, 1.0) ** order
        end = d[0]
        for x in d[1:]:
            end = end + x
        # one reduction (a select chain, as _largest, had made every peak's program a tenth slower to compile)
        size = jnp.max(jnp.abs(coeffs[i]))
        out.append((live, d[0] / hs, end / hs, eps * (len(c) - 1) ** (2 * order) * size / hs))
    return out


def _jumps(profile: Profile, order: int, scale=None) -> jax.Array:
    """Whether derivative ``order`` jumps anywhere, the rest states before and
    after the move included. Zero-length segments are passed through. The
    tolerance is sqrt(eps) times the largest of ``scale``, the end values and
    displacement / duration^order, and at least what the rounding of the two
    segments' coefficients makes of their end values (a short ramp's)."""
    ends = _ends(profile, order)
    dtype = profile.coeffs.dtype
    # the move's own magnitude, displacement / duration^order, keeps the
    # tolerance meaningful when every end value is (nearly) zero
    breaks, coeffs = profile
    move = jnp.abs(jnp.sum(coeffs[-1]) - coeffs[0, 0]) / (breaks[-1] - breaks[0]) ** order
    scale = move if scale is None else jnp.maximum(scale, move)
    for live, a, b, _ in ends:
        scale = jnp.maximum(scale, jnp.where(live, jnp.maximum(jnp.abs(a), jnp.abs(b)), 0.0))
    tol = jnp.sqrt(jnp.finfo(dtype).eps) * (scale + jnp.finfo(dtype).tiny)
    # at least what rounding makes of a short segment's end values: a ramp of 2e-9 of the move holds positions
    # near 120 mm, and its velocity's rounding (1e-5 mm/s) had read as a jump (a trapezoid's peak "impulsive")
    prev, prev_round = jnp.zeros((), dtype), jnp.zeros((), dtype)
    jump = jnp.zeros((), bool)
    for live, start, end, rounding in ends:
        jump = jump | (live & (jnp.abs(start - prev) > jnp.maximum(tol, jnp.maximum(rounding, prev_round))))
        prev = jnp.where(live, end, prev)
        prev_round = jnp.where(live, rounding, prev_round)
    return jump | (jnp.abs(prev) > jnp.maximum(tol, prev_round))


@_trace_once.once
def peak_acceleration(profile: Profile) -> jax.Array:
    """Exact max |acceleration| over the move (``inf`` if the velocity jumps).

    This is the objective of the subsection search (Section 3, eq. 18).
    Traced once per program (:mod:`jaxtraj.trace_once`): a solver calls it
    at several places."""
    _one_profile(profile, "peak_acceleration")
    acc = _segment_peak(profile, 2)
    return jnp.where(_jumps(profile, 1), jnp.inf, acc)


@_trace_once.once
def peaks(profile: Profile) -> Peaks:
    """Exact max |velocity|, |acceleration| and |jerk| over the move.

    Computed from each segment's critical points (closed form for the
    acceleration and jerk, bracketed bisection for the velocity) in normalised
    time. A peak is ``inf`` where the next-lower derivative jumps, including
    the jumps from rest at the start and to rest at the end. Traced once per
    program, as :func:`peak_acceleration` is.
    """
    _one_profile(profile, "peaks")
    vel = _segment_peak(profile, 1)
    acc = _segment_peak(profile, 2)
    jerk = _segment_peak(profile, 3)
    jerk = jnp.where(_jumps(profile, 2, acc), jnp.inf, jerk)
    acc = jnp.where(_jumps(profile, 1, vel), jnp.inf, acc)
    return Peaks(vel, acc, jerk)


# --------------------------------------------------------------------------
# batch feasibility


def split_status(duration, distance, split, shape=DEFAULT_SHAPE) -> jax.Array:
    """Status code (see :mod:`jaxtraj.status`) of a split-form parameter row,
    for use inside a traced batch where :func:`three_stage_split` cannot raise."""
    duration, distance, split, shape = map(_float, (duration, distance, split, shape))
    ok = (
        jnp.isfinite(duration)
        & (duration > 0)
        & jnp.isfinite(distance)
        # a ramp under min_ramp, refused by three_stage_split, had been OK here (split 1e-20; docs/faults.md,
        # case 131)
        & (split >= min_ramp(jnp.result_type(duration, split)))
        & (split <= 0.5)
        & (shape > 0)
        & (shape <= _SHAPE_MAX)
    )
    return jnp.where(ok, _status.OK, _status.INFEASIBLE).astype(jnp.int32)


def knots_status(knots: Knots, duration, distance) -> jax.Array:
    """Status code of a knots-form parameter row (see :func:`three_stage`)."""
    t1, p1, t2, p2 = map(_float, knots)
    duration, distance = _float(duration), _float(distance)
    sgn = jnp.where(distance < 0, -1.0, 1.0)
    q1, q2, qd = sgn * p1, sgn * p2, sgn * distance
    finite = jnp.all(jnp.isfinite(jnp.stack([t1, p1, t2, p2, duration, distance])))
    floor = min_ramp(jnp.result_type(t1, t2, duration)) * duration  # the ramps three_stage builds (case 131)
    ok = finite & (floor <= t1) & (t1 < t2) & (t2 <= duration - floor) & (0 <= q1) & (q1 <= q2) & (q2 <= qd)
    return jnp.where(ok, _status.OK, _status.INFEASIBLE).astype(jnp.int32)
