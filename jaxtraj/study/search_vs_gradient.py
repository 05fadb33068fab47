"""Study ``search_vs_gradient``: the paper's subsection search against the
optax gradient variant, judged by a refined grid, with the paper's numbers.

Section 3 and Figs. 4-5: for its Sec. 5 move the paper reports that its
search lowers the peak acceleration from one split ratio to another (the
values in :mod:`jaxtraj.paper_values`). For the paper's case and a sweep of
other moves (with and without a velocity cap) every method runs from the same
random starts (common random numbers) in one compiled, vmapped call per method
and form; the tables give the best objective, where it lies, the gap to the
grid optimum, evaluations, wall time and the share of starts that end within
``SUCCESS_REL`` of the best known value. The paper's reported values are put
beside ours, with the numbers that show what could explain the difference
(:func:`jaxtraj.study.paper_comparison.comparison`).
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from jaxtraj import batch as BT
from jaxtraj import bounds as B
from jaxtraj import compile_cache
from jaxtraj import grid as Gd
from jaxtraj import objective as O
from jaxtraj import optimize as Opt
from jaxtraj import paper_values as PV
from jaxtraj import plots, profile, status
from jaxtraj import progress as _progress  # `progress` is the runs' bar switch
from jaxtraj.config import Field, axis_values
from jaxtraj.study import paper_comparison as PC
from jaxtraj.study.base import Study, StudyOutput, check_envelope, chunks_read_back, common_schema, register
from jaxtraj.tables import column_units, with_status_names
from jaxtraj.sweep import run as run_sweep

NAME = "search_vs_gradient"
SUCCESS_REL = 1e-3  # "within 0.1 % of the best known value"
#: units of the tables' columns named after the objective (the peak acceleration) or a percentage
_VALUE_UNITS = {"value": "mm/s^2", "start_value": "mm/s^2", "best": "mm/s^2", "grid_optimum": "mm/s^2",
                "gap_to_grid_pct": "%", "worst_gap_to_grid_pct": "%"}

SCHEMA = {
    "seed": Field("int", 0, lo=0, hi=2**31 - 1, doc="root key of the random starts"),
    "instances": {
        "durations": Field("axis", lo=0.0, lo_open=True, doc="x3 values [s]"),
        "distances": Field("axis", doc="y3 values [mm]"),
        "vmax_ratios": Field("axis", lo=1.0, lo_open=True, allow_empty=True,
                             doc="velocity caps as multiples of distance/duration; every move also runs uncapped"),
    },
    "methods": {
        "names": Field("str_list", ("search", "adam", "lbfgs"), choices=Opt.METHODS),
        "forms": Field("str_list", ("symmetric", "knots"), choices=tuple(O.FORMS)),
        "starts": Field("int", 1000, lo=1, hi=2**31 - 1, doc="random starts per move and method"),
        "steps": Field("axis", lo=0.0, hi=1.0, lo_open=True, doc="relative step lengths of the search"),
        "max_sweeps": Field("int", 200, lo=1, hi=100_000),
        "adam_iters": Field("int", 500, lo=1, hi=1_000_000),
        "adam_lr": Field("float", 0.3, lo=0.0, lo_open=True),
        "adam_decay": Field("float", 0.99, lo=0.0, hi=1.0, lo_open=True),
        "lbfgs_iters": Field("int", 100, lo=1, hi=1_000_000),
        "chunk": Field("int", 8192, lo=1, hi=10_000_000),
    },
    "grid": {
        "n": Field("int", 101, lo=5, hi=2001),
        "refine": Field("int", 4, lo=0, hi=10),
    },
    "figures": {
        "landscape_n": Field("int", 161, lo=5, hi=2001),
        "paths": Field("int", 5, lo=1, hi=50, doc="starts drawn on the landscape and convergence plots"),
        "path_len": Field("int", 400, lo=2, hi=100_000),
    },
    "mintime": {
        "amax": Field("float", 200.0, lo=0.0, lo_open=True, doc="acceleration limit for the minimum-time table"),
    },
}


# ------------------------------------------------------------------ kernels


@functools.lru_cache(maxsize=None)
def _kernel(method: str, form_name: str, opts: Opt.Options, velocity: bool):
    """The per-row kernel of one method and form (cached: one compile each)."""
    form = O.FORMS[form_name]

    def kernel(row, fixed):
        prob = O.Problem(row["duration"], row["distance"], row["vmax"], jnp.full_like(row["vmax"], jnp.inf),
                         jnp.zeros_like(row["vmax"]))
        key = jax.random.fold_in(jax.random.PRNGKey(row["seed"]), row["start"])
        u0, _ = Opt.start_point(key, form, prob)
        r = Opt.solve(method, form, prob, u0, opts, velocity=velocity, jerk=False)  # jmax is inf here
        d = Opt.describe(form, r.x, prob)
        st = jnp.where(jnp.isfinite(r.value), d["status"], status.NONFINITE)
        st = jnp.where(r.skipped > 0, jnp.maximum(st, status.NONFINITE), st)
        return {
            "value": r.value,
            "start_value": r.start_value,
            "evaluations": r.evaluations,
            "iterations": r.iterations,
            "converged": r.converged,
            "skipped": r.skipped,
            **{k: d[k] for k in ("split", "shape", "t1", "p1", "t2", "p2", "peak_velocity", "peak_jerk")},
            "peak_acceleration": d["peak_acceleration"],
            "status": st.astype(jnp.int32),
        }

    # named: a repeated or resumed run loads the traced chunks (compile_cache.program) instead of tracing the
    # vmapped solvers again (seconds each); the name holds everything the kernel closes over
    return compile_cache.named(kernel, f"search_vs_gradient.kernel/{method}/{form_name}/{opts!r}/{velocity}")


@functools.lru_cache(maxsize=None)
def _grid_fn(n: int, refine: int, velocity: bool):
    def one(T, D, vmax):
        prob = O.Problem(T, D, vmax, jnp.full_like(vmax, jnp.inf), jnp.zeros_like(vmax))
        g = Gd.optimum(prob, n, refine, velocity=velocity)
        return g.x, g.value

    return jax.jit(jax.vmap(one))


# ------------------------------------------------------------------ pieces


def _instances(cfg) -> pd.DataFrame:
    inst = cfg["instances"]
    rows = [{"instance": "paper", "duration": PV.DURATION, "distance": PV.DISTANCE, "vmax": math.inf,
             "vmax_ratio": math.inf}]
    for T in axis_values(inst["durations"]):
        for D in axis_values(inst["distances"]):
            for ratio in [math.inf, *axis_values(inst["vmax_ratios"])]:
                if T == PV.DURATION and D == PV.DISTANCE and math.isinf(ratio):
                    continue
                vmax = ratio * abs(D) / T
                tag = f"T={T:g} D={D:g}" + ("" if math.isinf(ratio) else f" vmax={ratio:g}D/T")
                rows.append({"instance": tag, "duration": float(T), "distance": float(D), "vmax": float(vmax),
                             "vmax_ratio": float(ratio)})
    df = pd.DataFrame(rows)
    if (df["distance"] == 0).any():
        raise ValueError("instances.distances: 0 is not a move to optimise; every distance must be non-zero")
    return df


def _opts(cfg) -> Opt.Options:
    m = cfg["methods"]
    return Opt.Options(tuple(float(s) for s in axis_values(m["steps"])), m["max_sweeps"], m["adam_iters"],
                       m["adam_lr"], m["adam_decay"], m["lbfgs_iters"])


def _run_methods(cfg, inst: pd.DataFrame, progress: bool):
    m = cfg["methods"]
    opts = _opts(cfg)
    starts = np.arange(m["starts"], dtype=np.int32)
    runs, timings = [], []
    for capped in (False, True):
        group = inst[np.isfinite(inst["vmax"]) == capped]
        if group.empty:
            continue
        rows = {
            "instance_id": np.repeat(group.index.to_numpy(), len(starts)).astype(np.int32),
            "duration": np.repeat(group["duration"].to_numpy(), len(starts)),
            "distance": np.repeat(group["distance"].to_numpy(), len(starts)),
            "vmax": np.repeat(group["vmax"].to_numpy(), len(starts)),
            "start": np.tile(starts, len(group)),
            "seed": np.full(len(group) * len(starts), cfg["seed"], np.int32),
        }
        for form in m["forms"]:
            for method in m["names"]:
                before = chunks_read_back()
                res = run_sweep(_kernel(method, form, opts, capped), rows, chunk=m["chunk"],
                                precision=cfg["precision"], progress=progress, desc=f"{method}/{form}")
                # a resumed sweep's seconds are of the chunks it ran: no rate of every run over them
                share = chunks_read_back() > before
                t = res.table
                t["method"], t["form"] = method, form
                runs.append(t)
                timings.append({
                    "form": form, "method": method, "velocity_cap": capped, "runs": len(t),
                    "compile_s": res.compile_s, "run_s": res.run_s,
                    "runs_per_s": _rate(len(t), res.run_s, share),
                    "evaluations_per_s": _rate(float(t["evaluations"].sum()), res.run_s, share),
                })
    return pd.concat(runs, ignore_index=True), pd.DataFrame(timings)


def _rate(count: float, run_s: float, resumed: bool) -> float:
    """Per second of a sweep's run; NaN where it was resumed (its seconds are of a share of the chunks)."""
    return math.nan if resumed else count / run_s if run_s > 0 else math.inf


def _grid_optima(cfg, inst: pd.DataFrame) -> pd.DataFrame:
    out = inst.copy()
    out["grid_split"], out["grid_shape"], out["grid_value"] = np.nan, np.nan, np.nan
    for capped in (False, True):
        mask = np.isfinite(inst["vmax"]) == capped
        if not mask.any():
            continue
        f = _grid_fn(cfg["grid"]["n"], cfg["grid"]["refine"], capped)
        x, v = f(*(jnp.asarray(inst.loc[mask, c].to_numpy()) for c in ("duration", "distance", "vmax")))
        out.loc[mask, "grid_split"] = np.asarray(x[:, 0])
        out.loc[mask, "grid_shape"] = np.asarray(x[:, 1])
        out.loc[mask, "grid_value"] = np.asarray(v)
    return out


def _summary(runs: pd.DataFrame, grid: pd.DataFrame) -> pd.DataFrame:
    ok = runs[runs["status"] == status.OK]
    best_run = ok.groupby("instance_id")["value"].min()
    best_known = np.minimum(grid["grid_value"], best_run.reindex(grid.index).fillna(np.inf))
    rows = []
    for (iid, form, method), g in runs.groupby(["instance_id", "form", "method"], sort=False):
        good = g[g["status"] == status.OK]
        inst = grid.loc[iid]
        bk = best_known.loc[iid]
        if len(good):
            b = good.loc[good["value"].idxmin()]
            best, bsplit, bshape = float(b["value"]), float(b["split"]), float(b["shape"])
        else:
            best = bsplit = bshape = math.nan
        rows.append({
            "instance": inst["instance"], "duration": inst["duration"], "distance": inst["distance"],
            "vmax": inst["vmax"], "form": form, "method": method, "runs": len(g),
            "flagged": int((g["status"] != status.OK).sum()),
            "best": best, "best_split": bsplit, "best_shape": bshape,
            "grid_optimum": float(inst["grid_value"]),
            "gap_to_grid_pct": 100.0 * (best - inst["grid_value"]) / inst["grid_value"],
            "success_rate": float((good["value"] <= bk * (1 + SUCCESS_REL)).sum() / len(g)),
            "median_evaluations": float(g["evaluations"].median()),
            "p95_evaluations": float(g["evaluations"].quantile(0.95)),
            "converged_share": float(g["converged"].mean()),
            "worse_than_start": int((g["value"] > g["start_value"]).sum()),
        })
    return pd.DataFrame(rows)


def _method_table(summary: pd.DataFrame) -> pd.DataFrame:
    """Over all moves: per form and method."""
    rows = []
    for (form, method), g in summary.groupby(["form", "method"], sort=False):
        rows.append({
            "form": form, "method": method, "moves": len(g),
            "mean_success_rate": g["success_rate"].mean(), "min_success_rate": g["success_rate"].min(),
            "worst_gap_to_grid_pct": g["gap_to_grid_pct"].max(),
            "median_evaluations": g["median_evaluations"].median(),
            "p95_evaluations": g["p95_evaluations"].max(),
            "flagged": int(g["flagged"].sum()), "worse_than_start": int(g["worse_than_start"].sum()),
        })
    return pd.DataFrame(rows)


def _bounds_table(cfg, opt, mt):
    T, D = PV.DURATION, PV.DISTANCE
    w, s, a_opt = opt
    pk = profile.peaks(profile.three_stage_split(T, D, w, s))
    j_opt = float(pk.jerk)
    amax = cfg["mintime"]["amax"]
    rows = [
        {"comparison": f"same move and time ({D:g} mm in {T:g} s): least peak acceleration [mm/s^2]",
         "unit": "mm/s^2", "three_stage": a_opt, "scurve_same_peak_jerk": B.scurve_peak_acceleration(D, T, j_opt),
         "bang_bang": 4 * abs(D) / T**2},
        {"comparison": f"same acceleration limit ({amax:g} mm/s^2): shortest duration [s]",
         "unit": "s", "three_stage": mt.duration, "scurve_same_peak_jerk": B.scurve_duration(D, amax, mt.peak_jerk),
         "bang_bang": B.bang_bang_duration(D, amax)},
    ]
    df = pd.DataFrame(rows)
    df["three_stage_over_bang_bang"] = df["three_stage"] / df["bang_bang"]
    df["three_stage_over_scurve"] = df["three_stage"] / df["scurve_same_peak_jerk"]
    notes = [
        f"Three-stage: the optimum of the family (split {w:.3g}, shape {s:.4f}; peak jerk {j_opt:.4g} mm/s^3 in the "
        f"first row, {mt.peak_jerk:.4g} mm/s^3 in the second, where split {mt.split:.3g}, shape {mt.shape:.4f}).",
        "S-curve: the time-optimal seven-segment jerk-limited move with the jerk limit set to the three-stage "
        "optimum's peak jerk (closed form, checked against the ruckig package in the tests).",
        "Bang-bang: full acceleration then full deceleration, the bound for any move with that acceleration limit.",
    ]
    return df, notes


# ------------------------------------------------------------------ figures


def _paths(cfg, prob, forms=("symmetric",)):
    """Paths of a few starts on the paper's case, per method (symmetric form)."""
    m = cfg["methods"]
    opts = _opts(cfg)
    n = cfg["figures"]["paths"]
    L = cfg["figures"]["path_len"]
    key = jax.random.PRNGKey(cfg["seed"])
    out = {}
    for method in m["names"]:
        form = O.SYMMETRIC

        def one(k):
            u0, _ = Opt.start_point(jax.random.fold_in(key, k), form, prob)
            return Opt.solve(method, form, prob, u0, opts, path_len=L)

        r = jax.jit(jax.vmap(one))(jnp.arange(n))
        out[method] = jax.device_get(r)
    return out


def run(cfg: dict, progress: bool = True) -> StudyOutput:
    out = StudyOutput()
    # the bounds table's shortest move first: an amax whose move the grid finds just outside the validity
    # envelope (at its edges, past the closed form's check) fails here, not after every method has run
    mt = B.min_duration(PV.DISTANCE, cfg["mintime"]["amax"])
    t0 = time.perf_counter()
    inst = _instances(cfg)
    grid = _grid_optima(cfg, inst)
    t_grid = time.perf_counter() - t0
    runs, timings = _run_methods(cfg, inst, progress)
    summary = _summary(runs, grid)

    out.tables["by_move"] = (summary, [
        f"{cfg['methods']['starts']} random starts per move, form and method (the same starts for every method). "
        f"success_rate: share of starts ending within {100 * SUCCESS_REL:g} % of the best known value (the grid "
        "optimum or a better run). gap_to_grid_pct: best run against the grid optimum (negative: better than the grid).",
        "form 'symmetric' searches (split, shape); 'knots' the paper's (x1, y1, x2, y2). Evaluations: objective "
        "evaluations (value-and-gradient for adam and lbfgs). flagged: runs with status != 0 (an infeasible or "
        "non-finite end, or a non-finite gradient step skipped on the way: RELIABILITY case 27), left out of best "
        "and success. worse_than_start counts runs that ended above their start (always 0 by construction).",
    ], column_units(summary, units=_VALUE_UNITS))
    out.tables["by_method"] = (_method_table(summary), ["Aggregated over all moves of `by_move`."],
                               _VALUE_UNITS)
    out.tables["timings"] = (timings, [
        "Wall time of one compiled, vmapped call over all moves of a group (capped or uncapped) and all starts; "
        f"compile time apart. The grid optima of all moves took {t_grid:.2f} s. Machine and devices in manifest.json."
        + (" A rate is NaN where the sweep was resumed: its seconds are of the chunks it ran, not of every run."
           if timings["runs_per_s"].isna().any() else "")],
        {"compile_s": "s", "run_s": "s", "runs_per_s": "1/s", "evaluations_per_s": "1/s"})
    paper_runs = runs[runs["instance_id"] == 0].drop(columns=["seed"])
    out.tables["paper_case_runs"] = (with_status_names(paper_runs), ["Every run on the paper's case."],
                                     column_units(paper_runs, units=_VALUE_UNITS))

    case_best = summary[summary["instance"] == "paper"]
    methods = {f"{r['method']}/{r['form']}": float(r["best"]) for _, r in case_best.iterrows()}
    paper_df, paper_notes, vals = PC.comparison(grid.loc[0], PC.TOLERANCE, methods)
    out.tables["paper_comparison"] = (paper_df, paper_notes, PC.COLUMN_UNITS)
    bounds_df, bounds_notes = _bounds_table(cfg, vals["opt"], mt)
    out.tables["bounds"] = (bounds_df, bounds_notes)

    prob = O.make_problem(PV.DURATION, PV.DISTANCE)
    with _progress.step("computing the landscape and the optimisers' paths for the figures"):
        ws, ss, V = jax.jit(Gd.landscape, static_argnums=(1,))(prob, cfg["figures"]["landscape_n"])
        paths = _paths(cfg, prob)
    opt_w, opt_s, opt_v = vals["opt"]
    out.figures["landscape"] = plots.landscape(
        np.asarray(ws), np.asarray(ss), np.asarray(V),
        {m: (r.path_x, r.path_len) for m, r in paths.items()},
        marks=[("grid optimum", opt_w, opt_s, "w*"),
               (f"paper w = {PV.SPLIT:g}", PV.SPLIT, profile.DEFAULT_SHAPE, "rx"),
               (f"paper w = {PV.OPTIMISED_SPLIT:g}", PV.OPTIMISED_SPLIT, profile.DEFAULT_SHAPE, "r+")],
        title=f"Peak acceleration [mm/s$^2$], x3 = {PV.DURATION:g} s, y3 = {PV.DISTANCE:g} mm",
    )
    out.figures["convergence"] = plots.convergence({m: (r.path_value, r.path_evals, r.path_len) for m, r in paths.items()},
                                                   best=opt_v)
    t = np.linspace(0, PV.DURATION, 801)
    curves = {}
    ev = jax.jit(profile.evaluate)
    for label, w, s in ((f"w = {PV.SPLIT:g} (paper Fig. 4)", PV.SPLIT, profile.DEFAULT_SHAPE),
                        (f"w = {PV.OPTIMISED_SPLIT:g} (paper Fig. 5)", PV.OPTIMISED_SPLIT, profile.DEFAULT_SHAPE),
                        (f"optimum w = {opt_w:.3g}, shape {opt_s:.3f}", opt_w, opt_s)):
        smp = ev(profile.three_stage_split(PV.DURATION, PV.DISTANCE, w, s), t)
        curves[label] = (np.asarray(smp.position), np.asarray(smp.velocity), np.asarray(smp.acceleration))
    out.figures["fig4_fig5_optimum"] = plots.profile_curves(t, curves, title="Paper Figs. 4 and 5, and the optimum")

    out.timings = {"grid": round(t_grid, 4), "compile": round(float(timings["compile_s"].sum()), 4),
                   "run": round(float(timings["run_s"].sum()), 4)}
    out.counts = {"moves": int(len(inst)), "runs": int(len(runs)), "flagged": int((runs["status"] != 0).sum())}
    bm = _method_table(summary)
    out.summary = [f"{len(inst)} moves x {cfg['methods']['starts']} starts x {len(bm)} (form, method): "
                   f"{len(runs)} runs, {out.counts['flagged']} flagged"]
    for _, r in bm.iterrows():
        out.summary.append(f"  {r['form']:9s} {r['method']:6s} success {100 * r['mean_success_rate']:5.1f} % "
                           f"(min {100 * r['min_success_rate']:5.1f} %), worst gap {r['worst_gap_to_grid_pct']:.3g} %, "
                           f"median evaluations {r['median_evaluations']:.0f}")
    out.summary.append(f"paper case optimum {opt_v:.2f} mm/s^2 at w = {opt_w:.3g}, shape {opt_s:.4f} "
                       f"(paper: {PV.OPTIMISED_PEAK_ACCELERATION:g} at {PV.OPTIMISED_SPLIT:g}; w = {PV.SPLIT:g} "
                       f"gives {vals['a0']:.2f}, paper {PV.PEAK_ACCELERATION:g})")
    return out


def check(cfg: dict, source: str) -> None:
    """Checks that need more than one key, before anything compiles."""
    from jaxtraj.config import ConfigError
    from jaxtraj.search import check_steps

    try:
        check_steps(axis_values(cfg["methods"]["steps"]), cfg["precision"])
    except ValueError as exc:
        raise ConfigError(f"{source}: methods.{exc}") from None
    T, D = np.meshgrid(axis_values(cfg["instances"]["durations"]), axis_values(cfg["instances"]["distances"]))
    check_envelope(T, D, source, ("instances.durations", "instances.distances"))
    if np.any(axis_values(cfg["instances"]["distances"]) == 0):
        raise ConfigError(f"{source}: instances.distances = 0: must be non-zero (a zero move has nothing to optimise)")
    # every method's runs in one table, within the memory budget: the kernel's
    # 16 outputs (value, counts, split, shape, knots, peaks, status) per start
    m, inst = cfg["methods"], cfg["instances"]
    n_inst = 1 + len(inst["durations"]) * len(inst["distances"]) * (1 + len(inst["vmax_ratios"]))
    BT.check_size(n_inst * m["starts"] * len(m["names"]) * len(m["forms"]), 6, 16,
                  f"{source}: instances x methods.starts")
    # the shortest move within mintime.amax (the bounds table, after every method has run) inside the validity
    # envelope: uncapped, the family's least peak is 144/25 |y3|/x3^2, so its duration is a closed form (the
    # run had stopped at its end on the grid's envelope error, naming a duration and no key of this file)
    amax = cfg["mintime"]["amax"]
    shortest = math.sqrt(PC.OPT_FACTOR * abs(PV.DISTANCE) / amax)
    try:
        profile.check_move(shortest, PV.DISTANCE)
    except ValueError as exc:
        took = f"{shortest!r} s" if math.isfinite(shortest) else "longer than any float"
        raise ConfigError(f"{source}: mintime.amax = {float(amax)!r}: the shortest move of {PV.DISTANCE:g} mm within "
                          f"it ({took}) would lie outside the validity envelope ({exc})") from None
    # the smallest cap the family meets is a fixed multiple of distance/duration
    ratios = axis_values(cfg["instances"]["vmax_ratios"])
    ratio = _smallest_vmax_ratio() if len(ratios) else 0.0
    for r in ratios:
        if r < ratio:
            raise ConfigError(f"{source}: instances.vmax_ratios = {float(r)!r}: the velocity cap cannot be met; the "
                              f"smallest feasible ratio to distance/duration is {ratio:.6g}")


@functools.lru_cache(maxsize=None)
def _smallest_vmax_ratio() -> float:
    prob = O.make_problem(1.0, 1.0, dtype=jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    g = jax.jit(lambda p: Gd.optimum(p, 61, 3, fn=lambda x: profile.peaks(O.SYMMETRIC.profile(x, p)).velocity))(prob)
    return float(g.value)


STUDY = register(Study(NAME, "subsection search vs optax gradient vs grid, and the paper's optimised value (Sec. 3, Figs. 4-5)",
              {**common_schema(NAME), **SCHEMA}, run, check))
