"""The shape of a study kind, shared by the runner and the studies."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from jaxtraj import config as _config
from jaxtraj import paper_values as _paper
from jaxtraj.config import axis_values

__all__ = ["Study", "StudyOutput", "register", "REGISTRY", "common_schema", "plans_schema", "check_plans", "check_envelope",
           "chunks_read_back", "rate_text", "plan_label", "splits_repeat", "each_value"]


@dataclass
class StudyOutput:
    """What a study hands back: tables (name -> (DataFrame, notes) or
    (DataFrame, notes, {column: unit})), figures (file stem -> Figure),
    timings in seconds and lines for the console."""

    tables: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    summary: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Study:
    """A study kind.

    Attributes:
      name: the ``study = ...`` value of its files.
      description: one line for ``jaxtraj list`` and ``--describe``.
      schema: key -> :class:`jaxtraj.config.Field` (nested dicts for tables),
        validated by :func:`jaxtraj.config.load` unless ``parse`` is given.
      run: ``run(cfg, progress) -> StudyOutput``.
      check: optional checks across keys, ``check(cfg, source)``, raising
        :class:`jaxtraj.config.ConfigError`.
      parse: optional ``parse(raw, source, quick) -> cfg`` replacing the
        schema validation (the spec-based kinds validate through
        :mod:`jaxtraj.specs`).
      describe: optional ``describe() -> lines`` for ``study --describe``.
    """

    name: str
    description: str
    schema: dict
    run: Callable[[dict, bool], StudyOutput]
    check: Callable[[dict, str], None] | None = None
    parse: Callable[[dict, str, bool], dict] | None = None
    describe: Callable[[], list] | None = None


#: the registered study kinds by name (see :func:`register`)
REGISTRY: dict[str, Study] = {}


def register(study=None, /, **fields):
    """Register a study kind, so that study files naming it run.

    Either with a :class:`Study`, ``register(Study(name, description, schema,
    run))``, or as a decorator of the kind's ``run`` function::

        from jaxtraj.study import StudyOutput, register

        @register(name="mine", description="what it does", schema={...})
        def run(cfg, progress):
            ...
            return StudyOutput(tables={"mine": (df, ["notes"])})

    A user's package registers its kinds at import time, or by an entry point
    in the group ``jaxtraj.studies`` whose object is a :class:`Study` (loaded
    when jaxtraj looks a kind up). Registering a name twice replaces the
    first (a user's kind may override a built-in one on purpose).
    """
    if study is None:
        def decorate(run):
            register(Study(run=run, **fields))
            return run

        return decorate
    if not isinstance(study, Study):
        raise TypeError(f"register: expected a jaxtraj.study.Study, got {type(study).__name__}")
    REGISTRY[study.name] = study
    return study


def common_schema(name: str) -> dict:
    """Keys every study file has."""
    F = _config.Field
    return {
        "study": F("str", choices=(name,), doc="study kind"),
        "title": F("str", default=name, doc="title for tables and figures"),
        "description": F("str", default="", doc="free text"),
        "precision": F("str", default="float64", choices=("float64", "float32")),
    }


def plans_schema(pid_forms: tuple) -> dict:
    """``[move]`` (the paper's move and the plans tracked, as split ratios and
    ramp shapes of equal length) and the loop timing keys of ``[loop]``,
    shared by the tracking studies."""
    F = _config.Field
    return {
        "move": {
            "duration": F("float", _paper.DURATION, lo=0.0, lo_open=True),
            "distance": F("float", _paper.DISTANCE),
            "splits": F("axis", lo=0.0, hi=0.5, lo_open=True, distinct=False,
                        doc="split ratio of each plan (a plan is a distinct (split, shape) pair)"),
            "shapes": F("axis", lo=0.0, hi=1.0, lo_open=True, distinct=False,
                        doc="ramp shape of each plan (same length)"),
        },
        "loop": {
            "dt": F("float", 1e-3, lo=0.0, lo_open=True),
            "settle": F("float", 0.5, lo=0.0, doc="time simulated after the move [s]"),
            "form": F("str", "incremental", choices=pid_forms),
        },
    }


def check_plans(cfg: dict, source: str) -> None:
    """Checks across the keys of :func:`plans_schema`."""
    if len(cfg["move"]["splits"]) != len(cfg["move"]["shapes"]):
        raise _config.ConfigError(f"{source}: move.shapes: must have as many values as move.splits "
                                  f"({len(cfg['move']['shapes'])} vs {len(cfg['move']['splits'])})")
    pairs = list(zip(axis_values(cfg["move"]["splits"]).tolist(), axis_values(cfg["move"]["shapes"]).tolist()))
    if dup := next((p for i, p in enumerate(pairs) if p in pairs[:i]), None):
        # two ramp shapes at one split are two plans; one pair twice is the same plan twice
        raise _config.ConfigError(f"{source}: move.splits, move.shapes: the plan (split {dup[0]:g}, shape "
                                  f"{dup[1]:g}) is repeated: each plan must be a distinct (split, shape) pair")
    check_envelope(cfg["move"]["duration"], cfg["move"]["distance"], source, ("move.duration", "move.distance"))
    if not cfg["loop"]["dt"] < cfg["move"]["duration"]:
        raise _config.ConfigError(f"{source}: loop.dt = {cfg['loop']['dt']!r}: must be below move.duration")


def plan_label(cfg: dict, split: float, shape: float) -> str:
    """How a plan of :func:`plans_schema` is named in figures and summaries: ``w = 0.21``, with its shape
    where a split is repeated among the plans (``w = 0.21, shape 0.6``)."""
    return f"w = {split:g}" + (f", shape {shape:g}" if splits_repeat(cfg) else "")


def splits_repeat(cfg: dict) -> bool:
    """Whether a split is repeated among the plans of :func:`plans_schema` (two shapes at one split)."""
    splits = axis_values(cfg["move"]["splits"])
    return len(set(splits.tolist())) < len(splits)


def check_envelope(duration, distance, source: str, names: tuple) -> None:
    """A study's move inside the validity envelope (:func:`jaxtraj.profile.check_move`)."""
    from jaxtraj import profile

    try:
        profile.check_move(duration, distance, names)
    except ValueError as exc:
        raise _config.ConfigError(f"{source}: {exc}") from None


def chunks_read_back() -> int:
    """How many chunks the run in progress has read back from the parts of
    the run it resumes (0 outside a resumable run)."""
    from jaxtraj import parts as _parts

    store = _parts.active()
    return 0 if store is None else store.reused


def rate_text(steps: float, res, read_back: int) -> str:
    """``"N closed-loop steps in S s (R steps/s), compile C s"`` for a study's
    notes and summary, from a batch result ``res`` (``run_s``, ``compile_s``,
    ``n_chunks``). A resumed run that read ``read_back`` of its chunks back
    ran only the rest in its seconds: it gives those and no rate (a rate of
    every step over them had read 2.5x too fast)."""
    if read_back:
        return (f"{steps:.3g} closed-loop steps, resumed: {read_back} of the {res.n_chunks} chunks read back from "
                f"the interrupted run, the rest run in {res.run_s:.2f} s (no rate: the seconds are of a share), "
                f"compile {res.compile_s:.2f} s")
    return (f"{steps:.3g} closed-loop steps in {res.run_s:.2f} s ({steps / res.run_s:.3g} steps/s), "
            f"compile {res.compile_s:.2f} s")


def each_value(cols: dict) -> dict:
    """Rows for :func:`jaxtraj.specs.check` that hold every value of each
    column (columns of equal length stay paired, as a plan's split and
    shape), each padded with its first value: the checks across fields read
    at most one grid column beside the move's, so every value is checked
    without the grid's full product."""
    n = max(len(v) for v in cols.values())
    return {k: np.concatenate([np.asarray(v, float), np.full(n - len(v), float(v[0]))]) for k, v in cols.items()}
