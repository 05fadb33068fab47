"""Monte Carlo over noise seeds: one vmapped call per chunk, and the
statistics a report needs (Section 4.2's claim, PID on the measurement vs PID
on the EKF estimate, tested over thousands of seeds).

Each row of a Monte Carlo batch has an integer ``seed`` (and ``root``) column;
its key is ``jax.random.fold_in(PRNGKey(root), seed)``, derived inside the
kernel, so a row's result depends on its seed only, never on how the batch was
chunked, padded or ordered (tested: chunked = one call). Rows run through
:func:`jaxtraj.sweep.run` (fixed chunk shape, one compile).

Statistics (:func:`summarise`, :func:`statistics`, :func:`paired`) use only
the rows whose status is OK; flagged rows (diverged or non-finite) are
counted and reported beside the statistics, never averaged in, so one bad
seed cannot turn a table into NaN. Confidence intervals of a mean are
Student-t intervals (``mean +- t(0.975, n-1) s / sqrt(n)``); the paired
difference of two feedback paths is taken seed by seed on the seeds where
both are OK (common random numbers make its interval much narrower than the
difference of two independent means). The Student-t and chi-square
quantiles (intervals, NEES bands) are ``scipy.stats``'s.
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import jax
import numpy as np
import pandas as pd

from jaxtraj import compile_cache as _compile_cache
from jaxtraj import status as _status
from jaxtraj.sweep import SweepResult
from jaxtraj.sweep import run as _run_sweep

__all__ = ["seed_key", "check_seeds", "run", "summarise", "statistics", "paired", "t_quantile_975",
           "chi2_quantile", "nees_band", "STAT_COLUMNS"]

STAT_COLUMNS = ("n", "excluded", "mean", "std", "median", "p5", "p95", "ci_lo", "ci_hi")

# The quantiles come from scipy.stats, imported on first use: this module is
# study layer (no core kernel imports it), and scipy.stats takes a noticeable
# part of a second to import, which `import jaxtraj` and the CLI's quick
# answers need not pay.


def t_quantile_975(df: int) -> float:
    """The 97.5 % quantile of Student's t with ``df`` degrees of freedom
    (``scipy.stats.t.ppf``, accurate to rounding); NaN for ``df < 1``."""
    return math.nan if df < 1 else _t975(int(df))


@functools.lru_cache(maxsize=4096)
def _t975(df: int) -> float:
    # cached: the sweep kind asks once per row and metric, nearly always for the same few df,
    # and a scipy ppf call costs about 0.1 ms
    from scipy import stats

    return float(stats.t.ppf(0.975, df))


def chi2_quantile(p: float, k: float) -> float:
    """The ``p`` quantile of the chi-square distribution with ``k`` degrees
    of freedom (``scipy.stats.chi2.ppf``, accurate to rounding). A NEES band
    over N seeds needs ``k = 2 N``.

    Raises:
        ValueError: ``p`` not in (0, 1) or ``k`` not a finite number > 0.
    """
    if not 0 < p < 1:
        raise ValueError(f"p = {p!r}: must be in (0, 1)")
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"k = {k!r}: must be a finite number > 0 (degrees of freedom)")
    from scipy import stats

    return float(stats.chi2.ppf(p, k))


def nees_band(n_runs: int, dof: int = 2, level: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the ``n_runs``-run average NEES (or NIS) of a
    consistent filter at one step: ``chi2(dof n_runs) / n_runs`` quantiles."""
    k = dof * n_runs
    a = (1 - level) / 2
    return chi2_quantile(a, k) / n_runs, chi2_quantile(1 - a, k) / n_runs


def seed_key(root, seed):
    """The key of one seed: ``fold_in(PRNGKey(root), seed)``."""
    return jax.random.fold_in(jax.random.PRNGKey(root), seed)


def check_seeds(seeds, name: str = "seeds") -> np.ndarray:
    """Non-empty, integer, in ``[0, 2**31)``, no duplicates; else ``ValueError``."""
    arr = np.asarray(seeds)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name}: must be a non-empty 1-D list of seeds, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: must be integers, got dtype {arr.dtype}")
    if arr.min() < 0 or arr.max() >= 2**31:
        bad = arr[(arr < 0) | (arr >= 2**31)][0]
        raise ValueError(f"{name}: seed {int(bad)} is out of range: must be in [0, 2**31)")
    uniq, counts = np.unique(arr, return_counts=True)
    if (counts > 1).any():
        raise ValueError(f"{name}: seed {int(uniq[counts > 1][0])} appears {int(counts.max())} times: "
                         "seeds must be distinct (a repeated seed repeats its noise)")
    return arr.astype(np.int32)


_WRAPPED: dict = {}


def _with_key(kernel):
    # one wrapper per kernel, so that the sweep's executable cache is reused
    if kernel not in _WRAPPED:
        def wrapped(row, fixed):
            return kernel(seed_key(row["root"], row["seed"]), row, fixed)

        wrapped.__wrapped_kernel__ = kernel  # the name a run's part files record
        if (name := _compile_cache.name_of(kernel)) is not None:
            _compile_cache.named(wrapped, f"montecarlo/{name}")
        _WRAPPED[kernel] = wrapped
    return _WRAPPED[kernel]


def run(kernel: Callable, seeds, rows: dict | None = None, fixed: dict | None = None, *, root: int = 0,
        chunk: int = 2048, precision: str = "float64", progress: bool = True, desc: str = "montecarlo",
        devices=None) -> SweepResult:
    """Run ``kernel(key, row, fixed) -> metrics`` for every seed (and every
    row of ``rows`` when given: the batch is their Cartesian product, seeds
    varying fastest). ``key`` is :func:`seed_key` of the row's root and seed.
    ``devices`` shards the batch as in :func:`jaxtraj.sweep.run`."""
    seeds = check_seeds(seeds)
    if isinstance(root, bool) or not isinstance(root, (int, np.integer)) or not 0 <= root < 2**31:
        raise ValueError(f"root = {root!r}: must be an integer in [0, 2**31)")
    batch: dict = {}
    if rows:
        lengths = {len(np.asarray(v)) for v in rows.values()}
        if len(lengths) != 1:
            raise ValueError(f"rows: columns must have equal lengths, got {sorted(lengths)}")
        m = lengths.pop()
        batch = {k: np.repeat(np.asarray(v), len(seeds)) for k, v in rows.items()}
        batch["seed"] = np.tile(seeds, m)
    else:
        batch["seed"] = seeds
    batch["root"] = np.full(len(batch["seed"]), root, np.int32)
    return _run_sweep(_with_key(kernel), batch, fixed, chunk=chunk, precision=precision, progress=progress,
                      desc=desc, devices=devices)


def summarise(values, ok) -> dict:
    """Statistics of ``values`` over the rows where ``ok``; the others are
    counted in ``excluded``. Non-finite values among OK rows are excluded
    (and counted) too."""
    v = np.asarray(values, dtype=float)
    ok = np.asarray(ok, dtype=bool) & np.isfinite(v)
    used = v[ok]
    n = int(used.size)
    out = {"n": n, "excluded": int(v.size - n)}
    if n == 0:
        return {**out, **{k: math.nan for k in STAT_COLUMNS[2:]}}
    with np.errstate(over="ignore", invalid="ignore"):  # a diverged filter's NEES can be ~1e300
        mean = float(used.mean())
        std = float(used.std(ddof=1)) if n > 1 else math.nan
    half = t_quantile_975(n - 1) * std / math.sqrt(n) if n > 1 else math.nan
    p5, med, p95 = (float(x) for x in np.percentile(used, [5, 50, 95]))
    return {**out, "mean": mean, "std": std, "median": med, "p5": p5, "p95": p95, "ci_lo": mean - half,
            "ci_hi": mean + half}


def statistics(df: pd.DataFrame, paths: tuple[str, ...], metrics: tuple[str, ...], by: list[str]) -> pd.DataFrame:
    """Long table: one row per group of ``by``, feedback path and metric.
    Columns ``{path}_{metric}`` and ``{path}_status`` are read from ``df``."""
    recs = []
    groups = df.groupby(by, sort=False) if by else [((), df)]
    for key, grp in groups:
        key = key if isinstance(key, tuple) else (key,)
        for path in paths:
            ok = grp[f"{path}_status"].to_numpy() == _status.OK
            flagged = int((~ok).sum())
            for metric in metrics:
                s = summarise(grp[f"{path}_{metric}"].to_numpy(), ok)
                recs.append({**dict(zip(by, key)), "path": path, "metric": metric, "flagged": flagged, **s})
    return pd.DataFrame(recs)


def paired(df: pd.DataFrame, base: str, others: tuple[str, ...], metrics: tuple[str, ...],
           by: list[str]) -> pd.DataFrame:
    """Seed-by-seed differences ``other - base`` on the seeds where both
    paths are OK: mean with its 95 % CI, the base mean, the relative change
    and the share of seeds where ``other`` is lower (better)."""
    recs = []
    groups = df.groupby(by, sort=False) if by else [((), df)]
    for key, grp in groups:
        key = key if isinstance(key, tuple) else (key,)
        for other in others:
            both = (grp[f"{base}_status"].to_numpy() == _status.OK) & (grp[f"{other}_status"].to_numpy() == _status.OK)
            for metric in metrics:
                a = grp[f"{base}_{metric}"].to_numpy(float)
                b = grp[f"{other}_{metric}"].to_numpy(float)
                d = b - a
                s = summarise(d, both)
                base_mean = float(a[both & np.isfinite(d)].mean()) if s["n"] else math.nan
                share = float((d[both & np.isfinite(d)] < 0).mean()) if s["n"] else math.nan
                recs.append({**dict(zip(by, key)), "comparison": f"{other} - {base}", "metric": metric,
                             "pairs": s["n"], "excluded": s["excluded"], "mean_diff": s["mean"],
                             "ci_lo": s["ci_lo"], "ci_hi": s["ci_hi"], "std_diff": s["std"],
                             "base_mean": base_mean,
                             "relative": s["mean"] / base_mean if s["n"] and base_mean else math.nan,
                             "share_better": share})
    return pd.DataFrame(recs)
