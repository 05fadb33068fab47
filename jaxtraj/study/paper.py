"""Study ``paper``: the paper's Section 5 case in one run, every number it
reports beside jaxtraj's, with a verdict computed from the two.

The paper's move and the numbers it reports are in :mod:`jaxtraj.paper_values`
(the peak acceleration before and after its subsection search, Figs. 4 and 5,
and the reduction), beside its claim that tracking with the Kalman filter is
better than with the PID alone (Remark 4, Fig. 6). This study recomputes the
first with the exact peak and the refined grid (the table of
:mod:`jaxtraj.study.paper_comparison`, shared with ``search_vs_gradient``),
and tests the last one with the ``montecarlo`` study's kernels on the paper's
two plans (its split ratios before and after the search), over noise seeds,
at the configured gain sets. A numeric claim is "reproduced" when jaxtraj's
value is within ``tolerance`` of the paper's (the paper rounds to two or three
digits); the tracking claim "holds" when the 95 % CI of the paired RMS
difference lies below zero.
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pandas as pd

from jaxtraj import answers
from jaxtraj import objective as O
from jaxtraj import paper_values as PV
from jaxtraj import plots, profile
from jaxtraj import config as _config
from jaxtraj.config import Field
from jaxtraj.study import montecarlo as MCS
from jaxtraj.study import paper_comparison as PC
from jaxtraj.study.base import Study, StudyOutput, register, common_schema

NAME = "paper"

SCHEMA = {
    "tolerance": Field("float", PC.TOLERANCE, lo=0.0, lo_open=True, hi=1.0,
                       doc="relative: a claim within it is reproduced"),
    "gains": MCS.SCHEMA["gains"],
    "sensor": MCS.SCHEMA["sensor"],
    "filter": MCS.SCHEMA["filter"],
    "seeds": MCS.SCHEMA["seeds"],
}


def tracking_config(cfg: dict, source: str = "paper") -> dict:
    """The ``montecarlo`` study's configuration for the paper's two plans,
    validated against that study's schema like a study file."""
    raw = {"study": MCS.NAME, "title": cfg["title"], "precision": cfg["precision"],
           "move": {"duration": PV.DURATION, "distance": PV.DISTANCE,
                    "splits": [PV.SPLIT, PV.OPTIMISED_SPLIT], "shapes": [profile.DEFAULT_SHAPE] * 2},
           "gains": {k: _config.to_plain(v) for k, v in cfg["gains"].items()},
           "sensor": dict(cfg["sensor"]), "filter": {**cfg["filter"], "p0": [list(r) for r in cfg["filter"]["p0"]]},
           "seeds": dict(cfg["seeds"]), "sensitivity": {"seeds": 1, "range_std": [], "azimuth_std": [], "q": []}}
    mc = _config.load(raw, MCS.STUDY.schema, source)
    MCS.check(mc, source)
    return mc


def check(cfg: dict, source: str) -> None:
    tracking_config(cfg, source)


def _verdict_tracking(r, flagged: dict) -> str:
    if r["pairs"] == 0:
        if flagged["ekf"] == r["excluded"] and flagged["measurement"] < r["excluded"]:
            return f"fails: the filter-fed loop diverged on all {r['excluded']} seeds"
        return "n/a: no seed with both loops OK"
    if r["ci_hi"] < 0:
        return "holds"
    if r["ci_lo"] > 0:
        return "fails: the filter-fed loop tracks worse"
    return "not significant"


def run(cfg: dict, progress: bool = True) -> StudyOutput:
    out = StudyOutput()
    tol = cfg["tolerance"]
    T, D = PV.DURATION, PV.DISTANCE

    # Sec. 3 and Figs. 4-5: the peaks, the family's optimum, the paper-comparison table
    prob = O.make_problem(T, D)
    g = answers.grid_optimum(prob)
    grid_row = {"grid_split": float(g.x[0]), "grid_shape": float(g.x[1]), "grid_value": float(g.value)}
    comp, comp_notes, vals = PC.comparison(grid_row, tol)
    out.tables["paper_comparison"] = (comp, comp_notes, PC.COLUMN_UNITS)

    claims = []
    for key, what in (("before", f"peak acceleration at w = {PV.SPLIT:g} (Fig. 4)"),
                      ("after", f"peak acceleration at w = {PV.OPTIMISED_SPLIT:g}, symmetric ramp (Fig. 5)"),
                      ("best_shape_at_split", f"least peak acceleration at w = {PV.OPTIMISED_SPLIT:g}, any ramp shape"),
                      ("reduction", "reduction by the optimisation [%]")):
        r = comp.iloc[vals["rows"][key]]
        claims.append({"claim": what, "unit": r["unit"], "paper": r["paper"], "jaxtraj": r["jaxtraj"],
                       "difference_pct": PC.difference_pct(r["paper"], r["jaxtraj"]),
                       "verdict": PC.verdict(r["paper"], r["jaxtraj"], tol), "evidence": r["note"]})
    opt_w, opt_s, opt_v = vals["opt"]
    # unit "split": paper_comparison's label for a split ratio, so that the two tables read alike
    claims.append({"claim": "split ratio of the optimum", "unit": "split", "paper": PV.OPTIMISED_SPLIT,
                   "jaxtraj": opt_w,
                   "difference_pct": PC.difference_pct(PV.OPTIMISED_SPLIT, opt_w),
                   "verdict": PC.verdict(PV.OPTIMISED_SPLIT, opt_w, tol),
                   "evidence": f"refined grid ({PC.GRID_N} points per axis, {PC.GRID_REFINE} refinements): "
                               f"{opt_v:.2f} mm/s^2 at shape {opt_s:.4f}; results/search_vs_gradient/ compares "
                               "the search and the gradient methods with it"})

    # Sec. 4.2, Remark 4, Fig. 6: PID on the EKF estimate vs on the measurement
    mc = MCS.run(tracking_config(cfg), progress, figures="fig6")
    paired = mc.tables["paired"][0]
    runs = mc.tables["runs"][0]
    rms = paired[(paired["metric"] == "rms_error") & (paired["comparison"] == "ekf - measurement")]
    for _, r in rms.iterrows():
        case = runs[(runs["split"] == r["split"]) & (runs["kp"] == r["kp"]) & (runs["ki"] == r["ki"])
                    & (runs["kd"] == r["kd"])]
        flagged = {p: int((case[f"{p}_status"] != 0).sum()) for p in ("measurement", "ekf", "ekf_model")
                   if f"{p}_status" in case}
        if r["pairs"]:
            evidence = (f"paired over {r['pairs']} seeds: {r['mean_diff']:+.4g} mm [{r['ci_lo']:+.4g}, "
                        f"{r['ci_hi']:+.4g}] of {r['base_mean']:.4g} mm (jaxtraj column: relative change [%]); "
                        "the paper gives no number")
        else:
            evidence = (f"no seed with both loops OK: flagged (diverged or non-finite) on {flagged['ekf']} of "
                        f"{len(case)} seeds with the paper's EKF, {flagged['measurement']} with the raw measurement"
                        + (f", {flagged['ekf_model']} with the model-based EKF" if "ekf_model" in flagged else ""))
        claims.append({
            "claim": (f"the Kalman filter tracks better than the PID alone: RMS error, w = {r['split']:g}, "
                      f"Kp {r['kp']:g} Ki {r['ki']:g} Kd {r['kd']:g}"),
            "unit": "%", "paper": math.nan, "jaxtraj": 100 * r["relative"], "difference_pct": math.nan,
            "verdict": _verdict_tracking(r, flagged), "evidence": evidence})
    out.tables["paper_claims"] = (pd.DataFrame(claims), [
        f"Every claim of the paper's Sec. 5 case (x3 = {T:g} s, y3 = {D:g} mm) beside jaxtraj's value. Numeric "
        f"claims are 'reproduced' within {100 * tol:g} % of the paper's value. The tracking claim is tested "
        f"over {cfg['seeds']['count']} noise seeds per case with the paper's constant-velocity EKF, paired on "
        "common noise against the PID fed the raw range/azimuth measurement (results/montecarlo/ has the full "
        "study, the model-based filter and the sensitivity to the noise levels).",
        "Nothing is tuned to reach the paper's values; where they are not reproduced, paper_comparison says "
        "what would be needed."], PC.COLUMN_UNITS)
    out.tables["tracking"] = (paired, mc.tables["paired"][1], mc.tables["paired"][2])

    t = np.linspace(0.0, T, 801)
    ev = jax.jit(profile.evaluate)
    for stem, w, fig in (("fig4_profile", PV.SPLIT, "Fig. 4"), ("fig5_profile", PV.OPTIMISED_SPLIT, "Fig. 5")):
        prof = profile.three_stage_split(T, D, w)
        smp = ev(prof, t)
        kn = profile.knots_of(prof)
        out.figures[stem] = plots.profile_curves(
            t, {f"w = {w:g}": (np.asarray(smp.position), np.asarray(smp.velocity), np.asarray(smp.acceleration))},
            title=f"Paper {fig}: three-stage move, w = {w:g} (peak acceleration "
                  f"{float(profile.peak_acceleration(prof)):.2f} mm/s$^2$)", knots=(float(kn.t1), float(kn.t2)))
    out.figures["fig6_tracking"] = mc.figures["fig6_tracking"]
    out.timings = dict(mc.timings)
    out.counts = {"seeds": int(cfg["seeds"]["count"]), **mc.counts}
    out.summary = [f"the paper's case, {T:g} s / {D:g} mm:"]
    for c in claims:
        val = f"{c['jaxtraj']:.4g}" + ("" if math.isnan(c["paper"]) else f" (paper {c['paper']:.4g})")
        out.summary.append(f"  {c['claim']}: {val}: {c['verdict']}")
    return out


STUDY = register(Study(NAME, "The paper's Sec. 5 case in one run: every reported number beside jaxtraj's, with verdicts",
              {**common_schema(NAME), **SCHEMA}, run, check))
