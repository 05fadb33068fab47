"""Study runner: a TOML study file -> validated config -> results folder.

``run_study("split_sweep")`` finds ``studies/split_sweep.toml``, validates it
against its study kind's schema (every error before anything compiles), sets
the precision, checks that the output folder may take the results, runs the
study, and writes its tables, figures and ``manifest.json`` into a staging
folder that replaces ``results/<name>/`` only when the run has finished.

A study kind is a :class:`Study`: a name, a schema and a ``run(cfg, progress)``
function returning a :class:`StudyOutput`.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax

from jaxtraj import config as _config
from jaxtraj import results as _results
from jaxtraj.tables import write_table
from jaxtraj.plots import save as save_figure
from jaxtraj.study.base import Study, StudyOutput, common_schema

__all__ = ["Study", "StudyOutput", "run_study", "find_study", "list_studies", "STUDIES", "common_schema"]


def _registry() -> dict[str, Study]:
    from jaxtraj.study import montecarlo, paper, pid_gains, search_vs_gradient, split_sweep

    return {s.name: s for s in (paper.STUDY, split_sweep.STUDY, search_vs_gradient.STUDY, pid_gains.STUDY,
                                montecarlo.STUDY)}


STUDIES = _registry()


def _study_dirs() -> list[Path]:
    here = Path.cwd() / "studies"
    src = Path(__file__).resolve().parents[2] / "studies"
    return [d for d in dict.fromkeys([here, src]) if d.is_dir()]


def find_study(name_or_path: str) -> Path:
    """The study file for a name (``studies/NAME.toml``) or a path."""
    p = Path(name_or_path)
    if p.suffix == ".toml":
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
    if kind not in STUDIES:
        import difflib

        near = difflib.get_close_matches(str(kind), list(STUDIES), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise _config.ConfigError(
            f"{path}: study = {kind!r}{hint}: must be one of {', '.join(repr(s) for s in STUDIES)}"
        )
    study = STUDIES[kind]
    cfg = _config.load(raw, study.schema, str(path), quick=quick)
    if seeds is not None:
        if "count" not in cfg.get("seeds", {}):
            raise _config.ConfigError(f"--seeds = {seeds!r}: study {study.name!r} has no noise seeds; "
                                      "only a Monte Carlo study takes --seeds")
        if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= 100_000_000:
            raise _config.ConfigError(f"--seeds = {seeds!r}: must be an integer in [1, 100000000]")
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
              progress: bool = True, seeds: int | None = None) -> tuple[Path, StudyOutput]:
    """Run a study and write ``results/<name>/`` (or ``out``); return the folder."""
    study, cfg, path = load_study(name_or_path, quick, seeds)
    stem = path.stem + ("_quick" if quick else "")
    target = Path(out) if out is not None else Path("results") / stem
    plain = _config.to_plain(cfg)
    fingerprint = _results.config_hash(study.name, plain)
    _results.check_target(target, fingerprint, force)
    set_precision(cfg["precision"])

    t0 = time.perf_counter()
    output = study.run(cfg, progress)
    total = time.perf_counter() - t0

    stage = _results.StagingDir(target)
    try:
        files = []
        for name, (df, notes) in output.tables.items():
            files += write_table(stage.path, name, df, notes=notes)
        figures = [save_figure(fig, stage.path / f"{stem_}.png") for stem_, fig in output.figures.items()]
        manifest = {
            "study": study.name,
            "title": cfg["title"],
            "source": _display_path(path),
            "quick": quick,
            "config": plain,
            "config_hash": fingerprint,
            **_results.environment(),
            "precision": {
                "requested": cfg["precision"],
                "jax_enable_x64": bool(jax.config.jax_enable_x64),
            },
            "timings_s": {**output.timings, "total": round(total, 4)},
            "counts": output.counts,
            "tables": files,
            "figures": figures,
        }
        _results.write_manifest(stage.path, manifest)
        stage.commit()
    except BaseException:
        stage.discard()
        raise
    return target, output
