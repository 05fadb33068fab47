"""Single answers for the command line: one profile, one optimum, one
minimum-time move, one closed loop, each as a dict of plain values.

The CLI (:mod:`jaxtraj.cli`) only parses flags into these functions'
arguments (the closed loop's into :class:`jaxtraj.specs.Specs`) and prints
what they return. Every check runs on the host before anything compiles; the
computation is one jitted call built by :mod:`jaxtraj.build` (closed loop)
or by the kernels directly (profile, optimum).
"""

from __future__ import annotations

import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np

from jaxtraj import build as B
from jaxtraj import closed_loop as CL
from jaxtraj import compile_cache
from jaxtraj import paper_values as PV
from jaxtraj import specs as S
from jaxtraj import status as _status

__all__ = ["profile", "optimize", "grid_optimum", "mintime", "simulate", "simulate_figures", "check_figure_folder",
           "make_figure_folder", "check_optimum_caps", "finite_or_none", "GRID_N", "GRID_REFINE"]

#: starts of one `optimize` call are counted in int32; how many fit in memory is the
#: memory budget's question (jaxtraj.memory), asked before compiling
MAX_STARTS = 2**31 - 1
#: the refined grid of `optimize --method grid` and of the studies' paper comparison: points per axis,
#: refinements (a final spacing of about 1e-8 of the box; jaxtraj.grid)
GRID_N, GRID_REFINE = 101, 4

UNITS = {"t": "s", "position": "mm", "velocity": "mm/s", "acceleration": "mm/s^2", "jerk": "mm/s^3"}


def _x64() -> None:
    # single answers are always computed in float64
    jax.config.update("jax_enable_x64", True)


def finite_or_none(x):
    """A float for JSON: ``None`` where it is not finite (inf, NaN)."""
    x = float(x)
    return x if math.isfinite(x) else None


def profile(duration: float, distance: float, family: str = "three-stage", split: float | None = None,
            shape: float | None = None, knots=None) -> dict:
    """Knots, cruise velocity and exact peaks of one move. ``split`` and ``shape``: None for the default
    (0.21, 0.5); a value given is refused where it has no effect, the default's too."""
    _x64()
    from jaxtraj import profile as P

    if knots is not None and family != "three-stage":
        raise ValueError(f"--knots: only for --family three-stage, not {family!r}")
    if knots is not None and split is not None:
        raise ValueError("--knots and --split: give one of them, not both")
    if knots is not None and shape is not None:
        raise ValueError(f"--shape = {shape:g}: the knots set the ramps (--knots and --shape: give one of them)")
    if family in ("cubic", "quintic") and split is not None:
        raise ValueError(f"--split = {split:g}: the {family} move has no split ratio (only three-stage and trapezoid)")
    if family in ("cubic", "quintic", "trapezoid") and shape is not None:
        raise ValueError(f"--shape = {shape:g}: only the three-stage move has a ramp shape, not the {family}")
    split = PV.SPLIT if split is None else split
    shape = P.DEFAULT_SHAPE if shape is None else shape
    T, D = duration, distance
    # checks on the host first, then one jitted build-and-measure call per family, the values traced
    # (a new value does not recompile; eager JAX would compile every primitive on its own)
    if family == "three-stage" and knots is not None:
        P.check_knots(P.Knots(*knots), T, D)
        params, args = {"knots": list(knots)}, (T, D, *knots)
    elif family == "three-stage":
        P.check_split(T, D, split, shape)
        params, args = {"split": split, "shape": shape}, (T, D, split, shape)
    elif family == "trapezoid":
        P.check_split(T, D, split)
        params, args = {"split": split}, (T, D, split)
    else:
        P.check_move(T, D)
        params, args = {}, (T, D)
    kind = "knots" if knots is not None else family
    prof, pk, cruise, positions = jax.device_get(_measure(kind)(*(jnp.asarray(a, jnp.float64) for a in args)))
    out = {
        "family": family, "duration": duration, "distance": distance, **params,
        "knots": {"t": [float(b) for b in prof.breaks], "position": [float(p) for p in positions]},
        # single-segment families have no cruise stage
        "cruise_velocity": float(cruise) if prof.coeffs.shape[0] == 3 else None,
        "peak_velocity": finite_or_none(pk.velocity),
        "peak_acceleration": finite_or_none(pk.acceleration),
        "peak_jerk": finite_or_none(pk.jerk),
        "units": UNITS,
    }
    if family == "three-stage":
        k = P.knots_of(P.Profile(*prof))
        out["knots"].update({"t1": float(k.t1), "p1": float(k.p1), "t2": float(k.t2), "p2": float(k.p2)})
    out["warnings"] = short_stage_warnings(T, knots, split if family in ("three-stage", "trapezoid") else None)
    if family == "three-stage" and cruise != 0:
        kn = out["knots"]
        # each ramp's shape from the knots (a knots move's two ramps may differ)
        out["warnings"] += reversal_warnings([
            ("acceleration ramp's", kn["p1"] / (cruise * kn["t1"])),
            ("deceleration ramp's", (distance - kn["p2"]) / (cruise * (duration - kn["t2"])))])
    return out


def reversal_warnings(shapes) -> list[str]:
    """A warning for each ``(which, shape)`` below :data:`jaxtraj.profile.MONOTONE_SHAPE`:
    the position is then not monotone (the spec allows shapes in (0, 1])."""
    from jaxtraj import profile as P

    return [f"the {which} shape {sh:.3g} is below {P.MONOTONE_SHAPE:g}: the position is not monotone there, "
            f"the carriage moving against the move (shapes in [{P.MONOTONE_SHAPE:g}, 1] keep it monotone)"
            for which, sh in shapes if sh is not None and sh < P.MONOTONE_SHAPE * (1 - 1e-9)]


#: below this share of the duration a ramp's length carries a rounding that shows in the peaks' digits
SHORT_STAGE = 1e-6


def short_stage_warnings(duration: float, knots=None, split: float | None = None) -> list[str]:
    """A warning where a ramp lasts under :data:`SHORT_STAGE` of the move. The
    breakpoints are times of the whole move, so a ramp's length ``T - t2`` is
    rounded to about eps * T: the peaks, which divide by its square and cube,
    are then off by up to about 3 eps / ratio relative (measured: 4e-9 at a
    split of 1e-7, 2e-4 at 1e-12; tests/test_profile.py)."""
    if knots is not None:
        t1, _, t2, _ = knots
        ratio, what = min(t1, duration - t2) / duration, "the shorter ramp"
    elif split is not None:
        ratio, what = split, "each ramp"
    else:
        return []
    if not ratio < SHORT_STAGE:
        return []
    eps = float(np.finfo(np.float64).eps)
    return [f"{what} lasts {ratio:.3g} of the duration: the peaks may be off by up to about {3 * eps / ratio:.1g} "
            f"relative (the ramp's length is rounded to about eps x duration; below {SHORT_STAGE:g} of the duration "
            "the peaks lose digits)"]


@functools.lru_cache(maxsize=None)
def _measure(kind: str):
    from jaxtraj import profile as P

    build = {"knots": lambda T, D, *k: P.three_stage(P.Knots(*k), T, D, check=False),
             "three-stage": lambda T, D, w, s: P.three_stage_split(T, D, w, s, check=False),
             "trapezoid": P.trapezoid, "cubic": P.cubic, "quintic": P.quintic}[kind]

    @jax.jit
    def measure(*args):
        prof = build(*args)
        cruise = P.cruise_velocity(prof) if prof.coeffs.shape[0] == 3 else jnp.nan  # a single segment has none
        return prof, P.peaks(prof), cruise, P.evaluate(prof, prof.breaks).position

    return measure


def optimize(duration: float, distance: float, method: str = "search", optimizer: str = "lbfgs",
             form: str = "symmetric", starts: int = 100, seed: int = 0, steps=(0.1, 0.01, 0.001), vmax=None,
             jmax=None, min_cruise=None) -> dict:
    """The least peak acceleration of one move: the best of ``starts`` runs
    of the search or the gradient variant, or the refined grid.

    How the starts ended: ``converged_starts`` met the method's own stopping
    rule, ``capped_starts`` ran to its ``iteration_cap`` (sweeps of the
    search, steps of Adam or L-BFGS), ``nonfinite_starts`` stopped on
    non-finite steps (all three None for the grid, which has neither). Adam
    rarely converges at a kink of the objective (a cap's penalty, the knots
    form's tied peaks): its gradient does not vanish there, so its decaying
    steps settle the iterates without meeting its rule (a step below 1e-9),
    and its answer is the best iterate seen."""
    _x64()
    from jaxtraj import grid as Gd
    from jaxtraj import objective as O
    from jaxtraj import optimize as Opt
    from jaxtraj import search as Sr

    # every check on the host, before anything compiles
    prob = O.make_problem(duration, distance, vmax=vmax, jmax=jmax, min_cruise=min_cruise)
    if distance == 0:
        raise ValueError("distance = 0: a zero move has nothing to optimise")
    if not 1 <= starts <= MAX_STARTS:
        raise ValueError(f"--starts = {starts}: must be an integer in [1, 2**31 - 1]")
    if not 0 <= seed < 2**63:
        raise ValueError(f"--seed = {seed}: must be an integer in [0, 2**63)")
    Sr.check_steps(steps)
    if method == "grid" and form != "symmetric":
        raise ValueError(f"--form = {form!r}: the grid covers the symmetric form only")
    least = Gd.check_feasible(prob)
    velocity, jerk = O.needs(prob)
    how = optimizer if method == "gradient" else method

    if how == "grid":
        g = grid_optimum(prob, velocity, jerk)
        x, evaluations, per_start = g.x, int(g.evaluations), [int(g.evaluations)]
        n_ok, cap, ended = 1, None, dict.fromkeys(("converged", "capped", "nonfinite"))  # no starts, no rule
    else:
        many = _fitting(f"optimize/{how}/{form}/{tuple(steps)}/{velocity}/{jerk}",
                        _many(how, form, tuple(steps), velocity, jerk), starts,
                        lambda n: (jax.ShapeDtypeStruct((n, 2), jnp.uint32), prob), f"--starts = {starts:,}", "starts")
        keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.PRNGKey(seed), k))(jnp.arange(starts))
        r, st = jax.device_get(many(keys, prob))
        value = np.where(st == 0, r.value, np.inf)
        best = int(np.argmin(value))
        x = r.x[best]
        evaluations, per_start = int(np.sum(r.evaluations)), r.evaluations
        opts = _solver_options(tuple(steps))  # the options _many ran with
        n_ok, cap = int(np.sum(st == 0)), opts.iteration_cap(how)
        ended = Opt.endings(how, r.iterations, r.converged, opts)
    x = jnp.asarray(x)
    describe, _ = compile_cache.program(f"describe/{form}", _describe(form), x, prob, estimate=False)
    d = {k: float(v) for k, v in jax.device_get(describe(x, prob)).items()}
    warnings = []
    if int(d["status"]) != _status.OK and least is not None:
        # caps at (or a hair above) the family's infimum: feasible in principle, a single profile in practice
        caps = [f"{name} {have:.6g} against a cap of {cap:g} (the least any profile reaches: {lo:.6g})"
                for name, have, cap, lo, on in (("peak velocity", d["peak_velocity"], vmax, least[0], velocity),
                                                ("peak jerk", d["peak_jerk"], jmax, least[1], jerk)) if on]
        warnings.append(f"no start meets the caps: the best has {'; '.join(caps)}; a cap this close to the least "
                        "value leaves the optimiser almost no room: raise it" + ("" if how == "grid" else
                                                                                 ", or try --method grid"))
    if form != "symmetric":
        warnings += knots_warnings(d, duration, distance, min_cruise)
    return {
        "method": method if method != "gradient" else f"gradient ({optimizer})",
        "form": form, "duration": duration, "distance": distance,
        "constraints": {"vmax": vmax, "jmax": jmax, "min_cruise": min_cruise},
        "peak_acceleration": d["peak_acceleration"], "peak_velocity": d["peak_velocity"], "peak_jerk": d["peak_jerk"],
        "split": d["split"], "shape": d["shape"],
        "knots": {"t1": d["t1"], "p1": d["p1"], "t2": d["t2"], "p2": d["p2"]},
        "cruise_velocity": d["cruise_velocity"],
        "status": _status.name(int(d["status"])),
        "evaluations": evaluations,
        "median_evaluations_per_start": float(np.median(per_start)),
        "starts": 1 if how == "grid" else starts,
        "feasible_starts": n_ok,
        "converged_starts": ended["converged"],
        "capped_starts": ended["capped"],
        "nonfinite_starts": ended["nonfinite"],
        "iteration_cap": cap,
        "seed": seed,
        "warnings": warnings,
    }


#: a knots-form cruise shorter than this share of the duration is an optimum heading for a zero cruise
ZERO_CRUISE = 1e-3


def knots_warnings(d: dict, duration: float, distance: float, min_cruise=None) -> list[str]:
    """What a knots-form optimum ``d`` (its knots, split and shape) must say:
    a cruise of almost zero length, which the form cannot reach (its cruise
    velocity is ``(p2 - p1) / (t2 - t1)``, and ``profile --knots`` refuses
    ``t1 = t2``), so an optimum without a cruise (the symmetric form's split
    0.5 of an uncapped move) is only approached; and stages that are not
    mirror images, whose split and shape describe the first stage only."""
    out = []
    gap = d["t2"] - d["t1"]
    if not min_cruise and gap < ZERO_CRUISE * duration:
        out.append(f"the knots-form optimum's cruise lasts {gap:.3g} s of {duration:g} s: it heads for a cruise of "
                   "zero length, which the knots form cannot reach (its cruise velocity is (p2 - p1) / (t2 - t1)); "
                   "the symmetric form reaches one at split 0.5 (--form symmetric)")
    if not S.knots_mirrored(d["t1"], d["p1"], d["t2"], d["p2"], duration, distance):
        out.append(f"the knots-form optimum's stages are not mirror images (t1 = {d['t1']:.6g} s, t2 = "
                   f"{d['t2']:.6g} s of {duration:g} s): its split and shape ({d['split']:.6g}, {d['shape']:.6g}) "
                   "describe its first stage only, not a symmetric move of (0, 0.5] and (0, 1]; simulate --plan "
                   "refuses it")
    return out


def _round_up(x: float, digits: int = 3) -> str:
    """``x`` to ``digits`` significant digits, rounded up (a bound a user copies must hold)."""
    if not (x > 0 and math.isfinite(x)):
        return f"{x:.{digits}g}"
    scale = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    up = math.ceil(x / scale * (1 - 1e-12)) * scale  # x already on the digits stays
    return f"{up:.{digits}g}"


def _fitting(name: str, fn, n: int, args_of, what: str, unit: str):
    """``fn`` on ``n`` items (``args_of(n)`` gives its argument shapes) as a
    compiled call (:func:`jaxtraj.compile_cache.program`: traced once per
    machine; ``name`` holds everything static about ``fn``), refused before
    it compiles when its memory estimate is over the budget (the message
    gives the largest ``n`` that fits: the estimate is close to linear in
    ``n``)."""
    from jaxtraj import memory

    call, need = compile_cache.program(name, fn, *args_of(n))
    budget = memory.budget()
    if need > budget:
        small = max(1, min(n // 2, 1000))
        base = memory.estimate(fn, *args_of(small))
        slope = max((need - base) / max(n - small, 1), 1.0)
        # the estimate is linear only to within its buffers' alignment: the count advised keeps a margin of a
        # thousandth and is checked (one more trace, a few seconds), so that it runs (it had been refused in
        # turn, advising a count 2 smaller, and so on)
        largest = max(0, int(small + (budget - base) / slope * (1 - 1e-3)))
        for _ in range(4):
            at = memory.estimate(fn, *args_of(largest)) if largest >= 1 else 0
            if at <= budget:
                break
            largest = min(largest - 1, int(largest * budget / at))
        memory.check_fits(need, what, f"the largest that fits is about {largest:,} {unit}" if largest >= 1 else
                          f"not even one of the {unit} fits: raise --memory-budget")
    return call


# compiled once per static choice; the problem (duration, distance, caps) is a traced argument
@functools.lru_cache(maxsize=None)
def _many(how: str, form: str, steps: tuple, velocity: bool, jerk: bool):
    from jaxtraj import objective as O
    from jaxtraj import optimize as Opt

    frm, opts = O.FORMS[form], _solver_options(steps)

    @jax.jit
    def many(keys, prob):
        def one(k):
            u0, _ = Opt.start_point(k, frm, prob)
            r = Opt.solve(how, frm, prob, u0, opts, velocity, jerk)
            return r, Opt.describe(frm, r.x, prob)["status"]

        return jax.vmap(one)(keys)

    return many


def _solver_options(steps: tuple):
    """The methods' options of ``optimize`` (the defaults, the search's ``steps``)."""
    from jaxtraj import optimize as Opt

    return Opt.Options(steps=steps)


@functools.lru_cache(maxsize=None)
def _grid(velocity: bool, jerk: bool):
    from jaxtraj import grid as Gd

    return jax.jit(lambda prob: Gd.optimum(prob, GRID_N, GRID_REFINE, velocity=velocity, jerk=jerk))


def grid_optimum(prob, velocity: bool = False, jerk: bool = False):
    """The refined grid's optimum of one problem (:func:`jaxtraj.grid.optimum`,
    :data:`GRID_N` points per axis, :data:`GRID_REFINE` refinements), traced
    once per machine (:func:`jaxtraj.compile_cache.program`): ``optimize
    --method grid`` and the studies' paper comparison share the program, and
    the comparison's two root searches call it about 30 times."""
    return compile_cache.program(f"grid/{velocity}/{jerk}", _grid(velocity, jerk), prob, estimate=False)[0](prob)


@functools.lru_cache(maxsize=None)
def _describe(form: str):
    from jaxtraj import objective as O
    from jaxtraj import optimize as Opt

    return jax.jit(lambda x, prob: Opt.describe(O.FORMS[form], x, prob))


def mintime(distance: float, amax: float, vmax=None, jmax=None) -> dict:
    """The shortest three-stage move within the limits, and its bounds."""
    _x64()
    from jaxtraj import bounds as Bd

    def grid(*limits):  # traced once per machine, as optimize's solvers are; called after the checks
        return compile_cache.program("mintime/grid", Bd.min_time_grid, *limits, estimate=False)[0](*limits)

    try:
        m = Bd.min_duration(distance, amax, vmax, jmax, grid=grid)
    except ValueError as exc:
        if "validity envelope" not in str(exc):
            raise
        # the move is the distance and every limit together: name them all, not one
        given = ", ".join(f"--{k} = {v:g}" for k, v in (("distance", distance), ("amax", amax), ("vmax", vmax),
                                                          ("jmax", jmax)) if v is not None)
        raise ValueError(f"{given}: the shortest move would lie outside the validity envelope ({exc})") from None
    from jaxtraj import objective as O

    warnings = []
    if m.split <= O.SPLIT_MIN * (1 + 1e-6):  # the grid's box edge: the true optimum may lie beyond it
        warnings.append(f"the shortest move found has the least split searched ({O.SPLIT_MIN:g}: each ramp at least "
                        f"{O.SPLIT_MIN:.0%} of the move); shorter ramps may give a shorter move (the bang-bang bound "
                        f"is {Bd.bang_bang_duration(distance, amax, vmax):.6g} s)")
    return {
        "duration": m.duration, "split": m.split, "shape": m.shape, "peak_velocity": m.peak_velocity,
        "peak_acceleration": m.peak_acceleration, "peak_jerk": m.peak_jerk,
        "bang_bang_duration": Bd.bang_bang_duration(distance, amax, vmax),
        "scurve_duration_same_peak_jerk": Bd.scurve_duration(distance, amax, m.peak_jerk, vmax),
        "warnings": warnings,
    }


SIMULATE_OUTPUTS = B.Outputs(tracking=True, poles=True, margins=True)


def check_optimum_caps(specs: S.Specs) -> None:
    """A loop that tracks its move's optimum (``move.plan = 'optimum'``) under caps no move meets, or a
    minimum cruise longer than the move allows, is refused as ``optimize`` refuses them, before the loop
    compiles (the check runs ``optimize``'s grid of the caps): one answer of every metric n/a would say
    only "infeasible". (A sweep's row is flagged instead, among the others.)"""
    mv = specs.move
    if mv.plan != "optimum" or not (mv.vmax or mv.jmax or mv.min_cruise):
        return
    from jaxtraj import grid as Gd
    from jaxtraj import objective as O

    try:
        Gd.check_feasible(O.make_problem(mv.duration, mv.distance, vmax=mv.vmax or None, jmax=mv.jmax or None,
                                         min_cruise=mv.min_cruise or None))
    except ValueError as exc:  # the problem's names as the specs name them (move.vmax), which the CLI writes as flags
        head, sep, rest = str(exc).partition(": ")
        raise ValueError(re.sub(r"(^|, )(vmax|jmax|min_cruise) = ", r"\g<1>move.\g<2> = ", head) + sep + rest) from None


def simulate(specs: S.Specs, figure=None) -> dict:
    """One closed loop of concrete specs: tracking and estimation metrics,
    the loop's poles and margins (with an exact sensor), in one jitted call
    built by :func:`jaxtraj.build.kernel` (new values do not recompile).

    ``figure`` (a folder, created if missing): also write ``bode.png`` and
    ``nyquist.png`` of the sampled open loop with its margins marked
    (:func:`simulate_figures`); their paths are the answer's ``figures``."""
    folder = check_figure_folder(figure) if figure is not None else None  # before anything compiles
    _x64()
    check_optimum_caps(specs)
    st = B.static_of(specs)
    values = B.traced_values(specs, jnp.float64)
    c, mv = specs.controller, specs.move
    # plan 'optimum' is resolved here, as a plan file is: the optimum's own program finds the split and
    # shape, and the loop tracks them as given ones. The loop's program is then simulate's own (shared with
    # every --split call of the move), not a second copy of the optimum's solver compiled into it, and the
    # split reported is the one tracked, to the bit.
    resolve = st.plan == "optimum" and st.family in ("three-stage", "trapezoid")
    tracked = st._replace(plan="split", velocity_cap=False, jerk_cap=False) if resolve else st
    call = _fitting_steps(tracked, values, specs)  # the last refusal: the memory budget
    if folder is not None:
        make_figure_folder(folder)
    flag = None  # the optimum's status where it found no feasible move
    if mv.plan != "optimum":
        split, shape = float(values["move.split"]), float(values["move.shape"])
    else:
        split, shape, flag = _tracked_optimum(st, values) if resolve else (None, None, None)
        if resolve:
            w, s = B.HARMLESS_PLAN if flag is not None else (split, shape)
            values = {**values, "move.split": jnp.asarray(w, jnp.float64), "move.shape": jnp.asarray(s, jnp.float64)}
    out = jax.device_get(call(values))
    if flag is not None:
        # no feasible optimum: the loop built at the harmless point, flagged as the kernel of the plan flags it
        # (tracking metrics NaN, the plan's status; the poles and margins do not read the plan)
        out = {**out, **{f"tracking.{k}": np.nan for k in B.TRACKING_METRICS if k != "status"},
               "tracking.status": np.int32(flag)}
    m = {k.removeprefix("tracking."): v for k, v in out.items()}
    res = {k: finite_or_none(v) for k, v in m.items()
           if k not in ("status", "spectral_radius", "stable", "gain_margin", "phase_margin")}
    if res.get("skipped_updates") is not None:  # a count
        res["skipped_updates"] = int(res["skipped_updates"])
    if mv.family != "three-stage":  # the trapezoid has a split (its ramps' share) and no shape; the others neither
        split, shape = (split if mv.family == "trapezoid" else None), None
    res["warnings"] = sample_time_warnings(specs) + reversal_warnings([("ramps'", shape)])
    res.update({
        "feedback": specs.sensor.feedback,
        "status": _status.name(int(m["status"])),
        # settling_time is None for a run that ended outside the settling band (inf) as for a flagged one
        "settled": bool(int(m["status"]) == _status.OK and np.isfinite(m["settling_time"])),
        "settle_band": CL.LoopOptions().settle_band,
        "spectral_radius": finite_or_none(m["spectral_radius"]),  # None: a model that is not finite
        "stable": bool(m["stable"]),
        "gain_margin": finite_or_none(m["gain_margin"]),  # None: inf (no phase crossover) or not defined
        "phase_margin_deg": finite_or_none(m["phase_margin"]),
        # NaN margins: the model is not finite (never shown as the "inf" of a loop without a crossover)
        "margins_defined": bool(not (np.isnan(m["gain_margin"]) or np.isnan(m["phase_margin"]))),
        "form": c.form,
        "gains": {"kp": c.kp, "ki": c.ki, "kd": c.kd},
        "dt": specs.loop.dt,
        "steps": st.n_steps,
        "family": mv.family,
        "plan": mv.plan,
        "split": split,  # with plan 'optimum', the optimum's the loop tracked (None where it is infeasible)
        "shape": shape,
        "seed": specs.seeds.first,
        "units": {"error": "mm", "control": "V", "acceleration": "mm/s^2", "time": "s", "velocity": "mm/s",
                  "control_effort": "V^2 s"},
    })
    if folder is not None:
        res["figures"] = simulate_figures(specs, folder, stable=res["stable"])
    return res


def check_figure_folder(figure):
    """``--figure DIR`` as a :class:`pathlib.Path`: refused (one line, naming the flag, before anything
    compiles) when it, or a folder above it, is an existing file, or when it names no folder. Nothing is
    made here (:func:`make_figure_folder`)."""
    from pathlib import Path

    if not str(figure).strip():
        raise ValueError(f"--figure = {str(figure)!r}: must name a folder")
    p = Path(figure)
    if p.exists() and not p.is_dir():
        raise ValueError(f"--figure = {str(figure)!r}: is an existing file; give a folder (created if missing)")
    for parent in p.parents:  # the nearest existing folder above it must be one
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"--figure = {str(figure)!r}: {str(parent)!r} is a file, not a folder")
            break
    return p


def make_figure_folder(figure) -> None:
    """``--figure DIR`` made, once every other check has passed (a refused command leaves nothing behind)
    and before the run: a folder that cannot be made (``/proc/x``) is refused naming the flag, not met
    after the run."""
    from pathlib import Path

    try:
        Path(figure).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--figure = {str(figure)!r}: the folder cannot be made ({exc.strerror or exc})") from None


def simulate_figures(specs: S.Specs, folder, stable: bool = True) -> list[str]:
    """The Bode and Nyquist figures of the sampled open loop of ``specs``
    (plant x PID, the loop whose margins :func:`simulate` reports), with the
    margins marked, written to ``folder`` (created if missing) as
    ``bode.png`` and ``nyquist.png``; returns their paths. ``stable``: whether
    the closed loop is (a missing crossover is then an infinite margin, else
    none). The frequency
    response is computed by :mod:`jaxtraj.frequency`, the figures only draw it."""
    from jaxtraj import frequency as Fq
    from jaxtraj import plots

    _x64()
    folder = check_figure_folder(folder)
    fr = Fq.open_loop_response(specs)
    c = specs.controller
    title = (f"open loop L = C G: {c.form} PID (kp {c.kp:g}, ki {c.ki:g}, kd {c.kd:g}) on the servo, "
             f"T = {specs.loop.dt:g} s")
    folder.mkdir(parents=True, exist_ok=True)
    return [str(folder / plots.save(plots.bode(fr, title, stable), folder / "bode.png")),
            str(folder / plots.save(plots.nyquist(fr, title, stable=stable), folder / "nyquist.png"))]


def _tracked_optimum(st: B.Static, values: dict) -> tuple:
    """``(split, shape, None)`` of the optimum a loop with plan ``'optimum'``
    tracks: the call :func:`jaxtraj.build.plan_profile` makes (the default
    :class:`jaxtraj.build.Optimum`), by itself; ``(None, None, status)``
    where no feasible move exists (the loop is flagged)."""
    # the optimum reads only the caps of the static part: one program serves every sample time and loop
    caps = (st.velocity_cap, st.jerk_cap)
    call, _ = compile_cache.program(f"simulate.optimum/caps={caps!r}", lambda v: B.optimum(v, st, B.Optimum()),
                                    values, estimate=False)
    d = jax.device_get(call(values))
    if int(d["status"]) != _status.OK:
        return None, None, int(d["status"])
    return float(d["split"]), float(d["shape"]), None


def _fitting_steps(st: B.Static, values: dict, specs: S.Specs):
    """The one-run kernel, traced once and compiled; refused before
    compiling when it cannot fit the budget (one run's memory grows with its
    steps: the trajectory is held for the metrics)."""
    from jaxtraj import memory

    call, need = compile_cache.program(f"simulate/{st!r}", _simulate_jit(st), values)
    if need > memory.budget():
        per_step = need / max(st.n_steps, 1)
        largest = int(memory.budget() / per_step)
        horizon = specs.move.duration + specs.loop.settle
        coarsest = specs.move.duration / S.MIN_SAMPLES  # the largest --dt the specs take
        dt = None
        if largest >= 1 and horizon / largest <= coarsest:
            # the --dt advised is rounded up (to the nearest it could be a shade finer) and checked, so that
            # it runs: the estimate is proportional to the steps only to within a fixed part
            for _ in range(3):
                dt = _round_up(horizon / largest)
                steps = B.n_steps(specs.move.duration, specs.loop.settle, float(dt))
                at = memory.estimate(_simulate_jit(st._replace(n_steps=steps)), values)
                if at <= memory.budget():
                    break
                largest = max(1, min(largest - 1, int(steps * memory.budget() / at)))
            else:
                dt = _round_up(horizon / largest)  # the count the last correction gave, unchecked
        if dt is not None and float(dt) <= coarsest:
            advice = f"the largest that fits is about {largest:,} steps (--dt >= {dt})"
        else:  # the sample time that would fit is refused by the specs: only a larger budget helps
            advice = (f"about {largest:,} steps fit, fewer than the {math.ceil(horizon / coarsest):,} of the "
                      f"coarsest --dt, {coarsest:.3g} ({S.MIN_SAMPLES} samples per move): raise --memory-budget")
        memory.check_fits(need, f"--dt = {specs.loop.dt:g}: {st.n_steps:,} steps for {horizon:g} s", advice)
    return call


def sample_time_warnings(specs: S.Specs) -> list[str]:
    """What a sample time coarse for the plant means (the hold stays exact; the loop cannot act faster)."""
    from jaxtraj import plant as Pl

    out = []
    dt, p = specs.loop.dt, specs.plant
    servo = Pl.paper_servo()
    Hm, _, _ = Pl.first_order(servo._replace(Bm=servo.Bm * p.inertia_scale, Am=servo.Am * p.torque_scale,
                                             fm=servo.fm * p.friction_scale))
    if dt > float(Hm) / 2:
        out.append(f"--dt = {dt:g}: coarse for the servo's time constant Hm = {float(Hm):.3g} s (dt > Hm/2): the "
                   "hold is exact, but the loop acts more slowly than the plant responds")
    if p.mode_freq > 0 and dt > 1 / (10 * p.mode_freq):
        out.append(f"--dt = {dt:g}: coarse for the arm mode of {p.mode_freq:g} Hz (dt > 1/(10 f)): the samples "
                   "alias the mode's vibration")
    return out


_JITS: dict = {}


def _simulate_jit(st: B.Static):
    if st not in _JITS:
        kernel = B.kernel(st, SIMULATE_OUTPUTS)
        _JITS[st] = jax.jit(lambda v: kernel({}, v))
    return _JITS[st]


#: the least value of each of tune's counts (each below 2**31)
TUNE_COUNTS = {"--seeds": 1, "--holdout": 0, "--starts": 1, "--iters": 1}


def check_tune_count(flag: str, val) -> None:
    """One of ``tune``'s counts (:data:`TUNE_COUNTS`) in its range, or ``ValueError`` naming the flag."""
    lo = TUNE_COUNTS[flag]
    if isinstance(val, bool) or not isinstance(val, int) or not lo <= val < 2**31:
        raise ValueError(f"{flag} = {val!r}: must be an integer in [{lo}, 2**31)")


def check_tune_seeds(st, seeds: int, holdout: int, flags=("--seeds", "--holdout"), source: str = "") -> None:
    """Refuse, before a seed list is built or anything traced, training or
    held-out seed counts that cannot fit the memory budget even at the
    least a seed takes: a start's descent runs every training seed's loop
    at once and its gradient keeps each of their steps (at least 8 bytes a
    step; about 1.4 KB measured), a held-out evaluation every held-out
    seed's loop (at least 16 values of its state and metrics; about 970 B
    measured). A noiseless loop draws nothing and runs once. ``flags`` name
    the two counts as the caller's user typed them (a study's ``tune.seeds``)."""
    from jaxtraj import memory

    if not st.noisy:
        return
    where = f"{source}: " if source else ""
    for flag, n, per in ((flags[0], seeds, 8 * st.n_steps), (flags[1], holdout, 8 * 16)):
        most = memory.largest_fitting(per, 0)
        memory.check_fits(n * per, f"{where}{flag} = {n:,}: every seed's loop at once, at least "
                          f"{memory.format_bytes(per)} a seed",
                          f"{flag} must be at most {most:,}" if most else
                          "not even one seed fits: raise the memory budget")


def _least_bad(tun, table) -> int:
    """The start whose end is nearest to meeting every constraint, where none
    does: a finite end before a non-finite one, a stable before an unstable
    one, then the least sum of exact violations (the descent's own merit for
    an infeasible point), then the objective. (The objective at each start's
    starting point had picked an unstable end, spectral radius 1.02, over the
    stable base point.)"""
    from jaxtraj import tune as Tn

    ev = {c: jnp.asarray(table[c].to_numpy(float)) for c in ("spectral_radius", "gain_margin", "phase_margin",
                                                             "peak_control")}
    viol = np.asarray(jax.device_get(Tn.violations(tun, ev, 0.0)))
    excess = np.nan_to_num(np.maximum(viol, 0.0), nan=np.inf).sum(axis=0)
    code = table["status"].to_numpy()
    severity = np.select([code == _status.NONFINITE, code == _status.UNSTABLE], [2, 1], 0)
    objective = np.nan_to_num(table["objective"].to_numpy(float), nan=np.inf)
    return int(np.lexsort((objective, excess, severity))[0])


def tune_starts(names: tuple, base_x, starts: int, seed: int) -> tuple[np.ndarray, list[str]]:
    """``tune``'s starting points, ``(starts, len(names))``: the given point
    first, the others drawn from each parameter's start range by ``seed``,
    all clipped to the search box; and a warning for each given value the box
    moved (a log-space gain of 0 starts on the box's floor)."""
    from jaxtraj import tune as Tn

    rng = np.random.default_rng(seed)
    xs = [np.asarray(base_x, dtype=float)]
    for _ in range(starts - 1):
        x = []
        for n in names:
            p = Tn.PARAMS[n]
            lo, hi = p.start
            x.append(math.exp(rng.uniform(math.log(lo), math.log(hi))) if p.log else rng.uniform(lo, hi))
        xs.append(np.array(x))
    lo_box, hi_box = [Tn.PARAMS[n].box[0] for n in names], [Tn.PARAMS[n].box[1] for n in names]
    xs = np.clip(np.stack(xs), lo_box, hi_box)
    warnings = [f"the first start is not the given {S.flag_name(Tn.PARAMS[n].field)} {xs_i:g}: it is outside "
                f"{n}'s search box [{lo_box[i]:g}, {hi_box[i]:g}]{' (log-spaced)' if Tn.PARAMS[n].log else ''}, so "
                f"that start is at {xs[0, i]:g}" for i, (n, xs_i) in enumerate(zip(names, base_x)) if xs[0, i] != xs_i]
    return xs, warnings


def tune(specs: S.Specs, names=("kp", "ki", "kd"), objective: str = "rms_error", min_gain_margin: float = 2.0,
         min_phase_margin: float = 30.0, u_limit: float = 0.0, seeds: int = 8, holdout: int = 32,
         robust: tuple | None = None, robust_mode: str = "worst", optimizer: str = "lbfgs", starts: int = 8,
         iters: int = 40, seed: int = 0, path_len: int = 0, progress: bool = False,
         count_flags: tuple = ("--seeds", "--holdout")):
    """Tune the loop of ``specs`` by gradient (:mod:`jaxtraj.tune`): every
    start in one compiled call, the best start that meets every constraint
    exactly, its objective on the held-out seeds. Returns ``(report, starts)``:
    the report (the keys of ``jaxtraj tune --json``) and the per-start table.

    ``robust`` is ``(field, values)``, e.g. ``("plant.inertia_scale", (0.7,
    1.0, 1.3))``; ``seeds`` and ``holdout`` count training and held-out
    seeds from ``specs.seeds.first``, named ``count_flags`` in a refusal."""
    import time

    from jaxtraj import sweep as _sweep
    from jaxtraj import tune as Tn

    _x64()
    names = tuple(names)
    for n in names:
        if n not in Tn.PARAMS:
            raise ValueError(f"--tune = {','.join(names)}: {n!r} must be one of {', '.join(Tn.PARAMS)}")
    if not names or len(set(names)) != len(names):
        raise ValueError(f"--tune = {','.join(names)}: name each parameter once, at least one")
    if "q" in names and specs.sensor.feedback not in ("ekf", "ekf_model"):
        raise ValueError(f"--tune = {','.join(names)}: q is the EKF's; it has no effect without --feedback ekf "
                         "or ekf-model")
    if "tf" in names and "kd" not in names and specs.controller.kd == 0:
        raise ValueError(f"--tune = {','.join(names)}: tf is the derivative term's filter; it has no effect with "
                         "--kd 0 (tune kd too, or give a nonzero --kd)")
    if {"split", "shape"} & set(names) and (specs.move.family != "three-stage" or specs.move.plan != "split"):
        # name what stands in the way: the family (--family trapezoid has no split) or the plan (a file, the optimum)
        why = (f"--family = {specs.move.family!r} has none" if specs.move.family != "three-stage" else
               f"--plan = {specs.move.plan!r} fixes them")
        raise ValueError(f"--tune = {','.join(names)}: split and shape are the three-stage plan's (--family "
                         f"three-stage, --plan split); {why}")
    if objective not in Tn.OBJECTIVES:
        raise ValueError(f"--objective = {objective!r}: must be one of {', '.join(Tn.OBJECTIVES)}")
    for flag, val in (("--min-gain-margin", min_gain_margin), ("--min-phase-margin", min_phase_margin),
                      ("--u-limit", u_limit)):
        if not (math.isfinite(val) and val >= 0):
            raise ValueError(f"{flag} = {val!r}: must be a finite number >= 0 (0: no constraint)")
    if 0 < min_gain_margin <= 1:
        raise ValueError(f"--min-gain-margin = {min_gain_margin!r}: must be > 1 (a factor), or 0 for none")
    if min_phase_margin >= 180:
        raise ValueError(f"--min-phase-margin = {min_phase_margin!r}: must be below 180 degrees")
    for flag, val in (("--seeds", seeds), ("--holdout", holdout), ("--starts", starts), ("--iters", iters)):
        check_tune_count(flag, val)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise ValueError(f"--start-seed = {seed!r}: must be an integer in [0, 2**63)")
    if robust_mode not in ("worst", "mean"):
        raise ValueError(f"--robust-mode = {robust_mode!r}: must be 'worst' or 'mean'")
    if robust is not None:
        field, values = robust
        for r in values:
            S.parse({field: r}, display=lambda d: f"--robust {d.split('.')[-1].removesuffix('_scale')}")
        name = field.split(".")[-1].removesuffix("_scale")
        if len(set(values)) != len(values):
            raise ValueError(f"--robust {name} = {','.join(f'{v:g}' for v in values)}: name each variant once")
        if len(values) < 2:  # worst and mean over one plant are that plant's run
            raise ValueError(f"--robust {name} = {values[0]:g}: one variant is a plant, not a range: give "
                             f"{S.flag_name(field)} {values[0]:g} instead, or two or more variants")
    check_optimum_caps(specs)
    lp = specs.loop
    if specs.move.distance == 0 and not B.static_of(specs).noisy and lp.load == 0 and lp.load_step == 0:
        # as optimize refuses a zero move: nothing moves the loop, so every objective is 0 at every gain
        raise ValueError("move.distance = 0: a zero move without a load or noise leaves every tracking error 0 "
                         "whatever the gains; there is nothing to tune")
    first = specs.seeds.first
    if first + seeds + holdout > 2**31:
        raise ValueError(f"--seeds = {seeds}, --holdout = {holdout}: --seed + --seeds + --holdout must be <= 2**31")
    st = B.static_of(specs)
    # before the seed lists are built (a billion seeds had filled the machine's memory)
    check_tune_seeds(st, seeds, holdout, count_flags)
    train, hold = Tn.seed_split(st, first, seeds, holdout)
    tun = Tn.Tuning(st, names, objective, float(min_gain_margin), float(min_phase_margin), float(u_limit),
                    robust[0] if robust else "", tuple(float(r) for r in robust[1]) if robust else (), robust_mode,
                    train, hold, optimizer, iters, path_len=path_len)
    v0 = B.values_of(specs)
    xs, warnings = tune_starts(names, np.array([float(v0[Tn.PARAMS[n].field]) for n in names]), starts, seed)
    u = np.asarray(jax.device_get(jax.vmap(lambda x: Tn.to_u(names, x))(jnp.asarray(xs))))
    rows = {"start": np.arange(starts, dtype=np.int32), **{f"u.{n}": u[:, i] for i, n in enumerate(names)}}
    t0 = time.perf_counter()
    import pandas as pd  # the sweep engine's tables are DataFrames

    # a start too large for the budget is one whose seeds are too many: the refusal names them, not the rows
    res = _sweep.run(Tn.start_kernel(tun), rows, v0, chunk=starts, progress=progress, desc="tune",
                     row_size=f"{count_flags[0]} = {len(train):,} (a start's descent runs each training seed's loop "
                              "and keeps its steps for the gradient)")
    table = res.table
    if hold:
        h = _sweep.run(Tn.point_kernel(tun, hold), {f"x.{n}": table[f"x.{n}"].to_numpy() for n in names}, v0,
                       chunk=starts, progress=progress, desc="holdout",
                       row_size=f"{count_flags[1]} = {len(hold):,} (each start is judged on every held-out seed's "
                                "loop)").table
        table["holdout_objective"] = h["objective"].to_numpy()
        table["holdout_runs_ok"] = h["runs_ok"].to_numpy()
        table["holdout_peak_control"] = h["peak_control"].to_numpy()
        table["holdout_feasible"] = pd.array(h["feasible"].to_numpy(bool), dtype="boolean")
    else:  # nothing held out (a noiseless loop: every seed gives the training run): no held-out value
        table["holdout_objective"] = np.nan
        table["holdout_peak_control"] = np.nan
        table["holdout_feasible"] = pd.array([pd.NA] * len(table), dtype="boolean")  # nothing held out: unknown
        table["holdout_runs_ok"] = np.ones(len(table), dtype=bool)
    wall = time.perf_counter() - t0
    ok = table["status"].to_numpy() == _status.OK
    objective_ok = np.where(ok, table["objective"].to_numpy(float), np.inf)
    best = int(np.argmin(objective_ok)) if ok.any() else _least_bad(tun, table)
    r = table.iloc[best]
    report = {n: float(r[f"x.{n}"]) for n in names}
    for n in ("kp", "ki", "kd"):  # the gains, tuned or held
        report.setdefault(n, float(v0[Tn.PARAMS[n].field]))
    report.update({
        "objective": finite_or_none(r["objective"]), "objective_metric": Tn.objective_label(objective),
        "holdout_objective": finite_or_none(r["holdout_objective"]),
        "gain_margin": finite_or_none(r["gain_margin"]), "phase_margin_deg": finite_or_none(r["phase_margin"]),
        "spectral_radius": finite_or_none(r["spectral_radius"]), "stable": bool(r["spectral_radius"] < 1.0),
        # the constraints on the held-out seeds too (the descent saw the training seeds only)
        "holdout_peak_control": finite_or_none(r["holdout_peak_control"]),
        "holdout_feasible": None if not hold else bool(r["holdout_feasible"]),
        "peak_control": finite_or_none(r["peak_control"]),
        "evaluations": int(table["evaluations"].sum()), "status": _status.name(int(r["status"])) if ok.any()
        else "infeasible", "start": int(r["start"]), "starts": starts, "feasible_starts": int(ok.sum()),
        "tuned": list(names), "feedback": specs.sensor.feedback, "seeds": len(train), "holdout": len(hold),
        # with variants every reported loop value is over them, each from its own worst variant
        "robust": {"field": tun.robust_field, "values": list(tun.robust_values), "mode": robust_mode,
                   "reported": f"objective: the {robust_mode} over the variants; gain_margin: the one nearest 1 on "
                               "a log scale; phase_margin_deg: the smallest; spectral_radius, peak_control: the "
                               "largest (each its own variant's)"}
        if robust else None,
        "constraints": {"min_gain_margin": min_gain_margin, "min_phase_margin_deg": min_phase_margin,
                        "u_limit": u_limit or None},
        "method": f"{optimizer}, quadratic penalty with continuation mu = {', '.join(f'{m:g}' for m in Tn.MUS)}, "
                  f"targets backed off by {Tn.BACKOFF:g}; checked exactly",
        "base_objective": finite_or_none(table["start_objective"].iloc[0]),
        "warnings": warnings, "compile_s": res.compile_s, "time_s": wall,
    })
    return report, table
