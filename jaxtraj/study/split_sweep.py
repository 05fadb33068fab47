"""Study ``split_sweep``: peaks of the three-stage move against the split ratio.

Section 5 of the paper: x3 = 2 s, y3 = 120 mm; at w = 0.21 the paper reports a
maximum acceleration of 270 mm/s^2 (Fig. 4) and, after its search, 200 mm/s^2
at w = 0.305 (Fig. 5). This study evaluates the exact peaks of the symmetric
three-stage move over a dense grid of split ratios in one compiled, vmapped
call, puts the paper's reported values beside ours, compares the profile
families, and draws the paper's Fig. 4.
"""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd

from jaxtraj import batch as BT
from jaxtraj import build as B
from jaxtraj import plots, profile, status
from jaxtraj import specs as S
from jaxtraj.config import Field, axis_values
from jaxtraj.study.base import Study, StudyOutput, register, common_schema

NAME = "split_sweep"

SCHEMA = {
    "move": {
        "duration": Field("float", 2.0, lo=0.0, lo_open=True, doc="x3 [s]"),
        "distance": Field("float", 120.0, doc="y3 [mm]; negative: mirrored move"),
        "shape": Field("float", profile.DEFAULT_SHAPE, lo=0.0, hi=1.0, lo_open=True,
                       doc="ramp shape sigma: y1 = sigma * v * x1"),
    },
    "sweep": {
        "split": Field("axis", lo=0.0, hi=0.5, lo_open=True, doc="split ratios w = x1/x3"),
        "chunk": Field("int", 4096, lo=1, hi=10_000_000, doc="rows per compiled call"),
    },
    "paper": {
        "split": Field("float", 0.21, lo=0.0, hi=0.5, lo_open=True),
        "peak_acceleration": Field("float", 270.0, lo=0.0),
        "optimised_split": Field("float", 0.305, lo=0.0, hi=0.5, lo_open=True),
        "optimised_peak_acceleration": Field("float", 200.0, lo=0.0),
    },
    "figure": {
        "samples": Field("int", 2001, lo=11, hi=1_000_000, doc="time samples of the curves"),
    },
}


def peaks_table(cfg, progress: bool = True):
    """Peaks of every split ratio: the builder's ``peaks`` output over a
    ``move.split`` axis (infeasible rows get NaN and a status flag)."""
    move = cfg["move"]
    base = S.parse({"move": {"duration": move["duration"], "distance": move["distance"], "shape": move["shape"]}},
                   checks=False)
    splits = axis_values(cfg["sweep"]["split"])
    res = BT.run(base, {"move.split": splits}, B.Outputs(peaks=True), precision=cfg["precision"],
                 chunk=cfg["sweep"]["chunk"], progress=progress, desc=NAME)
    t = res.table.rename(columns=lambda c: c.removeprefix("peaks.").removeprefix("move."))
    ok = t["status"].to_numpy() == status.OK
    T, D = move["duration"], move["distance"]
    scale = abs(D) / T**2
    with np.errstate(invalid="ignore", divide="ignore"):
        # a ratio: undefined (NaN) for a zero distance, see the table notes
        t["acceleration_per_bound"] = t["peak_acceleration"] / (4 * scale if scale > 0 else np.nan)
    t["accel_time"] = np.where(ok, t["split"] * T, np.nan)
    cols = ["split", "accel_time", "acceleration_per_bound", "cruise_velocity", "peak_acceleration", "peak_jerk",
            "peak_velocity", "status"]
    return res._replace(table=t[cols])


# single profiles (paper points, families, curves) are jitted too: eager JAX
# would compile every primitive on its own
_peak_at_jit = jax.jit(lambda T, D, w, s: profile.peak_acceleration(profile.three_stage_split(T, D, w, s)))
_peaks_jit = jax.jit(profile.peaks)
_evaluate_jit = jax.jit(profile.evaluate)


def _peak_at(T, D, w, shape):
    profile.three_stage_split(T, D, w, shape)  # host-side checks of the concrete values
    return float(_peak_at_jit(T, D, w, shape))


def _paper_table(cfg, sweep_df):
    T, D, shape = cfg["move"]["duration"], cfg["move"]["distance"], cfg["move"]["shape"]
    pp = cfg["paper"]
    a0 = _peak_at(T, D, pp["split"], shape)
    a1 = _peak_at(T, D, pp["optimised_split"], shape)
    ok = sweep_df[sweep_df["status"] == status.OK]
    best = ok.loc[ok["peak_acceleration"].idxmin()] if len(ok) else None

    def pct(ours, paper):
        return 100.0 * (ours - paper) / paper if paper else float("nan")

    rows = [
        {
            "quantity": "peak acceleration before optimisation [mm/s^2]",
            "split": pp["split"],
            "paper": pp["peak_acceleration"],
            "jaxtraj": a0,
            "difference_pct": pct(a0, pp["peak_acceleration"]),
        },
        {
            "quantity": "peak acceleration after optimisation [mm/s^2]",
            "split": pp["optimised_split"],
            "paper": pp["optimised_peak_acceleration"],
            "jaxtraj": a1,
            "difference_pct": pct(a1, pp["optimised_peak_acceleration"]),
        },
        {
            "quantity": "reduction [%]",
            "split": pp["optimised_split"],
            "paper": 100.0 * (1 - pp["optimised_peak_acceleration"] / pp["peak_acceleration"]),
            "jaxtraj": 100.0 * (1 - a1 / a0),
            "difference_pct": float("nan"),
        },
    ]
    if best is not None:
        rows.append(
            {
                "quantity": "lowest peak acceleration in this sweep [mm/s^2]",
                "split": float(best["split"]),
                "paper": float("nan"),
                "jaxtraj": float(best["peak_acceleration"]),
                "difference_pct": float("nan"),
            }
        )
    df = pd.DataFrame(rows)
    notes = [
        f"Move: duration {T:g} s, distance {D:g} mm, ramp shape {shape:g} (0.5 = symmetric ramp, "
        "y1 = v x1 / 2).",
        "For the symmetric ramp the peak acceleration has the closed form 1.5 y3 / (x3^2 w (1 - w)) "
        "(velocity v = y3 / (x3 (1 - w)) reached in x1 = w x3 with the smooth-step peak 1.5 v / x1); "
        "it falls monotonically towards w = 0.5, so w = 0.305 is not a minimiser of this family.",
        "The value at w = 0.21 agrees with the paper to within its rounding. The paper's 200 mm/s^2 "
        "at w = 0.305 is not reproduced by the symmetric three-stage move: it gives the value in the "
        "jaxtraj column. The paper's search also moves y1 and y2 (the ramp shape), which this sweep "
        "holds fixed; the knot search of the optimisation study examines that.",
    ]
    return df, notes, a0


def _families(cfg):
    T, D = cfg["move"]["duration"], cfg["move"]["distance"]
    w0 = cfg["paper"]["split"]
    fams = {
        "cubic (eqs 2-6)": profile.cubic(T, D),
        "quintic, rest to rest": profile.quintic(T, D),
        f"trapezoid (w = {w0:g})": profile.trapezoid(T, D, w0),
        f"three-stage (w = {w0:g})": profile.three_stage_split(T, D, w0, cfg["move"]["shape"]),
        "three-stage (w = 0.5)": profile.three_stage_split(T, D, 0.5, cfg["move"]["shape"]),
    }
    bound = 4 * abs(D) / T**2
    rows = []
    for name, p in fams.items():
        pk = _peaks_jit(p)
        rows.append(
            {
                "family": name,
                "peak_velocity": float(pk.velocity),
                "peak_acceleration": float(pk.acceleration),
                "peak_jerk": float(pk.jerk),
                "acceleration_per_bound": float(pk.acceleration) / bound if bound > 0 else float("nan"),
            }
        )
    notes = [
        f"Bound: the bang-bang move needs at least 4 y3 / x3^2 = {bound:g} mm/s^2 "
        "(acceleration_per_bound = peak acceleration / that bound).",
        "peak_jerk = inf: the acceleration jumps (at rest for the cubic, at the stage changes for the "
        "trapezoid), so the jerk is impulsive.",
    ]
    return pd.DataFrame(rows), notes, fams


def run(cfg: dict, progress: bool = True):
    move = cfg["move"]
    res = peaks_table(cfg, progress)
    df = res.table
    out = StudyOutput()
    n_flagged = int((df["status"] != status.OK).sum())
    out.tables["peaks_vs_split"] = (
        df,
        [
            f"{len(df)} split ratios in one compiled call ({res.n_chunks} chunks of {res.chunk}); "
            f"{n_flagged} rows flagged (status != 0) and left out of the figure.",
            "acceleration_per_bound = peak acceleration / (4 y3 / x3^2), the bang-bang bound; "
            "NaN for a zero distance.",
        ],
    )
    paper_df, paper_notes, a0 = _paper_table(cfg, df)
    out.tables["paper_comparison"] = (paper_df, paper_notes)
    fam_df, fam_notes, fams = _families(cfg)
    out.tables["families"] = (fam_df, fam_notes)

    pp = cfg["paper"]
    out.figures["peaks_vs_split"] = plots.peaks_vs_split(
        df["split"].to_numpy(),
        df["peak_velocity"].to_numpy(),
        df["peak_acceleration"].to_numpy(),
        df["peak_jerk"].to_numpy(),
        marks=[
            (f"paper, w = {pp['split']:g}", pp["split"], pp["peak_acceleration"], "rx"),
            (f"paper, w = {pp['optimised_split']:g}", pp["optimised_split"],
             pp["optimised_peak_acceleration"], "r+"),
            (f"jaxtraj, w = {pp['split']:g}", pp["split"], a0, "k."),
            (f"jaxtraj, w = {pp['optimised_split']:g}", pp["optimised_split"],
             float(paper_df["jaxtraj"][1]), "k."),
        ],
        title=f"Three-stage move, x3 = {move['duration']:g} s, y3 = {move['distance']:g} mm",
    )
    t = np.linspace(0.0, move["duration"], cfg["figure"]["samples"])
    p21 = profile.three_stage_split(move["duration"], move["distance"], pp["split"], move["shape"])
    s = _evaluate_jit(p21, t)
    kn = profile.knots_of(p21)
    out.figures["fig4_profile_w0.21" if pp["split"] == 0.21 else "fig4_profile"] = plots.profile_curves(
        t,
        {f"w = {pp['split']:g}": (np.asarray(s.position), np.asarray(s.velocity), np.asarray(s.acceleration))},
        title=f"Paper Fig. 4: three-stage move at w = {pp['split']:g} (peak |a| = {a0:.1f} mm/s$^2$)",
        knots=(float(kn.t1), float(kn.t2)),
    )
    curves = {}
    for name, p in fams.items():
        sm = _evaluate_jit(p, t)
        curves[name] = (np.asarray(sm.position), np.asarray(sm.velocity), np.asarray(sm.acceleration))
    out.figures["families"] = plots.profile_curves(t, curves, title="Profile families, same move")

    out.timings = {"compile": round(res.compile_s, 4), "run": round(res.run_s, 4)}
    out.counts = {"rows": int(len(df)), "flagged": n_flagged}
    rate = len(df) / res.run_s if res.run_s > 0 else float("inf")
    out.summary = [
        f"{len(df)} split ratios: compile {res.compile_s:.2f} s, run {res.run_s:.3f} s ({rate:.3g} rows/s)",
        f"peak acceleration at w = {pp['split']:g}: {a0:.2f} mm/s^2 (paper {pp['peak_acceleration']:g})",
        f"peak acceleration at w = {pp['optimised_split']:g}: {paper_df['jaxtraj'][1]:.2f} mm/s^2 "
        f"(paper {pp['optimised_peak_acceleration']:g})",
    ]
    return out


STUDY = register(Study(NAME, "peaks of the three-stage move against the split ratio (paper Sec. 5, Fig. 4)",
              {**common_schema(NAME), **SCHEMA}, run))
