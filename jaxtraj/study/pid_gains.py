"""Study ``pid_gains``: the paper's servo tracking its plans with a discrete PID
over a grid of gains (Section 4, Fig. 6).

For the paper's plant (eq. 37) and two plans of the paper's move, the w = 0.21
profile and the optimised one of the acceleration study, every (Kp, Ki, Kd)
of a grid runs the closed loop in one compiled, vmapped call; each row also
gets its closed-loop spectral radius. Tables give the best gains by RMS and by
maximum tracking error; figures show RMS error over (Kp, Kd) at the best Ki,
and planned against tracked position, velocity and acceleration for the best
gains (the paper's Fig. 6, PID part).
"""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd

from jaxtraj import batch as BT
from jaxtraj import build as B
from jaxtraj import closed_loop as CL
from jaxtraj import pid as PID
from jaxtraj import plant as Pl
from jaxtraj import plots, profile, status
from jaxtraj import specs as S
from jaxtraj.config import Axis, Field, axis_values
from jaxtraj.study.base import (Study, StudyOutput, chunks_read_back, check_plans, common_schema, each_value,
                                plan_label, plans_schema, rate_text, register, splits_repeat)
from jaxtraj.tables import column_units, with_status_names
from jaxtraj.sweep import float_dtype
from jaxtraj.sweep import grid as make_grid

NAME = "pid_gains"

_PLANS = plans_schema(PID.FORMS)
SCHEMA = {
    "move": _PLANS["move"],
    "loop": {
        **_PLANS["loop"],
        "discretization": Field("str", "zoh", choices=Pl.METHODS),
        "u_limit": Field("float", 0.0, lo=0.0, doc="voltage limit |u| <= u_limit [V]; 0: none (the paper)"),
        "antiwindup": Field("str", "none", choices=PID.ANTIWINDUP, doc="with a voltage limit"),
    },
    "plant": {  # plant-parameter sets, multipliers of the paper's values (swept with the gains); include 1.0,
        # the nominal plant of the best-gain tables and the figures
        "inertia_scale": Field("axis", Axis(values=(1.0,)), lo=0.0, lo_open=True, doc="rotor inertia Bm"),
        "torque_scale": Field("axis", Axis(values=(1.0,)), lo=0.0, lo_open=True, doc="torque constant Am"),
    },
    "gains": {
        "kp": Field("axis", lo=0.0),
        "ki": Field("axis", lo=0.0),
        "kd": Field("axis", lo=0.0),
        "chunk": Field("int", 4096, lo=1, hi=10_000_000),
    },
}


def base_specs(cfg) -> S.Specs:
    """The specs every row shares (the swept fields are set per row)."""
    lp, mv = cfg["loop"], cfg["move"]
    return S.parse({"move": {"duration": mv["duration"], "distance": mv["distance"]},
                    "loop": {"dt": lp["dt"], "settle": lp["settle"]},
                    "plant": {"discretization": lp["discretization"]},
                    "controller": {"form": lp["form"], "u_limit": lp["u_limit"], "antiwindup": lp["antiwindup"]}},
                   checks=False)


#: the sweep's columns by dotted spec field, and the names this study's tables give them
_COLUMNS = {"move.split": "split", "move.shape": "shape", "plant.inertia_scale": "inertia_scale",
            "plant.torque_scale": "torque_scale", "controller.kp": "kp", "controller.ki": "ki", "controller.kd": "kd"}
OUTPUTS = B.Outputs(tracking=True, poles=True, margins=True)
#: the robustness criterion of the best-gain table: at least this gain margin (a factor) and phase margin [deg]
MIN_GAIN_MARGIN, MIN_PHASE_MARGIN = 2.0, 30.0


def plan_need(cfg, split, shape) -> float:
    """The peak voltage the plan itself needs on the nominal servo (its
    inverse-model feedforward, max over time), computed from the plan."""
    T, D = cfg["move"]["duration"], cfg["move"]["distance"]
    Hm, N1, _ = Pl.first_order(Pl.paper_servo())
    kv, ka = (float(x) for x in PID.inverse_model_feedforward(Hm, N1))
    t = np.linspace(0.0, T, 4001)
    smp = jax.device_get(_evaluate(profile.three_stage_split(T, D, split, shape), t))
    return float(np.max(np.abs(kv * np.asarray(smp.velocity) + ka * np.asarray(smp.acceleration))))


_evaluate = jax.jit(profile.evaluate)


def _robust(full: pd.DataFrame) -> pd.DataFrame:
    keys = ["split", "shape", "kp", "ki", "kd"]
    nominal = full.assign(_d=(full["inertia_scale"] - 1).abs() + (full["torque_scale"] - 1).abs())
    agg = full.groupby(keys, sort=False).agg(worst_rms_error=("rms_error", "max"), worst_max_error=("max_error", "max"),
                                            flagged=("status", lambda s: int((s != status.OK).sum())),
                                            plant_sets=("status", "size")).reset_index()
    nom = nominal.loc[nominal.groupby(keys, sort=False)["_d"].idxmin(), keys + ["rms_error"]]
    agg = agg.merge(nom.rename(columns={"rms_error": "nominal_rms_error"}), on=keys)
    eligible = agg[agg["flagged"] == 0]
    rows = [grp.loc[grp["worst_rms_error"].idxmin()] for _, grp in eligible.groupby(["split", "shape"], sort=False)]
    return pd.DataFrame(rows).reset_index(drop=True)


def _rms_cells(sl: pd.DataFrame) -> pd.DataFrame:
    """The RMS error of one gain slice (one Ki, one plan, the nominal plant)
    as a Kp x Kd grid, a flagged cell NaN. Every Kp and Kd of the grid is
    kept: ``pivot_table`` drops a row or column whose cells are all NaN, so the
    heatmaps had shown 133 of 500 cells and counted only the drawn ones
    flagged (56 where 423 were)."""
    return sl.pivot(index="kp", columns="kd", values="rms_error")


def check(cfg: dict, source: str) -> None:
    check_plans(cfg, source)
    n = len(cfg["move"]["splits"])
    for k in ("inertia_scale", "torque_scale"):
        n *= len(cfg["plant"][k])
    for k in ("kp", "ki", "kd"):
        n *= len(cfg["gains"][k])
    BT.check_size(n, 7, BT.output_columns(base_specs(cfg), OUTPUTS), f"{source}: the gain grid")
    # every row the run builds passes the specs' checks across fields, here (and for --check), named by this
    # file's keys, as the montecarlo kind does; the run had refused them after --check passed, naming at.* keys
    rows = {k: np.asarray(axis_values(cfg[sec][key]), float) for k, (sec, key) in _GRID_KEYS.items()}
    def named(d):
        return _FILE_KEYS.get(d, d)

    S.check(base_specs(cfg), source, display=named, rows=each_value(rows),
            row_name="a row of the plans, plants and gains", precision=cfg["precision"], row_display=named)


#: the grid's spec fields by this file's section and key
_GRID_KEYS = {"move.split": ("move", "splits"), "move.shape": ("move", "shapes"),
              "plant.inertia_scale": ("plant", "inertia_scale"), "plant.torque_scale": ("plant", "torque_scale"),
              "controller.kp": ("gains", "kp"), "controller.ki": ("gains", "ki"), "controller.kd": ("gains", "kd")}
#: a spec field by this study file's key, for the messages
_FILE_KEYS = {**{k: f"{sec}.{key}" for k, (sec, key) in _GRID_KEYS.items()}, "controller.form": "loop.form",
              "controller.u_limit": "loop.u_limit", "controller.antiwindup": "loop.antiwindup",
              "plant.discretization": "loop.discretization"}


def run(cfg: dict, progress: bool = True) -> StudyOutput:
    out = StudyOutput()
    base = base_specs(cfg)
    st = B.static_of(base)
    splits, shapes = axis_values(cfg["move"]["splits"]), axis_values(cfg["move"]["shapes"])
    g = make_grid({"plan": np.arange(len(splits), dtype=np.int32),
                   "inertia_scale": axis_values(cfg["plant"]["inertia_scale"]),
                   "torque_scale": axis_values(cfg["plant"]["torque_scale"]), "kp": axis_values(cfg["gains"]["kp"]),
                   "ki": axis_values(cfg["gains"]["ki"]), "kd": axis_values(cfg["gains"]["kd"])})
    rows = {"move.split": splits[g["plan"]], "move.shape": shapes[g["plan"]], "plant.inertia_scale": g["inertia_scale"],
            "plant.torque_scale": g["torque_scale"], "controller.kp": g["kp"], "controller.ki": g["ki"],
            "controller.kd": g["kd"]}
    before = chunks_read_back()
    res = BT.run(base, rows, OUTPUTS, precision=cfg["precision"], chunk=cfg["gains"]["chunk"], progress=progress,
                 desc=NAME)
    read_back = chunks_read_back() - before
    # this study's tables keep their short column names (split, kp, rms_error, ...)
    res = res._replace(table=res.table.rename(columns=lambda c: _COLUMNS.get(c, c.removeprefix("tracking."))))
    df = res.table
    inertia, torque = (axis_values(cfg["plant"][k]) for k in ("inertia_scale", "torque_scale"))
    n_plants = len(inertia) * len(torque)
    n_gain_sets = len(df) // (len(splits) * n_plants)
    steps = len(df) * st.n_steps
    # the nominal plant (scales nearest 1) for the best-gain tables and the figures
    nom_i, nom_t = inertia[np.argmin(np.abs(inertia - 1))], torque[np.argmin(np.abs(torque - 1))]
    full, df = df, df[(df["inertia_scale"] == nom_i) & (df["torque_scale"] == nom_t)]
    lim = cfg["loop"]["u_limit"]
    limit_text = (f"voltage limit +-{lim:g} V (anti-windup {cfg['loop']['antiwindup']})" if lim > 0
                  else "no voltage limit")
    out.tables["gains"] = (with_status_names(full), [
        f"{n_gain_sets} gain sets x {len(splits)} plans x {n_plants} plant sets (inertia_scale, torque_scale: "
        f"multipliers of the paper's Bm and Am), {st.n_steps} steps of {cfg['loop']['dt']:g} s each, "
        f"{cfg['loop']['form']} PID, {cfg['loop']['discretization']} plant, {limit_text}. status: 0 ok, 3 diverged "
        "(metrics NaN), 4 unstable by its poles but not yet past 1000 x the distance by the end of the run (metrics "
        "kept, finite but meaningless; excluded from the best-gain tables and blank in the heatmaps). "
        "spectral_radius < 1 (stable): the sampled closed loop is stable by its poles; the share of rows on which "
        "the poles agree with the simulation (unstable <=> diverged) is in manifest.json (counts). gain_margin (1/|L| at "
        "the phase crossover nearest 1 on a log scale, as python-control picks it, Nyquist's z = -1 among them where L "
        "is negative there, which python-control leaves out; inf: none; below 1 a lower margin: "
        "the loop goes unstable when the gains fall by that factor) and phase_margin [deg] of the sampled open loop "
        "L = C G; poles and margins are those of the linear loop (no saturation).",
        f"{rate_text(steps, res, read_back)} (with the poles and margins of every gain set).",
    ], column_units(full))
    best_rows = []
    robust = (f"rms_error, GM >= {MIN_GAIN_MARGIN:g} (or a lower GM <= 1/{MIN_GAIN_MARGIN:g}) and "
              f"PM >= {MIN_PHASE_MARGIN:g} deg")
    for (w, s), grp in df.groupby(["split", "shape"], sort=False):
        ok = grp[grp["status"] == status.OK]
        # the gain margin as a factor either way (tune.margin_factor): below 1 it is a lower margin
        factor = np.exp(np.abs(np.log(ok["gain_margin"].to_numpy(float))))
        margin_ok = ok[(factor >= MIN_GAIN_MARGIN) & (ok["phase_margin"].to_numpy(float) >= MIN_PHASE_MARGIN)]
        for by, pool, col in (("rms_error", ok, "rms_error"), ("max_error", ok, "max_error"),
                              (robust, margin_ok, "rms_error")):
            if pool.empty:
                continue
            b = pool.loc[pool[col].idxmin()]
            best_rows.append({"split": w, "shape": s, "best_by": by, "kp": b["kp"], "ki": b["ki"], "kd": b["kd"],
                              "rms_error": b["rms_error"], "max_error": b["max_error"],
                              "final_error": b["final_error"], "peak_control": b["peak_control"],
                              "saturated_share": b["saturated_share"], "spectral_radius": b["spectral_radius"],
                              "gain_margin": b["gain_margin"], "phase_margin": b["phase_margin"],
                              "stable_share": float((grp["status"] == 0).mean()),
                              "diverged": int((grp["status"] == status.DIVERGED).sum()),
                              "unstable": int((grp["status"] == status.UNSTABLE).sum())})
    best = pd.DataFrame(best_rows)
    margins = (f"a gain margin of at least {MIN_GAIN_MARGIN:g} ({20 * np.log10(MIN_GAIN_MARGIN):.0f} dB; as a factor "
               f"either way, a lower margin at most 1/{MIN_GAIN_MARGIN:g}) and a phase margin of at least "
               f"{MIN_PHASE_MARGIN:g} deg")
    if lim > 0:
        best_note = (f"Best gains of the grid per plan with the voltage limited to +-{lim:g} V (anti-windup "
                     f"{cfg['loop']['antiwindup']}), by RMS and by maximum tracking error over the move and the "
                     f"settling time after it, and by RMS among gain sets with {margins}. Compare with "
                     "results/pid_gains/ (no limit): the limit caps what high gains can do once the demand exceeds "
                     "the supply.")
    else:
        best_note = ("Best gains of the grid per plan, by RMS and by maximum tracking error over the move and the "
                     f"settling time after it, and by RMS among gain sets with {margins} (a control engineer's "
                     "minimum). In this ideal loop (exact sensor, no computation delay, no voltage limit) tracking "
                     "improves with the gains "
                     "until the loop turns unstable, so the best gains by error alone sit at the grid's high-gain "
                     "edge with thin margins: the grid bounds this optimum, it does not locate an interior one. "
                     "Sensor noise (results/montecarlo/) or a voltage limit (results/pid_gains_limited/) changes "
                     "that. The plans' own need (peak voltage of the inverse-model feedforward on the nominal "
                     "servo): " + ", ".join(f"{plan_need(cfg, w, s):.1f} V at {plan_label(cfg, w, s)}"
                                         for w, s in zip(splits, shapes))
                     + ".")
    if n_plants > 1:
        best_note += (f" Rows of the nominal plant (inertia_scale {nom_i:g}, torque_scale {nom_t:g}); "
                      "robust_gains takes every plant set into account.")
    out.tables["best_gains"] = (best, [best_note], column_units(best))
    if n_plants > 1:
        rob = _robust(full)
        out.tables["robust_gains"] = (rob, [
            f"Per plan, the gain set whose worst RMS error over all {n_plants} plant sets (inertia_scale x "
            "torque_scale) is smallest; a gain set flagged on any plant set (diverged, or unstable by its poles: "
            "flagged counts them) is not eligible. worst_rms_error and worst_max_error over the plant sets, "
            "nominal_rms_error on the nominal plant."], column_units(rob))
    # the stability flag must agree with the simulation's divergence status
    # the poles against the simulation: unstable by the poles <=> the run left its bound (diverged)
    agree = float(((full["spectral_radius"] >= 1) == (full["status"] == status.DIVERGED)).mean())

    for (w, s), grp in df.groupby(["split", "shape"], sort=False):
        b = best[(best["split"] == w) & (best["shape"] == s) & (best["best_by"] == "rms_error")].iloc[0]
        sl = grp[grp["ki"] == b["ki"]]
        sl = sl.assign(rms_error=sl["rms_error"].where(sl["status"] == status.OK))  # flagged cells blank
        piv = _rms_cells(sl)
        # the shape in the name only where a split repeats (two plans' figures had had one name)
        name = f"rms_heatmap_w{w:g}" + (f"_shape{s:g}" if splits_repeat(cfg) else "")
        out.figures[name] = plots.heatmap(
            piv.columns.to_numpy(), piv.index.to_numpy(), piv.to_numpy(), xlabel="Kd [V s/mm]",
            ylabel="Kp [V/mm]", label="RMS tracking error [mm]",
            title=f"RMS error over (Kp, Kd) at Ki = {b['ki']:.4g}, plan {plan_label(cfg, w, s)}",
            mark=(b["kd"], b["kp"]), flagged="flagged: diverged or unstable by its poles (no RMS error)")

    t = None
    panels, styles = {}, {}
    for i, (_, b) in enumerate(best[best["best_by"] == "rms_error"].iterrows()):
        row = S.replace(base, {"move.split": float(b["split"]), "move.shape": float(b["shape"]),
                               **{f"controller.{k}": float(b[k]) for k in ("kp", "ki", "kd")}})
        _, _, tr = B.run_one(row, record="trajectory", dtype=float_dtype(cfg["precision"]))
        t = np.asarray(tr.t)
        vel = np.asarray(tr.velocity)
        acc = CL.step_acceleration(vel, cfg["loop"]["dt"])  # as its peak_acceleration metric takes it
        prof = profile.three_stage_split(cfg["move"]["duration"], cfg["move"]["distance"], float(b["split"]),
                                         float(b["shape"]))
        plan = _evaluate(prof, t)
        planned = f"plan, {plan_label(cfg, b['split'], b['shape'])}"
        tracked = (f"{plots.feedback_label('encoder')} (exact), {plan_label(cfg, b['split'], b['shape'])} "
                   f"(Kp {b['kp']:.3g}, Ki {b['ki']:.3g}, Kd {b['kd']:.3g})")
        panels[tracked] = (np.asarray(tr.position), vel, acc)
        panels[planned] = (np.asarray(plan.position), np.asarray(plan.velocity), np.asarray(plan.acceleration))
        # each plan dashed, drawn over its tracked curve (which would hide it), in a shade of its own
        styles[tracked] = {"color": f"C{i % 10}", "lw": 2.2}
        styles[planned] = {**plots.PLAN_STYLE, "color": ("k", "0.45")[i % 2]}
    out.figures["fig6_pid_tracking"] = plots.profile_curves(
        t, panels, styles=styles,
        # the limit is what tells the limited study's figure from the unlimited one's (a results review)
        title=f"Paper Fig. 6 (PID part): planned vs tracked, best gains by RMS error ({limit_text})")

    out.timings = {"compile": round(res.compile_s, 4), "run": round(res.run_s, 4)}
    out.counts = {"rows": int(len(full)), "diverged": int((full["status"] == status.DIVERGED).sum()),
                  "unstable": int((full["status"] == status.UNSTABLE).sum()),
                  "stability_agrees_with_simulation": agree}
    out.summary = [f"{len(full)} closed loops ({n_gain_sets} gain sets x {len(splits)} plans x {n_plants} plant sets): "
                   f"{rate_text(steps, res, read_back)}; "
                   f"{out.counts['diverged']} diverged; poles agree with the simulation on {100 * agree:.2f} %"]
    for _, b in best.iterrows():
        out.summary.append(f"  {plan_label(cfg, b['split'], b['shape'])}, best by {b['best_by']}: "
                           f"Kp {b['kp']:.4g}, Ki {b['ki']:.4g}, Kd {b['kd']:.4g}: RMS {b['rms_error']:.4g} mm, "
                           f"max {b['max_error']:.4g} mm")
    return out


STUDY = register(Study(NAME, "PID gain sweep on the paper's servo tracking plans of the paper's move (Sec. 4, Fig. 6)",
              {**common_schema(NAME), **SCHEMA}, run, check))
