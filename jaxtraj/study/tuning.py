"""Study kind ``tuning``: gradient tuning through the closed loop against the
grid (beyond the paper, whose PID of Sec. 4.2 is tuned by hand).

For each case, the same objective (the mean RMS tracking error over the
training seeds) and the same constraints (gain margin, phase margin, the
loop stable by its poles) are minimised twice:

* by :func:`jaxtraj.answers.tune` (:mod:`jaxtraj.tune`: L-BFGS or Adam from
  several starts through the loop's gradient, a penalty with continuation,
  checked exactly);
* by a grid of gains (``[grid]``, the ``pid_gains`` study's box): every point
  evaluated exactly, the best that meets the constraints kept.

Both are then judged on the held-out seeds (never used by either; a case that
draws no noise holds none out, its held-out objective empty) and over the
robust plant variants (``[robust]``, the inertia at 0.7, 1 and 1.3 times
nominal): the worst objective and the worst margins over them (the gain
margin nearest 1 on a log scale, ``robust_worst_gain_margin``; the smallest
phase margin).

Cases: ``encoder`` (the PID fed the encoder), ``ekf`` (fed the EKF's estimate,
whose lag the tuning has to respect; ``q`` tuned too) and ``joint`` (the plan's
split tuned with the gains). For the joint case the gains are also tuned at
each split of ``[pareto]``: the plan's peak acceleration against the tuned
tracking error, the trade-off the joint optimum picks from.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pandas as pd

from jaxtraj import answers
from jaxtraj import batch as BT
from jaxtraj import build as B
from jaxtraj import plots, profile
from jaxtraj import progress as _progress  # `progress` is the runs' bar switch
from jaxtraj import specs as S
from jaxtraj import sweep as _sweep
from jaxtraj import tune as Tn
from jaxtraj.config import Axis, ConfigError, Field, axis_values
from jaxtraj.study.base import Study, StudyOutput, common_schema, each_value, register
from jaxtraj.tables import column_units, with_status_names

NAME = "tuning"
CASES = ("encoder", "ekf", "joint")
#: the objective is the mean RMS tracking error (mm) in every table; x.NAME is a tuned spec field in its
#: own unit, u.NAME its unit-cube coordinate (no unit)
_UNITS = {"objective": "mm", "holdout_objective": "mm", "start_objective": "mm", "robust_worst_objective": "mm",
          "wall_s": "s"}
_TUNED = {f"x.{n}": p.field for n, p in Tn.PARAMS.items()}

SCHEMA = {
    "move": {
        "duration": Field("float", 2.0, lo=0.0, lo_open=True, unit="s"),
        "distance": Field("float", 120.0, unit="mm"),
        "split": Field("float", 0.21, lo=0.0, hi=0.5, lo_open=True, doc="the plan tracked (the joint case's start)"),
    },
    "loop": {"dt": Field("float", 1e-3, lo=0.0, lo_open=True, unit="s"),
             "settle": Field("float", 0.5, lo=0.0, unit="s")},
    "constraints": {"min_gain_margin": Field("float", 2.0, lo=1.0, lo_open=True, doc="a factor"),
                    "min_phase_margin": Field("float", 30.0, lo=0.0, hi=180.0, hi_open=True, unit="deg")},
    "tune": {"optimizer": Field("str", "lbfgs", choices=("lbfgs", "adam")),
             "starts": Field("int", 8, lo=1, hi=2**31 - 1), "iters": Field("int", 40, lo=1, hi=100_000,
                                                                        doc="iterations per penalty round"),
             "seeds": Field("int", 8, lo=1, hi=2**31 - 1, doc="training seeds"),
             "holdout": Field("int", 32, lo=1, hi=2**31 - 1, doc="held-out seeds"),
             "start_seed": Field("int", 0, lo=0, hi=2**31 - 1), "path_len": Field("int", 40, lo=1, hi=10_000)},
    "grid": {"kp": Field("axis", lo=0.0, lo_open=True), "ki": Field("axis", lo=0.0, lo_open=True),
             "kd": Field("axis", lo=0.0), "chunk": Field("int", 512, lo=1, hi=10_000_000)},
    "robust": {"inertia_scale": Field("axis", lo=0.0, lo_open=True, distinct=True)},
    # the joint case's table alone: a file without that case needs none (it had been required of every file)
    "pareto": {"splits": Field("axis", Axis(values=()), lo=0.0, hi=0.5, lo_open=True, allow_empty=True,
                               doc="splits the joint case's Pareto table tunes at")},
    "cases": Field("str_list", CASES, choices=CASES),
}


def _specs(cfg, case: str, split: float | None = None) -> S.Specs:
    mv, lp = cfg["move"], cfg["loop"]
    raw = {"move": {"duration": mv["duration"], "distance": mv["distance"], "split": mv["split"] if split is None
                    else split}, "loop": {"dt": lp["dt"], "settle": lp["settle"]}}
    if case == "ekf":
        raw["sensor"] = {"feedback": "ekf"}
    return S.parse(raw, checks=False)


def _names(case: str) -> tuple:
    return {"encoder": ("kp", "ki", "kd"), "ekf": ("kp", "ki", "kd", "q"), "joint": ("kp", "ki", "kd", "split")}[case]


#: the training and held-out seed counts as this file names them (in a refusal of their memory)
_COUNT_KEYS = ("tune.seeds", "tune.holdout")


def _tune(cfg, case, progress):
    t, c = cfg["tune"], cfg["constraints"]
    return answers.tune(_specs(cfg, case), _names(case), "rms_error", c["min_gain_margin"], c["min_phase_margin"],
                        0.0, t["seeds"], t["holdout"], None, "worst", t["optimizer"], t["starts"], t["iters"],
                        t["start_seed"], path_len=t["path_len"], progress=progress, count_flags=_COUNT_KEYS)


def _tuning(cfg, case, seeds, robust=()):
    """The :class:`jaxtraj.tune.Tuning` the grid and the judges evaluate (the gains only)."""
    c = cfg["constraints"]
    specs = _specs(cfg, case)
    return Tn.Tuning(B.static_of(specs), ("kp", "ki", "kd"), "rms_error", c["min_gain_margin"], c["min_phase_margin"],
                     robust_field="plant.inertia_scale" if robust else "", robust_values=tuple(robust),
                     train=seeds), specs


def _seeds(cfg, specs):
    """Training and held-out seeds as the tuner takes them (a noiseless loop: its one run, nothing held out)."""
    return Tn.seed_split(B.static_of(specs), specs.seeds.first, cfg["tune"]["seeds"], cfg["tune"]["holdout"])


def _points(cfg, case, rows: dict, seeds, robust=(), extra_fixed=None, progress=False):
    tun, specs = _tuning(cfg, case, seeds, robust)
    fixed = {**B.values_of(specs), **(extra_fixed or {})}
    return _sweep.run(Tn.point_kernel(tun, seeds), rows, fixed, chunk=cfg["grid"]["chunk"], progress=progress,
                      desc=f"{case} grid").table


def _grid(cfg, case, progress):
    g = cfg["grid"]
    kp, ki, kd = (axis_values(g[k]) for k in ("kp", "ki", "kd"))
    P, I, D = np.meshgrid(kp, ki, kd, indexing="ij")
    rows = {"x.kp": P.ravel(), "x.ki": I.ravel(), "x.kd": D.ravel()}
    train, _ = _seeds(cfg, _specs(cfg, case))
    t0 = time.perf_counter()
    t = _points(cfg, case, rows, train, progress=progress)
    wall = time.perf_counter() - t0
    t.insert(0, "kd", rows["x.kd"])
    t.insert(0, "ki", rows["x.ki"])
    t.insert(0, "kp", rows["x.kp"])
    t = t.drop(columns=[c for c in t.columns if c.startswith("x.")])
    return t, wall, (kp, ki, kd)


def _judge(cfg, case, gains: list, extra=None):
    """Held-out objective (NaN where nothing is held out: a noiseless loop, whose every seed is the training
    run, as ``tune`` reports it) and robustness (worst over the inertias) of gain sets."""
    specs = _specs(cfg, case)
    train, hold = _seeds(cfg, specs)
    rows = {f"x.{n}": np.array([g[i] for g in gains]) for i, n in enumerate(("kp", "ki", "kd"))}
    if extra:
        rows.update({k: np.array(v) for k, v in extra.items()})
    h = _points(cfg, case, rows, hold)["objective"].to_numpy(float) if hold else np.full(len(gains), np.nan)
    r = _points(cfg, case, rows, train, robust=tuple(axis_values(cfg["robust"]["inertia_scale"])))
    return h, r


def _tuned_fields(case, rep) -> tuple:
    """``(gains, extra)`` of a case's tuned loop as the judges evaluate it: the gains, and every other
    field the case tunes (the EKF case's ``filter.q``, the joint case's ``move.split``) as row values
    (the EKF case had been judged at the default q, its tuned gains with another filter)."""
    extra = {Tn.PARAMS[n].field: [rep[n]] for n in _names(case) if n not in ("kp", "ki", "kd")}
    return (rep["kp"], rep["ki"], rep["kd"]), extra or None


def _held_out(rec) -> str:
    h = rec["holdout_objective"]
    return "nothing held out: no noise" if np.isnan(h) else f"held out {h:.4g}"


def _curves(table: pd.DataFrame, n_rounds: int, path_len: int) -> list:
    """Per start: cumulative evaluations and the objective of the best feasible iterate so far."""
    out = []
    for _, r in table.iterrows():
        ev, val = [], []
        for k in range(n_rounds):
            for j in range(path_len):
                e = r.get(f"path.{k}.{j}.evals", -1)
                if e is None or e < 0:
                    continue
                ev.append(float(e))
                rank = float(r[f"path.{k}.{j}.rank"])
                val.append(math.exp(rank) if rank < 1e3 else math.nan)  # feasible iterates rank by log(objective)
        ev, val = np.array(ev), np.array(val)
        order = np.argsort(ev, kind="stable")
        ev, val = ev[order], val[order]
        best = np.fmin.accumulate(val) if len(val) else val
        out.append((ev, best))
    return out


def _case_row(case, method, gains, split, q, obj, hold, gm, pm, rho, peak, feasible, evals, wall, rob):
    return {"case": case, "method": method, "kp": gains[0], "ki": gains[1], "kd": gains[2], "split": split,
            "q": q, "objective": obj, "holdout_objective": hold, "gain_margin": gm, "phase_margin": pm,
            "spectral_radius": rho, "peak_control": peak, "feasible": bool(feasible), "evaluations": int(evals),
            "wall_s": wall, "robust_worst_objective": rob["objective"], "robust_worst_gain_margin": rob["gain_margin"],
            "robust_min_phase_margin": rob["phase_margin"], "robust_feasible": bool(rob["feasible"])}


def run(cfg: dict, progress: bool = True) -> StudyOutput:
    out = StudyOutput()
    recs, starts_tables, summary = [], [], []
    timings = {}
    for case in cfg["cases"]:
        with _progress.step(f"tuning the {case} case by gradient"):
            rep, st_table = _tune(cfg, case, progress)
        names = _names(case)
        tuned, extra = _tuned_fields(case, rep)
        split = rep.get("split", cfg["move"]["split"])
        # the filter's q where the loop has one (the grid's is the default, which it does not search)
        q0 = float(S.get(_specs(cfg, case), "filter.q")) if case == "ekf" else math.nan
        h, r = _judge(cfg, case, [tuned], extra)
        recs.append(_case_row(case, "gradient", tuned, split, rep.get("q", q0), rep["objective"], h[0],
                              rep["gain_margin"], rep["phase_margin_deg"], rep["spectral_radius"], rep["peak_control"],
                              rep["status"] == "ok", rep["evaluations"], rep["time_s"], r.iloc[0]))
        curves = _curves(st_table, len(Tn.MUS), cfg["tune"]["path_len"])
        st_table = st_table[[c for c in st_table.columns if not c.startswith("path.")]].copy()
        st_table.insert(0, "case", case)
        starts_tables.append(st_table)
        timings[f"{case}.tune"] = round(rep["time_s"], 3)
        out.figures[f"convergence_{case}"] = plots.tuning_convergence(
            curves, f"{case}: {rep['objective_metric']} of each start's best feasible iterate ({rep['tuned']})",
            unit=BT.unit_of(rep["objective_metric"].strip("|")))
        if case != "joint":
            with _progress.step(f"computing the {case} case's gain grid"):
                grid, wall, (kp, ki, kd) = _grid(cfg, case, progress)
            timings[f"{case}.grid"] = round(wall, 3)
            ok = grid["feasible"].to_numpy() & (grid["runs_ok"].to_numpy())
            objective = np.where(ok, grid["objective"].to_numpy(float), np.inf)
            b = int(np.argmin(objective))
            gb = grid.iloc[b]
            gh, gr = _judge(cfg, case, [(gb["kp"], gb["ki"], gb["kd"])])
            recs.append(_case_row(case, "grid", (gb["kp"], gb["ki"], gb["kd"]), cfg["move"]["split"], q0,
                                  gb["objective"], gh[0], gb["gain_margin"], gb["phase_margin"],
                                  gb["spectral_radius"], gb["peak_control"], ok[b], len(grid), wall, gr.iloc[0]))
            grid.insert(0, "case", case)
            out.tables[f"grid_{case}"] = (grid, [f"Every gain set of the grid, {case} feedback, exactly evaluated on "
                                                 "the training seeds (feasible: every margin constraint met, stable, "
                                                 "every run OK)."], column_units(grid, units=_UNITS))
            sl = grid[np.isclose(grid["kd"], gb["kd"])]
            V = sl.pivot(index="ki", columns="kp", values="objective").to_numpy()
            F = sl.pivot(index="ki", columns="kp", values="feasible").to_numpy().astype(bool)
            out.figures[f"grid_{case}"] = plots.tuned_on_grid(
                # the pivot's order: ascending, whatever the file's
                np.sort(kp), np.sort(ki), V, F, (gb["kp"], gb["ki"]), (tuned[0], tuned[1]),
                label="mean RMS error [mm]",
                title=f"{case}: the grid's RMS error at kd = {gb['kd']:.3g} (the grid best's); tuned kd = "
                      f"{tuned[2]:.3g}")
        mine = next(r_ for r_ in recs if r_["case"] == case and r_["method"] == "gradient")
        summary.append(f"{case}: tuned {', '.join(f'{n} {rep[n]:.4g}' for n in names)}: RMS {rep['objective']:.4g} mm "
                       f"({_held_out(mine)}); gm {rep['gain_margin']:.3g}, pm "
                       f"{rep['phase_margin_deg']:.3g} deg, {rep['evaluations']} evaluations, {rep['time_s']:.1f} s")
        if case != "joint":
            g = recs[-1]
            summary.append(f"{case}: grid best kp {g['kp']:.4g}, ki {g['ki']:.4g}, kd {g['kd']:.4g}: RMS "
                           f"{g['objective']:.4g} mm ({_held_out(g)}) from {g['evaluations']} "
                           "points")
        if case == "joint":
            out.tables["pareto"], fig = _pareto(cfg, rep, progress)
            out.figures["pareto"] = fig
    cases = pd.DataFrame(recs)
    out.tables["cases"] = (cases, [
        "Per case, the gradient-tuned gains and the grid's constrained best on the same objective (mean RMS error "
        "over the training seeds) and constraints (gain margin >= {0:g} as a factor either way: a gain margin "
        "below 1 is a lower margin, the loop unstable when the gains fall by that factor, and it meets the "
        "constraint at most 1/{0:g}; phase margin >= {1:g} deg; stable): the "
        "held-out objective (seeds neither saw; empty for a case that draws no noise, whose every seed is the "
        "training run), and over the inertia at {2}: the worst objective and the worst margins (the gain margin "
        "nearest 1 on a log scale, the smallest phase margin; robust_feasible: every margin constraint met on "
        "every variant). evaluations: "
        "objective-and-gradient evaluations (tuning, all starts) or grid points; wall_s includes compiling. "
        "q: the EKF's process-noise intensity that every column of the row is computed with (tuned in the ekf "
        "case, the default in its grid row, which searches the gains only; NaN where the loop has no filter).".format(
            cfg["constraints"]["min_gain_margin"], cfg["constraints"]["min_phase_margin"],
            ", ".join(f"{x:g}" for x in axis_values(cfg["robust"]["inertia_scale"])))],
        column_units(cases, units=_UNITS))
    starts = pd.concat(starts_tables, ignore_index=True)
    out.tables["starts"] = (with_status_names(starts), [
        "Every start of every case: its tuned parameters (x.*), its exact objective and margins, status (0 ok, 1 a "
        "constraint violated, 2 non-finite, 4 unstable), start_objective at the start point, holdout_objective."],
        column_units(starts, fields=_TUNED, units=_UNITS))
    out.timings = timings
    out.counts = {"cases": len(cfg["cases"])}
    out.summary = summary
    return out


def _pareto(cfg, rep, progress):
    """Gains tuned at each split of ``[pareto]``: the plan's peak acceleration against the tuned error."""
    rows = []
    for w in axis_values(cfg["pareto"]["splits"]):
        r, _ = answers.tune(_specs(cfg, "encoder", float(w)), ("kp", "ki", "kd"), "rms_error",
                            cfg["constraints"]["min_gain_margin"], cfg["constraints"]["min_phase_margin"], 0.0,
                            cfg["tune"]["seeds"], cfg["tune"]["holdout"], None, "worst", cfg["tune"]["optimizer"],
                            cfg["tune"]["starts"], cfg["tune"]["iters"], cfg["tune"]["start_seed"],
                            # the encoder case's path length: the same static kernel, compiled once for both
                            path_len=cfg["tune"]["path_len"], count_flags=_COUNT_KEYS)
        peak = float(profile.peak_acceleration(profile.three_stage_split(cfg["move"]["duration"],
                                                                         cfg["move"]["distance"], float(w))))
        rows.append({"split": float(w), "peak_acceleration": peak, "rms_error": r["objective"], "kp": r["kp"],
                     "ki": r["ki"], "kd": r["kd"], "gain_margin": r["gain_margin"],
                     "phase_margin": r["phase_margin_deg"], "status": r["status"]})
    df = pd.DataFrame(rows)
    jw = rep["split"]
    jpeak = float(profile.peak_acceleration(profile.three_stage_split(cfg["move"]["duration"], cfg["move"]["distance"],
                                                                      jw)))
    fig = plots.pareto(df["peak_acceleration"], df["rms_error"], df["split"], (jpeak, rep["objective"], jw),
                       label="tuned mean RMS error [mm]",
                       title="A gentler plan against the error its best gains leave (margins held)")
    return (df, ["Per split ratio: the plan's peak acceleration and the gains tuned for it (encoder feedback, the "
                 "same constraints); the joint case tunes the split with the gains."], column_units(df)), fig


def check(cfg: dict, source: str) -> None:
    from jaxtraj import batch as BT

    # every case's loop passes the specs' checks across fields (the envelope, loop.dt below the move and its
    # 20 samples per move, ...), as tune and simulate refuse them,
    # at each split it tracks, named by this file's keys (a pareto split as pareto.splits)
    robust = np.asarray(axis_values(cfg["robust"]["inertia_scale"]), float)
    row_sets = [({"move.split": [cfg["move"]["split"]], "plant.inertia_scale": robust},
                 {"plant.inertia_scale": "robust.inertia_scale"}, "the robust variants"),
                ({"move.split": axis_values(cfg["pareto"]["splits"])}, {"move.split": "pareto.splits"},
                 "the pareto splits")]
    for cols, names, what in row_sets:
        cols = {k: v for k, v in cols.items() if len(v)}
        if not cols:  # no pareto splits (a file without the joint case)
            continue
        rows = each_value(cols)
        for case in cfg["cases"]:
            show = lambda d, names=names: names.get(d, d)  # noqa: E731
            S.check(_specs(cfg, case), source, display=show, rows=rows, row_name=what, row_display=show)
    n_pareto = len(cfg["pareto"]["splits"])
    if "joint" in cfg["cases"] and not n_pareto:
        raise ConfigError(f"{source}: pareto.splits is missing: the joint case tunes the gains at each of them too "
                          "(its Pareto table); give at least one split in (0, 0.5]")
    # (splits without the joint case are not refused: a [quick] table that drops the case inherits the file's)
    for case in cfg["cases"]:  # seed counts that cannot fit, before a seed list is built (as tune refuses them)
        answers.check_tune_seeds(B.static_of(_specs(cfg, case)), cfg["tune"]["seeds"], cfg["tune"]["holdout"],
                                 _COUNT_KEYS, source)
    # the grid's table within the memory budget (3 gains in, 7 values out), before a point is built
    n = len(cfg["grid"]["kp"]) * len(cfg["grid"]["ki"]) * len(cfg["grid"]["kd"])
    BT.check_size(n, 3, 7, f"{source}: grid.kp x grid.ki x grid.kd")


STUDY = register(Study(NAME, "gradient tuning through the closed loop against the grid (encoder, EKF, plan jointly)",
                       {**common_schema(NAME), **SCHEMA}, run, check))
