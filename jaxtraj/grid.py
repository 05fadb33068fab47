r"""Ground truth for the acceleration optimisation: a dense, refined grid.

Over the symmetric form (split ratio, ramp shape) of :mod:`jaxtraj.objective`
the lexicographic merit is evaluated on an ``n x n`` grid of the box (one
vmapped call), and the grid is then zoomed ``refine`` times onto the best cell
and its neighbours. The returned value is achieved by the returned point, so
it bounds the optimum of the symmetric form from above; with the defaults
(101 points, 4 refinements) the final spacing is about 1e-8 of the box, so
the bound is tight to well below the 0.1 % that the optimisers are judged by.
Under an active cap the optimum lies on the cap's boundary, along which the
value changes slowly and across which it changes fast. There the 2-D zoom
follows whichever grid point happens to lie nearest the boundary, not the
best place along it: with vmax = 86.75 mm/s on the paper's move it gave
200.0020 mm/s^2 at split 0.3674, where the boundary's optimum is 199.9994 at
split 0.3649. So a capped problem is searched again along the boundary
(:func:`_along_boundary`): near the 2-D optimum, the best shape at each split by
a 1-D zoom (which locates the boundary to the zoom's final spacing), and the
best split by a 1-D zoom of those values. The better of the two is
returned. A cap barely met (vmax = 60.6 mm/s on the paper's move, 1.002
times the least the family reaches) leaves a thin feasible sliver at
splits near 0.012, where the best shape lay beyond that search's window: it
is searched again over every shape at the same splits (:data:`WIDE_RTOL`).
The shortest move of :mod:`jaxtraj.bounds` lies on such a
boundary too, where two of its three terms meet (vmax = 70 mm/s: 2.21205 s
at split 0.278, against 2.21192 s at split 0.266). Along the boundary the
value is flat to first order, so a capped optimum's split is known to less
precision than its value (about 1e-5 here, against 1e-10). In float32 the
value returned may lie a few ulps below its point's merit evaluated alone
(5 ulps at vmax = 86.75): the nested evaluations are fused otherwise.

Also here: the pre-flight feasibility check of the caps (the smallest cap on
velocity or jerk that a profile of the family can meet, from the same grid).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxtraj import objective as O
from jaxtraj import profile as P

__all__ = ["GridOptimum", "optimum", "landscape", "check_feasible"]


class GridOptimum(NamedTuple):
    x: jax.Array  # (split, shape)
    value: jax.Array  # merit at x (peak acceleration when feasible)
    evaluations: jax.Array


def _values(prob, lo, hi, n, velocity, jerk, fn=None):
    ws = jnp.linspace(lo[0], hi[0], n)
    ss = jnp.linspace(lo[1], hi[1], n)
    W, S = jnp.meshgrid(ws, ss, indexing="ij")
    pts = jnp.stack([W.reshape(-1), S.reshape(-1)], axis=-1)
    f = fn or (lambda x: O.merit(O.SYMMETRIC, x, prob, velocity, jerk))
    return ws, ss, jax.vmap(f)(pts).reshape(n, n)


def landscape(prob: O.Problem, n: int = 201, velocity: bool = False, jerk: bool = False):
    """``(splits, shapes, merit[n_split, n_shape])`` over the whole box."""
    lo, hi = O.SYMMETRIC.box(prob)
    return _values(prob, lo, hi, n, velocity, jerk)


def optimum(prob: O.Problem, n: int = 101, refine: int = 4, velocity: bool = False, jerk: bool = False,
            fn=None, boundary: bool | None = None) -> GridOptimum:
    """Best grid point of the symmetric form, refined ``refine`` times.

    ``n`` and ``refine`` are static. ``fn`` replaces the merit (a function of
    ``x = (split, shape)``), for other grid objectives such as the minimum
    duration of :mod:`jaxtraj.bounds`. ``boundary`` (static): search again
    along a boundary (:func:`_along_boundary`); by default where a cap is
    on, and not for ``fn``, whose caller says whether it has one.
    """
    box_lo, box_hi = O.SYMMETRIC.box(prob)
    lo, hi = box_lo, box_hi
    best_x, best_v, coarse = None, None, None
    for _ in range(refine + 1):
        ws, ss, V = _values(prob, lo, hi, n, velocity, jerk, fn)
        k = jnp.argmin(V)
        i, j = k // n, k % n
        x = jnp.stack([ws[i], ss[j]])
        v = V[i, j]
        if best_v is None:
            best_x, best_v = x, v
        else:
            take = v < best_v
            best_x, best_v = jnp.where(take, x, best_x), jnp.where(take, v, best_v)
        step = (hi - lo) / (n - 1)
        lo = jnp.maximum(box_lo, best_x - 2 * step)
        hi = jnp.minimum(box_hi, best_x + 2 * step)
        if coarse is None:
            coarse = step
    evaluations = n * n * (refine + 1)
    if fn is None and boundary is None:
        boundary = velocity or jerk
    if boundary:
        f = fn or (lambda x: O.merit(O.SYMMETRIC, x, prob, velocity, jerk))
        best_x, best_v = _along_boundary(f, box_lo, box_hi, best_x, best_v, coarse)
        # and over every shape at the same splits (see WIDE_RTOL)
        best_x, best_v = _along_boundary(f, box_lo, box_hi, best_x, best_v, coarse, wide=True)
        evaluations += CAP_N * (CAP_REFINE_SPLIT + 1) * CAP_N * (CAP_REFINE_SHAPE + 1 + WIDE_REFINE_SHAPE + 1)
    return GridOptimum(best_x, best_v, jnp.asarray(evaluations, jnp.int32))


#: the search along a boundary (:func:`_along_boundary`): points per axis of
#: each 1-D zoom, which shrinks its window 5x a level, and the zooms'
#: refinements. The final spacing is the window (8 coarse cells) / (20 x
#: 5^refine): 5e-9 of it for the shape, across the boundary, where the merit
#: changes fast; 1.6e-5 of it for the split, along the boundary, where the
#: merit is flat to first order, so that its error there is of second order.
CAP_N, CAP_REFINE_SPLIT, CAP_REFINE_SHAPE, CAP_CELLS = 21, 5, 10, 4
#: the boundary searched again over the whole shape range at the same splits, its shape zoomed
#: WIDE_REFINE_SHAPE times (to 5e-10 of the range), and its point taken where its value is lower by more
#: than WIDE_RTOL (relative). A cap barely met leaves a thin feasible sliver at small splits where the
#: best shape lies beyond the window of CAP_CELLS coarse cells: T = 2 s, D = 120 mm, vmax = 60.6 mm/s
#: (1.01 D / T) gave 4373.45 mm/s^2 at shape 0.5437 where the optimum is 4351.18 at 0.5775 (0.51 % above
#: it; 0.76 % at 60.7). Below WIDE_RTOL the two searches found one optimum to the grid's accuracy, and
#: the window's point (the finer one) is kept.
WIDE_REFINE_SHAPE, WIDE_RTOL = 12, 1e-9


def _zoom_1d(f, lo, hi, n: int, refine: int):
    """The least of ``f(x) -> (value, aux)`` over ``[lo, hi]``: ``n`` points,
    zoomed ``refine`` times onto the best and its neighbours (one loop body,
    so that the nested zooms of :func:`_along_boundary` compile once each).
    Returns ``(x, value, aux)``."""
    aux0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(lambda: f(lo)[1]))

    def level(_, c):
        a, b, bx, bv, baux = c
        xs = jnp.linspace(a, b, n)
        vals, auxs = jax.vmap(f)(xs)
        k = jnp.argmin(vals)
        take = vals[k] < bv
        bx, bv = jnp.where(take, xs[k], bx), jnp.where(take, vals[k], bv)
        baux = jax.tree.map(lambda new, old: jnp.where(take, new[k], old), auxs, baux)
        step = (b - a) / (n - 1)
        return jnp.maximum(lo, bx - 2 * step), jnp.minimum(hi, bx + 2 * step), bx, bv, baux

    c = lax.fori_loop(0, refine + 1, level, (lo, hi, lo, jnp.asarray(jnp.inf, lo.dtype), aux0))
    return c[2], c[3], c[4]


def _along_boundary(f, box_lo, box_hi, x, value, coarse, wide: bool = False):
    """The 2-D optimum ``(x, value)`` of ``f`` searched again along a boundary
    (a cap's, or where two terms of a maximum meet), within
    :data:`CAP_CELLS` coarse cells (``coarse``: the first grid's spacing) of
    ``x``: for each split the best shape, by a 1-D zoom, then the best split.
    The better of the two points, each with its own value. ``wide``
    (static): every shape of the box at those splits, the new point taken
    only where it is better by more than :data:`WIDE_RTOL`."""
    lo = jnp.maximum(box_lo, x - CAP_CELLS * coarse)
    hi = jnp.minimum(box_hi, x + CAP_CELLS * coarse)
    refine = CAP_REFINE_SHAPE
    if wide:
        lo, hi, refine = lo.at[1].set(box_lo[1]), hi.at[1].set(box_hi[1]), WIDE_REFINE_SHAPE

    def best_shape(w):
        s, v, _ = _zoom_1d(lambda s: (f(jnp.stack([w, s])), ()), lo[1], hi[1], CAP_N, refine)
        return v, s

    w, v, s = _zoom_1d(best_shape, lo[0], hi[0], CAP_N, CAP_REFINE_SPLIT)
    take = v < value * (1 - WIDE_RTOL) if wide else v < value
    return jnp.where(take, jnp.stack([w, s]), x), jnp.where(take, v, value)


@jax.jit
def _smallest_caps(prob):
    def peaks(x):
        pk = P.peaks(O.SYMMETRIC.profile(x, prob))
        return jnp.stack([pk.velocity, pk.jerk])

    vmin = optimum(prob, 61, 3, fn=lambda x: peaks(x)[0])
    jmin = optimum(prob, 61, 3, fn=lambda x: peaks(x)[1])
    both = optimum(prob, 61, 3, fn=lambda x: jnp.sum(jnp.maximum(0.0, peaks(x) / jnp.stack([prob.vmax, prob.jmax]) - 1)))
    return vmin.value, jmin.value, both.value


def check_feasible(prob: O.Problem) -> tuple[float, float] | None:
    """Raise ``ValueError`` when a concrete problem's caps cannot be met.

    The message names the cap, its value and the smallest value the family
    can meet for this move (within the box; found on a refined grid, so the
    true infimum may lie a hair lower). Uncapped problems return ``None`` at
    once; capped ones the least peak velocity and jerk ``(vmin, jmin)``: a
    cap at the infimum leaves a single profile, which a search with finite
    steps does not hit.
    """
    velocity, jerk = O.needs(prob)
    if not (velocity or jerk):
        return None
    vmin, jmin, both = (float(x) for x in _smallest_caps(prob))
    T, D = float(prob.duration), float(prob.distance)
    vmax, jmax = float(prob.vmax), float(prob.jmax)
    if velocity and vmax < vmin:
        bound = abs(D) / T
        raise ValueError(
            f"vmax = {vmax:.6g}: the velocity cap cannot be met; every move of {D:g} mm in {T:g} s needs more than "
            f"distance/duration = {bound:.6g} mm/s, and the smallest feasible value for the three-stage family is "
            f"{vmin:.6g} mm/s (an infimum: give a cap above it, with room for the optimiser)"
        )
    if jerk and jmax < jmin:
        raise ValueError(
            f"jmax = {jmax:.6g}: the jerk cap cannot be met by any three-stage profile of duration {T:g} s; "
            f"the smallest feasible value is {jmin:.6g} mm/s^3 (an infimum: give a cap above it, with room for the "
            "optimiser)"
        )
    if both > 0:
        raise ValueError(
            f"vmax = {vmax:.6g}, jmax = {jmax:.6g}: each cap can be met alone but not both at once "
            f"(smallest violation {both:.3g}); raise one of them"
        )
    return vmin, jmin
