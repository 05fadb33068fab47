"""The ``jaxtraj`` command line: argument parsing and printing only.

``jaxtraj profile`` plans one move and prints its knots, cruise velocity and
exact peaks; ``optimize`` and ``mintime`` answer one optimisation;
``simulate`` runs one closed loop (its flags are the spec fields of
:mod:`jaxtraj.specs`); ``jaxtraj study`` runs a study file into
``results/``; ``jaxtraj list`` lists the study files (packaged and
``./studies/``); ``jaxtraj show`` prints a results folder back; ``jaxtraj
bench`` runs a benchmark. The answers are computed by :mod:`jaxtraj.answers`, the
studies by :mod:`jaxtraj.study`.

Bad input prints one line on stderr and exits with status 2, no traceback.
"""

from __future__ import annotations

import argparse
import functools
import json
import re
import sys
from pathlib import Path

import jaxtraj
from jaxtraj import progress as _progress
from jaxtraj import specs as _specs


class _Parser(argparse.ArgumentParser):
    """One-line errors; and which long flag sets each destination (``flags``) and
    the subcommands' parsers (``commands``), which :func:`_as_flags` reads."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.flags: dict[str, str] = {}
        self.commands: dict[str, _Parser] = {}

    def add_argument(self, *args, **kwargs):
        action = super().add_argument(*args, **kwargs)
        if action.option_strings and action.nargs != 0:  # a flag with a value: given at most once
            action.__class__ = _once(type(action))
            _typed(action)
        flag = next((o for o in action.option_strings if o.startswith("--")), None)
        if flag is not None and action.dest != "help":
            self.flags[action.dest] = flag
            if isinstance(action.metavar, tuple):  # --knots T1 P1 T2 P2: knots.p1 is "--knots P1"
                self.flags.update({f"{action.dest}.{m.lower()}": f"{flag} {m}" for m in action.metavar})
        return action

    def error(self, message):  # one line, exit 2 (argparse would add the usage)
        if message.startswith("unrecognized arguments: "):
            message += self._nearest_flag(message.split(": ", 1)[1].split())
        raise _UsageError(f"{self.prog}: error: {message}")

    def _nearest_flag(self, words) -> str:
        """`` (did you mean '--kp'?)`` for the first unknown long flag, among the
        subcommand's (``argv``, set by :func:`main`, names it); argparse suggests none."""
        from jaxtraj.config import did_you_mean

        flag = next((w.split("=", 1)[0] for w in words if w.startswith("--")), None)
        if flag is None:
            return ""
        sub = next((self.commands[w] for w in getattr(self, "argv", ()) if w in self.commands), self)
        return did_you_mean(flag, [o for o in sub._option_string_actions if o.startswith("--")])


class _UsageError(Exception):
    pass


#: the namespace attribute in which :func:`_once`'s actions record the flags given; removed after parsing
_GIVEN = "_flags_given"


def _typed(action) -> None:
    """Keep the text of each value of ``action`` as typed (``action.typed``),
    for :func:`_once`'s message: ``--memory-budget 1G``, not 1073741824."""
    action.typed = []
    convert = action.type
    if convert is None:  # the values are the text
        return

    def typed(text):
        action.typed.append(text)
        return convert(text)

    typed.__name__ = getattr(convert, "__name__", repr(convert))  # argparse's "invalid float value" names it
    action.type = typed


@functools.lru_cache(maxsize=None)
def _once(cls: type) -> type:
    """``cls`` refusing a second value for its flag (argparse would keep the last
    one silently: ``--duration 2 ... --duration 3`` ran a 3 s move)."""

    def __call__(self, parser, namespace, values, option_string=None):
        many = values if isinstance(values, list) else [values]
        if self.type is not None:
            texts = self.typed[len(self.typed) - len(many):]
        else:
            texts = [] if values is None or values == self.const else [str(v) for v in many]
        self.typed.clear()
        shown = f"{option_string} = {' '.join(texts)}" if texts else option_string
        given = namespace.__dict__.setdefault(_GIVEN, {})
        if self.dest in given:
            parser.error(f"{shown}: given again (first {given[self.dest]}); give each flag once")
        given[self.dest] = shown
        cls.__call__(self, parser, namespace, values, option_string)

    return type(cls.__name__, (cls,), {"__call__": __call__})


def _print_profile(out: dict) -> None:
    params = {k: out[k] for k in ("split", "shape", "knots") if k in out and k != "knots"}
    print(f"{out['family']} move: {out['distance']:g} mm in {out['duration']:g} s"
          + "".join(f", {k} = {v}" for k, v in params.items()))
    print("  knots (t [s], position [mm]): "
          + ", ".join(f"({t:.6g}, {p:.6g})" for t, p in zip(out["knots"]["t"], out["knots"]["position"])))
    if out["cruise_velocity"] is not None:
        print(f"  cruise velocity   {out['cruise_velocity']:.6g} mm/s")
    for key, unit in (("peak_velocity", "mm/s"), ("peak_acceleration", "mm/s^2"), ("peak_jerk", "mm/s^3")):
        val = out[key]
        shown = f"{val:.6g} {unit}" if val is not None else "unbounded (impulsive)"
        print(f"  {key.replace('_', ' '):17s} {shown}")
    for w in out["warnings"]:
        print(f"  warning: {w}")


def _lower_margin(gm, stable) -> str:
    """What a gain margin below 1 of a stable loop is: a lower margin, the loop unstable when the gains fall
    by 1/gm (python-control's margin, the phase crossover's nearest 1 on a log scale)."""
    if gm is None or not stable or not 0 < gm < 1:
        return ""
    return f" (a lower margin: unstable with the gains {1 / gm:.4g}x lower)"


def _check_move_flags(args, *fields) -> None:
    """The move's flags through the spec declarations (ranges, envelope), named as typed."""
    given = {f"move.{k}": getattr(args, k) for k in ("duration", "distance", *fields) if getattr(args, k) is not None}
    _specs.check_envelope(_specs.parse(given, display=_specs.flag_name, checks=False), display=_specs.flag_name)


def _cmd_profile(args) -> int:
    from jaxtraj import answers

    _check_move_flags(args, "split", "shape")

    out = answers.profile(args.duration, args.distance, args.family, args.split, args.shape, args.knots)
    if args.json:
        print(json.dumps(out))
    else:
        _print_profile(out)
    return 0


def _cmd_optimize(args) -> int:
    from jaxtraj import answers

    if args.method != "gradient" and args.optimizer_given:
        raise ValueError(f"--optimizer = {args.optimizer!r}: only for --method gradient, not {args.method!r}")
    if args.method == "grid" and args.starts_given:
        raise ValueError(f"--starts = {args.starts}: the grid has no starts (--method grid)")
    if args.method == "grid" and args.seed_given:
        raise ValueError(f"--seed = {args.seed}: the grid has no random starts (--method grid)")
    if args.method != "search" and args.steps_given:
        raise ValueError(f"--steps = {' '.join(f'{x:g}' for x in args.steps)}: the subsection search's step "
                         f"lengths, not used by --method {args.method}")
    _check_move_flags(args)
    out = answers.optimize(args.duration, args.distance, args.method, args.optimizer, args.form, args.starts,
                           args.seed, tuple(args.steps), args.vmax, args.jmax, args.min_cruise)
    if args.json:
        print(json.dumps(out))
        return 0
    d = out["knots"]
    print(f"{out['method']} on the {args.form} form: {args.distance:g} mm in {args.duration:g} s"
          + "".join(f", {k} = {v:g}" for k, v in out["constraints"].items() if v is not None))
    print(f"  peak acceleration {out['peak_acceleration']:.6g} mm/s^2 (status {out['status']})")
    print(f"  split {out['split']:.6g}, shape {out['shape']:.6g}; knots (t1, p1, t2, p2) = "
          f"({d['t1']:.6g}, {d['p1']:.6g}, {d['t2']:.6g}, {d['p2']:.6g})")
    print(f"  peak velocity {out['peak_velocity']:.6g} mm/s, peak jerk {out['peak_jerk']:.6g} mm/s^3")
    for w in out["warnings"]:
        print(f"  warning: {w}")
    if out["iteration_cap"] is None:  # the grid: no starts, no stopping rule
        print(f"  {out['evaluations']} objective evaluations")
        return 0
    unit = "sweep" if args.method == "search" else "step"
    ended = [f"{out['converged_starts']} converged", f"{out['capped_starts']} at the {out['iteration_cap']}-{unit} cap"]
    if out["nonfinite_starts"]:
        ended.append(f"{out['nonfinite_starts']} stopped on non-finite steps")
    print(f"  {out['starts']} start{'s' if out['starts'] != 1 else ''}, {out['evaluations']} objective evaluations "
          f"(median {out['median_evaluations_per_start']:.0f} per start); {', '.join(ended)}")
    return 0


def _cmd_mintime(args) -> int:
    from jaxtraj import answers

    out = answers.mintime(args.distance, args.amax, args.vmax, args.jmax)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"shortest three-stage move of {args.distance:g} mm with |a| <= {args.amax:g}"
          + (f", |v| <= {args.vmax:g}" if args.vmax else "") + (f", |j| <= {args.jmax:g}" if args.jmax else ""))
    print(f"  duration {out['duration']:.6g} s at split {out['split']:.6g}, shape {out['shape']:.6g}")
    print(f"  peaks: velocity {out['peak_velocity']:.6g} mm/s, acceleration {out['peak_acceleration']:.6g} mm/s^2, "
          f"jerk {out['peak_jerk']:.6g} mm/s^3")
    print(f"  bounds: bang-bang {out['bang_bang_duration']:.6g} s, S-curve with the same peak jerk "
          f"{out['scurve_duration_same_peak_jerk']:.6g} s")
    for w in out["warnings"]:
        print(f"  warning: {w}")
    return 0


#: the spec fields `simulate` takes as flags (each declared once, in jaxtraj.specs)
SIMULATE_FIELDS = [k for k in _specs.FIELDS if k not in ("seeds.count", "seeds.root", "filter.p0")]


def _simulate_specs(args, fields=None, tuned=()):
    """The specs of the flags given; a flag that has no effect with the others
    is refused (:data:`jaxtraj.specs.NEEDS`), unless what it needs is among
    the ``tuned`` fields, which the descent moves (``tune --tune kd`` from ``--kd 0``)."""
    from jaxtraj import specs as S

    given = {k: getattr(args, k.replace(".", "__")) for k in (fields or SIMULATE_FIELDS)
             if hasattr(args, k.replace(".", "__"))}
    if "sensor.feedback" in given:
        given["sensor.feedback"] = given["sensor.feedback"].replace("-", "_")
    specs = S.parse(given, display=S.flag_name)
    S.check_needs(specs, given, display=S.flag_name, varied=tuned)
    S.check_split_given(specs, given, display=S.flag_name)
    return specs  # a --seed of a loop that draws no noise is refused by check_needs, as in a study file


def _cmd_simulate(args) -> int:
    from jaxtraj import answers

    specs = _simulate_specs(args)
    out = answers.simulate(specs, figure=args.figure)
    if args.json:
        print(json.dumps(out))
        return 0
    mv, c = specs.move, specs.controller
    plan = f"w = {out['split']:g}" if out["split"] is not None else "no feasible optimum"
    if out["plan"] == "optimum" and out["split"] is not None:
        plan = f"its optimum, {plan}"
    move = f"the {mv.family} move" + (f" ({plan})" if mv.family in ("three-stage", "trapezoid") else "")
    print(f"{c.form} PID (kp {c.kp:g}, ki {c.ki:g}, kd {c.kd:g}) tracking {move} of "
          f"{mv.distance:g} mm in {mv.duration:g} s, dt = {specs.loop.dt:g} s, {out['steps']} steps")
    gm, pm = out["gain_margin"], out["phase_margin_deg"]
    if out["margins_defined"]:
        # no crossover: an infinite margin of a stable loop; of an unstable one no margin at all (an "inf"
        # beside a spectral radius of 9 would read as robustness)
        none = "inf" if out["stable"] else "none"
        margins = (f"gain margin {none + ' (no phase crossover)' if gm is None else format(gm, '.4g')}"
                   f"{_lower_margin(gm, out['stable'])}, phase "
                   f"margin {none + ' (no gain crossover)' if pm is None else format(pm, '.4g') + ' deg'}")
    else:
        margins = "gain and phase margins n/a (the discretised model is not finite)"
    rho = out["spectral_radius"]
    # six decimals where it is near 1 (0.999998 is not 1); a huge one in four digits, not 135 (--kp 1e300)
    rho = "n/a" if rho is None else format(rho, ".6f" if rho < 1e6 else ".4g")
    print(f"  status {out['status']}; closed-loop spectral radius {rho} "
          f"({'stable' if out['stable'] else 'unstable'}); {margins}")
    for w in out["warnings"]:
        print(f"  warning: {w}")
    for key, unit in (("rms_error", "mm"), ("max_error", "mm"), ("final_error", "mm"), ("overshoot", "mm"),
                      ("settling_time", "s after the move"), ("peak_control", "V"), ("saturated_share", ""),
                      ("peak_acceleration", "mm/s^2"), ("control_effort", "V^2 s"),
                      ("residual_vibration", "mm (arm tip, after the move)")):
        v = out[key]
        if key == "settling_time" and v is None and out["status"] == "ok":
            print(f"  {'settling time':18s} none: outside the +-{out['settle_band']:g} mm band at the end of the "
                  f"{specs.loop.settle:g} s after the move (--settle)")
            continue
        print(f"  {key.replace('_', ' '):18s} {'n/a' if v is None else f'{v:.6g}'}"
              f"{' ' + unit if unit and v is not None else ''}")  # no unit on n/a, none blank
    if "est_rms_position" in out:
        s = specs.sensor
        print(f"  feedback: {s.feedback} (range/azimuth sensor at ({s.x:g}, {s.y:g}) mm, noise {s.range_std:g} mm / "
              f"{s.azimuth_std:g} rad, seed {specs.seeds.first}); the poles and margins above are the loop's "
              "with an exact sensor, without the filter's dynamics")
        for key, unit in (("est_rms_position", "mm"), ("est_rms_velocity", "mm/s"), ("nees", "(consistent: 2)"),
                          ("nis", "(consistent: 2)"), ("skipped_updates", "")):
            v = out[key]
            print(f"  {key.replace('_', ' '):18s} {'n/a' if v is None else f'{v:.6g}'}"
                  f"{' ' + unit if unit and v is not None else ''}")
    if "figures" in out:
        print(f"  figures (open loop, margins marked): {', '.join(out['figures'])}")
    return 0


#: the spec fields `tune` takes as flags: the base point (the start of the first descent); the loop is
#: not saturated while tuned (--u-limit is the voltage constraint instead: a saturated loop has no gradient)
TUNE_FIELDS = [k for k in SIMULATE_FIELDS if k not in ("controller.u_limit", "controller.antiwindup", "controller.kb")]
#: --robust NAME=...: the plant multipliers by short name
_ROBUST = {"inertia": "plant.inertia_scale", "torque": "plant.torque_scale", "friction": "plant.friction_scale"}


def _robust(text):
    if text is None:
        return None
    name, sep, values = text.partition("=")
    field = _ROBUST.get(name.strip(), name.strip())
    if not sep or field not in _ROBUST.values():
        raise ValueError(f"--robust = {text!r}: must be NAME=V1,V2,... with NAME one of {', '.join(_ROBUST)} "
                         "(e.g. inertia=0.7,1,1.3)")
    try:
        vals = tuple(float(v) for v in values.split(","))
    except ValueError:
        raise ValueError(f"--robust = {text!r}: the values must be numbers separated by commas") from None
    return field, vals


def _cmd_tune(args) -> int:
    from jaxtraj import answers
    from jaxtraj import tune as T

    names = tuple(n.strip() for n in args.tune.split(",") if n.strip())
    tuned = {T.PARAMS[n].field: n for n in names if n in T.PARAMS}
    specs = _simulate_specs(args, TUNE_FIELDS, tuned=set(tuned))
    robust = _robust(args.robust)
    flag = robust and robust[0].replace(".", "__")
    if robust and hasattr(args, flag):  # given: the variants replace it
        raise ValueError(f"{_specs.flag_name(robust[0])} = {getattr(args, flag)}: has no effect with --robust "
                         f"{args.robust} (each variant sets {_specs.flag_name(robust[0])}); give its values there")
    if args.robust is None and args.robust_mode_given:
        raise ValueError(f"--robust-mode = {args.robust_mode!r}: has no effect without --robust (the variants "
                         "it takes the worst or the mean over)")
    from jaxtraj import build as B

    noisy = B.static_of(specs).noisy
    if not noisy:
        for flag, given, value in (("--seeds", args.seeds_given, args.seeds),
                                   ("--holdout", args.holdout_given, args.holdout)):
            if given:
                answers.check_tune_count(flag, value)  # out of range is said as such, before "no effect"
                raise ValueError(f"{flag} = {value}: has no effect on a loop that draws no noise (an exact encoder, "
                                 "no --load-noise): every seed gives the same run")
    if args.starts == 1 and args.start_seed_given:
        raise ValueError(f"--start-seed = {args.start_seed}: has no effect with --starts 1 (the one start is the "
                         "given point; the key draws the others)")
    report, _ = answers.tune(specs, names, args.objective, args.min_gain_margin, args.min_phase_margin,
                             args.u_limit, args.seeds, args.holdout, robust, args.robust_mode,
                             args.optimizer, args.starts, args.iters, args.start_seed)
    if args.json:
        print(json.dumps(report))
        return 0
    tuned = ", ".join(f"{n} {report[n]:.6g}" for n in report["tuned"])
    head = "tuned" if report["status"] == "ok" else "NOT tuned: no start meets every constraint; the least bad"
    print(f"{head} ({report['method']}): {tuned}")
    print(f"  status {report['status']}; {report['feasible_starts']} of {report['starts']} starts meet every "
          f"constraint; {report['evaluations']} evaluations in {report['time_s']:.1f} s "
          f"(compile {report['compile_s']:.1f} s)")
    from jaxtraj import batch as BT

    unit = BT.unit_of(f"tracking.{args.objective}")
    g = lambda v: "n/a" if v is None else format(v, ".6g")  # noqa: E731  (None: not finite)
    gu = lambda v: "n/a" if v is None else f"{v:.6g} {unit}"  # noqa: E731  (with the objective's unit)
    if not noisy:
        seeds = "(the loop draws no noise: one run stands for every seed, and nothing is held out)"
    elif report["holdout"]:
        seeds = (f"on {report['seeds']} training seed(s), {gu(report['holdout_objective'])} on {report['holdout']} "
                 "held-out")
    else:
        seeds = f"on {report['seeds']} training seed(s), none held out"
    print(f"  {report['objective_metric']}: {gu(report['objective'])} {seeds}; the base point's "
          f"{gu(report['base_objective'])}")
    gm, pm = report["gain_margin"], report["phase_margin_deg"]
    none = "inf" if report["stable"] else "none"  # no crossover: simulate's rule (an unstable loop has no margin)
    if report["robust"]:
        rb = report["robust"]
        print(f"  over {rb['field']} = {', '.join(f'{v:g}' for v in rb['values'])}: {rb['reported']}")
    # the constraint is a factor, up or down (below 1 the margin is a lower one)
    print(f"  gain margin {none if gm is None else format(gm, '.4g')}{_lower_margin(gm, report['stable'])} "
          f"(>= {args.min_gain_margin:g} as a factor, up or down), phase margin "
          f"{none if pm is None else format(pm, '.4g')} deg (>= {args.min_phase_margin:g}), spectral radius "
          f"{g(report['spectral_radius'])}, peak control {g(report['peak_control'])} V"
          + (f" (<= {args.u_limit:g})" if args.u_limit else ""))
    for w in report["warnings"]:
        print(f"  warning: {w}")
    if report["holdout"] and report["holdout_feasible"] is False:
        print(f"  warning: on the {report['holdout']} held-out seeds a constraint is not met (peak control "
              f"{g(report['holdout_peak_control'])} V)")
    return 0


#: what a study run takes beyond --check's flags (--quick, --seeds, --memory-budget: the check reads them),
#: with each flag's value when left out; --describe takes none of them, nor a name
_RUN_ONLY = {"out": ("--out", None), "force": ("--force", False), "resume": ("--resume", False),
             "format_given": ("--format", False), "distributed": ("--distributed", False),
             "coordinator": ("--coordinator", None), "num_processes": ("--num-processes", None),
             "process_id": ("--process-id", None)}
_CHECKED = {"name": ("NAME", None), "check": ("--check", False), "quick": ("--quick", False),
            "seeds": ("--seeds", None), "memory_budget": ("--memory-budget", None)}


def _quiet_spelling(word: str) -> str | None:
    """The spelling of --quiet a word of the command line is, as argparse reads it (a prefix of a long
    flag, -q among other short flags), or None: the two long spellings share one option."""
    if word.startswith("--"):
        name = word.split("=", 1)[0]
        return next((f for f in ("--quiet", "--no-progress") if len(name) > 3 and f.startswith(name)), None)
    return "-q" if word.startswith("-") and "q" in word[1:] and not word[1:2].isdigit() else None


def _refuse_ignored(args) -> None:
    """A flag beside --describe or --check that would do nothing is refused, as simulate's flags without an
    effect are: ``study paper --check --out x`` checks nothing about x and writes nothing."""
    if args.describe is not None:
        # it compiles nothing and shows no progress: --no-cache and --quiet do nothing either (--check may
        # compile a memory estimate, and says so on stderr)
        quiet = next(filter(None, map(_quiet_spelling, args.argv)), "--quiet")
        mode, ignored = "--describe", {**_CHECKED, **_RUN_ONLY, "no_cache": ("--no-cache", False),
                                       "quiet": (quiet, False)}
    elif args.check:
        mode, ignored = "--check", _RUN_ONLY
    else:
        return
    given = [f"the study {args.name!r}" if dest == "name" else flag for dest, (flag, unset) in ignored.items()
             if getattr(args, dest) != unset]
    if given:
        what = ("prints the study kinds or one kind's keys and takes no study" if mode == "--describe" else
                "validates the file without running it, writing nothing")
        from jaxtraj.study import REGISTRY

        if mode == "--describe" and args.name in REGISTRY and args.describe == "":
            what += f" (the keys of the kind {args.name!r}: jaxtraj study --describe {args.name})"
        raise _UsageError(f"jaxtraj study: error: {', '.join(given)}: no effect with {mode}, which {what}")


def _cmd_study(args) -> int:
    from jaxtraj import study as St

    _refuse_ignored(args)
    if args.describe is not None:
        for line in St.describe(args.describe or None):
            print(line)
        return 0
    if args.name is None:
        raise _UsageError("jaxtraj study: error: give a study name or file (jaxtraj list), or --describe [KIND]")
    if args.out is not None and not str(args.out).strip():
        raise ValueError(f"--out = {str(args.out)!r}: must name a folder (it would be the current folder)")
    if args.check:
        study, path, quick = St.check_study(args.name, quick=args.quick, seeds=args.seeds)
        print(f"{path}: valid {study.name!r} study" + (" (--quick form)" if args.quick else
                                                       " (and its --quick form)" if quick else ""))
        return 0
    if args.distributed or args.coordinator is not None or args.num_processes is not None \
            or args.process_id is not None:
        from jaxtraj import distributed

        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    target, output = St.run_study(args.name, out=None if args.out is None else Path(args.out),
                                  quick=args.quick, force=args.force, progress=_progress.enabled(),
                                  seeds=args.seeds, resume=args.resume, memory_budget=args.memory_budget,
                                  command=args.argv, format=args.format)
    if target is None:  # a process other than 0 of a distributed run: process 0 writes the results
        return 0
    for line in output.summary:
        print(line)
    print(f"results written to {target}/")
    return 0


def _cmd_list(args) -> int:
    from jaxtraj.catalog import study_files  # not jaxtraj.study, which imports JAX with the study kinds

    # the second column says where `jaxtraj study NAME` takes the file from: ./studies wins over packaged
    for s in study_files():
        where = s.source + (f"; {s.note}" if s.note else "")
        print(f"{s.name:20s} {s.origin:9s}  {s.description}  [{where}]")
    return 0


def _cmd_show(args) -> int:
    from jaxtraj import show

    rep = show.report(args.folder, args.table)
    # `jaxtraj show ... | head`: main's handler gives SIGPIPE's status, as for every other subcommand
    if args.json:
        print(json.dumps(show.as_json(rep), allow_nan=False))
    else:
        for line in show.lines(rep):
            print(line)
    return 0


def _quiet_stdout() -> None:
    """stdout to devnull after the reader of its pipe left, so that the
    interpreter's last flush does not raise BrokenPipeError again."""
    import os

    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _cmd_bench(args) -> int:
    from jaxtraj import bench

    return bench.main(args)


def _before_backend(args) -> None:
    """Process setup that must precede JAX's backend (the console script only)."""
    if args.command == "bench" and args.what == "montecarlo":
        from jaxtraj import bench

        bench.use_cpu_cores()


def _spec_flags(parser, fields) -> None:
    """One flag per spec field, its help taken from the field's declaration.
    Flags not given are absent from the namespace (the spec's defaults apply)."""
    from jaxtraj import specs as S

    for k in fields:
        f = S.FIELDS[k]
        unit = f" [{f.unit}]" if f.unit else ""
        default = "" if f.default is None else f" (default {f.default})"
        kw = dict(dest=k.replace(".", "__"), default=argparse.SUPPRESS, help=f"{f.doc}{unit}{default}; {k}")
        if f.kind == "bool":
            parser.add_argument(S.flag_name(k), action="store_true", **kw)
        elif f.kind == "str" and f.choices:
            # ekf_model is also taken as ekf-model, as a flag value is written; the help shows the latter
            choices = list(f.choices) + [c.replace("_", "-") for c in f.choices if "_" in c]
            shown = "{" + ",".join(c.replace("_", "-") for c in f.choices) + "}"
            parser.add_argument(S.flag_name(k), choices=choices, metavar=shown, **kw)
        else:
            parser.add_argument(S.flag_name(k), type={"float": float, "int": int, "str": str}[f.kind],
                                metavar=S.flag_name(k).removeprefix("--").replace("-", "_").upper(), **kw)


def _size(text: str) -> int:
    from jaxtraj import memory

    try:
        return memory.parse_size(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _budget_flag(parser) -> None:
    from jaxtraj import memory

    parser.add_argument("--memory-budget", type=_size, default=None, metavar="SIZE",
                        help=f"memory the run may use, e.g. 4G (default {memory.DEFAULT_SHARE * 100:.0f}%% of the available "
                             f"memory, or ${memory.ENV_VAR})")


class _Given(argparse.Action):
    """Stores the value and records that the flag was given."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        setattr(namespace, self.dest + "_given", True)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxtraj", description="Batch studies of the three-stage move and its tracking, in JAX.")
    p.add_argument("--version", action="version", version=f"jaxtraj {jaxtraj.__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    pr = sub.add_parser("profile", help="plan one move and print its knots and exact peaks")
    pr.add_argument("--duration", type=float, default=2.0, help="move time x3 [s] (default 2)")
    pr.add_argument("--distance", type=float, default=120.0, help="move length y3 [mm] (default 120)")
    pr.add_argument("--split", type=float, default=None, help="split ratio w = x1/x3 in (0, 0.5] (default 0.21)")
    pr.add_argument("--shape", type=float, default=None,
                    help=f"ramp shape sigma in (0, 1]: y1 = sigma v x1 (default {_specs.FIELDS['move.shape'].default:g})")
    pr.add_argument("--knots", type=float, nargs=4, metavar=("T1", "P1", "T2", "P2"),
                    help="the paper's knots x1 y1 x2 y2 instead of --split/--shape")
    pr.add_argument("--family", choices=("three-stage", "cubic", "quintic", "trapezoid"), default="three-stage")
    pr.add_argument("--json", action="store_true", help="print one JSON object")
    pr.set_defaults(func=_cmd_profile)

    op = sub.add_parser("optimize", help="minimise the peak acceleration (subsection search, gradient or grid)")
    op.add_argument("--duration", type=float, default=2.0, help="move time x3 [s] (default 2)")
    op.add_argument("--distance", type=float, default=120.0, help="move length y3 [mm] (default 120)")
    op.add_argument("--method", choices=("search", "gradient", "grid"), default="search")
    op.add_argument("--optimizer", choices=("adam", "lbfgs"), default="lbfgs", action=_Given,
                    help="for --method gradient")
    op.add_argument("--form", choices=("symmetric", "knots"), default="symmetric",
                    help="symmetric: (split, shape); knots: the paper's (x1, y1, x2, y2)")
    op.add_argument("--starts", type=int, default=100, action=_Given, help="random starts (default 100)")
    op.add_argument("--seed", type=int, default=0, action=_Given, help="of the random starts (default 0)")
    op.add_argument("--steps", type=float, nargs="+", default=[0.1, 0.01, 0.001], action=_Given,
                    help="relative step lengths of the search (default 0.1 0.01 0.001)")
    op.add_argument("--vmax", type=float, default=None, help="velocity cap [mm/s]")
    op.add_argument("--jmax", type=float, default=None, help="jerk cap [mm/s^3]")
    op.add_argument("--min-cruise", type=float, default=None, help="shortest cruise [s]")
    op.add_argument("--json", action="store_true", help="print one JSON object")
    _budget_flag(op)
    op.set_defaults(func=_cmd_optimize, optimizer_given=False, starts_given=False, seed_given=False,
                    steps_given=False)

    mt = sub.add_parser("mintime", help="shortest three-stage move within acceleration (velocity, jerk) limits")
    mt.add_argument("--distance", type=float, default=120.0, help="move length [mm] (default 120)")
    mt.add_argument("--amax", type=float, required=True, help="acceleration limit [mm/s^2]")
    mt.add_argument("--vmax", type=float, default=None, help="velocity limit [mm/s]")
    mt.add_argument("--jmax", type=float, default=None, help="jerk limit [mm/s^3]")
    mt.add_argument("--json", action="store_true", help="print one JSON object")
    mt.set_defaults(func=_cmd_mintime)

    si = sub.add_parser("simulate", help="one closed loop: the PID tracking the three-stage move on the servo")
    _spec_flags(si, SIMULATE_FIELDS)
    si.add_argument("--json", action="store_true", help="print one JSON object")
    si.add_argument("--figure", default=None, metavar="DIR",
                    help="also write bode.png and nyquist.png of the sampled open loop (plant x PID), the gain and "
                         "phase margins marked, into DIR (created if missing)")
    _budget_flag(si)
    si.set_defaults(func=_cmd_simulate)

    tu = sub.add_parser("tune", help="tune the PID (and filter, plan) by gradient through the closed loop")
    _spec_flags(tu, TUNE_FIELDS)
    tu.add_argument("--tune", default="kp,ki,kd", help="parameters tuned, comma-separated: "
                    "kp, ki, kd, tf, q (the EKF's), split, shape (default kp,ki,kd)")
    tu.add_argument("--objective", default="rms_error", help="tracking metric minimised, the mean over the "
                    "training seeds (rms_error, max_error, final_error (its magnitude), overshoot, control_effort, "
                    "peak_control)")
    tu.add_argument("--min-gain-margin", type=float, default=2.0, help="least gain margin, a factor (0: none)")
    tu.add_argument("--min-phase-margin", type=float, default=30.0, help="least phase margin [deg] (0: none)")
    tu.add_argument("--u-limit", type=float, default=0.0, help="most control voltage |u| [V] (0: none)")
    tu.add_argument("--seeds", type=int, default=8, action=_Given,
                    help="training noise seeds from --seed (default 8; a loop without noise runs one)")
    tu.add_argument("--holdout", type=int, default=32, action=_Given,
                    help="held-out seeds after them (default 32; none for a loop without noise)")
    tu.add_argument("--robust", default=None, metavar="NAME=V1,V2,..",
                    help="plant variants the objective runs on, e.g. inertia=0.7,1,1.3 (inertia, torque, friction)")
    tu.add_argument("--robust-mode", default="worst", choices=("worst", "mean"), action=_Given,
                    help="over the variants")
    tu.add_argument("--optimizer", default="lbfgs", choices=("adam", "lbfgs"))
    tu.add_argument("--starts", type=int, default=8, help="starts, the first at the base point (default 8)")
    tu.add_argument("--iters", type=int, default=40, help="iterations per penalty round (default 40)")
    tu.add_argument("--start-seed", type=int, default=0, action=_Given, help="key of the random starts")
    tu.add_argument("--json", action="store_true", help="print one JSON object")
    _budget_flag(tu)
    tu.set_defaults(func=_cmd_tune, robust_mode_given=False, seeds_given=False, holdout_given=False,
                    start_seed_given=False)

    st = sub.add_parser("study", help="run a study (studies/NAME.toml or a path)")
    st.add_argument("name", nargs="?", default=None, help="study name or path to a .toml file")
    st.add_argument("--describe", nargs="?", const="", default=None, metavar="KIND",
                    help="print the study kinds, or every key of KIND with its unit, range, default and doc")
    st.add_argument("--check", action="store_true", help="validate the study file without running it")
    st.add_argument("--out", type=str, default=None, help="output folder (default results/NAME)")
    st.add_argument("--quick", action="store_true", help="the study's small [quick] form (default out results/NAME_quick)")
    st.add_argument("--force", action="store_true",
                    help="replace an output folder that holds another configuration's results (only a folder a "
                         "jaxtraj study wrote; never one holding other files)")
    st.add_argument("--resume", action="store_true",
                    help="continue an interrupted run of the same config from its finished chunks")
    _budget_flag(st)
    st.add_argument("--distributed", action="store_true",
                    help="one process of a multi-host run; the cluster is auto-detected (SLURM and the like)")
    st.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                    help="multi-host run: process 0's address (with --num-processes, --process-id)")
    st.add_argument("--num-processes", type=int, default=None, help="multi-host run: the number of processes")
    st.add_argument("--process-id", type=int, default=None, help="multi-host run: this process's index")
    st.add_argument("--no-progress", dest="quiet", action="store_true", help="the same as --quiet")
    st.add_argument("--seeds", type=int, default=None, help="Monte Carlo studies, and sweep or sensitivity files with a Monte Carlo output: number of noise seeds")
    # jaxtraj.plots.FIGURE_FORMATS, spelled out: importing matplotlib here would slow every command's start
    st.add_argument("--format", choices=("png", "svg", "pdf"), default="png", action=_Given,
                    help="file format of the figures (default png); the manifest lists the files written")
    st.set_defaults(func=_cmd_study, format_given=False)

    ls = sub.add_parser("list", help="list the study files")
    ls.set_defaults(func=_cmd_list)

    sh = sub.add_parser("show", help="print a results folder's manifest essentials and its summary tables")
    sh.add_argument("folder", metavar="FOLDER", help="a study's results folder, e.g. results/paper")
    sh.add_argument("table", metavar="TABLE", nargs="?", default=None,
                    help="one table (e.g. paper_claims, with or without .md/.csv/.parquet): its Markdown, every row "
                         "when it has up to 200, else an excerpt and where every row is")
    sh.add_argument("--json", action="store_true",
                    help="one JSON object: the essentials and the tables as records (TABLE: every row)")
    sh.set_defaults(func=_cmd_show)

    be = sub.add_parser("bench", help="benchmarks that print figures")
    be.add_argument("what", choices=("peaks", "optimize", "loop", "montecarlo", "memory", "cli"),
                    help="peaks: exact peak-acceleration evaluations per second; optimize: methods to convergence; "
                         "loop: closed-loop PID steps per second; montecarlo: closed loop with the EKF over seeds; "
                         "memory: peak memory of a metrics-only Monte Carlo study against its seed count; cli: "
                         "wall time of each subcommand's first and second call (the compilation cache)")
    # the defaults are bench.DEFAULTS: None here tells a flag given from one left out (bench refuses a flag
    # its benchmark does not read, and records the flags given in the report's command)
    be.add_argument("--n", type=int, default=None, help="peaks: parameter sets in one call (default 10^6)")
    be.add_argument("--repeats", type=int, default=None,
                    help="peaks, optimize, loop, montecarlo: timed repeats, median reported (default 5)")
    be.add_argument("--loop-n", type=int, default=None,
                    help="peaks, loop, montecarlo: parameter sets (montecarlo: seeds) for the plain-Python baseline "
                         "(default 2000; montecarlo 20)")
    be.add_argument("--starts", type=int, default=None, help="optimize: random starts per method (default 10^4)")
    be.add_argument("--scipy-starts", type=int, default=None,
                    help="optimize: starts for the SciPy baseline (default 1000)")
    be.add_argument("--batches", type=int, nargs="+", default=None,
                    help="loop: batch sizes (default 1 100 10000 100000); montecarlo: seed counts (default 10000); "
                         "memory: seed counts (default 100000 1000000)")
    be.add_argument("--precision", choices=("float64", "float32"), default=None, help="peaks: dtype (default float64)")
    be.add_argument("--out", type=str, default="results/bench",
                    help="folder for the report WHAT.json and WHAT.md (default results/bench)")
    be.add_argument("--force", action="store_true", help="replace an earlier report of this benchmark in --out")
    be.set_defaults(func=_cmd_bench)
    for name, sp in sub.choices.items():
        if name not in ("list", "show"):  # they read files: nothing to compile, no progress to report
            sp.add_argument("--no-cache", action="store_true",
                            help="compile afresh, without the persistent compilation cache (or set "
                                 "$JAXTRAJ_CACHE_DIR=off)")
            sp.add_argument("--quiet", "-q", action="store_true",
                            help="no progress on stderr (shown in a terminal, or with $JAXTRAJ_PROGRESS=1: "
                                 "each step over a second, the sweeps' bars, long compiles)")
    p.commands = dict(sub.choices)  # each subcommand's parser, whose flags _as_flags reads
    return p


#: a negative value (``-1e-3``, ``-inf``, a size ``-1G``), never a flag: no flag starts with a digit
_NUMBER = re.compile(r"^-(\d|\.\d|inf$|nan$)", re.IGNORECASE)


#: what each subcommand says it is doing when it takes over a second (a study says it step by step)
_STEPS = {"profile": "planning the move", "optimize": "optimising the plan", "mintime": "finding the shortest move",
          "simulate": "simulating the closed loop", "tune": "tuning the loop", "study": "running the study",
          "bench": "benchmarking"}


def _values_not_flags(argv: list[str]) -> list[str]:
    """``--dt -1e-3`` -> ``--dt=-1e-3``: argparse would take ``-1e-3`` for a flag."""
    out: list[str] = []
    for a in argv:
        if out and _NUMBER.match(a) and out[-1].startswith("--") and "=" not in out[-1]:
            out[-1] = f"{out[-1]}={a}"
        else:
            out.append(a)
    return out


def _out_flag(args, exc: OSError) -> str:
    """``"--out X: "`` when the file an OSError names lies beside or under
    the folder of ``--out`` (its lock and staging folder sit beside it), so
    that the line says which flag to change."""
    out, name = getattr(args, "out", None), getattr(exc, "filename", None)
    if not out or not name:
        return ""
    home = Path(out).resolve().parent
    return f"--out {out}: " if home in Path(name).resolve().parents else ""


#: the subcommands whose errors from the layers below (``vmax = 10: ...``) are reworded to name the flag
#: (``--vmax = 10: ...``); a study's errors name the study file's keys, which are not flags
_FLAG_COMMANDS = ("profile", "optimize", "mintime", "simulate", "tune")


def _as_flags(msg: str, parser: argparse.ArgumentParser, args) -> str:
    """``msg`` with each ``NAME = `` of its head (the ``a = 1, b = 2`` before the first ``": "``, which
    names what is wrong) that is the destination of one of the subcommand's flags written as that flag
    (``min_cruise = 2`` -> ``--min-cruise = 2``), so that the line names what the user typed. The rest
    (explanations, quoted input, derived quantities) is left as it is."""
    if args is None or getattr(args, "command", None) not in _FLAG_COMMANDS:
        return msg
    head, sep, rest = msg.partition(": ")
    for dest, flag in parser.commands[args.command].flags.items():
        # a spec field's flag (dest move__vmax) stands for its dotted name too (move.vmax)
        for name in {dest, dest.replace("__", ".")}:
            head = re.sub(rf"(^|, ){re.escape(name)} = ", rf"\g<1>{flag} = ", head)
            # an element of a list flag: steps[1] = 0 -> --steps[1] = 0
            head = re.sub(rf"(^|, ){re.escape(name)}(\[\d+\]) = ", rf"\g<1>{flag}\g<2> = ", head)
    return head + sep + rest


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = None
    try:
        raw = sys.argv[1:] if argv is None else list(argv)
        parser.argv = raw  # the subcommand whose flags an unknown one is matched against
        args = parser.parse_args(_values_not_flags(raw))
        vars(args).pop(_GIVEN, None)  # parsing's own record (_once)
        args.argv = raw  # the manifest records the command as typed
        if args.command in ("list", "show"):  # they read files only: no compile cache, no memory budget
            return args.func(args)
        from jaxtraj import interrupts

        # Ctrl-C and SIGTERM end a run (a study keeps its finished parts and says how to resume), and are
        # raised again where Python had swallowed them (jaxtraj.interrupts); installed before JAX loads, so
        # that a SIGTERM while it imports ends the command as 143 too, not by the signal's default action
        restore = interrupts.install()
        try:
            if argv is None:
                _before_backend(args)
            import contextlib

            from jaxtraj import compile_cache, memory, progress

            progress.configure(quiet=args.quiet)
            # a benchmark times compiles as a first call makes them (bench cli runs its calls with their own cache)
            compile_cache.enable(args.no_cache or args.command == "bench")
            interrupts.listen()  # loads JAX: its trace and compile ends are checkpoints from here on
            budget = getattr(args, "memory_budget", None)
            if budget is not None and 0 < (avail := memory.available_bytes()) < budget:
                # the budget is what the checks allow; above the machine's memory they let through a run it
                # cannot hold
                print(f"jaxtraj: note: --memory-budget = {memory.format_bytes(budget)} is above the memory "
                      f"available now ({memory.format_bytes(avail)}): a run it lets through may still be killed "
                      "for memory", file=sys.stderr)
            notice = compile_cache.CompileNotice(always=True) if progress.enabled() else contextlib.nullcontext()
            # the default budget is a share of the memory free now: pinned once for the command, so that its
            # checks agree (read again at each, it drifted, and a sweep's refusal called it "the budget given")
            pin = (memory.use(budget, "set by --memory-budget") if budget is not None else
                   memory.use(memory.budget(), memory.budget_source()))
            with notice, pin, progress.step(_STEPS.get(args.command, args.command)):
                rc = args.func(args)
            interrupts.checkpoint()  # one swallowed after the last JAX event: the command still says so
        except Exception as exc:
            # an interrupt that library code turned into an error on its way out (np.savez cut in its ZIP
            # writer: "Can't close the ZIP file ..."): reported as the interrupt it is, not as that error
            if (ki := interrupts.cause(exc)) is not None:
                # the error itself, in a log the line names: a real fault in a cleanup (a full disk while a
                # part is removed) is not lost behind the interrupt
                ki.jaxtraj_log = _write_log()
                raise ki from None
            raise
        finally:
            restore()
        sys.stdout.flush()  # here, so that a reader that left the pipe is met by the handler below
        return rc
    except _UsageError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except ValueError as exc:  # ConfigError and ResultsError are ValueErrors
        print(f"jaxtraj: error: {_as_flags(_one_line(exc), parser, args)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        # the shell's statuses of a process ended by the signal: 128 + SIGINT (2), 128 + SIGTERM (15)
        from jaxtraj.interrupts import Terminated

        term = isinstance(exc, Terminated)
        logged = getattr(exc, "jaxtraj_log", None)
        said = "" if not logged else (f" (an error raised while it stopped is in {logged})" if not
                                      logged.startswith("(") else f" (an error was raised while it stopped; {logged[1:]}")
        print(f"jaxtraj: {'terminated' if term else 'interrupted'}{said}", file=sys.stderr)
        return 143 if term else 130
    except BrokenPipeError:
        # `jaxtraj simulate ... | head -1`: the reader left; no error line to a pipe nobody reads, and stdout
        # to devnull so that the interpreter's last flush does not fail again; SIGPIPE's status, as a Unix tool
        _quiet_stdout()
        return 128 + 13
    except MemoryError:
        print("jaxtraj: error: out of memory: the request does not fit this machine; ask for fewer rows, seeds, "
              "starts or steps", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a read-only or vanished output folder: what the user can fix
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        kept = "".join(f"; {note}" for note in getattr(exc, "__notes__", ()))  # the finished chunks a resume uses
        print(f"jaxtraj: error: {_out_flag(args, exc)}{exc.strerror or exc}{where}; nothing already written was "
              f"changed{kept}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug: one line and the traceback in a log, never a wall of text
        if "RESOURCE_EXHAUSTED" in str(exc) or "Out of memory" in str(exc):
            print("jaxtraj: error: out of memory on the device: ask for fewer rows, seeds, starts or steps",
                  file=sys.stderr)
            return 2
        log = _write_log()
        print(f"jaxtraj: internal error: {type(exc).__name__}: {_one_line(exc)} (traceback in {log}; please report "
              "it)", file=sys.stderr)
        return 1


def _one_line(exc) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 2000 else text[:2000] + " ..."


def _write_log() -> str:
    """The traceback of the exception being handled, in a log file; its path."""
    import os
    import tempfile
    import traceback

    folder = os.environ.get("JAXTRAJ_LOG_DIR") or os.path.join(tempfile.gettempdir(), "jaxtraj-logs")
    try:
        os.makedirs(folder, exist_ok=True)
        fd, path = tempfile.mkstemp(prefix="jaxtraj-", suffix=".log", dir=folder)
        with os.fdopen(fd, "w") as fh:
            fh.write(" ".join(sys.argv) + "\n\n" + traceback.format_exc())
        return path
    except OSError:
        return "(no log: the log folder is not writable)"


if __name__ == "__main__":
    from jaxtraj.console import finish  # an interrupted command ends without the interpreter's finalisation

    sys.exit(finish(main()))
