"""Study ``search_vs_gradient``: the paper's subsection search against the
optax gradient variant, judged by a refined grid, with the paper's numbers.

Section 3 and Figs. 4-5: for x3 = 2 s and y3 = 120 mm the paper reports that
its search lowers the peak acceleration from 270 mm/s^2 (w = 0.21) to
200 mm/s^2 (w = 0.305). For the paper's case and a sweep of other moves (with
and without a velocity cap) every method runs from the same random starts
(common random numbers) in one compiled, vmapped call per method and form;
the tables give the best objective, where it lies, the gap to the grid
optimum, evaluations, wall time and the share of starts that end within
0.1 % of the best known value. The paper's reported values are put beside
ours, with the numbers that show what could explain the difference.
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from jaxtraj import bounds as B
from jaxtraj import grid as Gd
from jaxtraj import objective as O
from jaxtraj import optimize as Opt
from jaxtraj import plots, profile, status
from jaxtraj.config import Field, axis_values
from jaxtraj.study.base import Study, StudyOutput, register, common_schema
from jaxtraj.sweep import run as run_sweep

NAME = "search_vs_gradient"
SUCCESS_REL = 1e-3  # "within 0.1 % of the best known value"

SCHEMA = {
    "seed": Field("int", 0, lo=0, hi=2**31 - 1, doc="root key of the random starts"),
    "paper": {
        "duration": Field("float", 2.0, lo=0.0, lo_open=True),
        "distance": Field("float", 120.0),
        "split": Field("float", 0.21, lo=0.0, hi=0.5, lo_open=True),
        "peak_acceleration": Field("float", 270.0, lo=0.0),
        "optimised_split": Field("float", 0.305, lo=0.0, hi=0.5, lo_open=True),
        "optimised_peak_acceleration": Field("float", 200.0, lo=0.0),
    },
    "instances": {
        "durations": Field("axis", lo=0.0, lo_open=True, doc="x3 values [s]"),
        "distances": Field("axis", doc="y3 values [mm]"),
        "vmax_ratios": Field("axis", lo=1.0, lo_open=True, allow_empty=True,
                             doc="velocity caps as multiples of distance/duration; every move also runs uncapped"),
    },
    "methods": {
        "names": Field("str_list", ("search", "adam", "lbfgs"), choices=Opt.METHODS),
        "forms": Field("str_list", ("symmetric", "knots"), choices=tuple(O.FORMS)),
        "starts": Field("int", 1000, lo=1, hi=10_000_000, doc="random starts per move and method"),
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

    return kernel


@functools.lru_cache(maxsize=None)
def _grid_fn(n: int, refine: int, velocity: bool):
    def one(T, D, vmax):
        prob = O.Problem(T, D, vmax, jnp.full_like(vmax, jnp.inf), jnp.zeros_like(vmax))
        g = Gd.optimum(prob, n, refine, velocity=velocity)
        return g.x, g.value

    return jax.jit(jax.vmap(one))


# ------------------------------------------------------------------ pieces


def _instances(cfg) -> pd.DataFrame:
    pp, inst = cfg["paper"], cfg["instances"]
    rows = [{"instance": "paper", "duration": pp["duration"], "distance": pp["distance"], "vmax": math.inf,
             "vmax_ratio": math.inf}]
    for T in axis_values(inst["durations"]):
        for D in axis_values(inst["distances"]):
            for ratio in [math.inf, *axis_values(inst["vmax_ratios"])]:
                if T == pp["duration"] and D == pp["distance"] and math.isinf(ratio):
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
                res = run_sweep(_kernel(method, form, opts, capped), rows, chunk=m["chunk"],
                                precision=cfg["precision"], progress=progress, desc=f"{method}/{form}")
                t = res.table
                t["method"], t["form"] = method, form
                runs.append(t)
                timings.append({
                    "form": form, "method": method, "velocity_cap": capped, "runs": len(t),
                    "compile_s": res.compile_s, "run_s": res.run_s,
                    "runs_per_s": len(t) / res.run_s if res.run_s > 0 else math.inf,
                    "evaluations_per_s": float(t["evaluations"].sum()) / res.run_s if res.run_s > 0 else math.inf,
                })
    return pd.concat(runs, ignore_index=True), pd.DataFrame(timings)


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


# ------------------------------------------------------------------ the paper's numbers


@functools.lru_cache(maxsize=None)
def _constrained_grid(velocity: bool):
    return jax.jit(lambda prob: Gd.optimum(prob, 101, 4, velocity=velocity))


def _best_at(T, D, vmax=None, min_cruise=None):
    prob = O.make_problem(T, D, vmax=vmax, min_cruise=min_cruise)
    g = _constrained_grid(vmax is not None)(prob)
    return float(g.value), float(g.x[0]), float(g.x[1])


def _paper_table(cfg, grid_row):
    pp = cfg["paper"]
    T, D = pp["duration"], pp["distance"]
    a_paper0, a_paper1 = pp["peak_acceleration"], pp["optimised_peak_acceleration"]
    w0, w1 = pp["split"], pp["optimised_split"]
    pk = jax.jit(lambda w, s: profile.peak_acceleration(profile.three_stage_split(T, D, w, s, check=False)))
    a0 = float(pk(w0, 0.5))
    a1 = float(pk(w1, 0.5))
    # best ramp shape at the paper's optimised split: fix it by a minimum cruise
    c1 = (1 - 2 * w1) * T
    a1_best, _, s1_best = _best_at(T, D, min_cruise=c1)
    opt_v, opt_w, opt_s = float(grid_row["grid_value"]), float(grid_row["grid_split"]), float(grid_row["grid_shape"])
    # split ratio at which the symmetric ramp reaches the paper's value: 1.5 D / (T^2 w (1 - w)) = a
    k = 1.5 * abs(D) / (T**2 * a_paper1)
    w_sym = 0.5 * (1 - math.sqrt(1 - 4 * k)) if k <= 0.25 else math.nan
    # ... and with the best ramp shape (bisection on the split cap)
    lo, hi = 0.02, 0.5
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if _best_at(T, D, min_cruise=(1 - 2 * mid) * T)[0] > a_paper1:
            lo = mid
        else:
            hi = mid
    w_best = hi
    # velocity cap at the paper's optimised profile, and the cap whose optimum is the paper's value
    v1 = abs(D) / (T * (1 - w1))
    a_cap, w_cap, s_cap = _best_at(T, D, vmax=v1)
    lo, hi = abs(D) / T * 1.02, 2.0 * abs(D) / T
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if _best_at(T, D, vmax=mid)[0] > a_paper1:
            lo = mid
        else:
            hi = mid
    v_200, w_200, s_200 = hi, *_best_at(T, D, vmax=hi)[1:]

    def row(q, split, shape, paper, ours, note, unit="mm/s^2"):
        diff = 100 * (ours - paper) / paper if unit == "mm/s^2" and paper else math.nan
        return {"quantity": q, "unit": unit, "split": split, "shape": shape, "paper": paper, "jaxtraj": ours,
                "difference_pct": diff, "note": note}

    nan = math.nan
    rows = [
        row("peak acceleration before optimisation", w0, 0.5, a_paper0, a0, "symmetric ramp; reproduced"),
        row("peak acceleration after optimisation", w1, 0.5, a_paper1, a1, "symmetric ramp at the paper's split"),
        row("best peak acceleration at the paper's optimised split", w1, s1_best, a_paper1, a1_best,
            "ramp shape optimised, split held at the paper's value: still above the paper's value"),
        row("optimum of the three-stage family", opt_w, opt_s, a_paper1, opt_v,
            "grid optimum (search and gradient agree); at split 0.5 the cruise vanishes"),
        row("reduction from the w = 0.21 profile [%]", opt_w, opt_s, 100 * (1 - a_paper1 / a_paper0),
            100 * (1 - opt_v / a0), "paper: 270 -> 200; jaxtraj: 271.25 -> the optimum", unit="%"),
        row("split at which the symmetric ramp gives the paper's value", w_sym, 0.5, w1, w_sym,
            "solves 1.5 y3 / (x3^2 w (1 - w)) = 200", unit="split"),
        row("split at which the best ramp shape gives the paper's value", w_best, nan, w1, w_best,
            "split capped, shape free", unit="split"),
        row("optimum with the cruise held >= (1 - 2 x 0.305) x3", w1, s1_best, a_paper1, a1_best,
            f"a minimum cruise of {c1:.3g} s makes w = {w1:g} the optimal split, at this value"),
        row(f"optimum with vmax = cruise velocity at w = {w1:g} ({v1:.4g} mm/s)", w_cap, s_cap, a_paper1, a_cap,
            "a velocity cap moves the optimum to this split, not to 0.305"),
        row(f"velocity cap whose optimum is the paper's value: vmax = {v_200:.4g} mm/s", w_200, s_200, w1, w_200,
            "the split of that optimum (compare with the paper's 0.305)", unit="split"),
    ]
    notes = [
        f"Move: x3 = {T:g} s, y3 = {D:g} mm. 'split' is w = x1/x3, 'shape' sigma sets y1 = sigma v x1 "
        "(0.5 = symmetric ramp).",
        f"The paper's first value is reproduced ({a0:.2f} vs 270 mm/s^2). Its optimised value is not: at w = "
        f"{w1:g} no ramp shape gets below {a1_best:.2f} mm/s^2, and the family's optimum is {opt_v:.2f} mm/s^2 at "
        f"w = {opt_w:.3g} (shape {opt_s:.4f}; numerically 144/25 y3/x3^2 at shape 6/11), a {100 * (1 - opt_v / a0):.1f} % "
        "reduction, not 26 %.",
        f"Nothing in the paper's stated setting makes w = {w1:g} optimal with 200 mm/s^2: a minimum cruise of "
        f"{c1:.3g} s makes w = {w1:g} optimal but at {a1_best:.2f} mm/s^2; a velocity cap of {v_200:.4g} mm/s gives an "
        f"optimum of 200 mm/s^2 but at w = {w_200:.3g}. The paper's numbers fit the symmetric ramp at w near "
        f"{w_sym:.3f} (or {w_best:.3f} with the best shape) better than at 0.305; perhaps its w is defined "
        "differently, or its 200 is rounded from a coarse search. We do not tune anything to reach it.",
    ]
    return pd.DataFrame(rows), notes, {"a0": a0, "a1": a1, "opt": (opt_w, opt_s, opt_v)}


def _bounds_table(cfg, opt):
    pp = cfg["paper"]
    T, D = pp["duration"], pp["distance"]
    w, s, a_opt = opt
    pk = profile.peaks(profile.three_stage_split(T, D, w, s))
    j_opt = float(pk.jerk)
    amax = cfg["mintime"]["amax"]
    mt = B.min_duration(D, amax)
    rows = [
        {"comparison": f"same move and time ({D:g} mm in {T:g} s): least peak acceleration [mm/s^2]",
         "three_stage": a_opt, "scurve_same_peak_jerk": B.scurve_peak_acceleration(D, T, j_opt),
         "bang_bang": 4 * abs(D) / T**2},
        {"comparison": f"same acceleration limit ({amax:g} mm/s^2): shortest duration [s]",
         "three_stage": mt.duration, "scurve_same_peak_jerk": B.scurve_duration(D, amax, mt.peak_jerk),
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
    ])
    out.tables["by_method"] = (_method_table(summary), ["Aggregated over all moves of `by_move`."])
    out.tables["timings"] = (timings, [
        "Wall time of one compiled, vmapped call over all moves of a group (capped or uncapped) and all starts; "
        f"compile time apart. The grid optima of all moves took {t_grid:.2f} s. Machine and devices in manifest.json."])
    paper_runs = runs[runs["instance_id"] == 0]
    out.tables["paper_case_runs"] = (paper_runs.drop(columns=["seed"]), ["Every run on the paper's case."])

    paper_df, paper_notes, vals = _paper_table(cfg, grid.loc[0])
    out.tables["paper_comparison"] = (paper_df, paper_notes)
    bounds_df, bounds_notes = _bounds_table(cfg, vals["opt"])
    out.tables["bounds"] = (bounds_df, bounds_notes)

    pp = cfg["paper"]
    prob = O.make_problem(pp["duration"], pp["distance"])
    ws, ss, V = jax.jit(Gd.landscape, static_argnums=(1,))(prob, cfg["figures"]["landscape_n"])
    paths = _paths(cfg, prob)
    opt_w, opt_s, opt_v = vals["opt"]
    out.figures["landscape"] = plots.landscape(
        np.asarray(ws), np.asarray(ss), np.asarray(V),
        {m: (r.path_x, r.path_len) for m, r in paths.items()},
        marks=[("grid optimum", opt_w, opt_s, "w*"), (f"paper w = {pp['split']:g}", pp["split"], 0.5, "rx"),
               (f"paper w = {pp['optimised_split']:g}", pp["optimised_split"], 0.5, "r+")],
        title=f"Peak acceleration [mm/s$^2$], x3 = {pp['duration']:g} s, y3 = {pp['distance']:g} mm",
    )
    out.figures["convergence"] = plots.convergence({m: (r.path_value, r.path_evals, r.path_len) for m, r in paths.items()},
                                                   best=opt_v)
    t = np.linspace(0, pp["duration"], 801)
    curves = {}
    ev = jax.jit(profile.evaluate)
    for label, w, s in ((f"w = {pp['split']:g} (paper Fig. 4)", pp["split"], 0.5),
                        (f"w = {pp['optimised_split']:g} (paper Fig. 5)", pp["optimised_split"], 0.5),
                        (f"optimum w = {opt_w:.3g}, shape {opt_s:.3f}", opt_w, opt_s)):
        smp = ev(profile.three_stage_split(pp["duration"], pp["distance"], w, s), t)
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
                       f"(paper: 200 at 0.305; w = 0.21 gives {vals['a0']:.2f}, paper 270)")
    return out


def check(cfg: dict, source: str) -> None:
    """Checks that need more than one key, before anything compiles."""
    from jaxtraj.config import ConfigError
    from jaxtraj.search import check_steps

    try:
        check_steps(axis_values(cfg["methods"]["steps"]))
    except ValueError as exc:
        raise ConfigError(f"{source}: methods.{exc}") from None
    if np.any(axis_values(cfg["instances"]["distances"]) == 0) or cfg["paper"]["distance"] == 0:
        raise ConfigError(f"{source}: instances.distances = 0: must be non-zero (a zero move has nothing to optimise)")
    # the smallest cap the family meets is a fixed multiple of distance/duration
    ratios = axis_values(cfg["instances"]["vmax_ratios"])
    ratio = _smallest_vmax_ratio() if len(ratios) else 0.0
    for r in ratios:
        if r < ratio:
            raise ConfigError(f"{source}: instances.vmax_ratios = {r:g}: the velocity cap cannot be met; the smallest "
                              f"feasible ratio to distance/duration is {ratio:.6g}")


@functools.lru_cache(maxsize=None)
def _smallest_vmax_ratio() -> float:
    prob = O.make_problem(1.0, 1.0, dtype=jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    g = jax.jit(lambda p: Gd.optimum(p, 61, 3, fn=lambda x: profile.peaks(O.SYMMETRIC.profile(x, p)).velocity))(prob)
    return float(g.value)


STUDY = register(Study(NAME, "subsection search vs optax gradient vs grid, and the paper's optimised value (Sec. 3, Figs. 4-5)",
              {**common_schema(NAME), **SCHEMA}, run, check))
