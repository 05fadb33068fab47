"""The sweep runner: named parameter axes -> one compiled, vmapped call.

A study describes a batch as named columns (one row per parameter set) and a
kernel written for one row. :func:`run` applies ``jit(vmap(kernel))`` once, at
this outermost call, compiles it ahead of time for one fixed chunk shape, and
feeds the batch through it chunk by chunk (the ragged last chunk is padded to
the same shape, and the pad rows dropped), so that a sweep compiles exactly
once whatever its length or chunking. Parameters that are the same for every
row (``fixed``) are passed as traced arrays, never as static Python floats, so
that a new value does not recompile either.

The result is a tidy :class:`pandas.DataFrame`: the parameter columns followed
by the kernel's metrics.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from jaxtraj import compile_cache as _compile_cache
from jaxtraj import interrupts as _interrupts
from jaxtraj import memory as _memory
from jaxtraj import parts as _parts

__all__ = ["grid", "run", "python_loop", "SweepResult", "float_dtype"]


class SweepResult(NamedTuple):
    """A finished sweep: its table and how long compiling and running took."""

    table: pd.DataFrame
    compile_s: float
    run_s: float
    chunk: int
    n_chunks: int
    #: the memory estimate of one chunk's call (bytes, :mod:`jaxtraj.memory`)
    chunk_bytes: int = 0


def float_dtype(precision: str):
    """The JAX float dtype for ``"float64"`` or ``"float32"``.

    float64 needs ``jax_enable_x64``; without it JAX silently computes in
    float32, so asking for float64 with x64 off is an error here rather than a
    quiet downgrade (the study runner enables x64 explicitly first).
    """
    if precision == "float64":
        if not jax.config.jax_enable_x64:
            raise ValueError(
                "precision = 'float64' needs jax_enable_x64: call "
                "jax.config.update('jax_enable_x64', True) first (the study runner does)"
            )
        return jnp.float64
    if precision == "float32":
        return jnp.float32
    raise ValueError(f"precision = {precision!r}: must be one of 'float64', 'float32'")


def grid(axes: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Cartesian product of named 1-D axes, the last axis varying fastest."""
    if not axes:
        raise ValueError("axes: at least one sweep axis is needed")
    for name, values in axes.items():
        if np.ndim(values) != 1 or len(values) == 0:
            raise ValueError(f"axes.{name}: must be a non-empty 1-D array")
    mesh = np.meshgrid(*axes.values(), indexing="ij")
    return {name: m.reshape(-1) for name, m in zip(axes, mesh)}


def _as_batch(rows: dict, dtype) -> dict[str, np.ndarray]:
    out = {}
    for name, col in rows.items():
        col = np.asarray(col)
        out[name] = col.astype(np.int32) if np.issubdtype(col.dtype, np.integer) else col.astype(dtype)
    return out


def _as_fixed(fixed: dict | None, dtype) -> dict:
    # traced, never static: a new value does not recompile; integers (seeds) stay integers
    return {k: jnp.asarray(v, dtype=jnp.int32 if isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                           else dtype) for k, v in (fixed or {}).items()}


# traced and compiled executables by (kernel, chunk shape, column dtypes, fixed
# dtypes): a later sweep of the same kernel with new values or another length
# reuses them
_CACHE: dict = {}
_CACHE_MAX = 64


def _devices(devices) -> list:
    """The devices a sweep shards its batch over: all local ones (``None``),
    the first ``n`` (an int), or the given list."""
    local = jax.local_devices()
    if devices is None:
        return local
    if isinstance(devices, int) and not isinstance(devices, bool):
        if not 1 <= devices <= len(local):
            raise ValueError(f"devices = {devices}: must be an integer in [1, {len(local)}] (the local devices)")
        return local[:devices]
    devices = list(devices)
    if not devices:
        raise ValueError("devices: at least one device is needed")
    return devices


class _Entry:
    """One chunk shape of one kernel: traced (for the memory estimate), then compiled."""

    def __init__(self, traced):
        self.traced = traced
        self.estimate = _memory.estimate_jaxpr(traced.jaxpr)
        self.out_info = traced.out_info  # a dict of the kernel's metrics (keys sorted, as the call returns them)
        self.compiled = None

    def compile(self):
        if self.compiled is None:
            self.compiled = self.traced.lower().compile()
        return self.compiled


class _KeptEntry:
    """One chunk shape of a named kernel, traced at most once per machine
    (:func:`jaxtraj.compile_cache.program`): a repeated run loads it."""

    def __init__(self, call, need, out_info):
        self.compiled, self.estimate, self.out_info = call, need, out_info

    def compile(self):
        self.compiled.ready()  # compiled (or loaded from XLA's cache) here, in the sweep's compile time
        return self.compiled


def _entry(kernel, size: int, rows: dict, fixed: dict, devices: list):
    key = (
        kernel,
        size,
        tuple((k, str(v.dtype)) for k, v in rows.items()),
        tuple((k, str(v.dtype), v.shape) for k, v in fixed.items()),
        bool(jax.config.jax_enable_x64),
        tuple(d.id for d in devices),
    )
    if key not in _CACHE:
        if len(_CACHE) >= _CACHE_MAX:
            _CACHE.pop(next(iter(_CACHE)))
        vm = jax.vmap(kernel, in_axes=(0, None))
        example = {k: jax.ShapeDtypeStruct((size,), v.dtype) for k, v in rows.items()}
        name = _compile_cache.name_of(kernel)
        if name is not None and len(devices) == 1 and _compile_cache.active() is not None:
            # a named kernel on one device: its traced chunk is kept beside XLA's cache, so that a
            # repeated study or tune neither traces nor compiles (a sharded chunk is traced afresh)
            _CACHE[key] = _KeptEntry(*_compile_cache.program(f"sweep/{name}/{size}", vm, example, fixed,
                                                             outputs=True))
            return _CACHE[key]
        if len(devices) > 1:
            # the batch axis split over the devices, the fixed parameters replicated
            mesh = Mesh(np.array(devices), ("batch",))
            batch, rep = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
            batched = jax.jit(vm, in_shardings=(batch, rep), out_shardings=batch)
        else:
            batched = jax.jit(vm)
        _CACHE[key] = _Entry(batched.trace(example, fixed))
    return _CACHE[key]


def _compiled(entry):
    return entry.compile()


def _kernel_name(kernel) -> str:
    inner = getattr(kernel, "__wrapped_kernel__", kernel)
    return f"{getattr(inner, '__module__', '?')}.{getattr(inner, '__qualname__', type(inner).__name__)}"


def _plan(kernel, n: int, size: int, rows: dict, fixed: dict, devs: list, desc: str,
          row_size: str = "") -> tuple[int, _Entry]:
    """The chunk size that fits the memory budget, and its traced kernel.

    The host holds the whole table (its input and output columns, as many
    times as a study copies them: :data:`jaxtraj.memory.TABLE_COPIES`, measured); a chunk's device memory is
    the liveness estimate of its traced jaxpr (:mod:`jaxtraj.memory`). A
    table that cannot fit is refused; a chunk that cannot fit beside it is
    made smaller (the results do not depend on the chunk size)."""
    budget = _memory.budget()
    entry = _entry(kernel, size, rows, fixed, devs)
    out_avals = jax.tree.leaves(entry.out_info)
    per_row = _memory.table_row_bytes(sum(v.dtype.itemsize for v in rows.values())
                                      + sum(a.dtype.itemsize for a in out_avals))
    table = n * per_row
    if table > budget:
        _memory.check_fits(table, f"{desc}: a table of {n:,} rows x {len(rows) + len(out_avals)} columns",
                           f"the largest that fits is {_memory.largest_fitting(per_row, 0, budget):,} rows",
                           budget)
    if entry.estimate + table <= budget:
        return size, entry
    m = 2 * len(devs)  # as in run: a share of at least 2 rows per device
    least = _entry(kernel, m, rows, fixed, devs)
    if least.estimate + table > budget:
        # a table well within the budget leaves a row too large: fewer rows would not help
        advice = (f"no chunk of rows can fit; what sets a row's size: {row_size}" if row_size and 2 * table < budget
                  else "ask for fewer rows, or fewer steps (a longer dt, a shorter move)")
        _memory.check_fits(least.estimate + table, f"{desc}: {n:,} row{'s' * (n != 1)}, with "
                           f"{_memory.format_bytes(least.estimate)} for a chunk of {m} while it runs", advice, budget)
    # the estimate is close to linear in the chunk, with a fixed part (what all rows share)
    while entry.estimate + table > budget and size > m:
        slope = max((entry.estimate - least.estimate) / (size - m), 1.0)
        fits = m + int((budget - table - least.estimate) / slope) // m * m
        size = max(m, min(fits, size - m))
        entry = _entry(kernel, size, rows, fixed, devs)
    return size, entry


def _check_disk(folder, n: int, entry, desc: str) -> None:
    """Free disk for the parts and the tables assembled from them, before compiling."""
    import shutil

    per_row = sum(a.dtype.itemsize for a in jax.tree.leaves(entry.out_info))
    # the parts, then the table as Parquet and CSV (about 3x its binary size as text)
    need = 5 * n * per_row
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    if need > free:
        raise OSError(28, f"{desc}: the parts and tables of {n:,} rows need an estimated "
                          f"{_memory.format_bytes(need)} on disk, {_memory.format_bytes(free)} are free; the "
                          f"largest that fits is {free // (5 * per_row):,} rows", str(folder))


def run(
    kernel: Callable[[dict, dict], dict],
    rows: dict[str, np.ndarray],
    fixed: dict | None = None,
    *,
    chunk: int = 4096,
    precision: str = "float64",
    progress: bool = True,
    desc: str = "sweep",
    devices=None,
    row_size: str = "",
) -> SweepResult:
    """Evaluate ``kernel`` on every row of a batch.

    Args:
      kernel: ``kernel(row, fixed) -> metrics``, for one row: ``row`` and
        ``fixed`` map names to scalars, ``metrics`` maps names to scalars.
      rows: parameter columns of equal length (see :func:`grid`).
      fixed: parameters shared by all rows (traced, not static).
      chunk: rows per compiled call; the batch is cut into chunks of exactly
        this size (the last one padded), or one chunk if it is shorter. It
        is made smaller when a chunk would not fit the memory budget
        (:func:`jaxtraj.memory.budget`); a table that cannot fit is refused
        (``MemoryBudgetError``) before anything compiles.
      precision: ``"float64"`` or ``"float32"`` for float columns.
      progress: show a tqdm bar over the chunks.
      devices: shard each chunk's batch axis over these devices (default:
        all local devices; an int takes the first n). The chunk is rounded up
        to a multiple of their number. Results do not depend on it.
      row_size: what sets one row's size, in the caller's words (e.g. the
        study file's fields), named when even the least chunk cannot fit.

    Inside a study run (:mod:`jaxtraj.parts` active) every finished chunk is
    written as a part file at once, chunks already journaled are read back
    instead of computed (``--resume``), and with several processes each
    computes its share of the chunks.

    Returns:
      :class:`SweepResult` with one table row per input row. ``compile_s`` is
      close to 0 when an executable of the same kernel and chunk shape was cached;
      ``run_s`` includes reading back the parts a resumed run reuses.
    """
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk = {chunk!r}: must be an integer >= 1")
    dtype = float_dtype(precision)
    rows = _as_batch(rows, dtype)
    lengths = {len(c) for c in rows.values()}
    if len(lengths) != 1:
        raise ValueError(f"rows: columns must have equal lengths, got {sorted(lengths)}")
    n = lengths.pop()
    if n == 0:
        raise ValueError("rows: the batch is empty")
    fixed = _as_fixed(fixed, dtype)
    devs = _devices(devices)
    name = _kernel_name(kernel)
    store = _parts.active()
    size = min(chunk, n)
    recorded = store.recorded_size(name) if store is not None else None
    if recorded:
        size = recorded  # a resume keeps the chunking of the run it continues
    # every device gets the same share, and at least 2 rows: a batch of 1 is
    # compiled without its batch axis, and its float64 results differ in the last bits
    m = 2 * len(devs)
    size = -(-size // m) * m

    t0 = time.perf_counter()
    size, entry = _plan(kernel, n, size, rows, fixed, devs, desc, row_size)
    if recorded and size != recorded:
        # the chunks of the run resumed cannot be read as this run's chunks
        print(f"jaxtraj: note: {desc}: the run resumed computed chunks of {recorded:,} rows, and this one's are "
              f"{size:,} rows (they do not fit the memory budget now, or the device count changed); its finished "
              "chunks are computed again (resume with the budget and devices it ran under to keep them)",
              file=sys.stderr)
    n_chunks = -(-n // size)
    call = None
    if store is not None:
        _check_disk(store.folder, n, entry, desc)
        call = store.begin(name, rows, fixed, size, str(np.dtype(dtype)), n_chunks, entry.out_info)
    mine = [c for c in range(n_chunks) if call is None or call.mine(c)]
    got: dict = {}
    t_read = time.perf_counter()
    for c in mine if call is not None else ():
        part = call.load(c, min(size, n - c * size))
        if part is not None:
            got[c] = part
    read_s = time.perf_counter() - t_read  # a resume's parts read back: run time, not compile time
    compiled = _compiled(entry) if len(got) < len(mine) else None
    compile_s = time.perf_counter() - t0 - read_s

    out_info = entry.out_info
    names = list(out_info)
    columns = {k: np.empty(n, dtype=out_info[k].dtype) for k in names}
    t0 = time.perf_counter()
    bar = tqdm(total=n, desc=desc, unit="row", disable=not progress, leave=False)
    for c in mine:
        _interrupts.checkpoint()  # a Ctrl-C Python swallowed stops the run here, its finished chunks kept
        start, stop = c * size, min((c + 1) * size, n)
        if c in got:
            out = got.pop(c)
        else:
            piece = {}
            for k, col in rows.items():
                part = col[start:stop]
                if stop - start < size:  # pad with the last row: same shape, same compile
                    part = np.concatenate([part, np.repeat(part[-1:], size - (stop - start))])
                piece[k] = part
            out = {k: np.asarray(v)[: stop - start] for k, v in jax.device_get(compiled(piece, fixed)).items()}
            if call is not None:
                call.save(c, start, stop, size, name, out)
        for k in names:
            columns[k][start:stop] = out[k]
        bar.update(stop - start)
    if call is not None and len(mine) < n_chunks:
        others = [(c, min(size, n - c * size)) for c in range(n_chunks) if not call.mine(c)]
        for c, out in call.wait_for_peers(others).items():
            for k in names:
                columns[k][c * size:min((c + 1) * size, n)] = out[k]
            bar.update(min(size, n - c * size))
    bar.close()
    run_s = time.perf_counter() - t0 + read_s

    table = pd.DataFrame({**rows, **columns})
    return SweepResult(table, compile_s, run_s, size, n_chunks, entry.estimate)


def python_loop(kernel: Callable[[dict, dict], dict], rows: dict, fixed: dict | None = None,
                precision: str = "float64") -> pd.DataFrame:
    """The same table by a plain Python loop over rows (a reference for tests)."""
    dtype = float_dtype(precision)
    rows = _as_batch(rows, dtype)
    fixed = _as_fixed(fixed, dtype)
    n = len(next(iter(rows.values())))
    recs = []
    for i in range(n):
        out = kernel({k: jnp.asarray(v[i]) for k, v in rows.items()}, fixed)
        recs.append({k: np.asarray(v).item() for k, v in out.items()})
    metrics = {k: np.array([r[k] for r in recs]) for k in recs[0]}
    return pd.DataFrame({**rows, **metrics})

