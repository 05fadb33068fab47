"""Benchmark: exact peak-acceleration evaluations per second.

``jaxtraj bench peaks`` times ``jit(vmap(peak_acceleration o three_stage_split))``
over ``--n`` random split ratios and ramp shapes of the paper's move in one
call (compile time reported separately, median of ``--repeats`` runs), beside
two baselines measured in the same run:

* NumPy, vectorised over the same rows, with the same closed form (the
  acceleration stage's jerk is a quadratic in normalised time);
* a plain Python loop over rows with ``numpy.polynomial`` (what one writes by
  hand without this package), on ``--loop-n`` rows and quoted per row.

It prints the figures and writes ``peaks.json`` and ``peaks.md`` to ``--out``.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import numpy as np

T, D = 2.0, 120.0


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


def _median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def main(args) -> int:
    import jax

    if args.precision == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxtraj import profile
    from jaxtraj.results import environment
    from jaxtraj.tables import atomic_write_text

    if args.n < 1 or args.repeats < 1 or args.loop_n < 1:
        raise ValueError(f"--n = {args.n}, --repeats = {args.repeats}, --loop-n = {args.loop_n}: must be >= 1")
    dtype = jnp.float64 if args.precision == "float64" else jnp.float32
    rng = np.random.default_rng(0)
    w = rng.uniform(0.01, 0.5, args.n)
    shape = rng.uniform(0.4, 1.0, args.n)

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
    loop_s, loop_all = _median_time(lambda: _python_loop(w[:m], shape[:m]), max(1, min(3, args.repeats)))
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
        f"{args.n:,} parameter sets (split ratio in [0.01, 0.5], ramp shape in [0.4, 1]) in one call, "
        f"median of {args.repeats} runs; backend {report['environment']['backend']}, "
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
        "Command: `jaxtraj bench peaks" + ("" if args.n == 1_000_000 else f" --n {args.n}") +
        ("" if args.precision == "float64" else f" --precision {args.precision}") + "`",
    ]
    text = "\n".join(lines) + "\n"
    print(text, end="")
    out = Path(args.out)
    stem = "peaks" if args.precision == "float64" else f"peaks_{args.precision}"
    atomic_write_text(out / f"{stem}.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(out / f"{stem}.md", text)
    print(f"written to {out}/{stem}.json and {stem}.md")
    return 0
