"""Study runner: a TOML study file -> validated config -> results folder.

``run_study("split_sweep")`` finds ``studies/split_sweep.toml`` (the working
folder's, else the one packaged with jaxtraj: :func:`find_study`), validates it
against its study kind's schema (every error before anything compiles),
checks and locks the output folder, sets the precision, runs the study with
every finished chunk written as a part file (so that ``--resume`` continues a
killed run), and writes its tables, figures and ``manifest.json`` into the
staging folder that replaces ``results/<name>/`` only when the run has
finished (:mod:`jaxtraj.results`, :mod:`jaxtraj.parts`).

A study kind is a :class:`Study`: a name, a schema and a ``run(cfg, progress)``
function returning a :class:`StudyOutput`.
"""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

import jax

from jaxtraj import catalog as _catalog
# the study files by name, found without importing JAX (for `jaxtraj list`), re-exported here
from jaxtraj.catalog import (LOCAL, PACKAGED, PACKAGED_PREFIX, StudyFile, _display_path, find_study,
                             list_studies, packaged_dir, study_files)
from jaxtraj import config as _config
from jaxtraj import distributed as _distributed
from jaxtraj import interrupts as _interrupts
from jaxtraj import memory as _memory
from jaxtraj import parts as _parts
from jaxtraj import progress as _progress
from jaxtraj import results as _results
from jaxtraj import specs as S
from jaxtraj.tables import write_table
from jaxtraj.plots import check_format as _check_format
from jaxtraj.plots import save as save_figure
from jaxtraj.study.base import REGISTRY, Study, StudyOutput, common_schema, register

__all__ = ["Study", "StudyOutput", "register", "run_study", "load_study", "check_study", "find_study", "list_studies",
           "describe", "STUDIES", "REGISTRY", "common_schema", "StudyFile", "study_files", "packaged_dir",
           "PACKAGED_PREFIX", "LOCAL", "PACKAGED"]


def _builtin() -> None:
    # importing a study module registers its kind (jaxtraj.study.base.register), named as the module
    import importlib

    for kind in _catalog.BUILTIN_KINDS:
        importlib.import_module(f"jaxtraj.study.{kind}")


def _entry_points() -> None:
    """Kinds of other packages: entry points in the group ``jaxtraj.studies``."""
    from importlib.metadata import entry_points

    for ep in entry_points(group="jaxtraj.studies"):
        try:
            obj = ep.load()
        except Exception as exc:  # a broken plug-in must not take the built-in kinds down
            raise _config.ConfigError(f"entry point {ep.name!r} ({ep.value}): could not be loaded: {exc}") from None
        if isinstance(obj, Study) and obj.name not in REGISTRY:
            register(obj)


_builtin()
STUDIES = REGISTRY  # the registered kinds by name (kept under its old name)


def _kind(name: str) -> Study | None:
    if name not in REGISTRY:
        _entry_points()
    return REGISTRY.get(name)


def _draws_seeds(cfg: dict) -> bool:
    """A sweep or sensitivity config that draws noise seeds at its base point
    (a Monte Carlo output, or a Monte Carlo metric)."""
    metrics, outputs = cfg.get("metrics"), cfg.get("outputs")  # a raw file's too: of any type, checked later
    return (isinstance(outputs, dict) and "montecarlo" in outputs) or (isinstance(metrics, list) and any(
        str(m).startswith("montecarlo.") or m == "ekf_advantage" for m in metrics))


def load_study(name_or_path: str, quick: bool = False, seeds: int | None = None) -> tuple[Study, dict, Path]:
    """Find, parse and validate a study file; nothing is compiled.

    ``seeds`` overrides ``seeds.count`` of a study that has one (the CLI's
    ``--seeds``)."""
    path = find_study(name_or_path)
    raw = _config.read_toml(path)
    kind = raw.get("study")
    study = _kind(kind) if isinstance(kind, str) else None
    if study is None:
        kinds = ", ".join(repr(s) for s in REGISTRY)
        if "study" not in raw:  # it had said "study = None"
            raise _config.ConfigError(f"{path}: study is missing: study = KIND names the file's kind, one of {kinds} "
                                      "(jaxtraj study --describe)")
        hint = _config.did_you_mean(kind, REGISTRY)
        raise _config.ConfigError(f"{path}: study = {kind!r}{hint}: must be one of {kinds}")
    if raw.get("quick") == {}:
        # as a missing one: its quick form would be the whole study (and, without --quick, a table with no effect)
        raise _config.ConfigError(f"{path}: [quick] is empty, so the quick form would be the full study; give it "
                                  "smaller values (e.g. fewer seeds, points or starts), or remove it")
    if quick and "quick" not in raw:
        # its quick form would be the whole study, maybe hours where a quick check was asked for
        raise _config.ConfigError(f"{path}: --quick: the file has no [quick] table, so its quick form is the full "
                                  "study; run it without --quick, or add a [quick] table of smaller values")
    _check_placement(raw, study.schema, str(path))
    if seeds is not None:
        raw = _with_seeds(raw, study, seeds)
    try:
        if study.parse is not None:
            cfg = study.parse(raw, str(path), quick)
        else:
            cfg = _config.load(raw, study.schema, str(path), quick=quick)
        if study.check is not None:
            set_precision(cfg["precision"])
            study.check(cfg, str(path))
    except ValueError as exc:
        if seeds is None:
            raise
        # the count in the file is --seeds's (set everywhere the file gives one): a refusal of it names the flag
        text = re.sub(r"(?<![\w.])(?:quick\.)?(?:at\.)?seeds\.count\b", "--seeds", str(exc))
        raise _config.ConfigError(text) from None
    return study, cfg, path


def _check_placement(raw: dict, schema: dict, source: str, prefix: str = "") -> None:
    """A key of the file itself written below a ``[table]`` line is refused, naming where it goes: TOML
    reads every key after that line as part of the table (``zip = [...]`` below ``[axes]`` is ``axes.zip``,
    which had been refused as "unknown spec field 'zip'"). ``[quick]`` takes the file's keys, so its own
    tables are checked the same way (``[quick.axes]``); a spec group's name (``[at.move]``) is a table of
    its own, never taken for one."""
    for table, inner in raw.items():
        if not isinstance(inner, dict):
            continue
        if table == "quick" and not prefix:
            _check_placement(inner, schema, source, "quick.")
            continue
        if table not in schema:
            continue
        own = schema[table] if isinstance(schema[table], dict) else {}
        for k in inner:
            if k in schema and k not in own and k not in S.GROUPS:
                where = "the study file, not of" if not prefix else "[quick], not of"
                above = "the first [table] line" if not prefix else f"the [{prefix}{table}] line, in [quick]"
                raise _config.ConfigError(
                    f"{source}: {prefix}{table}.{k}: {k!r} is a key of {where} [{prefix}{table}]: write it above "
                    f"{above} (TOML reads every key below [{prefix}{table}] as part of [{prefix}{table}])")


def _with_seeds(raw: dict, study: Study, seeds: int) -> dict:
    """``raw`` with ``--seeds`` as its seed count, wherever the file gives one (its ``[seeds]`` table or a
    sweep's or sensitivity's base point, and their ``[quick]`` forms), before anything is checked: every
    check of the kind runs on it, the memory budget's included, as if the file said so (the file's own
    count had been checked first, and a refusal of it named --seeds)."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds < 2**31:
        # seeds are int32; how many fit is the memory budget's question (the study's check)
        raise _config.ConfigError(f"--seeds = {seeds!r}: must be an integer in [1, 2**31)")
    raw = dict(raw)
    quick = dict(raw["quick"]) if isinstance(raw.get("quick"), dict) else None

    def set_count(table: dict, key: str) -> dict:
        table = dict(table or {})
        if key == "seeds":  # a [seeds] table
            return {**table, "count": seeds}
        table.pop("seeds.count", None)  # a base point: dotted or an [at.seeds] table, the file's own style
        if isinstance(table.get("seeds"), dict):
            table["seeds"] = {**table["seeds"], "count": seeds}
        else:
            table["seeds.count"] = seeds
        return table

    if "seeds" in study.schema:
        raw["seeds"] = set_count(raw.get("seeds"), "seeds")
        if quick is not None and isinstance(quick.get("seeds"), dict) and "count" in quick["seeds"]:
            quick["seeds"] = set_count(quick["seeds"], "seeds")
    elif "at" in study.schema and _draws_seeds(raw):
        raw["at"] = set_count(raw.get("at"), "at")
        if quick is not None and isinstance(quick.get("at"), dict) and \
                ("seeds.count" in quick["at"] or "count" in (quick["at"].get("seeds") or {})):
            quick["at"] = set_count(quick["at"], "at")
    else:
        # a tuning file counts its seeds as tune.seeds and tune.holdout, which --seeds does not set
        what = ("no Monte Carlo output or metric" if "at" in study.schema else
                "no seeds.count (its seeds are tune.seeds and tune.holdout)" if "tune" in study.schema else
                "no noise seeds")
        raise _config.ConfigError(f"--seeds = {seeds!r}: study {study.name!r} has {what}; --seeds sets the "
                                  "seed count of a study that draws them (a [seeds] table, a sweep's montecarlo "
                                  "output, a sensitivity's montecarlo.* or ekf_advantage metric)")
    if quick is not None:
        raw["quick"] = quick
    return raw


def check_study(name_or_path: str, quick: bool = False, seeds: int | None = None) -> tuple[Study, Path, bool]:
    """``jaxtraj study NAME --check``: validate the form asked for and, when
    that is the full form of a file with a ``[quick]`` table, the quick form
    too (so that a mistake there is not met only by the next ``--quick``
    run). Returns ``(study, path, quick_checked)``; nothing is compiled."""
    study, _, path = load_study(name_or_path, quick, seeds)
    if quick or "quick" not in _config.read_toml(path):
        return study, path, quick
    try:
        load_study(name_or_path, True, seeds)
    except _config.ConfigError as exc:
        # "FILE: its --quick form: what": the file first, as in every other error about it
        msg, head = str(exc), f"{path}: "
        rest = msg[len(head):] if msg.startswith(head) else msg
        raise _config.ConfigError(f"{head}its --quick form: {rest}") from None
    return study, path, True


def set_precision(precision: str) -> None:
    """Enable x64 explicitly when float64 is asked for (recorded in the manifest)."""
    if precision == "float64":
        jax.config.update("jax_enable_x64", True)


def run_study(name_or_path: str, out: Path | None = None, quick: bool = False, force: bool = False,
              progress: bool = True, seeds: int | None = None, resume: bool = False,
              memory_budget: int | None = None, command: list[str] | None = None,
              format: str = "png") -> tuple[Path, StudyOutput]:
    """Run a study and write ``results/<name>/`` (or ``out``); return the folder.

    The folder is checked, locked and staged by
    :class:`jaxtraj.results.OutputFolder`; every finished chunk of the study's
    sweeps is a part file in the staging folder (:mod:`jaxtraj.parts`), so
    that ``resume=True`` continues a run that was killed. ``memory_budget``
    (bytes) bounds each sweep (default :func:`jaxtraj.memory.default_budget`).
    Under ``jax.distributed`` every process runs this; each computes its share
    of the chunks, and process 0 writes the results and the manifest (the
    others return ``(None, output)``). ``command`` (the CLI's arguments) is
    recorded in the manifest. ``format`` is the figures' file format, one of
    :data:`jaxtraj.plots.FIGURE_FORMATS`, recorded as the manifest's
    ``figure_format`` (its ``figures`` name the files written)."""
    try:  # before anything is read or compiled
        _check_format(format)
    except ValueError as exc:
        raise _config.ConfigError(str(exc)) from None
    budget = _memory.budget() if memory_budget is None else int(memory_budget)
    # pinned for the run (the memory available moves while it runs); a refusal still names where it came from:
    # the budget in force (the CLI's --memory-budget, the default) or this call's memory_budget
    # (decided from the argument: the default budget moves with the memory free, so two reads can differ)
    source = _memory.budget_source() if memory_budget is None or _memory.pinned() == budget else \
        "set by run_study's memory_budget"
    with _memory.use(budget, source):
        return _run_study(name_or_path, out, quick, force, progress, seeds, resume, budget, command, format)


def _plan_files(plain) -> dict:
    """``{path: the split, shape, duration and distance it holds}`` of every
    plan file (``move.plan`` other than "split" or "optimum") the config names."""
    from jaxtraj import specs as S

    found = {}

    def walk(x, key=""):
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, f"{key}.{k}" if key else str(k))
        elif isinstance(x, (list, tuple)):
            for v in x:
                walk(v, key)
        elif isinstance(x, str) and (key == "plan" or key.endswith(("move.plan", "move.plan.values"))) \
                and x not in S.PLANS:
            plan = S.read_plan(x)
            found[x] = {k: plan[k] for k in ("split", "shape", "duration", "distance")}

    walk(plain)
    return dict(sorted(found.items()))


def _run_study(name_or_path, out, quick, force, progress, seeds, resume, budget, command, fmt="png"):
    study, cfg, path = load_study(name_or_path, quick, seeds)
    stem = path.stem + ("_quick" if quick else "")
    target = Path(out) if out is not None else Path("results") / stem
    plain = _config.to_plain(cfg)
    # a plan file is read when the study runs: what it holds is part of the configuration, so that a
    # rewritten plan.json is another run (refused over the old results without --force, never resumed into)
    plans = _plan_files(plain)
    fingerprint = _results.config_hash(study.name, {**plain, "plan_files": plans} if plans else plain)
    folder = _results.OutputFolder(target, fingerprint, study.name, force=force, resume=resume)
    process, count = _distributed.process_index(), _distributed.process_count()
    if process == 0:
        try:
            staging = folder.open()
        except BaseException as exc:
            _distributed.announce("open", f"error: {exc}")
            raise
    try:  # from here on the lock (process 0's) is released however the run ends, a signal's too
        if process == 0:
            _distributed.announce("open", "ok")
        else:
            state = _distributed.wait_for("open")
            if state != "ok":
                raise _results.ResultsError(
                    f"process 0 could not open --out {target}: {state.removeprefix('error: ')}")
            staging = folder.staging
        store = _parts.PartStore(staging, process, count)
        set_precision(cfg["precision"])

        t0 = time.perf_counter()
        try:
            with _parts.use(store):
                output = study.run(cfg, progress)
        except BaseException as exc:
            if process == 0 and not (folder.resumed or _kept(staging)):
                folder.discard()  # nothing finished (a refusal, an early error): nothing to resume
            _resume_hint(exc, staging)
            raise
        total = time.perf_counter() - t0
        if process != 0:
            return None, output

        try:
            with _progress.step(f"writing {len(output.tables)} tables and {len(output.figures)} figures"):
                files = []
                for name, (df, notes, *units) in output.tables.items():
                    files += write_table(staging, name, df, notes=notes, units=units[0] if units else None)
                figures = [save_figure(fig, staging / f"{stem_}.{fmt}", format=fmt)
                           for stem_, fig in output.figures.items()]
            manifest = {
                "study": study.name,
                "title": cfg["title"],
                "source": _display_path(path),
                "quick": quick,
                "config": plain,
                **({"plan_files": plans} if plans else {}),
                "config_hash": fingerprint,
                "command": _results.command_line(command),
                **_results.environment(),
                "precision": {
                    "requested": cfg["precision"],
                    "jax_enable_x64": bool(jax.config.jax_enable_x64),
                },
                "processes": count,
                "memory_budget_bytes": budget,
                "parts": {"written": store.written, "reused": store.reused, "recomputed": store.recomputed,
                          "resumed": folder.resumed},
                "timings_s": {**output.timings, "total": round(total, 4)},
                "counts": output.counts,
                "tables": files,
                "figure_format": fmt,
                "figures": figures,
            }
            _results.write_manifest(staging, manifest)
            folder.commit()
        except BaseException as exc:
            _resume_hint(exc, staging)  # an interrupt while the tables are written: the chunks are kept too
            raise
        return target, output
    finally:
        if process == 0:
            folder.close()


def _kept(staging: Path) -> int:
    """The finished chunks in ``staging`` that a resume can use: on disk and journaled (every process's:
    under ``jax.distributed`` process 0's own count is not the run's)."""
    return _parts.PartStore.kept(staging)


def _resume_hint(exc: BaseException, staging: Path) -> None:
    """After an interrupt (or an error it caused) with finished chunks on disk: where they are, how to go on
    (a line of its own). After a file error (a full disk) the same, as a note of the error (the CLI's one line)."""
    if not staging.is_dir() or not (n := _kept(staging)):
        return
    if _interrupts.cause(exc) is not None:
        print(f"jaxtraj: {n} finished chunk(s) kept in {staging}; add --resume to continue", file=sys.stderr)
    elif isinstance(exc, OSError):
        exc.add_note(f"{n} finished chunk(s) kept in {staging}: free the space and add --resume to continue")


def describe(kind: str | None = None) -> list[str]:
    """Lines for ``jaxtraj study --describe [KIND]``: every key of a kind with
    its unit, range, default and doc; the spec fields for the spec-based kinds."""
    from jaxtraj import specs as S

    if kind is None:
        lines = ["Study kinds (jaxtraj study --describe KIND for the keys of one):"]
        lines += [f"  {name:20s} {s.description}" for name, s in REGISTRY.items()]
        return lines
    study = _kind(kind)
    if study is None:
        hint = _config.did_you_mean(kind, REGISTRY)
        raise _config.ConfigError(f"--describe {kind!r}{hint}: must be one of {', '.join(REGISTRY)}")
    lines = [f"study = {kind!r}: {study.description}", ""]
    if study.describe is not None:
        lines += study.describe() + ["", "Spec fields ([at], axes and wrt take these dotted names; axes and wrt "
                                         "take the float ones):"]
        for r in S.describe():
            unit = f" [{r['unit']}]" if r["unit"] else ""
            # a None default is derived from the other fields; the doc says how
            default = "" if r["default"] is None else f", default {_config.toml_value(r['default'])}"
            lines.append(f"  {r['field']}{unit}: {r['type']}, {r['allowed']}{default}. {r['doc']}")
        return lines

    def walk(schema, prefix):
        for k, f in schema.items():
            if isinstance(f, dict):
                walk(f, f"{prefix}{k}.")
            elif isinstance(f, _config.Field):
                d = "required" if f.default is _config.REQUIRED else f"default {_config.toml_value(f.default)}"
                unit = f" [{f.unit}]" if f.unit else ""
                lines.append(f"  {prefix}{k}{unit}: {f.allowed()}, {d}" + (f". {f.doc}" if f.doc else ""))

    walk(study.schema, "")
    return lines
