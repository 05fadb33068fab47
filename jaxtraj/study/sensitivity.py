r"""Study kind ``sensitivity``: derivatives and elasticities of study metrics
with respect to spec fields, by automatic differentiation.

A study file names a base point (``[at]``), the parameters (``wrt``: float
spec fields) and the metrics:

* ``peaks.<peak>``: the plan's exact peaks (Sec. 2);
* ``optimum.peak_acceleration``: the least peak acceleration of the move
  (Sec. 3, by the subsection search);
* ``tracking.<metric>``: one closed loop of the spec's feedback path (seed
  ``seeds.first``);
* ``montecarlo.<path>.<metric>``: the mean over ``seeds.count`` seeds of a
  feedback path's metric;
* ``ekf_advantage``: the mean over seeds of the paired difference of RMS
  tracking error, EKF-fed minus measurement-fed [mm] (negative: the filter
  helps).

For every (parameter, metric) pair the table ``sensitivity`` gives the
metric's value, its derivative ``d metric / d parameter`` by forward-mode
autodiff (``jax.jacfwd``, one pass for all parameters), the elasticity
``d log metric / d log parameter = derivative * parameter / metric``, and a
central finite-difference elasticity ``fd_elasticity`` (relative step
``fd_step``) to check it. ``one_at_a_time`` gives the metric at a low and a
high value of each parameter (``[range]``, or ``base * (1 - spread)`` and
``base * (1 + spread)``, the lower of the two the low one),
drawn as a tornado chart per metric.

How the derivatives are taken, and where they mean what they say:

* **Through the optimiser** the converged optimum is differentiated with the
  optimiser's result held fixed (the envelope theorem): the split and shape
  ``x*`` are found first, under ``stop_gradient``, and the derivative is that
  of ``peak(x*, theta)``. At the optimum the objective is a maximum of several
  local peaks and is not differentiable in ``x``; by Danskin's theorem the
  value's derivative is then a convex combination of the active peaks'
  partial derivatives. For the move's duration and distance every peak scales
  alike (``a = D / T^2 * a_unit(x)``), so every combination is the same and
  the derivative is exact (elasticities 1 and -2). For a parameter whose
  active peaks move differently, or a cap the optimum sits on, it is one
  element of the subdifferential; ``fd_elasticity`` shows the difference.
* **Through the closed loop** the derivative runs through the whole
  ``lax.scan``. Metrics that are maxima (``max_error``, ``peak_control``) are
  differentiable almost everywhere: the derivative is that of the step where
  the maximum is attained. A voltage limit makes the loop piecewise smooth in
  the same way. A loop runs ``n = ceil((duration + settle) / dt)`` steps, as
  ``simulate`` runs it, so the value at the base point is ``simulate``'s. The
  count is piecewise constant in the duration, the settling window and the
  sample time (:data:`COUNT_FIELDS`), so a derivative at the base point's
  count alone is that of a fixed horizon: for a 0.2 s move it had given an
  elasticity to the duration of -1.57 where the metric, each duration at its
  own count, falls at -1.24. Their derivatives are taken along a horizon that
  grows with them: the derivative at the base point's count plus
  ``count_derivative``, the metric's change per step of horizon (half the
  difference of the metric over one step more and one fewer, at the base
  point) times d count / d parameter of the continuous count (1/dt, 1/dt and
  -(duration + settle)/dt^2). The finite differences are taken at the base
  point's count and get the same part added, so they check the rest. The
  one-at-a-time points each run their own count (one compiled call runs the
  longest, and each point's metrics are over its own steps:
  :func:`jaxtraj.closed_loop.track`'s ``n_active``).
* **Monte Carlo metrics** are means over the same seeds at every parameter
  value (common random numbers), so the derivative is that of the sample
  mean, and the finite differences are not swamped by noise. Seeds flagged
  at a point (diverged) are left out of that point's mean, and so is a seed
  whose loop has not settled by the end of its window (``settling_time =
  inf``); both are counted at each point (``flagged_seeds``,
  ``unsettled_seeds`` in both tables), so that a mean over fewer seeds is
  never silent. The derivative of a mean is the mean of the seeds'
  derivatives, so it has a sampling interval: ``derivative_ci_lo`` and
  ``derivative_ci_hi`` are its 95 % Student-t interval over the seeds in the
  base point's mean, and ``elasticity_ci_lo``/``_hi`` the elasticity's, a
  ratio of two means, by the delta method (:func:`_spread`). They come from
  the same forward pass as the derivative.
* **A cap the optimum sits on** (``move.vmax``, ``move.jmax``,
  ``move.min_cruise`` at or within 0.1 % of its bound at the base point): the
  envelope theorem's derivative leaves out the constraint's multiplier, and
  the finite differences of a re-optimised value are below the search's
  resolution, so ``optimum.peak_acceleration`` then has no derivative and no
  finite difference (NaN, with a note) with respect to what the constraint
  depends on (:data:`CAP_DEPENDS`); the others stay exact, and the
  one-at-a-time table still shows how the optimum moves.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from jaxtraj import batch as BT
from jaxtraj import build as B
from jaxtraj import compile_cache
from jaxtraj import config as _config
from jaxtraj import montecarlo as MC
from jaxtraj import plots
from jaxtraj import profile as P
from jaxtraj import specs as S
from jaxtraj import status as _status
from jaxtraj import sweep as _sweep
from jaxtraj.config import ConfigError, Field
from jaxtraj.study import specfile as SF
from jaxtraj.study.base import Study, StudyOutput, common_schema, register
from jaxtraj.sweep import float_dtype

NAME = "sensitivity"
_TRACK = tuple(m for m in B.TRACKING_METRICS if m != "status") + B.ESTIMATION_METRICS
_PEAKS = ("cruise_velocity", "peak_velocity", "peak_acceleration", "peak_jerk")

SCHEMA = {
    **common_schema(NAME),
    "at": "spec fields of the base point",
    "wrt": "float spec fields to differentiate with respect to",
    "metrics": "metrics: peaks.*, optimum.peak_acceleration, tracking.*, montecarlo.PATH.*, ekf_advantage",
    "spread": Field("float", 0.2, lo=0.0, hi=1.0, lo_open=True, hi_open=True,
                    doc="one-at-a-time low/high: base * (1 - spread) and base * (1 + spread), the lower "
                    "the low one, where [range] gives none"),
    "range": "optional {field = [low, high]} for the one-at-a-time table",
    # below about 1e-12 a relative step is lost to rounding (50 (1 + 1e-300) is 50: every difference 0)
    "fd_step": Field("float", 1e-4, lo=1e-12, hi=0.1, doc="relative step of the finite differences"),
}


def metric_names() -> list[str]:
    """Every metric this kind can differentiate."""
    out = [f"peaks.{p}" for p in _PEAKS] + ["optimum.peak_acceleration"]
    out += [f"tracking.{m}" for m in _TRACK]
    out += [f"montecarlo.{p}.{m}" for p in S.FEEDBACKS for m in _TRACK]
    return out + ["ekf_advantage"]


def parse(raw: dict, source: str, quick: bool = False) -> dict:
    raw = SF.split_quick(raw, source, quick, allowed=SCHEMA)
    SF.check_keys(raw, SCHEMA, source)
    plain = {k: raw[k] for k in ("study", "title", "description", "precision", "spread", "fd_step") if k in raw}
    common = _config.validate(plain, {k: SCHEMA[k] for k in ("study", "title", "description", "precision",
                                                             "spread", "fd_step")}, source)
    base = SF.parse_at(raw.get("at", {}), source)
    wrt = raw.get("wrt")
    if not isinstance(wrt, list) or not wrt or len(set(map(str, wrt))) != len(wrt):
        raise ConfigError(f"{source}: wrt = {wrt!r}: must be a non-empty list of distinct float spec fields, "
                          "e.g. [\"move.distance\", \"controller.kp\"]")
    given = {**{k: S.get(base, k) for k in S.given_fields(raw.get("at", {}), source)},
             **{w: None for w in wrt if isinstance(w, str)}}
    S.check_split_given(base, given, source, display=lambda d: f"wrt {d}" if d in wrt else f"at.{d}")
    for i, w in enumerate(wrt):
        f = S.field(str(w), f"{source}: wrt[{i}]")
        if w not in S.SWEEPABLE:
            raise ConfigError(f"{source}: wrt[{i}] = {w!r}: {S.article(f.kind)} {f.kind} field cannot be "
                              "differentiated")
        if S.get(base, w) is None:
            raise ConfigError(f"{source}: wrt[{i}] = {w!r}: has no value at the base point; give at.{w}")
    metrics = raw.get("metrics")
    valid = metric_names()
    if not isinstance(metrics, list) or not metrics or len(set(map(str, metrics))) != len(metrics):
        raise ConfigError(f"{source}: metrics = {metrics!r}: must be a non-empty list of distinct metrics")
    for i, m in enumerate(metrics):
        if m not in valid:
            head, _, name = str(m).rpartition(".")
            if head == "tracking" or head.removeprefix("montecarlo.") in S.FEEDBACKS and head != "montecarlo":
                # a known kind with a name it does not differentiate (the margins, the poles): say which it does
                hint = _config.did_you_mean(name, _TRACK, 0.75)  # a typo; not the nearest of any name
                raise ConfigError(f"{source}: metrics[{i}] = {m!r}{hint}: {name!r} is not a loop metric a "
                                  f"sensitivity differentiates; {head}.METRIC takes METRIC in {', '.join(_TRACK)}")
            hint = _config.did_you_mean(m, valid, 0.5)
            raise ConfigError(f"{source}: metrics[{i}] = {m!r}{hint}: must be peaks.*, optimum.peak_acceleration, "
                              "tracking.*, montecarlo.PATH.* or ekf_advantage")
        if why := SF.undefined(m, base, wrt):  # NaN at every point (or no such column at all)
            hint = " (give at.sensor.feedback = 'ekf')" if m.startswith("tracking.") and "estimate" in why else ""
            raise ConfigError(f"{source}: metrics[{i}] = {m!r}: {why}{hint}")
    # no parameter or base-point field without an effect (a derivative of 0 by construction): the Monte
    # Carlo paths read their own sensor, the optimum its caps
    S.check_needs(base, given, source, display=lambda d: f"wrt {d}" if d in wrt else f"at.{d}", varied=set(wrt),
                  paths=_paths(metrics), optimum="optimum.peak_acceleration" in metrics)
    S.check_read(given, metrics, source, display=lambda d: f"wrt {d}" if d in wrt else f"at.{d}", noun="metric")
    if seeded := [i for i, m in enumerate(metrics) if m.startswith("montecarlo.")]:
        S.check_paths_draw(base, _paths(metrics), f"metrics[{seeded[0]}] = {metrics[seeded[0]]!r}", source,
                           display=lambda d: f"at.{d}", varied=set(wrt))
    # the converse: a metric of the move alone beside parameters that are none of the move's (rows of 0)
    if not any(str(w).startswith("move.") for w in wrt):
        for i, m in enumerate(metrics):
            if m.split(".", 1)[0] in S.MOVE_ONLY:
                raise ConfigError(f"{source}: metrics[{i}] = {m!r}: no parameter moves it: it reads only the move.* "
                                  f"fields, and wrt names none ({', '.join(wrt)})")
    # an unquoted dotted key (move.distance = [...]) or a [range.move] table read as the field, as [axes] reads
    # them (it had been refused as "range.move: not one of wrt")
    rng = SF.flat_axes(raw.get("range", {}), source, "range")
    if not isinstance(rng, dict):
        raise ConfigError(f"{source}: range = {rng!r}: must be a table of [low, high] per parameter")
    ranges = {}
    for k, v in rng.items():
        if k not in wrt:
            raise ConfigError(f"{source}: range.{k}: not one of wrt ({', '.join(wrt)})")
        f = S.FIELDS[k]
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                             and math.isfinite(x) for x in v) and v[0] < v[1]):
            raise ConfigError(f"{source}: range.{k} = {v!r}: must be [low, high] with low < high")
        for x in v:
            _config._check_field(source, f"range.{k}", float(x), f)
        b = S.get(base, k)
        if b is not None and not v[0] <= b <= v[1]:  # low and high are the parameter's either side of its base
            raise ConfigError(f"{source}: range.{k} = {v!r}: must hold the base value {k} = {b:g} "
                              f"(low <= {b:g} <= high)")
        ranges[k] = [float(v[0]), float(v[1])]
    for k in wrt:
        # base x (1 +- spread) of a base of 0 is no range: a one-at-a-time row of 0 and a tornado bar of 0, which
        # said the metric does not depend on a parameter it does depend on (a study-files review)
        if k not in ranges and S.get(base, k) == 0:
            raise ConfigError(f"{source}: wrt {k}: its base value is {k} = 0, where base x (1 +- spread) is no range "
                              f"for the one-at-a-time table; give range.{k} = [low, high]")
    if "spread" in raw and len(ranges) == len(wrt):
        raise ConfigError(f"{source}: spread = {raw['spread']!r}: has no effect, since [range] gives every parameter "
                          "its low and high values; drop it or a [range] entry")
    cfg = {**common, "at": S.to_raw(base), "wrt": list(wrt), "metrics": list(metrics), "range": ranges}
    values = B.values_of(base)
    pts, what = _points(np.array([values[n] for n in wrt], dtype=float), wrt, cfg)
    _check_points(base, wrt, pts, what, metrics, source, common["precision"])
    return cfg


def _check_points(base: S.Specs, names, pts: np.ndarray, what: list, metrics, source: str,
                  precision: str = "float64") -> None:
    """Every point of the finite differences and the one-at-a-time table is a
    valid spec (its own range, and the checks across fields)."""
    for k, (kind, how) in enumerate(what):
        if kind == "base":
            continue
        i = how[0]
        n, x = names[i], float(pts[k, i])
        if _config._in_range(S.FIELDS[n], x):
            continue
        if kind == "fd":  # a central difference steps both ways: the base point sits on the field's bound
            # at 0 the step is absolute and any fd_step reaches below 0; elsewhere a smaller one may stay inside
            smaller = "" if pts[0, i] == 0 else ", or take a smaller fd_step"
            raise ConfigError(f"{source}: wrt {n}: its central difference at {n} = {pts[0, i]:g} steps to {x:g}, "
                              f"outside its range ({S.FIELDS[n].allowed()}); move the base point (at.{n}) away "
                              f"from the bound{smaller}")
        raise ConfigError(f"{source}: {n} = {x:g} (the one-at-a-time table's {kind} point): must be "
                          f"{S.FIELDS[n].allowed()}; narrow range.{n} or spread")
    S.check(base, source, display=lambda d: f"wrt {d}" if d in names else f"at.{d}",
            rows={n: pts[:, i] for i, n in enumerate(names)}, paths=_paths(metrics), row_name="the point",
            precision=precision, optimum="optimum.peak_acceleration" in metrics)


def _count(items, noun: str) -> str:
    return f"{len(items)} {noun}{'s' * (len(items) != 1)}"


def _paths(metrics) -> tuple[str, ...]:
    paths = []
    for m in metrics:
        if m.startswith("montecarlo."):
            paths.append(m.split(".")[1])
        if m == "ekf_advantage":
            paths += ["measurement", "ekf"]
    return tuple(dict.fromkeys(paths))


#: metrics piecewise constant in the parameters (a crossing time, or a count of steps or seeds): their
#: derivative is 0 almost everywhere and says nothing, so they get none (the one-at-a-time table shows them move)
PIECEWISE_CONSTANT = ("settling_time", "saturated_share", "skipped_updates", "nees_exceed", "nis_exceed")
#: per metric and point, the seeds left out of a Monte Carlo mean: flagged (not OK) or not settled (inf)
COUNTS = ("flagged", "unsettled")
#: a cap within this share of its bound at the optimum is taken as active
CAP_ACTIVE = 1e-3
#: the sensitivity table's sampling intervals, for a metric that is a mean over seeds (:func:`_spread`)
CI_COLUMNS = ("derivative_ci_lo", "derivative_ci_hi", "elasticity_ci_lo", "elasticity_ci_hi")


def _counted(metrics, kind: str) -> list[int]:
    """The indices of the metrics whose seeds of ``kind`` (:data:`COUNTS`) are counted."""
    if kind == "flagged":
        return [j for j, m in enumerate(metrics) if m.startswith("montecarlo.") or m == "ekf_advantage"]
    return [j for j, m in enumerate(metrics) if m.startswith("montecarlo.") and m.endswith(".settling_time")]


def _sampled(metrics) -> list[int]:
    """The indices of the metrics that are means over seeds (``montecarlo.*``, ``ekf_advantage``): those
    with a sampling interval."""
    return [j for j, m in enumerate(metrics) if m.startswith("montecarlo.") or m == "ekf_advantage"]


def _spread(d, x, ok, p):
    """Over the seeds in a mean (``ok``), with ``d`` each seed's derivative and ``x`` its value at the
    parameter value ``p``: the sample standard deviations of ``d`` and of the elasticity's influence
    ``z``, and the seeds' count.

    The derivative of a mean over seeds is the mean of the seeds' derivatives (common random numbers),
    so its standard error is ``sd(d) / sqrt(n)``. The elasticity ``p D / M`` (``D``, ``M`` the means of
    ``d`` and ``x``) is a ratio of two means; to first order in their errors (the delta method) it
    moves as the mean of ``z = p / M (d - D) - p D / M^2 (x - M)``, whose standard error is
    ``sd(z) / sqrt(n)``."""
    n = jnp.sum(ok)

    def mean(y):
        return jnp.sum(jnp.where(ok, y, 0.0)) / jnp.maximum(n, 1)

    def sd(y):
        return jnp.sqrt(jnp.sum(jnp.where(ok, (y - mean(y)) ** 2, 0.0)) / jnp.maximum(n - 1, 1))

    D, M = mean(d), mean(x)
    return sd(d), sd(p / M * (d - D) - p * D / M ** 2 * (x - M)), n


#: what each cap's constraint depends on: where it is active, the optimum's derivative with respect to
#: these has the constraint's multiplier in it (the others stay exact: the optimum does not move with them)
CAP_DEPENDS = {"move.vmax": ("move.vmax", "move.distance", "move.duration"),
               "move.jmax": ("move.jmax", "move.distance", "move.duration"),
               "move.min_cruise": ("move.min_cruise", "move.duration")}


def _caps(st: B.Static, names, fixed: dict) -> list[str]:
    """The caps the optimum is searched under: a static flag, or a minimum cruise that is not 0."""
    return [c for c, on in (("move.vmax", st.velocity_cap), ("move.jmax", st.jerk_cap),
                            ("move.min_cruise", "move.min_cruise" in names
                             or float(fixed.get("move.min_cruise", 0.0)) > 0)) if on]


def _count_of(metric: str, kind: str) -> str:
    """The value of :func:`metric_function` that counts ``metric``'s seeds of ``kind``:
    a path's flagged seeds are its own (every metric of it), unsettled ones the settling time's."""
    if kind == "flagged" and metric != "ekf_advantage":
        return f"montecarlo.{metric.split('.')[1]}.flagged"
    return f"{metric}.{kind}"


#: the fields that set a loop's step count, ceil((duration + settle) / dt)
COUNT_FIELDS = ("move.duration", "loop.settle", "loop.dt")


def _loops(metrics) -> bool:
    """Whether any metric runs a closed loop (and so depends on the step count)."""
    return any(m.startswith(("tracking.", "montecarlo.")) or m == "ekf_advantage" for m in metrics)


def _count_rates(names, duration, settle, dt) -> tuple:
    """d count / d parameter of the continuous count (duration + settle) / dt, per parameter of ``names`` (0 for
    those that do not set it)."""
    rate = dict(zip(COUNT_FIELDS, (1.0 / dt, 1.0 / dt, -(duration + settle) / dt**2)))
    return tuple(rate.get(n, 0.0) for n in names)


def metric_function(st: B.Static, metrics: list[str], names: list[str], fixed: dict, seeds: np.ndarray):
    """``f(theta, n_active=None) -> (metrics, extra)`` for one point,
    ``theta`` the values of ``names``; the loops' metrics over their first
    ``n_active`` of ``st.n_steps`` steps (all of them if None). ``extra``
    holds, for each kind of :data:`COUNTS`, the seeds of that kind per metric
    of :func:`_counted`, and ``cap_active`` where the optimum has a cap."""
    paths = _paths(metrics)
    need_track = any(m.startswith("tracking.") for m in metrics)
    need_peaks = any(m.startswith("peaks.") for m in metrics)
    need_opt = "optimum.peak_acceleration" in metrics
    caps = _caps(st, names, fixed) if need_opt else []

    def f(theta, n_active=None):
        v = {**fixed, **{n: theta[i] for i, n in enumerate(names)}}
        vals, extra, samples = {}, {}, {}
        if need_peaks:
            vals.update({f"peaks.{k}": x for k, x in B._peaks(v, st).items()})
        if need_opt:
            # the envelope theorem: the optimiser's point held fixed (see the module docstring)
            d = B.optimum(jax.lax.stop_gradient(v), st, B.Optimum())
            w, s = jax.lax.stop_gradient(d["split"]), jax.lax.stop_gradient(d["shape"])
            prof = P.three_stage_split(v["move.duration"], v["move.distance"], w, s, check=False)
            vals["optimum.peak_acceleration"] = jnp.where(d["status"] == _status.OK, P.peak_acceleration(prof), jnp.nan)
            if caps:  # per cap of _caps: at (or within CAP_ACTIVE of) its bound at the optimum
                at_bound = {"move.vmax": lambda: d["peak_velocity"] >= v["move.vmax"] * (1 - CAP_ACTIVE),
                            "move.jmax": lambda: d["peak_jerk"] >= v["move.jmax"] * (1 - CAP_ACTIVE),
                            "move.min_cruise": lambda: (d["t2"] - d["t1"]) <= v["move.min_cruise"] * (1 + CAP_ACTIVE)}
                extra["cap_active"] = jnp.stack([at_bound[c]() for c in caps])
        if need_track:
            key = B.seed_key(v["seeds.root"], v["seeds.first"]) if st.noisy else None
            disc = B.discrete_plant(v, st, v["controller.kp"].dtype)
            m, est = B.track(v, st, key, n_active=n_active, disc=disc)
            # a point unstable by its poles is flagged, its metrics NaN: no derivative, no one-at-a-time value
            # (a bounded run of an unstable loop had been differentiated as if it meant something)
            m = B.flag_unstable(m, v, st, disc)
            est = {k: jnp.where(m.status == _status.UNSTABLE, jnp.nan, x) for k, x in est.items()}
            vals.update({f"tracking.{k}": x for k, x in {**m._asdict(), **est}.items()})
            extra["tracking_status"] = m.status
        if paths:
            keys = jax.vmap(lambda sd: B.seed_key(v["seeds.root"], sd))(jnp.asarray(seeds, jnp.int32))
            per = {}
            for p in paths:
                m, est = jax.vmap(lambda k: B.track(v, st, k, p, n_active=n_active))(keys)
                per[p] = {**m._asdict(), **est}
                ok = per[p]["status"] == _status.OK
                cnt = jnp.sum(ok)
                for k, x in per[p].items():
                    if k == "status":
                        continue
                    good = ok & jnp.isfinite(x)
                    vals[f"montecarlo.{p}.{k}"] = jnp.where(
                        jnp.sum(good) > 0, jnp.sum(jnp.where(good, x, 0.0)) / jnp.maximum(jnp.sum(good), 1), jnp.nan)
                    samples[f"montecarlo.{p}.{k}"] = (x, good)
                vals[f"montecarlo.{p}.flagged"] = seeds.size - cnt
                # inf: not settled in the window (jaxtraj.closed_loop); out of the mean above, counted here
                vals[f"montecarlo.{p}.settling_time.unsettled"] = jnp.sum(ok & jnp.isinf(per[p]["settling_time"]))
            if "ekf_advantage" in metrics:
                both = (per["ekf"]["status"] == _status.OK) & (per["measurement"]["status"] == _status.OK)
                d = per["ekf"]["rms_error"] - per["measurement"]["rms_error"]
                vals["ekf_advantage"] = jnp.where(jnp.sum(both) > 0, jnp.sum(jnp.where(both, d, 0.0))
                                                  / jnp.maximum(jnp.sum(both), 1), jnp.nan)
                vals["ekf_advantage.flagged"] = seeds.size - jnp.sum(both)
                samples["ekf_advantage"] = (d, both)
        for kind in COUNTS:
            if idx := _counted(metrics, kind):
                extra[kind] = jnp.stack([jnp.asarray(vals[_count_of(metrics[j], kind)], jnp.int32) for j in idx])
        if idx := _sampled(metrics):  # each seed's value and whether it is in the mean, for the intervals
            extra["samples"] = jnp.stack([jnp.asarray(samples[metrics[j]][0], theta.dtype) for j in idx])
            extra["sample_ok"] = jnp.stack([samples[metrics[j]][1] for j in idx])
        return jnp.stack([jnp.asarray(vals[m], theta.dtype) for m in metrics]), extra

    return f


def _program_name(st: B.Static, metrics, names, fixed: dict, seeds: np.ndarray, masked: bool) -> str:
    """What :func:`metric_function`'s kernels close over, as text: the static
    options, the metrics and parameters, every other field's value (a
    constant in the program: ``repr`` of a float is exact) and the seeds.
    Two runs with the same name compute the same program."""
    values = tuple((k, str(v.dtype), repr(np.asarray(v).item())) for k, v in sorted(fixed.items()))
    return f"{st!r}/{tuple(metrics)!r}/{tuple(names)!r}/{values!r}/{tuple(int(k) for k in seeds)!r}/{masked}"


def _points(base_theta: np.ndarray, names, cfg) -> tuple[np.ndarray, list]:
    """Base, central-difference and one-at-a-time points, one row each."""
    h = cfg["fd_step"]
    pts, what = [base_theta], [("base", None)]
    for i, n in enumerate(names):
        step = h * abs(base_theta[i]) if base_theta[i] != 0 else h
        for sign in (-1, 1):
            p = base_theta.copy()
            p[i] += sign * step
            pts.append(p)
            what.append(("fd", (i, sign, step)))
    for i, n in enumerate(names):
        # sorted: a negative base value's (1 - spread) point is its high one
        lo, hi = cfg["range"].get(n) or sorted([base_theta[i] * (1 - cfg["spread"]), base_theta[i] * (1 + cfg["spread"])])
        for label, x in (("low", lo), ("high", hi)):
            p = base_theta.copy()
            p[i] = x
            pts.append(p)
            what.append((label, (i, x)))
    return np.stack(pts), what


def run(cfg: dict, progress: bool = True) -> StudyOutput:
    import time

    base = SF.specs_of(cfg)
    names, metrics = cfg["wrt"], cfg["metrics"]
    dtype = float_dtype(cfg["precision"])
    values = B.values_of(base)
    base_theta = np.array([values[n] for n in names], dtype=float)
    pts, what = _points(base_theta, names, cfg)
    # each point's own step count, (duration + settle) / dt; the base point's for the finite differences,
    # since the derivative is taken at a fixed count (it is piecewise constant in those three fields)
    col = {n: pts[:, i] for i, n in enumerate(names)}
    own = np.array([B.n_steps(*(float(col[k][j]) if k in col else float(S.get(base, k))
                                for k in ("move.duration", "loop.settle", "loop.dt"))) for j in range(len(pts))])
    n_base = int(own[0])
    steps = np.where([w[0] in ("low", "high") for w in what], own, n_base)
    _check_points(base, names, pts, what, metrics, cfg["title"], cfg["precision"])  # checked in parse too: a no-op for a parsed config
    dt = float(base.loop.dt)
    # the parameters that set the step count, for the loops' metrics: their derivatives get the count's part
    counted = [n for n in names if n in COUNT_FIELDS] if _loops(metrics) else []
    # one compiled call runs the longest horizon; points with fewer steps take their metrics over their own (and
    # the count's part of a derivative needs one step beyond the base point's)
    masked = bool(np.any(steps != n_base)) or bool(counted)
    st = B.static_of(base)._replace(n_steps=max(int(steps.max()), n_base + bool(counted)))
    fixed = {k: jnp.asarray(v, jnp.int32 if k.startswith("seeds.") else dtype) for k, v in values.items()
             if k not in names}
    seeds = np.arange(base.seeds.first, base.seeds.first + base.seeds.count)
    f = metric_function(st, metrics, names, fixed, seeds)
    t0 = time.perf_counter()
    if progress:
        import sys

        print(f"sensitivity: {len(metrics)} metrics x {len(names)} parameters, {len(pts)} points "
              f"(compiling ...)", file=sys.stderr)
    # the points and the Jacobian through the sweep engine: the memory budget, part files, --resume

    def theta(row):
        return jnp.stack([row[f"p{i}"] for i in range(len(names))])

    def at_point(row, _):
        v, extra = f(theta(row), row["n"] if masked else None)
        out = {f"m{j}": x for j, x in enumerate(v)}
        for kind in COUNTS:
            out.update({f"{kind}{k}": c for k, c in enumerate(extra.get(kind, ()))})
        out.update({f"cap{k}": on for k, on in enumerate(extra.get("cap_active", ()))})
        if "tracking_status" in extra:
            out["tracking_status"] = extra["tracking_status"]
        return out

    sampled = _sampled(metrics)

    def count_part(th, n_active):
        """The metrics' change per step of horizon (one step more and one fewer, central), times d count / d
        parameter: the means' part ``(metrics, parameters)`` and each seed's ``(sampled, seeds, parameters)``."""
        # both horizons in one batched call: the program holds the metric function once here, not twice
        (both, e_both) = jax.vmap(lambda n: f(th, n))(jnp.stack([n_active + 1, n_active - 1]))
        (up, lo) = both
        e_up, e_lo = jax.tree.map(lambda x: x[0], e_both), jax.tree.map(lambda x: x[1], e_both)
        # from the point's own values (not closed over: the program's name holds what it closes over)
        v = {**fixed, **{n: th[i] for i, n in enumerate(names)}}
        rate = jnp.stack([jnp.asarray(r, th.dtype) for r in _count_rates(
            names, v["move.duration"], v["loop.settle"], v["loop.dt"])])
        per_seed = ((e_up["samples"] - e_lo["samples"]) / 2)[..., None] * rate if sampled else None
        return ((up - lo) / 2)[:, None] * rate, per_seed

    def jacobian(row, _):
        th, n_active = theta(row), row["n"] if masked else None
        if not sampled:
            J = jax.jacfwd(lambda t: f(t, n_active)[0])(th)
            C = count_part(th, n_active)[0] if counted else jnp.zeros_like(J)
            return {f"{c}{j}_{i}": X[j, i] for c, X in (("d", J + C), ("c", C))
                    for j in range(len(metrics)) for i in range(len(names))}

        def with_seeds(t):  # the means and each seed's value, differentiated in the same forward pass
            v, extra = f(t, n_active)
            return (v, extra["samples"]), (extra["samples"], extra["sample_ok"])

        (J, Js), (xs, ok) = jax.jacfwd(with_seeds, has_aux=True)(th)
        if counted:
            C, Cs = count_part(th, n_active)
            J, Js = J + C, Js + Cs
        else:
            C = jnp.zeros_like(J)
        out = {f"{c}{j}_{i}": X[j, i] for c, X in (("d", J), ("c", C))
               for j in range(len(metrics)) for i in range(len(names))}
        for k in range(len(sampled)):
            for i in range(len(names)):
                out[f"sdd{k}_{i}"], out[f"sde{k}_{i}"], out[f"sn{k}"] = _spread(Js[k, :, i], xs[k], ok[k], th[i])
        return out

    # kept traced beside XLA's cache, as the sweep kind's kernels are (compile_cache.named): a repeated study
    # (a resume, another base value of the same parameters) neither traces nor compiles; the name holds all
    # that the two close over
    name = _program_name(st, metrics, names, fixed, seeds, masked)
    at_point = compile_cache.named(at_point, f"sensitivity.point/{name}")
    jacobian = compile_cache.named(jacobian, f"sensitivity.jacobian/{name}")

    # what sets a point's size, named if even two points cannot fit the memory budget
    mc = bool(_paths(metrics))
    sized = [f"at.seeds.count = {base.seeds.count:,} (the seeds of each point's Monte Carlo means)"] if mc else []
    if mc or any(m.startswith("tracking.") for m in metrics):
        sized.append(BT.steps_text(int(steps.max())))
    run = dict(precision=cfg["precision"], progress=False, desc="sensitivity", row_size="; ".join(sized))
    pv = _sweep.run(at_point, {**{f"p{i}": pts[:, i] for i in range(len(names))},
                               **({"n": steps.astype(np.int32)} if masked else {})}, **run).table
    vals = np.stack([pv[f"m{j}"].to_numpy(float) for j in range(len(metrics))], axis=1)
    # per kind, point and metric: the seeds left out of the mean (-1: a metric whose seeds are not counted)
    counts = {}
    for kind in COUNTS:
        if _counted(metrics, kind):
            counts[kind] = np.full(vals.shape, -1, dtype=np.int64)
            for k, j in enumerate(_counted(metrics, kind)):
                counts[kind][:, j] = pv[f"{kind}{k}"].to_numpy()
    caps = _caps(st, names, fixed) if "optimum.peak_acceleration" in metrics else []
    active = [c for k, c in enumerate(caps) if bool(pv[f"cap{k}"].iloc[0])]  # at the base point
    no_derivative = {n for c in active for n in CAP_DEPENDS[c]} & set(names)
    cap_active = bool(active)
    pj = _sweep.run(jacobian, {**{f"p{i}": base_theta[i:i + 1] for i in range(len(names))},
                               **({"n": np.array([n_base], np.int32)} if masked else {})}, **run).table
    J = np.array([[pj[f"d{j}_{i}"].iloc[0] for i in range(len(names))] for j in range(len(metrics))], dtype=float)
    # the count's part of each derivative (0 but for the fields that set the count, through a loop)
    Cn = np.array([[pj[f"c{j}_{i}"].iloc[0] for i in range(len(names))] for j in range(len(metrics))], dtype=float)
    # per metric that is a mean over seeds and parameter: the 95 % Student-t half-widths of the derivative and
    # of the elasticity (NaN below two seeds in the mean)
    half = {}
    for k, j in enumerate(sampled):
        n = int(pj[f"sn{k}"].iloc[0])
        t = MC.t_quantile_975(n - 1) / math.sqrt(n) if n > 1 else math.nan
        half[j] = [(t * float(pj[f"sdd{k}_{i}"].iloc[0]), t * float(pj[f"sde{k}_{i}"].iloc[0]))
                   for i in range(len(names))]
    elapsed = time.perf_counter() - t0
    base_vals = vals[0]
    J[~np.isfinite(base_vals), :] = np.nan  # no value, no derivative (the NaN branch's derivative is 0)
    fd_ok = np.isfinite(base_vals)
    if cap_active:  # neither the envelope theorem's derivative nor a difference of re-optimised values holds
        J[metrics.index("optimum.peak_acceleration"), [names.index(n) for n in sorted(no_derivative)]] = np.nan
    piecewise = [m for m in metrics if m.split(".")[-1] in PIECEWISE_CONSTANT]
    J[[metrics.index(m) for m in piecewise], :] = np.nan
    no_value = [m for j, m in enumerate(metrics) if not np.isfinite(base_vals[j])]
    # the points whose tracking loop is flagged (diverged, non-finite, unstable by its poles): named in the notes
    tstatus = pv["tracking_status"].to_numpy() if "tracking_status" in pv else np.zeros(len(pts), int)
    flagged_at = []
    for k, w in enumerate(what):
        if int(tstatus[k]) != _status.OK:
            where = ("the base point" if w[0] == "base" else f"the {w[0]} point of {names[w[1][0]]}"
                     if w[0] in ("low", "high") else
                     f"the finite difference's {'lower' if w[1][1] < 0 else 'upper'} point in {names[w[1][0]]}")
            flagged_at.append(f"{where} ({_status.name(int(tstatus[k]))})")
    recs, oat = [], []
    for j, m in enumerate(metrics):
        for i, n in enumerate(names):
            p, y = base_theta[i], base_vals[j]
            (lo_k,) = [k for k, w in enumerate(what) if w[0] == "fd" and w[1][0] == i and w[1][1] == -1]
            (hi_k,) = [k for k, w in enumerate(what) if w[0] == "fd" and w[1][0] == i and w[1][1] == 1]
            step = what[hi_k][1][2]
            # the differences are at the base point's count: the count's part is added to them as to the derivative
            fd = (vals[hi_k, j] - vals[lo_k, j]) / (2 * step) + Cn[j, i] if fd_ok[j] else math.nan
            if (m == "optimum.peak_acceleration" and n in no_derivative) or m in piecewise:
                fd = math.nan
            with np.errstate(invalid="ignore", divide="ignore"):
                el = J[j, i] * p / y if y != 0 and p != 0 else math.nan
                fd_el = fd * p / y if y != 0 and p != 0 else math.nan
            # + 0.0: an exact zero (a metric the parameter does not move) is 0, not a signed -0
            recs.append({"parameter": n, "metric": m, "parameter_value": p, "value": y,
                         "derivative": float(J[j, i]) + 0.0, "fd_derivative": fd + 0.0, "elasticity": el + 0.0,
                         "fd_elasticity": fd_el + 0.0,
                         **({"count_derivative": float(Cn[j, i]) + 0.0 if np.isfinite(J[j, i]) else math.nan}
                            if counted else {}),
                         "parameter_unit": BT.unit_of(n), "metric_unit": BT.unit_of(m)})
            if sampled:  # NaN where the derivative or the elasticity is; n/a (below) for a metric of no seeds
                hd, he = half[j][i] if j in half else (math.nan, math.nan)
                d_, e_ = recs[-1]["derivative"], recs[-1]["elasticity"]
                recs[-1].update({"derivative_ci_lo": d_ - hd, "derivative_ci_hi": d_ + hd,
                                 "elasticity_ci_lo": e_ - he, "elasticity_ci_hi": e_ + he})
            for kind, c in counts.items():
                recs[-1].update({f"{kind}_seeds": c[0, j], f"fd_{kind}_seeds": max(c[lo_k, j], c[hi_k, j])})
            (lw,) = [k for k, w in enumerate(what) if w[0] == "low" and w[1][0] == i]
            (hg,) = [k for k, w in enumerate(what) if w[0] == "high" and w[1][0] == i]
            with np.errstate(invalid="ignore"):  # inf - inf (a loop unsettled at both ends): NaN
                swing = abs(vals[hg, j] - vals[lw, j])
            oat.append({"parameter": n, "metric": m, "low": pts[lw, i], "base": p, "high": pts[hg, i],
                        "low_metric": vals[lw, j], "base_metric": y, "high_metric": vals[hg, j],
                        "swing": swing,
                        # per row, as in `sensitivity`: the parameters' and metrics' units differ from row to row
                        "parameter_unit": BT.unit_of(n), "metric_unit": BT.unit_of(m)})
            for kind, c in counts.items():
                oat[-1].update({f"low_{kind}_seeds": c[lw, j], f"base_{kind}_seeds": c[0, j],
                                f"high_{kind}_seeds": c[hg, j]})
    sens, oat_df = pd.DataFrame(recs), pd.DataFrame(oat)
    if sampled:  # n/a in the tables where a metric is not a mean over seeds (NaN stays NaN: no interval)
        of_seeds = sens["metric"].isin([metrics[j] for j in sampled]).to_numpy()
        for c in CI_COLUMNS:
            sens[c] = pd.arrays.FloatingArray(sens[c].to_numpy(float), ~of_seeds)
    for df_ in (sens, oat_df):  # -1: a metric whose seeds are not counted, NA in the tables (n/a in Markdown)
        for c in [c for c in df_.columns if c.endswith(tuple(f"{k}_seeds" for k in COUNTS))]:
            df_[c] = df_[c].astype("Int64").mask(df_[c] < 0)
    most = {kind: int(c.max()) for kind, c in counts.items()}
    reason = {"flagged": "A seed flagged at a point (diverged, not finite)",
              "unsettled": "A seed not settled in the window (settling_time inf)"}
    count_note = " ".join(
        f"{reason[kind]} is left out of that point's Monte Carlo mean and counted: {kind}_seeds at the base point, "
        f"fd_{kind}_seeds the more of the two difference points (at most {most[kind]} of {len(seeds)} at any "
        "point)." for kind in counts)
    if count_note:
        count_note += " Where the counts differ, the means are over other seeds and the finite difference does not " \
                      "check the derivative. "
    if cap_active:
        count_note += (f"A cap is active at the base point's optimum ({', '.join(active)}, within 0.1 % of its bound): "
                       "optimum.peak_acceleration has no derivative and no finite difference with respect to "
                       f"{', '.join(sorted(no_derivative)) or 'none of the parameters'} (the envelope theorem leaves "
                       "out the constraint's multiplier; one_at_a_time shows how it moves); the others are exact.")
    out = StudyOutput()
    nonfinite = int((~np.isfinite(sens["derivative"])).sum())
    loops = _loops(metrics)
    note = (f"Derivatives by forward-mode autodiff (jax.jacfwd) at the base point, {_count(names, 'parameter')} x "
            f"{_count(metrics, 'metric')}; elasticity = derivative x parameter / metric (NaN where the base value of "
            "the parameter or of the metric is 0); "
            f"fd_derivative and fd_elasticity by central differences with relative step {cfg['fd_step']:g} "
            "(absolute where the parameter is 0). ")
    if loops:
        note += (f"The loops run {n_base} steps of {dt:g} s, (duration + settle) / dt at the base point, as simulate "
                 "runs them, and the one-at-a-time points their own. ")
    if counted:
        note += (f"The count is piecewise constant in {', '.join(counted)}, so their derivatives are taken along a horizon "
                 "that grows with them: the derivative at the base point's count plus count_derivative, the metric's "
                 "change per step of horizon (half the difference of one step more and one fewer) times d count / "
                 "d parameter (1/dt for move.duration and loop.settle, -(duration + settle)/dt^2 for loop.dt); "
                 "fd_derivative adds the same part to its differences, which are at the base point's count. ")
    if "optimum.peak_acceleration" in metrics:
        note += ("Through the optimiser the optimum's split and shape are held fixed (envelope theorem; exact for "
                 "duration and distance, see jaxtraj/study/sensitivity.py). ")
    if _paths(metrics):
        note += (f"Monte Carlo metrics are means over the same {len(seeds)} seeds at every point (common random "
                 "numbers). derivative_ci_lo/hi and elasticity_ci_lo/hi: their 95 % Student-t intervals over the "
                 "seeds in the base point's mean (the derivative of a mean is the mean of the seeds' derivatives; "
                 "the elasticity, a ratio of two means, by the delta method), the spread of what other seeds "
                 "would give; NaN with fewer than 2 seeds, n/a for a metric of one loop. ")
    if flagged_at:
        note += (f"The tracking loop is flagged at {', '.join(flagged_at)}: its tracking.* metrics are NaN there "
                 "(the status says why: an infeasible plan, a diverged run, or a loop unstable by its poles, whose "
                 "bounded run means nothing). The Monte Carlo metrics are not flagged by the poles, which are of "
                 "the loop with an exact sensor (each path reads its own). ")
    if no_value:
        note += (f"No finite value at the base point, so no derivative: {', '.join(no_value)} (a flagged loop, every "
                 "seed left out of a mean, or a loop not settled in the window). ")
    if piecewise:
        note += (f"{', '.join(piecewise)}: piecewise constant in the parameters (a crossing time or a count), so a "
                 "derivative would be 0 almost everywhere; none is given, and the one-at-a-time table shows how "
                 f"{'it moves' if len(piecewise) == 1 else 'they move'}. ")
    out.tables["sensitivity"] = (sens, [note + count_note],
        {"parameter_value": "", "value": "", "derivative": ""})
    out.tables["one_at_a_time"] = (oat_df, [
        "Each parameter alone at its low and high value, the others at the base point: "
        + ", ".join(f"{n} [{pts[[k for k, w in enumerate(what) if w[0] == 'low' and w[1][0] == i][0], i]:.4g}, "
                    f"{pts[[k for k, w in enumerate(what) if w[0] == 'high' and w[1][0] == i][0], i]:.4g}]"
                    for i, n in enumerate(names))
        + (f" (base x (1 - {cfg['spread']:g}) and base x (1 + {cfg['spread']:g}), the lower the low one, where "
           "[range] gives none)." if len(cfg["range"]) < len(names)
           else ".") + " swing = |high_metric - low_metric|."
        + "".join(f" low/base/high_{kind}_seeds: the {kind} seeds left out of each point's mean." for kind in counts)])
    for m in metrics:
        out.figures[f"tornado_{m.replace('.', '_')}"] = plots.tornado(
            oat_df[oat_df["metric"] == m].to_dict("records"), m, BT.unit_of(m),
            # the metric leads and the study's title is named as such: a planning metric under a title about
            # the tracking error had read as a tracking error (a results review)
            title=f"{m}, one parameter at a time\n(study: {cfg['title']})")
    out.timings = {"compile_and_run": round(elapsed, 4)}
    out.counts = {"parameters": len(names), "metrics": len(metrics), "points": int(len(pts)),
                  "seeds": int(len(seeds)) if _paths(metrics) else 0, "nonfinite_derivatives": nonfinite}
    out.counts.update({f"most_{kind}_seeds": n for kind, n in most.items()})
    if "optimum.peak_acceleration" in metrics:
        out.counts["optimum_cap_active"] = cap_active
    out.summary = [f"{_count(names, 'parameter')} x {_count(metrics, 'metric')} at the base point ({elapsed:.2f} s):"]
    for r in recs:
        ci = (f"95 % CI {r['elasticity_ci_lo']:.4g} to {r['elasticity_ci_hi']:.4g} over the seeds, "
              if np.isfinite(r.get("elasticity_ci_lo", math.nan)) else "")
        # no elasticity where the parameter's or the metric's base value is 0: the derivative then, which has one
        what = ((f"d log {r['metric']} / d log {r['parameter']} = {r['elasticity']:.5g} ({ci}finite differences "
                 f"{r['fd_elasticity']:.5g})") if np.isfinite(r["elasticity"]) or not np.isfinite(r["derivative"]) else
                (f"d {r['metric']} / d {r['parameter']} = {r['derivative']:.5g} {r['metric_unit'] or '1'} per "
                 f"{r['parameter_unit'] or '1'} (finite differences {r['fd_derivative']:.5g}; no elasticity at a "
                 "base value of 0)"))
        out.summary.append(f"  {what}; value {r['value']:.5g} {r['metric_unit']}"
                           + "".join(f"; {r[f'{kind}_seeds']} of {len(seeds)} seeds {kind}, out of the mean"
                                     for kind in COUNTS if r.get(f"{kind}_seeds", -1) > 0)
                           + (f" (the base point's loop is {_status.name(int(tstatus[0]))})"
                              if r["metric"].startswith("tracking.") and int(tstatus[0]) != _status.OK else ""))
    if flagged_at:
        out.summary.append(f"  the tracking loop is flagged at {', '.join(flagged_at)}: NaN there")
    return out


def describe() -> list[str]:
    lines = ["study = \"sensitivity\"; keys: title, description, precision, [at] (base point: any spec field "
             "below), wrt (float spec fields), metrics, spread (default 0.2), [range] (field = [low, high]), "
             "fd_step (default 1e-4), [quick]", "", "metrics:"]
    lines += ["  " + ", ".join(f"peaks.{p}" for p in _PEAKS), "  optimum.peak_acceleration",
              "  tracking.METRIC, montecarlo.PATH.METRIC with PATH in " + ", ".join(S.FEEDBACKS)
              + " and METRIC in " + ", ".join(_TRACK), "  ekf_advantage (mean paired RMS error, ekf - measurement)"]
    return lines


STUDY = register(Study(NAME, "derivatives and elasticities of study metrics by autodiff, with finite-difference "
                       "checks, a one-at-a-time table and tornado charts", SCHEMA, run, parse=parse,
                       describe=describe))
