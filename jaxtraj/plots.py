"""Figures of the studies (matplotlib, headless).

Functions return a :class:`matplotlib.figure.Figure`; :func:`save` writes it
as PNG atomically. A figure asked for with no finite data to draw becomes an
annotated placeholder rather than a crash.
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxtraj.tables import atomic_write_bytes  # noqa: E402

__all__ = ["save", "placeholder", "peaks_vs_split", "profile_curves", "landscape", "convergence", "heatmap", "bands", "sweep", "tornado",
           "tuning_convergence", "tuned_on_grid", "pareto",
           "histogram"]


def save(fig, path: Path, dpi: int = 120) -> str:
    """Write ``fig`` as PNG to ``path`` (atomically) and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path).name


def placeholder(title: str, message: str):
    """A figure that says why there is nothing to plot."""
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.set_axis_off()
    ax.set_title(title)
    ax.text(0.5, 0.5, message, ha="center", va="center", wrap=True, transform=ax.transAxes)
    return fig


def peaks_vs_split(split, peak_velocity, peak_acceleration, peak_jerk, marks=(), title=""):
    """Peak |v|, |a| and |j| against the split ratio, with marked points.

    ``marks`` is a sequence of ``(label, split, acceleration, style)``: points
    drawn on the acceleration panel (the paper's reported values, ours).
    """
    split = np.asarray(split)
    finite = np.isfinite(peak_acceleration)
    if not finite.any():
        return placeholder(title or "peaks vs split", "no feasible split ratio in this sweep")
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for ax, y, label, unit in zip(
        axes,
        (peak_velocity, peak_acceleration, peak_jerk),
        ("peak |velocity|", "peak |acceleration|", "peak |jerk|"),
        ("mm/s", "mm/s$^2$", "mm/s$^3$"),
    ):
        ax.plot(split[finite], np.asarray(y)[finite], lw=1.5)
        ax.set_ylabel(f"{label} [{unit}]")
        ax.grid(True, alpha=0.3)
    # linear acceleration axis around the interesting range, so that the
    # paper's points can be read; the steep small-w end is clipped (and said so)
    a = np.asarray(peak_acceleration)[finite]
    top = 3.0 * float(np.min(a))
    axes[1].set_ylim(0.9 * float(np.min(a)), top)
    if np.max(a) > top:
        axes[1].text(0.01, 0.95, f"axis clipped at {top:.4g}; max {np.max(a):.4g}", transform=axes[1].transAxes,
                     va="top", fontsize=8)
    axes[2].set_yscale("log")
    for label, w, a, style in marks:
        axes[1].plot([w], [a], style, ms=8, label=label)
    if marks:
        axes[1].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("split ratio w = x1 / x3")
    if title:
        axes[0].set_title(title)
    n_bad = int((~finite).sum())
    if n_bad:
        axes[0].text(0.01, 0.95, f"{n_bad} flagged rows not drawn", transform=axes[0].transAxes,
                     va="top", fontsize=8)
    return fig


def profile_curves(t, curves: dict, title: str = "", knots=()):
    """Position, velocity and acceleration against time (the paper's Fig. 4).

    ``curves`` maps a label to a ``(position, velocity, acceleration)`` triple
    of arrays shaped like ``t``; ``knots`` are times drawn as dotted lines.
    """
    if not curves:
        return placeholder(title or "profile", "no curve to draw")
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for label, (pos, vel, acc) in curves.items():
        for ax, y in zip(axes, (pos, vel, acc)):
            ax.plot(t, y, lw=1.5, label=label)
    for ax, name in zip(axes, ("position [mm]", "velocity [mm/s]", "acceleration [mm/s$^2$]")):
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
        for k in knots:
            ax.axvline(float(k), color="0.5", ls=":", lw=1)
    if len(curves) > 1:
        axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time [s]")
    if title:
        axes[0].set_title(title)
    return fig


_METHOD_STYLE = {"search": ("k", "o"), "adam": ("tab:blue", "s"), "lbfgs": ("tab:orange", "^")}


def landscape(splits, shapes, values, paths: dict, marks=(), title=""):
    """The objective over (split ratio, ramp shape) as a heatmap (log colour
    scale), with optimiser paths and marked points.

    ``paths`` maps a method to ``(path_x[k, L, 2], path_len[k])``; ``marks`` is
    a sequence of ``(label, split, shape, style)``.
    """
    V = np.asarray(values, dtype=float)
    finite = np.isfinite(V)
    if not finite.any():
        return placeholder(title or "landscape", "no finite objective value on this grid")
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    Vf = np.where(finite, V, np.nan)
    mesh = ax.pcolormesh(splits, shapes, np.log10(Vf).T, shading="auto", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label="log10 peak |acceleration|")
    lv = np.nanmin(Vf) * np.array([1.01, 1.05, 1.2, 1.5, 2, 3, 5])
    cs = ax.contour(splits, shapes, Vf.T, levels=lv, colors="w", linewidths=0.6)
    ax.clabel(cs, fmt="%.0f", fontsize=7)
    for method, (px, pn) in paths.items():
        color, marker = _METHOD_STYLE.get(method, ("m", "x"))
        px, pn = np.asarray(px), np.asarray(pn)
        for k in range(px.shape[0]):
            n = int(pn[k])
            ax.plot(px[k, :n, 0], px[k, :n, 1], "-", color=color, lw=1, alpha=0.8,
                    label=method if k == 0 else None)
            ax.plot(px[k, 0, 0], px[k, 0, 1], marker, color=color, ms=4)
    for label, w, s, style in marks:
        if style == "w*":
            ax.plot([w], [s], "*", color="w", ms=14, mec="k", label=label)
        else:
            ax.plot([w], [s], style, ms=10, mew=2, label=label)
    ax.set_xlabel("split ratio w = x1 / x3")
    ax.set_ylabel("ramp shape sigma (y1 = sigma v x1)")
    ax.legend(fontsize=7, loc="lower left")
    if title:
        ax.set_title(title)
    return fig


def convergence(traces: dict, best: float, title: str = "Convergence on the paper's case"):
    """Gap to ``best`` against objective evaluations, per method.

    ``traces`` maps a method to ``(path_value[k, L], path_evals[k, L], path_len[k])``.
    """
    if not traces:
        return placeholder(title, "no trace to draw")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method, (pv, pe, pn) in traces.items():
        color, _ = _METHOD_STYLE.get(method, ("m", "x"))
        pv, pe, pn = np.asarray(pv), np.asarray(pe), np.asarray(pn)
        for k in range(pv.shape[0]):
            n = int(pn[k])
            gap = np.maximum((pv[k, :n] - best) / best, 1e-16)
            ax.step(pe[k, :n], gap, where="post", color=color, lw=1, alpha=0.8, label=method if k == 0 else None)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.axhline(1e-3, color="0.5", ls=":", lw=1)
    ax.text(1.05, 1.2e-3, "0.1 %", fontsize=7, color="0.4")
    ax.set_xlabel("objective evaluations")
    ax.set_ylabel("relative gap to the grid optimum (best so far)")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title)
    return fig


def _log_mesh(x, y, V, label):
    """A figure with ``V[len(y), len(x)]`` drawn in log10 colours (non-positive and NaN cells blank)."""
    fig, ax = plt.subplots(figsize=(7, 5))
    mesh = ax.pcolormesh(x, y, np.log10(np.where(V > 0, V, np.nan)), shading="auto", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label=f"log10 {label}")
    return fig, ax


def heatmap(x, y, values, xlabel="", ylabel="", label="", title="", mark=None):
    """``values[len(y), len(x)]`` as a log-colour heatmap; NaN cells blank."""
    V = np.asarray(values, dtype=float)
    if not np.isfinite(V).any():
        return placeholder(title or "heatmap", "no finite value to draw (every cell flagged)")
    fig, ax = _log_mesh(x, y, V, label)
    if mark is not None:
        ax.plot([mark[0]], [mark[1]], "w*", ms=14, mec="k", label="best")
        ax.legend(fontsize=8)
    ax.set_xscale("log" if np.min(x) > 0 else "linear")
    ax.set_yscale("log" if np.min(y) > 0 else "linear")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=9)
    n_bad = int((~np.isfinite(V)).sum())
    if n_bad:
        ax.text(0.01, 0.01, f"{n_bad} cells flagged (blank)", transform=ax.transAxes, fontsize=8, color="w")
    return fig


def bands(t, series: dict, ylabel: str = "", title: str = ""):
    """Percentile bands over seeds against time: ``series`` maps a label to
    ``(p5, median, p95)`` arrays shaped like ``t``."""
    finite = {k: v for k, v in series.items() if np.isfinite(np.asarray(v[1])).any()}
    if not finite:
        return placeholder(title or "bands", "no run left to draw (all flagged or none)")
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, (lo, mid, hi) in finite.items():
        (line,) = ax.plot(t, mid, lw=1.2, label=f"{label} (median)")
        ax.fill_between(t, lo, hi, color=line.get_color(), alpha=0.25, lw=0, label=f"{label} (p5-p95)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def histogram(samples: dict, xlabel: str = "", title: str = "", bins: int = 60):
    """Overlaid histograms of the finite values of each labelled sample."""
    clean = {k: np.asarray(v, float)[np.isfinite(np.asarray(v, float))] for k, v in samples.items()}
    clean = {k: v for k, v in clean.items() if v.size}
    if not clean:
        return placeholder(title or "histogram", "no finite value to draw (all runs flagged or none)")
    lo = min(v.min() for v in clean.values())
    hi = max(v.max() for v in clean.values())
    edges = np.linspace(lo, hi if hi > lo else lo + 1.0, bins + 1)
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, v in clean.items():
        ax.hist(v, bins=edges, alpha=0.5, label=f"{label} (n = {v.size})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("seeds")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def _label(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def _scale_of(values) -> str:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return "log" if v.size > 1 and v.min() > 0 and v.max() / v.min() > 100 else "linear"


def _grid_panel(ax, fig, x, y, V, xlabel, ylabel, label):
    """One heatmap panel over a rectangular grid; flagged (NaN) cells hatched grey."""
    finite = V[np.isfinite(V)]
    log = finite.size > 1 and finite.min() > 0 and finite.max() / finite.min() > 30
    shown = np.log10(np.where(V > 0, V, np.nan)) if log else V
    ax.set_facecolor("0.8")
    mesh = ax.pcolormesh(x, y, np.ma.masked_invalid(shown), shading="auto", cmap="viridis")
    if (~np.isfinite(V)).any():
        ax.pcolor(x, y, np.ma.masked_where(np.isfinite(V), np.ones_like(V)), hatch="///", alpha=0.0,
                  shading="auto")
    fig.colorbar(mesh, ax=ax, label=("log10 " if log else "") + label)
    ax.set_xscale(_scale_of(x))
    ax.set_yscale(_scale_of(y))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)


def sweep(table, axes: list, metric: str, units: dict, title: str = "", max_panels: int = 12):
    """A metric over a sweep's axes: a line for one axis, a heatmap for two,
    small multiples (one heatmap of the last two axes per value of the
    others) beyond. Flagged rows (NaN) are left out of lines and hatched grey
    in heatmaps; a placeholder says when nothing is finite."""
    import pandas as pd

    y_all = np.asarray(table[metric], dtype=float)
    if not np.isfinite(y_all).any():
        return placeholder(title or metric, f"no finite value of {metric} (every row flagged)")
    label = _label(metric, units.get(metric, ""))
    if len(axes) == 1:
        a = axes[0]
        order = np.argsort(np.asarray(table[a], dtype=float), kind="stable")
        x, y = np.asarray(table[a], dtype=float)[order], y_all[order]
        fig, ax = plt.subplots(figsize=(6.5, 4))
        ok = np.isfinite(y)
        ax.plot(x[ok], y[ok], "-", color="C0", lw=1.5, marker="." if ok.sum() <= 60 else None)
        ax.set_xscale(_scale_of(x))
        ax.set_yscale(_scale_of(y[ok]))
        ax.set_xlabel(_label(a, units.get(a, "")))
        ax.set_ylabel(label)
        n_bad = int((~ok).sum())
        if n_bad:
            ax.text(0.01, 0.01, f"{n_bad} flagged rows left out", transform=ax.transAxes, fontsize=8)
        ax.grid(alpha=0.3)
        if title:
            ax.set_title(title, fontsize=9)
        fig.tight_layout()
        return fig
    ya, xa = axes[-2], axes[-1]
    outer = axes[:-2]
    groups = [((), table)] if not outer else list(table.groupby(outer, sort=True))
    shown = groups[:max_panels]
    ncol = min(3, len(shown))
    nrow = -(-len(shown) // ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(5.2 * ncol, 4.0 * nrow), squeeze=False)
    for ax, (key, grp) in zip(axs.flat, shown):
        piv = pd.pivot_table(grp, index=ya, columns=xa, values=metric, aggfunc="first", dropna=False)
        _grid_panel(ax, fig, piv.columns.to_numpy(float), piv.index.to_numpy(float), piv.to_numpy(float),
                    _label(xa, units.get(xa, "")), _label(ya, units.get(ya, "")), label)
        if outer:
            key = key if isinstance(key, tuple) else (key,)
            ax.set_title(", ".join(f"{a} = {k:.4g}" for a, k in zip(outer, key)), fontsize=8)
    for ax in list(axs.flat)[len(shown):]:
        ax.set_axis_off()
    sup = title + (f" (first {max_panels} of {len(groups)} panels)" if len(groups) > max_panels else "")
    if sup:
        fig.suptitle(sup, fontsize=9)
    fig.tight_layout()
    return fig


def tornado(records: list, metric: str, unit: str = "", title: str = ""):
    """One-at-a-time sensitivity: for each parameter a bar from the metric at
    its low value to the metric at its high value, around the base value;
    parameters sorted by the bar's length."""
    recs = [r for r in records if np.isfinite(r["low_metric"]) and np.isfinite(r["high_metric"])]
    if not recs:
        return placeholder(title or metric, f"no finite one-at-a-time value of {metric}")
    base = recs[0]["base_metric"]
    recs = sorted(recs, key=lambda r: abs(r["high_metric"] - r["low_metric"]))
    fig, ax = plt.subplots(figsize=(7, 0.5 * len(recs) + 1.5))
    for i, r in enumerate(recs):
        lo, hi = r["low_metric"] - base, r["high_metric"] - base
        ax.barh(i, lo, color="C0", label="parameter low" if i == 0 else None)
        ax.barh(i, hi, color="C3", label="parameter high" if i == 0 else None)
    ax.set_yticks(range(len(recs)))
    ax.set_yticklabels([f"{r['parameter']} [{r['low']:.3g}, {r['high']:.3g}]" for r in recs], fontsize=8)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel(f"change of {_label(metric, unit)} from {base:.4g}")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def tuning_convergence(curves: list, title: str = ""):
    """The objective of the best feasible iterate so far against the
    evaluations, one line per start; ``curves`` holds ``(evals, objective)``
    per start (NaN until the first feasible iterate)."""
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return placeholder(title or "convergence", "no accepted iterate to draw")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for k, (ev, obj) in enumerate(curves):
        ax.step(ev, obj, where="post", lw=1, alpha=0.8, label=f"start {k}" if k < 10 else None)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("objective and gradient evaluations")
    ax.set_ylabel("objective of the best feasible iterate so far")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(title, fontsize=9)
    return fig


def tuned_on_grid(kp, ki, values, feasible, grid_best, tuned, label="", title=""):
    """The grid's objective over (kp, ki) at one kd, the boundary of the
    constraints (grey hatch: violated), the grid's best and the tuned point."""
    V = np.asarray(values, dtype=float)
    if not np.isfinite(V).any():
        return placeholder(title or "grid", "no finite value to draw (every cell flagged)")
    fig, ax = _log_mesh(kp, ki, V, label)
    bad = ~np.asarray(feasible, dtype=bool)
    ax.contourf(kp, ki, bad.astype(float), levels=[0.5, 1.5], colors="none", hatches=["//"])
    if bad.any() and (~bad).any():
        ax.contour(kp, ki, bad.astype(float), levels=[0.5], colors="w", linewidths=1.2)
    ax.plot([grid_best[0]], [grid_best[1]], "ws", ms=9, mec="k", label="grid's constrained best")
    ax.plot([tuned[0]], [tuned[1]], "r*", ms=15, mec="k", label="gradient-tuned")
    ax.set_xscale("log")
    ax.set_yscale("log")
    lo_x, hi_x = min(np.min(kp), tuned[0]) / 1.5, max(np.max(kp), tuned[0]) * 1.5
    lo_y, hi_y = min(np.min(ki), tuned[1]) / 1.5, max(np.max(ki), tuned[1]) * 1.5
    ax.set_xlim(lo_x, hi_x)
    ax.set_ylim(lo_y, hi_y)
    ax.set_xlabel("kp [V/mm]")
    ax.set_ylabel("ki [V/(mm s)]")
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title(title + "\n(hatched: a margin constraint violated; white line: its boundary)", fontsize=9)
    return fig


def pareto(peak_acc, error, splits, joint=None, label="", title=""):
    """Peak acceleration of the plan against the tuned tracking error, one
    point per split ratio; ``joint`` = (peak, error, split) of the joint optimum."""
    a, e = np.asarray(peak_acc, float), np.asarray(error, float)
    ok = np.isfinite(a) & np.isfinite(e)
    if not ok.any():
        return placeholder(title or "pareto", "no tuned split to draw")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    order = np.argsort(a[ok])
    ax.plot(a[ok][order], e[ok][order], "o-", color="C0", label="gains tuned at each split")
    for x, y, w in zip(a[ok], e[ok], np.asarray(splits)[ok]):
        ax.annotate(f"w={w:.3g}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    if joint is not None:
        ax.plot([joint[0]], [joint[1]], "r*", ms=15, mec="k", label=f"plan and gains tuned together (w={joint[2]:.3g})")
    ax.set_yscale("log")
    ax.set_xlabel("peak acceleration of the plan [mm/s^2]")
    ax.set_ylabel(label)
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    return fig
