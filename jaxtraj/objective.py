r"""The acceleration objective of Section 3 (eqs. 13-18), its forms and constraints.

The paper minimises the peak |acceleration| of the three-stage move over the
knots (x1, y1, x2, y2). This module states that problem once, for both
optimisers (:mod:`jaxtraj.search`, :mod:`jaxtraj.gradient`) and the dense
grid (:mod:`jaxtraj.grid`):

* two **forms** of the decision vector: ``"knots"``, the paper's
  ``(t1, p1, t2, p2)``; and ``"symmetric"``, ``(split, shape)`` of
  :func:`jaxtraj.profile.three_stage_split`;
* optional **constraints** of a real axis in a :class:`Problem`: a velocity cap
  ``vmax``, a jerk cap ``jmax`` (both on the exact peaks) and a minimum cruise
  duration ``min_cruise``;
* how infeasible points are handled, never by returning NaN:

  - *box and ordering* (split in [0.01, 0.5], shape in [0.4, 1]; knots inside
    the move and in order, the cruise at least ``min_cruise`` long): the
    subsection search clips trial points into the box (projection) and rejects
    knots out of order (an ``inf`` merit, so never accepted); the gradient
    variant optimises unbounded variables mapped into the feasible set
    (:meth:`Form.from_unit`, a bounded reparametrisation);
  - *velocity and jerk caps*: the search ranks points lexicographically
    (:func:`merit`: any feasible point beats any infeasible one, infeasible
    ones by their violation), which returns a feasible point whenever the run
    reached one; the gradient variant minimises an exact L1 penalty
    (:func:`penalised`, weight :data:`PENALTY` in units of the peak
    acceleration) and keeps the best iterate by the lexicographic ranking.

The shape lower bound 0.4 is where the position stops being monotone (the
carriage would first move backwards); the split lower bound 0.01 keeps the
acceleration stage at least 1 % of the move.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtraj import profile as P
from jaxtraj._checks import check_real, is_traced

__all__ = [
    "Problem",
    "make_problem",
    "Form",
    "SYMMETRIC",
    "KNOTS",
    "FORMS",
    "Evaluation",
    "evaluate",
    "merit",
    "penalised",
    "OptResult",
    "needs",
    "SPLIT_MIN",
    "SHAPE_MIN",
    "SHAPE_MAX",
    "PENALTY",
]

SPLIT_MIN = 0.01
SHAPE_MIN = P.MONOTONE_SHAPE
SHAPE_MAX = 1.0
#: exact-penalty weight of the gradient variant: merit = a + PENALTY * a_scale
#: * (relative violation); larger than any multiplier seen on these problems
PENALTY = 100.0
#: the least merit of an infeasible point, which puts it behind every feasible
#: one in the lexicographic merit (in units of distance / duration^2; the
#: feasible peak accelerations are below 1e4 of those units in the box)
_BARRIER = 1e6


class Problem(NamedTuple):
    """One move and its constraints (arrays, so that a batch can vmap them).

    Attributes:
      duration: x3 [s], > 0.
      distance: y3 [mm], finite (negative: mirrored move).
      vmax: cap on the peak |velocity| [mm/s]; ``inf`` for none.
      jmax: cap on the peak |jerk| [mm/s^3]; ``inf`` for none.
      min_cruise: shortest cruise duration [s]; 0 for none.
    """

    duration: jax.Array
    distance: jax.Array
    vmax: jax.Array
    jmax: jax.Array
    min_cruise: jax.Array


def make_problem(duration, distance, vmax=None, jmax=None, min_cruise=None, dtype=None) -> Problem:
    """A :class:`Problem` from concrete values, checked on the host.

    Raises ``ValueError`` for a non-positive duration, non-finite values, a
    non-positive cap or a minimum cruise that leaves no acceleration stage.
    Whether the caps can be met at all is checked by
    :func:`jaxtraj.grid.check_feasible`.
    """
    P.check_move(duration, distance)
    if vmax is not None:
        check_real("vmax", vmax, lo=0.0, lo_open=True)
    if jmax is not None:
        check_real("jmax", jmax, lo=0.0, lo_open=True)
    if min_cruise is not None:
        check_real("min_cruise", min_cruise, lo=0.0)
        if not (is_traced(min_cruise) or is_traced(duration)):
            # elementwise: a batch of durations (or make_problem under vmap, skipped above) had failed in float()
            # (docs/faults.md, case 132)
            mc, top = np.asarray(min_cruise, float), (1 - 2 * SPLIT_MIN) * np.asarray(duration, float)
            over = np.broadcast_to(mc > top, np.broadcast_shapes(mc.shape, top.shape))
            if np.any(over):
                i = np.unravel_index(np.argmax(over), over.shape) if over.ndim else ()
                m_i, t_i = float(np.broadcast_to(mc, over.shape)[i]), float(np.broadcast_to(top, over.shape)[i])
                raise ValueError(f"min_cruise = {m_i:g}: must be a finite number in [0, {t_i:g}] (the duration "
                                 f"less two acceleration stages of {SPLIT_MIN:g} of it)")
    dtype = dtype or jnp.result_type(float)
    f = lambda x, default: jnp.asarray(default if x is None else x, dtype)  # noqa: E731
    return Problem(f(duration, 0), f(distance, 0), f(vmax, jnp.inf), f(jmax, jnp.inf), f(min_cruise, 0.0))


def needs(problem: Problem) -> tuple[bool, bool]:
    """Whether any row of a concrete problem (batch) caps velocity or jerk:
    the static flags that say which exact peaks the objective must compute."""
    return bool(np.any(np.isfinite(np.asarray(problem.vmax)))), bool(np.any(np.isfinite(np.asarray(problem.jmax))))


def _scale(prob: Problem):
    s = jnp.abs(prob.distance) / prob.duration**2
    return jnp.where(s > 0, s, 1.0)


# --------------------------------------------------------------------------
# forms


class Form(NamedTuple):
    """A decision vector for the objective.

    Attributes:
      name: ``"symmetric"`` or ``"knots"``.
      names: the variables in the paper's order.
      box: ``box(problem) -> (lo, hi)``, the search's box.
      profile: ``profile(x, problem) -> Profile`` (no host checks).
      ordered: ``ordered(x, problem) -> bool``, the feasibility not expressed
        by the box (knots in order, the minimum cruise).
      from_unit: ``from_unit(u, problem) -> x`` maps the open unit cube onto
        the feasible set (the gradient variant's reparametrisation).
      to_unit: its inverse.
    """

    name: str
    names: tuple
    box: Callable
    profile: Callable
    ordered: Callable
    from_unit: Callable
    to_unit: Callable


def _split_hi(prob):
    return jnp.minimum(0.5, 0.5 * (1.0 - prob.min_cruise / prob.duration))


def _sym_box(prob):
    lo = jnp.stack([jnp.asarray(SPLIT_MIN, prob.duration.dtype), jnp.asarray(SHAPE_MIN, prob.duration.dtype)])
    hi = jnp.stack([_split_hi(prob), jnp.asarray(SHAPE_MAX, prob.duration.dtype)])
    return lo, hi


def _sym_profile(x, prob):
    return P.three_stage_split(prob.duration, prob.distance, x[0], x[1], check=False)


def _sym_ordered(x, prob):
    lo, hi = _sym_box(prob)
    return jnp.all((x >= lo) & (x <= hi))


def _sym_from_unit(u, prob):
    lo, hi = _sym_box(prob)
    return lo + (hi - lo) * u


def _sym_to_unit(x, prob):
    lo, hi = _sym_box(prob)
    return (x - lo) / (hi - lo)


SYMMETRIC = Form("symmetric", ("split", "shape"), _sym_box, _sym_profile, _sym_ordered, _sym_from_unit, _sym_to_unit)


def _knots_box(prob):
    T, D = prob.duration, prob.distance
    z = jnp.zeros_like(T)
    plo, phi = jnp.minimum(z, D), jnp.maximum(z, D)
    return jnp.stack([z, plo, z, plo]), jnp.stack([T, phi, T, phi])


def _knots_profile(x, prob):
    return P.three_stage(P.Knots(x[0], x[1], x[2], x[3]), prob.duration, prob.distance, check=False)


def _knots_ordered(x, prob):
    t1, p1, t2, p2 = x[0], x[1], x[2], x[3]
    sgn = jnp.where(prob.distance < 0, -1.0, 1.0)
    gap = t2 - t1
    cruise_ok = jnp.where(prob.min_cruise > 0, gap >= prob.min_cruise, gap > 0)
    return (t1 > 0) & (t2 < prob.duration) & cruise_ok & (sgn * p1 >= 0) & (sgn * (p2 - p1) >= 0) & (
        sgn * (prob.distance - p2) >= 0
    )


def _knots_from_unit(u, prob):
    T, D, c = prob.duration, prob.distance, prob.min_cruise
    t1 = (T - c) * u[0]
    t2 = t1 + c + (T - c - t1) * u[2]
    p1 = D * u[1]
    p2 = p1 + (D - p1) * u[3]
    return jnp.stack([t1, p1, t2, p2])


def _safe_div(a, b):
    return a / jnp.where(b != 0, b, 1.0)


def _knots_to_unit(x, prob):
    T, D, c = prob.duration, prob.distance, prob.min_cruise
    t1, p1, t2, p2 = x[0], x[1], x[2], x[3]
    return jnp.stack([_safe_div(t1, T - c), _safe_div(p1, D), _safe_div(t2 - t1 - c, T - c - t1), _safe_div(p2 - p1, D - p1)])


KNOTS = Form("knots", ("t1", "p1", "t2", "p2"), _knots_box, _knots_profile, _knots_ordered, _knots_from_unit,
             _knots_to_unit)

FORMS = {"symmetric": SYMMETRIC, "knots": KNOTS}


# --------------------------------------------------------------------------
# evaluation


class Evaluation(NamedTuple):
    """Peaks and feasibility of one decision vector."""

    acceleration: jax.Array
    velocity: jax.Array
    jerk: jax.Array
    violation: jax.Array  # sum of relative violations of the caps, >= 0
    ordered: jax.Array  # inside the box / knots in order


def evaluate(form: Form, x, prob: Problem, velocity: bool = True, jerk: bool = True) -> Evaluation:
    """Exact peaks and constraint violation at ``x``.

    ``velocity`` and ``jerk`` are static: whether to compute those peaks
    (needed only when a cap is set; see :func:`needs`). A peak not computed is
    reported as NaN.
    """
    prof = form.profile(x, prob)
    acc = P.peak_acceleration(prof)
    nan = jnp.full_like(acc, jnp.nan)
    viol = jnp.zeros_like(acc)
    if velocity or jerk:
        pk = P.peaks(prof)
        vel, jk = pk.velocity, pk.jerk
        if velocity:
            viol = viol + jnp.maximum(0.0, vel / prob.vmax - 1.0)
        if jerk:
            viol = viol + jnp.maximum(0.0, jk / prob.jmax - 1.0)
        vel = vel if velocity else nan
        jk = jk if jerk else nan
    else:
        vel, jk = nan, nan
    return Evaluation(acc, vel, jk, viol, form.ordered(x, prob))


def merit(form: Form, x, prob: Problem, velocity: bool = False, jerk: bool = False) -> jax.Array:
    """Lexicographic merit: the peak acceleration where feasible; behind every
    feasible value, the violation where a cap is broken; ``inf`` where the
    knots are out of order. Never NaN for a finite ``x``."""
    return _lexicographic(evaluate(form, x, prob, velocity, jerk), prob)


def _lexicographic(ev: Evaluation, prob: Problem) -> jax.Array:
    # the barrier times (1 + violation), not the barrier plus it: beside a 1e6 offset float32 resolved a
    # violation only to about 0.07, and the search stalled at an infeasible start that any step would have
    # improved (a velocity cap broken by 13 %, an API review); so a violation is resolved to its dtype's eps
    val = jnp.where(ev.violation > 0, _scale(prob) * _BARRIER * (1.0 + ev.violation), ev.acceleration)
    return jnp.where(ev.ordered & jnp.isfinite(val), val, jnp.inf)


def penalised(form: Form, x, prob: Problem, velocity: bool = False, jerk: bool = False):
    """Exact L1 penalty for the gradient variant, and the lexicographic merit
    as auxiliary output: ``(a + PENALTY * scale * violation, merit)``."""
    ev = evaluate(form, x, prob, velocity, jerk)
    return ev.acceleration + PENALTY * _scale(prob) * ev.violation, _lexicographic(ev, prob)


class OptResult(NamedTuple):
    """What both optimisers return, for one problem and one start.

    Attributes:
      x: the best point found (never worse than the start by :func:`merit`).
      value: its merit (the peak acceleration when feasible).
      start_value: the merit of the start.
      evaluations: objective evaluations (for the gradient variant, each is
        one value-and-gradient evaluation).
      iterations: sweeps over the variables (search) or optimiser steps.
      converged: whether the method's own stopping rule ended the run (rather
        than its iteration cap).
      skipped: non-finite steps skipped (gradient variant; 0 for the search).
      path_x, path_value, path_evals: the start and the first accepted points
        (a buffer of the static ``path_len`` rows; rows past ``path_len`` are
        unused), with their merit and the evaluation count, for plots.
      path_len: how many path rows are filled (traced).
    """

    x: jax.Array
    value: jax.Array
    start_value: jax.Array
    evaluations: jax.Array
    iterations: jax.Array
    converged: jax.Array
    skipped: jax.Array
    path_x: jax.Array
    path_value: jax.Array
    path_evals: jax.Array
    path_len: jax.Array


def _path_init(x0, f0, size):
    n = max(size, 1)
    return (jnp.broadcast_to(x0, (n,) + x0.shape), jnp.full((n,), f0), jnp.ones((n,), jnp.int32),
            jnp.ones((), jnp.int32))


def _path_push(path, x, f, evals, size):
    """Append an accepted point while the fixed-size buffer has room."""
    px, pf, pe, n = path
    if size <= 1:
        return px, pf, pe, n
    room = n < size
    idx = jnp.minimum(n, size - 1)
    px = jnp.where(room, px.at[idx].set(x), px)
    pf = jnp.where(room, pf.at[idx].set(f), pf)
    pe = jnp.where(room, pe.at[idx].set(evals), pe)
    return px, pf, pe, jnp.where(room, n + 1, n)
