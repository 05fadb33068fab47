"""The shape of a study kind, shared by the runner and the studies."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from jaxtraj import config as _config

__all__ = ["Study", "StudyOutput", "common_schema"]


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
