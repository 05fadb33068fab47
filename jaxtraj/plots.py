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

__all__ = ["save", "placeholder", "peaks_vs_split", "profile_curves"]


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
