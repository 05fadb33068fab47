r"""The one builder: specs -> a single-instance kernel.

This is the only place where a plan (Sec. 2-3), the servo (Sec. 4.1, eq 37),
the PID (Sec. 4.2, eqs 34-36), the sensor and the EKF (eqs 28-33) are put
together. Every study, the CLI and the benchmarks call it.

A kernel is built from two things:

* :class:`Static`: everything that picks code or shapes arrays (the profile
  family, the plan kind, the PID form, the feedback path, the plant's state
  dimension, the number of steps, which caps the optimiser must compute). It
  is hashable; a new value compiles again, so the sweep engine groups rows by
  it (:func:`static_of`).
* the values of every float field of :mod:`jaxtraj.specs`, by dotted name,
  passed to the kernel as traced arrays (``row`` for the swept fields,
  ``fixed`` for the others). A new value never recompiles.

:func:`kernel` returns ``kernel(row, fixed) -> {metric: scalar}`` for the
deterministic outputs (peaks, optimum, closed-loop tracking, poles and
margins); :func:`seed_kernel` returns ``kernel(key, row, fixed)`` for the
Monte Carlo outputs (every feedback path of a seed on common noise). Both are
written for one instance; the sweep engine applies ``vmap`` and ``jit`` once,
outside. They are cached on their static arguments, so that the engine's
compiled executables are reused across calls.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtraj import closed_loop as CL
from jaxtraj import compile_cache
from jaxtraj import ekf as E
from jaxtraj import feedback as FB
from jaxtraj import grid as Gd
from jaxtraj import objective as O
from jaxtraj import optimize as Opt
from jaxtraj import pid as PID
from jaxtraj import plant as Pl
from jaxtraj import profile as P
from jaxtraj import specs as S
from jaxtraj import status as _status

__all__ = ["Static", "Optimum", "Outputs", "static_of", "values_of", "n_steps", "kernel", "seed_kernel", "N_ACTIVE",
           "seed_key", "traced_values", "run_one", "trajectories", "plan_profile", "discrete_plant", "pid_parts", "feedback_path", "loop_options", "track",
           "TRACKING_METRICS", "ESTIMATION_METRICS", "OPTIMUM_METRICS", "PEAK_METRICS"]

TRACKING_METRICS = CL.Metrics._fields
#: the (split, shape) an infeasible plan's loop is built at, a harmless feasible point; its tracking metrics
#: are then NaN and its status the plan's
HARMLESS_PLAN = (0.25, P.DEFAULT_SHAPE)
ESTIMATION_METRICS = FB.ESTIMATION_METRICS
PEAK_METRICS = ("cruise_velocity", "peak_velocity", "peak_acceleration", "peak_jerk", "status")
OPTIMUM_METRICS = ("split", "shape", "t1", "p1", "t2", "p2", "cruise_velocity", "peak_velocity",
                   "peak_acceleration", "peak_jerk", "evaluations", "status")


class Optimum(NamedTuple):
    """How the least peak acceleration of a move is found (static)."""

    method: str = "search"  # "search", "adam", "lbfgs" or "grid"
    form: str = "symmetric"  # "symmetric" (split, shape) or "knots" (x1, y1, x2, y2)
    starts: int = 4  # random starts (fold_in(PRNGKey(seed), k)); the best is kept
    seed: int = 0
    grid_n: int = 101
    grid_refine: int = 4


class Static(NamedTuple):
    """The static part of a spec (hashable): code choices and array shapes."""

    family: str
    plan: str  # "split", "optimum" or "file" (resolved into move.split/shape on the host)
    form: str
    derivative: str
    antiwindup: str
    feedforward: bool
    feedback: str
    discretization: str
    inductance: bool
    mode: bool
    n_steps: int
    velocity_cap: bool
    jerk_cap: bool
    p0: tuple
    noisy: bool  # the loop draws noise (a noisy sensor or a random load torque)
    load_noise: bool  # a random load torque is drawn


class Outputs(NamedTuple):
    """What each row computes (static)."""

    peaks: bool = False
    optimum: Optimum | None = None
    tracking: bool = False
    poles: bool = False
    margins: bool = False


def n_steps(duration: float, settle: float, dt: float) -> int:
    """Steps simulated: the move and the settling time after it."""
    return int(math.ceil((duration + settle) / dt))


def static_of(specs: S.Specs) -> Static:
    """The static part of concrete specs."""
    m, p, c, s, lp = specs.move, specs.plant, specs.controller, specs.sensor, specs.loop
    plan = m.plan if m.plan in S.PLANS else "file"
    return Static(m.family, plan, c.form, c.derivative, c.antiwindup, bool(c.feedforward), s.feedback,
                  p.discretization, p.inductance > 0, p.mode_freq > 0, n_steps(m.duration, lp.settle, lp.dt),
                  m.vmax > 0, m.jmax > 0, tuple(tuple(float(x) for x in r) for r in specs.filter.p0),
                  s.feedback != "encoder" or s.noise > 0 or lp.load_noise > 0, lp.load_noise > 0)


def seed_key(root, seed):
    """The key of one seed, ``fold_in(PRNGKey(root), seed)`` (as
    :func:`jaxtraj.montecarlo.seed_key`; ``simulate --seed K`` is row K of a
    Monte Carlo study)."""
    return jax.random.fold_in(jax.random.PRNGKey(root), seed)


def values_of(specs: S.Specs) -> dict:
    """The traced values: every float field by dotted name (a plan file's
    split and shape resolved; a default heading made square-on), and the
    single run's seed (``seeds.root``, ``seeds.first``)."""
    flat = S.flat(specs)
    out = {k: v for k, v in flat.items() if k in S.SWEEPABLE}
    out["seeds.root"], out["seeds.first"] = flat["seeds.root"], flat["seeds.first"]
    if specs.move.plan.endswith(".json"):
        plan = S.read_plan(specs.move.plan)
        out["move.split"], out["move.shape"] = float(plan["split"]), float(plan["shape"])
    if out["sensor.heading"] is None:
        out["sensor.heading"] = -math.pi / 2 if specs.sensor.y > 0 else math.pi / 2
    return out


# ---------------------------------------------------------------------------
# the parts, each from the values v (dotted name -> traced scalar)


def _problem(v) -> O.Problem:
    inf = jnp.inf
    T, D = v["move.duration"], v["move.distance"]
    return O.Problem(T, D, jnp.where(v["move.vmax"] > 0, v["move.vmax"], inf),
                     jnp.where(v["move.jmax"] > 0, v["move.jmax"], inf), v["move.min_cruise"] + 0 * T)


def optimum(v, st: Static, how: Optimum) -> dict:
    """The least peak acceleration of the row's move (Sec. 3): the best of
    ``how.starts`` runs of ``how.method``, or the refined grid."""
    prob = _problem(v)
    form = O.FORMS[how.form]
    if how.method == "grid":
        g = Gd.optimum(prob, how.grid_n, how.grid_refine, st.velocity_cap, st.jerk_cap)
        x, evals = g.x, g.evaluations
    else:
        keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.PRNGKey(how.seed), k))(jnp.arange(how.starts))

        def one(k):
            u0, _ = Opt.start_point(k, form, prob)
            return Opt.solve(how.method, form, prob, u0, Opt.Options(), st.velocity_cap, st.jerk_cap)

        r = jax.vmap(one)(keys)
        best = jnp.argmin(r.value)
        x, evals = r.x[best], jnp.sum(r.evaluations)
    d = Opt.describe(form, x, prob)
    return {**{k: d[k] for k in OPTIMUM_METRICS if k not in ("evaluations", "status")}, "evaluations": evals,
            "status": d["status"]}


def plan_profile(v, st: Static) -> tuple[P.Profile, jax.Array]:
    """The profile tracked and its status (infeasible rows are built at a
    harmless point and flagged)."""
    T, D = v["move.duration"], v["move.distance"]
    if st.family == "cubic":
        return P.cubic(T, D), jnp.asarray(_status.OK, jnp.int32)
    if st.family == "quintic":
        return P.quintic(T, D), jnp.asarray(_status.OK, jnp.int32)
    w, s = v["move.split"], v["move.shape"]
    if st.plan == "optimum":
        d = optimum(v, st, Optimum())
        w, s, stat = d["split"], d["shape"], d["status"]
    else:
        stat = P.split_status(T, D, w, s)
    ok = stat == _status.OK
    w = jnp.where(ok, w, HARMLESS_PLAN[0])
    s = jnp.where(ok, s, HARMLESS_PLAN[1])
    if st.family == "trapezoid":
        return P.trapezoid(T, D, w), stat.astype(jnp.int32)
    return P.three_stage_split(T, D, w, s, check=False), stat.astype(jnp.int32)


def servo(v) -> Pl.ServoParams:
    """The paper's servo (Table 1, eq 37) with the row's multipliers."""
    base = Pl.paper_servo(L=v["plant.inductance"])
    return base._replace(Bm=base.Bm * v["plant.inertia_scale"], Am=base.Am * v["plant.torque_scale"],
                         fm=base.fm * v["plant.friction_scale"])


def discrete_plant(v, st: Static, dtype) -> Pl.Discrete:
    """The row's plant, discretised in the widest float JAX has enabled and
    run in ``dtype``."""
    mode = Pl.FlexMode(v["plant.mode_freq"], v["plant.mode_damping"]) if st.mode else None
    A, B = Pl.state_space(servo(v), inductance=st.inductance, mode=mode)
    d = Pl.discretize(A, B, v["loop.dt"], st.discretization)
    return d._replace(Ad=d.Ad.astype(dtype), Bd=d.Bd.astype(dtype))


def pid_parts(v, st: Static) -> tuple[PID.PIDGains, PID.PIDOptions]:
    """Gains and options of the row's PID (a zero voltage limit: none)."""
    lim = v["controller.u_limit"]
    kv = ka = 0.0
    if st.feedforward:
        Hm, N1, _ = Pl.first_order(servo(v))
        kv, ka = PID.inverse_model_feedforward(Hm, N1)
    opts = PID.PIDOptions(form=st.form, derivative=st.derivative, antiwindup=st.antiwindup,
                          tf=v["controller.tf"], u_min=jnp.where(lim > 0, -lim, -jnp.inf),
                          u_max=jnp.where(lim > 0, lim, jnp.inf), kb=v["controller.kb"], kv=kv, ka=ka)
    return PID.PIDGains(v["controller.kp"], v["controller.ki"], v["controller.kd"]), opts


def feedback_path(v, st: Static, path: str, disc: Pl.Discrete) -> FB.Feedback:
    """The sensor and estimator ``path`` (one of :data:`jaxtraj.specs.FEEDBACKS`)."""
    if path == "encoder":
        return FB.encoder(v["sensor.noise"])
    sensor = E.Sensor(v["sensor.x"], v["sensor.y"], v["sensor.heading"], v["sensor.range_std"],
                      v["sensor.azimuth_std"])
    if path == "measurement":
        return FB.measurement(sensor)
    cfg = FB.EKFConfig(q=v["filter.q"], P0=jnp.asarray(st.p0), nees_limit=v["filter.nees_limit"])
    model = (disc.Ad, disc.Bd[:, 0]) if path == "ekf_model" else None
    return FB.ekf(sensor, v["loop.dt"], cfg, model=model)


def loop_options(v, st: Static) -> CL.LoopOptions:
    # a static zero load noise draws no random torque (closed_loop.load_torque)
    return CL.LoopOptions(dt=v["loop.dt"], n_steps=st.n_steps, load=v["loop.load"], load_step=v["loop.load_step"],
                          load_step_time=v["loop.load_step_time"],
                          load_noise=v["loop.load_noise"] if st.load_noise else 0.0, noise=v["sensor.noise"])


def track(v, st: Static, key=None, path: str | None = None, record: str = "metrics", disc=None, n_active=None):
    """One closed loop of the row: ``(Metrics, estimation[, Trajectory])``;
    the metrics are NaN and the status the plan's where the plan is infeasible.
    ``disc``: the row's :func:`discrete_plant`, when the caller has it;
    ``n_active``: the metrics over the run's first ``n_active`` of
    ``st.n_steps`` steps (:func:`jaxtraj.closed_loop.track`)."""
    dtype = v["controller.kp"].dtype
    prof, plan_st = plan_profile(v, st)
    disc = discrete_plant(v, st, dtype) if disc is None else disc
    gains, popts = pid_parts(v, st)
    fb = feedback_path(v, st, path or st.feedback, disc)
    out = CL.track(prof, disc.Ad, disc.Bd, gains, fb, popts, loop_options(v, st), key, record=record,
                   n_active=n_active)
    m = out[0]
    bad_plan = plan_st != _status.OK
    m = m._replace(**{k: jnp.where(bad_plan, jnp.nan, getattr(m, k)) for k in TRACKING_METRICS if k != "status"},
                   status=jnp.where(bad_plan, plan_st, m.status))
    return (m, *out[1:])


def loop_block(disc: Pl.Discrete, st: Static):
    """The carriage block the sensor closes (the arm mode is one-way coupled)."""
    n = 2 if st.mode else disc.Ad.shape[0]
    return disc.Ad[:n, :n], disc.Bd[:n]


def guarded_loop(v, st: Static, disc: Pl.Discrete):
    """``(Ad, Bd, gains, finite)``: the carriage block the sensor closes and the PID's gains, the block zeroed
    where the model is not finite (a plant outside what the discretisation can hold has no poles or
    margins: the caller's NaN, never the "inf" of a finite loop with no crossing)."""
    Ad, Bd = loop_block(disc, st)
    gains, _ = pid_parts(v, st)
    finite = jnp.all(jnp.isfinite(Ad)) & jnp.all(jnp.isfinite(Bd))
    return jnp.where(finite, Ad, 0.0), jnp.where(finite, Bd, 0.0), gains, finite


def flag_unstable(m: CL.Metrics, v, st: Static, disc: Pl.Discrete) -> CL.Metrics:
    """The tracking metrics of :func:`track` with the row's closed-loop poles
    taken into its status: a loop unstable by its poles (or with a non-finite
    model) but still inside the divergence bound at the end of the window is
    ``UNSTABLE`` and its metrics NaN, as a diverged one's are (finite numbers
    of an unstable loop mean nothing; a sensitivity had differentiated them).
    No gradient flows through the poles (``stop_gradient``): they only flag."""
    sg = jax.lax.stop_gradient
    Ad, Bd, gains, finite = guarded_loop(v, st, disc)
    s = CL.stability(sg(Ad), sg(Bd), PID.PIDGains(*(sg(g) for g in gains)), sg(v["loop.dt"]),
                     sg(v["controller.tf"]))
    bad = (m.status == _status.OK) & ~(s.stable & finite)
    return m._replace(**{k: jnp.where(bad, jnp.nan, getattr(m, k)) for k in TRACKING_METRICS if k != "status"},
                      status=jnp.where(bad, _status.UNSTABLE, m.status).astype(jnp.int32))


def _peaks(v, st: Static) -> dict:
    prof, stat = plan_profile(v, st)
    pk = P.peaks(prof)
    cruise = P.cruise_velocity(prof) if prof.coeffs.shape[0] == 3 else jnp.full_like(pk.velocity, jnp.nan)
    finite = jnp.isfinite(pk.velocity) & jnp.isfinite(pk.acceleration)
    stat = jnp.where((stat == _status.OK) & ~finite, _status.NONFINITE, stat)
    ok = stat == _status.OK
    mask = lambda x: jnp.where(ok, x, jnp.nan)  # noqa: E731
    return {"cruise_velocity": mask(cruise), "peak_velocity": mask(pk.velocity),
            "peak_acceleration": mask(pk.acceleration), "peak_jerk": mask(pk.jerk), "status": stat}


def traced_values(specs: S.Specs, dtype) -> dict:
    """:func:`values_of` as arrays: floats in ``dtype``, seeds as int32."""
    return {k: jnp.asarray(x, jnp.int32 if k.startswith("seeds.") else dtype) for k, x in values_of(specs).items()}


@functools.lru_cache(maxsize=64)
def _one(st: Static, record: str, paths: tuple):
    def go(v):
        key = seed_key(v["seeds.root"], v["seeds.first"]) if st.noisy or paths else None
        if not paths:
            return track(v, st, key, record=record)
        return {p: track(v, st, key, p, record=record) for p in paths}

    return jax.jit(go)


def run_one(specs: S.Specs, record: str = "metrics", dtype=None, paths: tuple = ()):
    """One closed loop of concrete specs, jitted (one compile per static
    part; new values do not recompile): ``(Metrics, estimation[, Trajectory])``,
    or with ``paths`` a dict of them per feedback path on the same noise."""
    dtype = dtype or jnp.result_type(float)
    return jax.device_get(_one(static_of(specs), record, tuple(paths))(traced_values(specs, dtype)))


@functools.lru_cache(maxsize=32)
def _many(st: Static, paths: tuple):
    def go(v, seeds):
        def one(sd):
            key = seed_key(v["seeds.root"], sd)
            disc = discrete_plant(v, st, v["controller.kp"].dtype)
            return {p: track(v, st, key, p, record="trajectory", disc=disc) for p in paths}

        return jax.vmap(one)(seeds)

    return jax.jit(go)


def trajectories(specs: S.Specs, seeds, paths: tuple, dtype=None) -> dict:
    """Time series of every feedback path in ``paths`` for each seed (the few
    runs a figure draws): ``{path: (Metrics, estimation, Trajectory)}`` with
    the seed on the leading axis."""
    dtype = dtype or jnp.result_type(float)
    return jax.device_get(_many(static_of(specs), tuple(paths))(traced_values(specs, dtype),
                                                               jnp.asarray(seeds, jnp.int32)))


#: a row column that is not a spec field: the row's own step count, where rows of several counts share one
#: compiled kernel of ``st.n_steps`` steps (:func:`jaxtraj.batch.run`); the row's metrics are those of its first
#: ``N_ACTIVE`` steps, as a run of that many steps gives them (:func:`jaxtraj.closed_loop.track`'s ``n_active``)
N_ACTIVE = "loop.n_active"


@functools.lru_cache(maxsize=256)
def kernel(st: Static, outputs: Outputs):
    """``kernel(row, fixed) -> {column: scalar}`` for the deterministic outputs.

    Columns: ``peaks.*``, ``optimum.*``, ``tracking.*`` (the closed-loop
    metrics of the spec's feedback path on seed ``seeds.first``, and with
    ``poles``/``margins`` the spectral radius, stability flag and margins of
    the loop with an exact sensor). A row with an :data:`N_ACTIVE` column
    runs its loop for that many of ``st.n_steps`` steps (the kernel's program
    differs by the row's keys, so its name need not say it)."""

    def k(row, fixed):
        v = {**fixed, **row}
        dtype = v["controller.kp"].dtype
        out = {}
        if outputs.peaks:
            out.update({f"peaks.{n}": x for n, x in _peaks(v, st).items()})
        if outputs.optimum is not None:
            opt = optimum(v, st, outputs.optimum)
            # a flagged row's metrics are NaN (an infeasible cap's end point is not an optimum); its
            # status and evaluations stay
            ok = opt["status"] == _status.OK
            out.update({f"optimum.{n}": x if n in ("status", "evaluations") else jnp.where(ok, x, jnp.nan)
                        for n, x in opt.items()})
        disc = discrete_plant(v, st, dtype) if outputs.tracking or outputs.poles or outputs.margins else None
        if outputs.tracking:
            # a noiseless loop draws nothing: random numbers are a large share of a step's cost
            key = seed_key(v["seeds.root"], v["seeds.first"]) if st.noisy else None
            m, est = track(v, st, key, disc=disc, n_active=v.get(N_ACTIVE))
            out.update({f"tracking.{n}": x for n, x in m._asdict().items()})
            out.update({f"tracking.{n}": x for n, x in est.items()})
        if outputs.tracking or outputs.poles or outputs.margins:
            Ad, Bd, gains, finite = guarded_loop(v, st, disc)  # a non-finite model: NaN poles and margins
            nan = jnp.full((), jnp.nan, dtype)
            if outputs.tracking or outputs.poles:
                # the poles give the tracking status too, asked for or not: a loop unstable by its poles but
                # still inside the divergence bound at the end of the window is flagged, not "ok" (it had been
                # only with tracking.poles; a Jury test instead of the eigenvalues is not robust enough:
                # results/bench/README.md, "GPU")
                s = CL.stability(Ad, Bd, gains, v["loop.dt"], v["controller.tf"])
                stable = s.stable & finite
                if outputs.poles:
                    out["tracking.spectral_radius"] = jnp.where(finite, s.spectral_radius, nan)
                    out["tracking.stable"] = stable
                if outputs.tracking:
                    st_ = out["tracking.status"]
                    out["tracking.status"] = jnp.where((st_ == _status.OK) & ~stable, _status.UNSTABLE,
                                                       st_).astype(jnp.int32)
            if outputs.margins:
                mg = CL.margins(Ad, Bd, gains, v["loop.dt"], v["controller.tf"])
                out["tracking.gain_margin"] = jnp.where(finite, mg.gain_margin, nan)
                out["tracking.phase_margin"] = jnp.where(finite, mg.phase_margin, nan)
        return out

    # named: a sweep keeps its traced chunk on disk (compile_cache.program); (st, outputs) is all it closes over
    return compile_cache.named(k, f"build.kernel/{st!r}/{outputs!r}")


@functools.lru_cache(maxsize=256)
def seed_kernel(st: Static, paths: tuple[str, ...]):
    """``kernel(key, row, fixed) -> {"{path}.{metric}": scalar}``: the closed
    loop of every feedback path in ``paths`` on the same noise (the key of
    the row's seed), for :func:`jaxtraj.montecarlo.run`; a row's
    :data:`N_ACTIVE` column as in :func:`kernel`."""

    def k(key, row, fixed):
        v = {**fixed, **row}
        out = {}
        disc = discrete_plant(v, st, v["controller.kp"].dtype)
        for path in paths:
            m, est = track(v, st, key, path, disc=disc, n_active=v.get(N_ACTIVE))
            out.update({f"{path}.{n}": x for n, x in {**m._asdict(), **est}.items()})
        return out

    return compile_cache.named(k, f"build.seed_kernel/{st!r}/{paths!r}")
