r"""Ground truth for the acceleration optimisation: a dense, refined grid.

Over the symmetric form (split ratio, ramp shape) of :mod:`jaxtraj.objective`
the lexicographic merit is evaluated on an ``n x n`` grid of the box (one
vmapped call), and the grid is then zoomed ``refine`` times onto the best cell
and its neighbours. The returned value is achieved by the returned point, so
it bounds the optimum of the symmetric form from above; with the defaults
(101 points, 4 refinements) the final spacing is about 1e-8 of the box, so
the bound is tight to well below the 0.1 % that the optimisers are judged by.
Under an active cap the optimum lies on the cap's boundary, along which the
value is flat: the zoom follows the coarse grid's best cell, so the value
stays tight but the point may lie off along the boundary. With vmax = 86.75
mm/s on the paper's move the grid gives 200.0020 mm/s^2 at split 0.3674,
against 199.9994 at split 0.3649 on the boundary itself (a line search
along it, outside the project, stop 34): 1.3e-5 in the value, 0.0024 in the
split. A capped optimum's split is known to less precision than its value.

Also here: the pre-flight feasibility check of the caps (the smallest cap on
velocity or jerk that a profile of the family can meet, from the same grid).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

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
            fn=None) -> GridOptimum:
    """Best grid point of the symmetric form, refined ``refine`` times.

    ``n`` and ``refine`` are static. ``fn`` replaces the merit (a function of
    ``x = (split, shape)``), for other grid objectives such as the minimum
    duration of :mod:`jaxtraj.bounds`.
    """
    box_lo, box_hi = O.SYMMETRIC.box(prob)
    lo, hi = box_lo, box_hi
    best_x, best_v = None, None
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
    return GridOptimum(best_x, best_v, jnp.asarray(n * n * (refine + 1), jnp.int32))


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
