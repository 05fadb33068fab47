"""Figures never crash on empty or all-flagged data: they become annotated
placeholders (RELIABILITY case 28)."""

import numpy as np

from jaxtraj import plots


def _texts(fig):
    return " ".join(t.get_text() for ax in fig.axes for t in ax.texts)


def test_all_flagged_sweep_gives_placeholder(tmp_path):
    nan = np.full(5, np.nan)
    fig = plots.peaks_vs_split(np.linspace(0.1, 0.5, 5), nan, nan, nan, title="t")
    assert "no feasible split ratio" in _texts(fig)
    assert plots.save(fig, tmp_path / "a.png") == "a.png" and (tmp_path / "a.png").stat().st_size > 0


def test_partly_flagged_sweep_says_how_many_rows_are_missing():
    a = np.array([300.0, np.nan, 250.0, 200.0])
    fig = plots.peaks_vs_split(np.array([0.2, 0.25, 0.3, 0.4]), a / 3, a, a * 10)
    assert "1 flagged rows not drawn" in _texts(fig)


def test_empty_curves_landscape_and_traces_give_placeholders():
    assert "no curve" in _texts(plots.profile_curves(np.linspace(0, 1, 3), {}))
    V = np.full((3, 3), np.inf)
    assert "no finite objective" in _texts(plots.landscape(np.arange(3.0), np.arange(3.0), V, {}))
    assert "no trace" in _texts(plots.convergence({}, best=1.0))
