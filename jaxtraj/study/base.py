"""The shape of a study kind, shared by the runner and the studies."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from jaxtraj import config as _config

__all__ = ["Study", "StudyOutput", "common_schema", "plans_schema", "check_plans"]


@dataclass
class StudyOutput:
    """What a study hands back: tables (name -> (DataFrame, notes)), figures
    (file stem -> Figure), timings in seconds and lines for the console."""

    tables: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    summary: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Study:
    name: str
    description: str
    schema: dict
    run: Callable[[dict, bool], StudyOutput]
    #: optional checks across keys, ``check(cfg, source)``, raising ConfigError
    check: Callable[[dict, str], None] | None = None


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
            "duration": F("float", 2.0, lo=0.0, lo_open=True),
            "distance": F("float", 120.0),
            "splits": F("axis", lo=0.0, hi=0.5, lo_open=True, doc="split ratio of each plan"),
            "shapes": F("axis", lo=0.0, hi=1.0, lo_open=True, doc="ramp shape of each plan (same length)"),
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
    if not cfg["loop"]["dt"] < cfg["move"]["duration"]:
        raise _config.ConfigError(f"{source}: loop.dt = {cfg['loop']['dt']!r}: must be below move.duration")
