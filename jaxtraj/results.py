"""The results folder of a study, its lock, its staging folder and ``manifest.json``.

A study run (:func:`jaxtraj.study.run_study`) goes through an
:class:`OutputFolder`:

* **Checked before anything compiles.** ``--out`` must name a folder that is
  not the working folder or one above it; its parent must be writable. A
  target that holds files jaxtraj did not write (no manifest, or a file its
  manifest does not list) is never replaced, not even with ``--force``; a
  target holding another configuration's results is replaced only with
  ``--force``.
* **Locked.** ``.NAME.lock`` beside the target is held (``flock``) for the
  length of the run; a second run into the same folder is refused with the
  holder's pid, host and start time. A lock whose holder died (the kernel
  drops a ``flock`` with its process, even on SIGKILL) is broken, and the
  run says so.
* **Staged.** Everything is written into ``.NAME.partial/`` beside the target:
  the part files of every finished chunk (:mod:`jaxtraj.parts`), then the
  tables, figures and manifest. Only when the run has finished is the old
  target moved aside, the staging folder renamed into its place, and the old
  one removed; an interrupted run leaves the previous results intact.
* **Resumable.** ``--resume`` continues the run in ``.NAME.partial/`` when its
  ``run.json`` names the same config hash, jaxtraj version and source digest
  (refused otherwise: parts of edited code are never mixed with the new
  code's); without ``--resume`` a leftover staging folder of a dead run is
  removed, and the run says so. Staging folders never accumulate.
* **Checked again at the swap.** A file put into the target while the run
  ran is never removed: the swap is refused, the run's results kept for
  ``--resume``. A target given as a symbolic link is written where it points.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

import jaxtraj
from jaxtraj import interrupts
from jaxtraj.compile_cache import source_digest
from jaxtraj.parts import PartStore, fsync_dir
from jaxtraj.tables import atomic_write_text, umask

try:  # POSIX; elsewhere the lock falls back to an exclusive create and a pid check
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None

__all__ = ["config_hash", "check_out", "check_target", "FolderLock", "OutputFolder", "environment", "git_commit",
           "ResultsError", "written_files"]


class ResultsError(ValueError):
    """The output folder cannot take these results."""


def config_hash(study: str, cfg: dict) -> str:
    """A short, stable fingerprint of a study's resolved configuration."""
    blob = json.dumps({"study": study, "config": cfg}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _note(text: str) -> None:
    print(f"jaxtraj: note: {text}", file=sys.stderr)


def check_out(target: Path) -> None:
    """A sane ``--out``: not empty, not a file, not the working folder or a folder above it."""
    if not str(target).strip():
        raise ResultsError(f"--out = {str(target)!r}: must name a folder (it would be the current folder)")
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise ResultsError(f"--out {target}: exists and is not a folder")
    here, there = Path.cwd().resolve(), target.resolve()
    if there == here or there in here.parents:
        what = "the current folder" if there == here else "a folder above the current one"
        raise ResultsError(f"--out {target}: is {what}; name a folder of its own for this study's results "
                           "(e.g. results/NAME)")
    for up in there.parents:  # inside another run's results it would lock that folder out of its next run
        if _read_manifest(up) is not None:
            raise ResultsError(f"--out {target}: lies inside {up}, the results of another run (its manifest.json); "
                               "name a folder outside it")


def _read_manifest(folder: Path) -> dict | None:
    try:
        m = json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) and "config_hash" in m else None


def written_files(manifest: dict) -> set:
    """The files a manifest says its study wrote (itself included)."""
    return {"manifest.json", *manifest.get("tables", []), *manifest.get("figures", [])}


def check_target(target: Path, fingerprint: str, force: bool = False) -> None:
    """Refuse to replace a folder jaxtraj did not write (whatever ``force``
    says), or one holding another configuration's results unless ``force``."""
    target = Path(target)
    if not target.exists():
        return
    if not target.is_dir():
        raise ResultsError(f"--out {target}: exists and is not a folder")
    entries = sorted(p.name for p in target.iterdir())
    if not entries:
        return
    manifest = _read_manifest(target)
    if manifest is None:
        shown = ", ".join(repr(e) for e in entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise ResultsError(f"--out {target}: holds files without a jaxtraj manifest ({shown}); jaxtraj replaces "
                           "only a folder a study wrote, never this one (not even with --force): choose another "
                           "--out")
    foreign = _foreign(target)
    if foreign:
        shown = ", ".join(repr(e) for e in foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise ResultsError(f"--out {target}: holds {shown}, which its manifest does not list (jaxtraj did not "
                           "write it); a folder is replaced only when it holds nothing else, not even with "
                           "--force: move it or choose another --out")
    old = manifest.get("config_hash")
    if old != fingerprint and not force:
        raise ResultsError(
            f"--out {target}: holds results of another configuration (config {old}, this run "
            f"{fingerprint}); choose another --out or pass --force to replace them"
        )


def _holder() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "command": " ".join(sys.argv)[:500]}


def _describe_holder(h: dict) -> str:
    return f"pid {h.get('pid', '?')} on host {h.get('host', '?')} since {h.get('started_utc', '?')}"


def _alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except (OSError, ValueError, TypeError):
        return False
    return True


class FolderLock:
    """An exclusive lock on an output folder: ``path`` holds the holder's pid,
    host, start time and command. Held with ``flock``, so that a holder that
    dies, however, releases it."""

    def __init__(self, path: Path, what: str):
        self.path, self.what, self.fd = Path(path), what, None

    def _read(self) -> dict:
        try:
            h = json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return {}
        return h if isinstance(h, dict) else {}

    def acquire(self) -> dict | None:
        """Take the lock; return the holder of a stale lock that was broken, if any."""
        if fcntl is None:  # pragma: no cover
            return self._acquire_excl()
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666 & ~umask())
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise ResultsError(f"{self.what}: in use by another run ({_describe_holder(self._read())}); "
                                   "wait for it to finish or choose another --out") from None
            try:  # the file may have been removed by its last holder between our open and flock
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = self._read()
        stale = old if old.get("pid") else None
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(_holder()).encode(), 0)
        os.fsync(fd)
        self.fd = fd
        return stale

    def _acquire_excl(self) -> dict | None:  # pragma: no cover
        stale = None
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666 & ~umask())
            except FileExistsError:
                h = self._read()
                if h.get("host") == socket.gethostname() and not _alive(h.get("pid")):
                    stale = h
                    self.path.unlink(missing_ok=True)
                    continue
                raise ResultsError(f"{self.what}: in use by another run ({_describe_holder(h)}); wait for it to "
                                   f"finish, or remove {self.path} if that run is gone") from None
            os.write(fd, json.dumps(_holder()).encode())
            self.fd = fd
            return stale
        raise ResultsError(f"{self.what}: could not take the lock {self.path}")

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None


class OutputFolder:
    """The output folder of one study run (see the module docstring).

    ``open()`` checks, locks and prepares the staging folder (returned); the
    study writes its parts and files there; ``commit()`` swaps it into place;
    ``close()`` releases the lock (always, in a ``finally``)."""

    def __init__(self, target: Path, fingerprint: str, study: str, *, force: bool = False, resume: bool = False):
        self.target = Path(target)
        if self.target.is_symlink():
            # the results go where the link points: the swap had replaced the link by a folder and left the
            # linked one stale (a faults review; docs/faults.md, case 136)
            self.target = self.target.resolve()
        self.fingerprint, self.study, self.force, self.resume = fingerprint, study, force, resume
        self.parent = self.target.parent
        name = self.target.name
        self.staging = self.parent / f".{name}.partial"
        self.lock = FolderLock(self.parent / f".{name}.lock", f"--out {self.target}")
        self.resumed = False

    def _run_info(self) -> dict:
        return {"study": self.study, "config_hash": self.fingerprint, "jaxtraj": jaxtraj.__version__,
                "source": source_digest(), "commit": git_commit()["commit"], **_holder()}

    def check(self) -> None:
        """Everything that can be checked without taking the lock."""
        check_out(self.target)
        try:
            self.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ResultsError(f"--out {self.target}: cannot create {self.parent} ({exc.strerror or exc})") from None
        if not os.access(self.parent, os.W_OK | os.X_OK):
            raise ResultsError(f"--out {self.target}: cannot write in {self.parent} (permission denied)")
        if self.target.is_dir() and not os.access(self.target, os.W_OK | os.X_OK):
            # its files could not be removed once it was swapped aside: the old copy had stayed, to be
            # "restored" later as stale results (docs/faults.md, case 136)
            raise ResultsError(f"--out {self.target}: is read-only, so the results it holds cannot be replaced; "
                               "make it writable or choose another --out")
        check_target(self.target, self.fingerprint, self.force)

    def open(self) -> Path:
        self.check()
        try:
            stale = self.lock.acquire()
        except PermissionError as exc:
            raise ResultsError(f"--out {self.target}: cannot write in {self.parent} ({exc.strerror})") from None
        try:
            if stale:
                _note(f"broke the lock of a run that is no longer alive ({_describe_holder(stale)})")
            self._recover()
            check_target(self.target, self.fingerprint, self.force)  # again, now that nobody else writes
            self._prepare()
        except BaseException:
            self.lock.release()
            raise
        return self.staging

    def _recover(self) -> None:
        """Leftovers of dead runs: an interrupted swap is finished or undone,
        staging folders of the old naming are removed."""
        name = self.target.name
        for old in sorted(self.parent.glob(f".{name}.old-*")):
            if not self.target.exists() and self.staging.exists():
                old.rename(self.target)  # the swap was cut between its two renames: the old results come back
                _note(f"restored {self.target} from {old.name} (a run was cut while replacing it)")
            else:
                # a finished swap's old copy (its removal was cut): never restored over a folder the user
                # removed since (docs/faults.md, case 136)
                _remove_old(old)
        for tmp in self.parent.glob(f".{name}.tmp-*"):
            shutil.rmtree(tmp, ignore_errors=True)

    def _prepare(self) -> None:
        if self.staging.exists():
            info, unreadable = None, None
            try:
                info = json.loads((self.staging / "run.json").read_text())
            except FileNotFoundError:
                pass
            except (OSError, ValueError) as exc:  # present but cut or garbled: the run cannot be identified
                unreadable = exc
            garbled = unreadable is not None or (info is not None and not isinstance(info, dict))
            if garbled and not self.force:
                # its parts are kept, with --resume or without: they may be any configuration's, and
                # discarding them on a guess loses work (an unknown run is treated as another configuration's)
                raise ResultsError(
                    f"{'--resume' if self.resume else f'--out {self.target}'}: {self.staging / 'run.json'} is "
                    "unreadable, so the unfinished run there cannot be identified; its finished chunks are kept: "
                    f"pass --force{' instead of --resume' if self.resume else ''} to discard them and start afresh")
            if self.resume and isinstance(info, dict):
                if info.get("config_hash") != self.fingerprint or info.get("jaxtraj") != jaxtraj.__version__:
                    # another configuration's work is kept without --force (below); the same one's is replaced
                    how = ("run without --resume to start afresh" if info.get("config_hash") == self.fingerprint
                           else "pass --force instead of --resume to discard it and start afresh")
                    # the command that started it, to tell what differs (a flag, or else the file since)
                    was = info.get("command")
                    started = f", started as `{was}`" if isinstance(was, str) and was.strip() else ""
                    raise ResultsError(
                        f"--resume: the unfinished run in {self.staging} is of config {info.get('config_hash')} "
                        f"(jaxtraj {info.get('jaxtraj')}{started}); this run is config {self.fingerprint} "
                        f"(jaxtraj {jaxtraj.__version__}): it cannot continue it; {how}")
                if info.get("source") != source_digest():
                    # the same configuration, other code: its parts would be mixed with this code's into one
                    # table under this commit's name (a faults review; docs/faults.md, case 138)
                    raise ResultsError(
                        f"--resume: the unfinished run in {self.staging} was computed by other jaxtraj source "
                        f"code (commit {info.get('commit') or 'unknown'}; its source digest "
                        f"{str(info.get('source') or 'unrecorded')[:12]}, this code's {source_digest()[:12]}); its "
                        "finished chunks cannot be mixed with this code's: run without --resume to start afresh")
                self.resumed = True
                PartStore.clean(self.staging)  # a temporary part of a killed writer is never a part
                return
            if isinstance(info, dict) and info.get("config_hash") != self.fingerprint and not self.force:
                # another configuration's unfinished work: as its finished results would be, kept without --force
                # the finished chunks a resume could use, as the interrupted run's resume hint counted them
                n = PartStore.kept(self.staging)
                raise ResultsError(
                    f"--out {self.target}: {self.staging} holds the unfinished run of another configuration "
                    f"({info.get('config_hash')}, {n} finished chunk(s)); continue it with --resume and that "
                    "configuration, or pass --force to discard it")
            shutil.rmtree(self.staging)
            if self.resume:
                _note(f"{self.staging} held no resumable run (no run.json); starting afresh")
            elif isinstance(info, dict) and info.get("config_hash") != self.fingerprint:
                _note(f"removed the unfinished run of another configuration in {self.staging} (--force)")
            elif isinstance(info, dict):
                _note(f"removed the unfinished run in {self.staging} (--resume would have continued it)")
            else:  # no run.json, or (with --force) one that cannot be read: nothing --resume could have continued
                _note(f"removed the unfinished run in {self.staging} (its run.json is "
                      f"{'unreadable' if garbled else 'missing'})")
        elif self.resume:
            _note(f"nothing to resume for {self.target}; starting afresh")
        self.staging.mkdir()
        os.chmod(self.staging, 0o777 & ~umask())
        atomic_write_text(self.staging / "run.json", json.dumps(self._run_info(), indent=2) + "\n")

    def commit(self) -> Path:
        """Swap the finished staging folder into place of the target. A Ctrl-C or SIGTERM meanwhile is
        raised once the swap is done (cut after the parts' removal, it had left a staging folder without
        its run.json, which the next run removes: the finished results lost); run.json goes last, so that
        a SIGKILL in the removal leaves a run that ``--resume`` continues."""
        with interrupts.deferred():
            return self._commit()

    def _commit(self) -> Path:
        # the target again, now: a file put there while the run ran had been removed with the old results (a
        # faults review; docs/faults.md, case 137). The run's work stays staged for --resume
        try:
            check_target(self.target, self.fingerprint, force=True)
        except ResultsError as exc:
            raise ResultsError(f"{exc} (it changed while this run ran); this run's results are kept in "
                               f"{self.staging}: run it again with --resume to write them") from None
        shutil.rmtree(self.staging / "parts", ignore_errors=True)
        (self.staging / "run.json").unlink(missing_ok=True)
        fsync_dir(self.staging)  # the tables' names are durable before the old results go
        old = None
        if self.target.exists():
            old = self.parent / f".{self.target.name}.old-{os.getpid()}"
            self.target.rename(old)
        self.staging.rename(self.target)
        fsync_dir(self.parent)
        if old is not None:
            foreign = _foreign(old)
            if foreign:  # written in the moment between the check and the swap: kept, and said
                _note(f"kept the previous results in {old}: they hold {', '.join(map(repr, foreign[:3]))}, "
                      "which jaxtraj did not write")
            else:
                _remove_old(old)
        return self.target

    def discard(self) -> None:
        """Remove the staging folder of a run that finished nothing."""
        shutil.rmtree(self.staging, ignore_errors=True)

    def close(self) -> None:
        self.lock.release()


def _foreign(folder: Path) -> list:
    """The entries of a results folder its manifest does not list (all of them without a manifest)."""
    manifest = _read_manifest(folder)
    entries = sorted(p.name for p in folder.iterdir())
    return entries if manifest is None else [e for e in entries if e not in written_files(manifest)]


def _remove_old(old: Path) -> None:
    """Remove a swapped-aside results folder, saying so where it cannot be (it had failed without a word)."""
    errors = []
    if sys.version_info >= (3, 12):
        shutil.rmtree(old, onexc=lambda f, p, e: errors.append(f"{p}: {e}"))
    else:
        shutil.rmtree(old, onerror=lambda f, p, e: errors.append(f"{p}: {e[1]}"))
    if errors:
        _note(f"could not remove {old} ({errors[0]}); remove it by hand")


def git_commit() -> dict:
    """The commit of the jaxtraj source tree and whether it has local changes."""
    root = Path(jaxtraj.__file__).resolve().parent.parent
    try:
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=root, capture_output=True,
                             text=True, timeout=10, check=True).stdout.strip()
        if Path(top).resolve() != root:
            # an installed copy (site-packages) inside some other checkout, e.g. a .venv in a clone:
            # that checkout's commit is not the code that ran
            return {"commit": None, "dirty": None}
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
        "cpu": _cpu_model(),
        "cpu_count": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        # every other package whose version can shape a number or a file: the optimiser (optax), the
        # statistics' quantiles (scipy), the tables (pandas, pyarrow) and the figures (matplotlib)
        "versions": _versions(),
        # the flags that change which random numbers a key gives (the Monte Carlo draws)
        "prng": {"default_prng_impl": str(jax.config.jax_default_prng_impl),
                 "jax_threefry_partitionable": bool(jax.config.jax_threefry_partitionable)},
    }


#: the distributions :func:`environment` records the versions of (beside jax, jaxlib and numpy)
VERSIONED = ("optax", "scipy", "pandas", "pyarrow", "matplotlib")


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in VERSIONED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def command_line(argv: list[str] | None) -> str | None:
    """The command as a user would type it again (``jaxtraj study paper --quick``), or None
    for a call from Python."""
    import shlex

    return None if argv is None else shlex.join(["jaxtraj", *argv])


def _cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's name, with its family, model and widest vector extension where
    ``/proc/cpuinfo`` gives them (``AMD EPYC (family 26, model 2, avx512f)``):
    XLA compiles for the host's instruction set, so the last bits of a result
    can move between two CPUs of one name (a virtual machine's "AMD EPYC" is
    several generations)."""
    try:
        info = {}
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())  # the first processor's
        if "model name" in info:
            flags = set(info.get("flags", "").split())
            isa = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), None)
            detail = [f"family {info['cpu family']}" if "cpu family" in info else None,
                      f"model {info['model']}" if "model" in info else None, isa]
            detail = [d for d in detail if d]
            return info["model name"] + (f" ({', '.join(detail)})" if detail else "")
    except OSError:
        pass
    return platform.processor() or platform.machine()


def write_manifest(folder: Path, manifest: dict) -> None:
    manifest = dict(manifest)
    manifest.setdefault("created_utc", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    atomic_write_text(Path(folder) / "manifest.json", json.dumps(manifest, indent=2, sort_keys=False) + "\n")
