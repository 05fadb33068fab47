"""Study ``split_sweep``: peaks of the three-stage move against the split ratio.

Section 5 of the paper reports the maximum acceleration of its move at one
split ratio (Fig. 4) and, after its search, at another (Fig. 5); the values are
in :mod:`jaxtraj.paper_values`. This study evaluates the exact peaks of the
three-stage move over a dense grid of split ratios in one compiled, vmapped
call, puts the paper's reported values beside ours (with verdicts computed
from the two), compares the profile families, and draws the paper's Fig. 4.
"""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd

from jaxtraj import batch as BT
from jaxtraj import build as B
from jaxtraj import paper_values as PV
from jaxtraj import plots, profile, status
from jaxtraj import specs as S
from jaxtraj.config import Field, axis_values
from jaxtraj.study import paper_comparison as PC
from jaxtraj.study.base import Study, StudyOutput, check_envelope, chunks_read_back, common_schema, register
from jaxtraj.tables import column_units, with_status_names

NAME = "split_sweep"

SCHEMA = {
    "move": {
        "duration": Field("float", PV.DURATION, lo=0.0, lo_open=True, doc="x3 [s]"),
        "distance": Field("float", PV.DISTANCE, doc="y3 [mm]; negative: mirrored move"),
        "shape": Field("float", profile.DEFAULT_SHAPE, lo=0.0, hi=1.0, lo_open=True,
                       doc="ramp shape sigma: y1 = sigma * v * x1"),
    },
    "sweep": {
        "split": Field("axis", lo=0.0, hi=0.5, lo_open=True, doc="split ratios w = x1/x3"),
        "chunk": Field("int", 4096, lo=1, hi=10_000_000, doc="rows per compiled call"),
    },
    "figure": {
        "samples": Field("int", 2001, lo=11, hi=1_000_000, doc="time samples of the curves"),
    },
}


def peaks_table(cfg, progress: bool = True):
    """Peaks of every split ratio: the builder's ``peaks`` output over a
    ``move.split`` axis (infeasible rows get NaN and a status flag)."""
    move = cfg["move"]
    base = _base(cfg)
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


def _paper_table(cfg, sweep_df, tol: float = PC.TOLERANCE):
    T, D, shape = cfg["move"]["duration"], cfg["move"]["distance"], cfg["move"]["shape"]
    w0, w1 = PV.SPLIT, PV.OPTIMISED_SPLIT
    p0, p1 = PV.PEAK_ACCELERATION, PV.OPTIMISED_PEAK_ACCELERATION
    a0 = _peak_at(T, D, w0, shape)
    a1 = _peak_at(T, D, w1, shape)
    ok = sweep_df[sweep_df["status"] == status.OK]
    best = ok.loc[ok["peak_acceleration"].idxmin()] if len(ok) else None

    rows = [
        {
            "quantity": "peak acceleration before optimisation [mm/s^2]",
            "unit": "mm/s^2",
            "split": w0,
            "paper": p0,
            "jaxtraj": a0,
            "difference_pct": PC.difference_pct(p0, a0),
        },
        {
            "quantity": "peak acceleration after optimisation [mm/s^2]",
            "unit": "mm/s^2",
            "split": w1,
            "paper": p1,
            "jaxtraj": a1,
            "difference_pct": PC.difference_pct(p1, a1),
        },
        {
            "quantity": "reduction [%]",
            "unit": "%",
            "split": w1,
            "paper": 100.0 * (1 - p1 / p0),
            "jaxtraj": 100.0 * (1 - a1 / a0),
            "difference_pct": PC.difference_pct(100.0 * (1 - p1 / p0), 100.0 * (1 - a1 / a0)),
        },
    ]
    if best is not None:
        rows.append(
            {
                "quantity": "lowest peak acceleration in this sweep [mm/s^2]",
                "unit": "mm/s^2",
                "split": float(best["split"]),
                "paper": float("nan"),
                "jaxtraj": float(best["peak_acceleration"]),
                "difference_pct": float("nan"),
            }
        )
    df = pd.DataFrame(rows)
    ramp = "symmetric ramp" if shape == profile.DEFAULT_SHAPE else f"ramp shape {shape:g}"
    notes = [
        f"Move: duration {T:g} s, distance {D:g} mm, ramp shape {shape:g} ({profile.DEFAULT_SHAPE:g} = symmetric "
        "ramp, y1 = v x1 / 2)."
        + ("" if (T, D) == (PV.DURATION, PV.DISTANCE) else
           f" This is not the paper's move (x3 = {PV.DURATION:g} s, y3 = {PV.DISTANCE:g} mm): the paper column "
           "holds its values for that move, so the verdicts below compare different moves."),
    ]
    # what the sweep shows about the family, from the sweep's own rows
    acc = ok.sort_values("split")["peak_acceleration"].to_numpy()
    split_ok = ok.sort_values("split")["split"].to_numpy()
    family = []
    if shape == profile.DEFAULT_SHAPE and len(acc) and abs(D) > 0:
        closed = 1.5 * abs(D) / (T**2 * split_ok * (1 - split_ok))
        dev = float(np.max(np.abs(acc - closed) / closed))
        family.append("For the symmetric ramp the peak acceleration has the closed form 1.5 y3 / (x3^2 w (1 - w)) "
                      "(velocity v = y3 / (x3 (1 - w)) reached in x1 = w x3 with the smooth-step peak 1.5 v / x1); "
                      + (f"the sweep agrees with it to {dev:.1e} relative." if dev <= PC.FORMULA_RTOL else
                         f"the sweep differs from it by up to {dev:.1e} relative."))
    if len(acc) > 1:
        if np.all(np.diff(acc) < 0):
            family.append(f"Over this sweep it falls monotonically towards w = {split_ok[-1]:g}")
        elif np.all(np.diff(acc) > 0):
            family.append(f"Over this sweep it rises monotonically from w = {split_ok[0]:g}")
        else:
            family.append("Over this sweep it is not monotonic")
        bv, bw = float(best["peak_acceleration"]), float(best["split"])
        if PC.agrees(bv, a1, tol):
            family[-1] += (f"; at w = {w1:g} ({a1:.2f} mm/s^2) it is within {100 * tol:g} % of the sweep's lowest "
                           f"value ({bv:.2f} mm/s^2 at w = {bw:.4g}).")
        else:
            family[-1] += (f", so w = {w1:g} ({a1:.2f} mm/s^2) is not a minimiser of this family: the sweep's lowest "
                           f"value is {bv:.2f} mm/s^2 at w = {bw:.4g}.")
    if family:
        notes.append(" ".join(family))
    notes.append(
        f"The value at w = {w0:g} is {PC.relative_text(p0, a0, tol)}. The paper's {p1:g} mm/s^2 at w = {w1:g} is "
        f"{PC.relative_text(p1, a1, tol)} by the three-stage move with the {ramp}: it gives the value in the "
        "jaxtraj column. The paper's search also moves y1 and y2 (the ramp shape), which this sweep holds fixed; "
        "the knot search of the optimisation study examines that.")
    return df, notes, a0


def _families(cfg):
    T, D = cfg["move"]["duration"], cfg["move"]["distance"]
    w0, w_end = PV.SPLIT, PC.NO_CRUISE_SPLIT
    fams = {
        "cubic (eqs 2-6)": profile.cubic(T, D),
        "quintic, rest to rest": profile.quintic(T, D),
        f"trapezoid (w = {w0:g})": profile.trapezoid(T, D, w0),
        f"three-stage (w = {w0:g})": profile.three_stage_split(T, D, w0, cfg["move"]["shape"]),
        f"three-stage (w = {w_end:g})": profile.three_stage_split(T, D, w_end, cfg["move"]["shape"]),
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


def check(cfg: dict, source: str) -> None:
    check_envelope(cfg["move"]["duration"], cfg["move"]["distance"], source, ("move.duration", "move.distance"))
    n = len(cfg["sweep"]["split"])
    BT.check_size(n, 1, BT.output_columns(_base(cfg), B.Outputs(peaks=True)), f"{source}: sweep.split")
    # every split the run builds passes the specs' checks (the shortest ramp of the study's precision), named
    # as this file names it: the run had refused a split of 1e-12 in float32 after --check passed, as
    # "axes.move.split"
    show = lambda d: "sweep.split" if d == "move.split" else d  # noqa: E731
    S.check(_base(cfg), source, display=show, rows={"move.split": axis_values(cfg["sweep"]["split"])},
            row_name="a row of the sweep", precision=cfg["precision"], row_display=show)


def _base(cfg) -> S.Specs:
    move = cfg["move"]
    return S.parse({"move": {"duration": move["duration"], "distance": move["distance"], "shape": move["shape"]}},
                   checks=False)


def run(cfg: dict, progress: bool = True):
    move = cfg["move"]
    before = chunks_read_back()
    res = peaks_table(cfg, progress)
    read_back = chunks_read_back() - before
    df = res.table
    out = StudyOutput()
    n_flagged = int((df["status"] != status.OK).sum())
    out.tables["peaks_vs_split"] = (
        with_status_names(df),
        [
            f"{len(df)} split ratios in one compiled call ({res.n_chunks} chunks of {res.chunk}); "
            f"{n_flagged} rows flagged (status != 0) and left out of the figure.",
            "acceleration_per_bound = peak acceleration / (4 y3 / x3^2), the bang-bang bound; "
            "NaN for a zero distance.",
        ],
        column_units(df, units={"accel_time": "s"}),
    )
    paper_df, paper_notes, a0 = _paper_table(cfg, df)
    out.tables["paper_comparison"] = (paper_df, paper_notes, PC.COLUMN_UNITS)
    fam_df, fam_notes, fams = _families(cfg)
    out.tables["families"] = (fam_df, fam_notes, column_units(fam_df))

    w0, w1 = PV.SPLIT, PV.OPTIMISED_SPLIT
    out.figures["peaks_vs_split"] = plots.peaks_vs_split(
        df["split"].to_numpy(),
        df["peak_velocity"].to_numpy(),
        df["peak_acceleration"].to_numpy(),
        df["peak_jerk"].to_numpy(),
        marks=[
            (f"paper, w = {w0:g}", w0, PV.PEAK_ACCELERATION, "rx"),
            (f"paper, w = {w1:g}", w1, PV.OPTIMISED_PEAK_ACCELERATION, "r+"),
            # a marker and a colour per point, so that each legend entry names one point
            (f"jaxtraj, w = {w0:g}", w0, a0, "ko"),
            (f"jaxtraj, w = {w1:g}", w1, float(paper_df["jaxtraj"][1]), "ms"),
        ],
        title=f"Three-stage move, x3 = {move['duration']:g} s, y3 = {move['distance']:g} mm",
    )
    t = np.linspace(0.0, move["duration"], cfg["figure"]["samples"])
    p0 = profile.three_stage_split(move["duration"], move["distance"], w0, move["shape"])
    s = _evaluate_jit(p0, t)
    kn = profile.knots_of(p0)
    out.figures[f"fig4_profile_w{w0:g}"] = plots.profile_curves(
        t,
        {f"w = {w0:g}": (np.asarray(s.position), np.asarray(s.velocity), np.asarray(s.acceleration))},
        title=f"Paper Fig. 4: three-stage move at w = {w0:g} (peak |a| = {a0:.1f} mm/s$^2$)",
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
    # a resumed run's seconds are of the chunks it ran, not of every row: no rate (as base.rate_text)
    timing = (f"resumed: {read_back} of the {res.n_chunks} chunks read back, the rest run in {res.run_s:.3f} s "
              "(no rate: the seconds are of a share)" if read_back else f"run {res.run_s:.3f} s ({rate:.3g} rows/s)")
    out.summary = [
        f"{len(df)} split ratios: compile {res.compile_s:.2f} s, {timing}",
        f"peak acceleration at w = {w0:g}: {a0:.2f} mm/s^2 (paper {PV.PEAK_ACCELERATION:g})",
        f"peak acceleration at w = {w1:g}: {paper_df['jaxtraj'][1]:.2f} mm/s^2 "
        f"(paper {PV.OPTIMISED_PEAK_ACCELERATION:g})",
    ]
    return out


STUDY = register(Study(NAME, "peaks of the three-stage move against the split ratio (paper Sec. 5, Fig. 4)",
              {**common_schema(NAME), **SCHEMA}, run, check))
