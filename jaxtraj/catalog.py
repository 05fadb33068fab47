"""The study files jaxtraj finds by name: the working folder's ``studies/``
and the ones packaged with jaxtraj (section "Studies as data" of the README).

Kept apart from :mod:`jaxtraj.study`, which imports every study kind and
with them JAX, so that ``jaxtraj list`` and a name's lookup take a fraction
of a second. :mod:`jaxtraj.study` re-exports the public names (patch them
here, where :func:`find_study` looks them up).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

from jaxtraj import config as _config

__all__ = ["BUILTIN_KINDS", "StudyFile", "find_study", "study_files", "list_studies", "packaged_dir",
           "PACKAGED_PREFIX", "LOCAL", "PACKAGED"]

#: the study kinds jaxtraj ships, each registered by the module ``jaxtraj.study.<kind>`` of its name
BUILTIN_KINDS = ("montecarlo", "paper", "pid_gains", "search_vs_gradient", "sensitivity", "split_sweep", "sweep",
                 "tuning")

# Where the default studies live. studies/ at the top of the repository is
# their source of truth (the README quotes it, results/*/manifest.json name
# it); jaxtraj/studies/ is a byte-for-byte copy that ships as package data,
# so that a wheel (`pip install .`) has them. A copy rather than a
# package-dir mapping of studies/ or a symlink: it is found through
# importlib.resources in every kind of install, the existing editable ones
# included, with no reinstall and no __init__.py in studies/, and on
# checkouts without symlinks; tests/test_packaging.py fails when the two
# differ.
PACKAGED_PREFIX = "jaxtraj:studies/"
LOCAL = "./studies"
PACKAGED = "packaged"


class StudyFile(NamedTuple):
    """A study file :func:`find_study` can resolve by name.

    ``origin`` is ``"./studies"`` (the working folder's) or ``"packaged"``
    (shipped with jaxtraj); ``note`` says how a local file relates to the
    packaged one of its name (``"overrides the packaged one"``, ``"same as
    the packaged one"``) and is empty otherwise; ``source`` is how a run's
    manifest names the file (``studies/NAME.toml``,
    ``jaxtraj:studies/NAME.toml``)."""
    name: str
    description: str
    path: Path
    origin: str
    note: str
    source: str


_EXTRACTED: list = []


def packaged_dir() -> Path | None:
    """The folder of the studies shipped with jaxtraj (package data), or None."""
    from importlib import resources

    d = resources.files("jaxtraj") / "studies"
    if isinstance(d, Path):
        return d if d.is_dir() else None
    if not d.is_dir():
        return None
    # a loader that is not a plain folder (a zip): the files are copied out once, for this process
    if not _EXTRACTED:
        import atexit
        import shutil
        import tempfile

        tmp = Path(tempfile.mkdtemp(prefix="jaxtraj-studies-"))
        atexit.register(shutil.rmtree, tmp, True)
        for f in d.iterdir():
            if f.name.endswith(".toml"):
                (tmp / f.name).write_bytes(f.read_bytes())
        _EXTRACTED.append(tmp)
    return _EXTRACTED[0]


def _local_dir() -> Path:
    return Path.cwd() / "studies"


def _by_name(folder: Path | None) -> dict[str, Path]:
    if folder is None or not folder.is_dir():
        return {}
    return {f.stem: f for f in sorted(folder.glob("*.toml")) if f.is_file()}


def find_study(name_or_path: str) -> Path:
    """The study file for a name or a path.

    A name is looked up in ``./studies/NAME.toml`` first (the working
    folder's, so that a user's own file overrides a shipped one), then among
    the studies packaged with jaxtraj (:func:`packaged_dir`)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or os.sep in name_or_path or p.is_file():
        if p.is_dir():
            raise _config.ConfigError(f"{p}: is a folder, not a study file")
        if not p.is_file():
            raise _config.ConfigError(f"{p}: no such study file")
        return p
    for found in (_by_name(_local_dir()), _by_name(packaged_dir())):
        if name_or_path in found:
            return found[name_or_path]
    names = sorted({*_by_name(_local_dir()), *_by_name(packaged_dir())})
    raise _config.ConfigError(
        f"study = {name_or_path!r}: no studies/{name_or_path}.toml; available: {', '.join(names) or 'none'} "
        "(./studies and the packaged studies: jaxtraj list)"
    )


def _description(raw: dict) -> str:
    """What ``jaxtraj list`` says of a study file: its title, else its kind's
    description. A built-in kind with a title needs no import; the others
    load the kinds (and JAX), a plug-in's from its entry point."""
    kind = raw.get("study")
    if kind in BUILTIN_KINDS and raw.get("title"):
        return raw["title"]
    from jaxtraj.study import _kind

    study = _kind(kind) if isinstance(kind, str) else None
    if study is not None:
        return raw.get("title") or study.description
    return f"(not a valid study file: study = {kind!r} is not a study kind)" if "study" in raw else \
        "(not a valid study file: it names no study kind, study = ...)"


def study_files() -> list[StudyFile]:
    """Every study :func:`find_study` resolves by name, sorted by name: the
    one it would use, with where it comes from."""
    local, packaged = _by_name(_local_dir()), _by_name(packaged_dir())
    out = []
    for name in sorted({*local, *packaged}):
        path = local.get(name) or packaged[name]
        note = ""
        if name in local and name in packaged:
            same = local[name].read_bytes() == packaged[name].read_bytes()
            note = "same as the packaged one" if same else "overrides the packaged one"
        try:  # one broken file is listed as such, and the others still are
            desc = _description(_config.read_toml(path))
        except _config.ConfigError as exc:
            desc = f"(not a valid study file: {str(exc).split(': ', 1)[-1]})"
        out.append(StudyFile(name, desc, path, LOCAL if name in local else PACKAGED, note, _display_path(path)))
    return out


def list_studies() -> list[tuple[str, str, Path]]:
    """(name, description, path) of every study file found (:func:`study_files`)."""
    return [(s.name, s.description, s.path) for s in study_files()]


def _display_path(path: Path) -> str:
    """How the manifest names a study file (its ``source``): a packaged study
    as ``jaxtraj:studies/NAME.toml`` (its place in any install), another file
    relative to the working folder when it lies inside it, else absolute."""
    resolved = Path(path).resolve()
    packaged = packaged_dir()
    if packaged is not None and resolved.parent == packaged.resolve():
        return PACKAGED_PREFIX + resolved.name
    try:
        return str(resolved.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
