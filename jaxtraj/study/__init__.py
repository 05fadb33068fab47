"""Study runner: a TOML study file -> validated config -> results folder.

``run_study("split_sweep")`` finds ``studies/split_sweep.toml``, validates it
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

import os
import sys
import time
from pathlib import Path

import jax

from jaxtraj import config as _config
from jaxtraj import distributed as _distributed
from jaxtraj import memory as _memory
from jaxtraj import parts as _parts
from jaxtraj import progress as _progress
from jaxtraj import results as _results
from jaxtraj.tables import write_table
from jaxtraj.plots import save as save_figure
from jaxtraj.study.base import REGISTRY, Study, StudyOutput, common_schema, register

__all__ = ["Study", "StudyOutput", "register", "run_study", "load_study", "find_study", "list_studies", "describe",
           "STUDIES", "REGISTRY", "common_schema"]


def _builtin() -> None:
    # importing a study module registers its kind (jaxtraj.study.base.register)
    from jaxtraj.study import montecarlo, paper, pid_gains, search_vs_gradient, sensitivity, split_sweep  # noqa: F401
    from jaxtraj.study import sweep, tuning  # noqa: F401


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


def _study_dirs() -> list[Path]:
    here = Path.cwd() / "studies"
    src = Path(__file__).resolve().parents[2] / "studies"
    return [d for d in dict.fromkeys([here, src]) if d.is_dir()]


def find_study(name_or_path: str) -> Path:
    """The study file for a name (``studies/NAME.toml``) or a path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or os.sep in name_or_path or p.is_file():
        if p.is_dir():
            raise _config.ConfigError(f"{p}: is a folder, not a study file")
        if not p.is_file():
            raise _config.ConfigError(f"{p}: no such study file")
        return p
    for d in _study_dirs():
        if (d / f"{name_or_path}.toml").is_file():
            return d / f"{name_or_path}.toml"
    names = sorted({f.stem for d in _study_dirs() for f in d.glob("*.toml")})
    raise _config.ConfigError(
        f"study = {name_or_path!r}: no studies/{name_or_path}.toml; available: {', '.join(names) or 'none'}"
    )


def list_studies() -> list[tuple[str, str, Path]]:
    """(name, description, path) of every study file found."""
    out = {}
    for d in _study_dirs():
        for f in sorted(d.glob("*.toml")):
            raw = _config.read_toml(f)
            kind = raw.get("study", "?")
            desc = raw.get("title") or (STUDIES[kind].description if kind in STUDIES else "")
            out.setdefault(f.stem, (f.stem, desc, f))
    return list(out.values())


def load_study(name_or_path: str, quick: bool = False, seeds: int | None = None) -> tuple[Study, dict, Path]:
    """Find, parse and validate a study file; nothing is compiled.

    ``seeds`` overrides ``seeds.count`` of a study that has one (the CLI's
    ``--seeds``)."""
    path = find_study(name_or_path)
    raw = _config.read_toml(path)
    kind = raw.get("study")
    study = _kind(kind) if isinstance(kind, str) else None
    if study is None:
        import difflib

        near = difflib.get_close_matches(str(kind), list(REGISTRY), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise _config.ConfigError(
            f"{path}: study = {kind!r}{hint}: must be one of {', '.join(repr(s) for s in REGISTRY)}"
        )
    if study.parse is not None:
        cfg = study.parse(raw, str(path), quick)
    else:
        cfg = _config.load(raw, study.schema, str(path), quick=quick)
    if seeds is not None:
        if "count" not in cfg.get("seeds", {}):
            raise _config.ConfigError(f"--seeds = {seeds!r}: study {study.name!r} has no noise seeds; "
                                      "only a Monte Carlo study takes --seeds")
        if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds < 2**31:
            # seeds are int32; how many fit is the memory budget's question (the study's check)
            raise _config.ConfigError(f"--seeds = {seeds!r}: must be an integer in [1, 2**31)")
        cfg["seeds"] = {**cfg["seeds"], "count": seeds}
    if study.check is not None:
        set_precision(cfg["precision"])
        study.check(cfg, str(path))
    return study, cfg, path


def _display_path(path: Path) -> str:
    """``path`` relative to the working folder when it lies inside it."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def set_precision(precision: str) -> None:
    """Enable x64 explicitly when float64 is asked for (recorded in the manifest)."""
    if precision == "float64":
        jax.config.update("jax_enable_x64", True)


def run_study(name_or_path: str, out: Path | None = None, quick: bool = False, force: bool = False,
              progress: bool = True, seeds: int | None = None, resume: bool = False,
              memory_budget: int | None = None, command: list[str] | None = None) -> tuple[Path, StudyOutput]:
    """Run a study and write ``results/<name>/`` (or ``out``); return the folder.

    The folder is checked, locked and staged by
    :class:`jaxtraj.results.OutputFolder`; every finished chunk of the study's
    sweeps is a part file in the staging folder (:mod:`jaxtraj.parts`), so
    that ``resume=True`` continues a run that was killed. ``memory_budget``
    (bytes) bounds each sweep (default :func:`jaxtraj.memory.default_budget`).
    Under ``jax.distributed`` every process runs this; each computes its share
    of the chunks, and process 0 writes the results and the manifest (the
    others return ``(None, output)``). ``command`` (the CLI's arguments) is
    recorded in the manifest."""
    budget = _memory.budget() if memory_budget is None else int(memory_budget)
    with _memory.use(budget):
        return _run_study(name_or_path, out, quick, force, progress, seeds, resume, budget, command)


def _run_study(name_or_path, out, quick, force, progress, seeds, resume, budget, command):
    study, cfg, path = load_study(name_or_path, quick, seeds)
    stem = path.stem + ("_quick" if quick else "")
    target = Path(out) if out is not None else Path("results") / stem
    plain = _config.to_plain(cfg)
    fingerprint = _results.config_hash(study.name, plain)
    folder = _results.OutputFolder(target, fingerprint, study.name, force=force, resume=resume)
    process, count = _distributed.process_index(), _distributed.process_count()
    if process == 0:
        try:
            staging = folder.open()
        except BaseException as exc:
            _distributed.announce("open", f"error: {exc}")
            raise
        _distributed.announce("open", "ok")
    else:
        state = _distributed.wait_for("open")
        if state != "ok":
            raise _results.ResultsError(f"process 0 could not open --out {target}: {state.removeprefix('error: ')}")
        staging = folder.staging
    store = _parts.PartStore(staging, process, count)
    set_precision(cfg["precision"])

    t0 = time.perf_counter()
    try:
        with _parts.use(store):
            output = study.run(cfg, progress)
    except BaseException as exc:
        if process == 0:
            if not (store.written or folder.resumed):
                folder.discard()  # nothing finished (a refusal, an early error): nothing to resume
            folder.close()
        if isinstance(exc, KeyboardInterrupt) and store.written + store.reused:
            print(f"jaxtraj: {store.written + store.reused} finished chunk(s) kept in {staging}; "
                  f"add --resume to continue", file=sys.stderr)
        raise
    total = time.perf_counter() - t0
    if process != 0:
        return None, output

    try:
        with _progress.step(f"writing {len(output.tables)} tables and {len(output.figures)} figures"):
            files = []
            for name, (df, notes, *units) in output.tables.items():
                files += write_table(staging, name, df, notes=notes, units=units[0] if units else None)
            figures = [save_figure(fig, staging / f"{stem_}.png") for stem_, fig in output.figures.items()]
        manifest = {
            "study": study.name,
            "title": cfg["title"],
            "source": _display_path(path),
            "quick": quick,
            "config": plain,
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
            "figures": figures,
        }
        _results.write_manifest(staging, manifest)
        folder.commit()
    finally:
        folder.close()
    return target, output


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
        import difflib

        near = difflib.get_close_matches(kind, list(REGISTRY), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise _config.ConfigError(f"--describe {kind!r}{hint}: must be one of {', '.join(REGISTRY)}")
    lines = [f"study = {kind!r}: {study.description}", ""]
    if study.describe is not None:
        lines += study.describe() + ["", "Spec fields ([at], axes and wrt take these dotted names; axes and wrt "
                                         "take the float ones):"]
        for r in S.describe():
            unit = f" [{r['unit']}]" if r["unit"] else ""
            lines.append(f"  {r['field']}{unit}: {r['type']}, {r['allowed']}, default {r['default']!r}. {r['doc']}")
        return lines

    def walk(schema, prefix):
        for k, f in schema.items():
            if isinstance(f, dict):
                walk(f, f"{prefix}{k}.")
            elif isinstance(f, _config.Field):
                d = "required" if f.default is _config.REQUIRED else f"default {_config.to_plain(f.default)!r}"
                unit = f" [{f.unit}]" if f.unit else ""
                lines.append(f"  {prefix}{k}{unit}: {f.allowed()}, {d}" + (f". {f.doc}" if f.doc else ""))

    walk(study.schema, "")
    return lines
