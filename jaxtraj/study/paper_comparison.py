"""The paper's Sec. 5 numbers beside jaxtraj's, with the numbers that show
what could explain a difference: the table ``paper_comparison`` of the studies
``search_vs_gradient`` and ``paper``.

The paper's values come from :mod:`jaxtraj.paper_values`; every note and
verdict is computed from them and from this run's values. A value is
"reproduced" when it lies within ``tolerance`` (relative) of the paper's.
"""

from __future__ import annotations

import functools
import math
import sys

import jax
import pandas as pd

from jaxtraj import answers
from jaxtraj import objective as O
from jaxtraj import paper_values as PV
from jaxtraj import profile

__all__ = ["TOLERANCE", "GRID_N", "GRID_REFINE", "FORMULA_RTOL", "OPT_FACTOR", "OPT_SHAPE", "ROWS", "COLUMN_UNITS",
           "agrees", "verdict", "difference_pct", "relative_text", "best_at", "first_below", "comparison", "ROOT_WIDTH"]

#: default relative tolerance of a "reproduced" verdict (the paper rounds to two or three digits)
TOLERANCE = 0.01
#: the refined grid of the constrained optima (points per axis, refinements): `optimize --method grid`'s
GRID_N, GRID_REFINE = answers.GRID_N, answers.GRID_REFINE
#: a closed form is named in a note only when the computed optimum agrees with it this closely (relative)
FORMULA_RTOL = 1e-6
#: the largest split ratio: the acceleration and deceleration stages meet, the cruise has zero length
NO_CRUISE_SPLIT = 0.5
#: the closed form the optimum of the three-stage family takes (peak 144/25 |y3|/x3^2 at ramp shape 6/11)
OPT_FACTOR, OPT_SHAPE = 144.0 / 25.0, 6.0 / 11.0
#: the rows of the table, in order (``values["rows"]`` maps each to its position)
ROWS = ("before", "after", "best_shape_at_split", "optimum", "reduction", "symmetric_split", "best_shape_split",
        "min_cruise", "vmax_at_split", "vmax_for_value")
#: the units of the comparison tables' columns (``write_table``); ``paper`` and ``jaxtraj`` mix units
#: from row to row, so each row names its own in the ``unit`` column
COLUMN_UNITS = {"difference_pct": "%"}


def agrees(paper: float, ours: float, tol: float) -> bool:
    """Whether ``ours`` lies within ``tol`` (relative) of ``paper``; both finite."""
    return bool(math.isfinite(paper) and math.isfinite(ours) and abs(ours - paper) <= tol * abs(paper))


def verdict(paper: float, ours: float, tol: float) -> str:
    """'reproduced', 'not reproduced' or 'n/a' (a value missing)."""
    if not (math.isfinite(paper) and math.isfinite(ours)):
        return "n/a"
    return "reproduced" if agrees(paper, ours, tol) else "not reproduced"


def difference_pct(paper: float, ours: float) -> float:
    """``ours`` relative to ``paper`` in %, whatever the row's unit (a split, a percentage, mm/s^2): the
    ``difference_pct`` column of every comparison table and the figure a verdict's note quotes; NaN where
    a value is missing or the paper's is 0."""
    if not (math.isfinite(paper) and math.isfinite(ours)) or paper == 0:
        return math.nan
    return 100 * (ours - paper) / abs(paper)


def relative_text(paper: float, ours: float, tol: float) -> str:
    """The verdict with the relative difference and the tolerance, for a note."""
    v = verdict(paper, ours, tol)
    if v == "n/a" or paper == 0:
        return v
    return f"{v} ({difference_pct(paper, ours):+.2f} %, tolerance {100 * tol:g} %)"


def best_at(T, D, vmax=None, min_cruise=None):
    """The refined-grid optimum of the symmetric form under a velocity cap or a
    minimum cruise: ``(peak acceleration, split, shape)``."""
    f = (lambda v: None if v is None else float(v))  # noqa: E731  (hashable; make_problem casts them alike)
    return _best_at(float(T), float(D), f(vmax), f(min_cruise), bool(jax.config.jax_enable_x64))


@functools.lru_cache(maxsize=1024)
def _best_at(T, D, vmax, min_cruise, x64):
    # kept per process: the comparison's two root searches ask for the same grids at every run on the paper's
    # case (paper, split_sweep and search_vs_gradient each make one), and a capped grid takes 0.25 to 0.32 s
    # here (its exact peak velocity and the searches along the cap); x64 in the key, as the grid's dtype follows it
    prob = O.make_problem(T, D, vmax=vmax, min_cruise=min_cruise)
    g = answers.grid_optimum(prob, velocity=vmax is not None)
    return float(g.value), float(g.x[0]), float(g.x[1])


#: the bracket's width at which :func:`first_below` stops, relative to the one it starts with: that of the 40
#: halvings the comparison's two searches had taken as bisections (stop 44 replaced them)
ROOT_WIDTH = 2.0**-40


def first_below(g, lo: float, hi: float, width: float = ROOT_WIDTH) -> float:
    """A point ``x`` of ``[lo, hi]`` with ``g(x) <= 0`` within ``width * (hi - lo)`` of one with ``g > 0``,
    for ``g(lo) > 0 >= g(hi)``: the end of a sign change's bracket that a bisection on ``g > 0`` returns.

    Brent's method (Brent 1973, ch. 4; the steps of SciPy's ``brentq``): inverse quadratic or secant steps
    where they shrink the bracket fast enough, bisection where they do not: far fewer evaluations than the
    bisection on a smooth ``g``, about as many on a jump (42 against 40), more on a flat root (a triple root
    took 104; tests/test_paper_comparison.py). Each ``g`` here is a refined grid (0.25 to 0.32 s under a
    velocity cap): on the paper's case the two searches take 12 and 18 grids where the bisections took 40
    each. Refused, naming the ends, where ``g`` does not change sign over the bracket.
    """
    xtol = width * (hi - lo)
    x_pre, x_cur = float(lo), float(hi)
    f_pre, f_cur = g(x_pre), g(x_cur)
    if not (f_pre > 0 >= f_cur):
        raise ValueError(f"first_below: g({x_pre!r}) = {f_pre!r} and g({x_cur!r}) = {f_cur!r}: g must be > 0 at "
                         "the lower end and <= 0 at the upper one")
    x_blk, f_blk, s_pre, s_cur = x_pre, f_pre, x_cur - x_pre, x_cur - x_pre
    while True:
        if (f_pre > 0) != (f_cur > 0):  # the sign change lies between x_pre and x_cur: a new bracket
            x_blk, f_blk = x_pre, f_pre
            s_pre = s_cur = x_cur - x_pre
        if abs(f_blk) < abs(f_cur):  # x_cur the better end
            x_pre, x_cur, x_blk = x_cur, x_blk, x_cur
            f_pre, f_cur, f_blk = f_cur, f_blk, f_cur
        delta = (xtol + 4 * sys.float_info.epsilon * abs(x_cur)) / 2
        s_bis = (x_blk - x_cur) / 2
        if f_cur == 0 or abs(s_bis) < delta:
            return x_cur if f_cur <= 0 else x_blk  # the end of the bracket at or below zero
        interpolated = False
        if abs(s_pre) > delta and abs(f_cur) < abs(f_pre):
            if x_pre == x_blk:  # secant
                s_try = -f_cur * (x_cur - x_pre) / (f_cur - f_pre)
            else:  # inverse quadratic
                d_pre = (f_pre - f_cur) / (x_pre - x_cur)
                d_blk = (f_blk - f_cur) / (x_blk - x_cur)
                s_try = -f_cur * (f_blk * d_blk - f_pre * d_pre) / (d_blk * d_pre * (f_blk - f_pre))
            interpolated = 2 * abs(s_try) < min(abs(s_pre), 3 * abs(s_bis) - delta)  # short enough to take
        if interpolated:
            s_pre, s_cur = s_cur, s_try
        else:  # bisect
            s_pre = s_cur = s_bis
        x_pre, f_pre = x_cur, f_cur
        x_cur += s_cur if abs(s_cur) > delta else math.copysign(delta, s_bis)
        f_cur = g(x_cur)


def _optimum_text(T, D, opt_v, opt_s) -> str:
    """How the computed optimum compares with the family's closed form."""
    closed = OPT_FACTOR * abs(D) / T**2
    rel = (opt_v - closed) / closed
    ds = opt_s - OPT_SHAPE
    if abs(rel) <= FORMULA_RTOL:
        return (f"numerically 144/25 y3/x3^2 = {closed:.6g} mm/s^2, relative difference {rel:.1e}, at shape "
                f"6/11 + {ds:.1e}")
    return (f"144/25 y3/x3^2 = {closed:.6g} mm/s^2 at shape 6/11 differs from it by {rel:.1e} relative "
            f"(more than {FORMULA_RTOL:g}); shape difference {ds:.1e}")


def _methods_text(methods, opt_v) -> str:
    if not methods:
        return "refined grid (search_vs_gradient compares the search and the gradient methods with it)"
    gaps = {m: (v - opt_v) / opt_v for m, v in methods.items() if math.isfinite(v)}
    if not gaps:
        return "refined grid; no method ended on a feasible point"
    worst = max(gaps, key=lambda m: abs(gaps[m]))
    return (f"refined grid; the best run of each of {len(gaps)} methods and forms is within "
            f"{100 * abs(gaps[worst]):.2g} % of it (largest: {worst})")


def comparison(grid_row, tolerance: float = TOLERANCE, methods: dict | None = None, case: PV.Case = PV.CASE):
    """The paper's numbers beside jaxtraj's, for the paper's case.

    Args:
      grid_row: the refined-grid optimum of the unconstrained symmetric form on
        the case's move (keys ``grid_value``, ``grid_split``, ``grid_shape``).
      tolerance: relative tolerance of the "reproduced" verdicts.
      methods: optional ``{name: best value}`` of the optimisation methods on the
        same move, to say how closely they agree with the grid.
      case: the paper's values (default :data:`jaxtraj.paper_values.CASE`).

    Returns:
      ``(table, notes, values)``: the DataFrame (rows :data:`ROWS`), the notes
      (list of str) and ``values``: ``a0``, ``a1`` (the symmetric ramp at the
      paper's two splits), ``opt`` = (split, shape, value) of the optimum,
      ``rows`` (row name -> position) and ``verdicts`` (row name -> verdict).
    """
    tol = tolerance
    T, D = case.duration, case.distance
    a_paper0, a_paper1 = case.peak_acceleration, case.optimised_peak_acceleration
    w0, w1 = case.split, case.optimised_split
    sym = profile.DEFAULT_SHAPE
    pk = jax.jit(lambda w, s: profile.peak_acceleration(profile.three_stage_split(T, D, w, s, check=False)))
    a0 = float(pk(w0, sym))
    a1 = float(pk(w1, sym))
    # best ramp shape at the paper's optimised split: fix it by a minimum cruise
    c1 = (1 - 2 * w1) * T
    a1_best, w1_at, s1_best = best_at(T, D, min_cruise=c1)
    opt_v, opt_w, opt_s = float(grid_row["grid_value"]), float(grid_row["grid_split"]), float(grid_row["grid_shape"])
    # split ratio at which the symmetric ramp reaches the paper's value: 1.5 D / (T^2 w (1 - w)) = a
    k = 1.5 * abs(D) / (T**2 * a_paper1)
    w_sym = 0.5 * (1 - math.sqrt(1 - 4 * k)) if k <= 0.25 else math.nan
    # ... and with the best ramp shape (the split cap at which the capped optimum falls to the paper's value)
    w_best = first_below(lambda w: best_at(T, D, min_cruise=(1 - 2 * w) * T)[0] - a_paper1, 0.02, 0.5)
    s_best = best_at(T, D, min_cruise=(1 - 2 * w_best) * T)[2]  # the shape that reaches it there
    # velocity cap at the paper's optimised profile, and the cap whose optimum is the paper's value
    v1 = abs(D) / (T * (1 - w1))
    a_cap, w_cap, s_cap = best_at(T, D, vmax=v1)
    v_cap = first_below(lambda v: best_at(T, D, vmax=v)[0] - a_paper1, abs(D) / T * 1.02, 2.0 * abs(D) / T)
    w_at_cap, s_at_cap = best_at(T, D, vmax=v_cap)[1:]
    red_paper, red = 100 * (1 - a_paper1 / a_paper0), 100 * (1 - opt_v / a0)

    def row(q, split, shape, paper, ours, note, unit="mm/s^2"):
        return {"quantity": q, "unit": unit, "split": split, "shape": shape, "paper": paper, "jaxtraj": ours,
                "difference_pct": difference_pct(paper, ours), "note": note}

    def side(paper, ours):
        """Where ``ours`` lies against the paper's value."""
        if agrees(paper, ours, tol):
            return f"within {100 * tol:g} % of the paper's value"
        return "above the paper's value" if ours > paper else "below the paper's value"

    if abs(opt_w - NO_CRUISE_SPLIT) <= 1e-9:
        where = f"it lies at split {NO_CRUISE_SPLIT:g}, where the cruise vanishes"
    else:
        where = f"it lies at split {opt_w:.4g}, with a cruise of {(1 - 2 * opt_w) * T:.3g} s"
    if abs(w1_at - w1) <= 1e-9:
        cruise_note = f"a minimum cruise of {c1:.3g} s makes w = {w1:g} the optimal split, at this value"
    else:
        cruise_note = (f"a minimum cruise of {c1:.3g} s caps the split at {w1:g}; the optimum under it lies at "
                       f"w = {w1_at:.4g}")
    cap_split = (f"the paper's {w1:g}" if agrees(w1, w_cap, tol) else f"not to {w1:g}")
    sym_note = (f"solves 1.5 y3 / (x3^2 w (1 - w)) = {a_paper1:g}; {relative_text(w1, w_sym, tol)}"
                if math.isfinite(w_sym) else
                f"1.5 y3 / (x3^2 w (1 - w)) = {a_paper1:g} has no solution with w <= {NO_CRUISE_SPLIT:g}")
    rows = [
        row("peak acceleration before optimisation", w0, sym, a_paper0, a0,
            f"symmetric ramp; {relative_text(a_paper0, a0, tol)}"),
        row("peak acceleration after optimisation", w1, sym, a_paper1, a1,
            f"symmetric ramp at the paper's split; {relative_text(a_paper1, a1, tol)}"),
        row("best peak acceleration at the paper's optimised split", w1, s1_best, a_paper1, a1_best,
            f"ramp shape optimised, split held at the paper's value: {side(a_paper1, a1_best)}"),
        row("optimum of the three-stage family", opt_w, opt_s, a_paper1, opt_v,
            f"{_methods_text(methods, opt_v)}; {where}"),
        row(f"reduction from the w = {w0:g} profile [%]", opt_w, opt_s, red_paper, red,
            f"paper: {a_paper0:g} -> {a_paper1:g} mm/s^2 (its text: {case.reduction_pct:g} %); jaxtraj: {a0:.2f} -> "
            f"{opt_v:.2f} mm/s^2, the optimum; {relative_text(red_paper, red, tol)}", unit="%"),
        row("split at which the symmetric ramp gives the paper's value", w_sym, sym, w1, w_sym, sym_note,
            unit="split"),
        row("split at which the best ramp shape gives the paper's value", w_best, s_best, w1, w_best,
            f"split capped, shape free; {relative_text(w1, w_best, tol)}", unit="split"),
        row(f"optimum with the cruise held >= (1 - 2 x {w1:g}) x3", w1, s1_best, a_paper1, a1_best, cruise_note),
        row(f"optimum with vmax = cruise velocity at w = {w1:g} ({v1:.4g} mm/s)", w_cap, s_cap, a_paper1, a_cap,
            f"a velocity cap moves the optimum to w = {w_cap:.4g}, {cap_split}; its value is "
            f"{side(a_paper1, a_cap)}"),
        row(f"velocity cap whose optimum is the paper's value: vmax = {v_cap:.4g} mm/s", w_at_cap, s_at_cap, w1,
            w_at_cap, f"the split of that optimum beside the paper's {w1:g}: {relative_text(w1, w_at_cap, tol)}",
            unit="split"),
    ]
    verdicts = {
        "before": verdict(a_paper0, a0, tol), "after": verdict(a_paper1, a1, tol),
        "best_shape_at_split": verdict(a_paper1, a1_best, tol), "optimum": verdict(a_paper1, opt_v, tol),
        "reduction": verdict(red_paper, red, tol), "optimum_split": verdict(w1, opt_w, tol),
        "stated_reduction": verdict(case.reduction_pct, red, tol),
    }

    # the notes, each clause from the numbers above
    first = (f"The paper's first value is {verdicts['before']} ({a0:.2f} vs {a_paper0:g} mm/s^2, tolerance "
             f"{100 * tol:g} %).")
    second = (f"Its optimised value ({a_paper1:g} mm/s^2 at w = {w1:g}) is {verdicts['after']} by the symmetric ramp "
              f"({a1:.2f} mm/s^2) and {verdicts['best_shape_at_split']} by the best ramp shape at that split "
              f"({a1_best:.2f} mm/s^2, the least any shape gives there).")
    if verdicts["stated_reduction"] == "reproduced":
        red_clause = f"as the paper's {case.reduction_pct:g} %"
    else:
        red_clause = f"not {case.reduction_pct:g} %"
    third = (f"The family's optimum is {opt_v:.2f} mm/s^2 at w = {opt_w:.3g} (shape {opt_s:.4f}; "
             f"{_optimum_text(T, D, opt_v, opt_s)}), a {red:.1f} % reduction from the w = {w0:g} profile, "
             f"{red_clause}.")
    cruise_gives = abs(w1_at - w1) <= 1e-9 and agrees(a_paper1, a1_best, tol)
    cap_gives = agrees(w1, w_at_cap, tol)
    if not (cruise_gives or cap_gives):
        expl = (f"Neither constraint tried here makes w = {w1:g} optimal with {a_paper1:g} mm/s^2: a minimum cruise "
                f"of {c1:.3g} s gives an optimum at w = {w1_at:.4g} but at {a1_best:.2f} mm/s^2; a velocity cap of "
                f"{v_cap:.4g} mm/s gives an optimum of {a_paper1:g} mm/s^2 but at w = {w_at_cap:.3g}.")
    else:
        expl = ("A constraint tried here reproduces both of the paper's optimised numbers: "
                + "; ".join(([f"a minimum cruise of {c1:.3g} s ({a1_best:.2f} mm/s^2 at w = {w1_at:.4g})"]
                             if cruise_gives else [])
                            + ([f"a velocity cap of {v_cap:.4g} mm/s ({a_paper1:g} mm/s^2 at w = {w_at_cap:.3g})"]
                               if cap_gives else [])) + ".")
    fits = (f"The symmetric ramp gives the paper's {a_paper1:g} mm/s^2 at w = {w_sym:.3f}, the best ramp shape at "
            f"w = {w_best:.3f}; ")
    if verdicts["after"] == "reproduced":
        fits += f"the paper's w = {w1:g} is {relative_text(w1, w_sym, tol)} against the former."
    else:
        fits += (f"at w = {w1:g} neither does ({a1:.2f} and {a1_best:.2f} mm/s^2). Perhaps the paper's w is "
                 f"defined differently, or its {a_paper1:g} is rounded from a coarse search. We do not tune "
                 "anything to reach it.")
    notes = [
        f"Move: x3 = {T:g} s, y3 = {D:g} mm. 'split' is w = x1/x3, 'shape' sigma sets y1 = sigma v x1 "
        f"({sym:g} = symmetric ramp). A value is 'reproduced' within {100 * tol:g} % of the paper's.",
        " ".join((first, second, third)),
        f"{expl} {fits}",
    ]
    values = {"a0": a0, "a1": a1, "opt": (opt_w, opt_s, opt_v), "rows": {name: i for i, name in enumerate(ROWS)},
              "verdicts": verdicts}
    return pd.DataFrame(rows), notes, values
