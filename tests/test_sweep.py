"""The sweep runner: chunked = unchunked = a Python loop; one compile per
kernel and chunk shape; infeasible rows flagged without touching the others."""

import math
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from jaxtraj import build as B
from jaxtraj import specs as Sp
from jaxtraj import status
from jaxtraj import sweep as S

# the builder's peaks kernel over a split axis (what the split_sweep study runs)
_BASE = Sp.make()
KERNEL = B.kernel(B.static_of(_BASE)._replace(n_steps=0, noisy=False), B.Outputs(peaks=True))
FIXED = {k: v for k, v in B.values_of(_BASE).items() if k != "move.split"}
ACC, JERK, VEL, STATUS = "peaks.peak_acceleration", "peaks.peak_jerk", "peaks.peak_velocity", "peaks.status"


def _fixed(**over):
    return {**FIXED, **{f"move.{k}": v for k, v in over.items()}}


class split_sweep:  # noqa: N801 - the tests below read as before: split_sweep.kernel over {"split": ...}
    @staticmethod
    def kernel(row, fixed):
        return KERNEL({"move.split": row["split"]}, fixed)


def test_grid_is_cartesian_last_axis_fastest():
    g = S.grid({"a": np.array([1.0, 2.0]), "b": np.array([10.0, 20.0, 30.0])})
    assert g["a"].tolist() == [1, 1, 1, 2, 2, 2]
    assert g["b"].tolist() == [10, 20, 30, 10, 20, 30]
    with pytest.raises(ValueError, match="axes.b: must be a non-empty 1-D array"):
        S.grid({"a": np.array([1.0]), "b": np.array([])})


def test_chunked_equals_unchunked_and_python_loop():
    ws = np.linspace(0.01, 0.5, 53)  # ragged against chunk 8
    a = S.run(split_sweep.kernel, {"split": ws}, FIXED, chunk=8, progress=False)
    b = S.run(split_sweep.kernel, {"split": ws}, FIXED, chunk=1000, progress=False)
    assert a.n_chunks == 7 and a.chunk == 8 and b.n_chunks == 1
    assert len(a.table) == 53
    np.testing.assert_array_equal(a.table.to_numpy(), b.table.to_numpy())
    loop = S.python_loop(split_sweep.kernel, {"split": ws[:9]}, FIXED)
    for col in (VEL, ACC, JERK):
        np.testing.assert_allclose(a.table[col].to_numpy()[:9], loop[col].to_numpy(), rtol=1e-13)
    # and the closed form of the symmetric ramp, 1.5 D / (T^2 w (1 - w))
    np.testing.assert_allclose(a.table[ACC], 1.5 * 120 / (4 * ws * (1 - ws)), rtol=1e-12)


def test_compiles_once_across_chunks_values_and_lengths():
    traces = []

    def kernel(row, fixed):
        traces.append(1)  # runs only while tracing
        return split_sweep.kernel(row, fixed)

    S.run(kernel, {"split": np.linspace(0.01, 0.5, 50)}, FIXED, chunk=16, progress=False)
    S.run(kernel, {"split": np.linspace(0.02, 0.4, 37)}, _fixed(distance=7.0), chunk=16, progress=False)
    S.run(kernel, {"split": np.linspace(0.02, 0.4, 90)}, _fixed(duration=3.5), chunk=16, progress=False)
    assert len(traces) == 1


def test_infeasible_and_nan_rows_are_flagged_and_others_untouched():
    clean = np.array([0.1, 0.2, 0.3, 0.5])
    dirty = np.array([0.1, -0.2, 0.2, math.nan, 0.3, 0.7, 0.5])
    a = S.run(split_sweep.kernel, {"split": clean}, FIXED, chunk=3, progress=False).table
    b = S.run(split_sweep.kernel, {"split": dirty}, FIXED, chunk=3, progress=False).table
    assert b[STATUS].tolist() == [0, 1, 0, 1, 0, 1, 0]
    bad = b[b[STATUS] != status.OK]
    assert bad[ACC].isna().all() and bad[JERK].isna().all()
    good = b[b[STATUS] == status.OK].reset_index(drop=True)
    np.testing.assert_array_equal(good.drop(columns="split").to_numpy(), a.drop(columns="split").to_numpy())


def test_zero_distance_rows_are_zero_and_ratio_undefined():
    t = S.run(split_sweep.kernel, {"split": np.array([0.2, 0.4])}, _fixed(distance=0.0), progress=False).table
    assert (t[ACC] == 0).all() and (t[STATUS] == 0).all()
    # the split_sweep study's ratio to the bang-bang bound is undefined for a zero move
    from jaxtraj.config import Axis
    from jaxtraj.study import split_sweep as study

    cfg = {"precision": "float64", "move": {"duration": 2.0, "distance": 0.0, "shape": 0.5},
           "sweep": {"split": Axis(values=(0.2, 0.4)), "chunk": 8}}
    r = study.peaks_table(cfg, progress=False).table
    assert (r["peak_acceleration"] == 0).all() and r["acceleration_per_bound"].isna().all()


def test_float32_sweep_stays_float32():
    t = S.run(split_sweep.kernel, {"split": np.linspace(0.05, 0.5, 10)}, FIXED, precision="float32",
              progress=False).table
    assert t[ACC].dtype == np.float32 and t["split"].dtype == np.float32
    np.testing.assert_allclose(t[ACC], 1.5 * 120 / (4 * t["split"] * (1 - t["split"])), rtol=2e-6)


def test_bad_arguments():
    with pytest.raises(ValueError, match="chunk = 0: must be an integer >= 1"):
        S.run(split_sweep.kernel, {"split": np.array([0.2])}, FIXED, chunk=0)
    with pytest.raises(ValueError, match="columns must have equal lengths"):
        S.run(split_sweep.kernel, {"split": np.array([0.2]), "x": np.array([1.0, 2.0])}, FIXED)
    with pytest.raises(ValueError, match="precision = 'float16'"):
        S.run(split_sweep.kernel, {"split": np.array([0.2])}, FIXED, precision="float16")


def test_float64_without_x64_is_an_error_not_a_downgrade():
    code = ("import jax; from jaxtraj.sweep import float_dtype\n"
            "try:\n    float_dtype('float64')\nexcept ValueError as e:\n    print('ERR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "ERR precision = 'float64' needs jax_enable_x64" in out.stdout, out.stderr
    assert jnp.zeros(1).dtype == jnp.float64  # in this process x64 is on (conftest)


def test_big_tables_get_parquet_and_markdown_but_no_csv(tmp_path, monkeypatch):
    import pandas as pd

    from jaxtraj import tables

    monkeypatch.setattr(tables, "CSV_MAX_CELLS", 500)
    small = pd.DataFrame({"a": np.arange(10), "b": np.arange(10.0)})
    big = pd.DataFrame({"a": np.arange(260), "b": np.arange(260.0)})
    assert tables.write_table(tmp_path, "small", small) == ["small.csv", "small.parquet", "small.md"]
    assert tables.write_table(tmp_path, "big", big) == ["big.parquet", "big.md"]
    assert not (tmp_path / "big.csv").exists()
    assert "No CSV: 520 cells" in (tmp_path / "big.md").read_text()
    # a table cut short names the files that hold every row: no CSV where none was written
    assert "evenly spaced; big.parquet holds all rows." in (tmp_path / "big.md").read_text()
    assert "CSV and Parquet" not in (tmp_path / "big.md").read_text()
    long = pd.DataFrame({"a": np.arange(250), "b": np.arange(250.0)})  # 500 cells: a CSV, and too long to show
    assert tables.write_table(tmp_path, "long", long) == ["long.csv", "long.parquet", "long.md"]
    assert "evenly spaced; the CSV and Parquet files hold all rows." in (tmp_path / "long.md").read_text()
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "big.parquet"), big)
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "small.csv"), small)


def test_bad_devices():
    def k(row, fixed):
        return {"y": row["x"] * 2}

    import jax

    n = len(jax.local_devices())
    with pytest.raises(ValueError, match=rf"devices = {n + 1}: must be an integer in \[1, {n}\]"):
        S.run(k, {"x": np.arange(4.0)}, devices=n + 1, progress=False)
    with pytest.raises(ValueError, match="devices: at least one device"):
        S.run(k, {"x": np.arange(4.0)}, devices=[], progress=False)


def test_markdown_cells_of_missing_values():
    """NaN, inf and a nullable column's NA each read as what they mean in the
    Markdown tables: NA (a count that does not apply) is "n/a", never pandas'
    ``<NA>``; CSV and Parquet keep the missing value itself."""
    import pandas as pd

    from jaxtraj import tables

    df = pd.DataFrame({"x": [1.5, np.nan, np.inf], "n": pd.array([3, None, 0], dtype="Int64")})
    md = tables.to_markdown(df).splitlines()
    assert md[2:5] == ["| 1.5 | 3 |", "| NaN | n/a |", "| inf | 0 |"], md


def test_a_nullable_float_columns_nan_and_na_are_empty_in_the_csv_as_a_plain_ones(tmp_path):
    """The sensitivity's interval columns are nullable floats: NA where a metric is not a mean over seeds, NaN
    where it has no interval. The CSV had written that NaN as "nan" where every other missing number is an
    empty field (a review); the Markdown keeps the two apart (n/a, NaN) and the Parquet keeps the values."""
    import pandas as pd

    from jaxtraj import tables

    ci = pd.arrays.FloatingArray(np.array([np.nan, 2.0, 0.0]), np.array([False, False, True]))
    df = pd.DataFrame({"x": [np.nan, 1.0, 2.0], "ci": ci})
    tables.write_table(tmp_path, "t", df)
    assert (tmp_path / "t.csv").read_text().splitlines() == ["x,ci", ",", "1.0,2.0", "2.0,"]
    assert tables.to_markdown(df).splitlines()[2:5] == ["| NaN | NaN |", "| 1 | 2 |", "| 2 | n/a |"]
    back = pd.read_parquet(tmp_path / "t.parquet")
    assert back["ci"].iloc[1] == 2.0 and back["ci"].isna().tolist() == [True, False, True]


def test_a_summary_table_is_shown_whole_and_a_raw_one_as_an_excerpt():
    """The Markdown of montecarlo's 144 statistics rows had been cut to 40, leaving out most gain sets' rows (a
    results review): a table of up to ``WHOLE_ROWS`` rows is shown whole, a longer one as ``EXCERPT_ROWS`` evenly
    spaced rows, first and last included; ``jaxtraj show`` reads the same bound."""
    import pandas as pd

    from jaxtraj import show, tables

    assert show.MARKDOWN_ROWS == tables.WHOLE_ROWS == 200 and tables.EXCERPT_ROWS == 40
    summary = tables.to_markdown(pd.DataFrame({"k": np.arange(144)})).splitlines()
    assert summary[2:] == [f"| {k} |" for k in range(144)]  # every row, and no note
    raw = tables.to_markdown(pd.DataFrame({"k": np.arange(201)})).splitlines()
    rows = [int(ln.strip("| ")) for ln in raw[2:] if ln.startswith("|")]
    assert len(rows) == 40 and rows[0] == 0 and rows[-1] == 200 and np.all(np.diff(rows) > 0)
    assert raw[-1] == "Showing 40 of 201 rows, evenly spaced; the CSV and Parquet files hold all rows."
