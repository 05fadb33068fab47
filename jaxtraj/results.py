"""The results folder of a study and its ``manifest.json``.

A study writes everything into a fresh temporary folder beside its target and
swaps it into place only when the run has finished, so that an interrupted
run leaves the previous results intact. A target folder that holds results of
another configuration (another study, the ``--quick`` form, edited
parameters) is refused before anything runs, unless the caller forces it:
nothing already written to ``results/`` is lost by accident.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import numpy as np

import jaxtraj
from jaxtraj.tables import atomic_write_text, umask

__all__ = ["config_hash", "check_target", "StagingDir", "environment", "git_commit"]


class ResultsError(ValueError):
    """The output folder cannot take these results."""


def config_hash(study: str, cfg: dict) -> str:
    """A short, stable fingerprint of a study's resolved configuration."""
    blob = json.dumps({"study": study, "config": cfg}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def check_target(target: Path, fingerprint: str, force: bool = False) -> None:
    """Refuse a non-empty ``target`` that holds other results, unless ``force``."""
    target = Path(target)
    if not target.exists() or force:
        return
    if not target.is_dir():
        raise ResultsError(f"--out {target}: exists and is not a folder")
    if not any(target.iterdir()):
        return
    manifest = target / "manifest.json"
    old = None
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text()).get("config_hash")
        except (OSError, json.JSONDecodeError):
            old = None
    if old != fingerprint:
        what = f"config {old}" if old else "files without a jaxtraj manifest"
        raise ResultsError(
            f"--out {target}: holds results of another configuration ({what}, this run "
            f"{fingerprint}); choose another --out or pass --force to replace them"
        )


class StagingDir:
    """A temporary folder beside ``target`` that replaces it on :meth:`commit`."""

    def __init__(self, target: Path):
        self.target = Path(target)
        self.target.parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.tmp-", dir=self.target.parent))
        os.chmod(self.path, 0o777 & ~umask())

    def commit(self) -> Path:
        old = None
        if self.target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.old-", dir=self.target.parent))
            old.rmdir()
            self.target.rename(old)
        self.path.rename(self.target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.target

    def discard(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


def git_commit() -> dict:
    """The commit of the jaxtraj source tree and whether it has local changes."""
    root = Path(jaxtraj.__file__).resolve().parent.parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "jaxtraj", "studies", "pyproject.toml"],
                               cwd=root, capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        return {"commit": sha, "dirty": bool(dirty)}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def environment() -> dict:
    """Versions, backend and devices, for the manifest."""
    import jaxlib

    return {
        "jaxtraj": jaxtraj.__version__,
        "git": git_commit(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "platform": platform.platform(),
    }


def write_manifest(folder: Path, manifest: dict) -> None:
    manifest = dict(manifest)
    manifest.setdefault("created_utc", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    atomic_write_text(Path(folder) / "manifest.json", json.dumps(manifest, indent=2, sort_keys=False) + "\n")
