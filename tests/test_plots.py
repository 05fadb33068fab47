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


# ---------------------------------------------------------------- figures fit for a report

import json  # noqa: E402

import matplotlib.colors as mcolors  # noqa: E402
import pytest  # noqa: E402

from jaxtraj import specs as S  # noqa: E402


def _legend_texts(fig):
    legends = [ax.get_legend() for ax in fig.axes] + list(fig.legends)
    return [t.get_text() for lg in legends if lg is not None for t in lg.get_texts()]


def test_every_feedback_path_has_words_without_underscores():
    assert set(plots.FEEDBACK_LABELS) == set(S.FEEDBACKS) == set(plots.FEEDBACK_STYLES)
    for name in S.FEEDBACKS:
        assert "_" not in plots.feedback_label(name) and plots.feedback_label(name).startswith("PID on the ")
    # distinct colours and line styles: curves of two paths drawn on top of each other stay apart
    assert len({(s["color"], s["ls"]) for s in plots.FEEDBACK_STYLES.values()}) == len(S.FEEDBACKS)
    assert len({s["color"] for s in plots.FEEDBACK_STYLES.values()}) == len(S.FEEDBACKS)


def test_flagged_heatmap_cells_are_drawn_grey_hatched_and_explained():
    V = np.array([[np.nan, 0.1, 0.2], [0.05, np.nan, 0.3], [0.01, 0.02, 0.03]])
    fig = plots.heatmap([1e-2, 1e-1, 1.0], [10.0, 100.0, 1000.0], V, label="e", mark=(1e-2, 1000.0),
                        flagged="flagged: diverged or unstable")
    ax = fig.axes[0]
    hatched = [c for c in ax.collections if c.get_hatch()]
    assert len(hatched) == 1 and len(hatched[0].get_paths()) == 2  # the two NaN cells, and only them
    face = mcolors.to_rgba(ax.get_facecolor())
    for rgba in hatched[0].get_facecolors():
        assert tuple(rgba) != face and tuple(rgba[:3]) != (1.0, 1.0, 1.0)  # visible on the axes' background
    assert "flagged: diverged or unstable (2 of 9 cells)" in _legend_texts(fig)
    # no white text left over anywhere (the old note was white on white)
    assert not [t for t in ax.texts if mcolors.to_rgb(t.get_color()) == (1.0, 1.0, 1.0)]


def test_the_gain_heatmap_keeps_every_kp_and_kd_an_all_flagged_row_included():
    """pid_gains' heatmap of one Ki: a Kp row or a Kd column whose every cell is
    flagged stays in the grid and in the legend's count (``pivot_table`` had
    dropped them: 133 of the 500 cells drawn, 56 counted flagged of 423)."""
    import pandas as pd

    from jaxtraj.study import pid_gains

    kp, kd = np.meshgrid([1.0, 10.0, 100.0], [0.01, 0.1, 1.0], indexing="ij")
    rms = np.arange(9.0).reshape(3, 3) + 1.0
    rms[0, :] = np.nan  # every cell of Kp 1 flagged
    rms[:, 2] = np.nan  # and of Kd 1
    sl = pd.DataFrame({"kp": kp.ravel(), "kd": kd.ravel(), "rms_error": rms.ravel()})
    piv = pid_gains._rms_cells(sl)
    assert list(piv.index) == [1.0, 10.0, 100.0] and list(piv.columns) == [0.01, 0.1, 1.0]
    np.testing.assert_array_equal(piv.to_numpy(), rms)  # each cell its own row's value, NaN where flagged
    fig = plots.heatmap(piv.columns.to_numpy(), piv.index.to_numpy(), piv.to_numpy(), flagged="flagged")
    assert "flagged (5 of 9 cells)" in _legend_texts(fig)
    with pytest.raises(ValueError):  # one row per cell: two runs of one gain set are an error, not a mean
        pid_gains._rms_cells(pd.concat([sl, sl.iloc[:1]]))


def test_a_log_axis_heatmap_puts_each_point_in_its_own_cell():
    """The gain heatmaps (pid_gains, tuning) are drawn on log axes with cell
    edges midway in log: linear midpoints had put the first cell of
    [1, 100, 300] at 48-50, off its point, clipped on a log axis."""
    V = np.arange(9.0).reshape(3, 3) + 1.0
    fig = plots.heatmap([1.0, 100.0, 300.0], [0.01, 0.1, 1.0], V, label="e")
    ax = fig.axes[0]
    assert (ax.get_xscale(), ax.get_yscale()) == ("log", "log")
    xy = ax.collections[0].get_coordinates()
    np.testing.assert_allclose(xy[0, :, 0], [0.1, 10.0, np.sqrt(3e4), 300.0 * np.sqrt(3.0)], rtol=1e-12)
    np.testing.assert_allclose(xy[:, 0, 1], 10.0 ** np.array([-2.5, -1.5, -0.5, 0.5]), rtol=1e-12)


def test_tracking_draws_the_plan_on_top_and_the_raw_measurement_apart():
    t = np.linspace(0, 2, 401)
    plan = (t, np.ones_like(t), 270 * np.sin(np.pi * t))
    rng = np.random.default_rng(0)
    runs = {"measurement": (t, np.ones_like(t), 2000 * rng.standard_normal(t.size)),
            "ekf": (t, np.ones_like(t), plan[2] + 50 * rng.standard_normal(t.size)),
            "ekf_model": (t, np.ones_like(t), plan[2] + 30 * rng.standard_normal(t.size))}
    fig = plots.tracking(t, plan, runs, own_panel=("measurement",))
    assert len(fig.axes) == 4
    acc, own = fig.axes[2], fig.axes[3]
    for ax in fig.axes:
        plan_line = next(ln for ln in ax.lines if ln.get_label() == "plan")
        assert plan_line.get_linestyle() == "--" and mcolors.to_rgb(plan_line.get_color()) == (0.0, 0.0, 0.0)
        assert plan_line.get_zorder() > max(ln.get_zorder() for ln in ax.lines if ln is not plan_line)
    # the acceleration panel at the scale of the plan and the estimate-fed loops, the measurement-fed in its own
    lo, hi = acc.get_ylim()
    span = max(np.abs(np.concatenate([plan[2], runs["ekf"][2], runs["ekf_model"][2]])))
    assert span < max(abs(lo), abs(hi)) < 1.3 * span
    assert plots.feedback_label("measurement") not in [ln.get_label() for ln in acc.lines]
    assert plots.feedback_label("measurement") in [ln.get_label() for ln in own.lines]
    texts = _legend_texts(fig)
    assert texts and not [s for s in texts if "_" in s]
    assert plots.feedback_label("ekf_model") in texts


def test_every_median_is_visible_in_the_bands():
    t = np.linspace(0, 1, 200)
    mid = np.sin(6 * t)
    series = {"measurement": (mid - 0.1, mid, mid + 0.1), "ekf": (mid - 0.1, mid + 0.02, mid + 0.1),
              "ekf_model": (mid - 0.1, mid.copy(), mid + 0.1)}  # the same median as the measurement's
    fig = plots.bands(t, series, ylabel="e [mm]", notes={k: "(8 seeds)" for k in series})
    ax = fig.axes[0]
    medians = [ln for ln in ax.lines if ln.get_label().endswith("median")]
    assert len(medians) == 3
    # each in its own (line style, marker), above every band, the later ones narrower
    assert len({(ln.get_linestyle(), ln.get_marker()) for ln in medians}) == 3
    assert min(ln.get_zorder() for ln in medians) > max(c.get_zorder() for c in ax.collections)
    widths = [ln.get_linewidth() for ln in medians]
    assert widths == sorted(widths, reverse=True) and widths[0] > widths[-1]
    # the lower panel shows the differences from the first median (zero for ekf_model here)
    diff = fig.axes[1].lines
    assert len(diff) == 3 and np.allclose(diff[2].get_ydata(), 0.0)
    texts = _legend_texts(fig)
    assert len(texts) == 6 and not [s for s in texts if "_" in s]


def test_the_marked_points_of_the_split_sweep_each_have_their_own_style():
    w = np.linspace(0.05, 0.5, 30)
    a = 1.5 * 120 / (4 * w * (1 - w))
    marks = [("paper, w = 0.21", 0.21, 270.0, "rx"), ("paper, w = 0.305", 0.305, 200.0, "r+"),
             ("jaxtraj, w = 0.21", 0.21, 271.2, "ko"), ("jaxtraj, w = 0.305", 0.305, 212.3, "ms")]
    fig = plots.peaks_vs_split(w, a / 3, a, a * 10, marks=marks)
    pts = [ln for ln in fig.axes[1].lines if ln.get_label() in {m[0] for m in marks}]
    assert len({(ln.get_marker(), mcolors.to_rgb(ln.get_color())) for ln in pts}) == 4
    assert [t for t in _legend_texts(fig)] == [m[0] for m in marks]


@pytest.mark.parametrize("fmt,magic", [("png", b"\x89PNG"), ("svg", b"<?xml"), ("pdf", b"%PDF")])
def test_save_writes_each_format_the_same_bytes_twice(tmp_path, fmt, magic):
    def fig():
        return plots.heatmap([1.0, 2.0], [1.0, 2.0], np.array([[1.0, np.nan], [2.0, 3.0]]), title="t")

    a = plots.save(fig(), tmp_path / f"a_w0.21.{fmt}")
    b = plots.save(fig(), tmp_path / f"b_w0.21.{fmt}")
    assert a == f"a_w0.21.{fmt}"  # a stem with a dot of its own keeps it
    data = (tmp_path / a).read_bytes()
    assert data.startswith(magic) and data == (tmp_path / b).read_bytes()


def test_save_refuses_an_unknown_format(tmp_path):
    with pytest.raises(ValueError, match=r"format = 'jpg': must be one of 'png', 'svg', 'pdf'"):
        plots.save(plots.placeholder("t", "m"), tmp_path / "a.jpg")
    assert not (tmp_path / "a.jpg").exists()


def test_cli_format_choices_are_the_plots_formats_and_reach_the_runner(monkeypatch, capsys):
    from jaxtraj import cli
    from jaxtraj import study as St

    st = cli.build_parser()._subparsers._group_actions[0].choices["study"]
    fmt = next(a for a in st._actions if a.dest == "format")
    assert tuple(fmt.choices) == plots.FIGURE_FORMATS and fmt.default == "png"
    seen = []
    monkeypatch.setattr(St, "run_study", lambda *a, **kw: (seen.append(kw["format"]), (None, None))[1])
    for argv in (["--format", "pdf"], []):
        assert cli.main(["study", "split_sweep", "--quick", *argv]) == 0
    assert seen == ["pdf", "png"]


def test_a_bad_format_is_refused_before_anything_runs(tmp_path, capsys):
    from jaxtraj import cli
    from jaxtraj import study as St
    from jaxtraj.config import ConfigError

    with pytest.raises(ConfigError, match=r"format = 'jpg': must be one of 'png', 'svg', 'pdf'"):
        St.run_study("split_sweep", out=tmp_path / "o", quick=True, progress=False, format="jpg")
    assert not (tmp_path / "o").exists()
    assert cli.main(["study", "split_sweep", "--quick", "--out", str(tmp_path / "o"), "--format", "jpg"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--format" in err and "'jpg'" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


_SMALL_MONTECARLO = """
study = "montecarlo"
[move]
splits = [0.21]
shapes = [0.5]
[loop]
settle = 0.1
[gains]                # the stiff set: the constant-velocity EKF's loop diverges on every seed
kp = [50.0, 300.0]
ki = [200.0, 3000.0]
kd = [0.2, 1.0]
[seeds]
count = 8
chunk = 8
trajectories = 4
[sensitivity]
range_std = []
azimuth_std = []
q = []
"""


@pytest.fixture(scope="module")
def montecarlo_svg(tmp_path_factory):
    """One small Monte Carlo study (one plan, two gain sets, 8 seeds, every feedback path) with SVG figures,
    for the format and the legends."""
    from jaxtraj import study as St

    folder = tmp_path_factory.mktemp("mc")
    (folder / "small.toml").write_text(_SMALL_MONTECARLO)
    target, output = St.run_study(str(folder / "small.toml"), out=folder / "svg", progress=False, format="svg")
    return target, output


def test_the_study_writes_the_format_asked_for_and_lists_it(montecarlo_svg):
    target, output = montecarlo_svg
    man = json.loads((target / "manifest.json").read_text())
    assert man["figure_format"] == "svg"
    assert sorted(man["figures"]) == sorted(f"{stem}.svg" for stem in output.figures)
    assert "fig6_tracking.svg" in man["figures"] and "error_bands_gains0.svg" in man["figures"]
    for f in man["figures"]:
        assert (target / f).read_bytes().startswith(b"<?xml")
    assert not list(target.glob("*.png"))


def test_montecarlo_figures_name_the_paths_in_words(montecarlo_svg):
    _, output = montecarlo_svg
    for stem, fig in output.figures.items():
        texts = _legend_texts(fig)
        assert texts, stem
        assert not [s for s in texts if "_" in s], (stem, texts)
    fig6 = output.figures["fig6_tracking"]
    assert len(fig6.axes) == 4  # the raw measurement's acceleration in its own panel
    assert plots.feedback_label("measurement") in _legend_texts(fig6)


def test_a_path_flagged_on_every_seed_is_named_in_the_titles(montecarlo_svg):
    """At Kp 300 the constant-velocity EKF's loop diverges on every seed: its line and its histogram had
    been left out without a word (a results review). The titles now say so; the moderate set says nothing."""
    _, output = montecarlo_svg
    ekf = plots.feedback_label("ekf")
    for stem, n in (("error_bands_gains1", 4), ("rms_histogram_gains1", 8)):
        title = output.figures[stem].axes[0].get_title()
        assert f"{ekf}: flagged on all {n} seeds, not drawn" in title, (stem, title)
        legend = " ".join(_legend_texts(output.figures[stem]))
        assert ekf not in legend and plots.feedback_label("ekf_model") in legend, (stem, legend)
    for stem in ("error_bands_gains0", "rms_histogram_gains0"):
        assert "not drawn" not in output.figures[stem].axes[0].get_title(), stem


def test_the_convergence_figure_keeps_each_starts_number_and_names_those_without_a_line():
    nan = np.full(3, np.nan)
    curves = [(np.array([1.0, 2.0, 3.0]), nan), (np.array([1.0, 2.0, 3.0]), np.array([np.nan, 2.0, 1.5])),
              (np.array([]), np.array([]))]
    fig = plots.tuning_convergence(curves, "t", unit="mm")
    assert _legend_texts(fig) == ["start 1", "no feasible iterate: starts 0, 2"]
    assert fig.axes[0].get_ylabel() == "objective of the best feasible iterate so far [mm]"
    assert "no feasible iterate" in _texts(plots.tuning_convergence([curves[0]], "t"))
