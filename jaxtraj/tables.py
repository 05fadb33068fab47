"""Tables of a study: CSV, Parquet and Markdown, written atomically.

Every file is written to a temporary name in the same folder and renamed into
place, so that a crash never leaves a truncated Parquet file ("magic bytes not
found") or half a CSV behind. Markdown is for reading in a report: a table of
up to :data:`WHOLE_ROWS` rows (every summary table of the shipped studies) is
shown whole; a longer one (a raw per-run table) as :data:`EXCERPT_ROWS`
evenly spaced rows with a note saying so. The CSV and Parquet files always
hold every row. Tables above :data:`CSV_MAX_CELLS` cells (the
raw run tables of the big studies) get no CSV, which says so in its Markdown.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from jaxtraj.parts import named

__all__ = ["write_table", "to_markdown", "column_units", "with_metric_units", "with_status_names", "atomic_write_bytes",
           "atomic_write_text", "umask"]


def umask() -> int:
    """The process umask (read without changing it for long)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, an ``fsync`` and a rename (a power cut after the
    rename leaves the whole file, never an empty one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file private; results are ordinary files
        os.chmod(tmp, 0o666 & ~umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):  # a failed write names no file: name the table's
            raise named(exc, path) from None
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _cell(x, digits: int) -> str:
    if x is pd.NA:  # a nullable column's "does not apply" (e.g. the seeds left out of a non-Monte Carlo metric)
        return "n/a"
    if isinstance(x, (float, np.floating)):
        if math.isnan(x):
            return "NaN"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return f"{x:.{digits}g}"
    return str(x).replace("|", "\\|")


#: a table of up to this many rows is shown whole in its Markdown: a summary table (montecarlo's 144 statistics
#: rows, search_vs_gradient's 108 moves) cut to an excerpt could leave out the very row a reader looks for
WHOLE_ROWS = 200
#: the rows of a longer table's excerpt (a raw per-run table: thousands of rows), evenly spaced
EXCERPT_ROWS = 40


def to_markdown(df: pd.DataFrame, whole_rows: int = WHOLE_ROWS, digits: int = 6, notes: list[str] | None = None,
                held_by: str = "the CSV and Parquet files hold") -> str:
    """A GitHub-flavoured Markdown table of ``df``, followed by ``notes``:
    every row when it has up to ``whole_rows``, else :data:`EXCERPT_ROWS`
    evenly spaced rows (first and last included) and a note that says so;
    ``held_by`` names the files that hold every row, for a table cut short."""
    n = len(df)
    if n > whole_rows:
        idx = np.unique(np.linspace(0, n - 1, min(EXCERPT_ROWS, whole_rows)).round().astype(int))
        shown = df.iloc[idx]
    else:
        shown = df
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, row in shown.iterrows():
        lines.append("| " + " | ".join(_cell(v, digits) for v in row.tolist()) + " |")
    if n > whole_rows:
        lines.append("")
        lines.append(f"Showing {len(shown)} of {n} rows, evenly spaced; {held_by} all rows.")
    if n == 0:
        lines.append("")
        lines.append("(no rows)")
    for note in notes or []:
        lines.append("")
        lines.append(note)
    return "\n".join(lines) + "\n"


#: tables with more cells than this are written as Parquet and Markdown only: as
#: CSV the raw run tables of the Monte Carlo study would be ~30 MB of text
CSV_MAX_CELLS = 1_000_000


def _parquet(df: pd.DataFrame, units: dict) -> bytes:
    """Parquet bytes with each column's unit in its field metadata (``unit``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    fields = [f.with_metadata({**(f.metadata or {}), b"unit": units[f.name].encode()}) if f.name in units else f
              for f in table.schema]
    table = table.cast(pa.schema(fields, metadata=table.schema.metadata))
    buf = pa.BufferOutputStream()
    pq.write_table(table, buf)
    return buf.getvalue().to_pybytes()


def write_table(folder: Path, name: str, df: pd.DataFrame, notes: list[str] | None = None,
                units: dict | None = None) -> list[str]:
    """Write ``df`` as ``name.csv`` (up to :data:`CSV_MAX_CELLS` cells),
    ``name.parquet`` and ``name.md`` in ``folder``; return the file names
    written. ``units`` (column -> unit) go into the Parquet schema's field
    metadata and the Markdown header (``rms_error [mm]``)."""
    folder = Path(folder)
    units = {c: u for c, u in (units or {}).items() if u and c in df.columns}
    files = []
    notes = list(notes or [])
    if df.size <= CSV_MAX_CELLS:
        # a nullable float column's NaN (not NA) writes as "nan" where a plain one's is an empty field: as plain
        # floats both are empty, as every other missing number in the CSV
        plain = df.astype({c: "float64" for c in df.columns if isinstance(df[c].dtype, pd.Float64Dtype)})
        atomic_write_text(folder / f"{name}.csv", plain.to_csv(index=False))
        files.append(f"{name}.csv")
    else:
        notes.append(f"No CSV: {df.size:,} cells (more than {CSV_MAX_CELLS:,}); read {name}.parquet "
                     f"(pandas.read_parquet).")
    atomic_write_bytes(folder / f"{name}.parquet", _parquet(df, units) if units else df.to_parquet(index=False))
    shown = df.rename(columns={c: f"{c} [{u}]" for c, u in units.items()})
    # a table too large for CSV is held whole by its Parquet file alone (its note had named a CSV too)
    held_by = "the CSV and Parquet files hold" if f"{name}.csv" in files else f"{name}.parquet holds"
    atomic_write_text(folder / f"{name}.md", to_markdown(shown, notes=notes, held_by=held_by))
    return files + [f"{name}.parquet", f"{name}.md"]


def column_units(df: pd.DataFrame, fields: dict | None = None, units: dict | None = None) -> dict:
    """The unit of each numeric column of ``df``, for :func:`write_table`.

    A column's unit is, in this order: ``units[column]`` (given; ``""`` for
    none); the unit declared by the spec field it holds (``fields`` maps a
    column to a spec field's dotted or short name, ``kp`` for
    ``controller.kp``; a column named like a float field needs no entry);
    the unit of the metric it is named after (:data:`jaxtraj.batch.UNITS`,
    ``tracking.rms_error``, ``ekf_rms_error``, ``worst_max_error``); else
    none. The spec fields declare their units once (``jaxtraj/specs.py``),
    so a study's table reuses them rather than restating them.
    """
    # imported here: the metrics' units live in the batch layer (which imports JAX), above this module
    from jaxtraj import batch as BT
    from jaxtraj import specs as S

    fields, units = dict(fields or {}), dict(units or {})
    short = _short_fields(S)
    metrics = sorted(BT.UNITS, key=len, reverse=True)  # the longest name first: nees_exceed before nees
    out = {}
    for c in df.columns:
        if c in units:
            out[c] = units[c]
            continue
        if not (pd.api.types.is_numeric_dtype(df[c]) and not pd.api.types.is_bool_dtype(df[c])):
            continue
        f = fields.get(c, c)
        f = short.get(f, f)
        if f in S.FIELDS:
            out[c] = S.FIELDS[f].unit
            continue
        u = BT.unit_of(c)
        if not u:
            # a metric behind a path or a qualifier: ekf_model_rms_error, nominal_rms_error
            u = next((BT.UNITS[m] for m in metrics if c.endswith("_" + m)), "")
        out[c] = u
    return out


def _short_fields(S) -> dict:
    """Short name -> dotted name of the float spec fields whose last part is unique (``kp``, ``split``, ``q``)."""
    last: dict = {}
    for k, f in S.FIELDS.items():
        if f.kind == "float":
            last.setdefault(k.rsplit(".", 1)[-1], []).append(k)
    return {n: ks[0] for n, ks in last.items() if len(ks) == 1}


def with_metric_units(long: pd.DataFrame) -> pd.DataFrame:
    """A long table (one row per metric) with each row's unit in a ``unit``
    column beside its ``metric`` (:data:`jaxtraj.batch.UNITS`): its value
    columns hold a different metric, so a different unit, from row to row.
    A table without a ``metric`` column (no rows) is returned as it is."""
    from jaxtraj import batch as BT

    if "metric" not in long.columns:
        return long
    long = long.copy()
    long.insert(long.columns.get_loc("metric") + 1, "unit", long["metric"].map(BT.unit_of))
    return long


def with_status_names(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with a ``<column>_name`` column beside each integer status column
    (``status``, ``ekf_status``, ``optimum.status``): the code's name from
    :mod:`jaxtraj.status` (``ok``, ``diverged``, ...), so that a table reads
    without the code list. ``df`` itself is left as it is."""
    from jaxtraj import status as _status

    cols = [c for c in df.columns if (c == "status" or c.endswith(("_status", ".status")))
            and pd.api.types.is_integer_dtype(df[c]) and f"{c}_name" not in df.columns]
    if not cols:
        return df
    df = df.copy(deep=False)  # the data shared, not copied: a sweep's rows table may fill the memory budget
    for c in cols:
        # by the distinct codes: a sweep's rows table may have millions of rows and a handful of codes
        codes, at = np.unique(df[c].to_numpy(), return_inverse=True)
        names = np.array([_status.name(v) for v in codes], dtype=object)
        df.insert(df.columns.get_loc(c) + 1, f"{c}_name", names[at.reshape(-1)])
    return df
