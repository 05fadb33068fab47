"""Part files of a run: every finished chunk of a sweep on disk at once, so
that a run that is killed resumes from what it had finished.

A study run (:func:`jaxtraj.study.run_study`) opens a :class:`PartStore` in
its staging folder and makes it active (:func:`use`); :func:`jaxtraj.sweep.run`
then writes each chunk's outputs as a part file the moment the chunk finishes
(a temporary name, ``fsync``, ``rename``, ``fsync`` of the folder) and records
it in an append-only journal: one JSON line per part with its file, row range,
size and SHA-256. A part is used again only when its journal line is there
and its file has the recorded size and checksum and row count; a truncated or
corrupt part, or one written but never journaled (killed between the rename
and the journal line), is computed again.

Calls are numbered in the order a study makes them (a study is deterministic,
and its config hash and the jaxtraj version are checked before a resume);
each call's fingerprint (the kernel's name, the bytes of the input columns,
the fixed values, the chunk size, the dtype) is in its journal lines, so a
call whose inputs changed is computed again rather than read.

With several processes (``jax.distributed``), process ``i`` of ``count``
computes the chunks ``j`` with ``j % count == i`` and writes its own journal
(``journal-p{i}.jsonl``); every process then waits until the other chunks of
the call are journaled and reads them, so that all of them hold the whole
table and go on with the same study code.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import io
import json
import os
import signal
import time
from pathlib import Path

import numpy as np

from jaxtraj import interrupts

__all__ = ["PartStore", "CallParts", "active", "use", "fingerprint", "fsync_dir", "named"]

_ACTIVE: contextvars.ContextVar = contextvars.ContextVar("jaxtraj_parts", default=None)


def active() -> "PartStore | None":
    """The part store of the run in progress, if any."""
    return _ACTIVE.get()


@contextlib.contextmanager
def use(store: "PartStore | None"):
    """Make ``store`` the active part store inside the ``with`` block."""
    token = _ACTIVE.set(store)
    try:
        yield store
    finally:
        _ACTIVE.reset(token)


def fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def named(exc: OSError, path: Path) -> OSError:
    """``exc`` naming ``path`` where it names no file (a failed ``write`` or ``fsync`` on an open file: "No
    space left on device" and nothing else), so that the error line says where the disk filled."""
    if exc.filename is not None:
        return exc
    return type(exc)(exc.errno, exc.strerror or str(exc), str(path))


def fingerprint(name: str, rows: dict, fixed: dict, size: int, dtype: str, outputs: dict | None = None) -> str:
    """A hash of what a sweep call computes: its kernel's name, its input
    columns (their bytes), its fixed values, its chunk size and dtype, and the
    names, dtypes and shapes of its outputs (``{name: array or aval}``): a
    part a kernel of other outputs wrote (an earlier jaxtraj, the same version
    number) is computed again, not read as this call's (a resume had stopped on
    an internal error: KeyError of a column the old kernel did not return)."""
    h = hashlib.sha256()
    h.update(json.dumps([name, size, dtype]).encode())
    for k in sorted(outputs or {}):
        h.update(f"out {k}:{np.dtype(outputs[k].dtype)}:{tuple(np.shape(outputs[k]))}".encode())
    for k in sorted(rows):
        col = np.ascontiguousarray(rows[k])
        h.update(f"{k}:{col.dtype}:{col.shape}".encode())
        h.update(col.tobytes())
    for k in sorted(fixed):
        v = np.asarray(fixed[k])
        h.update(f"{k}:{v.dtype}:{v.shape}".encode())
        h.update(np.ascontiguousarray(v).tobytes())
    return h.hexdigest()[:24]


def _encode(arrays: dict) -> bytes:
    buf = io.BytesIO()
    names = list(arrays)
    np.savez(buf, __names__=np.array(names, dtype=str), **{f"a{i}": np.asarray(arrays[k]) for i, k in enumerate(names)})
    return buf.getvalue()


def _decode(data: bytes) -> dict:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        names = [str(s) for s in z["__names__"]]
        return {k: z[f"a{i}"] for i, k in enumerate(names)}


#: fault injection for the tests of a kill mid-sweep: ``N:KILL`` sends SIGKILL
#: to this process right after its N-th part is journaled, ``N:INT`` raises
#: KeyboardInterrupt there (a Ctrl-C), ``N:UNJOURNALED`` dies by SIGKILL
#: after the N-th part's rename but before its journal line
FAULT_ENV = "JAXTRAJ_FAULT_AFTER_PARTS"


def _fault(written: int, stage: str = "journaled") -> None:
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    n, _, what = spec.partition(":")
    if not n.isdigit() or written != int(n):
        return
    if stage == "renamed" and what == "UNJOURNALED":
        os.kill(os.getpid(), signal.SIGKILL)
    if stage == "journaled" and what == "KILL":
        os.kill(os.getpid(), signal.SIGKILL)
    if stage == "journaled" and what == "INT":
        raise KeyboardInterrupt


def _journal_entries(parts: Path) -> dict:
    """The journal entries of every process in the folder ``parts``, by part
    file name (the last line of a journal cut by a kill is skipped)."""
    out = {}
    for j in sorted(Path(parts).glob("journal-p*.jsonl")):
        try:
            text = j.read_text()
        except OSError:
            continue
        for line in text.splitlines():
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(e, dict) and "file" in e:
                out[e["file"]] = e
    return out


class PartStore:
    """The part files and journals of one run, in ``folder/parts``.

    ``process`` and ``count`` are this process's index and the number of
    processes (1 without ``jax.distributed``); ``peer_timeout`` bounds the
    wait for the other processes' parts (seconds)."""

    def __init__(self, folder: Path, process: int = 0, count: int = 1, peer_timeout: float = 3600.0):
        self.folder = Path(folder) / "parts"
        self.folder.mkdir(parents=True, exist_ok=True)
        self.process, self.count, self.peer_timeout = int(process), int(count), float(peer_timeout)
        self.journal = self.folder / f"journal-p{self.process}.jsonl"
        self._calls = 0
        self.reused = 0  # chunks read from parts instead of computed
        self.recomputed = 0  # chunks whose part was present but truncated, corrupt or not journaled
        self.written = 0

    @staticmethod
    def clean(folder: Path) -> None:
        """Remove the temporary files of killed writers from ``folder/parts``
        (before any process of the run writes there)."""
        for tmp in (Path(folder) / "parts").glob("*.tmp"):
            with contextlib.suppress(OSError):
                tmp.unlink()

    @staticmethod
    def kept(folder: Path) -> int:
        """The finished parts in ``folder/parts`` that a resume can use: on disk
        and journaled, by any process (a part renamed but never journaled, by a
        kill between the two, is computed again, so it is not counted)."""
        parts = Path(folder) / "parts"
        return sum((parts / name).is_file() for name in _journal_entries(parts))

    def _entries(self) -> dict:
        """Journal entries of every process by part file name."""
        return _journal_entries(self.folder)

    def begin(self, name: str, rows: dict, fixed: dict, size: int, dtype: str, n_chunks: int,
              outputs: dict | None = None) -> "CallParts":
        """The parts of the next sweep call of this run (``outputs``: the kernel's, see :func:`fingerprint`)."""
        call = self._calls
        self._calls += 1
        fp = fingerprint(name, rows, fixed, size, dtype, outputs)
        return CallParts(self, call, fp, n_chunks)

    def recorded_size(self, name: str) -> int | None:
        """The chunk size the journal records for the next call (a resume keeps
        the chunking of the run it continues, whatever the budget says now)."""
        for e in self._entries().values():
            if e.get("call") == self._calls and e.get("name") == name:
                return int(e["size"])
        return None


class CallParts:
    """The part files of one sweep call."""

    def __init__(self, store: PartStore, call: int, fp: str, n_chunks: int):
        self.store, self.call, self.fp, self.n_chunks = store, call, fp, n_chunks

    def path(self, chunk: int) -> Path:
        return self.store.folder / f"c{self.call:04d}-{chunk:07d}.npz"

    def mine(self, chunk: int) -> bool:
        """Whether this process computes ``chunk``."""
        return chunk % self.store.count == self.store.process

    def load(self, chunk: int, rows: int, entries: dict | None = None) -> dict | None:
        """The outputs of ``chunk`` from its part, when it is journaled for this
        call and intact; ``None`` otherwise (it is then computed)."""
        p = self.path(chunk)
        e = (self.store._entries() if entries is None else entries).get(p.name)
        if not p.exists():
            return None
        ok = e is not None and e.get("fp") == self.fp and e.get("rows") == rows
        data = None
        if ok:
            try:
                data = p.read_bytes()
            except OSError:
                ok = False
        if ok and (len(data) != e.get("bytes") or hashlib.sha256(data).hexdigest() != e.get("sha256")):
            ok = False
        out = None
        if ok:
            try:
                out = _decode(data)
                ok = all(np.shape(v)[:1] == (rows,) for v in out.values())
            except (ValueError, OSError, KeyError, EOFError):
                ok = False
        if not ok:
            self.store.recomputed += 1
            return None
        self.store.reused += 1
        return out

    def save(self, chunk: int, start: int, stop: int, size: int, name: str, arrays: dict) -> None:
        """Write the outputs of ``chunk`` (rows ``start:stop``) atomically and journal them; a Ctrl-C or
        SIGTERM meanwhile is raised once the part is journaled (a signal inside ``np.savez`` had turned
        into a ZIP error, exit 2)."""
        with interrupts.deferred():
            self._save(chunk, start, stop, size, name, arrays)

    def _save(self, chunk: int, start: int, stop: int, size: int, name: str, arrays: dict) -> None:
        data = _encode(arrays)
        p = self.path(chunk)
        tmp = p.with_name(p.name + f".{os.getpid()}.tmp")
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, p)
        except OSError as exc:
            # a full disk: the cut file goes (it holds the space a resume needs) and the error names the part,
            # where a failed write names no file at all
            tmp.unlink(missing_ok=True)
            raise named(exc, p) from None
        fsync_dir(p.parent)
        _fault(self.store.written + 1, "renamed")
        line = json.dumps({"file": p.name, "call": self.call, "chunk": chunk, "start": start, "stop": stop,
                           "rows": stop - start, "size": size, "name": name, "fp": self.fp, "bytes": len(data),
                           "sha256": hashlib.sha256(data).hexdigest(), "process": self.store.process})
        try:
            with open(self.store.journal, "a") as fh:
                fh.write(line + "\n")
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:  # the part is on disk but not journaled: a resume computes it again
            raise named(exc, self.store.journal) from None
        self.store.written += 1
        _fault(self.store.written)

    def wait_for_peers(self, chunks: list[tuple[int, int]]) -> dict:
        """Read the chunks the other processes compute, waiting until each is
        journaled (``chunks``: (index, rows) of those not computed here)."""
        out: dict = {}
        deadline = time.monotonic() + self.store.peer_timeout
        pause = 0.02
        while True:
            entries = self.store._entries()
            for c, n in chunks:
                if c not in out and entries.get(self.path(c).name, {}).get("fp") == self.fp:
                    got = self.load(c, n, entries)
                    if got is not None:
                        out[c] = got
            if len(out) == len(chunks):
                return out
            if time.monotonic() > deadline:
                missing = [c for c, _ in chunks if c not in out]
                raise RuntimeError(f"sweep call {self.call}: chunks {missing[:5]} of the other processes did not "
                                   f"arrive within {self.store.peer_timeout:g} s (a process died?); rerun with "
                                   "--resume to continue")
            time.sleep(pause)
            pause = min(pause * 1.5, 0.5)
