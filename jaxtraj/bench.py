"""Benchmarks that print figures (peaks, optimize, loop, montecarlo, memory, cli).

``jaxtraj bench peaks`` times ``jit(vmap(peak_acceleration o three_stage_split))``
over ``--n`` random split ratios and ramp shapes of the paper's move in one
call (compile time reported separately, median of ``--repeats`` runs), beside
two baselines measured in the same run:

* NumPy, vectorised over the same rows, with the same closed form (the
  acceleration stage's jerk is a quadratic in normalised time);
* a plain Python loop over rows with ``numpy.polynomial`` (what one writes by
  hand without this package), on ``--loop-n`` rows and quoted per row.

It prints the figures and writes ``peaks.json`` and ``peaks.md`` to ``--out``.

``jaxtraj bench optimize`` runs ``--starts`` random starts of each method
(subsection search, Adam, L-BFGS; symmetric form) to convergence on the
paper's case in one compiled call each, beside ``scipy.optimize.minimize``
(Nelder-Mead, same box, same starts, NumPy objective) on ``--scipy-starts`` of
them, and writes ``optimize.json`` and ``optimize.md``.

``jaxtraj bench loop`` times the closed-loop PID against batch size beside
python-control's ``forced_response``; ``jaxtraj bench montecarlo`` the closed
loop with the EKF over seeds, float64 and float32, beside numba and NumPy
loops of the same arithmetic (:mod:`jaxtraj.baselines`) and a per-seed
Python loop with filterpy (:func:`filterpy_loop`), with a profile of the
step; ``jaxtraj bench cli`` each subcommand's first and second call.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

from jaxtraj import paper_values as PV

T, D = PV.DURATION, PV.DISTANCE  # the paper's Sec. 5 move
W = PV.SPLIT  # the paper's split ratio before its search (Fig. 4): the plan tracked by the loop benchmarks
SUCCESS_REL = 1e-3  # bench optimize: a start succeeds within this of the grid optimum (relative)
SPLIT_RANGE, SHAPE_RANGE = (0.01, 0.5), (0.4, 1.0)  # bench peaks: the random split ratios and ramp shapes


def _numpy_vectorised(w, shape):
    """Peak |acceleration| of the symmetric three-stage move, NumPy, batched.

    By symmetry the deceleration stage mirrors the acceleration stage, so the
    peak is the acceleration stage's: candidates s = 0, 1 and the roots of the
    jerk quadratic in normalised time."""
    t1 = w * T
    v = D / (T - 2 * t1 * (1 - shape))
    V, Y = v * t1, shape * v * t1
    a, b, c = 10 * Y - 4 * V, 7 * V - 15 * Y, 6 * Y - 3 * V
    # acceleration in s: 6a s + 12b s^2 + 20c s^3; jerk: 6a + 24b s + 60c s^2
    q2, q1, q0 = 60 * c, 24 * b, 6 * a
    disc = q1 * q1 - 4 * q2 * q0
    sq = np.sqrt(np.where(disc >= 0, disc, 0))
    q = -0.5 * (q1 + np.where(q1 >= 0, sq, -sq))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.stack([q / q2, q0 / q])
    r = np.where(np.isfinite(r) & (r >= 0) & (r <= 1) & (disc >= 0), r, 0.0)
    s = np.concatenate([r, np.ones((1,) + w.shape)])
    acc = np.abs(6 * a * s + 12 * b * s**2 + 20 * c * s**3) / t1**2
    return acc.max(axis=0)


def _python_loop(w, shape):
    """Per row: solve eq. (16) in raw time, then the extrema of eq. (18)."""
    from numpy.polynomial import polynomial as poly

    out = np.empty(len(w))
    for i in range(len(w)):
        t1 = w[i] * T
        v = D / (T - 2 * t1 * (1 - shape[i]))
        y1 = shape[i] * v * t1
        A = np.array(
            [
                [1, 0, 0, 0, 0, 0],
                [0, 1, 0, 0, 0, 0],
                [0, 0, 2, 0, 0, 0],
                [1, t1, t1**2, t1**3, t1**4, t1**5],
                [0, 1, 2 * t1, 3 * t1**2, 4 * t1**3, 5 * t1**4],
                [0, 0, 2, 6 * t1, 12 * t1**2, 20 * t1**3],
            ]
        )
        c = np.linalg.solve(A, [0, 0, 0, y1, v, 0])
        acc = poly.polyder(c, 2)
        roots = poly.polyroots(poly.polyder(acc)) if np.any(poly.polyder(acc)) else np.array([])
        roots = roots[np.isreal(roots)].real
        cand = np.concatenate([[0.0, t1], roots[(roots >= 0) & (roots <= t1)]])
        out[i] = np.abs(poly.polyval(cand, acc)).max()
    return out


def _write_report(out_dir, stem: str, report: dict, lines: list) -> int:
    """Print the Markdown report and write it with its JSON beside it."""
    from jaxtraj.tables import atomic_write_text

    text = "\n".join(lines) + "\n"
    print(text, end="")
    out = Path(out_dir)
    atomic_write_text(out / f"{stem}.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(out / f"{stem}.md", text)
    print(f"written to {out}/{stem}.json and {stem}.md")
    return 0


def _rate_table(rows, base_rate, base_name) -> list[str]:
    """Markdown rows ``(what, seconds, steps/s)`` with the ratio to a baseline."""
    lines = [f"| what | time [s] | steps/s | vs {base_name} |", "|---|---|---|---|"]
    for name, t_, rate in rows:
        lines.append(f"| {name} | {t_:.4g} | {rate:.3g} | {rate / base_rate:.3g}x |")
    return lines


def _median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def filterpy_loop(reference, Ad, Bd, gains, sensor, q, P0, noise, dt):
    """One closed loop with the EKF, written the way a user would today: a
    per-step Python loop with filterpy's ``ExtendedKalmanFilter`` and an
    incremental PID (no derivative filter, no limits), on the standard-normal
    ``noise`` (steps x 2) that jaxtraj draws. Returns the true positions, the
    estimates and the voltages. It is the benchmark's baseline, and a test
    checks that :func:`jaxtraj.closed_loop.track` equals it."""
    import math

    from filterpy.kalman import ExtendedKalmanFilter

    Ad, Bd = np.asarray(Ad, float), np.asarray(Bd, float)
    kp, ki, kd = (float(g) for g in gains)
    sx, sy, heading = float(sensor.x), float(sensor.y), float(sensor.heading)
    sr, sa = float(sensor.range_std), float(sensor.azimuth_std)

    def wrap(a):
        return (a + math.pi) % (2 * math.pi) - math.pi

    def hx(s):
        dx, dy = s[0, 0] - sx, -sy
        return np.array([[math.hypot(dx, dy)], [wrap(math.atan2(dy, dx) - heading)]])

    def H(s):
        dx, dy = s[0, 0] - sx, -sy
        r2 = dx * dx + dy * dy
        return np.array([[dx / math.sqrt(r2), 0.0], [-dy / r2, 0.0]])

    def resid(a, b):
        d = a - b
        d[1, 0] = wrap(d[1, 0])
        return d

    f = ExtendedKalmanFilter(dim_x=2, dim_z=2)
    f.x = np.zeros((2, 1))
    f.P = np.array(P0, float)
    f.R = np.diag([sr**2, sa**2])
    f.F = np.array([[1.0, dt], [0.0, 1.0]])
    f.Q = np.diag([0.0, q])
    n = len(reference)
    x = np.zeros(Ad.shape[0])
    u = e1 = d1 = 0.0
    pos, est, us = np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        z = hx(x[:2].reshape(2, 1)) + np.array([[sr * noise[k, 0]], [sa * noise[k, 1]]])
        z[1, 0] = wrap(z[1, 0])
        f.update(z, H, hx, residual=resid)
        y = f.x[0, 0]
        e = reference[k] - y
        d = kd * (e - e1) / dt
        u = u + kp * (e - e1) + ki * dt * e + (d - d1)
        e1, d1 = e, d
        pos[k], est[k], us[k] = x[0], y, u
        f.predict()
        x = Ad @ x + Bd[:, 0] * u
    return pos, est, us


def use_cpu_cores() -> None:
    """One XLA host device per usable core, for a benchmark process (before
    its backend starts; afterwards this changes nothing). A CPU runs a
    jitted loop on one device with little parallelism inside a step, while
    numba's ``prange`` uses every core; split over host devices, the seeds
    use every core too. Sweeps do not do this by default: their results
    differ in the last bits between device counts, and the committed
    results are reproduced bit for bit."""
    import os

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cores}".strip()


#: what each benchmark imports beyond jaxtraj's own dependencies: the ``bench`` extra
NEEDS = {"montecarlo": ("numba", "filterpy", "dynamax"), "loop": ("control",), "optimize": ("scipy",), "peaks": (),
         "memory": (), "cli": ()}


class MissingExtra(ValueError):
    """A benchmark's baseline is not installed (one line, exit 2)."""


def require(what: str) -> None:
    """Refuse, before anything compiles, a benchmark whose baselines are not installed."""
    import importlib.util

    missing = [m for m in NEEDS[what] if importlib.util.find_spec(m) is None]
    if missing:
        names = missing[0] if len(missing) == 1 else f"{', '.join(missing[:-1])} and {missing[-1]}"
        raise MissingExtra(f"bench {what} needs {names}, which {'is' if len(missing) == 1 else 'are'} "
                           "not installed: pip install 'jaxtraj[bench]' (or -e '.[bench]' in a clone)")


def _stem(args) -> str:
    """The report's file stem: ``WHAT`` (``peaks_float32`` for a float32 peaks run)."""
    if args.what == "peaks" and getattr(args, "precision", "float64") != "float64":
        return f"peaks_{args.precision}"
    return args.what


def check_out(args) -> None:
    """The rules of ``study --out``, before anything runs: a sane folder, and an
    earlier report replaced only with ``--force``. A benchmark takes minutes and
    its figures are quoted elsewhere, so overwriting one silently loses them.
    Only a file a benchmark wrote (a JSON report with its ``environment``) is
    ever replaced; the folder's other files (``results/bench/README.md``) are
    never touched."""
    from jaxtraj.results import ResultsError
    from jaxtraj.results import check_out as check_folder

    check_folder(args.out)  # the string: Path("") would be the current folder
    out = Path(args.out)
    if (out / "manifest.json").exists():
        # a study's folder lists its files; an extra one makes the next `study --force` refuse it
        raise ResultsError(f"--out {out}: holds a study's results (manifest.json); a benchmark's report goes in a "
                           "folder of its own, e.g. results/bench")
    # a folder it can write, before the benchmark runs (at /proc/nope it had run in full, then failed to write)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ResultsError(f"--out {out}: cannot create it ({exc.strerror or exc})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ResultsError(f"--out {out}: cannot write in it (permission denied)")
    stem = _stem(args)
    there = [f"{stem}{ext}" for ext in (".json", ".md") if (out / f"{stem}{ext}").exists()]
    if not there:
        return
    try:
        report = json.loads((out / f"{stem}.json").read_text())
        ours = isinstance(report, dict) and "environment" in report
    except (OSError, ValueError, TypeError):
        ours = False
    if not ours:
        raise ResultsError(f"--out {out}: holds {' and '.join(there)}, which no jaxtraj benchmark wrote (no "
                           f"report in {stem}.json); they are never replaced, not even with --force: choose "
                           "another --out")
    if not getattr(args, "force", False):
        raise ResultsError(f"--out {out}: holds an earlier bench {args.what} report ({' and '.join(there)}); add "
                           "--force to replace it, or choose another --out")


#: the flags each benchmark reads; another one given to it has no effect and is refused
FLAGS = {"peaks": ("n", "repeats", "loop_n", "precision"), "optimize": ("starts", "scipy_starts", "repeats"),
         "loop": ("batches", "repeats", "loop_n"), "montecarlo": ("batches", "repeats", "loop_n"),
         "memory": ("batches",), "cli": ()}
#: their defaults (``batches`` and ``loop_n`` depend on the benchmark)
DEFAULTS = {"n": 1_000_000, "repeats": 5, "starts": 10_000, "scipy_starts": 1000, "precision": "float64"}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _typed(value) -> str:
    return " ".join(str(v) for v in value) if isinstance(value, (list, tuple)) else str(value)


def command(args) -> str:
    """The command that reproduces a report: ``jaxtraj bench WHAT`` and the flags given to it."""
    given = [f" {_flag(k)} {_typed(getattr(args, k))}" for k in FLAGS[args.what] if getattr(args, k, None) is not None]
    return f"jaxtraj bench {args.what}{''.join(given)}"


def main(args) -> int:
    require(args.what)
    for k in sorted({k for ks in FLAGS.values() for k in ks}):
        if getattr(args, k, None) is not None and k not in FLAGS[args.what]:
            takes = ", ".join(_flag(f) for f in FLAGS[args.what]) or "none of these flags"
            raise ValueError(f"{_flag(k)} = {_typed(getattr(args, k))}: has no effect on bench {args.what} "
                             f"(it takes {takes})")
    args.bench_command = command(args)  # before the defaults fill in: the flags as given
    for k, v in DEFAULTS.items():
        if getattr(args, k, None) is None:
            setattr(args, k, v)
    if getattr(args, "batches", None) is None:
        args.batches = {"montecarlo": [10_000], "memory": [100_000, 1_000_000]}.get(args.what, [1, 100, 10_000, 100_000])
    loop_given = getattr(args, "loop_n", None) is not None
    if not loop_given:
        args.loop_n = 20 if args.what == "montecarlo" else 2000
    if args.what == "peaks" and loop_given and args.loop_n > args.n >= 1:
        # the Python loop reruns the first rows of the batch: more rows than the batch holds would be cut
        raise ValueError(f"--loop-n = {args.loop_n}: at most --n = {args.n} (the Python loop reruns the first "
                         "rows of the batch)")
    # each flag alone, named as typed; the batch sizes are held in memory at once (one compiled call)
    for flag, value, hi in (("--loop-n", args.loop_n, 100_000), ("--repeats", args.repeats, 1000),
                            ("--n", getattr(args, "n", 1), 100_000_000), ("--starts", getattr(args, "starts", 1),
                                                                         10_000_000),
                            ("--scipy-starts", getattr(args, "scipy_starts", 1), 1_000_000),
                            *(("--batches", b, 100_000_000 if args.what == "memory" else 10_000_000)
                              for b in args.batches)):
        if not 1 <= value <= hi:
            raise ValueError(f"{flag} = {value}: must be an integer in [1, {hi:,}]")
    if len(set(args.batches)) != len(args.batches):  # a size twice would be two rows of one measurement
        raise ValueError(f"--batches = {' '.join(map(str, args.batches))}: give each size once")
    check_out(args)  # after the flags: a bad flag is named first, whatever the folder holds
    if args.what == "montecarlo":
        return main_montecarlo(args)
    if args.what == "cli":
        return main_cli(args)
    if args.what == "memory":
        return main_memory(args)
    if args.what == "optimize":
        return main_optimize(args)
    if args.what == "loop":
        return main_loop(args)
    return main_peaks(args)


def main_loop(args) -> int:
    """Closed-loop PID steps per second against batch size, beside
    python-control's ``forced_response`` run per gain set."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import control
    import jax.numpy as jnp

    from jaxtraj import build as B
    from jaxtraj import profile as P
    from jaxtraj import specs as S
    from jaxtraj.results import environment

    # the loop as every study builds it (jaxtraj.build), gains as traced rows
    specs = S.make(move={"duration": T, "distance": D, "split": W}, controller={"form": "positional"})
    st = B.static_of(specs)
    dt, n_steps = specs.loop.dt, st.n_steps
    kernel = B.kernel(st, B.Outputs(tracking=True))
    fixed = {k: v for k, v in B.traced_values(specs, jnp.float64).items()
             if k not in ("controller.kp", "controller.ki", "controller.kd")}
    d = B.discrete_plant(fixed, st, jnp.float64)  # the same plant, for the python-control baseline
    prof = P.three_stage_split(T, D, W)
    rng = np.random.default_rng(0)

    def gains(n):
        return (jnp.asarray(10 ** rng.uniform(0, 2.5, n)), jnp.asarray(10 ** rng.uniform(0, 3, n)),
                jnp.asarray(10 ** rng.uniform(-3, -0.5, n)))

    f = jax.jit(jax.vmap(lambda kp, ki, kd: kernel({"controller.kp": kp, "controller.ki": ki, "controller.kd": kd},
                                                   fixed)["tracking.rms_error"]))
    rows, report = [], {"steps_per_run": n_steps, "batches": {}}
    for n in args.batches:
        g = gains(n)
        t0 = time.perf_counter()
        c = f.lower(*g).compile()
        comp = time.perf_counter() - t0
        c(*g).block_until_ready()
        med, _ = _median_time(lambda: c(*g).block_until_ready(), args.repeats)
        rate = n * n_steps / med
        report["batches"][str(n)] = {"compile_s": comp, "median_s": med, "steps_per_s": rate}
        rows.append((f"jaxtraj, batch {n:,}", med, rate))
    # python-control: the same linear loop, one forced_response per gain set
    m = args.loop_n
    g = [np.asarray(x) for x in gains(m)]
    t = np.arange(n_steps) * dt
    r = np.asarray(P.evaluate(prof, t).position)
    Gp = control.ss(np.asarray(d.Ad), np.asarray(d.Bd)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)), dt)
    t0 = time.perf_counter()
    for i in range(m):
        kp, ki, kd = g[0][i], g[1][i], g[2][i]
        Cz = control.tf([kp], [1], dt) + control.tf([ki * dt, 0], [1, -1], dt) + control.tf([kd, -kd], [dt, 0], dt)
        control.forced_response(control.feedback(Cz * Gp, 1), T=t, U=r)
    pc_s = time.perf_counter() - t0
    pc_rate = m * n_steps / pc_s
    report["python_control"] = {"gain_sets": m, "seconds": pc_s, "steps_per_s": pc_rate}
    rows.append((f"python-control forced_response, per gain set ({m} sets)", pc_s, pc_rate))
    report["environment"] = environment()
    lines = [f"# Benchmark: closed-loop PID steps per second (paper's servo, ZOH {1e3 * dt:g} ms, {n_steps:,} "
             "steps, float64)", "",
             f"Positional PID tracking the w = {W:g} move, metrics only (no per-step output kept); median of "
             f"{args.repeats} runs, compile apart. Backend {report['environment']['backend']}.", "",
             *_rate_table(rows, pc_rate, "python-control"), "", f"Command: `{args.bench_command}`"]
    return _write_report(args.out, "loop", report, lines)


def _jaxtraj_seeds(kernel, fixed):
    """``jit(vmap)`` over seeds of the seed kernel, every output kept (the
    baselines compute every metric; XLA would drop the work of outputs a
    caller discards)."""
    import jax

    from jaxtraj import montecarlo as MC

    return jax.jit(jax.vmap(lambda seed: kernel(MC.seed_key(0, seed), {}, fixed)))


def _timed_compiled(f, args, repeats):
    """``(median_s, compile_s)`` of ``f(*args)`` (jitted), compile apart."""
    import jax

    t0 = time.perf_counter()
    c = f.lower(*args).compile()
    comp = time.perf_counter() - t0
    jax.block_until_ready(c(*args))
    med, _ = _median_time(lambda: jax.block_until_ready(c(*args)), repeats)
    return med, comp


def _profile(specs, st, dtype, n, repeats, full_s):
    """Where a step's time goes: the loop timed whole and with parts taken
    out, each a variant built from the same parts (:mod:`jaxtraj.build`):
    without the random draws (zero noise) and without the sensor and
    filter too (the encoder path, zero noise). Each share is a difference
    of medians."""
    import jax
    import jax.numpy as jnp

    from jaxtraj import build as B

    fixed = B.traced_values(specs, dtype)
    seeds = jnp.arange(n, dtype=jnp.int32)
    n_steps = st.n_steps

    def row_of(seed):
        # one value per seed that the loop depends on (vmap would otherwise run one loop and broadcast it)
        return {**fixed, "controller.kp": fixed["controller.kp"] * (1 + 1e-12 * seed.astype(dtype))}

    def no_draws(seed):
        return B.track(row_of(seed), st, key=None, path="ekf")

    def no_filter(seed):
        return B.track(row_of(seed), st, key=None, path="encoder")

    def draws(seed):
        # the draws as the loop makes them, one step at a time inside a scan
        from jaxtraj import montecarlo as MC
        from jaxtraj import noise as N

        key = MC.seed_key(0, seed)

        def step(total, k):
            return total + sum(N.normal_block(key, k, 2, dtype)), None

        return jax.lax.scan(step, jnp.zeros((), dtype), jnp.arange(n_steps))[0]

    t = {name: _timed_compiled(jax.jit(jax.vmap(fn)), (seeds,), repeats)[0]
         for name, fn in (("no_draws", no_draws), ("no_filter", no_filter), ("draws", draws))}
    parts = {
        "random draws (threefry, normal)": full_s - t["no_draws"],
        "sensor and EKF algebra": t["no_draws"] - t["no_filter"],
        "plant, PID, metrics and the scan itself": t["no_filter"],
    }
    return {"full_s": full_s, "variants_s": t, "parts_s": parts, "draws_alone_s": t["draws"]}


def main_montecarlo(args) -> int:
    """Closed-loop Monte Carlo with the EKF (profile + plant + PID + EKF,
    2,500 steps per seed) in steps per second, float64 and float32, beside
    baselines of the same arithmetic (:mod:`jaxtraj.baselines`: numba
    drawing its own noise and fed jaxtraj's, NumPy vectorised over seeds)
    and a per-seed Python loop with filterpy (:func:`filterpy_loop`); the
    filtering part alone, jaxtraj's EKF against dynamax's on the same
    measurements (float64); then a profile of where jaxtraj's step spends
    its time."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from jaxtraj import baselines as BL
    from jaxtraj import build as B
    from jaxtraj import ekf as E
    from jaxtraj import plant as Pl
    from jaxtraj import profile as P
    from jaxtraj import specs as S
    from jaxtraj.results import environment

    # the loop as the montecarlo study builds it (jaxtraj.build): the PID fed the paper's EKF
    specs = S.make(move={"duration": T, "distance": D, "split": W}, sensor={"feedback": "ekf"})
    st = B.static_of(specs)
    dt, n_steps = specs.loop.dt, st.n_steps
    kernel = B.seed_kernel(st, ("ekf",))
    fed_n = min(min(args.batches), FED_SEEDS)  # the fed baselines hold every draw in memory
    rows, profiles = [], {}

    def add(impl, precision, seeds, noise, med, comp, part="closed loop"):
        rows.append({"impl": impl, "part": part, "dtype": precision, "seeds": int(seeds), "noise": noise,
                     "median_s": med, "steps_per_s": seeds * n_steps / med, "compile_s": comp})

    devices = jax.devices()
    for precision in ("float64", "float32"):
        dtype = jnp.float64 if precision == "float64" else jnp.float32
        fixed = B.traced_values(specs, dtype)
        f = _jaxtraj_seeds(kernel, fixed)
        for n in args.batches:
            med, comp = _timed_compiled(f, (jnp.arange(n, dtype=jnp.int32),), args.repeats)
            add("jaxtraj", precision, n, "drawn (threefry)", med, comp)
            if len(devices) > 1 and n % len(devices) == 0:
                # the seeds split over the devices (on a CPU: one per core, as numba's threads), as sweeps run
                sh = NamedSharding(Mesh(np.array(devices), ("seeds",)), PartitionSpec("seeds"))
                med, comp = _timed_compiled(f, (jax.device_put(jnp.arange(n, dtype=jnp.int32), sh),), args.repeats)
                add(f"jaxtraj, {len(devices)} devices", precision, n, "drawn (threefry)", med, comp)
        profiles[precision] = _profile(specs, st, dtype, min(args.batches), args.repeats,
                                       next(r["median_s"] for r in rows if r["impl"] == "jaxtraj"
                                            and r["dtype"] == precision and r["seeds"] == min(args.batches)))
        inp = BL.inputs(specs, dtype)
        # numba's rate per seed does not change with the batch, while its time grows with it (10^6 seeds
        # would take about 3 min a run here): timed on at most NUMBA_SEEDS, each batch compared with that
        for n in sorted({min(n, NUMBA_SEEDS) for n in args.batches}):
            t0 = time.perf_counter()
            BL.numba_loop_drawn(inp, min(n, 2))  # numba compiles at its first call
            comp = time.perf_counter() - t0
            med, _ = _median_time(lambda n=n: BL.numba_loop_drawn(inp, n), args.repeats)
            add("numba", precision, n, "drawn (numpy.random in numba)", med, comp)
        noise = BL.jax_noise(np.arange(fed_n), n_steps)
        BL.numba_loop(inp, noise[:2])
        med, _ = _median_time(lambda: BL.numba_loop(inp, noise), args.repeats)
        add("numba", precision, fed_n, "fed (jaxtraj's draws)", med, 0.0)
        med, _ = _median_time(lambda: BL.numpy_vectorised(inp, noise), 1)
        add("numpy", precision, fed_n, "fed (jaxtraj's draws)", med, 0.0)
    # the filtering part alone (float64): jaxtraj's EKF and dynamax's on the same measurements, one device
    inp = BL.inputs(specs, np.float64)
    n_f = min(fed_n, FILTER_SEEDS)
    z = jnp.asarray(BL.filter_measurements(inp, BL.jax_noise(np.arange(n_f), n_steps)))
    for impl, make in (("jaxtraj", BL.jaxtraj_filter), ("dynamax", BL.dynamax_filter)):
        med, comp = _timed_compiled(make(inp), (z,), args.repeats)
        add(impl, "float64", n_f, "fed (jaxtraj's draws; the plan read by the sensor)", med, comp, "filter only")
    # filterpy: the same loop per seed in Python
    s_, f_ = specs.sensor, specs.filter
    sensor = E.Sensor(s_.x, s_.y, -np.pi / 2, s_.range_std, s_.azimuth_std)
    A, B_ = Pl.state_space(Pl.paper_servo())
    d = Pl.discretize(A, B_, dt)
    ref = np.asarray(P.evaluate(P.three_stage_split(T, D, W), np.arange(n_steps) * dt).position)
    m = args.loop_n
    noises = BL.jax_noise(np.arange(m), n_steps)
    t0 = time.perf_counter()
    for s in range(m):
        filterpy_loop(ref, d.Ad, d.Bd, (50.0, 200.0, 0.2), sensor, f_.q, np.asarray(f_.p0), noises[s], dt)
    add("filterpy", "float64", m, "fed (jaxtraj's draws)", time.perf_counter() - t0, 0.0)
    env = environment()
    report = {"steps_per_run": n_steps, "rows": rows, "profile": profiles, "environment": env}
    return _write_report(args.out, "montecarlo", report, _montecarlo_lines(rows, profiles, args, dt, n_steps, env))


#: the fed baselines hold (seeds, steps, 2) draws in memory: at most this many seeds
FED_SEEDS = 10_000
#: the filter-only rows hold the measurements and the estimates (seeds, steps, 2) each: at most this many seeds
FILTER_SEEDS = 2_000
#: numba drawing its own noise runs on at most this many seeds (a larger batch is compared with its rate there)
NUMBA_SEEDS = 100_000


def _montecarlo_lines(rows, profiles, args, dt, n_steps, env) -> list[str]:
    def numba_rate(r):
        # numba's row of the same dtype at the same batch, or at NUMBA_SEEDS for a larger one
        return next((q["steps_per_s"] for q in rows if q["impl"] == "numba" and q["dtype"] == r["dtype"]
                     and q["seeds"] == min(r["seeds"], NUMBA_SEEDS) and q["noise"].startswith("drawn")),
                    float("nan"))

    lines = [f"# Benchmark: closed-loop Monte Carlo with the EKF (paper's servo, {1e3 * dt:g} ms, {n_steps:,} steps "
             "per seed)", "",
             "Profile + ZOH plant + incremental PID + range/azimuth EKF (constant-velocity model, two sequential "
             "scalar Joseph updates) per step, the PID fed the EKF estimate, every metric and flag of the study "
             f"kept; median of {args.repeats} runs (NumPy and filterpy: one run), compile apart. numba and NumPy "
             "run the same arithmetic (`jaxtraj.baselines`, checked equal to jaxtraj's metrics in "
             f"`tests/test_baselines.py`). Backend {env['backend']}, {env.get('cpu_count', '?')} CPU cores.", "",
             "| impl | dtype | seeds | noise | time [s] | steps/s | vs numba (same dtype, own draws) | compile [s] |",
             "|---|---|---|---|---|---|---|---|"]
    loop = [r for r in rows if r["part"] == "closed loop"]
    alone = [r for r in rows if r["part"] == "filter only"]
    for r in loop:
        ratio = r["steps_per_s"] / numba_rate(r)
        lines.append(f"| {r['impl']} | {r['dtype']} | {r['seeds']:,} | {r['noise']} | {r['median_s']:.4g} | "
                     f"{r['steps_per_s']:.3g} | {ratio:.2f}x | {r['compile_s']:.1f} |".replace("| nanx |", "| - |"))
    if any(r["seeds"] > NUMBA_SEEDS for r in loop):
        lines += ["", f"numba drawing its own noise ran on at most {NUMBA_SEEDS:,} seeds (its rate per seed does not "
                  "change with the batch); a larger batch is compared with its rate there."]
    if alone:
        dyn = next((r["steps_per_s"] for r in alone if r["impl"] == "dynamax"), float("nan"))
        lines += ["", f"The filtering part alone ({alone[0]['dtype']}, {alone[0]['seeds']:,} seeds, one device): the "
                  "range/azimuth EKF on the planned carriage read by the sensor with jaxtraj's draws, each "
                  "returning every step's estimate; jaxtraj's `ekf.update_scalars` and `ekf.predict_scalars` "
                  "(`baselines.jaxtraj_filter`) against dynamax's `extended_kalman_filter` on the same model "
                  "(`baselines.dynamax_filter`; equal to 1e-9 mm in `tests/test_baselines.py`):", "",
                  "| impl | time [s] | steps/s | vs dynamax | compile [s] |", "|---|---|---|---|---|"]
        for r in alone:
            lines.append(f"| {r['impl']} | {r['median_s']:.4g} | {r['steps_per_s']:.3g} | "
                         f"{r['steps_per_s'] / dyn:.2f}x | {r['compile_s']:.1f} |")
    lines += ["", f"Where jaxtraj's step spends its time ({min(args.batches):,} seeds; differences of medians of "
              "variants built from the same parts, see `jaxtraj/bench.py`):", "",
              "| part | " + " | ".join(f"{p} [s] | {p} share" for p in profiles) + " |",
              "|---|" + "---|---|" * len(profiles)]
    names = list(next(iter(profiles.values()))["parts_s"])
    for name in names:
        cells = []
        for p in profiles.values():
            v = p["parts_s"][name]
            cells += [f"{v:.3f}", f"{v / p['full_s']:.0%}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("| whole loop | " + " | ".join(f"{p['full_s']:.3f} | 100%" for p in profiles.values()) + " |")
    lines += ["", "The random draws alone (the same normals, summed): "
              + ", ".join(f"{k} {p['draws_alone_s']:.3f} s" for k, p in profiles.items()) + ".", "",
              f"Command: `{args.bench_command}`"]
    return lines


#: ``bench cli``: the calls timed, each as a user types it
CLI_CALLS = (
    ("profile", "profile --duration 2 --distance 120"),
    ("optimize (search)", "optimize --duration 2 --distance 120"),
    ("optimize (gradient, L-BFGS)", "optimize --duration 2 --distance 120 --method gradient"),
    ("optimize (gradient, Adam)", "optimize --duration 2 --distance 120 --method gradient --optimizer adam"),
    ("optimize (grid)", "optimize --duration 2 --distance 120 --method grid"),
    ("mintime", "mintime --distance 120 --amax 200"),
    ("simulate", "simulate"),
    ("simulate (EKF)", "simulate --feedback ekf"),
    ("tune", "tune --starts 2 --iters 10"),  # the default loop draws no noise: --holdout is refused
    ("study paper --quick", "study paper --quick --force --out {tmp}/paper_quick"),
)


def main_cli(args) -> int:
    """Wall time of each subcommand as a user runs it (a fresh process),
    the first call with an empty compilation cache and the second with the
    cache the first call filled (:mod:`jaxtraj.compile_cache`)."""
    import os
    import shlex
    import subprocess
    import sys
    import tempfile

    from jaxtraj.results import environment

    rows = []
    with tempfile.TemporaryDirectory(prefix="jaxtraj-bench-cli-") as tmp:
        env = {**os.environ, "JAXTRAJ_CACHE_DIR": str(Path(tmp) / "cache")}
        for name, line in CLI_CALLS:
            argv = [sys.executable, "-m", "jaxtraj.cli", *shlex.split(line.format(tmp=tmp))]
            times = []
            for _ in range(2):
                t0 = time.perf_counter()
                r = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=tmp)
                times.append(time.perf_counter() - t0)
                if r.returncode != 0:
                    raise RuntimeError(f"bench cli: `jaxtraj {line}` failed ({r.returncode}): "
                                       f"{r.stderr.strip().splitlines()[-1:]}")
            rows.append({"call": name, "command": f"jaxtraj {line.format(tmp='DIR')}", "first_s": times[0],
                         "second_s": times[1]})
            print(f"{name}: first {times[0]:.2f} s, second {times[1]:.2f} s", flush=True)
    base = rows[0]["second_s"]
    env = environment()
    lines = ["# Benchmark: wall time of one CLI call, first and second", "",
             "Each call a fresh process, as a user runs it: the first with an empty compilation cache, the second "
             "with the cache the first filled (`jaxtraj/compile_cache.py`: XLA's executables and the traced "
             f"programs). Backend {env['backend']}, {env['cpu_count']} CPU cores ({env['cpu']}).", "",
             "| call | first [s] | second [s] | second / profile's second |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['command']}` | {r['first_s']:.2f} | {r['second_s']:.2f} | "
                     f"{r['second_s'] / base:.2f}x |")
    lines += ["", f"Command: `{args.bench_command}`"]
    return _write_report(args.out, "cli", {"rows": rows, "environment": env}, lines)


#: the study `bench memory` runs: one row, the PID on the measurement and on the EKF, metrics only
MEMORY_STUDY = """study = "sweep"
title = "bench memory"
[at]
"move.duration" = 0.5
"move.distance" = 30.0
"loop.dt" = 0.002
"loop.settle" = 0.1
"sensor.feedback" = "ekf"
"seeds.count" = {seeds}
[axes]
"controller.kp" = [50.0]
[outputs]
montecarlo = {{ paths = ["measurement", "ekf"] }}
"""


#: runs the CLI and prints the process's own peak resident set (VmHWM of /proc/self/status: ru_maxrss would
#: count the parent's pages copied by the fork before exec)
PEAK_CHILD = """import sys
from jaxtraj.cli import main
rc = main(sys.argv[1:])
try:
    print(next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1], file=sys.stderr)
except (OSError, StopIteration):
    import resource
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)
sys.exit(rc)
"""


def peak_kib(argv: list[str], log: Path) -> tuple[int, int]:
    """``(exit code, peak resident set [KiB])`` of ``jaxtraj ARGV`` in a fresh
    process, its output in ``log``."""
    import subprocess
    import sys

    with open(log, "w") as fh:
        rc = subprocess.run([sys.executable, "-c", PEAK_CHILD, *argv], stdout=fh, stderr=subprocess.STDOUT).returncode
    lines = log.read_text().strip().splitlines()
    return rc, int(lines[-1]) if lines and lines[-1].isdigit() else -1


def main_memory(args) -> int:
    """Peak memory of a metrics-only Monte Carlo study against its seed count:
    each run in a fresh process (``jaxtraj study``, part files, the tables
    assembled and written), its own peak resident set (:func:`peak_kib`)."""
    import tempfile

    from jaxtraj import memory
    from jaxtraj.results import environment

    report = {"runs": [], "memory_budget_bytes": memory.budget(), "available_bytes": memory.available_bytes()}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.batches:
            study = Path(tmp) / f"mem{n}.toml"
            study.write_text(MEMORY_STUDY.format(seeds=n))
            log = Path(tmp) / f"log{n}.txt"
            t0 = time.perf_counter()
            rc, kib = peak_kib(["study", str(study), "--out", str(Path(tmp) / f"out{n}"), "--no-progress",
                                "--memory-budget", str(memory.budget())], log)
            wall = time.perf_counter() - t0
            if rc != 0:
                raise RuntimeError(f"bench memory: the {n:,}-seed run failed: {log.read_text().strip()[-500:]}")
            peak = kib * 1024
            m = json.loads((Path(tmp) / f"out{n}" / "manifest.json").read_text())
            steps = m["counts"]["rows"] * n * 2 * _steps_of(m)
            report["runs"].append({"seeds": n, "peak_rss_bytes": peak, "wall_s": wall, "parts": m["parts"]["written"],
                                   "closed_loop_steps": steps})
            rows.append(f"| {n:,} | {memory.format_bytes(peak)} | {wall:.1f} | {m['parts']['written']} | "
                        f"{steps / wall:.3g} |")
    report["environment"] = environment()
    lines = ["# Benchmark: peak memory of a metrics-only Monte Carlo study", "",
             "`jaxtraj study` of a one-row sweep with `montecarlo = { paths = [measurement, ekf] }` (0.5 s move, "
             "dt 2 ms, 300 steps a run, both paths on the same noise), each seed count in a fresh process; the "
             "peak resident set is the process's own (`VmHWM`), the wall time includes importing, compiling, the "
             "part files and the tables. Memory budget "
             f"{memory.format_bytes(report['memory_budget_bytes'])} (of {memory.format_bytes(report['available_bytes'])} "
             f"available). Backend {report['environment']['backend']}.", "",
             "| seeds | peak memory | wall [s] | part files | closed-loop steps/s (wall) |", "|---|---|---|---|---|",
             *rows, "", f"Command: `{args.bench_command}`"]
    return _write_report(args.out, "memory", report, lines)


def _steps_of(manifest) -> int:
    at = manifest["config"]["at"]
    return int(round((at["move"]["duration"] + at["loop"]["settle"]) / at["loop"]["dt"]))


def main_optimize(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from scipy.optimize import minimize as sp_minimize

    from jaxtraj import grid as Gd
    from jaxtraj import objective as O
    from jaxtraj import optimize as Opt
    from jaxtraj.results import environment

    if args.starts < 1 or args.scipy_starts < 1 or args.repeats < 1:
        raise ValueError(f"--starts = {args.starts}, --scipy-starts = {args.scipy_starts}, --repeats = "
                         f"{args.repeats}: must be >= 1")
    prob = O.make_problem(T, D)
    best = float(jax.jit(Gd.optimum)(prob).value)
    keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.PRNGKey(0), k))(jnp.arange(args.starts))
    u0 = jax.vmap(lambda k: Opt.start_point(k, O.SYMMETRIC, prob)[0])(keys)
    lo, hi = (np.asarray(b) for b in O.SYMMETRIC.box(prob))
    rows, report = [], {"n_starts": args.starts, "grid_optimum": best, "methods": {}}
    for method in Opt.METHODS:
        f = jax.jit(jax.vmap(lambda u: Opt.solve(method, O.SYMMETRIC, prob, u)))
        t0 = time.perf_counter()
        compiled = f.lower(u0).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(u0))
        med, _ = _median_time(lambda: jax.block_until_ready(compiled(u0)), args.repeats)
        r = jax.device_get(compiled(u0))
        evals = int(np.sum(r.evaluations))
        succ = float(np.mean(r.value <= best * (1 + SUCCESS_REL)))
        report["methods"][method] = {"compile_s": compile_s, "median_s": med, "evaluations": evals,
                                     "evaluations_per_s": evals / med, "starts_per_s": args.starts / med,
                                     "success_rate": succ, "median_evaluations": float(np.median(r.evaluations))}
        rows.append((f"jaxtraj {method}", args.starts, med, evals / med, args.starts / med,
                     float(np.median(r.evaluations)), succ))
    m = min(args.scipy_starts, args.starts)
    x0 = np.asarray(jax.vmap(lambda u: O.SYMMETRIC.from_unit(u, prob))(u0[:m]))

    def f_np(x):
        return float(_numpy_vectorised(np.asarray([x[0]]), np.asarray([x[1]]))[0])

    def run_scipy():
        out = []
        for x in x0:
            out.append(sp_minimize(f_np, x, method="Nelder-Mead", bounds=list(zip(lo, hi)),
                                   options={"xatol": 1e-6, "fatol": 1e-9}))
        return out

    t0 = time.perf_counter()
    res = run_scipy()
    sp_s = time.perf_counter() - t0
    sp_evals = int(sum(r.nfev for r in res))
    sp_succ = float(np.mean([r.fun <= best * (1 + SUCCESS_REL) for r in res]))
    report["methods"]["scipy_nelder_mead"] = {"median_s": sp_s, "starts": m, "evaluations": sp_evals,
                                              "evaluations_per_s": sp_evals / sp_s, "starts_per_s": m / sp_s,
                                              "success_rate": sp_succ,
                                              "median_evaluations": float(np.median([r.nfev for r in res]))}
    rows.append((f"scipy Nelder-Mead ({m:,} starts, one run)", m, sp_s, sp_evals / sp_s, m / sp_s,
                 float(np.median([r.nfev for r in res])), sp_succ))
    report["environment"] = environment()
    lines = [
        "# Benchmark: acceleration optimisation to convergence (paper's case, symmetric form, float64)",
        "",
        f"{args.starts:,} random starts per jaxtraj method in one compiled call (median of {args.repeats} runs, "
        f"compile apart); SciPy on the first {m:,} of the same starts. Grid optimum {best:.6g} mm/s^2; success = "
        f"within {100 * SUCCESS_REL:g} % of it. Backend {report['environment']['backend']}.",
        "",
        "| method | starts | time [s] | evaluations/s | starts/s | median evaluations per start | success |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, n, t_, eps, sps, me, sc in rows:
        lines.append(f"| {name} | {n:,} | {t_:.4g} | {eps:.3g} | {sps:.3g} | {me:g} | {100 * sc:.1f} % |")
    sp_rate = m / sp_s
    lines += ["", "Speed-up in starts per second over SciPy: " + ", ".join(
        f"{meth} {report['methods'][meth]['starts_per_s'] / sp_rate:.3g}x" for meth in Opt.METHODS) + ".",
        "", f"Command: `{args.bench_command}`"]
    return _write_report(args.out, "optimize", report, lines)


def main_peaks(args) -> int:
    import jax

    if args.precision == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxtraj import profile
    from jaxtraj.results import environment

    if args.n < 1 or args.repeats < 1 or args.loop_n < 1:
        raise ValueError(f"--n = {args.n}, --repeats = {args.repeats}, --loop-n = {args.loop_n}: must be >= 1")
    dtype = jnp.float64 if args.precision == "float64" else jnp.float32
    rng = np.random.default_rng(0)
    w = rng.uniform(*SPLIT_RANGE, args.n)
    shape = rng.uniform(*SHAPE_RANGE, args.n)

    f = jax.jit(jax.vmap(lambda w_, s_: profile.peak_acceleration(profile.three_stage_split(T, D, w_, s_))))
    wj, sj = jnp.asarray(w, dtype), jnp.asarray(shape, dtype)
    t0 = time.perf_counter()
    compiled = f.lower(wj, sj).compile()
    compile_s = time.perf_counter() - t0
    compiled(wj, sj).block_until_ready()  # warm-up, not timed
    jax_s, jax_all = _median_time(lambda: compiled(wj, sj).block_until_ready(), args.repeats)
    jax_vals = np.asarray(compiled(wj, sj))

    np_s, np_all = _median_time(lambda: _numpy_vectorised(w, shape), args.repeats)
    np_vals = _numpy_vectorised(w, shape)
    m = min(args.loop_n, args.n)
    loop_repeats = max(1, min(3, args.repeats))  # the slow baseline runs at most 3 times
    loop_s, loop_all = _median_time(lambda: _python_loop(w[:m], shape[:m]), loop_repeats)
    loop_vals = _python_loop(w[:m], shape[:m])

    agree_np = float(np.max(np.abs(jax_vals - np_vals) / np_vals))
    agree_loop = float(np.max(np.abs(jax_vals[:m] - loop_vals) / loop_vals))
    rate = {
        "jax": args.n / jax_s,
        "numpy_vectorised": args.n / np_s,
        "python_loop": m / loop_s,
    }
    report = {
        "benchmark": "exact peak acceleration of the three-stage move (split ratio and ramp shape random)",
        "n": args.n,
        "precision": args.precision,
        "repeats": args.repeats,
        "compile_s": compile_s,
        "median_s": {"jax": jax_s, "numpy_vectorised": np_s, "python_loop": loop_s},
        "all_s": {"jax": jax_all, "numpy_vectorised": np_all, "python_loop": loop_all},
        "python_loop_rows": m,
        "evaluations_per_s": rate,
        "speedup_vs_numpy_vectorised": rate["jax"] / rate["numpy_vectorised"],
        "speedup_vs_python_loop": rate["jax"] / rate["python_loop"],
        "max_relative_difference": {"numpy_vectorised": agree_np, "python_loop": agree_loop},
        "environment": environment(),
    }
    lines = [
        f"# Benchmark: exact peak-acceleration evaluations ({args.precision})",
        "",
        f"{args.n:,} parameter sets (split ratio in [{SPLIT_RANGE[0]:g}, {SPLIT_RANGE[1]:g}], ramp shape in "
        f"[{SHAPE_RANGE[0]:g}, {SHAPE_RANGE[1]:g}]) in one call, "
        f"median of {args.repeats} runs (the Python loop: {loop_repeats}); backend "
        f"{report['environment']['backend']}, "
        f"devices {', '.join(report['environment']['devices'])}.",
        "",
        "| method | median time [s] | evaluations/s | jaxtraj speed-up |",
        "|---|---|---|---|",
        f"| jaxtraj jit(vmap) | {jax_s:.4g} | {rate['jax']:.3g} | 1 |",
        f"| NumPy vectorised, same closed form | {np_s:.4g} | {rate['numpy_vectorised']:.3g} | "
        f"{report['speedup_vs_numpy_vectorised']:.3g} |",
        f"| Python loop, numpy.polynomial ({m:,} rows) | {loop_s:.4g} | {rate['python_loop']:.3g} | "
        f"{report['speedup_vs_python_loop']:.3g} |",
        "",
        f"Compile time (once, not in the medians): {compile_s:.3f} s. Largest relative difference to the "
        f"baselines: {agree_np:.2e} (NumPy vectorised), {agree_loop:.2e} (Python loop).",
        "",
        f"Command: `{args.bench_command}`",
    ]
    return _write_report(args.out, _stem(args), report, lines)
