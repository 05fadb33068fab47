r"""The memory budget of a run, estimated before anything compiles.

A sweep at scale fails late and badly when it does not fit: XLA compiles for
minutes, then the allocator (or the kernel's OOM killer) stops the process
with nothing written. This module answers the question first, on the host,
from shapes alone:

* **what may be used**: :func:`available_bytes` (``MemAvailable`` of
  ``/proc/meminfo``, capped by a cgroup memory limit, as in a container or a
  batch job) and the **budget** a run is held to, :func:`default_budget`
  (:data:`DEFAULT_SHARE` of the available memory; the ``JAXTRAJ_MEMORY_BUDGET``
  environment variable or ``--memory-budget``, a size such as ``4G``, override
  it, see :func:`parse_size`). :func:`use` sets the budget for a block of code
  and :func:`budget` reads the innermost one.
* **what a run needs**: :func:`estimate` (and :func:`estimate_jaxpr`), the
  peak live bytes of evaluating a function, from a liveness walk of its
  jaxpr. It only traces (``jax.make_jaxpr``): nothing compiles and no array
  is allocated, so a problem of a terabyte is estimated in milliseconds.
  :func:`compiled_bytes` reads what XLA reports once a function *has* been
  compiled, to check the estimate against.
* **what to do about it**: :func:`largest_fitting` picks a chunk (the largest
  number of rows whose cost fits), and :func:`check_fits` refuses a run that
  cannot fit, with one line that says by how much and what would fit
  (:class:`MemoryBudgetError`).

The estimate is an *upper-bound model without XLA fusion*: every
intermediate value of the jaxpr is a separate buffer (rounded up to XLA's
64-byte alignment), kept from the equation that makes it until its last use,
in program order. XLA fuses elementwise chains, reuses buffers and updates
loop carries in place, so what it really allocates is usually less (a chain
``sin(x) * 2`` is estimated at 1.5x XLA's figure, small batches of scalar
work at a few times it). What the jaxpr does not show is added from measurements on CPU:
the scratch of cumulative reductions, of LAPACK calls (``eig``, ``svd``,
...) and of batched scatters (:data:`_SCRATCH`), and the state of loops and
branches. It can still come out a little under: XLA's scheduler may reorder
independent work so that more is live at once than in program order (the
closed loop with margins of this repo, 8 rows: 0.89 of XLA's figure; 512 or
4096 rows: 1.01). Against :func:`compiled_bytes` (stop 42, 64 rows of 16
starts each): the subsection search's optimum 1.31, the Adam optimum 1.65
and the L-BFGS one 1.56 (0.32 and 0.61 while the exact peaks' gradient was
a pad per coefficient, ``profile._scalars``; docs/faults.md, case 150).
Adam's is 1.75 since stop 44, where it ranks its iterates from the next
step's pass (:func:`jaxtraj.gradient.minimize`); L-BFGS's 1.92
since stop 43's line search, :mod:`jaxtraj.linesearch`, whose program takes
2.11 MB where it took 2.77. Two solver programs came out under: the refined
grid's optimum (8 rows) 0.82, and the tuning's L-BFGS descent through the
closed loop with the EKF (2 starts of 256 seeds) 0.70, measured before
that line search. Use it to choose and to refuse, with the
headroom of :data:`DEFAULT_SHARE`, not as an exact figure.

Only the standard library, numpy and jax are imported.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import os
import re
from typing import Iterator

import numpy as np

# JAX's jaxpr classes, loaded by the estimates (_load_jax): budgets and sizes need no JAX, so that the CLI
# declares its --memory-budget flag without importing it
ClosedJaxpr = DropVar = Jaxpr = Literal = Var = None


def _load_jax():
    global ClosedJaxpr, DropVar, Jaxpr, Literal, Var
    if Var is None:
        from jax.extend.core import ClosedJaxpr, DropVar, Jaxpr, Literal, Var

__all__ = ["DEFAULT_SHARE", "ENV_VAR", "MemoryBudgetError", "available_bytes", "budget_source", "default_budget",
           "parse_size", "format_bytes", "budget", "use", "estimate", "estimate_jaxpr", "compiled_bytes", "check_fits",
           "largest_fitting", "pinned", "TABLE_COPIES", "table_row_bytes"]

#: share of the available memory a run is allowed by default
DEFAULT_SHARE = 0.5
#: environment variable that overrides the default budget (a size string)
ENV_VAR = "JAXTRAJ_MEMORY_BUDGET"
#: copies of a sweep's table (its input and output columns) that a study holds on the host at its peak: the
#: chunks, the table assembled from them, the DataFrame, the study's derived tables, the writer's Arrow copy
#: and a figure's points. Measured as the growth of the peak resident memory against a small run of the same
#: study: 7.1 raw tables for split_sweep (1.5M rows of 6 values) and 5.4 for a tracking sweep (400k rows of
#: 15; docs/faults.md, case 139). The budget had counted 1.8 (the inputs once, the outputs twice), and a run
#: it accepted used 4x the memory it was given
TABLE_COPIES = 8


def table_row_bytes(value_bytes: int) -> int:
    """The host memory a sweep's table takes per row, ``value_bytes`` a row's input and output values."""
    return TABLE_COPIES * value_bytes


class MemoryBudgetError(ValueError):
    """A run whose estimated memory is over the budget (raised before it compiles)."""


# ---------------------------------------------------------------------------
# what may be used

_CGROUP = "/sys/fs/cgroup"


def _read(path: str) -> str | None:
    try:
        with open(path) as f:
            return f.read()
    except (OSError, UnicodeDecodeError):
        return None


def _read_int(path: str) -> int | None:
    text = _read(path)
    if text is None:
        return None
    text = text.strip()
    return int(text) if text.isdigit() else None  # "max" (v2: no limit) -> None


def _stat(path: str, key: str) -> int:
    for line in (_read(path) or "").splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0] == key and parts[1].isdigit():
            return int(parts[1])
    return 0


def _meminfo_available(path: str = "/proc/meminfo") -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes (None when absent)."""
    for line in (_read(path) or "").splitlines():
        if line.startswith("MemAvailable:"):
            parts = line.split()
            if len(parts) >= 2 and parts[1].isdigit():
                scale = 1024 if len(parts) < 3 or parts[2].lower() == "kb" else 1
                return int(parts[1]) * scale
    return None


def _cgroup_dirs(base: str, self_cgroup: str, controller: str | None) -> list[str]:
    """The cgroup directories whose limit applies to this process: the mount
    ``base`` (what a container sees) and every group below it down to this
    process's own (from ``/proc/self/cgroup``: ``0::/path`` for v2,
    ``N:memory:/path`` for v1), where they exist."""
    dirs = [base]
    for line in (_read(self_cgroup) or "").splitlines():
        parts = line.strip().split(":", 2)
        if len(parts) != 3:
            continue
        ok = (parts[0] == "0" and parts[1] == "") if controller is None else (controller in parts[1].split(","))
        if ok:
            d = base
            for piece in [x for x in parts[2].split("/") if x]:
                d = os.path.join(d, piece)
                if os.path.isdir(d):
                    dirs.append(d)
            break
    return dirs


def _cgroup_room(root: str = _CGROUP, self_cgroup: str = "/proc/self/cgroup") -> int | None:
    """Bytes left under the tightest cgroup memory limit (None: no limit).

    Usage counts the page cache, most of which the kernel reclaims before it
    kills anything, so the inactive file pages are taken off it (as
    ``docker stats`` does)."""
    rooms = []
    for d in _cgroup_dirs(root, self_cgroup, None):  # v2
        limit = _read_int(os.path.join(d, "memory.max"))  # "max": no limit
        used = _read_int(os.path.join(d, "memory.current"))
        if limit is not None and used is not None:
            used -= min(used, _stat(os.path.join(d, "memory.stat"), "inactive_file"))
            rooms.append(limit - used)
    for d in _cgroup_dirs(os.path.join(root, "memory"), self_cgroup, "memory"):  # v1
        limit = _read_int(os.path.join(d, "memory.limit_in_bytes"))
        used = _read_int(os.path.join(d, "memory.usage_in_bytes"))
        if limit is not None and used is not None and limit < 2**60:  # v1 "no limit" is a huge number
            used -= min(used, _stat(os.path.join(d, "memory.stat"), "total_inactive_file"))
            rooms.append(limit - used)
    return max(0, min(rooms)) if rooms else None


def _sysconf_available() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_AVPHYS_PAGES"))
    except (AttributeError, ValueError, OSError, TypeError):
        return None


def available_bytes() -> int:
    """Memory this process may still use, in bytes; never raises.

    ``MemAvailable`` of ``/proc/meminfo`` (Linux; else free physical pages
    from ``os.sysconf``), capped by the room left under a cgroup memory limit
    (v2 ``memory.max - memory.current``, v1 ``memory.limit_in_bytes -
    memory.usage_in_bytes``) where one is set and is smaller. 0 when nothing
    can be read."""
    try:
        avail = _meminfo_available()
        if avail is None:
            avail = _sysconf_available()
        room = _cgroup_room()
        vals = [x for x in (avail, room) if x is not None]
        return max(0, min(vals)) if vals else 0
    except Exception:  # a budget must never be the thing that crashes a run
        return 0


def default_budget() -> int:
    """The budget when none is set with :func:`use`: ``JAXTRAJ_MEMORY_BUDGET``
    (a size string, see :func:`parse_size`) if set, else
    :data:`DEFAULT_SHARE` of :func:`available_bytes` (at least 1 byte)."""
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        return parse_size(env, name=ENV_VAR)
    return max(1, int(DEFAULT_SHARE * available_bytes()))


# ---------------------------------------------------------------------------
# sizes

_UNITS = {"": 0, "K": 1, "M": 2, "G": 3, "T": 4, "P": 5}
_SIZE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)(?:[eE]([+-]?\d+))?\s*(?:([KMGTP])I?B?|B)?\s*$", re.IGNORECASE)
_ALLOWED = "must be a size such as 512M, 4G or 1.5GiB (bytes, K, M, G, T, P; binary multiples), > 0"
#: the largest budget taken: 2**63 - 1 bytes (8 EiB), the widest count of bytes a size holds; far
#: beyond any machine, where 1e308 had printed as a 300-digit figure
MAX_SIZE = 2**63 - 1


def parse_size(text, name: str = "--memory-budget") -> int:
    """A size in bytes from ``"4G"``, ``"4GB"``, ``"4GiB"``, ``"512M"``,
    ``"100k"``, ``"1.5G"``, ``"1e9"`` or plain bytes ``"1000000"`` (a
    number is taken as bytes).

    Multiples are binary whatever the spelling: K, KB and KiB are all
    2**10, M/MB/MiB 2**20, G/GB/GiB 2**30, T/TB/TiB 2**40, P/PB/PiB 2**50
    (case does not matter). A fraction of a byte is dropped. Zero, negative
    or malformed input raises :class:`ValueError` with one line naming
    ``name``, the value and what is allowed."""
    if isinstance(text, bool):
        n = 0
    elif isinstance(text, (int, np.integer)):
        n = int(text)
    elif isinstance(text, (float, np.floating)):
        n = int(text) if math.isfinite(text) else 0
    else:
        m = _SIZE.match(text) if isinstance(text, str) else None
        if m is None:
            raise ValueError(f"{name} = {text!r}: {_ALLOWED}")
        number, exp, unit = m.groups()
        value = float(f"{number}e{exp or 0}") * 1024 ** _UNITS[(unit or "").upper()]
        n = int(value) if math.isfinite(value) else 0
    if n <= 0:
        raise ValueError(f"{name} = {text!r}: {_ALLOWED}")
    if n > MAX_SIZE:
        raise ValueError(f"{name} = {text!r}: at most 2**63 - 1 bytes (8 EiB)")
    return n


def format_bytes(n) -> str:
    """``n`` bytes in binary units to about 3 figures: ``"900 B"``,
    ``"12.0 KiB"``, ``"512 MiB"``, ``"1.50 GiB"``."""
    n = int(n)
    sign, x = ("-" if n < 0 else ""), float(abs(n))
    if x < 1024:
        return f"{sign}{int(x)} B"
    for unit in ("KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        x /= 1024
        if x < 1024 or unit == "EiB":
            break
    digits = 2 if x < 10 else 1 if x < 100 else 0
    return f"{sign}{x:.{digits}f} {unit}"


# ---------------------------------------------------------------------------
# the current budget

_BUDGET: contextvars.ContextVar[int | None] = contextvars.ContextVar("jaxtraj_memory_budget", default=None)
#: where a :func:`use` block's budget came from, when it pins the default or the environment's for a run
_SOURCE: contextvars.ContextVar[str | None] = contextvars.ContextVar("jaxtraj_memory_budget_source", default=None)


def budget() -> int:
    """The active budget in bytes: the innermost :func:`use`, else
    :func:`default_budget`."""
    b = _BUDGET.get()
    return default_budget() if b is None else b


def pinned() -> int | None:
    """The budget of the innermost :func:`use` block, or None outside one."""
    return _BUDGET.get()


def budget_source() -> str:
    """Where :func:`budget` comes from, as a refusal names it: a :func:`use`
    block (``--memory-budget`` in the CLI), ``JAXTRAJ_MEMORY_BUDGET``, or the
    default share of the available memory."""
    if _BUDGET.get() is not None:
        return _SOURCE.get() or "set by --memory-budget or memory.use"
    if os.environ.get(ENV_VAR, "").strip():
        return f"set by {ENV_VAR}; --memory-budget overrides it"
    return f"--memory-budget, default {DEFAULT_SHARE:.0%} of the available memory"


@contextlib.contextmanager
def use(nbytes, source: str | None = None) -> Iterator[int]:
    """``with use("4G"):`` (or bytes) sets the budget :func:`budget` returns
    inside the block (nested blocks: the innermost wins; per thread/task, as
    a :mod:`contextvars` variable). Yields the budget in bytes. ``source``
    is what :func:`budget_source` says inside it (a run that pins the
    default budget names the default, not ``--memory-budget``)."""
    b = parse_size(nbytes, name="memory budget")
    token, named = _BUDGET.set(b), _SOURCE.set(source)
    try:
        yield b
    finally:
        _BUDGET.reset(token)
        _SOURCE.reset(named)


# ---------------------------------------------------------------------------
# what a run needs


def _var_bytes(v) -> int:
    """Bytes of a jaxpr variable's buffer: prod(shape) * itemsize, rounded
    up to :data:`_ALIGN`; 0 for literals, dropped outputs, tokens and
    anything without a shape."""
    if isinstance(v, (Literal, DropVar)) or not isinstance(v, Var):
        return 0
    aval = v.aval
    shape, dtype = getattr(aval, "shape", None), getattr(aval, "dtype", None)
    if shape is None or dtype is None:
        return 0
    try:
        size = math.prod(int(d) for d in shape)
    except (TypeError, ValueError):  # a symbolic dimension
        return 0
    itemsize = getattr(dtype, "itemsize", None)
    if itemsize is None:
        try:
            itemsize = np.dtype(dtype).itemsize
        except TypeError:
            return 0
    n = size * int(itemsize)
    return -(-n // _ALIGN) * _ALIGN


#: buffers are counted in multiples of this many bytes (XLA's CPU runtime
#: aligns each buffer to 64 bytes; a scalar costs 64, not 8)
_ALIGN = 64

#: scratch that XLA's lowering of a primitive allocates and the jaxpr does
#: not show, as a multiple of the bytes of its operands (measured on CPU with
#: jax 0.10: cumulative reductions lower to a parallel prefix, LAPACK calls
#: copy their operand and take a workspace)
_SCRATCH = {"cumsum": 2, "cumprod": 2, "cummax": 2, "cummin": 2, "cumlogsumexp": 2,
            "eig": 8, "svd": 4, "schur": 2, "hessenberg": 2, "qr": 2, "lu": 2, "cholesky": 2,
            "eigh": 2, "triangular_solve": 1}


def _scratch(eqn) -> int:
    """Bytes of :data:`_SCRATCH`, and the index rows a batched scatter
    materialises (its batching dimensions made explicit, in int64)."""
    name = eqn.primitive.name
    extra = _SCRATCH.get(name, 0) * _bytes(eqn.invars)
    if name.startswith("cum") and "axis" in eqn.params and extra:
        # the parallel prefix pads the scanned axis to a power of 2
        shape = getattr(getattr(eqn.invars[0], "aval", None), "shape", ())
        n = int(shape[eqn.params["axis"]]) if shape else 1
        extra = extra * (1 << max(0, n - 1).bit_length()) // max(n, 1)
    if name.startswith("scatter") and len(eqn.invars) >= 2:
        dn = eqn.params.get("dimension_numbers")
        shape = getattr(getattr(eqn.invars[1], "aval", None), "shape", None)
        if shape:
            rows = math.prod(int(d) for d in shape[:-1])
            cols = int(shape[-1]) + len(getattr(dn, "operand_batching_dims", ()) or ())
            extra += rows * cols * 8
    return extra


def _sub_jaxprs(value) -> Iterator[Jaxpr | ClosedJaxpr]:
    """Jaxprs among an equation's parameter value (also inside tuples, lists
    and dicts): scan/pjit ``jaxpr``, while ``cond_jaxpr``/``body_jaxpr``, cond
    ``branches``, custom_jvp/vjp ``call_jaxpr``/``fun_jaxpr``..."""
    if isinstance(value, (Jaxpr, ClosedJaxpr)):
        yield value
    elif isinstance(value, (tuple, list)):
        for x in value:
            yield from _sub_jaxprs(x)
    elif isinstance(value, dict):
        for x in value.values():
            yield from _sub_jaxprs(x)


def _unique(vs) -> list:
    seen, out = set(), []
    for v in vs:
        if isinstance(v, Var) and not isinstance(v, DropVar) and id(v) not in seen:
            seen.add(id(v))
            out.append(v)
    return out


def _bytes(vs) -> int:
    return sum(_var_bytes(v) for v in _unique(vs))


#: loops: their body's inputs and outputs are a loop state of its own (XLA
#: copies the initial carry in, writes the next carry, and the final carry out),
#: so only the loop-invariant inputs (this many, by parameter) are the outer
#: equation's buffers
_LOOP_CONSTS = {"scan": {"jaxpr": "num_consts"}, "while": {"cond_jaxpr": "cond_nconsts", "body_jaxpr": "body_nconsts"}}
#: branches: their result is a buffer of their own, copied to the equation's
_OWN_OUTPUTS = {"cond"}


def _transient(eqn, memo: dict) -> int:
    """What an equation's sub-jaxprs need beyond the buffers the outer walk
    counts (the equation's inputs and outputs): the largest over them."""
    loop = _LOOP_CONSTS.get(eqn.primitive.name)
    transient, control = _scratch(eqn), 0
    for name, value in eqn.params.items():
        for sub in _sub_jaxprs(value):
            jaxpr = sub.jaxpr if isinstance(sub, ClosedJaxpr) else sub
            sp = _peak(jaxpr, memo)
            if loop is not None:
                # a loop body: only its invariant inputs are outer buffers (scan's
                # per-step slices of xs and ys, and the carry, are its own)
                n = int(eqn.params.get(loop.get(name, ""), 0) or 0)
                outer = _bytes(jaxpr.invars[:n])
            elif eqn.primitive.name in _OWN_OUTPUTS:
                # a cond branch: its inputs are the equation's, its result a buffer of its own
                outer = _bytes(jaxpr.invars)
            else:
                # a call (jit, remat, custom_jvp/vjp...): inlined, its inputs and
                # outputs are the equation's
                outer = _bytes([*jaxpr.invars, *jaxpr.outvars])
            transient = max(transient, sp - outer)
            if loop is not None or eqn.primitive.name in _OWN_OUTPUTS:
                # a loop or branch also holds a tuple of pointers to its state and a
                # counter or branch index, a few aligned words
                control = _ALIGN * (2 + len(eqn.outvars) + len(eqn.invars))
    return transient + control


def _peak(jaxpr: Jaxpr, memo: dict) -> int:
    """The peak live bytes of ``jaxpr``: its constvars (a closed jaxpr's
    captured constants, a buffer of their own also in a sub-jaxpr) and invars
    live throughout, each equation's outputs until their last use, the
    jaxpr's outputs to the end."""
    key = id(jaxpr)
    if key in memo:
        return memo[key][1]
    inputs = _unique([*jaxpr.constvars, *jaxpr.invars])
    pinned = {id(v) for v in inputs} | {id(v) for v in _unique(jaxpr.outvars)}  # never freed
    last: dict[int, int] = {}
    for i, eqn in enumerate(jaxpr.eqns):
        for v in eqn.invars:
            if isinstance(v, Var):
                last[id(v)] = i

    live = _bytes(inputs)
    peak = live
    for i, eqn in enumerate(jaxpr.eqns):
        outs = _unique(eqn.outvars)
        out_bytes = _bytes(outs)
        peak = max(peak, live + _transient(eqn, memo) + out_bytes)
        live += out_bytes
        # free what is not needed after this equation: inputs whose last use
        # it is, and outputs nothing reads
        for v in _unique(eqn.invars) + outs:
            if id(v) not in pinned and last.get(id(v), -1) <= i:
                live -= _var_bytes(v)
                pinned.add(id(v))  # freed once
    memo[key] = (jaxpr, peak)  # the jaxpr is kept alive, so that its id stays unique
    return peak


def estimate_jaxpr(closed_jaxpr) -> int:
    """Peak live bytes of evaluating a (closed) jaxpr, by a liveness walk.

    Inputs (invars and constants) are live throughout; equations are walked
    in order; each equation's outputs become live, and a value is freed after
    its last use (the jaxpr's outputs stay live to the end). An equation
    holding sub-jaxprs (found among its parameters: scan, while, cond, jit,
    remat, custom_jvp/vjp...) adds their transient, the largest over them of
    the sub-jaxpr's own peak less the bytes that are the equation's own
    buffers, already counted outside: for a call or a cond branch its inputs
    and outputs; for a loop body (scan, while) only its loop-invariant
    inputs, as the carry and scan's per-step slices are a loop state of
    their own. The peak is the largest, over the equations, of live +
    transient + the equation's outputs.

    An upper-bound model without XLA fusion or buffer reuse (see the module
    docstring). A buffer is prod(shape) * itemsize rounded up to 64 bytes;
    literals, dropped outputs and tokens are 0. Primitives whose lowering
    allocates scratch the jaxpr does not show (cumulative reductions, LAPACK
    calls, batched scatters) add it to their transient."""
    _load_jax()
    if isinstance(closed_jaxpr, ClosedJaxpr):
        return _peak(closed_jaxpr.jaxpr, {})
    if isinstance(closed_jaxpr, Jaxpr):
        return _peak(closed_jaxpr, {})
    raise TypeError(f"estimate_jaxpr: expected a Jaxpr or ClosedJaxpr, got {type(closed_jaxpr).__name__}")


def estimate(fn, *args, **kwargs) -> int:
    """Peak live bytes of ``fn(*args, **kwargs)`` (see :func:`estimate_jaxpr`).

    ``args`` are pytrees of arrays or :class:`jax.ShapeDtypeStruct` (only the
    shapes and dtypes are used); ``fn`` is traced by ``jax.make_jaxpr``, never
    compiled or run, so this takes about as long as tracing. To estimate a
    sweep's chunk, pass the function as it will be compiled, e.g.
    ``estimate(jax.vmap(kernel, in_axes=(0, None)), rows, fixed)`` with
    ``rows`` of the chunk's length."""
    import jax

    return estimate_jaxpr(jax.make_jaxpr(fn)(*args, **kwargs))


def compiled_bytes(compiled) -> int | None:
    """What XLA reports for a compiled executable (``jit(f).lower(...).compile()``):
    argument + output + temporary bytes less the aliased ones (donated
    inputs reused as outputs); None where the backend reports nothing."""
    try:
        ma = compiled.memory_analysis()
    except Exception:
        return None
    stats = ma if isinstance(ma, (list, tuple)) else [ma]
    totals = []
    for s in stats:
        if s is None:
            continue
        try:
            totals.append(int(s.argument_size_in_bytes) + int(s.output_size_in_bytes)
                          + int(s.temp_size_in_bytes) - int(s.alias_size_in_bytes))
        except (AttributeError, TypeError, ValueError):
            continue
    return max(totals) if totals else None  # several devices: the busiest


# ---------------------------------------------------------------------------
# what to do about it


def largest_fitting(per_item: int, fixed: int, budget_bytes: int | None = None) -> int:
    """How many items of ``per_item`` bytes fit, with ``fixed`` bytes on top,
    in ``budget_bytes`` (default: :func:`budget`): floor((budget - fixed) /
    per_item), at least 0."""
    if per_item <= 0:
        raise ValueError(f"per_item = {per_item!r}: must be > 0 bytes")
    b = budget() if budget_bytes is None else int(budget_bytes)
    return max(0, (b - int(fixed)) // int(per_item))


def check_fits(need: int, what: str, largest: str | None = None, budget_bytes: int | None = None) -> None:
    """Refuse a run of an estimated ``need`` bytes that is over the budget
    (default: :func:`budget`) with :class:`MemoryBudgetError`, one line such as
    ``sweep of 10,000,000 rows: needs an estimated 96.0 GiB, over the memory
    budget of 8.00 GiB (...); the largest that fits is 812,345 rows``.
    ``largest`` is that last part, when the caller knows it."""
    b = budget() if budget_bytes is None else int(budget_bytes)
    if need <= b:
        return
    source = budget_source() if budget_bytes is None or b == budget() else "the budget given"
    msg = f"{what}: needs an estimated {format_bytes(need)}, over the memory budget of {format_bytes(b)} ({source})"
    if largest:
        msg += f"; {largest}"
    raise MemoryBudgetError(msg)
