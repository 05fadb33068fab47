"""Compile once per machine: JAX's persistent compilation cache for the CLI
and the studies, and a note on stderr while a long compile runs.

Most of a single CLI answer's wall time is XLA compiling the kernels
(``jaxtraj optimize`` runs for milliseconds after seconds of compiling).
With the cache on, a repeated call with the same shapes and static options
loads the compiled executables from disk instead. The cache is keyed by the
program (its HLO), the compile options, the device and the jax/jaxlib
versions, so an entry is never reused for a different computation, and a
loaded executable computes bit for bit what a fresh compile would.

Where the cache lives:

* ``$JAXTRAJ_CACHE_DIR`` if set (``off``, ``0``, ``none`` or an empty value
  turn the cache off);
* else ``$XDG_CACHE_HOME/jaxtraj/xla``, or ``~/.cache/jaxtraj/xla``.

``--no-cache`` on any subcommand turns it off for that call. A folder that
cannot be created or written turns it off with a one-line note (the answer
is the same, only slower). Entries are small (a few hundred kB per
subcommand); deleting the folder is always safe. Each entry is written
whole (a temporary file renamed), and one cut short by a kill is replaced
at the next compile (:func:`_atomic_xla_entries`).

XLA's cache still needs the program, so a repeated call still traces and
lowers it, and tracing a vmapped optimiser's while loops takes seconds on
its own. :func:`program` therefore also keeps the traced program, as a
serialised :mod:`jax.export` module in ``export/`` beside XLA's entries,
keyed by its name, its argument shapes and dtypes, the jax, jaxlib, optax,
NumPy and jaxtraj versions, the x64 and PRNG flags and a digest of jaxtraj's
source files (so that an edited kernel is traced afresh), with its memory
estimate. A repeated answer then loads it and compiles it from XLA's cache
without tracing anything. The sweeps do the same for a kernel with a name
(:func:`named`: the builder's kernels, tune's, search_vs_gradient's and the
sensitivity kind's), on one device: a repeated ``jaxtraj study`` or
``jaxtraj tune`` loads its chunk programs.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import pickle
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

ENV_VAR = "JAXTRAJ_CACHE_DIR"
OFF = ("", "0", "off", "none", "no", "false")
#: a compile running longer than this [s] is announced on stderr
ANNOUNCE_AFTER = 1.0
_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"  # jax._src.dispatch.BACKEND_COMPILE_EVENT
_CACHE_HIT = "/jax/compilation_cache/cache_hits"  # jax._src.compiler


def default_folder() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxtraj" / "xla"


def folder(no_cache: bool = False) -> Path | None:
    """The cache folder this call would use, or None when the cache is off."""
    if no_cache:
        return None
    env = os.environ.get(ENV_VAR)
    if env is not None:
        return None if env.strip().lower() in OFF else Path(env).expanduser()
    return default_folder()


_ACTIVE: list[Path] = []  # the folder enable() turned on in this process


def enable(no_cache: bool = False) -> Path | None:
    """Turn the persistent cache on for this process (before anything
    compiles: JAX decides once, at its first compile, whether a cache is in
    use). Returns the folder, or None when the cache stays off."""
    path = folder(no_cache)
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK | os.X_OK):
            raise PermissionError(13, "not writable", str(path))
    except OSError as exc:
        print(f"jaxtraj: note: compilation cache off: {path}: {exc.strerror or exc} (set ${ENV_VAR} to another "
              "folder)", file=sys.stderr)
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    # every compile is kept, not only those over JAX's default 1 s: an answer
    # is a dozen compiles of a fraction of a second each
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _atomic_xla_entries()
    _sweep_temporaries(path)
    _ACTIVE[:] = [path]
    return path


def _atomic_xla_entries() -> bool:
    """Make XLA's cache entries whole or absent, and mend a damaged one.

    JAX writes an entry in place and never writes over one that exists, so an
    entry cut short (a process killed as it wrote) stayed: every later call
    warned "Error reading persistent compilation cache entry", compiled
    afresh and kept the damaged file. Here the file cache JAX makes is one
    whose ``put`` writes a temporary file and renames it (as :func:`_write`),
    over an entry already there (JAX puts only after a miss or a failed read
    and a compile), with a one-line note where that entry was damaged, and
    JAX's two-line warning of the failed read is left out. Reads are JAX's
    own, at no extra cost. A size-limited cache (``jax_compilation_cache_max_size``)
    or one that checks its contents keeps JAX's own writes and warning. Reaches
    into ``jax._src`` (the cache has no public hook): where that is not as
    expected, JAX's cache is left as it is and False returned."""
    try:
        from jax._src import compilation_cache as cc
        from jax._src import lru_cache
    except ImportError:
        return False
    make = getattr(cc, "get_file_cache", None)
    if make is None or not hasattr(lru_cache, "LRUCache") or not hasattr(cc, "decompress_executable"):
        return False
    if getattr(make, "jaxtraj_atomic", False):
        if getattr(getattr(cc, "_cache", None), "jaxtraj_mends", False):
            _quiet_failed_reads()  # again: a caller's warnings.catch_warnings block (pytest's) restores filters
        return True

    class AtomicEntries(lru_cache.LRUCache):
        def put(self, key: str, value: bytes) -> None:
            if not key:
                raise ValueError("key cannot be empty")
            entry = Path(str(self.path)) / f"{key}{lru_cache._CACHE_SUFFIX}"
            if entry.exists():
                # JAX puts after a miss or a failed read: written over either way (the same program, just
                # compiled; another process's entry put meanwhile is as good), said where it was damaged
                try:
                    cc.decompress_executable(entry.read_bytes())
                except Exception:
                    print(f"jaxtraj: note: compilation cache: replaced a damaged entry ({entry.name})",
                          file=sys.stderr)
            _write(entry, value)

    AtomicEntries.jaxtraj_mends = True

    def get_file_cache(path):
        made = make(path)
        # a plain cache only: JAX's size-limited one keeps its own locked bookkeeping, and its contents check
        # (VerificationCache) its own writes; those keep JAX's warning too, as nothing mends their entries
        if made is not None and type(made[0]) is lru_cache.LRUCache and not made[0].eviction_enabled:
            made[0].__class__ = AtomicEntries
            _quiet_failed_reads()
        return made

    get_file_cache.jaxtraj_atomic = True
    cc.get_file_cache = get_file_cache
    return True


def _quiet_failed_reads() -> None:
    """JAX's two-line warning of a failed read, left out where the cache in use mends the entry at its next
    put and says so in one line."""
    warnings.filterwarnings("ignore", message="Error reading persistent compilation cache entry",
                            category=UserWarning)


def _sweep_temporaries(folder: Path, older_than: float = 3600.0) -> None:
    """Remove the temporary files of writers killed before their rename (:func:`_write`), an hour old or
    more (a younger one may be another process's write in progress)."""
    now = time.time()
    for sub in (folder, folder / "export"):
        for tmp in sub.glob(".*.tmp"):
            try:
                if now - tmp.stat().st_mtime > older_than:
                    tmp.unlink()
            except OSError:
                pass


def active() -> Path | None:
    """The folder of the cache this process uses (None: off)."""
    return _ACTIVE[0] if _ACTIVE else None


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 of jaxtraj's own source files: an edited kernel keys afresh."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _key(name: str, in_tree, avals) -> str:
    import jax
    import jaxlib
    import numpy
    import optax

    import jaxtraj

    # everything that shapes a traced program: jaxtraj's sources and the libraries it traces through
    text = json.dumps([name, str(in_tree), [(tuple(a.shape), str(a.dtype)) for a in avals], jax.__version__,
                       jaxlib.__version__, optax.__version__, numpy.__version__, jaxtraj.__version__,
                       bool(jax.config.jax_enable_x64), jax.default_backend(), source_digest(),
                       # the PRNG flags change what a kernel that makes keys traces
                       str(jax.config.jax_default_prng_impl), bool(jax.config.jax_threefry_partitionable)])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


#: the attribute a kernel's program name is kept in (:func:`named`)
NAME_ATTR = "__jaxtraj_program__"


def named(fn, name: str):
    """``fn`` with the program name :func:`jaxtraj.sweep.run` keeps its traced
    chunk under (:func:`program`). The name must hold everything static that
    ``fn`` closes over: two kernels of one name are one program."""
    setattr(fn, NAME_ATTR, name)
    return fn


def name_of(fn) -> str | None:
    """The program name :func:`named` gave ``fn``, or None."""
    return getattr(fn, NAME_ATTR, None)


def program(name: str, fn, *args, estimate: bool = True, outputs: bool = False):
    """``fn(*args)`` compiled, traced at most once per machine: returns
    ``(call, need)`` where ``call(*args)`` runs it on arrays of the same
    shapes and ``need`` is its memory estimate in bytes
    (:func:`jaxtraj.memory.estimate_jaxpr`; None with ``estimate=False``).
    With ``outputs=True``, ``(call, need, out_info)``: ``out_info`` is the
    pytree of the outputs' :class:`jax.ShapeDtypeStruct`.

    ``args`` are pytrees of arrays or :class:`jax.ShapeDtypeStruct`;
    ``name`` names the program among jaxtraj's (with its static options,
    e.g. ``optimize/lbfgs/symmetric``). With the cache on, the traced
    program is kept as a :mod:`jax.export` module (see the module
    docstring); without it, or where serialisation is not available, it is
    traced and compiled here as ``jax.jit(fn)`` would."""
    import jax

    leaves, in_tree = jax.tree.flatten(args)
    avals = [jax.ShapeDtypeStruct(jax.numpy.shape(x), jax.numpy.result_type(x)) for x in leaves]
    folder = active()
    key = (_key(name, in_tree, avals), folder, estimate)
    if key not in _PROGRAMS:  # else this process has it already (as jax.jit's own cache would)
        _PROGRAMS[key] = _program(name, key, fn, args, avals, in_tree, folder, estimate)
    call, need, out_info = _PROGRAMS[key]
    return (call, need, out_info) if outputs else (call, need)


def _program(name, key, fn, args, avals, in_tree, folder, estimate):
    import jax

    from jaxtraj import memory

    if folder is None:
        traced = jax.jit(fn).trace(*args)
        need = memory.estimate_jaxpr(traced.jaxpr) if estimate else None
        return _lazy(lambda: traced.lower().compile(), lambda c, a: c(*a)), need, traced.out_info

    got = {}

    def flat(*xs):
        out, got["tree"] = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
        return out

    path = folder / "export" / key[0]
    exp = meta = None
    try:
        exp = jax.export.deserialize(bytearray((path.with_suffix(".bin")).read_bytes()))
        meta = pickle.loads(path.with_suffix(".meta").read_bytes())
    except (OSError, ValueError, EOFError, pickle.UnpicklingError, ImportError):
        exp = meta = None  # absent or unreadable: trace afresh and rewrite it
    if exp is None or (estimate and meta.get("need") is None):
        jitted = jax.jit(flat)
        traced = jitted.trace(*avals)
        need = memory.estimate_jaxpr(traced.jaxpr) if estimate else None
        exp = jax.export.export(jitted)(*avals)  # reuses the trace above
        meta = {"need": need, "out_tree": got["tree"]}
        try:
            _write(path.with_suffix(".bin"), exp.serialize())
            _write(path.with_suffix(".meta"), pickle.dumps(meta))
        except (OSError, ImportError, TypeError, pickle.PicklingError):
            pass  # not kept: the next call traces again, with the same result
    out_tree = meta["out_tree"]
    out_info = jax.tree.unflatten(out_tree, [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exp.out_avals])

    def run(*xs):
        return exp.call(*xs)

    run.__name__ = run.__qualname__ = name.split("/")[0]  # what the compile notice names
    return (_lazy(lambda: jax.jit(run).lower(*avals).compile(),
                  lambda c, a: jax.tree.unflatten(out_tree, c(*jax.tree.leaves(a)))), meta["need"], out_info)


_PROGRAMS: dict = {}  # program()'s results in this process, by key

def _lazy(compile_, run):
    """A call that compiles at its first use (or at ``call.ready()``): a
    caller checks the memory estimate before anything compiles."""
    compiled = []

    def ready():
        if not compiled:
            compiled.append(compile_())
        return compiled[0]

    def call(*args):
        return run(ready(), args)

    call.ready = ready
    return call


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # a name of its own per write (two threads of one process may put one key); one a kill leaves behind is
    # swept by enable() after an hour
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)  # atomic: a concurrent reader sees the old file or the new one
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


#: names of the inner functions that kernels are traced from, which say nothing to a user
_GENERIC_NAMES = frozenset({"go", "one", "f", "fn", "fun", "wrapped", "inner", "kernel", "body", "step", "run"})


class CompileNotice:
    """While registered, a backend compile that runs longer than
    ``after`` seconds says ``compiling NAME ...`` on ``stream`` and, when it
    ends, how long it took (or that it was loaded from the cache). Uses
    :mod:`jax.monitoring`'s start and duration events of XLA's compile.

    By default it speaks only when ``stream`` is a terminal, as progress
    bars do: a script or a pipe that reads stderr gets the answer's own
    lines (an error stays one line)."""

    def __init__(self, stream=None, after: float = ANNOUNCE_AFTER, always: bool = False):
        self.stream, self.after = stream, after
        stream = stream or sys.stderr
        self.enabled = always or bool(getattr(stream, "isatty", lambda: False)())
        self._timers: dict[int, tuple[threading.Timer, list]] = {}
        self._hits: dict[int, bool] = {}
        self._lock = threading.Lock()

    def _say(self, text: str) -> None:
        stream = self.stream or sys.stderr
        print(text, file=stream, flush=True)

    def _start(self, event, value, **kwargs) -> None:
        if event != _BACKEND_COMPILE:
            return
        said = []
        name = str(kwargs.get("fun_name", ""))
        name = name[4:-1] if name.startswith("jit(") and name.endswith(")") else name
        if not name.isidentifier() or name in _GENERIC_NAMES:
            name = ""  # "compiling <lambda>" tells a user nothing: the step around it says what runs

        def announce():
            said.append(time.monotonic())
            self._say(f"jaxtraj: compiling {name or 'a kernel'} ...")

        timer = threading.Timer(self.after, announce)
        timer.daemon = True
        with self._lock:
            self._timers[threading.get_ident()] = (timer, said)
        timer.start()

    def _end(self, event, duration, **kwargs) -> None:
        if event != _BACKEND_COMPILE:
            return
        with self._lock:
            timer, said = self._timers.pop(threading.get_ident(), (None, None))
        if timer is None:
            return
        timer.cancel()
        if said:
            hit = self._hits.pop(threading.get_ident(), False)
            self._say(f"jaxtraj: {'loaded from the compilation cache' if hit else 'compiled'} in {duration:.1f} s")

    def _event(self, event, **kwargs) -> None:
        if event == _CACHE_HIT:
            self._hits[threading.get_ident()] = True

    def __enter__(self):
        if not self.enabled:
            return self
        import jax.monitoring as mon

        mon.register_scalar_listener(self._start)
        mon.register_event_duration_secs_listener(self._end)
        mon.register_event_listener(self._event)
        return self

    def __exit__(self, *exc):
        if not self.enabled:
            return False
        import jax.monitoring as mon

        mon.unregister_scalar_listener(self._start)
        mon.unregister_event_duration_listener(self._end)
        mon.unregister_event_listener(self._event)
        with self._lock:
            timers, self._timers = list(self._timers.values()), {}
        for timer, _ in timers:
            timer.cancel()
        return False
