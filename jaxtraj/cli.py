"""The ``jaxtraj`` command line.

``jaxtraj profile`` plans one move and prints its knots, cruise velocity and
exact peaks; ``jaxtraj study`` runs a study file into ``results/``;
``jaxtraj list`` lists the study files; ``jaxtraj bench`` runs a benchmark.

Bad input prints one line on stderr and exits with status 2, no traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import jaxtraj


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse would add the usage)
        raise _UsageError(f"{self.prog}: {message}")


class _UsageError(Exception):
    pass


def _finite_or_none(x: float):
    x = float(x)
    return x if math.isfinite(x) else None


def _cmd_profile(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxtraj import profile as P

    fam = args.family
    if args.knots is not None and fam != "three-stage":
        raise ValueError(f"--knots: only for --family three-stage, not {fam!r}")
    if args.knots is not None and args.split is not None:
        raise ValueError("--knots and --split: give one of them, not both")
    split = 0.21 if args.split is None else args.split
    T, D = args.duration, args.distance
    # checks on the host first, then one jitted build-and-measure call
    # (eager JAX would compile every primitive on its own)
    if fam == "three-stage" and args.knots is not None:
        P.check_knots(P.Knots(*args.knots), T, D)
        build, params = (lambda: P.three_stage(P.Knots(*args.knots), T, D)), {"knots": args.knots}
    elif fam == "three-stage":
        P.check_split(T, D, split, args.shape)
        build, params = (lambda: P.three_stage_split(T, D, split, args.shape)), {"split": split, "shape": args.shape}
    elif fam == "trapezoid":
        P.check_split(T, D, split)
        build, params = (lambda: P.trapezoid(T, D, split)), {"split": split}
    else:
        P.check_move(T, D)
        build, params = (P.cubic if fam == "cubic" else P.quintic), {}
        build = (lambda f=build: f(T, D))

    @jax.jit
    def measure():
        prof = build()
        return prof, P.peaks(prof), P.cruise_velocity(prof), P.evaluate(prof, prof.breaks).position

    prof, pk, cruise, positions = jax.device_get(measure())
    breaks = [float(b) for b in prof.breaks]
    positions = [float(p) for p in positions]
    out = {
        "family": fam,
        "duration": args.duration,
        "distance": args.distance,
        **params,
        "knots": {"t": breaks, "position": positions},
        # single-segment families have no cruise stage
        "cruise_velocity": float(cruise) if prof.coeffs.shape[0] == 3 else None,
        "peak_velocity": _finite_or_none(pk.velocity),
        "peak_acceleration": _finite_or_none(pk.acceleration),
        "peak_jerk": _finite_or_none(pk.jerk),
        "units": {"t": "s", "position": "mm", "velocity": "mm/s", "acceleration": "mm/s^2", "jerk": "mm/s^3"},
    }
    if fam == "three-stage":
        k = P.knots_of(P.Profile(*prof))
        out["knots"].update({"t1": float(k.t1), "p1": float(k.p1), "t2": float(k.t2), "p2": float(k.p2)})
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{fam} move: {args.distance:g} mm in {args.duration:g} s" +
          "".join(f", {k} = {v}" for k, v in params.items()))
    print("  knots (t [s], position [mm]): " +
          ", ".join(f"({t:.6g}, {p:.6g})" for t, p in zip(breaks, positions)))
    if out["cruise_velocity"] is not None:
        print(f"  cruise velocity   {out['cruise_velocity']:.6g} mm/s")
    for key, unit in (("peak_velocity", "mm/s"), ("peak_acceleration", "mm/s^2"), ("peak_jerk", "mm/s^3")):
        val = out[key]
        shown = f"{val:.6g} {unit}" if val is not None else "unbounded (impulsive)"
        print(f"  {key.replace('_', ' '):17s} {shown}")
    return 0


def _cmd_optimize(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from jaxtraj import grid as Gd
    from jaxtraj import objective as O
    from jaxtraj import optimize as Opt
    from jaxtraj import search as S

    # every check on the host, before anything compiles
    prob = O.make_problem(args.duration, args.distance, vmax=args.vmax, jmax=args.jmax, min_cruise=args.min_cruise)
    if args.distance == 0:
        raise ValueError("distance = 0: a zero move has nothing to optimise")
    if args.starts < 1:
        raise ValueError(f"--starts = {args.starts}: must be an integer >= 1")
    if args.seed < 0:
        raise ValueError(f"--seed = {args.seed}: must be an integer >= 0")
    S.check_steps(args.steps)
    if args.method == "grid" and args.form != "symmetric":
        raise ValueError(f"--form = {args.form!r}: the grid covers the symmetric form only")
    Gd.check_feasible(prob)
    velocity, jerk = O.needs(prob)
    form = O.FORMS[args.form]
    method = args.optimizer if args.method == "gradient" else args.method

    if method == "grid":
        g = jax.jit(Gd.optimum, static_argnames=("velocity", "jerk"))(prob, velocity=velocity, jerk=jerk)
        x, evaluations, per_start = g.x, int(g.evaluations), [int(g.evaluations)]
        n_ok, converged = 1, 1
    else:
        opts = Opt.Options(steps=tuple(args.steps))

        @jax.jit
        def many(keys):
            def one(k):
                u0, _ = Opt.start_point(k, form, prob)
                r = Opt.solve(method, form, prob, u0, opts, velocity, jerk)
                return r, Opt.describe(form, r.x, prob)["status"]

            return jax.vmap(one)(keys)

        keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.PRNGKey(args.seed), k))(jnp.arange(args.starts))
        r, st = jax.device_get(many(keys))
        value = np.where(st == 0, r.value, np.inf)
        best = int(np.argmin(value))
        x = r.x[best]
        evaluations, per_start = int(np.sum(r.evaluations)), r.evaluations
        n_ok, converged = int(np.sum(st == 0)), int(np.sum(r.converged))
    d = {k: float(v) for k, v in jax.device_get(jax.jit(lambda x: Opt.describe(form, x, prob))(jnp.asarray(x))).items()}
    out = {
        "method": args.method if args.method != "gradient" else f"gradient ({args.optimizer})",
        "form": args.form,
        "duration": args.duration,
        "distance": args.distance,
        "constraints": {"vmax": args.vmax, "jmax": args.jmax, "min_cruise": args.min_cruise},
        "peak_acceleration": d["peak_acceleration"],
        "peak_velocity": d["peak_velocity"],
        "peak_jerk": d["peak_jerk"],
        "split": d["split"],
        "shape": d["shape"],
        "knots": {"t1": d["t1"], "p1": d["p1"], "t2": d["t2"], "p2": d["p2"]},
        "cruise_velocity": d["cruise_velocity"],
        "status": _status_name(int(d["status"])),
        "evaluations": evaluations,
        "median_evaluations_per_start": float(np.median(per_start)),
        "starts": 1 if method == "grid" else args.starts,
        "feasible_starts": n_ok,
        "converged_starts": converged,
        "seed": args.seed,
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{out['method']} on the {args.form} form: {args.distance:g} mm in {args.duration:g} s"
          + "".join(f", {k} = {v:g}" for k, v in out["constraints"].items() if v is not None))
    print(f"  peak acceleration {out['peak_acceleration']:.6g} mm/s^2 (status {out['status']})")
    print(f"  split {out['split']:.6g}, shape {out['shape']:.6g}; knots (t1, p1, t2, p2) = "
          f"({d['t1']:.6g}, {d['p1']:.6g}, {d['t2']:.6g}, {d['p2']:.6g})")
    print(f"  peak velocity {out['peak_velocity']:.6g} mm/s, peak jerk {out['peak_jerk']:.6g} mm/s^3")
    print(f"  {out['starts']} starts, {evaluations} objective evaluations "
          f"(median {out['median_evaluations_per_start']:.0f} per start), {converged} converged")
    return 0


def _status_name(code: int) -> str:
    from jaxtraj import status

    return status.name(code)


def _cmd_mintime(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxtraj import bounds as B

    m = B.min_duration(args.distance, args.amax, args.vmax, args.jmax)
    out = {
        "duration": m.duration,
        "split": m.split,
        "shape": m.shape,
        "peak_velocity": m.peak_velocity,
        "peak_acceleration": m.peak_acceleration,
        "peak_jerk": m.peak_jerk,
        "bang_bang_duration": B.bang_bang_duration(args.distance, args.amax, args.vmax),
        "scurve_duration_same_peak_jerk": B.scurve_duration(args.distance, args.amax, m.peak_jerk, args.vmax),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"shortest three-stage move of {args.distance:g} mm with |a| <= {args.amax:g}"
          + (f", |v| <= {args.vmax:g}" if args.vmax else "") + (f", |j| <= {args.jmax:g}" if args.jmax else ""))
    print(f"  duration {m.duration:.6g} s at split {m.split:.6g}, shape {m.shape:.6g}")
    print(f"  peaks: velocity {m.peak_velocity:.6g}, acceleration {m.peak_acceleration:.6g}, jerk {m.peak_jerk:.6g}")
    print(f"  bounds: bang-bang {out['bang_bang_duration']:.6g} s, S-curve with the same peak jerk "
          f"{out['scurve_duration_same_peak_jerk']:.6g} s")
    return 0


def _cmd_simulate(args) -> int:
    import math

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxtraj import closed_loop as CL
    from jaxtraj import ekf as E
    from jaxtraj import feedback as FB
    from jaxtraj import montecarlo as MC
    from jaxtraj import pid as PID
    from jaxtraj import plant as Pl
    from jaxtraj import profile as P

    # every check on the host, before anything compiles
    P.check_split(args.duration, args.distance, args.split, args.shape)
    if not (args.dt < args.duration):
        raise ValueError(f"--dt = {args.dt:g}: must be below the move's duration ({args.duration:g} s)")
    if not (args.settle >= 0 and math.isfinite(args.settle)):
        raise ValueError(f"--settle = {args.settle:g}: must be a finite number >= 0")
    if not args.u_limit > 0:
        raise ValueError(f"--u-limit = {args.u_limit:g}: must be a voltage > 0")
    params = Pl.paper_servo(L=args.inductance)
    Pl.check_params(params)
    kv, ka = 0.0, 0.0
    if args.feedforward:
        Hm, N1, _ = Pl.first_order(params)
        kv, ka = (float(v) for v in PID.inverse_model_feedforward(Hm, N1, params.pitch))
    popts = PID.PIDOptions(form=args.form, derivative=args.derivative, antiwindup=args.antiwindup, tf=args.tf,
                           u_min=-args.u_limit, u_max=args.u_limit, kb=args.kb, kv=kv, ka=ka)
    gains = PID.PIDGains(args.kp, args.ki, args.kd)
    PID.check_gains(gains, popts, args.dt)
    if args.noise < 0 or not math.isfinite(args.noise):
        raise ValueError(f"--noise = {args.noise:g}: must be a finite standard deviation >= 0")
    n_steps = int(math.ceil((args.duration + args.settle) / args.dt))
    for name, v, lo in (("--load", args.load, None), ("--load-step", args.load_step, None),
                        ("--load-step-time", args.load_step_time, 0.0), ("--load-noise", args.load_noise, 0.0)):
        if not math.isfinite(v) or (lo is not None and v < lo):
            raise ValueError(f"{name} = {v:g}: must be a finite number" + (f" >= {lo:g}" if lo is not None else ""))
    lopts = CL.LoopOptions(dt=args.dt, n_steps=n_steps, noise=args.noise, load=args.load, load_step=args.load_step,
                           load_step_time=args.load_step_time, load_noise=args.load_noise)
    mode = None
    if args.mode_freq is not None:
        if args.inductance > 0:
            raise ValueError("--mode-freq: the flexible mode is modelled on the first-order servo; drop --inductance")
        mode = Pl.FlexMode(args.mode_freq, args.mode_damping)
    A, B = Pl.state_space(params, inductance=args.inductance > 0, mode=mode)
    disc = Pl.discretize(A, B, args.dt, args.discretization)

    fb = FB.encoder(args.noise)
    if args.feedback != "encoder":
        sensor = E.Sensor(args.sensor_x, args.sensor_y, -math.pi / 2 if args.sensor_y > 0 else math.pi / 2,
                          args.range_std, args.azimuth_std)
        try:
            E.check_sensor(sensor)
        except ValueError as exc:  # name the options, not the fields
            raise ValueError(str(exc).replace("sensor.range_std", "--range-std").replace(
                "sensor.azimuth_std", "--azimuth-std").replace("sensor.x", "--sensor-x").replace(
                "sensor.y", "--sensor-y")) from None
        if not (args.q >= 0 and math.isfinite(args.q)):
            raise ValueError(f"--q = {args.q:g}: must be a finite variance >= 0")
        fcfg = FB.EKFConfig(q=args.q, P0=jnp.diag(jnp.array([0.0025, 1.0])))
        if args.feedback == "measurement":
            fb = FB.measurement(sensor)
        elif args.feedback == "ekf":
            fb = FB.ekf(sensor, args.dt, fcfg)
        else:
            if disc.Ad.shape[0] != 2:
                raise ValueError("--feedback ekf-model: the model-based filter uses the two-state servo; "
                                 "drop --inductance and --mode-freq")
            fb = FB.ekf(sensor, args.dt, fcfg, model=(disc.Ad, disc.Bd[:, 0]))
    if args.seed < 0 or args.seed >= 2**31:
        raise ValueError(f"--seed = {args.seed}: must be an integer in [0, 2**31)")

    @jax.jit
    def run(key):
        prof = P.three_stage_split(args.duration, args.distance, args.split, args.shape)
        g = PID.PIDGains(*(jnp.asarray(v, jnp.float64) for v in gains))
        return CL.track(prof, disc.Ad, disc.Bd, g, fb, popts, lopts, key=key)

    m, est = jax.device_get(run(MC.seed_key(0, args.seed)))
    g64 = PID.PIDGains(*(jnp.asarray(float(v)) for v in gains))
    # the flexible mode is driven by the carriage but does not act back on it,
    # so the loop the sensor closes is the carriage block alone (stability and
    # margins are those of the loop with an exact sensor: the EKF's own dynamics are not in them)
    n = 2 if mode is not None else disc.Ad.shape[0]
    Ad_loop, Bd_loop = disc.Ad[:n, :n], disc.Bd[:n]
    st = CL.stability(Ad_loop, Bd_loop, g64, args.dt, args.tf)
    mg = jax.device_get(jax.jit(CL.margins)(Ad_loop, Bd_loop, g64, args.dt, args.tf))
    out = {k: float(v) for k, v in m._asdict().items() if k != "status"}
    out.update({k: float(v) for k, v in est.items()})
    out = {k: (v if math.isfinite(v) else None) for k, v in out.items()}
    out.update({
        "feedback": args.feedback,
        "status": _status_name(int(m.status)),
        "spectral_radius": float(st.spectral_radius),
        "stable": bool(st.stable),
        "gain_margin": float(mg.gain_margin) if math.isfinite(float(mg.gain_margin)) else None,  # None: inf or n/a
        "phase_margin_deg": float(mg.phase_margin) if math.isfinite(float(mg.phase_margin)) else None,
        "form": args.form,
        "gains": {"kp": args.kp, "ki": args.ki, "kd": args.kd},
        "dt": args.dt,
        "steps": n_steps,
        "split": args.split,
        "units": {"error": "mm", "control": "V", "acceleration": "mm/s^2", "time": "s"},
    })
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{args.form} PID (kp {args.kp:g}, ki {args.ki:g}, kd {args.kd:g}) tracking the three-stage move "
          f"(w = {args.split:g}) of {args.distance:g} mm in {args.duration:g} s, dt = {args.dt:g} s, {n_steps} steps")
    print(f"  status {out['status']}; closed-loop spectral radius {out['spectral_radius']:.6f} "
          f"({'stable' if out['stable'] else 'unstable'}); gain margin "
          f"{'inf' if out['gain_margin'] is None else format(out['gain_margin'], '.4g')}, phase margin "
          f"{'inf' if out['phase_margin_deg'] is None else format(out['phase_margin_deg'], '.4g')} deg")
    for key, unit in (("rms_error", "mm"), ("max_error", "mm"), ("final_error", "mm"), ("overshoot", "mm"),
                      ("settling_time", "s after the move"), ("peak_control", "V"), ("saturated_share", ""),
                      ("peak_acceleration", "mm/s^2"), ("control_effort", "V^2 s"),
                      ("residual_vibration", "mm (arm tip, after the move)")):
        v = out[key]
        print(f"  {key.replace('_', ' '):18s} {'n/a' if v is None else f'{v:.6g}'} {unit}")
    if est:
        print(f"  feedback: {args.feedback} (range/azimuth sensor at ({args.sensor_x:g}, {args.sensor_y:g}) mm, "
              f"noise {args.range_std:g} mm / {args.azimuth_std:g} rad, seed {args.seed}); the poles and margins "
              "above are the loop's with an exact sensor, without the filter's dynamics")
        for key, unit in (("est_rms_position", "mm"), ("est_rms_velocity", "mm/s"), ("nees", "(consistent: 2)"),
                          ("nis", "(consistent: 2)"), ("skipped_updates", "")):
            v = out[key]
            print(f"  {key.replace('_', ' '):18s} {'n/a' if v is None else f'{v:.6g}'} {unit}")
    return 0


def _cmd_study(args) -> int:
    from jaxtraj.study import run_study

    target, output = run_study(args.name, out=args.out, quick=args.quick, force=args.force,
                               progress=not args.no_progress, seeds=args.seeds)
    for line in output.summary:
        print(line)
    print(f"results written to {target}/")
    return 0


def _cmd_list(args) -> int:
    from jaxtraj.study import list_studies

    for name, desc, path in list_studies():
        print(f"{name:20s} {desc}  [{path}]")
    return 0


def _cmd_bench(args) -> int:
    from jaxtraj import bench

    return bench.main(args)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxtraj", description="Batch studies of the three-stage move and its tracking, in JAX.")
    p.add_argument("--version", action="version", version=f"jaxtraj {jaxtraj.__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    pr = sub.add_parser("profile", help="plan one move and print its knots and exact peaks")
    pr.add_argument("--duration", type=float, default=2.0, help="move time x3 [s] (default 2)")
    pr.add_argument("--distance", type=float, default=120.0, help="move length y3 [mm] (default 120)")
    pr.add_argument("--split", type=float, default=None, help="split ratio w = x1/x3 in (0, 0.5] (default 0.21)")
    pr.add_argument("--shape", type=float, default=jaxtraj.DEFAULT_SHAPE,
                    help="ramp shape sigma in (0, 1]: y1 = sigma v x1 (default 0.5)")
    pr.add_argument("--knots", type=float, nargs=4, metavar=("T1", "P1", "T2", "P2"),
                    help="the paper's knots x1 y1 x2 y2 instead of --split/--shape")
    pr.add_argument("--family", choices=("three-stage", "cubic", "quintic", "trapezoid"), default="three-stage")
    pr.add_argument("--json", action="store_true", help="print one JSON object")
    pr.set_defaults(func=_cmd_profile)

    op = sub.add_parser("optimize", help="minimise the peak acceleration (subsection search, gradient or grid)")
    op.add_argument("--duration", type=float, default=2.0, help="move time x3 [s] (default 2)")
    op.add_argument("--distance", type=float, default=120.0, help="move length y3 [mm] (default 120)")
    op.add_argument("--method", choices=("search", "gradient", "grid"), default="search")
    op.add_argument("--optimizer", choices=("adam", "lbfgs"), default="lbfgs", help="for --method gradient")
    op.add_argument("--form", choices=("symmetric", "knots"), default="symmetric",
                    help="symmetric: (split, shape); knots: the paper's (x1, y1, x2, y2)")
    op.add_argument("--starts", type=int, default=100, help="random starts (default 100)")
    op.add_argument("--seed", type=int, default=0)
    op.add_argument("--steps", type=float, nargs="+", default=[0.1, 0.01, 0.001],
                    help="relative step lengths of the search (default 0.1 0.01 0.001)")
    op.add_argument("--vmax", type=float, default=None, help="velocity cap [mm/s]")
    op.add_argument("--jmax", type=float, default=None, help="jerk cap [mm/s^3]")
    op.add_argument("--min-cruise", type=float, default=None, help="shortest cruise [s]")
    op.add_argument("--json", action="store_true", help="print one JSON object")
    op.set_defaults(func=_cmd_optimize)

    mt = sub.add_parser("mintime", help="shortest three-stage move within acceleration (velocity, jerk) limits")
    mt.add_argument("--distance", type=float, default=120.0, help="move length [mm] (default 120)")
    mt.add_argument("--amax", type=float, required=True, help="acceleration limit [mm/s^2]")
    mt.add_argument("--vmax", type=float, default=None, help="velocity limit [mm/s]")
    mt.add_argument("--jmax", type=float, default=None, help="jerk limit [mm/s^3]")
    mt.add_argument("--json", action="store_true", help="print one JSON object")
    mt.set_defaults(func=_cmd_mintime)

    si = sub.add_parser("simulate", help="one closed loop: the PID tracking the three-stage move on the servo")
    si.add_argument("--duration", type=float, default=2.0, help="move time x3 [s] (default 2)")
    si.add_argument("--distance", type=float, default=120.0, help="move length y3 [mm] (default 120)")
    si.add_argument("--split", type=float, default=0.21, help="split ratio w (default 0.21)")
    si.add_argument("--shape", type=float, default=jaxtraj.DEFAULT_SHAPE, help="ramp shape (default 0.5)")
    si.add_argument("--kp", type=float, default=50.0, help="proportional gain [V/mm] (default 50)")
    si.add_argument("--ki", type=float, default=200.0, help="integral gain [V/(mm s)] (default 200)")
    si.add_argument("--kd", type=float, default=0.2, help="derivative gain [V s/mm] (default 0.2)")
    si.add_argument("--form", choices=("incremental", "positional"), default="incremental")
    si.add_argument("--derivative", choices=("error", "measurement"), default="error")
    si.add_argument("--tf", type=float, default=0.0, help="derivative filter time constant [s] (default 0: none)")
    si.add_argument("--u-limit", type=float, default=float("inf"), help="voltage limit |u| <= U (default none)")
    si.add_argument("--antiwindup", choices=("none", "clamp", "backcalc"), default="none")
    si.add_argument("--kb", type=float, default=10.0, help="back-calculation gain [1/s]")
    si.add_argument("--feedforward", action="store_true", help="add the inverse-model velocity/acceleration feedforward")
    si.add_argument("--dt", type=float, default=1e-3, help="sample time [s] (default 1e-3)")
    si.add_argument("--settle", type=float, default=0.5, help="time simulated after the move [s] (default 0.5)")
    si.add_argument("--discretization", choices=("zoh", "tustin", "euler"), default="zoh")
    si.add_argument("--inductance", type=float, default=0.0, help="rotor inductance [H] (default 0: first order)")
    si.add_argument("--load", type=float, default=0.0, help="constant load torque [N m]")
    si.add_argument("--load-step", type=float, default=0.0, help="load torque step [N m] (at --load-step-time)")
    si.add_argument("--load-step-time", type=float, default=0.0, help="time of the load step [s]")
    si.add_argument("--load-noise", type=float, default=0.0, help="white random load torque std per step [N m]")
    si.add_argument("--mode-freq", type=float, default=None, help="flexible arm mode frequency [Hz] (default none)")
    si.add_argument("--mode-damping", type=float, default=0.02, help="flexible mode damping ratio (default 0.02)")
    si.add_argument("--noise", type=float, default=0.0, help="encoder noise standard deviation [mm]")
    si.add_argument("--feedback", choices=("encoder", "measurement", "ekf", "ekf-model"), default="encoder",
                    help="what the PID is fed: the encoder (default; --noise), the position recovered from the "
                         "range/azimuth measurement, the EKF estimate, or the model-based EKF estimate")
    si.add_argument("--range-std", type=float, default=0.05, help="range noise std [mm] (default 0.05)")
    si.add_argument("--azimuth-std", type=float, default=3e-4, help="azimuth noise std [rad] (default 3e-4)")
    si.add_argument("--sensor-x", type=float, default=60.0, help="sensor position along the axis [mm] (default 60)")
    si.add_argument("--sensor-y", type=float, default=150.0, help="sensor offset from the axis [mm] (default 150)")
    si.add_argument("--q", type=float, default=0.0736,
                    help="EKF velocity process noise variance per step [(mm/s)^2] (default 0.0736)")
    si.add_argument("--seed", type=int, default=0, help="noise seed (key fold_in(PRNGKey(0), seed), as in the "
                                                        "montecarlo study)")
    si.add_argument("--json", action="store_true", help="print one JSON object")
    si.set_defaults(func=_cmd_simulate)

    st = sub.add_parser("study", help="run a study (studies/NAME.toml or a path)")
    st.add_argument("name", help="study name or path to a .toml file")
    st.add_argument("--out", type=Path, default=None, help="output folder (default results/NAME)")
    st.add_argument("--quick", action="store_true", help="the study's small [quick] form (default out results/NAME_quick)")
    st.add_argument("--force", action="store_true", help="replace an output folder that holds other results")
    st.add_argument("--no-progress", action="store_true", help="no progress bar")
    st.add_argument("--seeds", type=int, default=None, help="Monte Carlo studies: number of noise seeds")
    st.set_defaults(func=_cmd_study)

    ls = sub.add_parser("list", help="list the study files")
    ls.set_defaults(func=_cmd_list)

    be = sub.add_parser("bench", help="benchmarks that print figures")
    be.add_argument("what", choices=("peaks", "optimize", "loop", "montecarlo"),
                    help="peaks: exact peak-acceleration evaluations per second; optimize: methods to convergence; "
                         "loop: closed-loop PID steps per second; montecarlo: closed loop with the EKF over seeds")
    be.add_argument("--n", type=int, default=1_000_000, help="parameter sets in one call (default 10^6)")
    be.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    be.add_argument("--loop-n", type=int, default=None,
                    help="parameter sets (montecarlo: seeds) for the plain-Python baseline "
                         "(default 2000; montecarlo 20)")
    be.add_argument("--starts", type=int, default=10_000, help="optimize: random starts per method (default 10^4)")
    be.add_argument("--scipy-starts", type=int, default=1000, help="optimize: starts for the SciPy baseline")
    be.add_argument("--batches", type=int, nargs="+", default=None,
                    help="loop: batch sizes (default 1 100 10000 100000); montecarlo: seed counts (default 10000)")
    be.add_argument("--precision", choices=("float64", "float32"), default="float64")
    be.add_argument("--out", type=Path, default=Path("results/bench"), help="folder for the figures")
    be.set_defaults(func=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return args.func(args)
    except _UsageError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except ValueError as exc:  # ConfigError and ResultsError are ValueErrors
        print(f"jaxtraj: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxtraj: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
