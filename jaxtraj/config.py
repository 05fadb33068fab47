"""Study files: strict TOML validation before anything compiles.

A study file (``studies/<name>.toml``) names the study kind (``study = ...``),
its precision and its parameters. Each study kind declares a schema of
:class:`Field` entries (nested dicts for TOML tables); :func:`validate` checks a
parsed file against it and returns the resolved configuration with defaults
filled in. Every error is a :class:`ConfigError` (a ``ValueError``) naming the
file, the dotted key, the value and what is allowed; an unknown key names the
nearest valid one.

A ``[quick]`` table holds overrides for ``--quick`` runs (smaller axes, for
CI); it is validated against the same schema.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = ["ConfigError", "Field", "Axis", "validate", "load", "axis_values", "REQUIRED"]


class ConfigError(ValueError):
    """A study file or option that fails validation."""


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED = _Required()


@dataclass(frozen=True)
class Field:
    """One configuration key.

    ``kind`` is ``"float"``, ``"int"``, ``"str"``, ``"bool"``, ``"axis"``
    (a sweep axis: ``{start, stop, num}`` for an inclusive linear grid, or
    ``{values = [...]}``; its values obey ``lo``/``hi``) or ``"str_list"``
    (a non-empty list of distinct strings from ``choices``) or ``"matrix"``
    (a square list of lists of finite numbers, e.g. a covariance).
    """

    kind: str
    default: Any = REQUIRED
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple | None = None
    doc: str = ""
    max_num: int = 2**53  # what a float counts exactly; the memory budget bounds a sweep's size
    allow_empty: bool = False  # an axis given as [] (no values)
    unit: str = ""  # e.g. "mm", "s", "V/mm"; "" for a dimensionless value
    flag: str | None = None  # the CLI flag of a spec field, where it has one
    distinct: bool = True  # axis values must be distinct (False: an element-wise list, e.g. one per plan)

    def allowed(self) -> str:
        if self.choices is not None:
            what = "a non-empty list of distinct values from " if self.kind == "str_list" else "one of "
            return what + ", ".join(repr(c) for c in self.choices)
        noun = {"float": "a finite number", "int": "an integer", "str": "a string",
                "bool": "true or false", "axis": "axis values", "str_list": "a non-empty list of distinct strings",
                "matrix": "a square matrix (list of rows) of finite numbers"}[self.kind]
        # integer bounds exactly (2147483647, not 2.14748e+09)
        num = (lambda x: str(int(x))) if self.kind == "int" else (lambda x: f"{x:g}")  # noqa: E731
        if self.lo is not None and self.hi is not None:
            left = "(" if self.lo_open else "["
            right = ")" if self.hi_open else "]"
            return f"{noun} in {left}{num(self.lo)}, {num(self.hi)}{right}"
        if self.lo is not None:
            return f"{noun} {'>' if self.lo_open else '>='} {num(self.lo)}"
        if self.hi is not None:
            return f"{noun} {'<' if self.hi_open else '<='} {num(self.hi)}"
        return noun


@dataclass(frozen=True)
class Axis:
    """A validated sweep axis: an inclusive linear grid or explicit values."""

    start: float | None = None
    stop: float | None = None
    num: int | None = None
    values: tuple[float, ...] | None = None
    log: bool = False  # geometric instead of linear spacing

    def __len__(self) -> int:
        return len(self.values) if self.values is not None else int(self.num)

    def to_dict(self) -> dict:
        if self.values is not None:
            return {"values": list(self.values)}
        return {"start": self.start, "stop": self.stop, "num": self.num, **({"log": True} if self.log else {})}


def axis_values(axis: Axis, dtype=np.float64) -> np.ndarray:
    """The axis as a 1-D NumPy array."""
    if axis.values is not None:
        return np.asarray(axis.values, dtype=dtype)
    if axis.log:
        return np.geomspace(axis.start, axis.stop, axis.num, dtype=dtype)
    return np.linspace(axis.start, axis.stop, axis.num, dtype=dtype)


def did_you_mean(name, candidates, cutoff: float = 0.6, show=None) -> str:
    """`` (did you mean 'X'?)`` for the candidate nearest ``name``, or ``''``.
    A candidate that begins with ``name`` comes first (``tracking.rms`` ->
    ``tracking.rms_error``, where a close spelling would give ``tracking.nis``),
    the shortest of them; else the closest spelling (difflib) above ``cutoff``.
    ``show`` maps the candidate to its displayed form."""
    import difflib

    name, cands = str(name), [str(c) for c in candidates]
    if not name.strip():  # nothing typed: every candidate would be as near
        return ""
    near = sorted((c for c in cands if c.startswith(name) and c != name), key=len)[:1] or \
        difflib.get_close_matches(name, cands, n=1, cutoff=cutoff)
    return f" (did you mean '{(show or str)(near[0])}'?)" if near else ""


def _in_range(f: Field, x: float) -> bool:
    if f.lo is not None and (x <= f.lo if f.lo_open else x < f.lo):
        return False
    if f.hi is not None and (x >= f.hi if f.hi_open else x > f.hi):
        return False
    return True


def _fail(source: str, key: str, value, must: str):
    raise ConfigError(f"{source + ': ' if source else ''}{key} = {_show(value, source)}: must be {must}")


def _show(value, source: str = "") -> str:
    # floats as the user typed them (nan, inf, 0.001), the rest as repr; a file's booleans as TOML
    # writes them (a study file has no `True`), the Python API's (source jaxtraj.specs.make) as Python's
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, bool) and source and not source.startswith("jaxtraj."):
        return toml_value(value)
    return repr(value)


def _number(source, key, value, f: Field, kind: str):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(source, key, value, f.allowed() if kind == f.kind else "a finite number")
    if kind == "int" and not isinstance(value, int):
        _fail(source, key, value, f.allowed())
    if not math.isfinite(value):
        _fail(source, key, value, f.allowed())
    return value


def _check_field(source: str, key: str, value, f: Field):
    if f.kind in ("float", "int"):
        x = _number(source, key, value, f, f.kind)
        if not _in_range(f, x):
            _fail(source, key, value, f.allowed())
        return float(x) if f.kind == "float" else int(x)
    if f.kind == "str":
        if not isinstance(value, str):
            _fail(source, key, value, f.allowed())
        if f.choices is not None and value not in f.choices:
            _fail(source, key, value, f.allowed())
        return value
    if f.kind == "bool":
        if not isinstance(value, bool):
            _fail(source, key, value, "true or false")
        return value
    if f.kind == "axis":
        return _check_axis(source, key, value, f)
    if f.kind == "str_list":
        if not isinstance(value, list) or not value or len(set(map(str, value))) != len(value):
            _fail(source, key, value, f.allowed())
        for i, v in enumerate(value):
            if not isinstance(v, str) or (f.choices is not None and v not in f.choices):
                _fail(source, f"{key}[{i}]", v, f.allowed())
        return tuple(value)
    if f.kind == "matrix":
        must = "a square matrix given as a list of equal-length rows of finite numbers"
        if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value) \
                or any(len(r) != len(value) for r in value):
            _fail(source, key, value, must)
        for i, r in enumerate(value):
            for j, v in enumerate(r):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    _fail(source, f"{key}[{i}][{j}]", v, "a finite number")
        return tuple(tuple(float(v) for v in r) for r in value)
    raise AssertionError(f.kind)


_AXIS_FORMS = "a list [V1, V2, ..], a table {start = .., stop = .., num = .., log = false} or {values = [..]}"


def _check_axis(source: str, key: str, value, f: Field) -> Axis:
    value_f = Field("float", lo=f.lo, hi=f.hi, lo_open=f.lo_open, hi_open=f.hi_open)
    bare = isinstance(value, list)  # `key = [..]`: its errors name the key as written, not key.values
    if bare:
        value = {"values": value}
    vname = key if bare else f"{key}.values"
    if not isinstance(value, dict):
        _fail(source, key, value, _AXIS_FORMS)
    keys = set(value)
    if "values" in keys:
        if keys != {"values"}:
            extra = sorted(keys - {"values"})[0]
            _fail(source, f"{key}.{extra}", value[extra], "absent when 'values' is given")
        vals = value["values"]
        if not isinstance(vals, list) or (not vals and not f.allow_empty):
            _fail(source, vname, vals, "a non-empty list of numbers")
        out = []
        for i, v in enumerate(vals):
            x = _number(source, f"{vname}[{i}]", v, value_f, "float")
            if not _in_range(value_f, x):
                _fail(source, f"{vname}[{i}]", v, value_f.allowed())
            out.append(float(x))
        if f.distinct and len(set(out)) != len(out):
            dup = next(x for x in out if out.count(x) > 1)
            _fail(source, vname, dup, "distinct values (this one is repeated)")
        return Axis(values=tuple(out))
    for k in sorted(keys - {"start", "stop", "num", "log"}):
        hint = did_you_mean(k, ["start", "stop", "num", "values", "log"])
        raise ConfigError(f"{source}: unknown key '{key}.{k}'{hint}; an axis is {_AXIS_FORMS}")
    for k in ("start", "stop", "num"):
        if k not in value:
            raise ConfigError(f"{source}: {key}.{k} is missing; an axis is {_AXIS_FORMS}")
    start = _number(source, f"{key}.start", value["start"], value_f, "float")
    stop = _number(source, f"{key}.stop", value["stop"], value_f, "float")
    for k, x in (("start", start), ("stop", stop)):
        if not _in_range(value_f, x):
            _fail(source, f"{key}.{k}", value[k], value_f.allowed())
    num = value["num"]
    if isinstance(num, bool) or not isinstance(num, int) or not 1 <= num <= f.max_num:
        _fail(source, f"{key}.num", num, f"an integer in [1, {f.max_num}]")
    if num > 1 and not start < stop:
        _fail(source, f"{key}.stop", stop, f"greater than {key}.start = {start!r}")
    if num == 1 and stop != start:  # linspace(start, stop, 1) is start alone: the stop would be dropped
        _fail(source, f"{key}.stop", stop, f"equal to {key}.start = {start!r} with num = 1 (one value, the start; "
              f"give values = [{start!r}], or num >= 2)")
    log = value.get("log", False)
    if not isinstance(log, bool):
        _fail(source, f"{key}.log", log, "true or false")
    if log and not start > 0:
        _fail(source, f"{key}.start", start, "> 0 for a log-spaced axis")
    return Axis(start=float(start), stop=float(stop), num=num, log=log)


def validate(raw: dict, schema: dict, source: str, prefix: str = "", partial: bool = False,
             display: Callable[[str], str] | None = None) -> dict:
    """Check ``raw`` against ``schema``; return it with defaults filled in.

    Args:
      raw: parsed TOML table.
      schema: key -> :class:`Field` or nested schema dict.
      source: the file name, used in messages.
      prefix: dotted path of ``raw`` inside the file.
      partial: accept missing required keys and fill no defaults (for the
        ``[quick]`` overrides).
      display: how a dotted key is named in messages (the CLI names its
        flags, ``--kp``, where a study file names ``controller.kp``).
    """
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: {prefix.rstrip('.') or 'file'} = {toml_value(raw)}: must be a table "
                          "({ key = value, .. })")
    out: dict = {}
    for key, value in raw.items():
        dotted = prefix + key
        if key not in schema:
            show = display or (lambda d: d)
            if not schema:
                raise ConfigError(f"{source + ': ' if source else ''}unknown key '{show(dotted)}': "
                                  f"{prefix.rstrip('.') or 'this table'} takes no keys (give it as = {{}} or true)")
            hint = did_you_mean(key, schema, 0.5, lambda k: show(prefix + k))
            valid = ", ".join(show(prefix + k) for k in schema)
            raise ConfigError(f"{source + ': ' if source else ''}unknown key '{show(dotted)}'{hint}; "
                              f"valid keys: {valid}")
        spec = schema[key]
        if isinstance(spec, dict):
            if not isinstance(value, dict):
                _fail(source, dotted, value, "a table")
            out[key] = validate(value, spec, source, dotted + ".", partial, display)
        else:
            out[key] = _check_field(source, display(dotted) if display else dotted, value, spec)
    if partial:
        return out
    for key, spec in schema.items():
        if key in out:
            continue
        if isinstance(spec, dict):
            out[key] = validate({}, spec, source, prefix + key + ".", display=display)
        elif spec.default is REQUIRED:
            raise ConfigError(f"{source}: {prefix}{key} is missing: must be {spec.allowed()}")
        else:
            out[key] = spec.default
    return out


def merge(base: dict, override: dict) -> dict:
    """``base`` with the (validated, partial) ``override`` applied."""
    out = dict(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_toml(path: Path) -> dict:
    """Parse a TOML file; a syntax error becomes a :class:`ConfigError`."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such study file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a study file") from None
    except OSError as exc:  # unreadable: permissions, a broken link, ...
        raise ConfigError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8-sig")  # a byte-order mark (Windows editors write one) is not TOML: dropped
    except UnicodeDecodeError as exc:
        at = exc.start + (3 if data.startswith(b"\xef\xbb\xbf") else 0)  # counted after the mark
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {at}); a study file is TOML text") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def load(raw: dict, schema: dict, source: str, quick: bool = False) -> dict:
    """Validate a whole study file; with ``quick`` apply its ``[quick]`` table."""
    raw = dict(raw)
    quick_raw = raw.pop("quick", {})
    cfg = validate(raw, schema, source)
    if not isinstance(quick_raw, dict):
        _fail(source, "quick", quick_raw, "a table of overrides")
    override = validate(quick_raw, schema, source, "quick.", partial=True)
    return merge(cfg, override) if quick else cfg


def toml_value(v: Any) -> str:
    """``v`` as a study file writes it (``true``, ``"ekf"``, ``[0.5, 1.0]``,
    ``{ start = 1, stop = 2, num = 3 }``), for the help that shows defaults."""
    import json

    v = to_plain(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    return repr(v)


def to_plain(cfg: Any) -> Any:
    """The configuration as JSON-ready builtins (axes as tables)."""
    if isinstance(cfg, dict):
        return {k: to_plain(v) for k, v in cfg.items()}
    if isinstance(cfg, Axis):
        return cfg.to_dict()
    if isinstance(cfg, tuple):
        return list(cfg)
    return cfg
