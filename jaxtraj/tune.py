r"""Tuning by gradient through the closed loop (beyond the paper, which grids
nothing and tunes its PID by hand; Sec. 4.2's loop and its EKF).

The whole loop of :mod:`jaxtraj.build` (plan, ZOH plant, PID, EKF, metrics)
is a JAX function of its parameters, so a tracking metric can be descended
by its gradient: through the closed-loop scan (2,500 steps on the paper's
move; reverse mode stores the scan's carries, about half a megabyte per run,
so no checkpointing is needed), the sampled open loop's margins and the
closed-loop poles.

**What is minimised.** The mean of one tracking metric (``objective``, e.g.
``rms_error``; of its magnitude for the signed ``final_error``) over the
training seeds, on common random numbers (the same noise for every parameter
value); with ``robust`` plant variants (e.g. the
inertia at 0.7, 1 and 1.3 times nominal) the worst case or the mean over
them. The held-out seeds are never used in training; they give the
``holdout_objective`` of the result.

**Parameters.** Gains, the derivative filter and the EKF's ``q`` in log space
(they stay positive), over a wide box that the optimiser reaches only at
extremes (:data:`PARAMS`); the plan's ``split`` and ``shape`` linearly in their
range. The optimiser sees the unit cube through ``u = (1 - cos z) / 2``
(:func:`jaxtraj.gradient.minimize`, optax Adam or L-BFGS); many starts are
vmapped in one compiled call (:func:`start_kernel`, run by
:func:`jaxtraj.sweep.run`), the first at the base point, the others random in
a start box (the ``pid_gains`` grid's range).

**Constraints: a quadratic penalty with continuation, checked exactly.** The
gain margin, the phase margin (of the loop with an exact sensor, as
``simulate`` reports them), the peak control voltage and the spectral radius
enter as ``mu * sum(max(0, g_i)^2)`` of normalised violations ``g_i``
(``log(gm_min) - |log(gm)|``, ``(pm_min - pm) / pm_min``,
``(u_peak - u_max) / u_max``, ``rho - 1``), with ``mu`` raised over rounds
(:data:`MUS`) and the targets backed off by :data:`BACKOFF` inside the feasible
side, so that the penalised optimum lies inside the constraints rather than
on their far side. The gain margin is python-control's, the phase crossover's
margin nearest 1 on a log scale; below 1 it is a lower margin (the loop goes
unstable when the gains fall by that factor), so ``gm_min`` bounds it as a
factor either way: ``gm >= gm_min`` or ``gm <= 1 / gm_min``. (Read as
``gm >= gm_min`` alone, a lower margin of 0.05 (a 20x drop) counted as a
violation: the EKF case's descent had stopped where its two margins, 0.0506
and 19.75, tied, with neither constraint near.) Each start's result is then
checked exactly, with :func:`jaxtraj.closed_loop.margins` and the poles,
without the backoff; the best start that meets every constraint and whose
every training run is OK wins. A start whose loop is unstable or non-finite
is flagged and dropped, never raised.

**Gradients at the margins.** The margins are found by a grid and bisection,
whose crossing frequency has no gradient. The crossing is differentiated
implicitly instead: one Newton step ``w* - f(w*) / f'(w*)`` from the
bisected ``w*`` under ``stop_gradient`` has the value ``w*`` (``f(w*) = 0``)
and the derivative ``-f_theta / f_w`` of the implicit function theorem
(:func:`margins`). Where the selected crossing switches (two crossings of
equal margin) the margin is not differentiable; the gradient is that of the
crossing selected.

**Non-smooth metrics.** ``max_error``, ``overshoot`` and ``peak_control`` are
maxima over the run: their gradient is that of the step attaining the max (a
subgradient where two tie). ``settling_time`` is piecewise constant in the
parameters (the last sample outside the band): its gradient is zero almost
everywhere, so it is not offered as an objective. A saturated control has no
gradient with respect to the gains while saturated; tune with the voltage
constraint (``u_limit``) rather than a saturating loop.

Written for one start (:func:`start_kernel`) and one point
(:func:`point_kernel`); vmap and jit are applied by the sweep engine. The
kernels are cached by their (hashable) :class:`Tuning`, so that a second run
of the same static choices, with other base values, does not compile again.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtraj import build as B
from jaxtraj import closed_loop as CL
from jaxtraj import compile_cache
from jaxtraj import gradient as G
from jaxtraj import pid as PID
from jaxtraj import status as _status

__all__ = ["PARAMS", "OBJECTIVES", "SIGNED", "objective_label", "MUS", "BACKOFF", "Tuning", "margins", "evaluate",
           "violations", "start_kernel", "point_kernel", "seed_split", "to_x", "to_u", "margin_factor", "nearest_one"]


class Param(NamedTuple):
    field: str  # the spec field it sets
    log: bool  # searched in log space
    box: tuple  # the search box (wide: the optimiser should not end on it)
    start: tuple  # where random starts are drawn (the pid_gains grid's range for the gains)


#: the parameters ``--tune`` may name
PARAMS = {
    "kp": Param("controller.kp", True, (1e-2, 1e6), (10.0, 3000.0)),
    "ki": Param("controller.ki", True, (1e-2, 1e7), (10.0, 30000.0)),
    "kd": Param("controller.kd", True, (1e-5, 1e3), (0.01, 10.0)),
    "tf": Param("controller.tf", True, (1e-6, 1.0), (1e-4, 1e-2)),
    "q": Param("filter.q", True, (1e-6, 1e6), (1e-3, 1e2)),
    "split": Param("move.split", False, (0.02, 0.5), (0.1, 0.45)),
    "shape": Param("move.shape", False, (0.05, 1.0), (0.2, 1.0)),
}
#: tracking metrics that can be minimised (settling_time is piecewise constant: no gradient)
OBJECTIVES = ("rms_error", "max_error", "final_error", "overshoot", "control_effort", "peak_control")
#: objectives that are signed: their magnitude is minimised (a final error of -0.04 mm is not better than
#: 0 mm, and the multiplicative penalty and the log rank need a value >= 0)
SIGNED = ("final_error",)


def objective_label(objective: str) -> str:
    """What the objective's values are the mean of: ``|final_error|`` for a signed metric."""
    return f"|{objective}|" if objective in SIGNED else objective


#: penalty weights of the continuation rounds
MUS = (10.0, 100.0, 1000.0)
#: the targets are moved this far (relative) inside the feasible side during the descent
BACKOFF = 0.02


class Tuning(NamedTuple):
    """What a tuning run computes (static: hashable, one compile per value).

    ``train`` and ``holdout`` are the seeds (``seeds.root`` from the base
    values); ``robust_values`` the values of ``robust_field`` the objective
    runs on (empty: the base plant only); ``u_limit`` 0 means no voltage
    constraint. ``path_len`` records the first accepted points of each start
    for the convergence figure."""

    st: B.Static
    names: tuple
    objective: str = "rms_error"
    min_gain_margin: float = 2.0
    min_phase_margin: float = 30.0
    u_limit: float = 0.0
    robust_field: str = ""
    robust_values: tuple = ()
    robust_mode: str = "worst"
    train: tuple = (0,)
    holdout: tuple = ()
    optimizer: str = "lbfgs"
    iters: int = 40
    mus: tuple = MUS
    backoff: float = BACKOFF
    path_len: int = 0


def seed_split(st: B.Static, first: int, n_train: int, n_holdout: int) -> tuple[tuple, tuple]:
    """The training seeds and the held-out seeds after them; a noiseless loop
    draws nothing, so one run stands for every seed (and nothing is held out)."""
    if not st.noisy:
        return (first,), ()
    return tuple(range(first, first + n_train)), tuple(range(first + n_train, first + n_train + n_holdout))


def to_x(names: tuple, u):
    """Unit-cube coordinates -> parameter values (each in its box)."""
    out = []
    for i, n in enumerate(names):
        p = PARAMS[n]
        lo, hi = p.box
        out.append(jnp.exp(math.log(lo) + u[i] * (math.log(hi) - math.log(lo))) if p.log else lo + u[i] * (hi - lo))
    return jnp.stack(out)


def to_u(names: tuple, x):
    """Parameter values -> unit-cube coordinates (clipped to the box)."""
    out = []
    for i, n in enumerate(names):
        p = PARAMS[n]
        lo, hi = p.box
        u = (jnp.log(x[i]) - math.log(lo)) / (math.log(hi) - math.log(lo)) if p.log else (x[i] - lo) / (hi - lo)
        out.append(jnp.clip(u, 0.0, 1.0))
    return jnp.stack(out)


def margins(Ad, Bd, gains: PID.PIDGains, dt, tf) -> tuple:
    """Gain and phase margins of :func:`jaxtraj.closed_loop.margins` with
    gradients: the crossings differentiated implicitly (module docstring)."""
    sg = jax.lax.stop_gradient
    mg = CL.margins(sg(Ad), sg(Bd), PID.PIDGains(*(sg(g) for g in gains)), sg(dt), sg(tf))
    L = CL.open_loop(Ad, Bd, gains, dt, tf)

    def newton(f, w0):
        ok = jnp.isfinite(w0)
        w = jnp.where(ok, w0, 1.0)  # a safe point where there is no crossing (the branch is not taken)
        return jnp.where(ok, w - f(w) / sg(jax.grad(f)(w)), 1.0)

    wpc = newton(lambda w: jnp.imag(L(w)), mg.phase_crossover)
    wgc = newton(lambda w: jnp.abs(L(w)) - 1.0, mg.gain_crossover)
    gm = jnp.where(jnp.isfinite(mg.phase_crossover), 1.0 / jnp.abs(L(wpc)), mg.gain_margin)
    pm = jnp.where(jnp.isfinite(mg.gain_crossover), jnp.degrees(jnp.angle(L(wgc))) % 360.0 - 180.0,
                   mg.phase_margin)
    return gm, pm


def _values(tun: Tuning, v0: dict, x) -> dict:
    return {**v0, **{PARAMS[n].field: x[i] for i, n in enumerate(tun.names)}}


def evaluate(tun: Tuning, v0: dict, x, seeds: tuple, smooth: bool = True) -> dict:
    """The objective and the constraint values at parameters ``x`` (in the
    order of ``tun.names``) over ``seeds``: worst case or mean over the
    robust variants; margins and peak control the worst over them."""
    st = tun.st
    v = _values(tun, v0, x)
    dtype = v["controller.kp"].dtype
    variants = [{tun.robust_field: jnp.asarray(r, dtype)} for r in tun.robust_values] or [{}]
    objs, gms, pms, rhos, peaks, oks = [], [], [], [], [], []
    for extra in variants:
        vv = {**v, **extra}
        disc = B.discrete_plant(vv, st, dtype)
        if st.noisy:
            keys = jax.vmap(lambda s: B.seed_key(vv["seeds.root"], s))(jnp.asarray(seeds, jnp.int32))
            m = jax.vmap(lambda k: B.track(vv, st, k, disc=disc)[0])(keys)
        else:  # a noiseless loop draws nothing: every seed gives the same run
            m = jax.tree.map(lambda a: a[None], B.track(vv, st, None, disc=disc)[0])
        val = getattr(m, tun.objective)
        objs.append(jnp.mean(jnp.abs(val) if tun.objective in SIGNED else val))
        peaks.append(jnp.max(m.peak_control))
        oks.append(jnp.all(m.status == _status.OK))
        Ad, Bd = B.loop_block(disc, st)
        gains, _ = B.pid_parts(vv, st)
        rhos.append(CL.stability(Ad, Bd, gains, vv["loop.dt"], vv["controller.tf"]).spectral_radius)
        if smooth:
            gm, pm = margins(Ad, Bd, gains, vv["loop.dt"], vv["controller.tf"])
        else:
            mg = CL.margins(Ad, Bd, gains, vv["loop.dt"], vv["controller.tf"])
            gm, pm = mg.gain_margin, mg.phase_margin
        gms.append(gm)
        pms.append(pm)
    objs = jnp.stack(objs)
    obj = jnp.max(objs) if tun.robust_mode == "worst" else jnp.mean(objs)
    return {"objective": obj, "gain_margin": nearest_one(jnp.stack(gms)), "phase_margin": jnp.min(jnp.stack(pms)),
            "spectral_radius": jnp.max(jnp.stack(rhos)), "peak_control": jnp.max(jnp.stack(peaks)),
            "runs_ok": jnp.all(jnp.stack(oks))}


def margin_factor(gm):
    """The factor by which the gains may change, up or down, before the loop
    goes unstable, of a gain margin ``gm`` (python-control's: below 1 a lower
    margin): ``max(gm, 1 / gm)``."""
    return jnp.exp(jnp.abs(jnp.log(gm)))


def nearest_one(gms):
    """The gain margin nearest 1 on a log scale among ``gms`` (the worst over
    robust variants, as :func:`jaxtraj.closed_loop.margins` picks among the
    crossings; the smallest would pick a lower margin of 0.05 over an upper
    one of 2.5). NaN where any is NaN."""
    worst = gms[jnp.argmin(jnp.abs(jnp.log(gms)))]
    return jnp.where(jnp.any(jnp.isnan(gms)), jnp.nan, worst)


def violations(tun: Tuning, ev: dict, backoff: float):
    """Normalised constraint violations (> 0: violated)."""
    gm_t = tun.min_gain_margin * (1.0 + backoff)
    pm_t = tun.min_phase_margin * (1.0 + backoff)
    g = [ev["spectral_radius"] - (1.0 - backoff * 1e-3)]
    if tun.min_gain_margin > 0:
        g.append(math.log(gm_t) - jnp.abs(jnp.log(ev["gain_margin"])))  # a factor, up or down
    if tun.min_phase_margin > 0:
        g.append((pm_t - ev["phase_margin"]) / pm_t)
    if tun.u_limit > 0:
        u_t = tun.u_limit * (1.0 - backoff)
        g.append((ev["peak_control"] - u_t) / u_t)
    return jnp.stack(g)


def feasible(tun: Tuning, ev: dict):
    """Every constraint met exactly (no backoff) and every run OK."""
    return jnp.all(violations(tun, ev, 0.0) <= 0.0) & ev["runs_ok"] & (ev["spectral_radius"] < 1.0)


@functools.lru_cache(maxsize=64)
def start_kernel(tun: Tuning):
    """``kernel(row, fixed)`` for :func:`jaxtraj.sweep.run`: one start
    (``row["u.NAME"]``: its unit-cube coordinates) descended over the
    continuation rounds, then checked exactly. ``fixed`` holds the base
    point's values (:func:`jaxtraj.build.values_of`)."""
    names = tun.names

    def kernel(row, fixed):
        v0 = {**fixed, **{k: val for k, val in row.items() if k in fixed}}  # a row may set base fields too
        u0 = jnp.stack([row[f"u.{n}"] for n in names])

        def one_round(u, mu):
            # the penalty weight is traced: the rounds share one compiled descent
            def loss(x):
                ev = evaluate(tun, v0, x, tun.train)
                viol = jnp.maximum(violations(tun, ev, tun.backoff), 0.0)
                pen = jnp.minimum(mu * jnp.sum(viol ** 2), 600.0)
                exact = jnp.maximum(violations(tun, ev, 0.0), 0.0)
                ok = jnp.all(exact <= 0.0) & ev["runs_ok"]
                # the merit that keeps the best iterate: any feasible point beats any infeasible one
                rank = jnp.where(ok, jnp.log(ev["objective"]), 1e3 + jnp.sum(exact))
                return ev["objective"] * jnp.exp(pen), jnp.where(jnp.isfinite(rank), rank, jnp.inf)

            r = G.minimize(loss, lambda uu: to_x(names, uu), u, tun.optimizer, max_iter=tun.iters,
                           learning_rate=0.05, decay=0.995, path_len=tun.path_len)
            return to_u(names, r.x), (r.evaluations, r.iterations, r.skipped, r.path_value, r.path_evals,
                                      r.path_len)

        u, (ev_n, it_n, sk_n, pv, pe, pn) = jax.lax.scan(one_round, u0, jnp.asarray(tun.mus, u0.dtype))
        evals, iters, skipped = jnp.sum(ev_n), jnp.sum(it_n), jnp.sum(sk_n)
        x = to_x(names, u)
        ev = evaluate(tun, v0, x, tun.train, smooth=False)  # the exact check, as simulate computes it
        ev0 = evaluate(tun, v0, to_x(names, u0), tun.train, smooth=False)
        ok = feasible(tun, ev)
        finite = jnp.isfinite(ev["objective"]) & jnp.all(jnp.isfinite(x))
        stat = jnp.where(~finite, _status.NONFINITE,
                         jnp.where(ev["spectral_radius"] >= 1.0, _status.UNSTABLE,
                                   jnp.where(ok, _status.OK, _status.INFEASIBLE)))
        out = {f"x.{n}": x[i] for i, n in enumerate(names)}
        out.update({k: val for k, val in ev.items() if k != "runs_ok"})
        out.update({"start_objective": ev0["objective"], "start_feasible": feasible(tun, ev0), "feasible": ok,
                    "evaluations": evals, "iterations": iters, "skipped": skipped,
                    "status": stat.astype(jnp.int32)})
        if tun.path_len:
            # the merit of the accepted points of each round, against the cumulative evaluations
            before = jnp.cumsum(ev_n) - ev_n
            for k in range(len(tun.mus)):
                for j in range(tun.path_len):
                    out[f"path.{k}.{j}.rank"] = jnp.where(j < pn[k], pv[k, j], jnp.nan)
                    out[f"path.{k}.{j}.evals"] = jnp.where(j < pn[k], before[k] + pe[k, j], -1)
        return out

    return compile_cache.named(kernel, f"tune.start/{tun!r}")  # tun: all that it closes over


@functools.lru_cache(maxsize=64)
def point_kernel(tun: Tuning, seeds: tuple):
    """``kernel(row, fixed)``: the exact objective and constraints at the
    parameters ``row["x.NAME"]`` over ``seeds`` (the held-out seeds, or the
    training ones for a grid of gains)."""

    def kernel(row, fixed):
        x = jnp.stack([row[f"x.{n}"] for n in tun.names])
        ev = evaluate(tun, {**fixed, **{k: val for k, val in row.items() if k in fixed}}, x, seeds, smooth=False)
        return {**{k: val for k, val in ev.items() if k != "runs_ok"}, "feasible": feasible(tun, ev),
                "runs_ok": ev["runs_ok"]}

    return compile_cache.named(kernel, f"tune.point/{tun!r}/{tuple(seeds)!r}")
