"""Study kind ``sweep``: any spec field an axis, any output a column.

A study file names a base point (``[at]``, any spec field of
:mod:`jaxtraj.specs`), axes (``[axes]``: dotted float fields, each a list or
``{start, stop, num, log}``; crossed, except groups listed in ``zip``) and
what each row computes (``[outputs]``):

* ``peaks``: the exact peaks of the row's plan (Sec. 2);
* ``optimum = { method, form, starts }``: the least peak acceleration of the
  row's move, by the subsection search (Sec. 3), the optax gradient variant or
  the refined grid, with its knots, split, shape and peaks;
* ``tracking = { poles, margins }``: the closed-loop metrics of the row's
  loop (Sec. 4.2; the feedback path of ``sensor.feedback``, seed
  ``seeds.first``), with its poles and margins;
* ``montecarlo = { paths, metrics }``: over ``seeds.count`` noise seeds, the
  statistics (mean and 95 % CI) of each feedback path and the paired
  differences to the first path, on common random numbers.

Tables: ``rows`` (one row per axis point, columns named by the dotted field
or the metric, units in the Parquet metadata and the Markdown header), and
for ``montecarlo`` the long ``statistics`` and ``paired`` tables. Figures
follow from the axes (:func:`jaxtraj.plots.sweep`).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from jaxtraj import batch as BT
from jaxtraj import build as B
from jaxtraj import config as _config
from jaxtraj import feedback as FB
from jaxtraj import memory
from jaxtraj import montecarlo as MC
from jaxtraj import plots
from jaxtraj import specs as S
from jaxtraj import status as _status
from jaxtraj.config import ConfigError, Field
from jaxtraj.study import specfile as SF
from jaxtraj.study.base import Study, StudyOutput, common_schema, register
from jaxtraj.tables import with_metric_units, with_status_names

NAME = "sweep"

_F = Field
OUTPUTS_SCHEMA = {
    "peaks": {},
    "optimum": {
        "method": _F("str", "search", choices=("search", "adam", "lbfgs", "grid"), doc="how the optimum is found"),
        "form": _F("str", "symmetric", choices=("symmetric", "knots"), doc="decision variables (grid: symmetric)"),
        "starts": _F("int", 4, lo=1, hi=2**31 - 1, doc="random starts per row (the best is kept)"),
        "seed": _F("int", 0, lo=0, hi=2**31 - 1, doc="key of the starts"),
    },
    "tracking": {
        "poles": _F("bool", True, doc="closed-loop spectral radius and stability flag"),
        "margins": _F("bool", False, doc="gain and phase margins of the sampled open loop"),
    },
    "montecarlo": {
        "paths": _F("str_list", ("measurement", "ekf"), choices=S.FEEDBACKS, doc="feedback paths, each on the "
                    "same noise; differences are taken to the first"),
        "metrics": _F("str_list", ("rms_error", "max_error", "peak_control"),
                      choices=B.TRACKING_METRICS[:-1] + B.ESTIMATION_METRICS, doc="metrics summarised"),
    },
}
SCHEMA = {
    **common_schema(NAME),
    "chunk": _F("int", 4096, lo=1, hi=10_000_000, doc="rows per compiled call (with a Monte Carlo output, runs: rows x seeds, at most 2048)"),
    "at": "spec fields of the base point (see jaxtraj study --describe sweep)",
    "axes": "dotted float spec fields, each a list or {start, stop, num, log}",
    "zip": "groups of axes that move together, e.g. [[\"controller.kp\", \"controller.ki\"]]",
    "outputs": OUTPUTS_SCHEMA,
    "figures": {"metrics": _F("str_list", (), doc="columns drawn (default: the main metric of each output)")},
}

DEFAULT_FIGURES = {"peaks": ("peaks.peak_acceleration",), "optimum": ("optimum.peak_acceleration", "optimum.split"),
                   "tracking": ("tracking.rms_error", "tracking.max_error", "tracking.peak_control")}


def _outputs(raw, source) -> dict:
    if not isinstance(raw, dict) or not raw:
        what = "missing: the file has no [outputs] table" if raw is None else f"outputs = {raw!r}"
        raise ConfigError(f"{source}: {what}; it must name at least one of " + ", ".join(OUTPUTS_SCHEMA))
    off = [k for k, v in raw.items() if v is False]
    raw = {k: ({} if v is True else v) for k, v in raw.items() if v is not False}
    if not raw:  # as a missing [outputs]: a table of the axes alone computes nothing
        raise ConfigError(f"{source}: outputs: every output is off ({', '.join(f'{k} = false' for k in off)}); "
                          "it must name at least one of " + ", ".join(OUTPUTS_SCHEMA))
    SF.check_keys(raw, OUTPUTS_SCHEMA, source, "outputs.")
    out = {}
    for k, v in raw.items():
        out[k] = _config.validate(v, OUTPUTS_SCHEMA[k], source, f"outputs.{k}.")
    if "optimum" in out and out["optimum"]["method"] == "grid":
        if out["optimum"]["form"] != "symmetric":
            raise ConfigError(f"{source}: outputs.optimum.form = {out['optimum']['form']!r}: the grid covers the "
                              "symmetric form only")
        for k in ("starts", "seed"):  # as `optimize --method grid` refuses them: no input is silently ignored
            if k in raw["optimum"]:
                raise ConfigError(f"{source}: outputs.optimum.{k} = {raw['optimum'][k]!r}: the grid has no random "
                                  "starts (method = 'grid')")
    return out


def figure_columns(outputs: dict, feedback: str = "encoder") -> list[str]:
    """The metric columns the rows table of ``outputs`` holds (with the base
    point's ``sensor.feedback``), which ``[figures] metrics`` may name
    (checked before anything runs)."""
    cols = []
    if "peaks" in outputs:
        cols += [f"peaks.{m}" for m in B.PEAK_METRICS]
    if "optimum" in outputs:
        cols += [f"optimum.{m}" for m in B.OPTIMUM_METRICS]
    if "tracking" in outputs:
        t = outputs["tracking"]
        cols += [f"tracking.{m}" for m in (*B.TRACKING_METRICS, *(B.ESTIMATION_METRICS if feedback != "encoder" else ()),
                                           *(("spectral_radius", "stable") if t.get("poles") else ()),
                                           *(("gain_margin", "phase_margin") if t.get("margins") else ()))]
    if "montecarlo" in outputs:
        paths, metrics = outputs["montecarlo"]["paths"], outputs["montecarlo"]["metrics"]
        for p in paths:
            cols.append(f"montecarlo.{p}.flagged")
            cols += [f"montecarlo.{p}.{m}.{x}" for m in metrics for x in ("mean", "ci_lo", "ci_hi")]
            cols += [f"montecarlo.{p}.settling_time.unsettled"] if "settling_time" in metrics else []
        for p in paths[1:]:
            cols += [f"montecarlo.{p}-{paths[0]}.{m}.{x}" for m in metrics
                     for x in ("mean_diff", "ci_lo", "ci_hi", "relative")]
    return cols


def _check_figures(figs: dict, outputs: dict, base, axes, source: str) -> None:
    valid = figure_columns(outputs, base.sensor.feedback)
    for i, m in enumerate(figs["metrics"]):
        if m not in valid:
            # a column the tracking output holds when asked for: say how (the nearest name had been advised)
            flag = {"spectral_radius": "poles", "stable": "poles", "gain_margin": "margins",
                    "phase_margin": "margins"}.get(m.removeprefix("tracking.")) if m.startswith("tracking.") else None
            if flag and "tracking" in outputs:
                raise ConfigError(f"{source}: figures.metrics[{i}] = {m!r}: not a column of this sweep: the tracking "
                                  f"output holds it with outputs.tracking = {{ {flag} = true }}")
            hint = _config.did_you_mean(m, valid)
            raise ConfigError(f"{source}: figures.metrics[{i}] = {m!r}{hint}: not a metric column of this sweep's "
                              f"outputs ({', '.join(outputs)})")
        if why := SF.undefined(m, base, axes):  # a column of NaN on every row: a figure of nothing
            raise ConfigError(f"{source}: figures.metrics[{i}] = {m!r}: {why}, so no row has a value to draw")


def parse(raw: dict, source: str, quick: bool = False) -> dict:
    """Validate a ``sweep`` study file (nothing compiles)."""
    raw = SF.split_quick(raw, source, quick)
    SF.check_keys(raw, SCHEMA, source)
    common = _config.validate({k: raw[k] for k in ("study", "title", "description", "precision", "chunk")
                               if k in raw}, {k: SCHEMA[k] for k in ("study", "title", "description", "precision",
                                                                     "chunk")}, source)
    base = SF.parse_at(raw.get("at", {}), source, checks=False)  # checked on every row below (check_rows)
    axes = SF.parse_axes(raw.get("axes"), source)
    if both := sorted(S.given_fields(raw.get("at", {}), source) & set(axes)):
        # an axis sets the field on every row: the base value would be silently dropped
        raise ConfigError(f"{source}: at.{both[0]} and axes.{both[0]}: a field is either fixed (at) or swept "
                          "(axes), not both")
    given = {k: S.get(base, k) for k in S.given_fields(raw.get("at", {}), source)}
    given.update({k: None for k in axes})  # an axis is named, its values never built here (10^9 of them fit)
    S.check_split_given(base, given, source, display=lambda d: f"axes.{d}" if d in axes else f"at.{d}")
    zipped = SF.parse_zip(raw.get("zip"), axes, source)
    outputs = _outputs(raw.get("outputs"), source)
    figs = _config.validate(raw.get("figures", {}), SCHEMA["figures"], source, "figures.")
    _check_figures(figs, outputs, base, axes, source)
    n = SF.n_rows(axes, zipped)
    paths = tuple(outputs["montecarlo"]["paths"]) if "montecarlo" in outputs else ()
    # the first row's checks across fields (every axis at its first value) before any size or kernel is
    # worked out from the base point; every row's below
    # (each axis's first value read off its spec: an axis of 10^9 points is never built here)
    first = {k: np.array([a.values[0] if a.values is not None else a.start], dtype=float) for k, a in axes.items()}
    BT.check_rows(base, first, source, paths, common["precision"], optimum="optimum" in outputs,
                  given=set(S.given_fields(raw.get("at", {}), source)))
    # no field without an effect: the Monte Carlo paths read their own sensor, an optimum its caps
    S.check_needs(base, given, source, display=lambda d: f"axes.{d}" if d in axes else f"at.{d}", varied=set(axes),
                  paths=paths, optimum="optimum" in outputs)
    S.check_read(given, outputs, source, display=lambda d: f"axes.{d}" if d in axes else f"at.{d}")
    # the tables must fit the memory budget: checked from the axis sizes, before any row is built
    _check_size(base, outputs, n, len(axes), paths, common["precision"], source,
                step_axes=any(k in axes for k in _STEP_FIELDS))
    # every row's checks across fields, here, before anything compiles (and for --check)
    rows = BT.cross(SF.axis_arrays(axes), zipped)
    BT.check_rows(base, rows, source, paths, common["precision"], optimum="optimum" in outputs,
                  given=set(S.given_fields(raw.get("at", {}), source)))
    if paths:  # an estimation metric no path computes: every row NaN after the whole run (as sensitivity refuses)
        for i, m in enumerate(outputs["montecarlo"]["metrics"]):
            if m in FB.ESTIMATION_METRICS and not any(m in FB.DEFINED_METRICS[p] for p in paths):
                own = "; ".join(f"{p}: {', '.join(FB.DEFINED_METRICS[p]) or 'none'}" for p in paths)
                raise ConfigError(f"{source}: outputs.montecarlo.metrics[{i}] = {m!r}: none of the paths "
                                  f"{list(paths)!r} estimates it (their estimation metrics: {own}); the ekf and "
                                  "ekf_model paths estimate every one")
    S.check_paths_draw(base, paths, f"outputs.montecarlo.paths = {list(paths)!r}", source,
                       display=lambda d: f"axes.{d}" if d in axes else f"at.{d}", rows=rows)
    _check_longest_row(base, outputs, rows, paths, common["precision"], source)
    if ("montecarlo" in outputs or "tracking" in outputs) and base.move.plan.endswith(".json") and \
            {"move.duration", "move.distance"} & set(axes):
        raise ConfigError(f"{source}: at.move.plan = {base.move.plan!r}: a plan file holds one move; it cannot "
                          "be tracked over a move.duration or move.distance axis (use move.plan = 'optimum')")
    return {**common, "at": S.to_raw(base), "axes": SF.plain_axes(axes), "zip": zipped, "outputs": outputs,
            "figures": figs}


def _check_size(base, outputs: dict, n: int, n_axes: int, paths: tuple, precision: str, source: str,
                step_axes: bool) -> None:
    """The rows table (and the Monte Carlo runs) within the memory budget, from
    the axis sizes and the kernels' traced output columns; and one row's call
    at the base point, where every row runs its steps (``step_axes`` false)."""
    # the axes alone, before tracing anything: a floor (an axis of 10^9 points is refused at once)
    BT.check_size(n, n_axes, None, f"{source}: axes")
    det = _outputs_of(outputs)
    if det.peaks or det.optimum or det.tracking:
        cols, need = BT.one_row(base, det, precision)
        if not step_axes:  # a row too large alone is said as such (rows of other sizes: _check_longest_row)
            _check_call(need, det, B.static_of(base).n_steps, source)
        _check_beside(n, memory.table_row_bytes(8 * (n_axes + cols)), 0 if step_axes else need, f"{source}: axes")
    if paths:
        cols, need = BT.one_row(base, precision=precision, paths=paths)
        # the advice in the axes' rows, each run over every seed (it had counted rows x seeds: refused again)
        if not step_axes:
            _check_call(need, None, B.static_of(base).n_steps, source)
        _check_beside(n, memory.table_row_bytes(8 * (n_axes + 1 + cols)), 0 if step_axes else need,
                      f"{source}: axes x at.seeds.count = {n:,} x {base.seeds.count:,}", base.seeds.count)


def _check_beside(n: int, per_row: int, chunk: int, what: str, seeds: int = 0) -> None:
    """The table (``n`` rows of the axes of ``per_row`` bytes, each over ``seeds``
    seeds where a Monte Carlo output runs them) and ``chunk`` bytes beside it
    within the memory budget, with advice in what a user sets: the rows of the
    axes, or where not one fits, the seed count. ``chunk`` is the least chunk
    the run plans, two rows (:mod:`jaxtraj.sweep`; ``--check`` had passed a
    table that the run then refused beside it), taken as one row's call: the
    traced chunk of two rows estimates the same (316 KiB for the default
    tracking row; what two rows add is their outputs, a few values); 0 where
    each row's call is checked apart (step fields on an axis)."""
    per = max(seeds, 1)
    most = memory.largest_fitting(per_row * per, chunk)
    if most >= 1:
        advice = f"the largest row count of the axes that fits is {most:,}" + (
            f" (each over at.seeds.count = {seeds:,} seeds)" if seeds else "")
    elif seeds and (fit := memory.largest_fitting(per_row * n, chunk)) >= 1:
        advice = f"not one row of the axes fits with {seeds:,} seeds; with these {n:,} rows the largest " \
                 f"at.seeds.count that fits is {fit:,}"
    else:
        advice = "not one row fits" + (" beside its chunk" if chunk else "") + ": raise the memory budget" + (
            ", or ask for fewer steps" if chunk else "")
    rows = f"{n * per:,} rows" + (f" ({n:,} rows of the axes x {seeds:,} seeds)" if seeds else "")
    memory.check_fits(n * per * per_row + chunk, f"{what}: a table of {rows}" + (
        f", with {memory.format_bytes(chunk)} for a chunk of 2 while it runs" if chunk else ""), advice)


#: the fields that set a run's number of steps
_STEP_FIELDS = ("move.duration", "loop.settle", "loop.dt")


def _check_longest_row(base, outputs: dict, rows: dict, paths: tuple, precision: str, source: str) -> None:
    """With a step field on an axis, one call of the row with the most steps
    within the memory budget (found among the rows themselves: zipped axes
    pair their values)."""
    if not any(k in rows for k in _STEP_FIELDS):
        return
    det = _outputs_of(outputs)
    col = {k: np.asarray(rows[k], float) if k in rows else float(S.get(base, k)) for k in _STEP_FIELDS}
    steps = np.ceil((col["move.duration"] + col["loop.settle"]) / col["loop.dt"])
    i = int(np.argmax(np.broadcast_to(steps, (len(next(iter(rows.values()))),))))
    worst = S.replace(base, {k: float(rows[k][i]) for k in _STEP_FIELDS if k in rows})
    n = B.static_of(worst).n_steps
    if det.peaks or det.optimum or det.tracking:
        _check_call(BT.one_row(worst, det, precision)[1], det, n, source)
    if paths:
        _check_call(BT.one_row(worst, precision=precision, paths=paths)[1], None, n, source)


def _check_call(need: int, det: B.Outputs | None, n_steps: int, source: str) -> None:
    """One row's call of the kernel (``need`` bytes; ``det`` None: one seed's run
    of the Monte Carlo kernel) within the memory budget: a row that cannot fit
    alone is refused, naming what sizes it."""
    from jaxtraj import memory

    sized = []
    if det is not None and det.optimum:
        sized.append(f"outputs.optimum.starts = {det.optimum.starts:,} (each row's random starts)")
    if det is None or det.tracking:
        sized.append(BT.steps_text(n_steps))
    if not sized:  # the peaks alone: a few scalars a row, so only a budget of bytes is too small for one
        sized.append("the peaks of one move alone (a budget of a few kilobytes cannot hold them)")
    what = "one row of the kernel" if det is not None else "one seed's run of the Monte Carlo kernel"
    memory.check_fits(need, f"{source}: outputs: {what} while it runs",
                      "no chunk of rows can fit; what sets a row's size: " + "; ".join(sized))


def _outputs_of(outs: dict) -> B.Outputs:
    opt = outs.get("optimum")
    return B.Outputs(peaks="peaks" in outs,
                     optimum=B.Optimum(opt["method"], opt["form"], opt["starts"], opt["seed"]) if opt else None,
                     tracking="tracking" in outs, poles=bool(outs.get("tracking", {}).get("poles")),
                     margins=bool(outs.get("tracking", {}).get("margins")))


def _summary_stats(runs: pd.DataFrame, n: int, n_seeds: int, paths, metrics) -> tuple[dict, list, list]:
    """Per row: each path's mean and 95 % CI over its OK seeds, and the paired
    difference to the first path (vectorised over rows)."""
    cols: dict = {}
    long_stats, long_paired = [], []

    def stats(x, ok):
        """Count, mean and 95 % Student-t interval over the OK entries of each row."""
        k = ok.sum(axis=1)
        x0 = np.where(ok, x, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(k > 0, x0.sum(axis=1) / k, np.nan)
            var = np.where(ok, (x0 - mean[:, None]) ** 2, 0.0).sum(axis=1) / (k - 1)
            sd = np.where(k > 1, np.sqrt(var), np.nan)
        tq = np.array([MC.t_quantile_975(int(j) - 1) if j > 1 else math.nan for j in k])
        half = tq * sd / np.sqrt(np.maximum(k, 1))
        return k, mean, mean - half, mean + half

    status = {p: runs[f"{p}.status"].to_numpy().reshape(n, n_seeds) for p in paths}
    for p in paths:
        ok_p = status[p] == _status.OK
        cols[f"montecarlo.{p}.flagged"] = (~ok_p).sum(axis=1)
        for m in metrics:
            x = runs[f"{p}.{m}"].to_numpy(float).reshape(n, n_seeds)
            ok = ok_p & np.isfinite(x)
            if m == "settling_time":  # inf: not settled in the window; out of the mean, but counted
                cols[f"montecarlo.{p}.settling_time.unsettled"] = (ok_p & np.isinf(x)).sum(axis=1)
            k, mean, lo, hi = stats(x, ok)
            cols[f"montecarlo.{p}.{m}.mean"] = mean
            cols[f"montecarlo.{p}.{m}.ci_lo"] = lo
            cols[f"montecarlo.{p}.{m}.ci_hi"] = hi
            long_stats.append((p, m, k, mean, lo, hi))
    base = paths[0]
    for p in paths[1:]:
        both = (status[base] == _status.OK) & (status[p] == _status.OK)
        for m in metrics:
            a = runs[f"{base}.{m}"].to_numpy(float).reshape(n, n_seeds)
            b = runs[f"{p}.{m}"].to_numpy(float).reshape(n, n_seeds)
            with np.errstate(invalid="ignore"):  # inf - inf: two unsettled runs, left out below
                d = b - a
            ok = both & np.isfinite(d)
            k, mean, lo, hi = stats(d, ok)
            with np.errstate(invalid="ignore", divide="ignore"):
                base_mean = np.where(k > 0, np.nansum(np.where(ok, a, 0.0), axis=1) / np.maximum(k, 1), np.nan)
            tag = f"montecarlo.{p}-{base}.{m}"
            cols[f"{tag}.mean_diff"], cols[f"{tag}.ci_lo"], cols[f"{tag}.ci_hi"] = mean, lo, hi
            cols[f"{tag}.relative"] = np.where(base_mean != 0, mean / base_mean, np.nan)
            long_paired.append((p, base, m, k, mean, lo, hi, base_mean))
    return cols, long_stats, long_paired


def evaluate(cfg: dict, progress: bool = True) -> tuple[pd.DataFrame, dict, dict]:
    """The rows table of a resolved sweep config, with timing and counts."""
    base = SF.specs_of(cfg)
    axes = SF.axes_from_plain(cfg["axes"])
    rows = BT.cross(SF.axis_arrays(axes), cfg["zip"])
    n = len(next(iter(rows.values())))
    outs = cfg["outputs"]
    o = _outputs_of(outs)
    table = pd.DataFrame(rows)
    timing = {"compile": 0.0, "run": 0.0}
    counts = {"rows": n, "compiles": 0}
    tables = {}
    if o.peaks or o.optimum or o.tracking:
        res = BT.run(base, rows, o, precision=cfg["precision"], chunk=cfg["chunk"], progress=progress,
                     desc=cfg["title"][:30])
        table = res.table
        timing["compile"] += res.compile_s
        timing["run"] += res.run_s
        counts["compiles"] += res.compiles
    if "montecarlo" in outs:
        mc = outs["montecarlo"]
        paths, metrics = tuple(mc["paths"]), tuple(mc["metrics"])
        res = BT.run_seeds(base, rows, paths, precision=cfg["precision"], chunk=min(cfg["chunk"], 2048),
                           progress=progress, desc=cfg["title"][:30])
        n_seeds = base.seeds.count
        cols, st, pr = _summary_stats(res.table, n, n_seeds, paths, metrics)
        for k, v in cols.items():
            table[k] = v
        axes_cols = list(rows)
        tables["statistics"] = pd.DataFrame([{**{a: rows[a][i] for a in axes_cols}, "path": p, "metric": m,
                                              "n": int(k[i]), "mean": mean[i], "ci_lo": lo[i], "ci_hi": hi[i]}
                                             for (p, m, k, mean, lo, hi) in st for i in range(n)])
        if len(paths) > 1:  # one path has nothing to be paired with (its paired.md had been an empty table)
            tables["paired"] = pd.DataFrame([{**{a: rows[a][i] for a in axes_cols}, "comparison": f"{p} - {b}",
                                              "metric": m, "pairs": int(k[i]), "mean_diff": mean[i],
                                              "ci_lo": lo[i], "ci_hi": hi[i], "base_mean": bm[i]}
                                             for (p, b, m, k, mean, lo, hi, bm) in pr for i in range(n)])
        timing["compile"] += res.compile_s
        timing["run"] += res.run_s
        counts["compiles"] += res.compiles
        counts["seeds"] = n_seeds
        counts.update({f"{p}_flagged_runs": int(cols[f"montecarlo.{p}.flagged"].sum()) for p in paths})
    return table, tables, {"timings": timing, "counts": counts}


def _status_columns(df: pd.DataFrame) -> list:
    return [c for c in df.columns if c.endswith(".status")]


#: the columns that say why a row is flagged (the poles and margins, the search's effort): kept in the
#: figures and the summary, where the flagged rows are what they show
_DIAGNOSTIC = ("spectral_radius", "stable", "gain_margin", "phase_margin", "evaluations")


def _distinct_digits(values: np.ndarray, least: int = 4) -> int:
    """The fewest significant digits (at least ``least``, at most 17) at which the distinct ``values`` print
    distinct."""
    u = np.unique(values)
    for d in range(least, 18):
        if len({f"{x:.{d}g}" for x in u}) == len(u):
            return d
    return 17


def _without_flagged(df: pd.DataFrame) -> pd.DataFrame:
    """The table as the figures and the summary see it: each output's metrics
    NaN on the rows its status flags (``tracking.status`` flags ``tracking.*``),
    but for the diagnostic columns (:data:`_DIAGNOSTIC`)."""
    out = df.copy()
    for c in _status_columns(df):
        bad = (df[c] != _status.OK).to_numpy()
        if bad.any():
            group = c.removesuffix("status")
            for k in [k for k in df.columns if k.startswith(group) and k != c
                      and pd.api.types.is_numeric_dtype(df[k]) and k.removeprefix(group) not in _DIAGNOSTIC]:
                out[k] = np.where(bad, np.nan, df[k].to_numpy(float))
    return out


def _figure_metrics(cfg, df) -> list:
    chosen = list(cfg["figures"]["metrics"])
    if chosen:  # checked against the outputs' columns when the file was read (_check_figures)
        return chosen
    out = []
    for k in ("peaks", "optimum", "tracking"):
        if k in cfg["outputs"]:
            out += list(DEFAULT_FIGURES[k])
    if "montecarlo" in cfg["outputs"]:
        paths = cfg["outputs"]["montecarlo"]["paths"]
        out += [f"montecarlo.{p}.rms_error.mean" for p in paths if f"montecarlo.{p}.rms_error.mean" in df]
        out += [f"montecarlo.{p}-{paths[0]}.rms_error.relative" for p in paths[1:]
                if f"montecarlo.{p}-{paths[0]}.rms_error.relative" in df]
    # a metric that is the same on every row draws as one flat colour: it is in the table, not drawn
    return [m for m in out if m in df.columns and np.unique(df[m].to_numpy(float)[np.isfinite(df[m].to_numpy(float))]).size > 1]


def units_of(df: pd.DataFrame) -> dict:
    return {c: BT.unit_of(c) for c in df.columns}


def run(cfg: dict, progress: bool = True) -> StudyOutput:
    df, extra, info = evaluate(cfg, progress)
    out = StudyOutput()
    axes = list(cfg["axes"])
    units = units_of(df)
    flagged = {c: int((df[c] != _status.OK).sum()) for c in _status_columns(df)}
    # Monte Carlo paths: flagged seeds, summed over the rows
    flagged.update({c.removesuffix(".flagged") + " seeds": int(df[c].sum()) for c in df.columns
                    if c.startswith("montecarlo.") and c.endswith(".flagged") and df[c].sum() > 0})
    at = SF.specs_of(cfg)
    # every field off its default and not on an axis, whatever its kind (a heading left to its default is None)
    given = [f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v!r}" for k, v in S.flat(at).items()
             if k not in axes and v != S.FIELDS[k].default]
    base_note = "Base point, the fields off their defaults: " + (", ".join(given) or "none (the spec defaults)") + "."
    how = (f" (zipped {cfg['zip']}, crossed otherwise)" if cfg["zip"] else " (crossed)") if len(axes) > 1 else ""
    notes = [f"{len(df)} rows over {', '.join(axes)}{how}; outputs: {', '.join(cfg['outputs'])}. " + base_note,
             "status: 0 ok, 1 infeasible, 2 non-finite, 3 diverged, 4 unstable. An unstable row keeps its numbers "
             "in this table (a run unstable by its poles but not yet past its bound, for what they are worth; a "
             "diverged run's and an infeasible optimum's are NaN); a flagged row is left out of the figures and the summary's extremes. "
             + (", ".join(f"{c}: {k} flagged" for c, k in flagged.items()) or "No row flagged.")]
    opt, tracked = cfg["outputs"].get("optimum"), {"tracking", "montecarlo"} & set(cfg["outputs"])
    plans = set(df["move.plan"]) if "move.plan" in df else {at.move.plan}
    d = B.Optimum()
    if opt and tracked and "optimum" in plans and \
            (opt["method"], opt["form"], opt["starts"], opt["seed"]) != (d.method, d.form, d.starts, d.seed):
        # a row's optimum.* columns and the plan its loop tracked are two optima (a study-files review)
        notes.append(f"move.plan = 'optimum' tracks each move's optimum by the subsection search ({d.form} form, "
                     f"{d.starts} starts, seed {d.seed}), not the one in the optimum.* columns (method "
                     f"{opt['method']}, {opt['form']} form, {opt['starts']} starts, seed {opt['seed']}): their split "
                     "and shape can differ.")
    out.tables["rows"] = (with_status_names(df), notes, units)
    notes_of = {
        "statistics": f"Per row of the sweep and per feedback path over {info['counts'].get('seeds')} seeds (common "
                      "random numbers): mean and 95 % Student-t CI over the OK seeds (flagged seeds excluded and "
                      "counted in rows; a settling_time is inf for a seed not settled in the window, left out of its "
                      "mean and counted in montecarlo.PATH.settling_time.unsettled).",
        "paired": "Per row of the sweep, seed by seed on the seeds where both paths are OK and the difference is "
                  "finite (pairs; the same noise on both, common random numbers): comparison 'P - B' is path P "
                  "minus the first path B, mean_diff its mean with a 95 % Student-t CI (ci_lo, ci_hi), base_mean "
                  "B's mean over the same seeds; negative: P is lower. The rows table's "
                  "montecarlo.P-B.METRIC.relative is mean_diff / base_mean, a fraction (not %).",
    }
    for name, t in extra.items():
        t = with_metric_units(t)
        out.tables[name] = (t, [notes_of[name]], units_of(t))
    # a zipped group moves as one axis: drawn over its first member (crossed, its rows would fill one
    # diagonal of a grid that is not there)
    drawn = [a for a in axes if not any(a in g and a != g[0] for g in cfg["zip"])]
    zipped = {g[0]: g[1:] for g in cfg["zip"]}  # named in the first member's label
    log_axes = {a for a, v in cfg["axes"].items() if v.get("log")}
    shown = _without_flagged(df)
    for m in _figure_metrics(cfg, shown):
        out.figures[f"sweep_{m.replace('.', '_')}"] = plots.sweep(shown, drawn, m, units,
                                                                  title=f"{cfg['title']}: {m}",
                                                                  log_axes=log_axes, zipped=zipped)
    t = info["timings"]
    out.timings = {k: round(v, 4) for k, v in t.items()}
    out.counts = {**info["counts"], **{f"flagged.{c}": k for c, k in flagged.items()}}
    out.summary = [f"{len(df)} rows ({info['counts']['compiles']} compile(s) {t['compile']:.2f} s, run "
                   f"{t['run']:.2f} s); " + (", ".join(f"{c} flagged {k}" for c, k in flagged.items()) or "none flagged")]
    # each axis's values to as many digits as tell them apart (19.998 and 20.002 had both read "20")
    digits = {a: _distinct_digits(df[a].to_numpy(float)) for a in axes}
    for m in _figure_metrics(cfg, shown)[:4]:
        v = shown[m].to_numpy(float)
        if np.isfinite(v).any():
            i, j = int(np.nanargmin(v)), int(np.nanargmax(v))
            at_i = ", ".join(f"{a} {df[a].iloc[i]:.{digits[a]}g}" for a in axes)
            at_j = ", ".join(f"{a} {df[a].iloc[j]:.{digits[a]}g}" for a in axes)
            u = f" {units[m]}" if units.get(m) else ""  # a unitless metric: no blank unit
            out.summary.append(f"  {m}: min {v[i]:.5g}{u} at ({at_i}), max {v[j]:.5g}{u} at ({at_j})")
    return out


def describe() -> list[str]:
    lines = ["study = \"sweep\"; keys: title, description, precision (\"float64\" or \"float32\"), chunk (rows per "
             "compiled call; with a Monte Carlo output, rows x seeds), [at] (base point: any spec field below), [axes] (float spec fields), zip, "
             "[outputs], [figures], [quick]", "",
             "[axes]: \"NAME\" = [V1, V2, ...] or \"NAME\" = { start = A, stop = B, num = N, log = false }",
             "zip = [[\"NAME1\", \"NAME2\"]] (a key of the file, above its first [table] line) moves axes of equal "
             "length together", "", "[outputs] (with their defaults):"]
    for k, sch in OUTPUTS_SCHEMA.items():
        lines.append(f"  {k} = " + _config.toml_value({n: f.default for n, f in sch.items()})
                     + "".join(f"\n      {n}: {f.doc} ({f.allowed()})" for n, f in sch.items()))
    lines += ["", "[figures]: metrics = [\"COLUMN\", ...]: " + SCHEMA["figures"]["metrics"].doc
              + "; a line per metric for one axis, a heatmap for two, small multiples beyond"]
    return lines


STUDY = register(Study(NAME, "any spec field an axis: peaks, optima, tracking and Monte Carlo statistics per row",
                       SCHEMA, run, parse=parse, describe=describe))
