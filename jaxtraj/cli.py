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


def _cmd_study(args) -> int:
    from jaxtraj.study import run_study

    target, output = run_study(args.name, out=args.out, quick=args.quick, force=args.force,
                               progress=not args.no_progress)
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

    st = sub.add_parser("study", help="run a study (studies/NAME.toml or a path)")
    st.add_argument("name", help="study name or path to a .toml file")
    st.add_argument("--out", type=Path, default=None, help="output folder (default results/NAME)")
    st.add_argument("--quick", action="store_true", help="the study's small [quick] form (default out results/NAME_quick)")
    st.add_argument("--force", action="store_true", help="replace an output folder that holds other results")
    st.add_argument("--no-progress", action="store_true", help="no progress bar")
    st.set_defaults(func=_cmd_study)

    ls = sub.add_parser("list", help="list the study files")
    ls.set_defaults(func=_cmd_list)

    be = sub.add_parser("bench", help="benchmarks that print figures")
    be.add_argument("what", choices=("peaks",), help="peaks: exact peak-acceleration evaluations per second")
    be.add_argument("--n", type=int, default=1_000_000, help="parameter sets in one call (default 10^6)")
    be.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    be.add_argument("--loop-n", type=int, default=2000, help="parameter sets for the plain-Python baseline")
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
