r"""Typed specs: every parameter of a study, declared once.

A study is made of seven specs, each an immutable NamedTuple (a pytree):

* :class:`Move` (Sec. 2, eqs 10-17): duration, distance, split, shape, profile
  family, the plan tracked (``"split"``, ``"optimum"`` or a path to an
  ``optimize --json`` file) and the caps the optimum must meet;
* :class:`Plant` (Sec. 4.1, Table 1, eq 37): multipliers of the paper's
  servo parameters, inductance, flexible arm mode, discretisation;
* :class:`Controller` (Sec. 4.2, eqs 34-36): PID form, gains, derivative
  filter, voltage limit, anti-windup, feedforward;
* :class:`Sensor` (Sec. 4.2, eqs 28-33): what the PID is fed (encoder,
  range/azimuth measurement, EKF, model-based EKF), the sensor's place and
  noise;
* :class:`Filter`: the EKF's process noise, prior and divergence limit;
* :class:`Loop`: sample time, settling time, load torques;
* :class:`Seeds`: noise seeds of a Monte Carlo run.

:data:`GROUPS` declares each field once (type, unit, allowed range, default,
one-line doc, CLI flag). The three doors, a study file (:func:`parse`),
command-line flags (:func:`parse` with ``display=flag_name``) and Python
keyword arguments (:func:`make`), all go through :func:`parse`, so the same
bad value gets the same message everywhere, naming the key a study file uses
(``controller.kp``) or the flag the user typed (``--kp``). Checks across
fields (:func:`check`) run after, still on the host before anything compiles.

Float fields are what a sweep may vary (an axis) or differentiate (a
sensitivity); :mod:`jaxtraj.build` passes them to the kernel as traced
arrays. Strings, booleans and matrices are static choices.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np

from jaxtraj import config as _config
from jaxtraj import paper_values as PV
from jaxtraj.config import ConfigError, Field

__all__ = ["GROUPS", "FIELDS", "Specs", "Move", "Plant", "Controller", "Sensor", "Filter", "Loop", "Seeds",
           "parse", "make", "check", "check_envelope", "check_split_given", "check_needs", "NEEDS",
           "check_read", "MOVE_ONLY", "get", "replace", "flat", "to_raw", "flag_name", "field", "describe",
           "FEEDBACKS", "PLANS", "FAMILIES", "SWEEPABLE"]

FEEDBACKS = ("encoder", "measurement", "ekf", "ekf_model")
PLANS = ("split", "optimum")  # or a path to an `optimize --json` file
FAMILIES = ("three-stage", "cubic", "quintic", "trapezoid")
_FORMS = ("incremental", "positional")
_ANTIWINDUP = ("none", "clamp", "backcalc")
_DERIVATIVES = ("error", "measurement")
_DISCRETIZATIONS = ("zoh", "tustin", "euler")

F = Field
_POS = dict(lo=0.0, lo_open=True)
_NONNEG = dict(lo=0.0)

#: group -> field -> declaration. The single place a parameter is declared.
GROUPS: dict[str, dict[str, Field]] = {
    "move": {
        "duration": F("float", PV.DURATION, **_POS, unit="s", doc="move time x3 (default: the paper's Sec. 5)"),
        "distance": F("float", PV.DISTANCE, unit="mm", doc="move length y3 (negative: the mirrored move; 0: rest)"),
        "split": F("float", PV.SPLIT, lo=0.0, hi=0.5, lo_open=True, doc="split ratio w = x1/x3 of the plan "
                   "(share of the move spent accelerating)"),
        "shape": F("float", 0.5, lo=0.0, hi=1.0, lo_open=True, doc="ramp shape sigma: y1 = sigma v x1 "
                   "(0.5: symmetric ramp; position monotone for sigma >= 0.4)"),
        "family": F("str", "three-stage", choices=FAMILIES, doc="profile family (split and shape apply to the "
                    "three-stage move; the trapezoid takes the split)"),
        "plan": F("str", "split", doc="the plan tracked: 'split' (move.split, move.shape), 'optimum' (the "
                  "least peak acceleration of this move, by the subsection search) or the path of an "
                  "'optimize --json' file"),
        "vmax": F("float", 0.0, **_NONNEG, unit="mm/s", doc="velocity cap of the optimum (0: none)"),
        "jmax": F("float", 0.0, **_NONNEG, unit="mm/s^3", doc="jerk cap of the optimum (0: none)"),
        "min_cruise": F("float", 0.0, **_NONNEG, unit="s", doc="shortest cruise of the optimum"),
    },
    "plant": {
        "inertia_scale": F("float", 1.0, **_POS, doc="rotor inertia Bm, multiple of Table 1's"),
        "torque_scale": F("float", 1.0, **_POS, doc="torque constant Am, multiple of Table 1's"),
        "friction_scale": F("float", 1.0, **_NONNEG, doc="viscous friction fm, multiple of Table 1's"),
        "inductance": F("float", 0.0, **_NONNEG, unit="H", doc="rotor inductance (0: the first-order model of "
                        "eq. 23; > 0: the electrical state of eq. 22)"),
        "mode_freq": F("float", 0.0, **_NONNEG, unit="Hz", doc="flexible arm mode frequency (0: none)"),
        "mode_damping": F("float", 0.02, **_NONNEG, doc="flexible arm mode damping ratio"),
        "discretization": F("str", "zoh", choices=_DISCRETIZATIONS, doc="zero-order hold (exact), Tustin or "
                            "forward Euler"),
    },
    "controller": {
        "form": F("str", "incremental", choices=_FORMS, doc="PID form (eq. 35 positional, eq. 36 incremental)"),
        "kp": F("float", 50.0, **_NONNEG, unit="V/mm", doc="proportional gain"),
        "ki": F("float", 200.0, **_NONNEG, unit="V/(mm s)", doc="integral gain"),
        "kd": F("float", 0.2, **_NONNEG, unit="V s/mm", doc="derivative gain"),
        "tf": F("float", 0.0, **_NONNEG, unit="s", doc="derivative filter time constant (0: none)"),
        "derivative": F("str", "error", choices=_DERIVATIVES, doc="differentiate the error or the measurement"),
        "u_limit": F("float", 0.0, **_NONNEG, unit="V", doc="voltage limit |u| <= u_limit (0: none, the paper)"),
        "antiwindup": F("str", "none", choices=_ANTIWINDUP, doc="anti-windup with a voltage limit"),
        "kb": F("float", 10.0, **_NONNEG, unit="1/s", doc="back-calculation gain (antiwindup = 'backcalc')"),
        "feedforward": F("bool", False, doc="add the inverse-model velocity and acceleration feedforward"),
    },
    "sensor": {
        "feedback": F("str", "encoder", choices=FEEDBACKS, doc="what the PID is fed: the encoder, the position "
                      "recovered from each range/azimuth measurement, the EKF estimate (eqs 28-33) or the "
                      "model-based EKF estimate"),
        "noise": F("float", 0.0, **_NONNEG, unit="mm", doc="encoder noise standard deviation"),
        "x": F("float", 60.0, unit="mm", flag="--sensor-x", doc="range/azimuth sensor position along the axis"),
        "y": F("float", 150.0, unit="mm", flag="--sensor-y", doc="range/azimuth sensor offset from the axis (not 0)"),
        "heading": F("float", None, unit="rad", doc="boresight direction (default: square-on to the axis, "
                     "-pi/2 for y > 0)"),
        "range_std": F("float", 0.05, **_POS, unit="mm", doc="range noise standard deviation"),
        "azimuth_std": F("float", 3e-4, **_POS, unit="rad", doc="azimuth noise standard deviation"),
    },
    "filter": {
        "q": F("float", 0.0736, **_NONNEG, unit="(mm/s)^2", doc="velocity process noise variance per step"),
        "p0": F("matrix", ((0.0025, 0.0), (0.0, 1.0)), unit="mm^2, (mm/s)^2", flag="--p0",
                doc="initial covariance of [position, velocity]"),
        "nees_limit": F("float", 100.0, **_POS, doc="time-averaged NEES above this flags the filter diverged"),
    },
    "loop": {
        "dt": F("float", 1e-3, **_POS, unit="s", doc="sample time"),
        "settle": F("float", 0.5, **_NONNEG, unit="s", doc="time simulated after the move"),
        "load": F("float", 0.0, unit="N m", doc="constant load torque"),
        "load_step": F("float", 0.0, unit="N m", doc="load torque step (from loop.load_step_time on)"),
        "load_step_time": F("float", 0.0, **_NONNEG, unit="s", doc="time of the load torque step"),
        "load_noise": F("float", 0.0, **_NONNEG, unit="N m", doc="white random load torque, std per step"),
    },
    "seeds": {
        "count": F("int", 1000, lo=1, hi=2**31 - 1, doc="noise seeds of a Monte Carlo metric"),
        "first": F("int", 0, lo=0, hi=2**31 - 1, flag="--seed", doc="first seed (a single run uses this one)"),
        "root": F("int", 0, lo=0, hi=2**31 - 1, doc="root key: seed k's key is fold_in(PRNGKey(root), k)"),
    },
}

#: dotted name -> declaration
FIELDS: dict[str, Field] = {f"{g}.{k}": f for g, fields in GROUPS.items() for k, f in fields.items()}
#: the fields a sweep may vary or a sensitivity differentiate (traced by the builder)
SWEEPABLE = tuple(k for k, f in FIELDS.items() if f.kind == "float")


def _spec_type(group: str):
    fields = GROUPS[group]
    cls = NamedTuple(group.capitalize(), [(k, Any) for k in fields])
    cls.__new__.__defaults__ = tuple(f.default for f in fields.values())
    cls.__doc__ = f"The ``{group}`` spec: " + "; ".join(
        f"``{k}`` [{f.unit}]" if f.unit else f"``{k}``" for k, f in fields.items())
    return cls


Move = _spec_type("move")
Plant = _spec_type("plant")
Controller = _spec_type("controller")
Sensor = _spec_type("sensor")
Filter = _spec_type("filter")
Loop = _spec_type("loop")
Seeds = _spec_type("seeds")
_TYPES = {"move": Move, "plant": Plant, "controller": Controller, "sensor": Sensor, "filter": Filter,
          "loop": Loop, "seeds": Seeds}


class Specs(NamedTuple):
    """Everything one instance of a study is made of."""

    move: Any = Move()
    plant: Any = Plant()
    controller: Any = Controller()
    sensor: Any = Sensor()
    filter: Any = Filter()
    loop: Any = Loop()
    seeds: Any = Seeds()


def field(dotted: str, source: str = "") -> Field:
    """The declaration of ``group.name``; an unknown name raises with the nearest one."""
    if dotted in FIELDS:
        return FIELDS[dotted]
    hint = _config.did_you_mean(dotted, FIELDS, 0.5)
    raise ConfigError(f"{source + ': ' if source else ''}unknown spec field '{dotted}'{hint}; fields are "
                      "group.name with group one of " + ", ".join(GROUPS))


def flag_name(dotted: str) -> str:
    """The command-line flag of a field (``controller.kp`` -> ``--kp``)."""
    f = FIELDS.get(dotted)
    if f is not None and f.flag:
        return f.flag
    return "--" + dotted.split(".", 1)[1].replace("_", "-")


def get(specs: Specs, dotted: str):
    group, name = dotted.split(".", 1)
    return getattr(getattr(specs, group), name)


def replace(specs: Specs, values: dict) -> Specs:
    """``specs`` with ``{dotted: value}`` set (no validation: use :func:`make` for that)."""
    groups = {g: getattr(specs, g)._asdict() for g in GROUPS}
    for dotted, v in values.items():
        group, name = dotted.split(".", 1)
        groups[group][name] = v
    return Specs(**{g: _TYPES[g](**d) for g, d in groups.items()})


def flat(specs: Specs) -> dict:
    """``{dotted: value}`` of every field."""
    return {f"{g}.{k}": v for g in GROUPS for k, v in getattr(specs, g)._asdict().items()}


def to_raw(specs: Specs) -> dict:
    """The specs as a nested dict of plain values (a study file's tables)."""
    return {g: {k: ([list(r) for r in v] if isinstance(v, tuple) else v)
                for k, v in getattr(specs, g)._asdict().items() if v is not None} for g in GROUPS}


def _nest(raw: dict, source: str, display: Callable[[str], str] | None = None) -> dict:
    """Accept dotted keys at the top (``{"controller.kp": 80}``) besides nested
    tables. A field given both ways is refused: TOML keeps both keys, and the
    later had silently replaced the other (``"controller.kp" = 80`` beside
    ``[at.controller] kp = 90`` ran at 90)."""
    pre = f"{source}: " if source else ""
    out: dict = {}

    def put(group, name, v):
        if name in out[group]:
            raise ConfigError(f"{pre}{_name(f'{group}.{name}', display)}: given twice (as a quoted dotted key "
                              f"and as a key of a {group} table); give it once")
        out[group][name] = v

    for k, v in raw.items():
        if "." in k:
            group, name = k.split(".", 1)
            out.setdefault(group, {})
            if not isinstance(out[group], dict):
                raise ConfigError(f"{pre}{group}: must be a table")
            put(group, name, v)
        elif isinstance(v, dict) and isinstance(out.get(k), dict):
            for name, x in v.items():
                put(k, name, x)
        else:
            # a copy: the dotted keys after it are added to this table, not to the caller's dict
            out[k] = dict(v) if isinstance(v, dict) else v
    return out


def given_fields(raw: dict, source: str = "") -> set[str]:
    """The dotted names of the fields a nested (or dotted) dict of spec values sets."""
    return {f"{g}.{k}" for g, d in _nest(raw, source).items() if isinstance(d, dict) for k in d}


def parse(raw: dict, source: str = "", display: Callable[[str], str] | None = None, base: Specs | None = None,
          checks: bool = True) -> Specs:
    """Validate a nested (or dotted) dict of spec values into :class:`Specs`.

    Args:
      raw: ``{group: {name: value}}`` or ``{"group.name": value}``; fields not
        given take ``base``'s value (the declared defaults without ``base``).
      source: the file or door named in messages (``""`` for the CLI).
      display: how a field is named in messages (the CLI passes
        :func:`flag_name`).
      base: the specs that ``raw`` overrides.
      checks: also run the checks across fields (:func:`check`).

    Raises:
      ConfigError: naming the field (or flag), its value and what is allowed;
        an unknown key names the nearest valid one.
    """
    raw = _nest(raw, source, display)
    schema = {g: dict(fields) for g, fields in GROUPS.items()}
    got = _config.validate(raw, schema, source, partial=True, display=display)
    base = base or Specs()
    values = {f"{g}.{k}": v for g, d in got.items() for k, v in d.items()}
    specs = replace(base, values)
    if checks:
        check(specs, source, display)
    return specs


def make(**fields) -> Specs:
    """The Python door: ``make(controller={"kp": 80.0}, **{"move.split": 0.3})``."""
    return parse(fields, source="jaxtraj.specs.make")


def _name(dotted, display):
    return display(dotted) if display else dotted


def check_split_given(specs: Specs, given: dict, source: str = "", display: Callable[[str], str] | None = None) -> None:
    """A split or shape given (``given``: ``{dotted: value as typed, or None}``, a flag,
    a base-point field, an axis or a parameter) where it has no effect: a
    family without a split, or a plan that sets them (``optimum`` or a plan
    file). No input is silently ignored: ``simulate --plan optimum --split
    0.3`` and a sweep's ``move.split`` axis over an optimum are refused alike."""
    pre = f"{source}: " if source else ""
    m = specs.move
    for k in ("move.split", "move.shape"):
        if k not in given:
            continue
        what = _name(k, display) + ("" if given[k] is None else f" = {given[k]}")  # None: no value to show
        takes = ("three-stage", "trapezoid") if k == "move.split" else ("three-stage",)  # the trapezoid's ramps
        if m.family not in takes:
            raise ConfigError(f"{pre}{what}: has no effect on the {m.family} family (the "
                              + " and ".join(takes) + (" moves'" if len(takes) > 1 else " move's") + " only)")
        if m.plan != "split":
            raise ConfigError(f"{pre}{what}: {_name('move.plan', display)} = {m.plan!r} sets the split and shape")


#: fields that apply only with another's value (``None``: a nonzero one): given without it they would be
#: silently ignored, so they are refused (simulate's and tune's flags, a study file's base point, axes, wrt)
NEEDS = {
    "sensor.noise": ("sensor.feedback", ("encoder",)),
    "sensor.x": ("sensor.feedback", ("measurement", "ekf", "ekf_model")),
    "sensor.y": ("sensor.feedback", ("measurement", "ekf", "ekf_model")),
    "sensor.heading": ("sensor.feedback", ("measurement", "ekf", "ekf_model")),
    "sensor.range_std": ("sensor.feedback", ("measurement", "ekf", "ekf_model")),
    "sensor.azimuth_std": ("sensor.feedback", ("measurement", "ekf", "ekf_model")),
    "filter.q": ("sensor.feedback", ("ekf", "ekf_model")),
    "filter.nees_limit": ("sensor.feedback", ("ekf", "ekf_model")),
    "filter.p0": ("sensor.feedback", ("ekf", "ekf_model")),
    "controller.kb": ("controller.antiwindup", ("backcalc",)),
    "plant.mode_damping": ("plant.mode_freq", None),
    "move.vmax": ("move.plan", ("optimum",)),
    "move.jmax": ("move.plan", ("optimum",)),
    "move.min_cruise": ("move.plan", ("optimum",)),
    "loop.load_step_time": ("loop.load_step", None),
    # the derivative term's filter and input act on the kd term only
    "controller.tf": ("controller.kd", None),
    "controller.derivative": ("controller.kd", None),
}


def article(word: str) -> str:
    """``a`` or ``an`` before ``word`` (a field kind: an int field, a str field)."""
    return "an" if word[:1].lower() in "aeiou" else "a"


#: the fields whose noise an exact-encoder path draws (the other paths read the noisy range/azimuth sensor)
ENCODER_NOISE = ("sensor.noise", "loop.load_noise")


def check_needs(specs: Specs, given: dict, source: str = "", display: Callable[[str], str] | None = None,
                varied=(), paths: tuple = (), optimum: bool = False) -> None:
    """A field given (``given``: ``{dotted: value as typed, or None}``) where the
    field it needs (:data:`NEEDS`) rules it out. ``varied``: fields that vary
    (axes, parameters, tuned gains), whose base value says nothing; ``paths``:
    the Monte Carlo paths run besides ``sensor.feedback`` (they read their own
    sensor); ``optimum``: an optimum is computed (it reads the caps whatever the
    plan tracked)."""
    pre = f"{source}: " if source else ""
    flags = display is flag_name
    for k, (other, allowed) in NEEDS.items():
        if k not in given or other in varied:
            continue
        v = get(specs, other)
        ok = bool(v) if allowed is None else v in allowed
        ok = ok or (other == "sensor.feedback" and any(p in allowed for p in paths)) or \
            (other == "move.plan" and optimum)
        if ok:
            continue
        if allowed is None:
            need = f"a nonzero {_name(other, display)}"
        elif flags:  # as typed: --feedback ekf-model
            need = f"{_name(other, display)} {' or '.join(a.replace('_', '-') for a in allowed)}"
        else:
            need = f"{_name(other, display)} = " + " or ".join(repr(a) for a in allowed)
        what = _name(k, display) + ("" if given[k] is None else f" = {given[k]}")
        raise ConfigError(f"{pre}{what}: has no effect without {need}")
    # a seed of a loop that draws nothing (no Monte Carlo path beside it): every seed gives the same run
    noise = ("sensor.feedback", *ENCODER_NOISE)
    draws = bool(paths) or specs.sensor.feedback != "encoder" or any(get(specs, f) > 0 for f in ENCODER_NOISE)
    for k in ("seeds.first", "seeds.root"):
        if k in given and not draws and not set(noise) & set(varied):
            what = _name(k, display) + ("" if given[k] is None else f" = {given[k]}")
            raise ConfigError(f"{pre}{what}: has no effect on a loop that draws no noise (an exact encoder, no "
                              f"{_name('loop.load_noise', display)}): every seed gives the same run")


def check_paths_draw(specs: Specs, paths, what: str, source: str = "", display: Callable[[str], str] | None = None,
                     varied=(), rows: dict | None = None) -> None:
    """A Monte Carlo output or metric (``what``, as the file names it) over ``paths``
    that draw no noise at any row is refused: every seed would give the same run,
    the mean its one value and the interval of zero width (``simulate --seed``
    and ``tune --seeds`` refuse this as well). The ``encoder`` path draws only
    :data:`ENCODER_NOISE`; the others read the noisy range/azimuth sensor.
    ``rows``: the fields' values row by row (a sweep's axes); ``varied``: fields
    whose base value says nothing (a sensitivity's parameters)."""
    if not paths or any(p != "encoder" for p in paths) or set(ENCODER_NOISE) & set(varied):
        return
    rows = rows or {}
    if any(np.any(np.asarray(rows.get(k, get(specs, k))) != 0) for k in ENCODER_NOISE):
        return
    pre = f"{source}: " if source else ""
    fields = " and ".join(_name(k, display) for k in ENCODER_NOISE)
    where = " at every row" if rows else ""
    raise ConfigError(f"{pre}{what}: the encoder path draws no noise here ({fields} are 0{where}): every "
                      "seed would give the same run; give either a nonzero value, or add a path that reads the "
                      "range/azimuth sensor (measurement, ekf, ekf_model)")


#: what a study computes that reads the move's fields alone (no loop runs): ``peaks.*``, ``optimum.*``
MOVE_ONLY = ("peaks", "optimum")


def check_read(given: dict, readers, source: str = "", display: Callable[[str], str] | None = None,
               noun: str = "output") -> None:
    """A field given (``given`` as for :func:`check_needs`) that nothing computed reads: beside outputs
    or metrics (``readers``, their names ``peaks``, ``optimum.peak_acceleration`` ...) of :data:`MOVE_ONLY`
    alone, any field outside ``move.*`` (identical sweep rows, a derivative of 0 by construction, or a
    value silently ignored)."""
    readers = list(readers)
    pre = source + ": " if source else ""
    kinds = {r.split(".", 1)[0] for r in readers}
    seeded = bool(kinds & {"montecarlo", "ekf_advantage"})  # what runs over seeds.count seeds
    for k, read, why in (
            ("sensor.feedback", "tracking" in kinds or not seeded,
             "the Monte Carlo paths run their own feedback (montecarlo.PATH)"),
            ("seeds.count", seeded, "only a Monte Carlo output or metric runs over seeds; a tracking loop runs one, "
                                    "seeds.first")):
        if k in given and not read:
            what = _name(k, display) + ("" if given[k] is None else f" = {given[k]!r}")
            raise ConfigError(f"{pre}{what}: no {noun} reads it: {why}")
    if not readers or any(r not in MOVE_ONLY for r in kinds):
        return
    if kinds == {"optimum"} and (idle := sorted(k for k in given if k in ("move.split", "move.shape", "move.plan"))):
        k = idle[0]  # the optimum chooses the split and shape itself; no loop tracks a plan
        what = _name(k, display) + ("" if given[k] is None else f" = {given[k]!r}")
        why = ("no loop tracks a plan (a tracking " + noun + " would read it)" if k == "move.plan" else
               "the optimum chooses the split and shape itself (peaks.* would read it)")
        raise ConfigError(f"{pre}{what}: no {noun} reads it: {why}")
    if idle := sorted(k for k in given if not k.startswith("move.")):
        k = idle[0]
        what = _name(k, display) + ("" if given[k] is None else f" = {given[k]!r}")
        names, many = " and ".join(map(repr, readers)), len(readers) > 1
        raise ConfigError(f"{pre}{what}: no {noun} reads it: the {noun}{'s' * many} "
                          f"{names} read{'s' * (not many)} only the move.* fields (a tracking or montecarlo "
                          f"{noun} runs the closed loop)")


def check_envelope(specs: Specs, source: str = "", display: Callable[[str], str] | None = None) -> None:
    """The move inside the tested validity envelope (:func:`jaxtraj.profile.outside_envelope`)."""
    from jaxtraj import profile as _profile

    m = specs.move
    if _profile.outside_envelope(m.duration, m.distance):
        n = lambda d: _name(d, display)  # noqa: E731
        raise ConfigError(f"{source + ': ' if source else ''}{n('move.duration')} = {m.duration:g}, "
                          f"{n('move.distance')} = {m.distance:g}: outside the validity envelope; must be "
                          + _profile.envelope_text((n("move.duration"), n("move.distance"))))


RANGE_PATHS = ("measurement", "ekf", "ekf_model")
#: the fewest samples per move a loop may take (loop.dt <= move.duration / MIN_SAMPLES)
MIN_SAMPLES = 20
#: the most steps one closed-loop run can count (int32 step indices); how many fit in
#: memory is the memory budget's question (jaxtraj.memory), asked before compiling
MAX_STEPS = 2**31 - 1


def check(specs: Specs, source: str = "", display: Callable[[str], str] | None = None, rows: dict | None = None,
          paths: tuple = (), row_name: str = "the row of the axes", precision: str = "float64",
          optimum: bool = False, row_display: Callable[[str], str] | None = None) -> None:
    """Checks across fields, on the host (each field's own range is checked
    by :func:`parse`). Raises :class:`ConfigError`.

    Args:
      specs: the base point.
      rows: optional ``{dotted float field: array}``: the checks run on every
        row (vectorised), the other fields at the base point; a failing row is
        named by its values.
      paths: feedback paths run besides ``sensor.feedback`` (a Monte Carlo
        output), whose sensor and filter must be valid too.
      row_name: what a row is, in a message (a sensitivity's rows are its points).
      row_display: how a message names a row's columns (default: the dotted field, as a sweep's axes
        are named; a kind whose file names them otherwise gives its keys, as ``display`` does).
      precision: the study's (``"float32"`` raises the shortest ramp to float32's 3 eps).
      optimum: an optimum is computed (an ``optimum`` output or metric; ``move.plan =
        'optimum'`` implies it), so a zero move is refused: every split gives it a peak of 0.
    """
    pre = f"{source}: " if source else ""
    n = lambda d: _name(d, display)  # noqa: E731
    # a feedback path as the user wrote it: the flag's ekf-model, the study file's ekf_model
    fb = lambda v: repr(v.replace("_", "-") if display is flag_name else v)  # noqa: E731
    rows = {k: np.asarray(v, dtype=float) for k, v in (rows or {}).items() if k in FIELDS}
    m, c, s = specs.move, specs.controller, specs.sensor

    def col(dotted):
        return rows[dotted] if dotted in rows else np.asarray(float(get(specs, dotted)))

    def fail(msg):
        raise ConfigError(pre + msg)

    failing = {}  # the axes' values at the row bad_row found, for where()

    def bad_row(mask, *names):
        """The values of ``names`` at the first row where ``mask``, or None."""
        mask = np.asarray(mask)
        if not mask.any():
            return None
        i = int(np.argmax(mask.reshape(-1))) if mask.ndim else 0
        failing.clear()  # a scalar mask (base-point fields only) fails on every row: no row to name
        failing.update({k: float(np.broadcast_to(v, mask.shape).reshape(-1)[i]) for k, v in rows.items()}
                       if mask.ndim else {})
        return [float(np.broadcast_to(col(k), mask.shape).reshape(-1)[i]) if mask.ndim else float(col(k))
                for k in names]

    def where():
        # the row by the axes' values, so that a message naming a fixed field (loop.dt) says which row fails
        if not failing:
            return ""
        return f" (in {row_name} with " + ", ".join(f"{(row_display or str)(k)} = {v:g}"
                                                    for k, v in failing.items()) + ")"

    from jaxtraj import profile as _profile  # the envelope is the kernel's (numpy and jax only)

    # the move first: a duration outside the envelope is the move's fault, not the (default) sample time's
    if (v := bad_row(_profile.outside_envelope(col("move.duration"), col("move.distance")), "move.duration",
                     "move.distance")) is not None:
        fail(f"{n('move.duration')} = {v[0]:g}, {n('move.distance')} = {v[1]:g}: outside the validity envelope; "
             f"must be {_profile.envelope_text((n('move.duration'), n('move.distance')))}{where()}")
    if (v := bad_row(~(col("loop.dt") < col("move.duration")), "loop.dt", "move.duration")) is not None:
        fail(f"{n('loop.dt')} = {v[0]:g}: must be below {n('move.duration')} ({v[1]:g} s){where()}")
    if (optimum or m.plan == "optimum") and (v := bad_row(col("move.distance") == 0, "move.distance")) is not None:
        # as optimize refuses it: the search would return whichever split it met first, called ok
        fail(f"{n('move.distance')} = 0: a zero move has no optimum (every split gives it a peak of 0)"
             + (f"; track it with {n('move.plan')} = 'split'" if m.plan == "optimum" else "") + where())
    working = np.float32 if precision == "float32" else np.float64
    if m.plan == "split" and m.family in ("three-stage", "trapezoid") and \
            (v := bad_row(col("move.split") < _profile.min_ramp(working), "move.split")) is not None:
        fail(f"{n('move.split')} = {v[0]!r}: {_profile.short_ramp_text(v[0], working)}{where()}")
    if (v := bad_row(col("move.duration") / col("loop.dt") < MIN_SAMPLES, "loop.dt", "move.duration")) is not None:
        fail(f"{n('loop.dt')} = {v[0]:g}: only {v[1] / v[0]:.3g} samples per move of {v[1]:g} s; at least "
             f"{MIN_SAMPLES} are needed (a coarser loop is not a discretisation of this move){where()}")
    if (v := bad_row((col("move.duration") + col("loop.settle")) / col("loop.dt") > MAX_STEPS, "loop.dt",
                     "move.duration", "loop.settle")) is not None:
        fail(f"{n('loop.dt')} = {v[0]:g}: {(v[1] + v[2]) / v[0]:.3g} steps for {n('move.duration')} + "
             f"{n('loop.settle')} = {v[1] + v[2]:g} s; a run counts at most 2**31 - 1 steps{where()}")
    if m.plan not in PLANS and not m.plan.endswith(".json"):
        fail(f"{n('move.plan')} = {m.plan!r}: must be one of 'split', 'optimum' or the path of an "
             "'optimize --json' file (*.json)")
    if m.family != "three-stage" and m.plan != "split":
        fail(f"{n('move.plan')} = {m.plan!r}: only the three-stage family has an optimum or a plan file "
             f"({n('move.family')} = {m.family!r})")
    if (v := bad_row((col("plant.inductance") > 0) & (col("plant.mode_freq") > 0), "plant.mode_freq",
                     "plant.inductance")) is not None:
        fail(f"{n('plant.mode_freq')} = {v[0]:g}: the flexible mode is modelled on the first-order servo; "
             f"set {n('plant.inductance')} (= {v[1]:g}) to 0{where()}")
    if c.antiwindup != "none" and (v := bad_row(col("controller.u_limit") == 0, "controller.u_limit")) is not None:
        fail(f"{n('controller.antiwindup')} = {c.antiwindup!r}: needs a voltage limit ({n('controller.u_limit')} > 0)"
             + where())
    horizon = col("move.duration") + col("loop.settle")
    # the loop's samples are t_k = k dt, k < ceil(horizon / dt) (build.n_steps): a step after the last one
    # has no effect (2.5 s, the horizon itself, had been accepted and ignored)
    last = (np.ceil(horizon / col("loop.dt")) - 1) * col("loop.dt")
    if (v := bad_row(col("loop.load_step_time") > last, "loop.load_step_time", "move.duration", "loop.settle",
                     "loop.dt")) is not None:
        fail(f"{n('loop.load_step_time')} = {v[0]:g}: after the last sample, at "
             f"{(math.ceil((v[1] + v[2]) / v[3]) - 1) * v[3]:.10g} s ({n('move.duration')} + {n('loop.settle')} = "
             f"{v[1] + v[2]:g} s in steps of {n('loop.dt')} = {v[3]:g} s): the step would have no effect{where()}")
    used = set(paths) | {s.feedback}
    ranged = sorted(used & set(RANGE_PATHS))
    if ranged:
        why = (f"{n('sensor.feedback')} = {fb(s.feedback)}" if s.feedback in RANGE_PATHS
               else f"the paths {', '.join(ranged)}")
        if bad_row(col("sensor.y") == 0, "sensor.y") is not None:
            fail(f"{n('sensor.y')} = 0: the sensor must be off the axis (range and azimuth are singular on it), "
                 f"with {why}{where()}")
        if "ekf_model" in used and (v := bad_row((col("plant.inductance") > 0) | (col("plant.mode_freq") > 0),
                                                 "plant.inductance", "plant.mode_freq")) is not None:
            fail(f"{n('sensor.feedback') if s.feedback == 'ekf_model' else 'paths'} = "
                 f"{fb('ekf_model') if s.feedback == 'ekf_model' else repr('ekf_model')}: the model-based "
                 f"filter predicts the two-state servo; set {n('plant.inductance')} (= {v[0]:g}) and "
                 f"{n('plant.mode_freq')} (= {v[1]:g}) to 0{where()}")
        if used & {"ekf", "ekf_model"}:
            P0 = np.asarray(specs.filter.p0, dtype=float)
            if P0.shape != (2, 2):
                fail(f"{n('filter.p0')}: must be 2 x 2 (position, velocity), got {P0.shape}")
            if not np.allclose(P0, P0.T, rtol=0, atol=1e-12 * max(1.0, float(np.abs(P0).max()))):
                fail(f"{n('filter.p0')} = {P0.tolist()}: must be symmetric")
            if np.linalg.eigvalsh(0.5 * (P0 + P0.T)).min() <= 0:
                fail(f"{n('filter.p0')} = {P0.tolist()}: must be positive definite")
    sd = specs.seeds
    # only a Monte Carlo path runs seeds.count seeds; a single run uses seeds.first alone (simulate, tune)
    if paths and sd.first + sd.count > 2**31:
        fail(f"{n('seeds.count')} = {sd.count}: {n('seeds.first')} + {n('seeds.count')} must be <= 2**31")
    if m.plan.endswith(".json"):
        plan = read_plan(m.plan, source, n("move.plan"))
        for k in ("duration", "distance"):
            here = col(f"move.{k}")
            if (v := bad_row(~np.isclose(here, plan[k], rtol=1e-9, atol=0), f"move.{k}")) is not None:
                fail(f"{n('move.plan')} = {m.plan!r}: its move has {k} {plan[k]:g}, this one "
                     f"{n('move.' + k)} = {v[0]:g}; a plan is the optimum of one move: give "
                     f"{n('move.' + k)} = {plan[k]:g} too (the move is not read from the plan), or use "
                     f"{n('move.plan')} = 'optimum' to track each move's own{where()}")
        if m.family in ("three-stage", "trapezoid") and plan["split"] < _profile.min_ramp(working):
            # as a split given in the file is refused (the plan's had run, every row flagged and NaN)
            fail(f"{n('move.plan')} = {m.plan!r}: its split {plan['split']!r}: "
                 f"{_profile.short_ramp_text(plan['split'], working)}")


def read_plan(path: str, source: str = "", name: str = "move.plan") -> dict:
    """The split and shape of an ``optimize --json`` file (checked)."""
    import json

    pre = f"{source}: " if source else ""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        # a relative path is taken from the working directory, not from the study file's folder: say where
        where = "" if Path(path).is_absolute() else f" ({Path(path).resolve()}: a relative path is taken from the " \
            "working directory)"
        raise ConfigError(f"{pre}{name} = {path!r}: no such file{where}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{pre}{name} = {path!r}: not a readable JSON file ({exc})") from None
    if not isinstance(data, dict) or not all(k in data for k in ("split", "shape", "duration", "distance")):
        raise ConfigError(f"{pre}{name} = {path!r}: must be the output of 'jaxtraj optimize --json' "
                          "(with split, shape, duration and distance)")
    if "family" in data:  # profile --json's: a profile of a given split and shape, not an optimum
        raise ConfigError(f"{pre}{name} = {path!r}: holds a 'jaxtraj profile --json' output (its family key), not "
                          "an optimum; a plan file is the output of 'jaxtraj optimize --json' (to track a given split "
                          "and shape, give them as the split and shape instead)")
    for k in ("split", "shape", "duration", "distance"):
        v = data[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{pre}{name} = {path!r}: its {k} = {v!r} is not a finite number")
    if not 0 < data["split"] <= 0.5 or not 0 < data["shape"] <= 1:
        raise ConfigError(f"{pre}{name} = {path!r}: its split {data['split']!r} / shape {data['shape']!r} are "
                          "outside (0, 0.5] / (0, 1]")
    if data.get("status", "ok") != "ok":
        raise ConfigError(f"{pre}{name} = {path!r}: the optimum it holds has status {data['status']!r}, not 'ok'")
    if data.get("form", "symmetric") != "symmetric":
        # the tracked plan is the symmetric move of a split and shape; a knots-form optimum's split and
        # shape describe its first stage only, so tracking them would track another move
        kn = data.get("knots")
        T, D = data["duration"], data["distance"]
        try:
            t1, p1, t2, p2 = (float(kn[k]) for k in ("t1", "p1", "t2", "p2"))
            mirrored = knots_mirrored(t1, p1, t2, p2, T, D)
        except (TypeError, KeyError, ValueError):
            t1 = t2 = float("nan")
            mirrored = False
        if not mirrored:
            raise ConfigError(f"{pre}{name} = {path!r}: holds a {data['form']!r}-form optimum whose stages are not "
                              f"mirror images (knots t1 = {t1:g}, t2 = {t2:g} of duration {T:g}); a tracked plan is "
                              "the symmetric move of a split and shape: optimise with --form symmetric")
    return data


def knots_mirrored(t1: float, p1: float, t2: float, p2: float, duration: float, distance: float) -> bool:
    """Whether a three-stage move's knots are mirror images (t2 = T - t1, p2 = D - p1,
    to 1e-9): the symmetric move of a split and shape, which those two describe."""
    T, D = duration, distance
    return math.isclose(t2, T - t1, rel_tol=1e-9, abs_tol=1e-12 * T) and \
        math.isclose(p2, D - p1, rel_tol=1e-9, abs_tol=1e-12 * abs(D))


def describe(groups=None) -> list[dict]:
    """One record per field: name, type, unit, allowed, default, doc, flag."""
    out = []
    for dotted, f in FIELDS.items():
        if groups is not None and dotted.split(".")[0] not in groups:
            continue
        out.append({"field": dotted, "type": f.kind, "unit": f.unit, "allowed": f.allowed(),
                    "default": f.default, "doc": f.doc, "flag": flag_name(dotted)})
    return out
