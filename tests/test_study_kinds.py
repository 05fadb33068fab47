"""The builder and the spec-based study kinds: build.run_one equals the loop
assembled by hand; batch.cross; the ``sweep`` kind (optimum, tracking with
rows grouped into compiles, Monte Carlo statistics) and the ``sensitivity``
kind (autodiff against the closed forms and against finite differences);
a user's own kind through ``register``; ``study --check`` / ``--describe``
and bad study files."""

import json
import math

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from jaxtraj import answers
from jaxtraj import batch as BT
from jaxtraj import build as B
from jaxtraj import cli
from jaxtraj import closed_loop as CL
from jaxtraj import ekf as E
from jaxtraj import feedback as FB
from jaxtraj import montecarlo as MC
from jaxtraj import pid, plant, profile
from jaxtraj import specs as S
from jaxtraj import study as St
from jaxtraj.config import ConfigError, Field
from jaxtraj.study import specfile as SF
from jaxtraj.study.base import REGISTRY, Study, StudyOutput, common_schema

SETTLE = 0.1  # short horizons: every loop here is 2.1 s of 1 ms steps (or 1050 steps of 2 ms)
METRICS = [m for m in CL.Metrics._fields if m != "status"]


def _main(capsys, *argv):
    rc = cli.main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _close(a, b, rtol):
    """Equal to ``rtol`` relative (NaN only where both are NaN)."""
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=rtol, atol=0, equal_nan=True)


# ---------------------------------------------------------------------------
# 1. the builder equals the loop assembled by hand


def test_run_one_equals_hand_assembly_encoder():
    specs = S.make(controller={"kp": 80.0}, move={"split": 0.3}, sensor={"feedback": "encoder"},
                   loop={"settle": SETTLE})
    m, est = B.run_one(specs)
    dt, n = 1e-3, B.n_steps(2.0, SETTLE, 1e-3)
    assert n == 2100
    d = plant.discretize(*plant.state_space(plant.paper_servo()), dt)
    hand = CL.simulate(profile.three_stage_split(2.0, 120.0, 0.3), *d, pid.PIDGains(80.0, 200.0, 0.2),
                       pid.PIDOptions(form="incremental"), CL.LoopOptions(dt, n))
    assert int(m.status) == int(hand.status) == 0 and est == {}
    assert 0.01 < float(m.rms_error) < 1.0  # a real loop, not zeros
    for k in METRICS:
        _close(getattr(m, k), getattr(hand, k), 1e-12)
    # a new value (kp) reuses the compile and changes the result
    m2, _ = B.run_one(S.replace(specs, {"controller.kp": 120.0}))
    assert abs(float(m2.rms_error) / float(m.rms_error) - 1) > 1e-3


def test_run_one_equals_hand_assembly_ekf():
    specs = S.make(controller={"kp": 80.0}, move={"split": 0.3}, sensor={"feedback": "ekf"}, filter={"q": 10.0},
                   loop={"settle": SETTLE}, seeds={"first": 5})
    m, est = B.run_one(specs)
    dt, n = 1e-3, 2100
    d = plant.discretize(*plant.state_space(plant.paper_servo()), dt)
    cfg = FB.EKFConfig(q=10.0, P0=jnp.array([[0.0025, 0.0], [0.0, 1.0]]), nees_limit=100.0)
    fb = FB.ekf(E.Sensor(60.0, 150.0, -math.pi / 2, 0.05, 3e-4), dt, cfg)
    hm, hest = CL.track(profile.three_stage_split(2.0, 120.0, 0.3), d.Ad, d.Bd, pid.PIDGains(80.0, 200.0, 0.2), fb,
                        pid.PIDOptions(form="incremental"), CL.LoopOptions(dt, n), MC.seed_key(0, 5))
    assert int(m.status) == int(hm.status) == 0  # q = 10: the filter does not diverge
    for k in METRICS:
        _close(getattr(m, k), getattr(hm, k), 1e-12)
    assert set(est) == set(hest) and float(est["nees"]) > 0
    for k in hest:
        _close(est[k], hest[k], 1e-12)
    # another seed is other noise
    m6, _ = B.run_one(S.replace(specs, {"seeds.first": 6}))
    assert abs(float(m6.rms_error) - float(m.rms_error)) > 1e-9


# ---------------------------------------------------------------------------
# 2. crossing and zipping


def test_cross_multiplies_zips_and_varies_the_last_axis_fastest():
    axes = {"a": np.array([1.0, 2.0]), "b": np.array([10.0, 20.0, 30.0]), "c": np.array([100.0, 200.0, 300.0]),
            "d": np.array([7.0, 8.0])}
    r = BT.cross(axes, [["b", "c"]])
    assert list(r) == ["a", "b", "c", "d"]
    assert all(len(v) == 2 * 3 * 2 for v in r.values())
    assert r["a"].tolist() == [1.0] * 6 + [2.0] * 6
    assert r["b"].tolist() == [10.0, 10.0, 20.0, 20.0, 30.0, 30.0] * 2
    np.testing.assert_array_equal(r["c"], r["b"] * 10)  # zipped: they move together
    assert r["d"].tolist() == [7.0, 8.0] * 6
    # a group named in another order is the same group
    r2 = BT.cross(axes, [["c", "b"]])
    assert all(np.array_equal(r[k], r2[k]) for k in axes)
    # fully crossed: 2 * 3 * 3 * 2 rows, every combination once
    full = BT.cross(axes)
    assert len(full["a"]) == 36 and len({tuple(x) for x in np.stack(list(full.values()), 1)}) == 36
    assert full["d"].tolist()[:4] == [7.0, 8.0, 7.0, 8.0] and full["c"].tolist()[:4] == [100.0, 100.0, 200.0, 200.0]


def test_a_zipped_group_is_drawn_as_one_axis(tmp_path):
    """Zipped axes move together, so a figure draws them as one axis (over the
    group's first member): with one crossed axis beside them a heatmap of two
    axes, alone a line. Drawn as crossed, the rows had filled one diagonal of a
    grid, every other cell grey as if flagged."""
    def figure(extra_axis):
        p = _write(tmp_path, f"zip{int(extra_axis)}.toml", 'study = "sweep"\nzip = [["move.split", "move.shape"]]\n'
                   '[axes]\n"move.split" = [0.2, 0.3, 0.4]\n"move.shape" = [0.4, 0.5, 0.6]\n'
                   + ('"move.distance" = [60.0, 120.0]\n' if extra_axis else "") + "[outputs]\npeaks = {}\n")
        _, out = St.run_study(str(p), out=tmp_path / f"res{int(extra_axis)}", progress=False)
        assert len(out.tables["rows"][0]) == (6 if extra_axis else 3)
        return out.figures["sweep_peaks_peak_acceleration"]

    labels = [a.get_xlabel() + " | " + a.get_ylabel() for a in figure(True).axes]
    assert any("move.split" in t and "move.distance" in t for t in labels), labels
    # the group's other member is named in its first one's label, not drawn as an axis of its own
    assert "move.distance [mm] | move.split, zipped with move.shape" in labels, labels
    assert not any(t.startswith("move.shape") or "| move.shape" in t for t in labels), labels
    ax = figure(False).axes[0]
    assert ax.get_xlabel().startswith("move.split") and "zipped with move.shape" in ax.get_xlabel()
    assert len(ax.lines) == 1 and len(ax.lines[0].get_xdata()) == 3


def test_a_log_spaced_axis_is_drawn_on_a_log_scale(tmp_path):
    """An axis declared ``log = true`` is drawn on a log scale whatever its
    range (its points are evenly spaced there); a linear axis of the same
    short range stays linear. The scale had followed the range alone (over
    100x), so a 10x log axis was drawn linear, its points bunched at one end."""
    def scales(log):
        spec = "{ start = 20.0, stop = 200.0, num = 4" + (", log = true }" if log else " }")
        p = _write(tmp_path, f"log{int(log)}.toml", 'study = "sweep"\n[axes]\n'
                   f'"move.distance" = {spec}\n"move.duration" = [1.0, 2.0]\n[outputs]\npeaks = {{}}\n')
        _, out = St.run_study(str(p), out=tmp_path / f"res{int(log)}", progress=False)
        ax = out.figures["sweep_peaks_peak_acceleration"].axes[0]
        assert ax.get_ylabel() == "move.distance [mm]", ax.get_ylabel()  # a heatmap: the last axis across
        return ax.get_xscale(), ax.get_yscale()

    assert scales(True) == ("linear", "log")
    assert scales(False) == ("linear", "linear")


def test_small_multiples_share_one_colour_scale():
    """Beyond two axes, one heatmap per value of the others: their colours
    mean the same (one scale over every panel); each panel had been scaled to
    its own range (0.30-0.33 beside 0.174-0.178), so that panels looked alike."""
    import pandas as pd

    from jaxtraj import plots

    d, w, k = np.meshgrid([60.0, 120.0], [0.2, 0.3, 0.4], [1.0, 2.0, 3.0], indexing="ij")
    t = pd.DataFrame({"move.distance": d.ravel(), "move.split": w.ravel(), "loop.settle": k.ravel(),
                      "m": d.ravel() / 60.0 + 0.01 * w.ravel() * k.ravel()})
    fig = plots.sweep(t, ["move.distance", "move.split", "loop.settle"], "m", {})
    from matplotlib.collections import QuadMesh

    panels = [a for a in fig.axes if a.get_xlabel().startswith("loop.settle")]  # not the colour bars
    meshes = [c for a in panels for c in a.collections if isinstance(c, QuadMesh)]
    assert len(panels) == len(meshes) == 2
    assert meshes[0].get_clim() == meshes[1].get_clim() == pytest.approx((t["m"].min(), t["m"].max()), rel=1e-12)


def test_a_heatmap_cell_holds_its_point_on_a_log_axis():
    """On a log axis the cells' edges lie midway between the points in log
    (geometric means), so that each point sits in its own cell: matplotlib's
    linear midpoints had drawn kp = 1 of [1, 100, 300] as a sliver at 48-50, off
    its point, and kp = 100 over 50-200."""
    import pandas as pd

    from jaxtraj import plots

    kp, split = [1.0, 100.0, 300.0], [0.1, 0.3, 0.5]
    K, W = np.meshgrid(kp, split, indexing="ij")
    t = pd.DataFrame({"controller.kp": K.ravel(), "move.split": W.ravel(), "m": 1.0 + K.ravel() * W.ravel()})
    ax = plots.sweep(t, ["controller.kp", "move.split"], "m", {}).axes[0]
    assert ax.get_yscale() == "log" and ax.get_xscale() == "linear"
    xy = ax.collections[0].get_coordinates()  # (rows + 1, columns + 1, 2): the cells' corners
    ye, xe = xy[:, 0, 1], xy[0, :, 0]
    for v, lo, hi in zip(kp, ye[:-1], ye[1:]):
        assert lo < v < hi, (v, lo, hi)
    # log: the geometric midpoints, the outer edges half a (log) step out
    np.testing.assert_allclose(ye, [0.1, 10.0, math.sqrt(3e4), 300.0 * math.sqrt(3.0)], rtol=1e-12)
    np.testing.assert_allclose(xe, [0.0, 0.2, 0.4, 0.6], atol=1e-12)  # linear: midway, half a step out


# ---------------------------------------------------------------------------
# 3. a sweep of the optimum: the closed form, the files, the units


def _figure_columns_cover(path, df):
    """The metric columns of a sweep's rows are those [figures] metrics may name
    (jaxtraj.study.sweep.figure_columns, checked before anything runs): none
    missing, none listed that the run does not give."""
    from jaxtraj.study import sweep as SW

    _, cfg, _ = St.load_study(str(path))
    shown = {c for c in df.columns if c not in cfg["axes"] and not c.endswith(".status_name")}
    listed = set(SW.figure_columns(cfg["outputs"], SF.specs_of(cfg).sensor.feedback))
    assert shown == listed, (shown - listed, listed - shown)


def test_sweep_optimum_equals_closed_form_and_writes_units(tmp_path):
    import pyarrow.parquet as pq

    p = _write(tmp_path, "opt.toml", """study = "sweep"
title = "least peak"
[axes]
"move.distance" = [60.0, 120.0, 240.0]
"move.duration" = [1.0, 2.0, 3.0]
[outputs]
optimum = { method = "search" }
""")
    target, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
    df = out.tables["rows"][0]
    assert len(df) == 9 and (df["optimum.status"] == 0).all()
    assert df["move.distance"].tolist() == [60.0] * 3 + [120.0] * 3 + [240.0] * 3
    closed = 144 / 25 * df["move.distance"] / df["move.duration"] ** 2
    _close(df["optimum.peak_acceleration"], closed, 1e-6)
    _close(df["optimum.shape"], np.full(9, 6 / 11), 1e-3)
    assert (df["optimum.split"] == 0.5).all()
    # a duration axis does not split peak/optimum rows into compiles
    assert out.counts["compiles"] == 1 and out.counts["rows"] == 9
    man = json.loads((target / "manifest.json").read_text())
    assert man["study"] == "sweep" and man["counts"]["rows"] == 9
    for f in ("rows.csv", "rows.parquet", "rows.md"):
        assert f in man["tables"] and (target / f).is_file()
    assert man["figures"] and all((target / f).is_file() and f.endswith(".png") for f in man["figures"])
    schema = pq.read_schema(target / "rows.parquet")
    assert schema.field("optimum.peak_acceleration").metadata[b"unit"] == b"mm/s^2"
    assert schema.field("move.distance").metadata[b"unit"] == b"mm"
    assert schema.field("optimum.t1").metadata[b"unit"] == b"s"
    header = (target / "rows.md").read_text().splitlines()[0]
    assert "optimum.peak_acceleration [mm/s^2]" in header and "move.duration [s]" in header
    assert "| optimum.split |" in header  # dimensionless: no brackets
    csv = pd.read_csv(target / "rows.csv")
    _close(csv["optimum.peak_acceleration"], df["optimum.peak_acceleration"], 1e-14)
    _figure_columns_cover(p, df)


def test_an_infeasible_optimum_row_is_flagged_with_no_numbers(tmp_path):
    """A velocity cap no three-stage move meets (1 mm/s for 120 mm in 2 s) gives a
    flagged row whose metrics are NaN, as the table's note says, out of the
    figures and the summary (it had kept the search's end point: 5451.6 mm/s^2
    at split 0.01, drawn and reported as the maximum); its status and
    evaluations stay."""
    p = _write(tmp_path, "cap.toml", """study = "sweep"
[axes]
"move.vmax" = [1.0, 200.0]
[outputs]
optimum = {}
""")
    _, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
    df = out.tables["rows"][0].set_index("move.vmax")
    assert df.loc[1.0, "optimum.status"] == 1 and df.loc[1.0, "optimum.evaluations"] > 0
    metrics = [c for c in df.columns if c.startswith("optimum.") and c.split(".")[1] not in
               ("status", "status_name", "evaluations")]
    assert df.loc[1.0, metrics].isna().all() and df.loc[200.0, metrics].notna().all()
    _close(df.loc[200.0, "optimum.peak_acceleration"], 144 / 25 * 120 / 4, 1e-6)  # the cap is not active
    assert "an infeasible optimum's are NaN" in out.tables["rows"][1][1]
    assert not any("1 mm/s" in ln or "(move.vmax 1)" in ln for ln in out.summary), out.summary


# ---------------------------------------------------------------------------
# 4. a tracking sweep over the sample time: one compile per step count


def test_tracking_sweep_groups_rows_by_steps_and_equals_run_one(tmp_path):
    p = _write(tmp_path, "trk.toml", f"""study = "sweep"
[at]
"move.split" = 0.3
"loop.settle" = {SETTLE}
[axes]
"loop.dt" = [0.001, 0.002]
"controller.kp" = [50.0, 80.0]
[outputs]
tracking = {{ poles = false }}
""")
    target, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
    df = out.tables["rows"][0]
    assert df["loop.dt"].tolist() == [0.001, 0.001, 0.002, 0.002]
    assert df["controller.kp"].tolist() == [50.0, 80.0, 50.0, 80.0]
    assert out.counts["compiles"] == 2
    assert json.loads((target / "manifest.json").read_text())["counts"]["compiles"] == 2
    base = SF.specs_of(St.load_study(str(p))[1])
    steps = set()
    for i, row in df.iterrows():
        specs = S.replace(base, {"loop.dt": row["loop.dt"], "controller.kp": row["controller.kp"]})
        steps.add(B.static_of(specs).n_steps)
        m, _ = B.run_one(specs)
        assert int(row["tracking.status"]) == int(m.status) == 0
        for k in METRICS:
            _close(row[f"tracking.{k}"], getattr(m, k), 1e-12)
    assert steps == {2100, 1050}
    assert df["tracking.rms_error"].nunique() == 4
    _figure_columns_cover(p, df)


def test_rows_of_close_step_counts_share_one_loop_each_over_its_own_steps():
    """Rows whose step counts lie within batch.HORIZON_RATIO of each other run in one compiled loop of the
    longest count, each row's metrics over its own steps (build.N_ACTIVE): a sweep of durations within
    +-2 % had compiled one loop per count (4 here). Each row equals run_one of its own count (a loop of
    exactly that many steps) on the same noise, and so does each seed of a Monte Carlo output; a count
    1.8x the others' has its own loop. Where the noise is drawn before the scan (threefry not
    partitionable), a run's first numbers depend on its length, so each count keeps its own loop."""
    import jax

    base = S.make(move={"duration": 0.2, "split": 0.3}, loop={"settle": 0.05}, controller={"kp": 20.0},
                  sensor={"noise": 0.001}, seeds={"count": 2, "first": 5})
    T = np.r_[np.linspace(0.196, 0.204, 4), 0.4]
    assert [B.n_steps(t, 0.05, 0.001) for t in T] == [246, 249, 252, 254, 450]

    def own(t, seed=5):  # a loop of the row's own count, the encoder path on the seed's noise
        return B.run_one(S.replace(base, {"move.duration": float(t), "seeds.first": seed}),
                         paths=("encoder",))["encoder"][0]

    res = BT.run(base, {"move.duration": T}, B.Outputs(tracking=True), progress=False)
    assert res.compiles == 2 and B.N_ACTIVE not in res.table and res.table["move.duration"].tolist() == T.tolist()
    for i, t in enumerate(T):
        m = own(t)
        assert int(res.table["tracking.status"][i]) == int(m.status) == 0
        for k in METRICS:
            _close(res.table[f"tracking.{k}"][i], getattr(m, k), 1e-12)
    assert res.table["tracking.rms_error"].nunique() == len(T)
    mc = BT.run_seeds(base, {"move.duration": T[[0, 3]]}, ("encoder",), progress=False)
    assert mc.compiles == 1 and B.N_ACTIVE not in mc.table and mc.table["seed"].tolist() == [5, 6, 5, 6]
    for i, (t, seed) in enumerate(zip(np.repeat(T[[0, 3]], 2), mc.table["seed"])):
        m = own(t, int(seed))
        for k in METRICS:
            _close(mc.table[f"encoder.{k}"][i], getattr(m, k), 1e-12)
    with jax.threefry_partitionable(False):
        apart = BT.run(base, {"move.duration": T[[0, 3]]}, B.Outputs(tracking=True), progress=False)
        assert apart.compiles == 2
        _close(apart.table["tracking.rms_error"], [own(t).rms_error for t in T[[0, 3]]], 1e-12)


# ---------------------------------------------------------------------------
# 5. Monte Carlo statistics of a sweep: means over seeds of run_one


def test_sweep_montecarlo_means_equal_run_one_over_seeds(tmp_path):
    p = _write(tmp_path, "mc.toml", f"""study = "sweep"
[at]
"move.split" = 0.3
"filter.q" = 10.0
"loop.settle" = {SETTLE}
"seeds.count" = 8
"seeds.first" = 3
[axes]
"controller.kp" = [80.0, 120.0]
[outputs]
montecarlo = {{ paths = ["measurement", "ekf"] }}
""")
    target, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
    df = out.tables["rows"][0]
    assert len(df) == 2 and out.counts["seeds"] == 8
    assert (df["montecarlo.ekf.flagged"] == 0).all() and (df["montecarlo.measurement.flagged"] == 0).all()
    base = SF.specs_of(St.load_study(str(p))[1])
    for i, kp in enumerate(df["controller.kp"]):
        per = {"measurement": [], "ekf": []}
        for k in range(3, 3 + 8):
            r = B.run_one(S.replace(base, {"controller.kp": float(kp), "seeds.first": k}),
                          paths=("measurement", "ekf"))
            for path in per:
                assert int(r[path][0].status) == 0
                per[path].append(float(r[path][0].rms_error))
        mean = {path: np.mean(v) for path, v in per.items()}
        _close(df["montecarlo.ekf.rms_error.mean"][i], mean["ekf"], 1e-12)
        _close(df["montecarlo.measurement.rms_error.mean"][i], mean["measurement"], 1e-12)
        diff = df["montecarlo.ekf-measurement.rms_error.mean_diff"][i]
        _close(diff, mean["ekf"] - mean["measurement"], 1e-12)
        _close(df["montecarlo.ekf-measurement.rms_error.relative"][i], diff / mean["measurement"], 1e-12)
        assert df["montecarlo.ekf.rms_error.ci_lo"][i] < mean["ekf"] < df["montecarlo.ekf.rms_error.ci_hi"][i]
    # the long tables: 2 paths x 3 metrics x 2 rows, 1 comparison x 3 metrics x 2 rows
    assert len(out.tables["statistics"][0]) == 12 and len(out.tables["paired"][0]) == 6
    assert (out.tables["statistics"][0]["n"] == 8).all() and (out.tables["paired"][0]["pairs"] == 8).all()
    assert (target / "statistics.parquet").is_file() and (target / "paired.md").is_file()
    # each long table says what its own columns are (paired.md had repeated the statistics note)
    assert "mean_diff" in out.tables["paired"][1][0] and "a fraction (not %)" in out.tables["paired"][1][0]
    assert "mean_diff" not in out.tables["statistics"][1][0]
    _figure_columns_cover(p, df)



@pytest.mark.parametrize("text, needle", [
    # each had named a value the file does not have ("study = None", "axes = None") or left out what is allowed
    ('[axes]\n"controller.kp" = [40.0, 60.0]\n[outputs]\ntracking = {}\n',
     "study is missing: study = KIND names the file's kind, one of 'montecarlo',"),
    ('study = "sweep"\n[outputs]\ntracking = {}\n', "[axes] is missing: must be a non-empty table of spec fields"),
    ('study = "sweep"\n[axes]\n"controller.kp" = 50.0\n[outputs]\ntracking = {}\n',
     "axes.controller.kp = 50.0: must be a list [V1, V2, ..], a table {start"),
    ('study = "sweep"\n[axes]\n"controller.kp" = [40.0, 60.0]\n[outputs]\ntracking = 5\n',
     "outputs.tracking = 5: must be a table ({ key = value, .. })"),
    # a column the tracking output holds when asked for: how to have it, not the nearest name
    ('study = "sweep"\n[axes]\n"controller.kp" = [40.0, 60.0]\n[outputs]\ntracking = { poles = false }\n'
     '[figures]\nmetrics = ["tracking.spectral_radius"]\n',
     "not a column of this sweep: the tracking output holds it with outputs.tracking = { poles = true }"),
    # a tracking name a sensitivity does not differentiate: which it does (it had advised 'tracking.nis')
    ('study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["tracking.gain_margin"]\n',
     "metrics[0] = 'tracking.gain_margin': 'gain_margin' is not a loop metric a sensitivity differentiates; "
     "tracking.METRIC takes METRIC in rms_error, max_error,"),
    ('study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["montecarlo.ekf.rms_eror"]\n',
     "metrics[0] = 'montecarlo.ekf.rms_eror' (did you mean 'rms_error'?)"),
])
def test_a_refusal_names_what_the_file_has_and_what_is_allowed(tmp_path, capsys, text, needle):
    rc, _, err = _main(capsys, "study", str(_write(tmp_path, "r.toml", text)), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err, err


def test_a_row_that_tracks_its_optimum_says_when_the_optimum_columns_are_another(tmp_path):
    """move.plan = 'optimum' tracks the subsection search's optimum (build.Optimum's defaults); a row's
    optimum.* columns by Adam (here: by the search from fewer starts) had sat beside it with no word that the
    loop tracked another plan (a study-files review). The rows' note says so, naming both; the tracked loop is simulate's of the search's optimum."""
    text = ('study = "sweep"\ntitle = "two optima"\n[at]\n"move.duration" = 0.2\n"move.plan" = "optimum"\n'
            '"loop.settle" = 0.05\n[axes]\n"move.distance" = [10.0, 12.0]\n[outputs]\n'
            'optimum = { method = "search", starts = 2 }\ntracking = { poles = false }\n')
    _, out = St.run_study(str(_write(tmp_path, "o.toml", text)), out=tmp_path / "o", progress=False)
    rows, notes = out.tables["rows"][0], out.tables["rows"][1]
    assert any("move.plan = 'optimum' tracks each move's optimum by the subsection search (symmetric form, 4 "
               "starts, seed 0), not the one in the optimum.* columns (method search, symmetric form, 2 starts" in n
               for n in notes), notes
    base = S.replace(S.make(), {"move.duration": 0.2, "move.distance": 12.0, "move.plan": "optimum",
                                "loop.settle": 0.05})
    want, _ = B.run_one(base)
    _close(rows["tracking.rms_error"].iloc[1], float(want.rms_error), 1e-12)


def test_two_ramp_shapes_at_one_split_are_two_plans(tmp_path, capsys):
    """A plan is a (split, shape) pair: the montecarlo and pid_gains kinds had refused a repeated split whatever
    the shapes ("move.splits = 0.21: must be distinct values"). Two shapes at one split are two plans, named
    with their shapes in the summary and the figures (the heatmaps had had one name); one pair twice is
    refused."""
    text = ('study = "pid_gains"\n[move]\nsplits = [0.21, 0.21]\nshapes = [0.5, {}]\n[loop]\nsettle = 0.1\n'
            '[gains]\nkp = [40.0, 80.0, 100000.0]\nki = [100.0, 200.0]\nkd = [0.1, 0.3]\n')
    rc, _, err = _main(capsys, "study", str(_write(tmp_path, "p.toml", text.format("0.5"))), "--check")
    assert rc == 2 and ("move.splits, move.shapes: the plan (split 0.21, shape 0.5) is repeated: each plan must be "
                        "a distinct (split, shape) pair") in err, err
    shipped = (St.find_study("montecarlo")).read_text()
    mc = _write(tmp_path, "m.toml", shipped.replace("splits = [0.21, 0.5]", "splits = [0.21, 0.21]")
                .replace("shapes = [0.5, 0.5454545454545454]", "shapes = [0.5, 0.6]"))
    assert "splits = [0.21, 0.21]" in mc.read_text() and "shapes = [0.5, 0.6]" in mc.read_text()
    assert _main(capsys, "study", str(mc), "--check")[0] == 0
    target, out = St.run_study(str(_write(tmp_path, "p.toml", text.format("0.6"))), out=tmp_path / "pg",
                               progress=False)
    assert {"rms_heatmap_w0.21_shape0.5", "rms_heatmap_w0.21_shape0.6"} <= set(out.figures), out.figures
    # Kp 1e5 diverges at every Kd: its row stays in the heatmap, flagged and counted (pivot_table had dropped it)
    fig = out.figures["rms_heatmap_w0.21_shape0.5"]
    assert fig.axes[0].collections[0].get_array().shape == (3, 2)
    legend = [t.get_text() for a in fig.axes if a.get_legend() for t in a.get_legend().get_texts()]
    assert "flagged: diverged or unstable by its poles (no RMS error) (2 of 6 cells)" in legend, legend
    best = out.tables["best_gains"][0]
    assert sorted(set(best["shape"])) == [0.5, 0.6] and len(best) == 6
    assert any(line.startswith("  w = 0.21, shape 0.6, best by rms_error") for line in out.summary), out.summary


def test_a_sweeps_monte_carlo_metric_that_no_path_estimates_is_refused(tmp_path, capsys):
    """``nees`` over the measurement path alone: every row NaN after the whole run (it had run 1,000 seeds a
    row to that); refused by --check as the sensitivity kind refuses it. Beside a path that estimates it,
    the other path's columns are NaN and the file is valid."""
    text = ('study = "sweep"\n[axes]\n"controller.kp" = [40.0, 60.0]\n[outputs]\n'
            'montecarlo = {{ paths = {}, metrics = ["rms_error", "nees"] }}\n')
    rc, _, err = _main(capsys, "study", str(_write(tmp_path, "g.toml", text.format('["measurement"]'))), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert ("outputs.montecarlo.metrics[1] = 'nees': none of the paths ['measurement'] estimates it (their "
            "estimation metrics: measurement: est_rms_position, skipped_updates)") in err, err
    rc, _, err = _main(capsys, "study", str(_write(tmp_path, "g.toml", text.format('["measurement", "ekf"]'))),
                       "--check")
    assert rc == 0, err


def test_a_one_path_monte_carlo_sweep_writes_no_paired_table(tmp_path):
    """One path has nothing to be paired with: no paired table is written or named in the manifest (its
    paired.md had been a table with no columns and "(no rows)"); its statistics are those of the path."""
    p = _write(tmp_path, "one.toml", f"""study = "sweep"
[at]
"loop.settle" = {SETTLE}
"seeds.count" = 4
[axes]
"controller.kp" = [80.0, 120.0]
[outputs]
montecarlo = {{ paths = ["measurement"], metrics = ["rms_error"] }}
""")
    target, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
    assert "paired" not in out.tables and not list(target.glob("paired.*"))
    assert not any(name.startswith("paired.") for name in json.loads((target / "manifest.json").read_text())["tables"])
    st = out.tables["statistics"][0]
    assert len(st) == 2 and set(st["path"]) == {"measurement"} and (st["n"] == 4).all()
    assert not [c for c in out.tables["rows"][0].columns if "-" in c]  # no P - B columns either

# ---------------------------------------------------------------------------
# 6. sensitivity: elasticities against closed forms and finite differences


@pytest.mark.slow
def test_sensitivity_elasticities(tmp_path):
    p = _write(tmp_path, "sens.toml", f"""study = "sensitivity"
title = "sens"
wrt = ["move.distance", "move.duration", "controller.kp", "plant.inertia_scale"]
metrics = ["peaks.peak_acceleration", "optimum.peak_acceleration", "tracking.rms_error", "montecarlo.ekf.rms_error"]
[at]
"controller.kp" = 80.0
"move.split" = 0.3
"filter.q" = 10.0
"loop.settle" = {SETTLE}
"seeds.count" = 8
""")
    target, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
    s = out.tables["sensitivity"][0].set_index(["metric", "parameter"])
    assert len(s) == 16 and np.isfinite(s["derivative"]).all()
    for m in ("peaks.peak_acceleration", "optimum.peak_acceleration"):
        assert s.loc[(m, "move.distance"), "elasticity"] == pytest.approx(1.0, abs=1e-9)
        assert s.loc[(m, "move.duration"), "elasticity"] == pytest.approx(-2.0, abs=1e-9)
        assert s.loc[(m, "controller.kp"), "elasticity"] == pytest.approx(0.0, abs=1e-12)
        assert s.loc[(m, "plant.inertia_scale"), "elasticity"] == pytest.approx(0.0, abs=1e-12)
    assert s.loc[("optimum.peak_acceleration", "move.distance"), "value"] == pytest.approx(172.8, rel=1e-6)
    assert s.loc[("peaks.peak_acceleration", "move.distance"), "value"] == \
        pytest.approx(1.5 * 120 / (4 * 0.3 * 0.7), rel=1e-12)
    for m in ("tracking.rms_error", "montecarlo.ekf.rms_error"):
        for w in ("controller.kp", "plant.inertia_scale"):
            el, fd = s.loc[(m, w), "elasticity"], s.loc[(m, w), "fd_elasticity"]
            assert abs(el) > 1e-3, (m, w, el)  # a real dependence, not a zero
            assert el == pytest.approx(fd, rel=1e-4), (m, w)
    assert s.loc[("tracking.rms_error", "controller.kp"), "elasticity"] < 0  # stiffer: smaller error
    assert out.counts["seeds"] == 8 and out.counts["nonfinite_derivatives"] == 0
    oat = out.tables["one_at_a_time"][0]
    assert len(oat) == 16 and ((oat["low"] < oat["base"]) & (oat["base"] < oat["high"])).all()
    _close(oat["low"] / oat["base"], np.full(16, 0.8), 1e-12)  # spread 0.2
    assert (target / "sensitivity.parquet").is_file() and (target / "tornado_tracking_rms_error.png").is_file()


def test_a_sensitivity_point_whose_loop_is_unstable_by_its_poles_is_flagged_not_differentiated(tmp_path):
    """kp = 1 with the default ki and kd: unstable by its poles (simulate says so), yet its run stays inside the
    divergence bound to the end of a short window, so its RMS error was finite and had been differentiated
    (elasticity -0.154) and set the one-at-a-time swing. The point is now flagged: its tracking metrics NaN,
    no derivative, and the notes and summary say where the loop is flagged and why."""
    sim = answers.simulate(S.make(controller={"kp": 1.0}, loop={"settle": 0.1}))
    assert sim["status"] == "unstable" and not sim["stable"] and np.isfinite(sim["rms_error"])
    base = _write(tmp_path, "u.toml", 'study = "sensitivity"\nwrt = ["controller.ki"]\nmetrics = ["tracking.rms_error"]\n'
                                      '[at]\n"loop.settle" = 0.1\n"controller.kp" = 1.0\n')
    _, out = St.run_study(str(base), out=tmp_path / "u", progress=False)
    sens, oat = out.tables["sensitivity"][0].iloc[0], out.tables["one_at_a_time"][0].iloc[0]
    assert np.isnan(sens["value"]) and np.isnan(sens["derivative"]) and np.isnan(sens["fd_derivative"])
    assert np.isnan(oat["base_metric"]) and np.isnan(oat["swing"])
    note = out.tables["sensitivity"][1][0]
    assert "The tracking loop is flagged at the base point (unstable)" in note, note
    assert "(the base point's loop is unstable)" in out.summary[1], out.summary
    # a stable base point whose low one-at-a-time point is unstable: that value alone is NaN
    ranged = _write(tmp_path, "r.toml", 'study = "sensitivity"\nwrt = ["controller.kp"]\n'
                                        'metrics = ["tracking.rms_error"]\n[at]\n"loop.settle" = 0.1\n'
                                        '[range]\n"controller.kp" = [1.0, 300.0]\n')
    _, out = St.run_study(str(ranged), out=tmp_path / "r", progress=False)
    sens, oat = out.tables["sensitivity"][0].iloc[0], out.tables["one_at_a_time"][0].iloc[0]
    assert np.isfinite(sens["derivative"]) and sens["derivative"] == pytest.approx(sens["fd_derivative"], rel=1e-4)
    assert np.isnan(oat["low_metric"]) and np.isfinite(oat["high_metric"]) and np.isnan(oat["swing"])
    assert out.summary[-1] == "  the tracking loop is flagged at the low point of controller.kp (unstable): NaN there"


def test_sensitivity_runs_each_point_for_its_own_steps_as_simulate_does(tmp_path):
    """With the duration among the parameters, the base point's loop runs
    (duration + settle) / dt steps, as simulate does (it had run the longest
    one-at-a-time point's horizon for every point: a value 8 % off simulate's),
    and each one-at-a-time point its own, within one compiled call; the
    derivatives are at the base point's count, which the differences check."""
    p = _write(tmp_path, "horizon.toml", f"""study = "sensitivity"
title = "horizon"
wrt = ["move.duration", "controller.kp"]
metrics = ["tracking.rms_error", "tracking.final_error", "montecarlo.measurement.rms_error"]
[at]
"sensor.noise" = 0.001
"loop.settle" = {SETTLE}
"seeds.count" = 3
""")
    _, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
    sens = out.tables["sensitivity"][0].set_index(["metric", "parameter"])
    oat = out.tables["one_at_a_time"][0].set_index(["metric", "parameter"])
    base = SF.specs_of(St.load_study(str(p))[1])

    def plain(T):  # a loop of its own length per seed, as simulate runs it
        runs = [B.run_one(S.replace(base, {"move.duration": T, "seeds.first": k}), paths=("encoder", "measurement"))
                for k in range(3)]
        enc = runs[0]["encoder"][0]
        return {"tracking.rms_error": float(enc.rms_error), "tracking.final_error": float(enc.final_error),
                "montecarlo.measurement.rms_error": np.mean([float(r["measurement"][0].rms_error) for r in runs])}

    for where, T in (("base", 2.0), ("low", 1.6)):  # both shorter than the call's horizon (2.4 s + settle)
        ref = plain(T)
        for m, want in ref.items():
            _close(oat.loc[(m, "move.duration"), f"{where}_metric"], want, 1e-12)
    for m in ("tracking.rms_error", "montecarlo.measurement.rms_error"):
        assert sens.loc[(m, "move.duration"), "value"] == oat.loc[(m, "move.duration"), "base_metric"]
        el, fd = sens.loc[(m, "move.duration"), "elasticity"], sens.loc[(m, "move.duration"), "fd_elasticity"]
        assert abs(el) > 0.1 and el == pytest.approx(fd, rel=1e-4), (m, el, fd)
    assert "The loops run 2100 steps of 0.001 s" in out.tables["sensitivity"][1][0]


def test_a_sensitivity_to_what_sets_the_step_count_is_the_metrics_trend_at_its_own_counts(tmp_path):
    """The step count, ceil((duration + settle) / dt), is piecewise constant in the duration and the settling
    window: the derivative had been taken at the base point's count (a fixed horizon), and the differences
    with it, so they agreed on an elasticity of -1.57 where the metric, each point at its own count, falls
    with elasticity -1.24 (a study-files review). The references, from sweeps whose points each run their own
    count: the least-squares slope of log rms_error against log duration over 21 points within +-2 % (8
    counts), to 2 %; for the settling window, which moves the metric by its count alone, the slope of
    rms_error against the window over 11 points half a step off the count's jumps (11 counts), to 2 %."""
    at = '"move.duration" = 0.2\n"loop.settle" = 0.05\n"controller.kp" = 20.0\n'
    p = _write(tmp_path, "s.toml", 'study = "sensitivity"\ntitle = "count"\n'
               'wrt = ["move.duration", "loop.settle", "controller.kp"]\nmetrics = ["tracking.rms_error"]\n'
               f'[at]\n{at}')
    _, out = St.run_study(str(p), out=tmp_path / "sens", progress=False)
    sens = out.tables["sensitivity"][0].set_index("parameter")

    def swept(field, axis):
        fixed = "".join(line + "\n" for line in at.splitlines() if not line.startswith(f'"{field}"'))
        q = _write(tmp_path, f"{field}.toml", f'study = "sweep"\ntitle = "trend"\n[at]\n{fixed}[axes]\n'
                   f'"{field}" = {axis}\n[outputs]\ntracking = {{ poles = false }}\n')
        rows = St.run_study(str(q), out=tmp_path / field, progress=False)[1].tables["rows"][0]
        return rows[field].to_numpy(), rows["tracking.rms_error"].to_numpy()

    T, rms = swept("move.duration", "{start = 0.196, stop = 0.204, num = 21}")
    trend = np.polyfit(np.log(T), np.log(rms), 1)[0]
    assert sens.loc["move.duration", "elasticity"] == pytest.approx(trend, rel=0.02), trend
    assert sens.loc["move.duration", "elasticity"] == pytest.approx(-1.24, abs=0.02)
    window, rms = swept("loop.settle", [0.0495 + 0.001 * j for j in range(-5, 6)])
    slope = np.polyfit(window, rms, 1)[0]
    assert sens.loc["loop.settle", "derivative"] == pytest.approx(slope, rel=0.02), slope
    for field in ("move.duration", "loop.settle"):
        assert sens.loc[field, "elasticity"] == pytest.approx(sens.loc[field, "fd_elasticity"], rel=1e-4)
        assert sens.loc[field, "count_derivative"] != 0  # the part the count adds
    assert sens.loc["controller.kp", "count_derivative"] == 0
    assert "taken along a horizon that grows with them" in out.tables["sensitivity"][1][0]


def test_sensitivity_counts_the_seeds_left_out_of_its_means(tmp_path):
    """A Monte Carlo mean is over the OK seeds that settled; the seeds left out,
    flagged (not OK) or not settled (settling_time inf), are counted at every
    point, as a plain loop over run_one finds them (they had been dropped
    silently). With 1 s after the move, 3 of these 8 measurement-fed loops are
    still outside the band at the end; at kp 2000 (the high point) the loop is
    unstable and every seed diverges."""
    p = _write(tmp_path, "settle.toml", """study = "sensitivity"
title = "settling"
wrt = ["controller.kp"]
metrics = ["montecarlo.measurement.settling_time", "montecarlo.measurement.rms_error"]
[at]
"loop.settle" = 1.0
"seeds.count" = 8
[range]
"controller.kp" = [40.0, 2000.0]
""")
    _, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
    sens = out.tables["sensitivity"][0].set_index("metric")
    oat = out.tables["one_at_a_time"][0].set_index("metric")
    base = SF.specs_of(St.load_study(str(p))[1])
    seen = set()
    for where, kp in (("base", 50.0), ("low", 40.0), ("high", 2000.0)):
        runs = [B.run_one(S.replace(base, {"controller.kp": kp, "seeds.first": k}), paths=("measurement",))
                ["measurement"][0] for k in range(8)]
        ok = np.array([int(r.status) == 0 for r in runs])
        t = np.array([float(r.settling_time) for r in runs])
        n_inf = int((ok & np.isinf(t)).sum())
        for m in ("montecarlo.measurement.settling_time", "montecarlo.measurement.rms_error"):
            assert oat.loc[m, f"{where}_flagged_seeds"] == (~ok).sum(), (where, m)
        row = oat.loc["montecarlo.measurement.settling_time"]
        assert row[f"{where}_unsettled_seeds"] == n_inf, (where, kp)
        if where == "high":
            assert not ok.any() and np.isnan(row["high_metric"])
        else:
            seen.add(n_inf)
            assert ok.all()
            _close(row[f"{where}_metric"], np.mean(t[np.isfinite(t)]), 1e-12)
    assert 0 < min(seen) and max(seen) < 8  # some settled and some did not: the mean is over fewer seeds
    s = sens.loc["montecarlo.measurement.settling_time"]
    assert s["unsettled_seeds"] == oat.loc["montecarlo.measurement.settling_time", "base_unsettled_seeds"]
    assert out.counts["most_unsettled_seeds"] == max(seen) and out.counts["most_flagged_seeds"] == 8
    # only a settling time is counted as unsettled, only a Monte Carlo metric as flagged
    assert pd.isna(sens.loc["montecarlo.measurement.rms_error", "unsettled_seeds"])
    assert sens.loc["montecarlo.measurement.rms_error", "flagged_seeds"] == 0
    assert f"{s['unsettled_seeds']} of 8 seeds unsettled, out of the mean" in "\n".join(out.summary)
    assert "left out of that point's Monte Carlo mean and counted" in out.tables["sensitivity"][1][0]


def test_sensitivity_intervals_of_monte_carlo_metrics_are_students_t_over_the_seeds(tmp_path):
    """A Monte Carlo metric's derivative is the mean of the seeds' derivatives, so its 95 % interval is
    Student's t over them; the elasticity's, a ratio of two means, by the delta method. Checked against
    each seed's derivative by central differences of its own loop (run_one), scipy's t quantile, and a
    jackknife of the elasticity (the delta method's first-order equal). A metric of one loop has none."""
    from scipy import stats

    p = _write(tmp_path, "ci.toml", f"""study = "sensitivity"
title = "intervals"
wrt = ["controller.kp", "sensor.range_std"]
metrics = ["tracking.rms_error", "montecarlo.ekf.rms_error", "ekf_advantage"]
[at]
"sensor.feedback" = "ekf"
"loop.settle" = {SETTLE}
"seeds.count" = 6
""")
    _, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
    sens = out.tables["sensitivity"][0].set_index(["metric", "parameter"])
    base = SF.specs_of(St.load_study(str(p))[1])
    n, h = 6, 1e-5

    def seeds_at(name, value):  # each seed's EKF-fed RMS error and its paired advantage over the measurement
        runs = [B.run_one(S.replace(base, {name: value, "seeds.first": k}), paths=("ekf", "measurement"))
                for k in range(n)]
        ekf = np.array([float(r["ekf"][0].rms_error) for r in runs])
        return {"montecarlo.ekf.rms_error": ekf,
                "ekf_advantage": ekf - np.array([float(r["measurement"][0].rms_error) for r in runs])}

    t = stats.t.ppf(0.975, n - 1) / np.sqrt(n)
    for name in ("controller.kp", "sensor.range_std"):
        p0 = float(S.get(base, name))
        x, lo, hi = seeds_at(name, p0), seeds_at(name, p0 * (1 - h)), seeds_at(name, p0 * (1 + h))
        for m in x:
            row = sens.loc[(m, name)]
            d = (hi[m] - lo[m]) / (2 * h * p0)  # each seed's derivative
            assert row["derivative"] == pytest.approx(d.mean(), rel=1e-5), (m, name)
            half = t * d.std(ddof=1)
            assert half > 0 and row["derivative_ci_hi"] - row["derivative"] == pytest.approx(half, rel=1e-4)
            assert row["derivative"] - row["derivative_ci_lo"] == pytest.approx(half, rel=1e-4), (m, name)
            # the elasticity's spread: the jackknife over seeds, to first order the delta method's (leaving out
            # the mean value's own spread, p d / mean(x) alone, is 3 % to 31 % off here)
            el = np.array([p0 * np.delete(d, i).mean() / np.delete(x[m], i).mean() for i in range(n)])
            jack = np.sqrt((n - 1) / n * ((el - el.mean()) ** 2).sum())
            e_half = row["elasticity_ci_hi"] - row["elasticity"]
            assert e_half == pytest.approx(stats.t.ppf(0.975, n - 1) * jack, rel=1e-2), (m, name)  # measured 1e-3
            assert row["elasticity"] - row["elasticity_ci_lo"] == pytest.approx(e_half, rel=1e-12)
    for c in ("derivative_ci_lo", "derivative_ci_hi", "elasticity_ci_lo", "elasticity_ci_hi"):
        assert sens.loc[("tracking.rms_error", "controller.kp"), c] is pd.NA  # one loop: no sampling interval
    assert "Student-t" in out.tables["sensitivity"][1][0]


def test_sensitivity_has_no_derivative_of_an_optimum_on_its_cap(tmp_path):
    """At vmax = 80 mm/s the paper move's optimum sits on the velocity cap: the
    envelope theorem's derivative (and a difference of re-optimised values)
    would be wrong (0 and 1 where optimize's values give elasticities of about
    -1.8 and 3), so there is none, with a note; uncapped, the derivative stays.
    A parameter the optimum does not read (the plant's inertia) is refused: its derivative would be 0 by
    construction."""
    def text(vmax, extra=""):
        return f"""study = "sensitivity"
wrt = ["move.vmax", "move.distance"{extra}]
metrics = ["optimum.peak_acceleration"]
[at]
"move.vmax" = {vmax}
"""

    def run(vmax):
        p = _write(tmp_path, f"cap{vmax:g}.toml", text(vmax))
        return St.run_study(str(p), out=tmp_path / f"res{vmax:g}", progress=False)[1]

    with pytest.raises(ConfigError, match="wrt plant.inertia_scale: no metric reads it"):
        St.load_study(str(_write(tmp_path, "inertia.toml", text(80.0, ', "plant.inertia_scale"'))))
    out = run(80.0)
    s = out.tables["sensitivity"][0].set_index("parameter")
    cols = ["derivative", "fd_derivative", "elasticity", "fd_elasticity"]
    assert s.loc[["move.vmax", "move.distance"], cols].isna().all().all()
    assert out.counts["optimum_cap_active"] is True
    assert "A cap is active at the base point's optimum" in out.tables["sensitivity"][1][0]
    oat = out.tables["one_at_a_time"][0].set_index("parameter")
    assert oat.loc["move.vmax", "low_metric"] > oat.loc["move.vmax", "base_metric"]  # it does move with the cap
    assert "with respect to move.distance, move.vmax" in out.tables["sensitivity"][1][0]
    out = run(1000.0)  # far above the optimum's peak velocity: not active
    s = out.tables["sensitivity"][0].set_index("parameter")
    assert s[cols].notna().all().all()
    assert out.counts["optimum_cap_active"] is False
    assert s.loc["move.distance", "elasticity"] == pytest.approx(1.0, abs=1e-9)
    assert s.loc["move.vmax", "elasticity"] == pytest.approx(0.0, abs=1e-12)


# ---------------------------------------------------------------------------
# 7. a user's own kind


def test_register_a_users_kind_runs_through_run_study(tmp_path, capsys):
    saved = dict(REGISTRY)
    calls = []

    def run(cfg, progress):
        calls.append(cfg)
        k = np.arange(cfg["n"])
        return StudyOutput(tables={"squares": (pd.DataFrame({"k": k, "square": k ** 2}), ["k squared"],
                                               {"square": "mm^2"})}, counts={"n": cfg["n"]}, summary=["done"])

    try:
        St.register(Study("squares_kind", "squares of the first n integers",
                          {**common_schema("squares_kind"), "n": Field("int", 2, lo=1, hi=10, doc="how many")}, run))
        p = _write(tmp_path, "mine.toml", 'study = "squares_kind"\ntitle = "mine"\nn = 4\n')
        target, out = St.run_study(str(p), out=tmp_path / "res", progress=False)
        assert len(calls) == 1 and calls[0]["n"] == 4 and calls[0]["title"] == "mine"
        t = pd.read_csv(target / "squares.csv")
        assert t["square"].tolist() == [0, 1, 4, 9]
        man = json.loads((target / "manifest.json").read_text())
        assert man["study"] == "squares_kind" and man["counts"] == {"n": 4}
        assert "squares.parquet" in man["tables"]
        # its schema is enforced, and the CLI knows it
        bad = _write(tmp_path, "bad.toml", 'study = "squares_kind"\nn = 0\n')
        with pytest.raises(ConfigError, match=r"n = 0: must be an integer in \[1, 10\]"):
            St.load_study(str(bad))
        rc, text, _ = _main(capsys, "study", str(p), "--check")
        assert rc == 0 and "valid 'squares_kind' study" in text
        rc, text, _ = _main(capsys, "study", "--describe")
        assert rc == 0 and "squares_kind" in text
        with pytest.raises(TypeError, match="expected a jaxtraj.study.Study"):
            St.register("not a study")
    finally:
        REGISTRY.clear()
        REGISTRY.update(saved)
    assert "squares_kind" not in REGISTRY and "sweep" in REGISTRY and "sensitivity" in REGISTRY
    with pytest.raises(ConfigError, match="study = 'squares_kind'"):
        St.load_study(str(p))


# ---------------------------------------------------------------------------
# 8. study --check and --describe


_VALID = """study = "sweep"
[at]
"move.distance" = 100.0
[axes]
"move.split" = [0.2, 0.3]
[outputs]
peaks = {}
"""


def test_study_check_and_describe(tmp_path, capsys):
    p = _write(tmp_path, "ok.toml", _VALID)
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 0 and err == "" and out.strip() == f"{p}: valid 'sweep' study"
    q = _write(tmp_path, "okq.toml", _VALID + '[quick]\naxes = { "move.split" = [0.25] }\n')
    rc, out, err = _main(capsys, "study", str(q), "--check")
    assert rc == 0 and out.strip() == f"{q}: valid 'sweep' study (and its --quick form)", err
    rc, out, _ = _main(capsys, "study", "--describe", "sweep")
    assert rc == 0
    lines = out.splitlines()
    kp = [ln for ln in lines if ln.strip().startswith("controller.kp ")]
    assert len(kp) == 1 and "controller.kp [V/mm]: float" in kp[0], kp
    for k in S.FIELDS:  # every spec field is listed
        assert any(ln.strip().startswith(k + " ") or ln.strip().startswith(k + ":") for ln in lines), k
    rc, out, _ = _main(capsys, "study", "--describe", "sensitivity")
    assert rc == 0 and "ekf_advantage" in out and "controller.kp [V/mm]" in out
    rc, out, _ = _main(capsys, "study", "--describe")
    assert rc == 0
    for kind in ("sweep", "sensitivity", "montecarlo", "pid_gains", "split_sweep", "search_vs_gradient", "paper"):
        assert any(ln.split() and ln.split()[0] == kind for ln in out.splitlines()[1:]), kind
    rc, _, err = _main(capsys, "study", "--describe", "swep")
    assert rc == 2 and "(did you mean 'sweep'?)" in err


# ---------------------------------------------------------------------------
# 9. bad sweep files: exit 2, one line naming what is wrong


@pytest.mark.parametrize("edit,needle", [
    (lambda t: t.replace('"move.split" = [0.2, 0.3]', '"controller.form" = ["incremental", "positional"]'),
     "axes.controller.form: a str field is a static choice, not an axis"),
    (lambda t: t.replace('"move.split"', '"controller.kpp"'),
     "axes: unknown spec field 'controller.kpp' (did you mean 'controller.kp'?)"),
    (lambda t: t.replace('"move.split" = [0.2, 0.3]\n', ''), "axes = {}: must be a non-empty table of spec fields"),
    (lambda t: t.replace("[0.2, 0.3]", "[0.7]"), "axes.move.split[0] = 0.7: must be a finite number in (0, 0.5]"),
    (lambda t: t.replace("[0.2, 0.3]", "[0.2, 0.2]"), "axes.move.split = 0.2: must be distinct values"),
    (lambda t: t.replace('[outputs]', '"controller.ki" = [100.0, 200.0, 300.0]\n[outputs]')
     .replace('study = "sweep"', 'study = "sweep"\nzip = [["move.split", "controller.ki"]]'),
     "zip[0]: zipped axes need equal lengths, got move.split 2, controller.ki 3"),
    (lambda t: t.replace('study = "sweep"', 'study = "sweep"\nzip = [["move.split", "loop.dt"]]'),
     "zip[0]: 'loop.dt' is not one of the axes"),
    (lambda t: t.replace("peaks = {}", "peak = {}"), "unknown key 'outputs.peak' (did you mean 'outputs.peaks'?)"),
    (lambda t: t.replace("peaks = {}", ""), "outputs = {}; it must name at least one of peaks"),
    (lambda t: t.replace("[outputs]\npeaks = {}\n", ""),
     "missing: the file has no [outputs] table; it must name at least one of peaks"),
    (lambda t: t.replace("peaks = {}", 'optimum = { method = "newton" }'),
     "outputs.optimum.method = 'newton': must be one of 'search', 'adam', 'lbfgs', 'grid'"),
    (lambda t: t.replace('study = "sweep"', 'study = "swep"'), "study = 'swep' (did you mean 'sweep'?)"),
    # an axis with no effect: the optimum sets the split (it had given identical rows)
    (lambda t: t.replace("[axes]", '[at.move]\nplan = "optimum"\n[axes]'),
     "axes.move.split: at.move.plan = 'optimum' sets the split and shape"),
    # a figure's metric is checked with the file (it had been refused only after the whole run)
    (lambda t: t + '[figures]\nmetrics = ["peaks.peak_acceleraton"]\n',
     "figures.metrics[0] = 'peaks.peak_acceleraton' (did you mean 'peaks.peak_acceleration'?): not a metric column"),
    (lambda t: t + '[figures]\nmetrics = ["tracking.rms_error"]\n', "figures.metrics[0] = 'tracking.rms_error'"),
    (lambda t: t.replace("peaks = {}", "tracking = {}") + '[figures]\nmetrics = ["tracking.gain_margin"]\n',
     # margins = false: not a column, and the refusal says how to have it (it had advised the nearest name)
     "figures.metrics[0] = 'tracking.gain_margin': not a column of this sweep: the tracking output holds it with "
     "outputs.tracking = { margins = true }"),
    (lambda t: t.replace('"move.distance" = 100.0', '"loop.dt" = 3.0'), "at.loop.dt = 3: must be below the default move.duration (2 s)"),
    (lambda t: t.replace('"move.distance" = 100.0', '"move.split" = 0.25'),
     "at.move.split and axes.move.split: a field is either fixed (at) or swept (axes), not both"),
    (lambda t: t.replace("[axes]", "[at.move]\nsplit = 0.25\n[axes]"),  # a nested table names it too
     "at.move.split and axes.move.split: a field is either fixed (at) or swept (axes), not both"),
    (lambda t: t.replace("peaks = {}", 'optimum = { method = "grid", starts = 10 }'),
     "outputs.optimum.starts = 10: the grid has no random starts"),
    # plain --check checks the [quick] form too
    (lambda t: t + '[quick]\naxes = { "move.split" = [] }\n', "bad.toml: its --quick form: axes"),
    # no output at all, an output's keys it does not take, an empty figure list: said as such
    (lambda t: t.replace("peaks = {}", "peaks = false"), "outputs: every output is off (peaks = false)"),
    (lambda t: t.replace("peaks = {}", "peaks = { x = 1 }"), "'outputs.peaks.x': outputs.peaks takes no keys"),
    (lambda t: t + '[figures]\nmetrics = []\n', "figures.metrics = []: must be a non-empty list of distinct strings"),
    # a figure of a metric no row has (it had drawn "every row flagged" where none was)
    (lambda t: t.replace("[axes]", '[at.move]\nfamily = "cubic"\n[axes]').replace('"move.split" = [0.2, 0.3]',
                                                                                 '"move.duration" = [1.0, 2.0]')
     + '[figures]\nmetrics = ["peaks.peak_jerk"]\n',
     "figures.metrics[0] = 'peaks.peak_jerk': the cubic family has no peak_jerk (its acceleration jumps: an "
     "impulsive jerk), so no row has a value to draw"),
    # a field no output reads: peaks and an optimum read the move alone (identical rows, or an ignored value)
    (lambda t: t.replace('[outputs]', '"controller.kp" = [50.0, 80.0]\n[outputs]'),
     "axes.controller.kp: no output reads it: the output 'peaks' reads only the move.* fields (a tracking or "),
    (lambda t: t.replace('"move.distance" = 100.0', '"controller.kp" = 80.0').replace("peaks = {}", "peaks = {}\noptimum = {}"),
     "at.controller.kp = 80.0: no output reads it: the outputs 'peaks' and 'optimum' read only the move.* fields"),
    (lambda t: t.replace("peaks = {}", "tracking = {}").replace('"move.distance" = 100.0', '"sensor.feedback" = "measurement"')
     + '[figures]\nmetrics = ["tracking.nees"]\n', "the 'measurement' path does not estimate nees"),
    (lambda t: t.replace("peaks = {}", "tracking = {}") + '[figures]\nmetrics = ["tracking.residual_vibration"]\n',
     "there is no arm mode (plant.mode_freq = 0) to vibrate"),
    (lambda t: t.replace("peaks = {}", 'montecarlo = { metrics = ["nees"] }').replace('"move.distance" = 100.0',
                                                                                     '"seeds.count" = 2')
     + '[figures]\nmetrics = ["montecarlo.ekf-measurement.nees.mean_diff"]\n',
     "'montecarlo.ekf-measurement.nees.mean_diff': the 'measurement' path does not estimate nees"),
], ids=["static-axis", "unknown-axis", "empty-axes", "split-out-of-range", "repeated-value", "zip-lengths",
        "zip-not-an-axis", "unknown-output", "no-output", "no-outputs-table", "bad-method", "unknown-kind",
        "split-axis-of-an-optimum", "figure-typo", "figure-of-no-output", "figure-not-asked-for", "at-cross-field",
        "at-and-axis", "at-table-and-axis", "grid-starts", "bad-quick-form", "outputs-all-off", "output-keys",
        "figures-empty", "figure-family-lacks", "axis-no-output-reads", "at-no-output-reads", "figure-path-lacks", "figure-no-mode", "figure-paired-lacks"])
def test_bad_sweep_files_exit_2_one_line(tmp_path, capsys, edit, needle):
    text = edit(_VALID)
    assert text != _VALID
    p = _write(tmp_path, "bad.toml", text)
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1, err
    assert needle in err and str(p) in err, err


# ---------------------------------------------------------------------------
# rows that break a check across fields are refused by `study --check`, before
# anything compiles (docs/architecture.md: "Every error is raised here")


@pytest.mark.parametrize("at,axes,outputs,needles", [
    # an axis value against the base point: loop.dt = 3 s >= move.duration = 2 s
    ('"loop.settle" = 0.1', '"loop.dt" = [0.001, 3.0]', "tracking = {}",
     ("loop.dt", "move.duration", "(in the row of the axes with loop.dt = 3)")),
    # two axes together: a load step at 2.4 s is beyond a 1 s move + 0.5 s settling
    ('"loop.settle" = 0.5\n"loop.load_step" = 0.01', '"move.duration" = [1.0, 2.0]\n"loop.load_step_time" = [0.0, 2.4]',
     "tracking = {}",
     ("loop.load_step_time", "(in the row of the axes with move.duration = 1, loop.load_step_time = 2.4)")),
    # the Monte Carlo paths read the range/azimuth sensor, whatever sensor.feedback says
    ('"sensor.y" = 0.0\n"seeds.count" = 2', '"controller.kp" = [50.0, 80.0]',
     'montecarlo = { paths = ["measurement", "ekf"] }', ("sensor.y",)),
    ('"filter.p0" = [[1.0, 0.0], [0.0, -1.0]]\n"seeds.count" = 2', '"controller.kp" = [50.0, 80.0]',
     'montecarlo = { paths = ["measurement", "ekf"] }', ("filter.p0", "positive definite")),
    # a field the file does not set is named as the default, not as a key of [at] (it had read "at.move.duration")
    ('"move.split" = 0.3', '"move.distance" = [100.0, 1e7]', "peaks = {}",
     ("the default move.duration = 2, axes.move.distance = 1e+07: outside the validity envelope",)),
    ('"move.duration" = 2.0', '"move.distance" = [100.0, 1e7]', "peaks = {}",
     ("at.move.duration = 2, axes.move.distance = 1e+07: outside the validity envelope",)),
], ids=["axis-dt-vs-duration", "axes-load-step-vs-horizon", "mc-paths-sensor-y-0", "mc-paths-p0-not-pd",
        "envelope-default-duration", "envelope-given-duration"])
def test_rows_breaking_cross_field_checks_are_refused_by_check(tmp_path, capsys, at, axes, outputs, needles):
    p = _write(tmp_path, "rows.toml", f'study = "sweep"\n[at]\n{at}\n[axes]\n{axes}\n[outputs]\n{outputs}\n')
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1, (rc, out, err)
    for n in needles:
        assert n in err, err
    # a check of base-point fields alone fails on every row: no row is named
    assert ("in the row" in err) == ("sensor" not in needles[0] and "filter" not in needles[0]), err


def test_register_as_a_decorator(tmp_path):
    import pandas as pd

    from jaxtraj import config
    from jaxtraj.study import REGISTRY, StudyOutput, register, run_study

    saved = dict(REGISTRY)
    try:
        @register(name="decorated", description="a kind made by the decorator",
                  schema={"study": config.Field("str", choices=("decorated",)),
                          "title": config.Field("str", "t"), "precision": config.Field("str", "float64"),
                          "n": config.Field("int", 3, lo=1, hi=10)})
        def run(cfg, progress):
            return StudyOutput(tables={"squares": (pd.DataFrame({"k": range(cfg["n"])}).assign(sq=lambda d: d.k ** 2),
                                                   [])})

        p = tmp_path / "d.toml"
        p.write_text('study = "decorated"\nn = 4\n')
        out, _ = run_study(str(p), out=tmp_path / "o", progress=False)
        assert pd.read_csv(out / "squares.csv")["sq"].tolist() == [0, 1, 4, 9]
    finally:
        REGISTRY.clear()
        REGISTRY.update(saved)
    assert "decorated" not in REGISTRY


def test_a_rewritten_plan_file_is_another_configuration(tmp_path, capsys):
    """A study's plan file is read when it runs, so what it holds is part of the
    config's hash and the manifest: rewritten, it is refused over the old results
    without --force (it had replaced them silently, under the same hash)."""
    import json as _json

    def plan(w):
        (tmp_path / "plan.json").write_text(_json.dumps({"split": w, "shape": 0.5, "duration": 2.0, "distance": 120.0,
                                                         "status": "ok", "form": "symmetric"}))

    p = _write(tmp_path, "pf.toml", f"""study = "sweep"
[at]
"move.plan" = "{tmp_path / 'plan.json'}"
[axes]
"controller.kp" = [50.0, 80.0]
[outputs]
peaks = {{}}
tracking = {{}}
""")  # a plan file is one move: only a loop's fields can be swept over it, and only a loop reads them
    out = tmp_path / "res"
    plan(0.3)
    assert cli.main(["study", str(p), "--out", str(out), "--no-progress"]) == 0
    first = _json.loads((out / "manifest.json").read_text())
    assert first["plan_files"] == {str(tmp_path / "plan.json"): {"split": 0.3, "shape": 0.5, "duration": 2.0,
                                                                  "distance": 120.0}}
    plan(0.4)
    capsys.readouterr()
    assert cli.main(["study", str(p), "--out", str(out), "--no-progress"]) == 2
    assert "holds results of another configuration" in capsys.readouterr().err
    assert _json.loads((out / "manifest.json").read_text()) == first  # nothing written was changed
    assert cli.main(["study", str(p), "--out", str(out), "--no-progress", "--force"]) == 0
    rows = pd.read_parquet(out / "rows.parquet")
    # the plan's split 0.4 (shape 0.5): peak acceleration 1.5 D / (T^2 w (1 - w))
    _close(rows["peaks.peak_acceleration"], np.full(2, 1.5 * 120.0 / (4 * 0.4 * 0.6)), 1e-12)
    assert _json.loads((out / "manifest.json").read_text())["config_hash"] != first["config_hash"]


def test_seeds_flag_sets_a_sweep_or_sensitivity_files_seed_count(tmp_path):
    """--seeds sets seeds.count at the base point of a sweep with a Monte Carlo
    output or a sensitivity with a Monte Carlo metric (it had been refused as
    'has no noise seeds'), with the base point's checks; a file that draws no
    seeds still refuses it."""
    sweep = _write(tmp_path, "mc.toml", """study = "sweep"
[at]
"seeds.count" = 8
[axes]
"controller.kp" = [80.0, 120.0]
[outputs]
montecarlo = { paths = ["measurement"] }
""")
    sens = _write(tmp_path, "sens.toml", """study = "sensitivity"
wrt = ["controller.kp"]
metrics = ["montecarlo.ekf.rms_error"]
[at]
"seeds.first" = 2147483600
"seeds.count" = 4
""")
    for p in (sweep, sens):
        _, cfg, _ = St.load_study(str(p), seeds=3)
        assert cfg["at"]["seeds"]["count"] == 3, p
    with pytest.raises(ConfigError, match=r"--seeds = 100: .*seeds.first"):
        St.load_study(str(sens), seeds=100)  # the base point's check: first + count within int32
    # the file's checks run on the count given, the memory budget's too (they had been skipped)
    with pytest.raises(ConfigError, match=r"axes x --seeds = 2 x 2,000,000,000: .*over the memory budget"):
        St.load_study(str(sweep), seeds=2_000_000_000)
    plain = _write(tmp_path, "plain.toml", 'study = "sweep"\n[axes]\n"controller.kp" = [1.0, 2.0]\n'
                                           "[outputs]\ntracking = {}\n")
    with pytest.raises(ConfigError, match="--seeds = 3: study 'sweep' has no Monte Carlo output or metric"):
        St.load_study(str(plain), seeds=3)


def test_seeds_flag_is_checked_in_the_files_place_and_a_refusal_of_the_files_own_count_is_not_its(tmp_path,
                                                                                                  capsys):
    """--seeds replaces the file's count before anything is checked: a file whose own count is over the
    budget (or out of range) runs with --seeds, and a refusal names --seeds only for --seeds's value (it
    had refused the file's 10,000,000 seeds and named them "--seeds")."""
    big = _write(tmp_path, "mc.toml", 'study = "sweep"\n[at]\n"seeds.count" = 10000000\n[axes]\n'
                                      '"controller.kp" = [40.0, 60.0]\n[outputs]\nmontecarlo = { paths = ["measurement"] }\n')
    rc, _, err = _main(capsys, "study", str(big), "--check", "--memory-budget", "200M")
    assert rc == 2 and "at.seeds.count = 2 x 10,000,000" in err and "--seeds" not in err, err
    rc, _, err = _main(capsys, "study", str(big), "--check", "--memory-budget", "200M", "--seeds", "10")
    assert rc == 0, err
    rc, _, err = _main(capsys, "study", str(big), "--check", "--memory-budget", "200M", "--seeds", "5000000")
    assert rc == 2 and "axes x --seeds = 2 x 5,000,000" in err, err
    shipped = St.find_study("montecarlo").read_text()
    zero = _write(tmp_path, "m0.toml", shipped.replace("count = 10000", "count = 0"))
    assert "count = 0" in zero.read_text()
    rc, _, err = _main(capsys, "study", str(zero), "--check")
    assert rc == 2 and "seeds.count = 0" in err, err
    assert _main(capsys, "study", str(zero), "--check", "--seeds", "5")[0] == 0
    # the file is read for its seeds before it is checked: keys of the wrong type are no crash
    odd = _write(tmp_path, "odd.toml", 'study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = 5\n')
    rc, _, err = _main(capsys, "study", str(odd), "--check", "--seeds", "4")
    assert rc == 2 and "--seeds = 4: study 'sensitivity' has no Monte Carlo output or metric" in err, err


def test_a_sensitivity_to_a_split_the_plan_sets_is_refused(tmp_path, capsys):
    """With the plan the move's optimum, the split has no effect (its derivative
    came out 0): refused with the file, as simulate --plan optimum --split is."""
    p = _write(tmp_path, "s.toml", 'study = "sensitivity"\nwrt = ["move.split", "controller.kp"]\n'
                                   'metrics = ["peaks.peak_velocity"]\n[at]\n"move.plan" = "optimum"\n')
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert f"{p}: wrt move.split: at.move.plan = 'optimum' sets the split and shape" in err, err


_NOISELESS_SWEEP = ('study = "sweep"\n[at]\n"seeds.count" = 4\n{at}[axes]\n{axes}\n[outputs]\n'
                    'montecarlo = {{ paths = {paths}, metrics = ["rms_error"] }}\n')


@pytest.mark.parametrize("text, refused", [
    # an exact encoder and no load noise: every seed gives the same run (it had run, with zero-width intervals)
    (_NOISELESS_SWEEP.format(at="", axes='"controller.kp" = [20.0, 50.0]', paths='["encoder"]'),
     "outputs.montecarlo.paths = ['encoder']: the encoder path draws no noise here (at.sensor.noise and "
     "at.loop.load_noise are 0 at every row): every seed would give the same run"),
    (_NOISELESS_SWEEP.format(at="", axes='"sensor.noise" = [0.0, 0.01]', paths='["encoder"]'), None),
    (_NOISELESS_SWEEP.format(at='"loop.load_noise" = 0.01\n', axes='"controller.kp" = [20.0, 50.0]',
                             paths='["encoder"]'), None),
    (_NOISELESS_SWEEP.format(at="", axes='"controller.kp" = [20.0, 50.0]', paths='["encoder", "measurement"]'),
     None),
    ('study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["montecarlo.encoder.rms_error"]\n'
     '[at]\n"seeds.count" = 4\n', "metrics[0] = 'montecarlo.encoder.rms_error': the encoder path draws no noise "
                                   "here (at.sensor.noise and at.loop.load_noise are 0): every seed"),
    ('study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["montecarlo.encoder.rms_error"]\n'
     '[at]\n"seeds.count" = 4\n"sensor.noise" = 0.01\n', None),
])
def test_a_monte_carlo_output_that_draws_no_noise_is_refused(tmp_path, capsys, text, refused):
    """A Monte Carlo output or metric over the encoder path alone, with no encoder or load noise at any
    row, is refused by --check in one line, as ``simulate --seed`` and ``tune --seeds`` refuse it."""
    rc = cli.main(["study", str(_write(tmp_path, "s.toml", text)), "--check"])
    err = capsys.readouterr().err
    if refused is None:
        assert rc == 0, err
    else:
        assert rc == 2 and refused in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("metric, feedback, named", [
    ("tracking.nees", "encoder", "the 'encoder' path does not estimate nees (its estimation metrics: none) (give "
                                 "at.sensor.feedback = 'ekf')"),
    ("tracking.est_rms_velocity", "measurement", "the 'measurement' path does not estimate est_rms_velocity"),
    ("montecarlo.measurement.nees", "ekf", "the 'measurement' path does not estimate nees (its estimation metrics: "
                                           "est_rms_position, skipped_updates)"),
    # these two had failed after the run's compile with a KeyError traceback
    ("montecarlo.encoder.est_rms_position", "ekf", "the 'encoder' path does not estimate est_rms_position"),
])
def test_a_sensitivity_of_a_metric_its_path_does_not_estimate_is_refused(tmp_path, capsys, metric, feedback, named):
    """An estimation metric that is NaN at every point (or no column at all) of
    the path it names is refused by --check, in one line, with the path's own."""
    p = _write(tmp_path, "s.toml", f'study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["{metric}"]\n'
                                   f'[at]\n"sensor.feedback" = "{feedback}"\n"seeds.count" = 4\n')
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert f"metrics[0] = {metric!r}: {named}" in err, err


def test_the_estimation_metrics_a_path_defines_are_those_it_computes():
    """feedback.DEFINED_METRICS (what the sensitivity kind accepts) against one
    closed loop of each range/azimuth path: finite exactly where defined."""
    from jaxtraj import answers

    for path in ("measurement", "ekf"):
        got = answers.simulate(S.make(**{"sensor.feedback": path}))
        for m in B.ESTIMATION_METRICS:
            assert (got[m] is not None and np.isfinite(got[m])) == (m in FB.DEFINED_METRICS[path]), (path, m)
    assert FB.DEFINED_METRICS["ekf_model"] == FB.DEFINED_METRICS["ekf"] and FB.DEFINED_METRICS["encoder"] == ()


def test_quick_on_a_file_without_a_quick_table_is_refused(tmp_path, capsys):
    """``--quick`` asks for a short check; a file with no ``[quick]`` table would
    have run its full study instead, without a word. Refused in one line, by
    ``--check`` too; the same file runs without ``--quick``."""
    p = _write(tmp_path, "plain.toml", 'study = "sweep"\n[axes]\n"move.split" = [0.2, 0.3]\n[outputs]\npeaks = {}\n')
    for extra in (["--check"], ["--out", str(tmp_path / "out")]):
        rc, out, err = _main(capsys, "study", str(p), "--quick", *extra)
        assert rc == 2 and len(err.strip().splitlines()) == 1, err
        assert f"{p}: --quick: the file has no [quick] table" in err, err
    assert not (tmp_path / "out").exists()
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 0 and out.strip() == f"{p}: valid 'sweep' study", (out, err)
    # an empty [quick] is no quick form either (it had run the full study under --quick): refused with or without
    empty = _write(tmp_path, "empty.toml", p.read_text() + "[quick]\n")
    for extra in (["--quick", "--check"], ["--check"], ["--quick", "--out", str(tmp_path / "out")]):
        rc, out, err = _main(capsys, "study", str(empty), *extra)
        assert rc == 2 and len(err.strip().splitlines()) == 1, err
        assert f"{empty}: [quick] is empty, so the quick form would be the full study" in err, err
    assert not (tmp_path / "out").exists()


MC_FILE = ('study = "montecarlo"\n[move]\nsplits = [0.21]\nshapes = [0.5]\n{move}[loop]\nsettle = 0.1\n{loop}'
           '[gains]\nkp = [50.0]\nki = [200.0]\nkd = [0.2]\n[seeds]\ncount = 8\nchunk = 8\ntrajectories = 2\n'
           '[sensitivity]\nseeds = 8\nrange_std = [0.5]\nazimuth_std = []\nq = [0.1]\n')


@pytest.mark.parametrize("move, loop, needle", [
    ("", "dt = 0.2\n", "loop.dt = 0.2: only 10 samples per move of 2 s; at least 20 are needed"),
    ("duration = 1e-4\n", "", "move.duration = 0.0001, move.distance = 120: outside the validity envelope"),
], ids=["coarse-dt", "short-move"])
def test_a_montecarlo_file_is_checked_row_by_row_by_check(tmp_path, capsys, move, loop, needle):
    """``--check`` of a montecarlo file runs the specs' checks on every row the
    run builds (plans, gain sets, sensitivity multipliers), naming this kind's
    own keys. A coarse sample time had passed ``--check`` and been refused by
    the run, after compiling, as ``at.loop.dt`` (a table this kind lacks); a
    move too short for the envelope had been blamed on the default sample time."""
    p = _write(tmp_path, "mc.toml", MC_FILE.format(move=move, loop=loop))
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err, err
    assert "at." not in err and "axes." not in err, err
    ok = _write(tmp_path, "ok.toml", MC_FILE.format(move="", loop=""))
    rc, out, err = _main(capsys, "study", str(ok), "--check")
    assert rc == 0 and "valid 'montecarlo' study" in out, err


PID_FILE = ('study = "pid_gains"\n[move]\nduration = 0.5\ndistance = 20.0\nsplits = [0.21, 0.5]\n'
            'shapes = [0.5, 0.5]\n[loop]\nsettle = 0.1\n{loop}[plant]\ninertia_scale = [1.0, 1.3]\n'
            '[gains]\nkp = {{ start = 10.0, stop = 1000.0, num = 3, log = true }}\nki = [100.0, 1000.0]\nkd = [0.1]\n')
TUNING_FILE = ('study = "tuning"\ncases = ["joint"]\n[move]\nduration = 0.5\ndistance = 20.0\n[loop]\n'
               'settle = 0.1\n{loop}[tune]\nstarts = 1\niters = 2\n[grid]\nkp = [10.0]\nki = [10.0]\nkd = [0.1]\n'
               '[robust]\ninertia_scale = [1.0]\n[pareto]\nsplits = [{split}]\n')


@pytest.mark.parametrize("text, needle", [
    (PID_FILE.format(loop="dt = 0.03\n"), "loop.dt = 0.03: only 16.7 samples per move of 0.5 s; at least 20"),
    (PID_FILE.format(loop='u_limit = 0.0\nantiwindup = "clamp"\n'),
     "loop.antiwindup = 'clamp': needs a voltage limit (loop.u_limit > 0)"),
    (TUNING_FILE.format(loop="dt = 0.03\n", split=0.2), "loop.dt = 0.03: only 16.7 samples per move of 0.5 s"),
    (TUNING_FILE.format(loop="", split=1e-18), "pareto.splits = 1e-18: a ramp of 1e-18 of the duration"),
], ids=["pid-coarse-dt", "pid-antiwindup", "tuning-coarse-dt", "tuning-pareto-split"])
def test_pid_gains_and_tuning_files_are_checked_across_fields_by_check(tmp_path, capsys, text, needle):
    """The specs' checks across fields run for these kinds' files too, naming the file's keys (a review): a
    pid_gains file with 16.7 samples per move, or anti-windup without a voltage limit, had passed ``--check``
    and then been refused by the run as ``at.loop.dt`` and ``at.controller.antiwindup``, keys this kind has
    not; a tuning file with 16.7 samples per move had run, where ``tune`` and ``simulate`` refuse it."""
    p = _write(tmp_path, "s.toml", text)
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err and str(p) in err, err
    # a pareto split named as pareto.splits, the row too (it had read "move.split = 1e-18 ... with move.split")
    assert "at." not in err and "controller." not in err and "move.split" not in err, err
    for ok in (PID_FILE.format(loop=""), TUNING_FILE.format(loop="", split=0.2)):
        rc, out, err = _main(capsys, "study", str(_write(tmp_path, "ok.toml", ok)), "--check")
        assert rc == 0 and "valid" in out, err


def test_a_base_value_an_axis_replaces_is_not_checked_alone(tmp_path, capsys):
    """A sweep's checks across fields run on its rows: an axis of the voltage
    limit beside clamping anti-windup is valid, though the base point's limit
    (0) would not be; the file had been refused for it. A row of the axis at 0
    is still refused, named by its row."""
    body = ('study = "sweep"\n[axes]\n"controller.u_limit" = {}\n[at]\n"controller.antiwindup" = "clamp"\n'
            '"loop.settle" = 0.1\n[outputs]\ntracking = {{}}\n')
    rc, out, err = _main(capsys, "study", str(_write(tmp_path, "u.toml", body.format("[10.0, 20.0]"))), "--check")
    assert rc == 0 and "valid 'sweep' study" in out, err
    rc, out, err = _main(capsys, "study", str(_write(tmp_path, "u0.toml", body.format("[0.0, 20.0]"))), "--check")
    assert rc == 2 and ("at.controller.antiwindup = 'clamp': needs a voltage limit (axes.controller.u_limit > 0) "
                        "(in the row of the axes with controller.u_limit = 0)") in err, err


@pytest.mark.parametrize("body, needle", [
    ('study = "sweep"\n[axes]\n"move.distance" = [0.0, 20.0]\n[outputs]\noptimum = {}\n',
     "axes.move.distance = 0: a zero move has no optimum (every split gives it a peak of 0) (in the row of the "
     "axes with move.distance = 0)"),
    ('study = "sweep"\n[axes]\n"move.split" = [0.1, 0.2]\n[outputs]\noptimum = {}\n',
     "axes.move.split: no output reads it: the optimum chooses the split and shape itself (peaks.* would read it)"),
    ('study = "sweep"\n[at]\n"move.shape" = 0.4\n[axes]\n"move.duration" = [1.0, 2.0]\n[outputs]\n'
     'optimum = {}\n', "at.move.shape = 0.4: no output reads it: the optimum chooses the split and shape itself"),
    ('study = "sensitivity"\nwrt = ["move.split"]\nmetrics = ["optimum.peak_acceleration"]\n',
     "wrt move.split: no metric reads it: the optimum chooses the split and shape itself"),
    ('study = "sensitivity"\nwrt = ["move.duration"]\nmetrics = ["optimum.peak_acceleration"]\n[at]\n'
     '"move.distance" = 0.0\n', "at.move.distance = 0: a zero move has no optimum"),
], ids=["zero-move-row", "split-axis", "shape-at", "split-wrt", "zero-move-base"])
def test_an_optimum_of_a_zero_move_or_beside_a_split_is_refused(tmp_path, capsys, body, needle):
    """The optimum chooses the split and shape itself, so an axis or base value
    of them beside the optimum alone gave identical rows (or a derivative of 0);
    a zero move's optimum was reported ok at whichever split the search met
    first (0.485, shape 0), and entered the summary. Both refused before anything
    compiles; beside peaks.* (which read the split) the same axis is valid."""
    p = _write(tmp_path, "o.toml", body)
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err, err
    if "move.split" in body and "sweep" in body:
        ok = _write(tmp_path, "ok.toml", body + "peaks = {}\n")
        rc, out, err = _main(capsys, "study", str(ok), "--check")
        assert rc == 0, err


@pytest.mark.parametrize("body, quick, needle", [
    ('study = "sweep"\n[axes]\n"move.split" = [0.2, 0.3]\n[outputs]\npeaks = {}\n',
     'axes = { "move.split" = [0.2], "move.shape" = [0.5] }',
     "quick.axes: 'move.shape' not in the file's axes (move.split)"),
    ('study = "sweep"\n[axes]\n"move.split" = [0.2, 0.3]\n[outputs]\npeaks = {}\n',
     'outputs = { optimum = { method = "search" } }', "quick.outputs: 'optimum' not in the file's outputs (peaks)"),
    ('study = "sensitivity"\nwrt = ["move.distance"]\nmetrics = ["peaks.peak_acceleration"]\n',
     'wrt = ["move.duration"]', "quick.wrt: 'move.duration' not in the file's wrt (move.distance)"),
    ('study = "sensitivity"\nwrt = ["move.distance"]\nmetrics = ["peaks.peak_acceleration"]\n',
     'metrics = ["peaks.peak_jerk"]', "quick.metrics: 'peaks.peak_jerk' not in the file's metrics"),
], ids=["axis", "output", "wrt", "metric"])
def test_a_quick_form_that_adds_to_the_study_is_refused(tmp_path, capsys, body, quick, needle):
    """``--quick`` checks the study made smaller; a ``[quick]`` axis, output,
    parameter or metric the full form lacks checked another study (a column the
    full run never writes). Refused by ``--check`` of the full file too; a
    ``[quick]`` that shrinks the same names is valid."""
    p = _write(tmp_path, "q.toml", body + "[quick]\n" + quick + "\n")
    for extra in ([], ["--quick"]):
        rc, out, err = _main(capsys, "study", str(p), "--check", *extra)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err, err
        assert "the quick form may shrink the study, not add to it" in err, err
    ok = _write(tmp_path, "ok.toml", body + "[quick]\n" + ('axes = { "move.split" = [0.2] }' if "sweep" in body
                                                           else 'wrt = ["move.distance"]') + "\n")
    rc, out, err = _main(capsys, "study", str(ok), "--check")
    assert rc == 0 and "(and its --quick form)" in out, (out, err)


@pytest.mark.parametrize("family, peak, why", [
    ("cubic", "peak_jerk", "its acceleration jumps: an impulsive jerk"), ("cubic", "cruise_velocity", "no cruise"),
    ("quintic", "cruise_velocity", "no cruise"),
    ("trapezoid", "peak_jerk", "its acceleration jumps: an impulsive jerk"),
])
def test_a_sensitivity_of_a_peak_the_family_does_not_have_is_refused(tmp_path, capsys, family, peak, why):
    """It had been accepted, giving inf or NaN derivatives called "a flagged base point"."""
    p = _write(tmp_path, "s.toml", f'study = "sensitivity"\nwrt = ["move.distance"]\nmetrics = ["peaks.{peak}"]\n'
                                   f'[at]\n"move.family" = "{family}"\n')
    rc, out, err = _main(capsys, "study", str(p), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert f"metrics[0] = 'peaks.{peak}': the {family} family has no {peak} ({why}" in err, err


def test_the_peaks_a_family_lacks_are_those_its_profile_does_not_give():
    """profile.UNDEFINED_PEAKS against each family's peaks as a study computes
    them (build's): finite exactly where the family has them (the paper's move,
    and a short fast one)."""
    for T, D in ((2.0, 120.0), (0.5, 10.0)):
        for family in S.FAMILIES:
            specs = S.make(**{"move.family": family, "move.duration": T, "move.distance": D})
            st = B.static_of(specs)._replace(n_steps=0)
            pk = B._peaks({k: jnp.asarray(v) for k, v in B.values_of(specs).items()}, st)
            assert int(pk["status"]) == 0, family
            for name in ("cruise_velocity", "peak_velocity", "peak_acceleration", "peak_jerk"):
                assert np.isfinite(float(pk[name])) == (name not in profile.UNDEFINED_PEAKS[family]), (family, name)


def test_sensitivity_points_and_notes_say_what_they_are(tmp_path, capsys):
    """A negative base value's one-at-a-time points in order (low < high; they
    had been swapped); a [range] that leaves out the base point, and a central
    difference stepping off a field's bound, refused with the right advice; a
    piecewise-constant metric has no derivative, with a note; a peaks-only
    study's note speaks of no loop."""
    neg = _write(tmp_path, "neg.toml", 'study = "sensitivity"\nwrt = ["move.distance"]\n'
                                       'metrics = ["peaks.peak_acceleration"]\n[at]\n"move.distance" = -120.0\n')
    _, out = St.run_study(str(neg), out=tmp_path / "neg", progress=False)
    oat = out.tables["one_at_a_time"][0].iloc[0]
    assert (oat["low"], oat["base"], oat["high"]) == (-144.0, -120.0, -96.0)
    note = out.tables["sensitivity"][1][0]
    assert "The loops run" not in note and "Monte Carlo" not in note and "No finite value" not in note, note
    bad = _write(tmp_path, "r.toml", 'study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["tracking.rms_error"]\n'
                                     '[range]\n"controller.kp" = [60.0, 70.0]\n')
    rc, _, err = _main(capsys, "study", str(bad), "--check")
    assert rc == 2 and "range.controller.kp = [60.0, 70.0]: must hold the base value controller.kp = 50" in err, err
    edge = _write(tmp_path, "e.toml", 'study = "sensitivity"\nwrt = ["sensor.noise"]\nmetrics = ["tracking.rms_error"]\n'
                                      '[range]\n"sensor.noise" = [0.0, 0.1]\n')
    rc, _, err = _main(capsys, "study", str(edge), "--check")
    assert rc == 2 and "wrt sensor.noise: its central difference at sensor.noise = 0 steps to -0.0001" in err, err
    # at 0 the step is absolute: no fd_step keeps it inside, so that advice is not given
    assert err.strip().endswith("move the base point (at.sensor.noise) away from the bound"), err
    assert "narrow" not in err
    # a base of 0 without a [range]: base x (1 +- spread) had been a one-at-a-time row of 0 and a tornado bar of 0
    zero = _write(tmp_path, "z.toml", 'study = "sensitivity"\nwrt = ["loop.load", "controller.kp"]\n'
                                      'metrics = ["tracking.max_error"]\n')
    rc, _, err = _main(capsys, "study", str(zero), "--check")
    assert rc == 2 and err.strip().endswith("wrt loop.load: its base value is loop.load = 0, where base x (1 +- spread) "
                                            "is no range for the one-at-a-time table; give range.loop.load = "
                                            "[low, high]"), err
    ranged = _write(tmp_path, "zr.toml", zero.read_text() + '[range]\n"loop.load" = [-1.0, 1.0]\n')
    _, out = St.run_study(str(ranged), out=tmp_path / "zr", progress=False)
    # no elasticity at a base of 0: the line gives the derivative, which it had hidden behind "= nan"
    (line,) = [ln for ln in out.summary if "loop.load" in ln]
    assert line.startswith("  d tracking.max_error / d loop.load = ") and "no elasticity at a base value of 0" in line
    assert "nan" not in line.split(";")[0], line
    # a spread that no parameter uses (every one has its [range]) had passed without a word
    unused = _write(tmp_path, "u.toml", 'study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["tracking.rms_error"]\n'
                                        'spread = 0.3\n[range]\n"controller.kp" = [30.0, 60.0]\n')
    rc, _, err = _main(capsys, "study", str(unused), "--check")
    assert rc == 2 and "spread = 0.3: has no effect, since [range] gives every parameter its low and high" in err, err
    pc = _write(tmp_path, "pc.toml", 'study = "sensitivity"\nwrt = ["controller.kp"]\n'
                                     'metrics = ["tracking.settling_time", "tracking.rms_error"]\n'
                                     '[at]\n"loop.settle" = 0.5\n"controller.kp" = 300.0\n"controller.ki" = 3000.0\n'
                                     '"controller.kd" = 1.0\n')
    _, out = St.run_study(str(pc), out=tmp_path / "pc", progress=False)
    sens = out.tables["sensitivity"][0].set_index("metric")
    t = sens.loc["tracking.settling_time"]
    assert np.isfinite(t["value"]) and np.isnan(t["derivative"]) and np.isnan(t["fd_derivative"]), t
    assert np.isfinite(sens.loc["tracking.rms_error", "derivative"])
    assert "tracking.settling_time: piecewise constant in the parameters" in out.tables["sensitivity"][1][0]


def test_the_summarys_extremes_are_at_axis_values_told_apart(tmp_path):
    """Axis values 19.998 and 20.002 had both read "kp 20" in the summary's min and max (a study-files
    review): each axis prints to as many digits as tell its values apart, 4 at least."""
    from jaxtraj.study import sweep as SW

    assert SW._distinct_digits(np.array([19.998, 20.002])) == 5 and SW._distinct_digits(np.array([1.0, 2.0])) == 4
    assert SW._distinct_digits(np.array([0.1, 0.1 + 1e-15])) == 15  # 0.100000000000001
    text = ('study = "sweep"\n[axes]\n"move.distance" = [119.998, 120.002]\n"move.duration" = [2.0, 3.0]\n'
            '[outputs]\npeaks = {}\n')
    _, out = St.run_study(str(_write(tmp_path, "d.toml", text)), out=tmp_path / "d", progress=False)
    (acc,) = [ln for ln in out.summary if ln.strip().startswith("peaks.peak_acceleration:")]
    assert "at (move.distance 119.998, move.duration 3), max" in acc, acc
    assert acc.endswith("at (move.distance 120.002, move.duration 2)"), acc


def test_a_sweeps_flagged_rows_are_left_out_of_its_figures_and_summary(tmp_path):
    """kp = 0 (no feedback): the loop is unstable by its poles (status 4), its
    run finite (rms 75 mm). Its numbers stay in the table, as the note says;
    the figures and the summary's extremes leave it out (the summary had given
    "max 120 mm at (controller.kp 0)"). The base-point note lists every field
    off its default, a string's too, and never the default heading. Without
    the poles' columns the row is flagged all the same (it had read 0, ok,
    and the note had said that status 4 was not checked)."""
    text = ('study = "sweep"\n[at]\n"controller.ki" = 0.0\n"controller.kd" = 0.0\n"loop.settle" = 0.1\n'
            '"sensor.feedback" = "measurement"\n[axes]\n"controller.kp" = [0.0, 40.0, 60.0]\n[outputs]\n'
            'tracking = {{ poles = {poles} }}\n')
    _, out = St.run_study(str(_write(tmp_path, "p.toml", text.format(poles="true"))), out=tmp_path / "p",
                          progress=False)
    df, notes, _ = out.tables["rows"]
    assert list(df["tracking.status"]) == [4, 0, 0] and df["tracking.rms_error"].iloc[0] > 10
    assert "An unstable row keeps its numbers in this table" in notes[1]
    assert "a diverged run's and an infeasible optimum's are NaN" in notes[1]  # as a diverged row is (below)
    assert "Base point, the fields off their defaults: controller.ki = 0, controller.kd = 0, " \
           "sensor.feedback = 'measurement', loop.settle = 0.1." in notes[0] and "heading" not in notes[0], notes[0]
    rms = [ln for ln in out.summary if ln.strip().startswith("tracking.rms_error:")]
    good = df["tracking.rms_error"].iloc[1:]
    assert len(rms) == 1 and f"max {good.max():.5g} mm" in rms[0] and "kp 0)" not in rms[0], out.summary
    # what the figures draw: the flagged row's metrics out, the columns that say why it is flagged kept
    from jaxtraj.study import sweep as SW

    shown = SW._without_flagged(df)
    assert np.isnan(shown["tracking.rms_error"].iloc[0]) and shown["tracking.rms_error"].iloc[1:].notna().all()
    assert shown["tracking.spectral_radius"].iloc[0] == df["tracking.spectral_radius"].iloc[0] >= 1
    _, out = St.run_study(str(_write(tmp_path, "q.toml", text.format(poles="false"))), out=tmp_path / "q",
                          progress=False)
    df, notes, _ = out.tables["rows"]
    assert list(df["tracking.status"]) == [4, 0, 0] and "tracking.spectral_radius" not in df, df.columns
    assert "status 4 is not checked" not in notes[1] and "tracking.status: 1 flagged" in notes[1], notes[1]
    # a diverged row's numbers are NaN, as the note says (it had said a diverged run kept them; a review)
    _, out = St.run_study(str(_write(tmp_path, "d.toml", text.replace("[0.0, 40.0, 60.0]", "[40.0, 5e4, 60.0]")
                                     .format(poles="false"))), out=tmp_path / "d", progress=False)
    df = out.tables["rows"][0]
    assert list(df["tracking.status"]) == [0, 3, 0] and df["tracking.rms_error"].isna().tolist() == [False, True, False]


@pytest.mark.parametrize("text, needle", [
    # the filter's initial covariance beside an encoder-fed loop, and a seed of a loop that draws no noise
    # (accepted before, though simulate refuses --seed there)
    ('study = "sweep"\n[at]\n"filter.p0" = [[1.0, 2.0], [2.0, 1.0]]\n[axes]\n"controller.kp" = [40.0, 60.0]\n'
     "[outputs]\ntracking = {}\n", "has no effect without at.sensor.feedback = 'ekf' or 'ekf_model'"),
    ('study = "sweep"\n[at]\n"seeds.first" = 5\n[axes]\n"controller.kp" = [40.0, 60.0]\n[outputs]\ntracking = {}\n',
     "at.seeds.first = 5: has no effect on a loop that draws no noise (an exact encoder, no at.loop.load_noise)"),
    ('study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["tracking.rms_error"]\n[at]\n"seeds.root" = 5\n',
     "at.seeds.root = 5: has no effect on a loop that draws no noise"),
    # a sweep: an axis, a base-point field (they had given identical rows, silently)
    ('study = "sweep"\n[axes]\n"controller.kb" = [1.0, 5.0]\n[outputs]\ntracking = {}\n',
     "axes.controller.kb: has no effect without at.controller.antiwindup = 'backcalc'"),
    ('study = "sweep"\n[at]\n"sensor.noise" = 0.1\n"sensor.feedback" = "ekf"\n[axes]\n"controller.kp" = [1.0, 5.0]\n'
     "[outputs]\ntracking = {}\n", "at.sensor.noise = 0.1: has no effect without at.sensor.feedback = 'encoder'"),
    ('study = "sweep"\n[axes]\n"move.vmax" = [90.0, 100.0]\n[outputs]\npeaks = {}\n',
     "axes.move.vmax: has no effect without at.move.plan = 'optimum'"),
    # a sensitivity: a derivative of 0 by construction
    ('study = "sensitivity"\nwrt = ["plant.mode_damping", "controller.kp"]\nmetrics = ["tracking.rms_error"]\n',
     "wrt plant.mode_damping: has no effect without a nonzero at.plant.mode_freq"),
    # base-point fields no output reads (rows byte-identical without them): the Monte Carlo paths run their
    # own feedback; only a Monte Carlo output runs over seeds.count seeds
    ('study = "sweep"\n[at]\n"sensor.feedback" = "ekf"\n"seeds.count" = 4\n[axes]\n"controller.kp" = [50.0, 60.0]\n'
     '[outputs]\nmontecarlo = { paths = ["measurement", "ekf"] }\n',
     "at.sensor.feedback = 'ekf': no output reads it: the Monte Carlo paths run their own feedback"),
    ('study = "sweep"\n[at]\n"seeds.count" = 2\n[axes]\n"controller.kp" = [50.0, 60.0]\n[outputs]\ntracking = {}\n',
     "at.seeds.count = 2: no output reads it: only a Monte Carlo output or metric runs over seeds"),
    # a metric of the move alone beside parameters none of which is the move's: a block of zeros
    ('study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["peaks.peak_acceleration", "tracking.rms_error"]\n',
     "metrics[0] = 'peaks.peak_acceleration': no parameter moves it: it reads only the move.* fields"),
    # a relative step lost to rounding: every finite difference 0 beside the derivatives
    ('study = "sensitivity"\nwrt = ["controller.kp"]\nmetrics = ["tracking.rms_error"]\nfd_step = 1e-300\n',
     "fd_step = 1e-300: must be a finite number in [1e-12, 0.1]"),
    # a parameter no metric reads: the optimum depends on the move alone (a derivative of 0 by construction)
    ('study = "sensitivity"\nwrt = ["move.distance", "controller.kp"]\nmetrics = ["optimum.peak_acceleration"]\n',
     "wrt controller.kp: no metric reads it: the metric 'optimum.peak_acceleration' reads only the move.* fields"),
])
def test_a_study_field_without_an_effect_is_refused(tmp_path, capsys, text, needle):
    """The rule of simulate's flags (specs.NEEDS) for study files too."""
    rc, _, err = _main(capsys, "study", str(_write(tmp_path, "n.toml", text)), "--check")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err, err


def test_a_field_read_by_a_monte_carlo_path_or_an_optimum_is_taken(tmp_path):
    """What a study file reads whatever sensor.feedback or move.plan say: the range
    sensor of a Monte Carlo measurement path beside an encoder-fed loop, the caps
    of an optimum output; and a dependency that is itself an axis. A seed where
    the loop draws noise: a noise axis, load noise, a noisy feedback, a Monte Carlo output."""
    for text in ('study = "sweep"\n[at]\n"seeds.first" = 5\n[axes]\n"sensor.noise" = [0.0, 0.01]\n[outputs]\n'
                 'tracking = {}\n',
                 'study = "sweep"\n[at]\n"seeds.first" = 5\n"loop.load_noise" = 0.01\n[axes]\n'
                 '"controller.kp" = [1.0, 5.0]\n[outputs]\ntracking = {}\n',
                 'study = "sweep"\n[at]\n"seeds.root" = 5\n"sensor.feedback" = "ekf"\n[axes]\n'
                 '"controller.kp" = [1.0, 5.0]\n[outputs]\ntracking = {}\n',
                 'study = "sweep"\n[at]\n"seeds.first" = 5\n"seeds.count" = 2\n[axes]\n'
                 '"controller.kp" = [1.0, 5.0]\n[outputs]\nmontecarlo = { paths = ["measurement"] }\n',
                 'study = "sweep"\n[at]\n"sensor.range_std" = 0.1\n"seeds.count" = 2\n[axes]\n'
                 '"controller.kp" = [1.0, 5.0]\n[outputs]\nmontecarlo = { paths = ["measurement"] }\n',
                 'study = "sweep"\n[axes]\n"move.vmax" = [90.0, 100.0]\n[outputs]\noptimum = {}\n',
                 'study = "sweep"\n[axes]\n"plant.mode_freq" = [0.0, 30.0]\n"plant.mode_damping" = [0.01, 0.05]\n'
                 '[outputs]\ntracking = {}\n',
                 'study = "sensitivity"\nwrt = ["move.vmax"]\nmetrics = ["optimum.peak_acceleration"]\n'
                 '[at]\n"move.vmax" = 150.0\n'):
        St.load_study(str(_write(tmp_path, "ok.toml", text)))


def test_the_trapezoid_takes_a_split_and_no_shape(tmp_path):
    """The split is the trapezoid's ramp share too (only its shape has no effect):
    its split axis is valid, a shape refused, in study files and on the command line."""
    ok = _write(tmp_path, "t.toml", 'study = "sweep"\n[at]\n"move.family" = "trapezoid"\n'
                                    '[axes]\n"move.split" = [0.2, 0.3]\n[outputs]\npeaks = {}\n')
    St.load_study(str(ok))
    bad = _write(tmp_path, "b.toml", 'study = "sweep"\n[at]\n"move.family" = "trapezoid"\n"move.shape" = 0.6\n'
                                     '[axes]\n"move.split" = [0.2, 0.3]\n[outputs]\npeaks = {}\n')
    with pytest.raises(ConfigError, match="at.move.shape = 0.6: has no effect on the trapezoid family"):
        St.load_study(str(bad))
    with pytest.raises(ConfigError, match=r"--split = 0.3: has no effect on the cubic family \(the three-stage and "
                                          "trapezoid moves' only"):
        cli._simulate_specs(cli.build_parser().parse_args(["simulate", "--family", "cubic", "--split", "0.3"]))


def _shipped(name, *swaps):
    text = St.find_study(name).read_text()
    for old, new in swaps:
        assert text.count(old) == 1, (name, old)  # the shipped file still reads as this test edits it
        text = text.replace(old, new)
    return text


_SAME_GAINS = (("kp = [50.0, 300.0]", "kp = [50.0, 50.0]"), ("ki = [200.0, 3000.0]", "ki = [200.0, 200.0]"),
               ("kd = [0.2, 1.0]", "kd = [0.2, 0.2]"))


@pytest.mark.parametrize("name, swaps, expected", [
    # a sensitivity table too large for the memory: refused by --check, not killed for memory after the main part
    ("montecarlo", [("seeds = 1000\n", "seeds = 1000000000\n")],
     "sensitivity.seeds = 1,000,000,000 (x 15 multipliers): a table of 15,000,000,000 rows"),
    # one gain set twice: its seeds had been pooled twice in the statistics (n = 16 from 8 seeds)
    ("montecarlo", _SAME_GAINS, "gains.kp, gains.ki, gains.kd: gain set 2 (kp 50, ki 200, kd 0.2) repeats gain set 1"),
    ("paper", _SAME_GAINS, "gains.kp, gains.ki, gains.kd: gain set 2 (kp 50, ki 200, kd 0.2) repeats gain set 1"),
    # multipliers of a q of 0: every row the base
    ("montecarlo", [("q = 0.0736 ", "q = 0.0 ")], "sensitivity.q = [0.01, 0.1, 1.0, 10.0, 100.0]: multipliers of "
                                                   "filter.q = 0 have no effect"),
    # the bounds table's shortest move, outside the envelope: the run had stopped there at its end
    ("search_vs_gradient", [("amax = 200.0", "amax = 1e-300")],
     "mintime.amax = 1e-300: the shortest move of 120 mm within it (2.62906827602479"),
    # a split the run's checks refuse, named as the file names it (the run had named "axes.move.split")
    ("split_sweep", [('precision = "float64"', 'precision = "float32"'),
                     ("split = { start = 0.005, stop = 0.5, num = 10000 }", "split = [1e-12, 0.21, 0.5]")],
     "sweep.split = 1e-12: a ramp of 1e-12 of the duration is rounded away against it (below 3.6e-07, 3 eps of "
     "float32"),
    # seed counts no memory holds, before a seed list is built (a billion had filled the machine's memory)
    ("tuning", [('cases = ["encoder", "ekf", "joint"]', 'cases = ["ekf"]'), ("holdout = 32", "holdout = 1000000000"),
                ("[pareto]\nsplits = [0.1, 0.2, 0.3, 0.4, 0.5]\n", "")],
     "tune.holdout = 1,000,000,000: every seed's loop at once, at least 128 B a seed: needs an estimated"),
    # the Pareto table is the joint case's: it needs splits
    ("tuning", [("[pareto]\nsplits = [0.1, 0.2, 0.3, 0.4, 0.5]\n", "")],
     "pareto.splits is missing: the joint case tunes the gains at each of them too"),
])
def test_a_study_file_its_run_would_refuse_or_misread_is_refused_by_check(tmp_path, capsys, name, swaps, expected):
    """Each of the first seven had passed --check (docs/faults.md 106-111); the last is 115."""
    f = _write(tmp_path, f"{name}.toml", _shipped(name, *swaps))
    rc, _, err = _main(capsys, "study", str(f), "--check")
    assert rc == 2 and expected in err and len(err.strip().splitlines()) == 1, err
    rc, _, err = _main(capsys, "study", str(St.find_study(name)), "--check")  # the shipped file passes
    assert rc == 0, err


def test_a_base_point_field_given_twice_is_refused_and_a_dotted_range_key_is_the_field(tmp_path, capsys):
    """``"controller.kp" = 80`` beside ``controller.kp = 90`` (or an ``[at.controller]`` table) in [at] had run
    at 90 without a word, where [axes] refused the like since case 91; an unquoted dotted key in a sensitivity's [range]
    had been refused as "range.move: not one of wrt"."""
    head = ('study = "sweep"\n[outputs]\ntracking = true\n[axes]\n"controller.ki" = [100.0, 200.0]\n[at]\n'
            '"controller.kp" = 80.0\n')
    for twice in ("controller.kp = 90.0\n", "[at.controller]\nkp = 90.0\n"):
        rc, _, err = _main(capsys, "study", str(_write(tmp_path, "t.toml", head + twice)), "--check")
        assert rc == 2 and "at: 'controller.kp' is given twice" in err, err
    with pytest.raises(ConfigError, match="controller.kp: given twice"):  # and by the specs' own door
        S.make(**{"controller.kp": 80.0, "controller": {"kp": 90.0}})
    both_ways = _write(tmp_path, "t.toml", head + "[at.controller]\nkd = 0.3\n")
    rc, _, err = _main(capsys, "study", str(both_ways), "--check")
    assert rc == 0, err  # two fields of one group, one each way: both kept
    _, cfg, _ = St.load_study(str(_write(tmp_path, "t.toml", head + "[at.controller]\nkd = 0.3\n")))
    assert (cfg["at"]["controller"]["kp"], cfg["at"]["controller"]["kd"]) == (80.0, 0.3)
    sens = ('study = "sensitivity"\nwrt = ["move.distance", "move.duration"]\nmetrics = ["peaks.peak_acceleration"]\n'
            "[range]\nmove.distance = [100.0, 150.0]\n")
    _, cfg, _ = St.load_study(str(_write(tmp_path, "s.toml", sens)))
    assert cfg["range"] == {"move.distance": [100.0, 150.0]}


def test_refusals_quote_the_file_as_written(tmp_path, capsys):
    """The value and the key a refusal names are the file's: a ratio not rounded to 6 digits (1.0000001 had
    read "= 1"), a name twice in one zip group (it had read "in two groups"), a sensitivity's [quick] key
    as quick.KEY, and a tuning file's seeds named where they are set."""
    svg = _shipped("search_vs_gradient", ("vmax_ratios = [1.25]", "vmax_ratios = [1.0000001]"))
    rc, _, err = _main(capsys, "study", str(_write(tmp_path, "v.toml", svg)), "--check")
    assert rc == 2 and "instances.vmax_ratios = 1.0000001: the velocity cap cannot be met" in err, err
    z = ('study = "sweep"\nzip = [["controller.kp", "controller.kp"]]\n[outputs]\ntracking = true\n[axes]\n'
         '"controller.kp" = [1.0, 2.0]\n"controller.ki" = [1.0, 2.0]\n')
    rc, _, err = _main(capsys, "study", str(_write(tmp_path, "z.toml", z)), "--check")
    assert rc == 2 and "zip[0]: 'controller.kp' is twice in this group" in err, err
    q = 'study = "sensitivity"\nwrt = ["move.distance"]\nmetrics = ["peaks.peak_acceleration"]\n[quick]\nchunk = 4\n'
    rc, _, err = _main(capsys, "study", str(_write(tmp_path, "q.toml", q)), "--check")
    assert rc == 2 and "unknown key 'quick.chunk'; valid keys: quick.title" in err, err
    rc, _, err = _main(capsys, "study", "tuning", "--check", "--seeds", "4")
    assert rc == 2 and "study 'tuning' has no seeds.count (its seeds are tune.seeds and tune.holdout)" in err, err


def test_a_tuning_file_without_the_joint_case_needs_no_pareto_table(tmp_path, capsys):
    """pareto.splits had been required of every tuning file, though only the joint case reads it; a [quick]
    table that drops the joint case inherits the file's splits, and is not refused for them."""
    text = _shipped("tuning", ('cases = ["encoder", "ekf", "joint"]', 'cases = ["encoder"]'),
                    ("[pareto]\nsplits = [0.1, 0.2, 0.3, 0.4, 0.5]\n", ""),
                    ('cases = ["encoder", "joint"]', 'cases = ["encoder"]'), ("pareto = { splits = [0.2, 0.4] }\n", ""))
    rc, out, err = _main(capsys, "study", str(_write(tmp_path, "t.toml", text)), "--check")
    assert rc == 0 and "valid 'tuning' study (and its --quick form)" in out, err
    text = _shipped("tuning", ('cases = ["encoder", "joint"]', 'cases = ["encoder", "ekf"]'),
                    ("pareto = { splits = [0.2, 0.4] }\n", ""))
    rc, out, err = _main(capsys, "study", str(_write(tmp_path, "t.toml", text)), "--check")
    assert rc == 0 and "valid 'tuning' study (and its --quick form)" in out, err


def test_a_quick_base_point_replaces_the_files_field_whichever_way_each_writes_it(tmp_path):
    """[quick.at.seeds] count = 8 beside the file's "seeds.count" = 200 (or the reverse) is the quick value, not a
    field given twice (a diff review); and it replaces that field alone (a [quick.at.seeds] table had replaced
    the file's whole seeds group). A dotted [quick.range] key likewise replaces the file's range."""
    head = 'study = "sensitivity"\nwrt = ["move.distance", "controller.kp"]\nmetrics = ["montecarlo.ekf.rms_error"]\n'
    for at, quick in (('[at]\n"seeds.count" = 200\n"seeds.first" = 7\n', "[quick.at.seeds]\ncount = 8\n"),
                      ("[at.seeds]\ncount = 200\nfirst = 7\n", '[quick.at]\n"seeds.count" = 8\n')):
        p = _write(tmp_path, "s.toml", head + at + quick)
        full, small = St.load_study(str(p))[1], St.load_study(str(p), quick=True)[1]
        assert (full["at"]["seeds"]["count"], small["at"]["seeds"]["count"]) == (200, 8), (at, quick)
        assert small["at"]["seeds"]["first"] == 7, (at, quick)
    p = _write(tmp_path, "r.toml", head + '[range]\n"move.distance" = [100.0, 150.0]\n'
                                         "[quick.range]\nmove.distance = [110.0, 130.0]\n")
    assert St.load_study(str(p), quick=True)[1]["range"] == {"move.distance": [110.0, 130.0]}
    assert St.load_study(str(p))[1]["range"] == {"move.distance": [100.0, 150.0]}
