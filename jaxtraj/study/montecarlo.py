"""Study ``montecarlo``: PID on the raw range/azimuth measurement vs PID on the
EKF estimate, over thousands of noise seeds (Section 4.2, Remark 4, Fig. 6).

The paper claims that tracking with the Kalman filter is better than with PID
alone, from one simulation. Here every (plan, gain set, seed) runs the
paper's servo (eq. 37) in closed loop three times on the same noise
realisation (common random numbers): the PID fed the position recovered from
each measurement ("measurement"), fed the paper's constant-velocity EKF
estimate ("ekf"), and fed the model-based EKF estimate ("ekf_model", beyond
the paper: its prediction uses the discretised servo and the known voltage).
Tables give per-path statistics with confidence intervals, the paired
differences, the filters' NEES/NIS consistency, and how the EKF's advantage
changes with range noise, azimuth noise and process noise.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from jaxtraj import batch as BT
from jaxtraj import build as B
from jaxtraj import closed_loop as CL
from jaxtraj import ekf as E
from jaxtraj import montecarlo as MC
from jaxtraj import pid as PID
from jaxtraj import plots, profile, status
from jaxtraj import progress as _progress  # `progress` is the runs' bar switch
from jaxtraj import specs as S
from jaxtraj.config import ConfigError, Field, axis_values
from jaxtraj.study.base import (Study, StudyOutput, chunks_read_back, check_plans, common_schema, plan_label,
                                plans_schema, rate_text, register)
from jaxtraj.tables import column_units, with_metric_units, with_status_names
from jaxtraj.sweep import float_dtype

NAME = "montecarlo"

_PLANS = plans_schema(PID.FORMS)
SCHEMA = {
    **_PLANS,
    "gains": {  # gain sets, element by element; the first is the main one
        "kp": Field("axis", lo=0.0, distinct=False),
        "ki": Field("axis", lo=0.0, distinct=False),
        "kd": Field("axis", lo=0.0, distinct=False),
    },
    "sensor": {
        "x": Field("float", 60.0, doc="sensor position along the axis [mm]"),
        "y": Field("float", 150.0, doc="sensor offset from the axis [mm], not 0"),
        "heading": Field("float", -math.pi / 2, doc="boresight direction [rad]"),
        "range_std": Field("float", 0.05, lo=0.0, lo_open=True, doc="[mm]"),
        "azimuth_std": Field("float", 3e-4, lo=0.0, lo_open=True, doc="[rad]"),
    },
    "filter": {
        "q": Field("float", 0.0736, lo=0.0, doc="velocity process noise variance per step [(mm/s)^2]"),
        "p0": Field("matrix", ((0.0025, 0.0), (0.0, 1.0)), doc="initial covariance of [position, velocity]"),
        "nees_limit": Field("float", 100.0, lo=0.0, lo_open=True),
        "model_based": Field("bool", True, doc="also run the model-based EKF path"),
    },
    "seeds": {
        "count": Field("int", 10_000, lo=1, hi=2**31 - 1),
        "first": Field("int", 0, lo=0, hi=2**31 - 1),
        "root": Field("int", 0, lo=0, hi=2**31 - 1),
        "chunk": Field("int", 2048, lo=1, hi=10_000_000),
        "trajectories": Field("int", 200, lo=1, hi=100_000, doc="seeds kept as time series for the bands"),
    },
    "sensitivity": {  # one factor at a time, multipliers of the defaults, first plan and gain set
        "seeds": Field("int", 1000, lo=1, hi=2**31 - 1),
        "range_std": Field("axis", lo=0.0, lo_open=True, allow_empty=True,
                           doc="multipliers of sensor.range_std, each a row ([]: this factor left out)"),
        "azimuth_std": Field("axis", lo=0.0, lo_open=True, allow_empty=True,
                             doc="multipliers of sensor.azimuth_std, each a row ([]: this factor left out)"),
        "q": Field("axis", lo=0.0, lo_open=True, allow_empty=True,
                   doc="multipliers of filter.q, each a row ([]: this factor left out)"),
    },
}

METRICS = ("rms_error", "max_error", "final_error", "peak_control", "control_effort", "est_rms_position",
           "est_rms_velocity", "nees", "nees_exceed", "nis", "nis_exceed", "skipped_updates")
# lower is better for each (final_error is signed: its statistics are in `statistics`, not paired)
PAIRED = ("rms_error", "max_error", "peak_control", "control_effort", "est_rms_position")
FACTORS = ("range_std", "azimuth_std", "q")
#: the consistent value of a 2-D NEES or NIS (its chi-square degrees of freedom)
_CONSISTENT = 2.0


def _paths(cfg) -> tuple[str, ...]:
    return ("measurement", "ekf", "ekf_model") if cfg["filter"]["model_based"] else ("measurement", "ekf")


def base_specs(cfg) -> S.Specs:
    """The specs every row shares; plans, gain sets and noise levels are set per row."""
    mv, lp, sn, fl, sd = cfg["move"], cfg["loop"], cfg["sensor"], cfg["filter"], cfg["seeds"]
    return S.parse({"move": {"duration": mv["duration"], "distance": mv["distance"]},
                    "loop": {"dt": lp["dt"], "settle": lp["settle"]}, "controller": {"form": lp["form"]},
                    "sensor": {k: sn[k] for k in ("x", "y", "heading", "range_std", "azimuth_std")},
                    "filter": {"q": fl["q"], "p0": [list(r) for r in fl["p0"]], "nees_limit": fl["nees_limit"]},
                    "seeds": {"count": sd["count"], "first": sd["first"], "root": sd["root"]}}, checks=False)


#: the batch's columns by dotted spec field, and the names this study's tables give them
_COLUMNS = {"move.split": "split", "move.shape": "shape", "controller.kp": "kp", "controller.ki": "ki",
            "controller.kd": "kd", "sensor.range_std": "range_std", "sensor.azimuth_std": "azimuth_std",
            "filter.q": "q"}


#: a spec field by this study file's key (the plans and gain sets are lists)
_FILE_KEYS = {"move.split": "move.splits", "move.shape": "move.shapes", "controller.kp": "gains.kp",
              "controller.ki": "gains.ki", "controller.kd": "gains.kd", "controller.form": "loop.form"}


def _short(df: pd.DataFrame) -> pd.DataFrame:
    """Dotted columns -> this study's names (``ekf.rms_error`` -> ``ekf_rms_error``), the
    metrics in name order after the row and seed columns."""
    df = df.rename(columns=lambda c: _COLUMNS.get(c, c.replace(".", "_")))
    lead = [c for c in df.columns if "_" not in c or c in ("gain_set", "range_std", "azimuth_std")]
    return df[lead + sorted(c for c in df.columns if c not in lead)]


def _run(cfg, rows, progress, desc, count=None):
    res = BT.run_seeds(base_specs(cfg), rows, _paths(cfg), precision=cfg["precision"], chunk=cfg["seeds"]["chunk"],
                       progress=progress, desc=desc, count=count)
    return res._replace(table=_short(res.table))


def check(cfg: dict, source: str) -> None:
    check_plans(cfg, source)
    g = cfg["gains"]
    if not len(g["kp"]) == len(g["ki"]) == len(g["kd"]):
        raise ConfigError(f"{source}: gains.kp, gains.ki, gains.kd: must have equal lengths (one gain set per "
                          f"element), got {len(g['kp'])}, {len(g['ki'])}, {len(g['kd'])}")
    sets = list(zip(*(axis_values(g[k]).tolist() for k in ("kp", "ki", "kd"))))
    if dup := next((i for i, gs in enumerate(sets) if gs in sets[:i]), None):
        # the statistics group the runs by their gains: one set twice would pool each seed twice (n doubled,
        # the interval ~sqrt(2) too narrow), as a plan twice is refused
        raise ConfigError(f"{source}: gains.kp, gains.ki, gains.kd: gain set {dup + 1} (kp {sets[dup][0]:g}, ki "
                          f"{sets[dup][1]:g}, kd {sets[dup][2]:g}) repeats gain set {sets.index(sets[dup]) + 1}: "
                          "each gain set must be distinct")
    s = cfg["sensor"]
    try:
        E.check_sensor(E.Sensor(s["x"], s["y"], s["heading"], s["range_std"], s["azimuth_std"]))
        E.check_covariance("filter.p0", np.asarray(cfg["filter"]["p0"]))
    except ValueError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    if np.asarray(cfg["filter"]["p0"]).shape != (2, 2):
        raise ConfigError(f"{source}: filter.p0: must be 2 x 2 (position, velocity), got "
                          f"{np.asarray(cfg['filter']['p0']).shape}")
    sd, sc = cfg["seeds"], cfg["sensitivity"]
    if cfg["filter"]["q"] == 0 and len(sc["q"]):
        # multipliers of 0 are all 0: rows equal to the base, as an input without an effect is refused
        raise ConfigError(f"{source}: sensitivity.q = {[float(m) for m in axis_values(sc['q'])]}: multipliers of "
                          "filter.q = 0 have no effect; give a non-zero filter.q, or sensitivity.q = []")
    if sd["first"] + sd["count"] > 2**31:
        raise ConfigError(f"{source}: seeds.count = {sd['count']}: seeds.first + seeds.count must be <= 2**31")
    if sd["first"] + sc["seeds"] > 2**31:
        raise ConfigError(f"{source}: sensitivity.seeds = {sc['seeds']}: seeds.first + "
                          "sensitivity.seeds must be <= 2**31")
    # the per-seed runs table within the memory budget, before anything is built
    runs = len(cfg["move"]["splits"]) * len(g["kp"]) * sd["count"]
    what = f"{source}: seeds.count = {sd['count']:,} (x {runs // sd['count']} plans and gain sets)"
    # the output columns take a trace (under a second): the table's real size, and a seeds.count that fits
    n_out = BT.output_columns(base_specs(cfg), paths=_paths(cfg))
    BT.check_size(runs, 12, n_out, what, count=("seeds.count", runs // sd["count"]))
    # and the sensitivity's, one table of sensitivity.seeds runs per multiplier (it had not been checked: a
    # billion seeds passed --check and the run was killed for memory after the main part)
    cases = sum(len(axis_values(sc[f])) for f in FACTORS)
    if cases:
        BT.check_size(cases * sc["seeds"], 13, n_out, f"{source}: sensitivity.seeds = {sc['seeds']:,} (x {cases} "
                      "multipliers)", count=("sensitivity.seeds", cases))
    # every row the run builds passes the specs' checks across fields, here (and for --check), named by this
    # file's keys; the run would otherwise refuse it after compiling, naming fields this kind does not have
    batch = [_rows(cfg, range(len(cfg["move"]["splits"])), range(len(g["kp"])))]
    batch += [_rows(cfg, [0], [0], tuple(m if f == h else 1.0 for h in FACTORS))
              for f in FACTORS for m in axis_values(cfg["sensitivity"][f])]
    rows = {k: np.concatenate([b[k] for b in batch]) for k in batch[0] if k in S.FIELDS}
    def named(d):
        return _FILE_KEYS.get(d, d)

    S.check(base_specs(cfg), source, display=named, rows=rows, paths=_paths(cfg),
            row_name="a row of the plans, gain sets and sensitivity multipliers", precision=cfg["precision"],
            row_display=named)


def _seeds(cfg, count=None):
    first = cfg["seeds"]["first"]
    return np.arange(first, first + (count or cfg["seeds"]["count"]), dtype=np.int64)


def _rows(cfg, plans, gains, mult=(1.0, 1.0, 1.0)):
    """Parameter rows (before the seed product) for the given plan and gain indices."""
    splits, shapes = axis_values(cfg["move"]["splits"]), axis_values(cfg["move"]["shapes"])
    kp, ki, kd = (axis_values(cfg["gains"][k]) for k in ("kp", "ki", "kd"))
    pi, gi = np.meshgrid(np.asarray(plans), np.asarray(gains), indexing="ij")
    pi, gi = pi.ravel(), gi.ravel()
    n = len(pi)
    s = cfg["sensor"]
    return {"plan": pi.astype(np.int32), "gain_set": gi.astype(np.int32), "move.split": splits[pi],
            "move.shape": shapes[pi], "controller.kp": kp[gi], "controller.ki": ki[gi], "controller.kd": kd[gi],
            "sensor.range_std": np.full(n, s["range_std"] * mult[0]),
            "sensor.azimuth_std": np.full(n, s["azimuth_std"] * mult[1]),
            "filter.q": np.full(n, cfg["filter"]["q"] * mult[2])}


def run(cfg: dict, progress: bool = True, figures: str = "all") -> StudyOutput:
    """The study; ``figures="fig6"`` draws Fig. 6 only (for the paper study)."""
    out = StudyOutput()
    paths = _paths(cfg)
    n_plans, n_gains = len(cfg["move"]["splits"]), len(cfg["gains"]["kp"])
    seeds = _seeds(cfg)
    n_steps = B.static_of(base_specs(cfg)).n_steps
    before = chunks_read_back()
    res = _run(cfg, _rows(cfg, range(n_plans), range(n_gains)), progress, NAME)
    rate = rate_text(len(res.table) * n_steps * len(paths), res, chunks_read_back() - before)
    df = res.table
    by = ["split", "shape", "kp", "ki", "kd"]
    out.tables["runs"] = (with_status_names(df), [
        f"One row per (plan, gain set, seed): {len(seeds)} seeds x {n_plans} plans x {n_gains} gain sets, "
        f"{n_steps} steps of {cfg['loop']['dt']:g} s, paths {', '.join(paths)} on the same noise per seed. "
        "status: 0 ok, 2 non-finite, 3 diverged (loop beyond 1000 x the distance, or the filter's time-averaged "
        f"NEES above {cfg['filter']['nees_limit']:g} or its covariance non-finite); a flagged path's tracking "
        "metrics are NaN, its estimation metrics are kept for diagnosis.",
        f"{rate}."], column_units(df))
    stats = with_metric_units(MC.statistics(df, paths, METRICS, by))
    out.tables["statistics"] = (stats, [
        "Per plan, gain set, feedback path and metric, over the seeds whose path is OK: mean, standard deviation, "
        "median, p5, p95 and the 95 % Student-t confidence interval of the mean. 'flagged' seeds (diverged or "
        "non-finite) are excluded from the statistics and counted; 'excluded' adds seeds whose metric is not "
        "defined (e.g. the velocity error of the measurement path). Units: mm, V, V^2 s; NEES/NIS dimensionless "
        "(consistent value 2), *_exceed the share of steps above the chi-square(2) 99 % quantile (consistent "
        "value 0.01)."], column_units(stats))
    pair = with_metric_units(MC.paired(df, "measurement", tuple(p for p in paths if p != "measurement"), PAIRED, by))
    out.tables["paired"] = (pair, [
        "Seed-by-seed difference (filter path - measurement path) on the seeds where both are OK: mean and 95 % "
        "CI, 'relative' = mean difference / measurement-path mean, 'share_better' the share of seeds where the "
        "filter path is lower. Negative = the EKF-fed loop does better. The two paths of a seed see the same "
        "noise (common random numbers)."], column_units(pair))
    cons = []
    for (key, grp) in df.groupby(by, sort=False):
        for path in paths:
            if path == "measurement":
                continue
            ok = grp[f"{path}_status"].to_numpy() == status.OK
            rec = dict(zip(by, key))
            rec["path"] = path
            for stat in ("nees", "nis"):
                s = MC.summarise(grp[f"{path}_{stat}"], ok)
                exceed = grp.loc[ok, f"{path}_{stat}_exceed"]
                rec.update({f"{stat}_mean": s["mean"], f"{stat}_ci_lo": s["ci_lo"], f"{stat}_ci_hi": s["ci_hi"],
                            f"{stat}_exceed": float(exceed.mean()) if ok.any() else math.nan})
            n_ok = int(ok.sum())
            lo, hi = MC.nees_band(n_ok) if n_ok else (math.nan, math.nan)
            rec["band_lo"], rec["band_hi"] = lo, hi
            # flagged seeds are cut off above the NEES limit, so a mean over the rest can only look
            # consistent when none was flagged. The one-step band is only a necessary condition: a
            # time average spreads less (it had called NIS 1.9747, CI [1.9739, 1.9755], consistent), so
            # the mean's own interval, over seeds that are independent, must hold the consistent value too
            for stat in ("nees", "nis"):
                rec[f"{stat}_consistent"] = bool(n_ok == len(grp) and lo <= rec[f"{stat}_mean"] <= hi
                                                 and rec[f"{stat}_ci_lo"] <= _CONSISTENT <= rec[f"{stat}_ci_hi"])
            rec["seeds"], rec["diverged"] = n_ok, int((~ok).sum())
            cons.append(rec)
    cons = pd.DataFrame(cons)
    out.tables["consistency"] = (cons, [
        "Filter consistency over the seeds of each case whose filter path is OK ('seeds'; 'diverged' were flagged: "
        "time-averaged NEES above the limit or a non-finite covariance, their raw values are in runs). *_mean is "
        "the mean over seeds of each run's time-averaged NEES/NIS, with its 95 % CI; a "
        "consistent filter gives 2. band_lo/band_hi: the two-sided 95 % chi-square band of an N-run average at "
        "one step (chi2(2N)/N, N the OK seeds); averaging over time as well only narrows the spread, so a mean "
        "outside the band is inconsistent, and one inside it may still be. *_consistent: the mean inside the band "
        "and its 95 % CI holding 2 (a test of the time-averaged mean over independent seeds, which needs no "
        "whiteness in time); false whenever a seed was flagged, and with one seed (no CI). *_exceed: share of steps above the 99 % chi-square(2) quantile (consistent: 0.01). The "
        "paper's constant-velocity model treats the servo's acceleration as white noise of variance q per step, "
        "so in closed loop it is not the true model; the model-based filter's prediction is."],
        column_units(cons))

    sens = _sensitivity(cfg, paths, progress)
    if sens is not None:
        out.tables["sensitivity"] = sens

    with _progress.step("computing the trajectories for the figures"):
        figs, fig_notes = _figures(cfg, df, paths, only_fig6=figures == "fig6")
    out.figures.update(figs)
    out.timings = {"compile": round(res.compile_s, 4), "run": round(res.run_s, 4)}
    out.counts = {"rows": int(len(df)), **{f"{p}_flagged": int((df[f"{p}_status"] != status.OK).sum()) for p in paths}}
    out.summary = [f"{len(seeds)} seeds x {len(df) // max(len(seeds), 1)} cases (plans and gain sets), {len(paths)} "
                   f"feedback paths each: {rate}; flagged: "
                   + ", ".join(f"{p} {out.counts[p + '_flagged']}" for p in paths)]
    for _, r in pair[pair["metric"] == "rms_error"].iterrows():
        case = (f"  {plan_label(cfg, r['split'], r['shape'])}, Kp {r['kp']:.4g} Ki {r['ki']:.4g} Kd {r['kd']:.4g}: "
                f"{r['comparison']} ")
        if r["pairs"] == 0:
            out.summary.append(case + f"RMS error: no pairs (flagged on all {r['excluded']} seeds)")
            continue
        out.summary.append(case + f"RMS error {r['mean_diff']:+.4g} mm [{r['ci_lo']:+.4g}, {r['ci_hi']:+.4g}] "
                           f"({100 * r['relative']:+.3g} % of {r['base_mean']:.4g} mm, {r['pairs']} pairs)")
    out.summary += fig_notes
    return out


def _sensitivity(cfg, paths, progress):
    sc = cfg["sensitivity"]
    cases = [(f, m) for f in FACTORS for m in axis_values(sc[f])]
    if not cases:
        return None
    rows = []
    for f, m in cases:
        mult = tuple(m if f == g else 1.0 for g in FACTORS)
        rows.append(_rows(cfg, [0], [0], mult))
    batch = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    batch["case"] = np.arange(len(cases), dtype=np.int32)
    df = _run(cfg, batch, progress, f"{NAME} sensitivity", count=sc["seeds"]).table
    recs = []
    for i, (f, m) in enumerate(cases):
        grp = df[df["case"] == i]
        base = {"factor": f, "multiplier": float(m), "value": float(grp[f].iloc[0])}
        for path in paths:
            ok = grp[f"{path}_status"].to_numpy() == status.OK
            s = MC.summarise(grp[f"{path}_rms_error"], ok)
            base[f"{path}_rms_error"] = s["mean"]
            base[f"{path}_flagged"] = int((~ok).sum())
        pr = MC.paired(grp, "measurement", tuple(p for p in paths if p != "measurement"), ("rms_error",), [])
        for _, r in pr.iterrows():
            tag = r["comparison"].split(" - ")[0]
            base[f"{tag}_minus_measurement"] = r["mean_diff"]
            base[f"{tag}_ci_lo"], base[f"{tag}_ci_hi"] = r["ci_lo"], r["ci_hi"]
            base[f"{tag}_relative"] = r["relative"]
        recs.append(base)
    table = pd.DataFrame(recs)
    # "value" is the factor's own, in that factor's unit (mm, rad, (mm/s)^2) from row to row
    inv = {short: dotted for dotted, short in _COLUMNS.items()}
    table.insert(table.columns.get_loc("value") + 1, "unit", [BT.unit_of(inv[f]) for f in table["factor"]])
    s = cfg["sensor"]
    first = plan_label(cfg, *(float(axis_values(cfg["move"][k])[0]) for k in ("splits", "shapes")))
    notes = ["How the filters' advantage in RMS tracking error changes with one noise level at a time (others at "
             f"their defaults: range_std {s['range_std']:g} mm, azimuth_std {s['azimuth_std']:g} rad, q "
             f"{cfg['filter']['q']:g} (mm/s)^2; for q only the filters' assumed process noise changes, the truth "
             f"is the servo). First plan ({first}) and first gain set, "
             f"{sc['seeds']} seeds per row (the same seeds in every row). *_minus_measurement: paired mean "
             "difference in RMS error [mm] with 95 % CI; *_relative: that over the measurement-path mean; "
             "*_flagged: seeds diverged (excluded)."]
    tags = [p for p in paths if p != "measurement"]
    return table, notes, column_units(table, units={f"{t}_{c}": "mm" for t in tags
                                                    for c in ("minus_measurement", "ci_lo", "ci_hi")})


def _measurement_first(paths):
    """The paths with the measurement first: the baseline of every comparison, so first in every legend."""
    return sorted(paths, key=lambda p: p != "measurement")


def _figures(cfg, df, paths, only_fig6=False):
    """Fig. 6 for one seed (first gain set), and per gain set p5-p95 error
    bands over seeds and RMS histograms (first plan)."""
    figs, notes = {}, []
    T, D = cfg["move"]["duration"], cfg["move"]["distance"]
    w0, s0 = (float(axis_values(cfg["move"][k])[0]) for k in ("splits", "shapes"))
    n_traj = min(cfg["seeds"]["trajectories"], cfg["seeds"]["count"])
    seeds = _seeds(cfg, n_traj)
    prof = profile.three_stage_split(T, D, w0, s0)
    dtype = float_dtype(cfg["precision"])

    def trajectories(g):
        specs = S.replace(base_specs(cfg), {"move.split": w0, "move.shape": s0,
                                            **{f"controller.{k}": v for k, v in zip(("kp", "ki", "kd"), g)}})
        return {p: (m, tr) for p, (m, _, tr) in B.trajectories(specs, seeds, paths, dtype).items()}

    for gi in range(1 if only_fig6 else len(cfg["gains"]["kp"])):
        g = [float(axis_values(cfg["gains"][k])[gi]) for k in ("kp", "ki", "kd")]
        trajs = trajectories(g)
        t = np.asarray(trajs["measurement"][1].t[0])
        case = f"{plan_label(cfg, w0, s0)}, Kp {g[0]:g} Ki {g[1]:g} Kd {g[2]:g}"
        if gi == 0:
            plan = profile.evaluate(prof, t)
            runs = {}
            for path in _measurement_first(trajs):
                m, tr = trajs[path]
                if m.status[0] != status.OK:
                    notes.append(f"  fig6: the {path} path diverged on seed {seeds[0]}; not drawn")
                    continue
                vel = np.asarray(tr.velocity[0])
                runs[path] = (np.asarray(tr.position[0]), vel, CL.step_acceleration(vel, cfg["loop"]["dt"]))
            # the raw measurement's noise passes into the voltage: its acceleration (about 10 x the plan's)
            # gets a panel of its own, so that the plan's and the estimate-fed loops' stay readable
            figs["fig6_tracking"] = plots.tracking(
                t, (np.asarray(plan.position), np.asarray(plan.velocity), np.asarray(plan.acceleration)), runs,
                own_panel=("measurement",),
                title=f"Paper Fig. 6: the plan tracked by the PID on the raw measurement and on the EKF estimates "
                      f"(seed {seeds[0]}, {case})")
        if only_fig6:
            break
        series, counts, absent = {}, {}, []
        for path in _measurement_first(trajs):  # first: the baseline the lower panel subtracts
            m, tr = trajs[path]
            ok = np.asarray(m.status) == status.OK
            if ok.any():
                series[path] = tuple(np.percentile(np.asarray(tr.error)[ok], [5, 50, 95], axis=0))
                counts[path] = f"({ok.sum()} seeds)"
            else:
                absent.append(path)
        # a path flagged on every seed has no line: the title says so (the figures had dropped the paper's EKF at
        # Kp 300 without a word; a results review)
        figs[f"error_bands_gains{gi}"] = plots.bands(
            t, series, ylabel="tracking error r - x [mm]", notes=counts,
            title=f"Tracking error over {n_traj} seeds, p5-p95 ({case}; flagged seeds left out"
                  f"{_absent_note(absent, n_traj)})")
        sel = df[(df["plan"] == 0) & (df["gain_set"] == gi)]
        kept = {p: sel.loc[sel[f"{p}_status"] == status.OK, f"{p}_rms_error"] for p in _measurement_first(paths)}
        figs[f"rms_histogram_gains{gi}"] = plots.histogram(
            kept, xlabel="RMS tracking error [mm]",
            title=f"RMS tracking error over {len(sel)} seeds ({case}; flagged seeds left out"
                  f"{_absent_note([p for p, v in kept.items() if not len(v)], len(sel))})")
    return figs, notes


def _absent_note(paths, n: int) -> str:
    """The title's words for the paths flagged on every one of ``n`` seeds (none drawn)."""
    if not paths:
        return ""
    return f"; {', '.join(plots.FEEDBACK_LABELS.get(p, p) for p in paths)}: flagged on all {n} seeds, not drawn"


STUDY = register(Study(NAME, "Monte Carlo over noise seeds: PID on the range/azimuth measurement vs on the EKF estimate "
              "(Sec. 4.2, Fig. 6)", {**common_schema(NAME), **SCHEMA}, run, check))
