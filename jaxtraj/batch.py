"""Spec rows through the builder and the sweep engine: the layer under the
``sweep`` and ``sensitivity`` study kinds, ``simulate`` and the tracking studies.

A batch is a base :class:`jaxtraj.specs.Specs` and columns of values of its
float fields (``{"controller.kp": array, ...}``). :func:`run` splits the rows
by the static part of their specs (:func:`jaxtraj.build.static_of`: the number
of steps when the duration or the sample time varies, the plant's state
dimension, ...), builds one kernel per static part, and runs each group
through :func:`jaxtraj.sweep.run` (or :func:`jaxtraj.montecarlo.run` for the
Monte Carlo outputs), one compile per group. The table keeps the rows' order.

Rows that differ only in their step count share a group where their counts
lie within :data:`HORIZON_RATIO` of each other: the group's kernel runs the
largest count, and each row's metrics are those of its own first steps
(:data:`jaxtraj.build.N_ACTIVE`), as a run of its own count gives them. A
sweep of durations within +-2 % then compiles one loop, not one per count; a
row's padded steps cost at most ``HORIZON_RATIO - 1`` more of its run time.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd

from jaxtraj import build as B
from jaxtraj import montecarlo as MC
from jaxtraj import noise as _noise
from jaxtraj import specs as S
from jaxtraj import sweep as _sweep
from jaxtraj.config import ConfigError

__all__ = ["cross", "check_rows", "check_size", "one_row", "steps_text", "output_columns", "run", "run_seeds", "BatchResult", "UNITS", "unit_of", "STATIC_FIELDS",
           "HORIZON_RATIO"]

#: the largest ratio of step counts that run in one compiled loop (the module docstring): compiling a loop takes
#: seconds, and padding a row to a count at most this much longer costs it at most that share more steps
HORIZON_RATIO = 1.25

#: fields whose value changes the static part of a spec (see build.static_of)
STATIC_FIELDS = ("move.duration", "loop.settle", "loop.dt", "plant.inductance", "plant.mode_freq", "move.vmax",
                 "move.jmax", "sensor.noise", "loop.load_noise")

#: units of the metrics the builder's kernels return (by the column's last name)
UNITS = {
    "rms_error": "mm", "max_error": "mm", "final_error": "mm", "overshoot": "mm", "settling_time": "s",
    "peak_control": "V", "saturated_share": "", "peak_acceleration": "mm/s^2", "control_effort": "V^2 s",
    "residual_vibration": "mm", "cruise_velocity": "mm/s", "peak_velocity": "mm/s", "peak_jerk": "mm/s^3",
    "t1": "s", "p1": "mm", "t2": "s", "p2": "mm", "split": "", "shape": "", "evaluations": "",
    "spectral_radius": "", "gain_margin": "", "phase_margin": "deg", "est_rms_position": "mm",
    "est_rms_velocity": "mm/s", "nees": "", "nis": "", "nees_exceed": "", "nis_exceed": "", "skipped_updates": "",
    "status": "", "stable": "", "ekf_advantage": "mm",
}


def unit_of(column: str) -> str:
    """The unit of a column: a spec field's declared unit, or its metric's."""
    if column in S.FIELDS:
        return S.FIELDS[column].unit
    parts = column.split(".")
    if parts[-1] in ("relative", "flagged", "n", "pairs", "unsettled") or column.endswith("unsettled_seeds"):
        return ""
    for p in reversed(parts):
        if p in UNITS:
            return UNITS[p]
    return ""


def cross(axes: dict[str, np.ndarray], zipped: list[list[str]] = ()) -> dict[str, np.ndarray]:
    """Rows of the axes: crossed, except that each group in ``zipped`` moves
    together (its axes of equal length); the last axis varies fastest."""
    groups: list[list[str]] = []
    seen = set()
    for name in axes:
        if name in seen:
            continue
        grp = next((list(g) for g in zipped if name in g), [name])
        groups.append(grp)
        seen.update(grp)
    sizes = [len(axes[g[0]]) for g in groups]
    idx = np.meshgrid(*[np.arange(n) for n in sizes], indexing="ij")
    out = {}
    for grp, ix in zip(groups, idx):
        for name in grp:
            out[name] = np.asarray(axes[name])[ix.reshape(-1)]
    return {name: out[name] for name in axes}


class BatchResult(NamedTuple):
    table: pd.DataFrame
    compile_s: float
    run_s: float
    compiles: int  # static groups, each compiled once
    chunk: int  # rows per compiled call (of the largest group)
    n_chunks: int  # compiled calls, all groups together
    chunk_bytes: int = 0  # the memory estimate of one chunk's call (the largest group's)


def _groups(base: S.Specs, rows: dict, source: str, tracking: bool, seeded: bool = False):
    """``{static part: (row indices, their own step counts or None)}``: every
    distinct static combination checked; rows whose static parts differ only
    in step counts within :data:`HORIZON_RATIO` of each other are one group
    of the largest count, with each row's own (None: all the group's)."""
    n = len(next(iter(rows.values())))
    keys = [k for k in rows if k in STATIC_FIELDS]
    if not keys:
        return {B.static_of(base): (np.arange(n), None)}
    combos = np.stack([np.asarray(rows[k], float) for k in keys], axis=1)
    uniq, inverse = np.unique(combos, axis=0, return_inverse=True)
    out: dict = {}
    for i, vals in enumerate(uniq):
        specs = S.replace(base, dict(zip(keys, (float(x) for x in vals))))
        st = B.static_of(specs)
        if not tracking:  # peaks and optima neither simulate nor draw
            st = st._replace(n_steps=0, noisy=False, inductance=False, mode=False)
        idx = np.nonzero(inverse.reshape(-1) == i)[0]
        out[st] = np.concatenate([out[st], idx]) if st in out else idx
    return _share_horizons(out, seeded)


def _share_horizons(by_static: dict, seeded: bool) -> dict:
    """The groups of :func:`_groups`, counts within :data:`HORIZON_RATIO` merged
    (from the shortest up, each band from its shortest count). Not where the
    loop's noise is drawn before its scan (another PRNG implementation, or
    ``jax_threefry_partitionable`` off: :func:`jaxtraj.noise.in_step`): its
    first steps' numbers then depend on the run's length."""
    in_step = _noise.in_step(B.seed_key(0, 0))
    bands: dict = {}
    for st in sorted(by_static, key=lambda st: st.n_steps):
        rest = st._replace(n_steps=0)
        shared = in_step or not (seeded or st.noisy)
        if shared and rest in bands and st.n_steps <= bands[rest][-1][0] * HORIZON_RATIO:
            bands[rest][-1][1].append(st)
        else:
            bands.setdefault(rest, []).append((st.n_steps, [st]))
    out = {}
    for band in (b for per_rest in bands.values() for _, b in per_rest):
        if len(band) == 1:
            out[band[0]] = (by_static[band[0]], None)
            continue
        idx = np.concatenate([by_static[st] for st in band])
        own = np.concatenate([np.full(len(by_static[st]), st.n_steps) for st in band])
        order = np.argsort(idx, kind="stable")
        out[band[-1]] = (idx[order], own[order])
    return out


def output_columns(base: S.Specs, outputs: B.Outputs | None = None, paths: tuple = ()) -> int:
    """How many columns the builder's kernel returns for these outputs (or
    these Monte Carlo paths), from its traced output shapes (nothing compiles):
    :func:`one_row`'s count, in the precision JAX has enabled."""
    import jax

    return one_row(base, outputs, "float64" if jax.config.jax_enable_x64 else "float32", paths)[0]


def one_row(base: S.Specs, outputs: B.Outputs | None = None, precision: str = "float64",
            paths: tuple = ()) -> tuple[int, int]:
    """``(columns, bytes)`` of the builder's kernel for these outputs (or one
    seed's run of these Monte Carlo ``paths``) at ``base``'s static part, in
    ``precision``: how many columns it returns, and the memory estimate of one
    row's call (:func:`jaxtraj.memory.estimate_jaxpr`, as the sweep engine
    plans its chunks). Traced, nothing compiles. A row over the memory budget
    cannot run in any chunk, however few the rows."""
    import jax

    from jaxtraj import memory

    st = B.static_of(base)
    if not paths and not (outputs.tracking or outputs.poles or outputs.margins):
        st = st._replace(n_steps=0, noisy=False, inductance=False, mode=False)
    dt = jax.numpy.dtype(precision)
    fixed = {k: jax.ShapeDtypeStruct((), jax.numpy.int32 if k.startswith("seeds.") else dt) for k in B.values_of(base)}
    # in the run's precision (the runner enables x64 for float64 after the file is checked)
    with jax.enable_x64(precision == "float64" or jax.config.jax_enable_x64):
        if paths:
            key = jax.ShapeDtypeStruct((2,), jax.numpy.uint32)
            traced = jax.jit(B.seed_kernel(st, tuple(paths))).trace(key, {}, fixed)
        else:
            traced = jax.jit(B.kernel(st, outputs)).trace({}, fixed)
    return len(jax.tree_util.tree_leaves(traced.out_info)), memory.estimate_jaxpr(traced.jaxpr)


def steps_text(n_steps: int) -> str:
    """What sets a closed-loop row's size, for a memory message."""
    return f"the {n_steps:,} steps of a run (move.duration + loop.settle over loop.dt)"


def check_size(n_rows: int, n_inputs: int, n_outputs: int | None, what: str, count: tuple | None = None) -> None:
    """Refuse, before anything is built or compiled, a batch whose table
    cannot fit the memory budget (:func:`jaxtraj.memory.budget`): its input
    and output columns, 8 bytes a value, times the copies a study holds
    (:data:`jaxtraj.memory.TABLE_COPIES`).

    ``n_outputs=None``: the output columns are not known yet (they need a
    trace), so the inputs alone are a floor of the table: the refusal says
    "at least" and gives the most rows that could fit, never a count that
    the full check would refuse in turn. ``count=(name, rows_per)``: the
    advice names the count a user sets (``seeds.count``, each giving
    ``rows_per`` rows), not the rows."""
    from jaxtraj import memory

    per_row = memory.table_row_bytes(8 * (n_inputs + (n_outputs or 0)))
    need = n_rows * per_row
    if need <= memory.budget():
        return
    name, per = count or ("rows", 1)
    most = memory.largest_fitting(per_row * per, 0)
    if most == 0:  # not even one: the budget is what to change
        memory.check_fits(need, f"{what}: a table of {n_rows:,} rows x {'at least ' if n_outputs is None else ''}"
                          f"{n_inputs + (n_outputs or 0)} columns",
                          f"even {name + ' = 1' if count else 'one row'} needs {memory.format_bytes(per_row * per)}: "
                          "raise the memory budget")
    if n_outputs is None:
        memory.check_fits(need, f"{what}: a table of {n_rows:,} rows x at least {n_inputs} columns",
                          f"{name} must be at most {most:,} (the output columns are not counted yet)"
                          if count else f"at most {most:,} rows fit (the output columns are not counted yet)")
    else:
        memory.check_fits(need, f"{what}: a table of {n_rows:,} rows x {n_inputs + n_outputs} columns",
                          f"the largest {name} that fits is {most:,}" if count else
                          f"the largest that fits is {most:,} rows")


def check_rows(base: S.Specs, rows: dict, source: str = "", paths: tuple = (), precision: str = "float64",
               optimum: bool = False, given: set | None = None) -> None:
    """Every row's checks across fields (:func:`jaxtraj.specs.check`, vectorised),
    naming an axis ``axes.NAME`` and any other field ``at.NAME``; with
    ``given`` (the fields the file's ``[at]`` sets), a field it does not set
    ``the default NAME`` (an error had named ``at.move.duration = 2`` for a file
    without it)."""
    def display(d):
        return f"axes.{d}" if d in rows else f"at.{d}" if given is None or d in given else f"the default {d}"

    S.check(base, source, display=display, rows=rows, paths=paths, precision=precision, optimum=optimum)


def _fixed(base: S.Specs, rows: dict) -> dict:
    return {k: v for k, v in B.values_of(base).items() if k not in rows}


def run(base: S.Specs, rows: dict, outputs: B.Outputs, *, precision: str = "float64", chunk: int = 4096,
        progress: bool = True, desc: str = "sweep", source: str = "") -> BatchResult:
    """The deterministic outputs of every row (see :func:`jaxtraj.build.kernel`)."""
    tracking = outputs.tracking or outputs.poles or outputs.margins
    check_rows(base, rows, source, precision=precision)
    return _run_groups(base, rows, tracking, source, lambda st, r, fixed: _sweep.run(
        B.kernel(st, outputs), r, fixed, chunk=chunk, precision=precision, progress=progress, desc=desc))


def run_seeds(base: S.Specs, rows: dict, paths: tuple[str, ...], *, precision: str = "float64",
              chunk: int = 2048, progress: bool = True, desc: str = "montecarlo", source: str = "",
              count: int | None = None) -> BatchResult:
    """Every row on every seed of ``base.seeds`` (``count`` of them from
    ``seeds.first`` when given), every feedback path of ``paths`` on the same
    noise: one table row per (row, seed), seeds varying fastest."""
    for p in paths:
        if p not in S.FEEDBACKS:
            raise ConfigError(f"{source + ': ' if source else ''}paths: {p!r} must be one of "
                              + ", ".join(S.FEEDBACKS))
    if not rows:
        rows = {"move.duration": np.array([base.move.duration])}
    check_rows(base, rows, source, paths, precision)
    sd = base.seeds
    seeds = np.arange(sd.first, sd.first + (count or sd.count), dtype=np.int64)
    fixed_seeds = lambda st, r, fixed: MC.run(  # noqa: E731
        B.seed_kernel(st, tuple(paths)), seeds, r,
        {k: v for k, v in fixed.items() if not k.startswith("seeds.")}, root=sd.root, chunk=chunk,
        precision=precision, progress=progress, desc=desc)
    return _run_groups(base, rows, True, source, fixed_seeds, repeat=len(seeds), seeded=True)


def _run_groups(base, rows, tracking, source, go, repeat: int = 1, seeded: bool = False) -> BatchResult:
    rows = {k: np.asarray(v) for k, v in rows.items()}
    n = len(next(iter(rows.values())))
    groups = _groups(base, rows, source, tracking, seeded)
    fixed = _fixed(base, rows)
    parts, compile_s, run_s, chunk, n_chunks, chunk_bytes = [], 0.0, 0.0, 0, 0, 0
    for st, (idx, own) in groups.items():
        r = {k: v[idx] for k, v in rows.items()}
        if own is not None:  # rows of several counts, each run for its own (build.N_ACTIVE)
            r[B.N_ACTIVE] = own
        res = go(st, r, fixed)
        t = res.table.drop(columns=[B.N_ACTIVE], errors="ignore")
        # the table's own row order within the group, then back to the batch's order
        t.insert(0, "_row", np.repeat(idx, repeat) if repeat > 1 else idx)
        parts.append(t)
        compile_s += res.compile_s
        run_s += res.run_s
        chunk, n_chunks = max(chunk, res.chunk), n_chunks + res.n_chunks
        chunk_bytes = max(chunk_bytes, res.chunk_bytes)
    table = pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0]
    order = ["_row"] + (["seed"] if "seed" in table else [])
    table = table.sort_values(order, kind="stable").drop(columns=["_row"]).reset_index(drop=True)
    assert len(table) == n * repeat
    return BatchResult(table, compile_s, run_s, len(groups), chunk, n_chunks, chunk_bytes)
