"""Units in the tables the studies write: every physical column carries its
unit in the Parquet schema (field metadata ``unit``) and in the Markdown
header; a status code has its name beside it; a table whose value column mixes
units names each row's unit.

The committed results/ are regenerated from the code later, so these tests
check fresh ``--quick`` runs of three study kinds that had no units before:
split_sweep (peaks), pid_gains (tracking metrics and gains, status codes) and
paper (its claims, the comparison and the Monte Carlo paired table). The runs
are this test run's, made once and read also by tests/test_cli.py's checks of
the same studies (tests/conftest.py, ``shipped_quick``)."""

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from jaxtraj import cli, status
from jaxtraj.tables import column_units, with_status_names

STUDIES = ("split_sweep", "pid_gains", "paper")

#: physical quantities by column name and their units (docs/conventions.md, written out here rather than
#: taken from the code under test); a column is one when its name is one, or ends in "_NAME" or ".NAME"
PHYSICAL = {
    "rms_error": "mm", "max_error": "mm", "final_error": "mm", "overshoot": "mm", "residual_vibration": "mm",
    "est_rms_position": "mm", "est_rms_velocity": "mm/s", "settling_time": "s", "accel_time": "s",
    "peak_control": "V", "control_effort": "V^2 s", "peak_velocity": "mm/s", "cruise_velocity": "mm/s",
    "peak_acceleration": "mm/s^2", "peak_jerk": "mm/s^3", "phase_margin": "deg", "kp": "V/mm", "ki": "V/(mm s)",
    "kd": "V s/mm", "duration": "s", "distance": "mm", "vmax": "mm/s", "t1": "s", "t2": "s", "p1": "mm",
    "p2": "mm", "range_std": "mm", "azimuth_std": "rad", "q": "(mm/s)^2",
}


def _quantity(column: str):
    for q in sorted(PHYSICAL, key=len, reverse=True):
        if column == q or column.endswith(("_" + q, "." + q)):
            return q
    return None


@pytest.fixture(scope="module")
def runs(shipped_quick):
    """The folder of one ``jaxtraj study NAME --quick`` run of each kind, shared
    with tests/test_cli.py's checks of the same runs (conftest.shipped_quick)."""
    roots = set()
    for name in STUDIES:
        rc, _, _, out = shipped_quick(name)
        assert rc == 0, name
        roots.add(out.parent)
    (root,) = roots
    return root


def _parquets(runs):
    return sorted(f for name in STUDIES for f in (runs / name).glob("*.parquet"))


def _unit(field):
    return (field.metadata or {}).get(b"unit", b"").decode()


def test_every_physical_column_carries_its_unit(runs):
    checked = set()
    for path in _parquets(runs):
        schema = pq.read_schema(path)
        header = (path.with_suffix(".md")).read_text().splitlines()[0]
        for f in schema:
            q = _quantity(f.name)
            if q is None or not (str(f.type).startswith(("double", "float", "int"))):
                continue
            assert _unit(f) == PHYSICAL[q], (path.name, f.name, _unit(f))
            assert f"| {f.name} [{PHYSICAL[q]}] |" in header, (path.name, f.name)
            checked.add((path.parent.name, path.stem, f.name))
    # not vacuous: the columns the kinds are known for were among them
    for want in (("split_sweep", "peaks_vs_split", "peak_acceleration"),
                 ("split_sweep", "peaks_vs_split", "accel_time"), ("split_sweep", "families", "peak_jerk"), ("pid_gains", "gains", "rms_error"),
                 ("pid_gains", "gains", "kp"), ("pid_gains", "gains", "phase_margin"),
                 ("pid_gains", "gains", "control_effort"), ("pid_gains", "robust_gains", "worst_rms_error"),
                 ("pid_gains", "best_gains", "kd"), ("paper", "tracking", "ki")):
        assert want in checked, want


def test_dimensionless_columns_have_no_unit(runs):
    schema = pq.read_schema(runs / "pid_gains" / "gains.parquet")
    for name in ("split", "shape", "inertia_scale", "gain_margin", "spectral_radius", "saturated_share", "status"):
        assert _unit(schema.field(name)) == "", name
    assert "| split | shape |" in (runs / "pid_gains" / "gains.md").read_text().splitlines()[0]


def test_status_codes_have_their_names_beside_them(runs):
    seen = 0
    for path in _parquets(runs):
        df = pd.read_parquet(path)
        cols = list(df.columns)
        for c in cols:
            if (c == "status" or c.endswith(("_status", ".status"))) and df[c].dtype.kind == "i":
                assert cols[cols.index(c) + 1] == f"{c}_name", (path.name, c)
                assert df[f"{c}_name"].tolist() == [status.name(v) for v in df[c]], (path.name, c)
                seen += 1
    assert seen >= 2  # peaks_vs_split and gains
    g = pd.read_parquet(runs / "pid_gains" / "gains.parquet")
    assert {"ok", "unstable"} <= set(g["status_name"])  # the quick grid has both


def test_mixed_value_columns_name_their_unit(runs):
    claims = pd.read_parquet(runs / "paper" / "paper_claims.parquet")
    assert list(claims.columns[:2]) == ["claim", "unit"]
    by_claim = dict(zip(claims["claim"], claims["unit"]))
    assert by_claim["peak acceleration at w = 0.21 (Fig. 4)"] == "mm/s^2"
    assert by_claim["reduction by the optimisation [%]"] == "%"
    assert by_claim["split ratio of the optimum"] == "split"  # as paper_comparison labels a split ratio
    assert (claims.loc[claims["claim"].str.startswith("the Kalman filter"), "unit"] == "%").all()
    assert _unit(pq.read_schema(runs / "paper" / "paper_claims.parquet").field("difference_pct")) == "%"
    assert "| claim | unit | paper | jaxtraj | difference_pct [%] |" in (runs / "paper" / "paper_claims.md").read_text()
    for folder in ("paper", "split_sweep"):
        comp = pd.read_parquet(runs / folder / "paper_comparison.parquet")
        assert comp["unit"].isin(["mm/s^2", "%", "split"]).all(), folder
        # one relative difference for every unit, the figure the verdicts' notes quote: it had been NaN
        # on the % and split rows, whose notes gave +39.99 % and +12.09 %
        both = comp["paper"].notna() & comp["jaxtraj"].notna() & (comp["paper"] != 0)
        if folder == "paper":  # split_sweep's table has no split row
            assert set(comp.loc[both, "unit"]) == {"mm/s^2", "%", "split"}
        rel = 100 * (comp["jaxtraj"] - comp["paper"]) / comp["paper"].abs()
        np.testing.assert_allclose(comp.loc[both, "difference_pct"], rel[both], rtol=1e-12, err_msg=folder)
        assert comp.loc[~both, "difference_pct"].isna().all(), folder
        if "note" in comp:
            for d, note in zip(comp.loc[both, "difference_pct"], comp.loc[both, "note"]):
                assert "reproduced (" not in note or f"({d:+.2f} %" in note, (folder, note)
    track = pd.read_parquet(runs / "paper" / "tracking.parquet")
    assert list(track.columns).index("unit") == list(track.columns).index("metric") + 1
    expect = {"rms_error": "mm", "max_error": "mm", "peak_control": "V", "control_effort": "V^2 s",
              "est_rms_position": "mm"}
    assert dict(zip(track["metric"], track["unit"])) == expect


def test_show_reads_a_fresh_quick_run(runs, capsys):
    for name in STUDIES:
        assert cli.main(["show", str(runs / name)]) == 0
        text = capsys.readouterr().out
        assert "  quick        yes" in text and "  cpu          n/a" not in text  # a new manifest has the cpu
        assert cli.main(["show", str(runs / name), "--json"]) == 0
        d = json.loads(capsys.readouterr().out)
        assert d["quick"] is True and d["cpu"] and d["created_utc"]
    tables = {t["name"]: t for t in d["tables"]}  # the last folder's: paper
    assert tables["tracking"]["units"]["kp"] == "V/mm" and tables["paper_claims"]["units"] == {"difference_pct": "%"}


def test_column_units_resolution():
    df = pd.DataFrame({"kp": [1.0], "x.kp": [1.0], "u.kp": [0.5], "ekf_model_rms_error": [1.0],
                       "worst_max_error": [1.0], "tracking.peak_control": [1.0], "nees_exceed": [0.1],
                       "objective": [1.0], "move.duration": [2.0], "path": ["ekf"], "ok": [True]})
    u = column_units(df, fields={"x.kp": "controller.kp"}, units={"objective": "mm"})
    assert u == {"kp": "V/mm", "x.kp": "V/mm", "u.kp": "", "ekf_model_rms_error": "mm", "worst_max_error": "mm",
                 "tracking.peak_control": "V", "nees_exceed": "", "objective": "mm", "move.duration": "s"}


def test_with_status_names_leaves_its_input_alone():
    df = pd.DataFrame({"ekf_status": np.array([0, 3, 0], np.int32), "status": ["ok", "x", "y"]})
    out = with_status_names(df)
    assert list(out.columns) == ["ekf_status", "ekf_status_name", "status"]  # a string status is a name already
    assert out["ekf_status_name"].tolist() == ["ok", "diverged", "ok"] and list(df.columns) == ["ekf_status", "status"]
    plain = pd.DataFrame({"a": [1]})
    assert with_status_names(plain) is plain


def test_seed_counts_have_no_unit():
    """Counts of seeds beside a metric are numbers, not the metric's unit (the
    unsettled count of a settling time had been given seconds)."""
    from jaxtraj import batch as BT

    for c in ("montecarlo.ekf.settling_time.unsettled", "montecarlo.ekf.flagged", "unsettled_seeds",
              "fd_unsettled_seeds", "low_unsettled_seeds"):
        assert BT.unit_of(c) == "", c
    assert BT.unit_of("montecarlo.ekf.settling_time.mean") == "s"
