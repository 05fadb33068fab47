"""Figures of the studies (matplotlib, headless).

Functions return a :class:`matplotlib.figure.Figure`; :func:`save` writes it
atomically as PNG, SVG or PDF (:data:`FIGURE_FORMATS`). A figure asked for
with no finite data to draw becomes an annotated placeholder rather than a
crash. The feedback paths are named in words in one place,
:data:`FEEDBACK_LABELS` (with one colour and line style each,
:data:`FEEDBACK_STYLES`), so that every legend says the same thing. The
frequency responses drawn by :func:`bode` and :func:`nyquist` are computed
by :mod:`jaxtraj.frequency`; this module only draws.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxtraj.tables import atomic_write_bytes  # noqa: E402

__all__ = ["save", "check_format", "FIGURE_FORMATS", "FEEDBACK_LABELS", "FEEDBACK_STYLES", "feedback_label",
           "FLAGGED_COLOR", "PLAN_STYLE", "tracking", "bode", "nyquist", "placeholder", "peaks_vs_split",
           "profile_curves", "landscape", "convergence", "heatmap", "bands", "sweep", "tornado",
           "tuning_convergence", "tuned_on_grid", "pareto", "histogram"]


#: the file formats :func:`save` writes (``jaxtraj study --format``)
FIGURE_FORMATS = ("png", "svg", "pdf")
#: metadata left out per format: a date or a version would make two runs' files differ (tests/test_scale.py
#: compares figures bit for bit)
_METADATA = {"png": {"Software": None}, "svg": {"Date": None, "Creator": None},
             "pdf": {"CreationDate": None, "ModDate": None, "Producer": None, "Creator": None}}


def check_format(fmt, name: str = "format") -> str:
    """``fmt`` if it is one of :data:`FIGURE_FORMATS`; else a ``ValueError`` naming ``name``."""
    if not isinstance(fmt, str) or fmt not in FIGURE_FORMATS:
        raise ValueError(f"{name} = {fmt!r}: must be one of {', '.join(repr(f) for f in FIGURE_FORMATS)}")
    return fmt


def save(fig, path: Path, dpi: int = 120, format: str | None = None) -> str:
    """Write ``fig`` to ``path`` (atomically) and close it; return the file's name.

    ``format`` is one of :data:`FIGURE_FORMATS`, by default the suffix of
    ``path`` (the path is used as given: a stem like ``rms_heatmap_w0.21``
    has a dot of its own, so no suffix is replaced)."""
    path = Path(path)
    fmt = check_format(format if format is not None else path.suffix.lstrip(".").lower())
    buf = io.BytesIO()
    # a fixed salt: SVG element ids are otherwise random, and two runs would write different files
    with matplotlib.rc_context({"svg.hashsalt": "jaxtraj"}):
        fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches="tight", metadata=_METADATA[fmt])
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path.name


#: the feedback paths (:data:`jaxtraj.specs.FEEDBACKS`) in words, for every legend and title
FEEDBACK_LABELS = {
    "encoder": "PID on the encoder",
    "measurement": "PID on the raw measurement",
    "ekf": "PID on the constant-velocity EKF estimate",
    "ekf_model": "PID on the model-based EKF estimate",
}
#: one colour and line style per feedback path, the same in every figure (the styles differ as well as
#: the colours, so that curves drawn on top of each other stay apart)
FEEDBACK_STYLES = {
    "encoder": {"color": "tab:blue", "ls": "-"},
    "measurement": {"color": "tab:red", "ls": "-"},
    "ekf": {"color": "tab:orange", "ls": "--"},
    "ekf_model": {"color": "tab:green", "ls": "-."},
}
#: the colour of flagged (diverged, unstable, ...) cells, hatched, in the heatmaps
FLAGGED_COLOR = "0.8"


def feedback_label(name: str) -> str:
    """The words for a feedback path (``"ekf_model"`` -> ``"PID on the model-based EKF estimate"``);
    an unknown name with its underscores as spaces."""
    return FEEDBACK_LABELS.get(name, str(name).replace("_", " "))


def _style(key, i: int) -> tuple[str, dict]:
    """(label, line style) of a series keyed by a feedback path or by a free label (the ``i``-th)."""
    if key in FEEDBACK_LABELS:
        return FEEDBACK_LABELS[key], dict(FEEDBACK_STYLES[key])
    return str(key), {"color": f"C{i % 10}", "ls": ("-", "--", "-.", ":")[i % 4]}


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
        # open markers: a value of ours on top of the paper's at the same point leaves both visible
        axes[1].plot([w], [a], style, ms=8, mfc="none", mew=1.5, label=label, zorder=3)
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


def profile_curves(t, curves: dict, title: str = "", knots=(), styles: dict | None = None):
    """Position, velocity and acceleration against time (the paper's Fig. 4).

    ``curves`` maps a label to a ``(position, velocity, acceleration)`` triple
    of arrays shaped like ``t``; ``knots`` are times drawn as dotted lines;
    ``styles`` maps a label to line keywords (``color``, ``ls``, ``zorder``,
    ...) replacing the defaults.
    """
    if not curves:
        return placeholder(title or "profile", "no curve to draw")
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for label, (pos, vel, acc) in curves.items():
        kw = {"lw": 1.5, **(styles or {}).get(label, {})}
        for ax, y in zip(axes, (pos, vel, acc)):
            ax.plot(t, y, label=label, **kw)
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


#: drawn over every tracked curve, so that the plan is never hidden under them
PLAN_STYLE = {"color": "k", "ls": "--", "lw": 1.4, "zorder": 5}


def tracking(t, plan, runs: dict, title: str = "", own_panel=(), notes: dict | None = None, wide: float = 3.0):
    """Planned against tracked position, velocity and acceleration (the paper's Fig. 6).

    ``plan`` is the plan's ``(position, velocity, acceleration)``; ``runs``
    maps a feedback path (:data:`FEEDBACK_LABELS`) or a label to a tracked
    triple, ``notes`` a key to text added to its legend entry. The plan is
    drawn dashed black on top. The acceleration panel's limits are set by the
    plan and the runs not in ``own_panel``; a run in ``own_panel`` whose
    acceleration exceeds ``wide`` times the plan's peak (a raw measurement fed
    back makes the voltage, so the acceleration, noisy) gets a panel of its
    own below, with the plan drawn in it for scale.
    """
    if plan is None and not runs:
        return placeholder(title or "tracking", "no curve to draw")
    peak = float(np.max(np.abs(plan[2]))) if plan is not None else 0.0
    styled = [(key, *_style(key, i)) for i, key in enumerate(runs)]
    apart = [k for k in own_panel if k in runs
             and np.nanmax(np.abs(np.asarray(runs[k][2], float)), initial=0.0) > wide * max(peak, 1e-300)]
    fig, axes = plt.subplots(3 + bool(apart), 1, figsize=(7.5, 9.5 if apart else 8), sharex=True)
    if plan is not None:  # drawn first to lead the legends; its zorder keeps it on top
        for ax, y in zip(axes, plan):
            ax.plot(t, y, label="plan", **PLAN_STYLE)
        if apart:
            axes[3].plot(t, plan[2], label="plan", **PLAN_STYLE)
    for key, label, kw in styled:
        label += f" {notes[key]}" if notes and key in notes else ""
        for j, (ax, y) in enumerate(zip(axes, runs[key])):
            if j == 2 and key in apart:
                ax = axes[3]
            ax.plot(t, y, lw=1.2, label=label, **kw)
    # the acceleration panel at the scale of the plan and of the runs drawn in it
    main = [np.asarray(plan[2], float)] if plan is not None else []
    main += [np.asarray(runs[k][2], float) for k in runs if k not in apart]
    vals = np.concatenate([m[np.isfinite(m)] for m in main]) if main else np.zeros(0)
    if vals.size:
        lo, hi = float(vals.min()), float(vals.max())
        pad = 0.08 * (hi - lo or 1.0)
        axes[2].set_ylim(lo - pad, hi + pad)
    names = ["position [mm]", "velocity [mm/s]", "acceleration [mm/s$^2$]"]
    if apart:
        names.append("acceleration [mm/s$^2$]\n(own scale)")
    for ax, name in zip(axes, names):
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, loc="lower right")
    if apart:
        axes[3].legend(fontsize=8, loc="upper right")
        axes[2].set_title("acceleration of the plan and of the loops on an estimate", fontsize=8)
        axes[3].set_title("acceleration of the loop on the raw measurement, at its own scale (the plan for "
                          "comparison)", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    if title:
        axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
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
    """A figure with ``V[len(y), len(x)]`` drawn in log10 colours (non-positive and NaN cells blank), on log
    axes where the points are positive (:func:`_cell_edges`); returns ``(fig, ax, x_edges, y_edges)``."""
    fig, ax = plt.subplots(figsize=(7, 5))
    xs, ys = ("log" if np.min(x) > 0 else "linear"), ("log" if np.min(y) > 0 else "linear")
    xe, ye = _cell_edges(x, xs), _cell_edges(y, ys)
    mesh = ax.pcolormesh(xe, ye, np.log10(np.where(V > 0, V, np.nan)), shading="flat", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label=f"log10 {label}")
    ax.set_xscale(xs)
    ax.set_yscale(ys)
    return fig, ax, xe, ye


def heatmap(x, y, values, xlabel="", ylabel="", label="", title="", mark=None, flagged="flagged"):
    """``values[len(y), len(x)]`` as a log-colour heatmap. NaN cells are
    flagged: drawn grey and hatched, and named in the legend by ``flagged``
    (what a NaN cell means to the caller) with their count."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    V = np.asarray(values, dtype=float)
    if not np.isfinite(V).any():
        return placeholder(title or "heatmap", "no finite value to draw (every cell flagged)")
    fig, ax, xe, ye = _log_mesh(x, y, V, label)
    handles = []
    if mark is not None:
        (best,) = ax.plot([mark[0]], [mark[1]], "w*", ms=14, mec="k", label="best", zorder=4)
        handles.append(best)
    bad = ~np.isfinite(V)
    if bad.any():
        # pcolor (not pcolormesh): a mesh is drawn without its hatch
        ax.pcolor(xe, ye, np.ma.masked_where(~bad, np.ones_like(V)), cmap=ListedColormap([FLAGGED_COLOR]),
                  shading="flat", hatch="///", edgecolor="0.35", linewidth=0.0)
        handles.append(Patch(facecolor=FLAGGED_COLOR, edgecolor="0.35", hatch="///",
                             label=f"{flagged} ({int(bad.sum())} of {V.size} cells)"))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=9)
    if handles:
        # below the axes: inside, it would cover cells
        ax.legend(handles=handles, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=len(handles),
                  frameon=False)
    return fig


def bands(t, series: dict, ylabel: str = "", title: str = "", notes: dict | None = None):
    """Percentile bands over seeds against time: ``series`` maps a feedback
    path (:data:`FEEDBACK_LABELS`) or a label to ``(p5, median, p95)``
    arrays shaped like ``t``; ``notes`` a key to text added to its legend
    entry. The bands are drawn first and every median on top of all of them,
    each in its own line style; a lower panel gives each median's difference
    from the first one's, so that medians closer than a line's width are
    still told apart."""
    finite = {k: v for k, v in series.items() if np.isfinite(np.asarray(v[1])).any()}
    if not finite:
        return placeholder(title or "bands", "no run left to draw (all flagged or none)")
    many = len(finite) > 1
    if many:
        fig, (ax, dx) = plt.subplots(2, 1, figsize=(7.5, 5.8), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    else:
        fig, ax = plt.subplots(figsize=(7.5, 4))
    styled = [(k, *_style(k, i)) for i, k in enumerate(finite)]
    for k, label, kw in styled:
        lo, _, hi = finite[k]
        ax.fill_between(t, lo, hi, color=kw["color"], alpha=0.2, lw=0, zorder=1,
                        label=f"{label}{' ' + notes[k] if notes and k in notes else ''}: p5-p95")
    n = len(styled)
    first_key, first_label, _ = styled[0]
    for i, (k, label, kw) in enumerate(styled):
        # the first drawn widest, the later ones narrower on top: coincident medians stay visible
        lw = 1.2 + 0.7 * (n - 1 - i)
        mark = dict(marker="os^D"[i % 4], markevery=(i * max(len(t) // (8 * n), 1), max(len(t) // 8, 1)), ms=4)
        ax.plot(t, finite[k][1], lw=lw, zorder=3 + i, label=f"{label}: median", **kw, **mark)
        if many:
            dx.plot(t, np.asarray(finite[k][1]) - np.asarray(finite[first_key][1]), lw=1.2, zorder=3 + i, **kw,
                    **mark)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if not many:
        ax.legend(fontsize=7)
    if many:
        dx.set_ylabel("median minus\nthe first's" + (f" [{ylabel.rsplit('[', 1)[1]}" if "[" in ylabel else ""),
                      fontsize=8)
        dx.set_title(f"difference of each median from that of {first_label}", fontsize=8)
        dx.grid(True, alpha=0.3)
        dx.set_xlabel("time [s]")
    else:
        ax.set_xlabel("time [s]")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    if many:  # below the panels: over the curves it would hide the peaks of the error
        fig.legend(*ax.get_legend_handles_labels(), loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2,
                   fontsize=7, frameon=False)
    return fig


def histogram(samples: dict, xlabel: str = "", title: str = "", bins: int = 60):
    """Overlaid histograms of the finite values of each labelled sample (keys:
    feedback paths or labels): light filled bars with each sample's outline on
    top in its own line style, so that one sample's bars under another's stay
    visible."""
    clean = {k: np.asarray(v, float)[np.isfinite(np.asarray(v, float))] for k, v in samples.items()}
    clean = {k: v for k, v in clean.items() if v.size}
    if not clean:
        return placeholder(title or "histogram", "no finite value to draw (all runs flagged or none)")
    lo = min(v.min() for v in clean.values())
    hi = max(v.max() for v in clean.values())
    edges = np.linspace(lo, hi if hi > lo else lo + 1.0, bins + 1)
    fig, ax = plt.subplots(figsize=(7.5, 4))
    for i, k in enumerate(clean):
        label, kw = _style(k, i)
        v = clean[k]
        ax.hist(v, bins=edges, alpha=0.25, color=kw["color"], zorder=1)
        ax.hist(v, bins=edges, histtype="step", lw=1.6, color=kw["color"], ls=kw["ls"], zorder=3 + i,
                label=f"{label} (n = {v.size})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("seeds")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return fig


def _label(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def _scale_of(values, log: bool = False) -> str:
    """``log`` for an axis declared log-spaced (``log = true``: its points are
    evenly spaced on a log scale, whatever their range) or one spanning over
    100x; ``linear`` otherwise, and wherever a value is not positive."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0 or v.min() <= 0:
        return "linear"
    return "log" if log or (v.size > 1 and v.max() / v.min() > 100) else "linear"


def _cell_edges(v, scale: str) -> np.ndarray:
    """The edges of the cells of the sorted points ``v``: midway between
    neighbours, on a log axis midway in log (geometric means), so that each
    point sits inside its own cell (matplotlib's ``shading="auto"`` takes linear
    midpoints, which on a log axis squeezed the first cell to a sliver off its
    point); the outer edges half a step out (one point: a factor 2, or +-0.5)."""
    v = np.asarray(v, dtype=float)
    u = np.log10(v) if scale == "log" else v
    if u.size == 1:
        half = math.log10(2.0) if scale == "log" else 0.5 * (abs(u[0]) or 1.0)
        e = np.array([u[0] - half, u[0] + half])
    else:
        mid = 0.5 * (u[1:] + u[:-1])
        e = np.concatenate([[u[0] - (mid[0] - u[0])], mid, [u[-1] + (u[-1] - mid[-1])]])
    return 10.0**e if scale == "log" else e


def _grid_panel(ax, fig, x, y, V, xlabel, ylabel, label, xlog=False, ylog=False, every=None):
    """One heatmap panel over a rectangular grid (``x`` and ``y`` sorted);
    flagged (NaN) cells hatched grey. ``every``: the values of all the
    figure's panels, which then share one colour scale (small multiples whose
    colours mean the same)."""
    finite = np.asarray(V if every is None else every, dtype=float)
    finite = finite[np.isfinite(finite)]
    log = finite.size > 1 and finite.min() > 0 and finite.max() / finite.min() > 30
    shown = np.log10(np.where(V > 0, V, np.nan)) if log else V
    lim = {}
    if every is not None and finite.size:
        lo, hi = (np.log10(finite.min()), np.log10(finite.max())) if log else (finite.min(), finite.max())
        lim = {"vmin": lo, "vmax": hi}
    xs, ys = _scale_of(x, xlog), _scale_of(y, ylog)
    xe, ye = _cell_edges(x, xs), _cell_edges(y, ys)
    ax.set_facecolor("0.8")
    mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(shown), shading="flat", cmap="viridis", **lim)
    if (~np.isfinite(V)).any():
        ax.pcolor(xe, ye, np.ma.masked_where(np.isfinite(V), np.ones_like(V)), hatch="///", alpha=0.0,
                  shading="flat")
    fig.colorbar(mesh, ax=ax, label=("log10 " if log else "") + label)
    ax.set_xscale(xs)
    ax.set_yscale(ys)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)


def sweep(table, axes: list, metric: str, units: dict, title: str = "", max_panels: int = 12,
          log_axes=(), zipped: dict | None = None):
    """A metric over a sweep's axes: a line for one axis, a heatmap for two,
    small multiples (one heatmap of the last two axes per value of the
    others) beyond. Flagged rows (NaN) are left out of lines and hatched grey
    in heatmaps; a placeholder says when nothing is finite.

    ``log_axes`` are drawn on a log scale (the study's ``log = true`` axes);
    ``zipped`` maps a drawn axis to the axes that move with it, which its
    label names."""
    import pandas as pd

    zipped = zipped or {}

    def axis_label(a):
        with_ = zipped.get(a, ())
        return _label(a, units.get(a, "")) + (f", zipped with {', '.join(with_)}" if with_ else "")

    y_all = np.asarray(table[metric], dtype=float)
    if not np.isfinite(y_all).any():
        return placeholder(title or metric, f"no finite value of {metric} in any row (see the table's status)")
    label = _label(metric, units.get(metric, ""))
    if len(axes) == 1:
        a = axes[0]
        order = np.argsort(np.asarray(table[a], dtype=float), kind="stable")
        x, y = np.asarray(table[a], dtype=float)[order], y_all[order]
        fig, ax = plt.subplots(figsize=(6.5, 4))
        ok = np.isfinite(y)
        ax.plot(x[ok], y[ok], "-", color="C0", lw=1.5, marker="." if ok.sum() <= 60 else None)
        ax.set_xscale(_scale_of(x, a in log_axes))
        ax.set_yscale(_scale_of(y[ok]))
        ax.set_xlabel(axis_label(a))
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
    every = np.concatenate([np.asarray(g[metric], dtype=float) for _, g in shown]) if outer else None
    for ax, (key, grp) in zip(axs.flat, shown):
        piv = pd.pivot_table(grp, index=ya, columns=xa, values=metric, aggfunc="first", dropna=False)
        _grid_panel(ax, fig, piv.columns.to_numpy(float), piv.index.to_numpy(float), piv.to_numpy(float),
                    axis_label(xa), axis_label(ya), label, xa in log_axes, ya in log_axes, every=every)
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


def tuning_convergence(curves: list, title: str = "", unit: str = ""):
    """The objective of the best feasible iterate so far against the
    evaluations, one line per start; ``curves`` holds ``(evals, objective)``
    per start (NaN until the first feasible iterate). A start with no
    feasible iterate has no line; the legend names those starts apart (each
    start keeps its own number)."""
    drawn = [(k, c) for k, c in enumerate(curves) if len(c[0]) and np.isfinite(np.asarray(c[1], float)).any()]
    if not drawn:
        return placeholder(title or "convergence", "no feasible iterate to draw")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for n, (k, (ev, obj)) in enumerate(drawn):
        ax.step(ev, obj, where="post", lw=1, alpha=0.8, label=f"start {k}" if n < 10 else None)
    # the legend had listed starts that drew no line (a results review): they are named apart
    none = sorted(set(range(len(curves))) - {k for k, _ in drawn})
    if none:
        ax.plot([], [], " ", label=f"no feasible iterate: start{'s' if len(none) > 1 else ''} "
                                   + ", ".join(str(k) for k in none))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("objective and gradient evaluations")
    ax.set_ylabel(_label("objective of the best feasible iterate so far", unit))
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
    fig, ax, _, _ = _log_mesh(kp, ki, V, label)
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


def _margin_text(gain_margin, phase_margin, stable: bool = True):
    # no crossover: an infinite margin of a stable loop, no margin at all of an unstable one (cli's rule)
    none = "inf" if stable else "none"
    gm = (f"{none} (no phase crossover)" if gain_margin == np.inf else
          f"{gain_margin:.4g} ({20 * np.log10(gain_margin):.2f} dB)")  # the CLI's digits: 1.003, not 1
    pm = f"{none} (no gain crossover)" if phase_margin == np.inf else f"{phase_margin:.1f} deg"
    return f"gain margin {gm}, phase margin {pm}" + ("" if stable else "; the closed loop is unstable")


def bode(fr, title: str = "", stable: bool = True):
    """Magnitude and phase of the sampled open loop against frequency, with
    the gain margin (at the phase crossover) and the phase margin (at the
    gain crossover) marked. ``fr`` is a
    :class:`jaxtraj.frequency.FrequencyResponse` (computed there)."""
    w, mag, ph = np.asarray(fr.w), np.asarray(fr.magnitude_db), np.asarray(fr.phase_deg)
    ok = np.isfinite(mag) & np.isfinite(ph)
    if not ok.any():
        return placeholder(title or "Bode", "no finite open loop to draw (the discretised model is not finite)")
    fig, (am, ap) = plt.subplots(2, 1, figsize=(7.5, 7), sharex=True)
    am.semilogx(w[ok], mag[ok], color="C0", lw=1.5, label="|L|")
    ap.semilogx(w[ok], ph[ok], color="C0", lw=1.5, label="arg L")
    am.axhline(0.0, color="0.4", lw=0.8, ls=":")
    # the -180 deg lines (mod 360) within the phase drawn (it is unwrapped), the one of the margins at least
    lo, hi = float(ph[ok].min()), float(ph[ok].max())
    ks = set(range(int(np.ceil((lo + 180) / 360)), int(np.floor((hi + 180) / 360)) + 1))
    if np.isfinite(fr.gain_crossover) and np.isfinite(fr.phase_margin):
        ks.add(int(np.round((np.interp(fr.gain_crossover, w[ok], ph[ok]) - fr.phase_margin + 180) / 360)))
    for k in sorted(ks):
        ap.axhline(-180.0 + 360.0 * k, color="0.4", lw=0.8, ls=":")
    if np.isfinite(fr.phase_crossover):
        wpc, db = fr.phase_crossover, -20 * np.log10(fr.gain_margin)
        am.annotate("", xy=(wpc, 0.0), xytext=(wpc, db), arrowprops={"arrowstyle": "<->", "color": "C3", "lw": 1.5})
        am.plot([wpc], [db], "o", color="C3", ms=5, zorder=4,
                label=f"gain margin {fr.gain_margin:.3g} ({-db:.1f} dB) at {wpc:.4g} rad/s")
        ap.plot([wpc], [np.interp(wpc, w[ok], ph[ok])], "o", color="C3", ms=5, zorder=4,
                label=f"phase crossover (arg L = -180 deg), {wpc:.4g} rad/s")
    if np.isfinite(fr.gain_crossover):
        wgc, at = fr.gain_crossover, float(np.interp(fr.gain_crossover, w[ok], ph[ok]))
        ap.annotate("", xy=(wgc, at), xytext=(wgc, at - fr.phase_margin),
                    arrowprops={"arrowstyle": "<->", "color": "C2", "lw": 1.5})
        ap.plot([wgc], [at], "s", color="C2", ms=5, zorder=4,
                label=f"phase margin {fr.phase_margin:.1f} deg at {wgc:.4g} rad/s")
        am.plot([wgc], [0.0], "s", color="C2", ms=5, zorder=4, label=f"gain crossover (|L| = 1), {wgc:.4g} rad/s")
    for ax in (am, ap):
        ax.axvline(fr.nyquist, color="0.5", lw=0.8, ls="--")
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="lower left")
    am.text(fr.nyquist, 1.0, " Nyquist pi/T", transform=am.get_xaxis_transform(), fontsize=7, va="top", ha="right",
            rotation=90, color="0.4")
    am.set_ylabel("|L| [dB]")
    ap.set_ylabel("arg L [deg]")
    ap.set_xlabel("frequency w [rad/s]")
    am.set_title((title + "\n" if title else "") + _margin_text(fr.gain_margin, fr.phase_margin, stable), fontsize=9)
    fig.tight_layout()
    return fig


def nyquist(fr, title: str = "", radius: float = 2.5, stable: bool = True):
    """The Nyquist curve of the sampled open loop (positive frequencies solid,
    their mirror dashed) near the critical point -1, with the unit circle,
    the gain margin (where the curve crosses the negative real axis) and the
    phase margin (where it crosses the unit circle) marked; ``fr`` as in
    :func:`bode`. The window is ``radius`` around the origin: with integral
    action ``|L|`` grows without bound at low frequency."""
    L = np.asarray(fr.L)
    ok = np.isfinite(L)
    if not ok.any():
        return placeholder(title or "Nyquist", "no finite open loop to draw (the discretised model is not finite)")
    # points far outside the window only slow the drawing (the lines leaving it are kept)
    far = np.abs(L) > 100 * radius
    Lp = np.where(ok & ~far, L, np.nan)
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    ax.plot(Lp.real, Lp.imag, color="C0", lw=1.5, label="L(e^{jwT}), 0 < w < pi/T")
    ax.plot(Lp.real, -Lp.imag, color="C0", lw=1.0, ls="--", alpha=0.7, label="mirror, negative w")
    th = np.linspace(0, 2 * np.pi, 361)
    ax.plot(np.cos(th), np.sin(th), color="0.5", lw=0.8, ls=":", label="unit circle")
    ax.plot([-1], [0], "+", color="k", ms=12, mew=2, label="critical point -1")
    if np.isfinite(fr.phase_crossover):
        x = complex(fr.L_phase_crossover)
        ax.plot([x.real], [x.imag], "o", color="C3", ms=6, zorder=4,
                label=f"phase crossover: -1/GM = {x.real:.3g} (gain margin {fr.gain_margin:.3g})")
        ax.annotate("", xy=(-1, 0), xytext=(x.real, 0), arrowprops={"arrowstyle": "<->", "color": "C3", "lw": 1.2})
    if np.isfinite(fr.gain_crossover):
        x = complex(fr.L_gain_crossover)
        ax.plot([x.real], [x.imag], "s", color="C2", ms=6, zorder=4,
                label=f"gain crossover (|L| = 1): phase margin {fr.phase_margin:.1f} deg")
        # the arc from -1 to the crossover on the unit circle: the phase margin
        a = np.radians(np.linspace(180.0, 180.0 + (np.degrees(np.angle(x)) % 360.0 - 180.0), 60))
        ax.plot(np.cos(a), np.sin(a), color="C2", lw=2.0)
    ax.axhline(0, color="0.6", lw=0.6)
    ax.axvline(0, color="0.6", lw=0.6)
    ax.set_xlim(-radius, radius)
    ax.set_ylim(-radius, radius)
    ax.set_aspect("equal")
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title((title + "\n" if title else "") + _margin_text(fr.gain_margin, fr.phase_margin, stable)
                 + f"\n(window |Re|, |Im| <= {radius:g}; |L| grows without bound as w -> 0)", fontsize=9)
    return fig
