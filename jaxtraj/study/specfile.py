"""What the spec-based study kinds (``sweep``, ``sensitivity``) share: the
base point ``[at]`` and the axes of a study file, validated through
:mod:`jaxtraj.specs`, and the ``[quick]`` overrides.

A study file of these kinds::

    study = "sweep"
    title = "..."
    [at]                      # the base point: any spec field (defaults elsewhere)
    "controller.kp" = 80.0    # dotted, or as a table [at.controller]
    [axes]                    # sweep: dotted spec fields, each a list or {start, stop, num, log}
    "move.distance" = { start = 50.0, stop = 300.0, num = 20 }
    [quick]                   # overrides for --quick (an axis given here replaces the file's; none new)
    axes = { "move.distance" = [50.0, 300.0] }
"""

from __future__ import annotations

from jaxtraj import config as _config
from jaxtraj import feedback as FB
from jaxtraj import profile as P
from jaxtraj import specs as S
from jaxtraj.config import ConfigError, Field

__all__ = ["split_quick", "flat_axes", "parse_at", "parse_axes", "axis_arrays", "check_keys", "specs_of"]


def check_keys(raw: dict, allowed: dict, source: str, prefix: str = "") -> None:
    """Unknown keys name the nearest valid one."""
    for k in raw:
        if k not in allowed:
            if not allowed:
                raise ConfigError(f"{source}: unknown key '{prefix}{k}': {prefix.rstrip('.') or 'this table'} "
                                  "takes no keys (give it as = {} or true)")
            hint = _config.did_you_mean(k, allowed, 0.5, lambda a: prefix + a)
            raise ConfigError(f"{source}: unknown key '{prefix}{k}'{hint}; valid keys: "
                              + ", ".join(prefix + a for a in allowed))


def flat_axes(raw_axes, source: str, where: str):
    """An axes table with its group tables read as dotted fields: an unquoted
    dotted key (``move.distance = [...]``) or an ``[axes.move]`` section is
    TOML's nested table, which [at] reads as the field (it had been refused
    as "unknown spec field 'move'"). A field given both ways is refused: TOML
    keeps both keys, and one would be dropped. Anything not a table is
    returned as it is, for the caller's message."""
    if not isinstance(raw_axes, dict):
        return raw_axes
    flat = {}
    for name, val in raw_axes.items():
        items = ({f"{name}.{k}": v for k, v in val.items()} if name in S.GROUPS and isinstance(val, dict)
                 else {name: val})
        for k, v in items.items():
            if k in flat:
                raise ConfigError(f"{source}: {where}: '{k}' is given twice (quoted, and as a key of a "
                                  f"[{where}.{k.split('.')[0]}] table or an unquoted dotted key); give it once")
            flat[k] = v
    return flat


def split_quick(raw: dict, source: str, quick: bool, allowed: dict | None = None) -> dict:
    """``raw`` with its ``[quick]`` table applied when ``quick`` (tables merge
    key by key; an axis given in ``quick.axes`` replaces the file's).
    ``allowed``: the kind's top-level keys, which ``[quick]`` may set (default:
    the file's own and a sweep's)."""
    raw = dict(raw)
    q = raw.pop("quick", {})
    if not isinstance(q, dict):
        raise ConfigError(f"{source}: quick = {q!r}: must be a table of overrides")
    # axes by their dotted fields in both, so that [quick.axes.move] replaces one axis, not the file's group
    if "axes" in raw:
        raw["axes"] = flat_axes(raw["axes"], source, "axes")
    if "axes" in q:
        q = {**q, "axes": flat_axes(q["axes"], source, "quick.axes")}
    # the base point and a sensitivity's ranges too: a field is one key whichever way each table writes it, so
    # that quick's value replaces the file's (written "seeds.count" in one and [.seeds] in the other, both had
    # been kept, and refused as given twice), and replaces that field alone (a [quick.at.seeds] table had
    # replaced the file's whole seeds group)
    for key in ("at", "range"):
        if key in raw:
            raw[key] = flat_axes(raw[key], source, key)
        if key in q:
            q = {**q, key: flat_axes(q[key], source, f"quick.{key}")}
    # a key of the kind's, named as quick's (a sensitivity's quick.chunk had been "unknown key 'chunk'")
    keys = ({k: None for k in allowed} if allowed is not None else
            {k: None for k in raw} | {"at": None, "axes": None, "outputs": None, "chunk": None, "zip": None})
    check_keys(q, {k: None for k in keys if k not in ("study", "quick")}, source, "quick.")
    # the quick form is the same study made smaller: an axis, output, parameter or metric the full form
    # lacks would make --quick check another study (its tables with columns the full run never writes)
    for k in ("axes", "outputs", "wrt", "metrics"):
        full, small = raw.get(k), q.get(k)
        if isinstance(full, (dict, list)) and isinstance(small, (dict, list)):
            extra = [x for x in small if isinstance(x, str) and x not in full]
            if extra:
                raise ConfigError(f"{source}: quick.{k}: {', '.join(map(repr, extra))} not in the file's {k} "
                                  f"({', '.join(map(str, full))}); the quick form may shrink the study, not add to it")
    if not quick:
        return raw

    def merge(a, b, depth):
        if isinstance(a, dict) and isinstance(b, dict) and depth < 2:
            out = dict(a)
            for k, v in b.items():
                out[k] = merge(a.get(k), v, depth + 1) if k in a else v
            return out
        return b

    out = dict(raw)
    for k, v in q.items():
        out[k] = merge(raw.get(k), v, 0 if k != "axes" else 1) if k in raw else v
    return out


def parse_at(raw_at, source: str, checks: bool = True) -> S.Specs:
    """The base point: spec fields named ``at.group.name`` in messages.
    ``checks=False`` leaves the checks across fields to the caller, who runs
    them on every row (a sweep's axes replace base values: an axis of
    ``controller.u_limit`` beside ``antiwindup = 'clamp'`` is valid though the
    base point's limit is 0)."""
    if not isinstance(raw_at, dict):
        raise ConfigError(f"{source}: at = {raw_at!r}: must be a table of spec fields")
    return S.parse(raw_at, source, display=lambda d: f"at.{d}", checks=checks)


def specs_of(cfg: dict) -> S.Specs:
    """The (already validated) base point of a resolved config."""
    return S.parse(cfg["at"], checks=False)


def parse_axes(raw_axes, source: str) -> dict:
    """``{dotted: Axis}``, each a float spec field, values in its range."""
    if not isinstance(raw_axes, dict) or not raw_axes:
        what = "[axes] is missing" if raw_axes is None else f"axes = {raw_axes!r}"  # it had said "axes = None"
        raise ConfigError(f"{source}: {what}: must be a non-empty table of spec fields, "
                          "e.g. \"move.distance\" = { start = 50.0, stop = 300.0, num = 20 }")
    out = {}
    for name, val in flat_axes(raw_axes, source, "axes").items():
        f = S.field(name, f"{source}: axes")
        if name not in S.SWEEPABLE:
            raise ConfigError(f"{source}: axes.{name}: {S.article(f.kind)} {f.kind} field is a static choice, "
                              "not an axis; "
                              "run one study per value (axes take float fields: "
                              f"{', '.join(S.SWEEPABLE[:6])}, ...)")
        spec = Field("axis", lo=f.lo, hi=f.hi, lo_open=f.lo_open, hi_open=f.hi_open)
        out[name] = _config._check_axis(source, f"axes.{name}", val, spec)
    return out


def axis_arrays(axes: dict) -> dict:
    return {k: _config.axis_values(a) for k, a in axes.items()}


def parse_zip(raw_zip, axes: dict, source: str) -> list[list[str]]:
    """Groups of axes that move together (equal lengths, each axis in at most one group)."""
    if raw_zip is None:
        return []
    if not isinstance(raw_zip, list) or not all(isinstance(g, list) and len(g) >= 2 for g in raw_zip):
        raise ConfigError(f"{source}: zip = {raw_zip!r}: must be a list of groups of at least two axis names, "
                          "e.g. zip = [[\"controller.kp\", \"controller.ki\"]]")
    used: set = set()
    for i, g in enumerate(raw_zip):
        for name in g:
            if name not in axes:
                raise ConfigError(f"{source}: zip[{i}]: {name!r} is not one of the axes ({', '.join(axes)})")
            if name in used:  # twice in one group, or in two groups
                where = "twice in this group" if list(g).count(name) > 1 else "in two groups"
                raise ConfigError(f"{source}: zip[{i}]: {name!r} is {where}")
            used.add(name)
        lens = {name: len(axes[name]) for name in g}
        if len(set(lens.values())) != 1:
            raise ConfigError(f"{source}: zip[{i}]: zipped axes need equal lengths, got "
                              + ", ".join(f"{k} {v}" for k, v in lens.items()))
    return [list(g) for g in raw_zip]


def n_rows(axes: dict, zipped: list) -> int:
    n = 1
    seen: set = set()
    for name, a in axes.items():
        if name in seen:
            continue
        grp = next((g for g in zipped if name in g), [name])
        seen.update(grp)
        n *= len(a)
    return n


def plain_axes(axes: dict) -> dict:
    return {k: a.to_dict() for k, a in axes.items()}


def axes_from_plain(plain: dict) -> dict:
    return {k: _config.Axis(**({"values": tuple(v["values"])} if "values" in v else v)) for k, v in plain.items()}


def undefined(metric: str, base: S.Specs, varied=()) -> str | None:
    """Why ``metric`` (a column or metric name: ``peaks.X``, ``tracking.X``,
    ``montecarlo.PATH.X[.stat]``, ``montecarlo.A-B.X.stat``) has no value at
    any point of a study at ``base``, or None: a peak the family does not have,
    an estimation metric its path does not compute, a residual vibration
    without an arm mode (unless ``plant.mode_freq`` is among ``varied``)."""
    parts = metric.split(".")
    if parts[0] == "peaks" and len(parts) > 1 and parts[1] in P.UNDEFINED_PEAKS[base.move.family]:
        why = "no cruise" if parts[1] == "cruise_velocity" else "its acceleration jumps: an impulsive jerk"
        return f"the {base.move.family} family has no {parts[1]} ({why})"
    if parts[0] == "montecarlo" and len(parts) > 2:
        paths, name = parts[1].split("-"), parts[2]
    elif parts[0] == "tracking" and len(parts) > 1:
        paths, name = [base.sensor.feedback], parts[1]
    else:
        return None
    for path in paths:
        if path in FB.DEFINED_METRICS and name in FB.ESTIMATION_METRICS and name not in FB.DEFINED_METRICS[path]:
            own = ", ".join(FB.DEFINED_METRICS[path]) or "none"
            return f"the {path!r} path does not estimate {name} (its estimation metrics: {own})"
    if name == "residual_vibration" and base.plant.mode_freq == 0 and "plant.mode_freq" not in varied:
        return "there is no arm mode (plant.mode_freq = 0) to vibrate"
    return None
