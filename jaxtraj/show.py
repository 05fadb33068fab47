"""Reading a results folder back: what ``jaxtraj show`` prints.

A study's folder (``results/NAME/``, or any ``--out``) holds its tables as
CSV, Parquet and Markdown and a ``manifest.json`` that says what ran, when,
where, from which commit and how long it took (:mod:`jaxtraj.study` writes
it). :func:`report` gathers the manifest's essentials and the tables;
:func:`lines` is its text form, :func:`as_json` its JSON form. Nothing here
computes or imports JAX: it reads files.

Choices made here:

* **Any manifest.** A folder written by an older jaxtraj may lack keys that
  newer ones have (``cpu``, ``processes``, ...): a missing or malformed key
  is "n/a" in the text and ``null`` in the JSON, never an error. A manifest
  without a ``tables`` list (an older one) gets the tables found in the folder
  (every stem with a ``.parquet`` or ``.csv`` file).
* **Which tables the overview prints.** Without a table name, a table is
  printed as its Markdown file (units in the header, notes below) when that
  file shows every row; a table whose Markdown is an excerpt (more than 200
  rows: ``Showing K of N rows``, as :func:`jaxtraj.tables.to_markdown` writes
  it) is listed by name with its row count and the command that shows it.
* **One table.** ``show FOLDER TABLE`` prints that table's Markdown file as it
  was written. For a table of up to 200 rows that is every row; for a bigger
  one it is the evenly spaced excerpt, followed by where every row is (the
  Parquet file, and the CSV where there is one). With ``--json`` every row
  comes from the Parquet file (the CSV where there is no Parquet, or where
  it does not read).
* **Damaged files.** A table file present that does not read (a cut
  Parquet, a Markdown without a table) is named as unreadable (``damaged``
  in the JSON) and the table is read from the next file; a figure the
  manifest lists that is not in the folder is named as missing. Nothing is
  shown as read from a file it did not come from.
* **JSON values.** NaN and infinities are ``null`` (JSON has neither), as in
  the other ``--json`` outputs.

Errors are :class:`ShowError` (a ``ValueError``): one line naming the folder
or table, and what is allowed; the CLI prints it and exits with status 2.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import NamedTuple

from jaxtraj.config import did_you_mean

__all__ = ["ShowError", "Table", "report", "lines", "as_json", "read_manifest", "find_tables", "essentials",
           "MARKDOWN_ROWS"]

#: rows a Markdown table shows whole (jaxtraj.tables.WHOLE_ROWS, not imported here: it would import pandas)
MARKDOWN_ROWS = 200
#: the files of a table (jaxtraj.tables.write_table writes them; a big table has no CSV)
EXTENSIONS = (".csv", ".parquet", ".md")
NA = "n/a"
_EXCERPT = re.compile(r"^Showing (\d+) of (\d+) rows\b", re.MULTILINE)


class ShowError(ValueError):
    """A folder or table that cannot be shown; one line, for the CLI's exit status 2."""


class Table(NamedTuple):
    """One table of a results folder.

    Attributes:
      name: the file stem (``paper_claims``).
      files: its files in the folder, as the manifest lists them.
      rows: its number of rows (from the Parquet footer or the CSV, else the
        Markdown's note), None when unknown.
      shown: the rows its Markdown file shows (``rows`` unless an excerpt), None
        without a Markdown file (or one that holds no table).
      damaged: its files that are present but cannot be read (a cut or
        garbled Parquet, CSV or Markdown file).
    """

    name: str
    files: tuple
    rows: int | None
    shown: int | None
    damaged: tuple = ()

    @property
    def excerpt(self) -> bool:
        """Whether the Markdown shows only some rows (or there is none and the table is long)."""
        if self.shown is not None:
            return self.rows is not None and self.shown < self.rows
        return self.rows is None or self.rows > MARKDOWN_ROWS


def _folder(folder) -> Path:
    if str(folder) == "":  # Path("") is the working folder: the error had named '.', which was never typed
        raise ShowError("FOLDER = '': empty; must be a study's results folder (e.g. results/paper)")
    p = Path(folder)
    if not p.exists():
        raise ShowError(f"FOLDER = {str(folder)!r}: no such folder; must be a study's results folder "
                        "(e.g. results/paper)")
    if not p.is_dir():
        raise ShowError(f"FOLDER = {str(folder)!r}: not a folder; must be a study's results folder "
                        "(e.g. results/paper)")
    return p


def read_manifest(folder) -> dict:
    """The manifest of a results folder, as a dict; :class:`ShowError` when
    the folder or its ``manifest.json`` is missing or unreadable."""
    p = _folder(folder)
    path = p / "manifest.json"
    if not path.is_file():
        md = sorted(f.name for f in p.glob("*.md"))
        hint = (f"; it has Markdown files ({', '.join(md[:6])}{', ...' if len(md) > 6 else ''}): read them directly"
                if md else "")
        raise ShowError(f"FOLDER = {str(folder)!r}: no manifest.json; must be a folder that `jaxtraj study` "
                        f"wrote{hint}")
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ShowError(f"{path}: unreadable manifest: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None
    except UnicodeDecodeError:
        raise ShowError(f"{path}: unreadable manifest: not UTF-8 text") from None
    except OSError as exc:
        raise ShowError(f"{path}: unreadable manifest: {exc.strerror or exc}") from None
    if not isinstance(m, dict):
        raise ShowError(f"{path}: unreadable manifest: a JSON {type(m).__name__}, not an object")
    return m


def _count_rows(folder: Path, stem: str, present: tuple) -> tuple[int | None, tuple]:
    """``(rows, damaged)``: the row count from the Parquet footer (no rows
    read), else the CSV, and the data files present that did not read. A
    damaged Parquet falls back to the CSV; None where neither reads."""
    damaged = []
    if f"{stem}.parquet" in present:
        try:
            import pyarrow.parquet as pq

            return int(pq.read_metadata(folder / f"{stem}.parquet").num_rows), ()
        except Exception:  # a damaged file: the CSV may still count the rows, and the folder is still shown
            damaged.append(f"{stem}.parquet")
    if f"{stem}.csv" in present:
        try:
            import pandas as pd

            return int(len(pd.read_csv(folder / f"{stem}.csv"))), tuple(damaged)
        except Exception:
            damaged.append(f"{stem}.csv")
    return None, tuple(damaged)


def _md_rows(md: str) -> tuple[int, int] | None:
    """(rows shown, rows in the table) by a Markdown table's own note or its
    lines; None where the text holds no table (a garbled file)."""
    m = _EXCERPT.search(md)
    if m:
        return int(m.group(1)), int(m.group(2))
    body = [ln for ln in md.splitlines() if ln.startswith("|")]
    if len(body) < 2:  # no header and rule: not a table jaxtraj wrote
        return None
    n = len(body) - 2
    return n, n


def find_tables(folder, manifest: dict) -> tuple[list[Table], bool]:
    """The folder's tables in the manifest's order, and whether the manifest
    listed them (False: found in the folder, an older manifest)."""
    p = Path(folder)
    listed = manifest.get("tables")
    stems: dict[str, list] = {}
    from_manifest = isinstance(listed, list)
    if from_manifest:
        for f in listed:
            if isinstance(f, str) and Path(f).suffix in EXTENSIONS and Path(f).name == f:
                stems.setdefault(Path(f).stem, []).append(f)
    else:
        for f in sorted(p.iterdir()):
            if f.suffix in (".parquet", ".csv") and f.is_file() and not f.name.startswith("."):
                stems.setdefault(f.stem, [])
        for stem, fs in stems.items():
            fs.extend(f"{stem}{e}" for e in EXTENSIONS if (p / f"{stem}{e}").is_file())
    out = []
    for stem, fs in stems.items():
        present = tuple(f for f in fs if (p / f).is_file())
        rows, damaged = _count_rows(p, stem, present)
        shown = None
        if f"{stem}.md" in present:
            try:
                got = _md_rows((p / f"{stem}.md").read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError):
                got = None
            if got is None:
                damaged += (f"{stem}.md",)
            else:
                shown, total = got
                # the raw run tables of the big studies are not committed (results/README.md): their
                # Markdown still says how many rows they have
                rows = total if rows is None else rows
        out.append(Table(stem, tuple(fs), rows, shown, damaged))
    return out, from_manifest


def _table_named(tables: list[Table], name: str, folder) -> Table:
    stem = Path(name).name
    for ext in EXTENSIONS:
        if stem.endswith(ext):
            stem = stem[: -len(ext)]
            break
    for t in tables:
        if t.name == stem:
            return t
    names = [t.name for t in tables]
    hint = did_you_mean(stem, names)
    allowed = f"must be one of {', '.join(names)}" if names else "the folder has no tables"
    raise ShowError(f"TABLE = {name!r}{hint}: no such table in {folder}; {allowed}")


def essentials(manifest: dict, folder) -> dict:
    """What ran, when, where, from which commit and how long: the manifest's
    keys that ``show`` prints, None where the manifest lacks one."""
    m = manifest
    timings, git, figures, precision = m.get("timings_s"), m.get("git"), m.get("figures"), m.get("precision")
    return {
        "folder": str(folder),
        "study": m.get("study"),
        "title": m.get("title"),
        "source": m.get("source"),
        "quick": m.get("quick"),
        "config_hash": m.get("config_hash"),
        "created_utc": m.get("created_utc"),
        "backend": m.get("backend"),
        "devices": m.get("devices"),
        "cpu": m.get("cpu"),
        "cpu_count": m.get("cpu_count"),
        # {requested, jax_enable_x64} in a study's manifest; any other value is shown as it is
        "precision": precision.get("requested") if isinstance(precision, dict) else precision,
        "git": {"commit": git.get("commit"), "dirty": git.get("dirty")} if isinstance(git, dict)
        else {"commit": None, "dirty": None},
        "timings_s": timings if isinstance(timings, dict) else None,
        "figures": figures if isinstance(figures, list) else None,
    }


def _text(v) -> str:
    if v is None:
        return NA
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_text(x) for x in v) if v else "none"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_text(x)}" for k, x in v.items()) if v else "none"
    return str(v)


def _rows_text(t: Table) -> str:
    return f"{t.rows} row{'s' if t.rows != 1 else ''}" if t.rows is not None else "rows n/a"


def report(folder, table: str | None = None) -> dict:
    """The folder's manifest essentials and its tables (all of them, or the one named).

    Returns a dict: ``essentials`` (:func:`essentials`), ``tables`` (a list of
    :class:`Table`), ``listed`` (whether the manifest listed them), ``table``
    (the named one, or None) and ``folder`` (a Path).
    """
    p = _folder(folder)
    manifest = read_manifest(folder)
    tables, listed = find_tables(p, manifest)
    chosen = _table_named(tables, table, folder) if table is not None else None
    if chosen is not None and not any((p / f).is_file() for f in chosen.files):
        raise ShowError(f"TABLE = {table!r}: the manifest lists it but its files ({', '.join(chosen.files)}) are "
                        f"missing from {folder}")
    return {"folder": p, "essentials": essentials(manifest, folder), "tables": tables, "listed": listed,
            "table": chosen}


def _markdown(p: Path, t: Table) -> str:
    """The table's Markdown as written; rendered from its data where the
    file is missing or holds no table, with a note naming the file read."""
    md = p / f"{t.name}.md"
    if md.is_file() and md.name not in t.damaged:
        try:
            return md.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ShowError(f"{md}: unreadable Markdown: {getattr(exc, 'strerror', None) or exc}") from None
    from jaxtraj.tables import to_markdown

    df, units, source = _frame(p, t, with_source=True)
    df = df.rename(columns={c: f"{c} [{u}]" for c, u in units.items()})
    why = f"{t.name}.md holds no table" if md.is_file() else f"no {t.name}.md"
    return to_markdown(df, whole_rows=MARKDOWN_ROWS,
                       notes=[f"(rendered from {source}{'' if source.endswith('.parquet') else ', without units'}: "
                              f"{why})"])


def _frame(p: Path, t: Table, with_source: bool = False):
    """Every row of the table (Parquet, else CSV: a damaged Parquet falls back
    to the CSV) and its columns' units (from the Parquet schema); with
    ``with_source``, the name of the file read too."""
    import pandas as pd

    pq_path, csv_path = p / f"{t.name}.parquet", p / f"{t.name}.csv"
    first = None
    for path in (pq_path, csv_path):
        if not path.is_file():
            continue
        try:
            if path is pq_path:
                import pyarrow.parquet as pq

                table = pq.read_table(pq_path)
                units = {f.name: f.metadata[b"unit"].decode() for f in table.schema
                         if f.metadata and b"unit" in f.metadata}
                got = table.to_pandas(), units
            else:
                got = pd.read_csv(csv_path), {}
            return (*got, path.name) if with_source else got
        except Exception as exc:  # a damaged file: the next one, else one line naming the first
            first = first or (path, exc)
    if first is not None:
        bad, exc = first
        raise ShowError(f"{bad}: unreadable table: {type(exc).__name__}: {' '.join(str(exc).split())[:300]}")
    raise ShowError(f"TABLE = {t.name!r}: no {t.name}.parquet or {t.name}.csv in {p} to read its rows from (not "
                    "committed, or removed: running the study again writes it); without --json, show prints the "
                    "rows its Markdown has")


def _command(*argv) -> str:
    import shlex

    return "jaxtraj show " + " ".join(shlex.quote(a) for a in argv)


def _figures_missing(p: Path, figures) -> list[str]:
    """The figures the manifest lists that are not in the folder ``p``."""
    return [f for f in figures or () if isinstance(f, str) and not (p / Path(f).name).is_file()]


def _where(p: Path, t: Table) -> str:
    full = [f for f in (f"{t.name}.parquet", f"{t.name}.csv") if (p / f).is_file() and f not in t.damaged]
    if full:
        return "is in " + " and ".join(str(p / f) for f in full)
    return (f"would be in {p / t.name}.parquet, which is not in the folder (not committed, or removed): "
            "running the study again writes it")


def lines(rep: dict) -> list[str]:
    """The text of a :func:`report`: the essentials, then the tables."""
    e, p = rep["essentials"], rep["folder"]
    out = [f"{e['folder']}"]
    keys = [("study", e["study"]), ("title", e["title"]), ("source", e["source"]), ("quick", e["quick"]),
            ("config_hash", e["config_hash"]), ("created_utc", e["created_utc"]), ("backend", e["backend"]),
            ("devices", e["devices"]), ("cpu", e["cpu"]), ("cpu_count", e["cpu_count"]),
            ("precision", e["precision"]), ("git.commit", e["git"]["commit"]), ("git.dirty", e["git"]["dirty"]),
            ("timings_s", e["timings_s"])]
    out += [f"  {k:12s} {_text(v)}" for k, v in keys]
    tables = rep["tables"]

    def listed(t):
        bad = f"; {', '.join(t.damaged)} unreadable" if t.damaged else ""
        return f"{t.name} ({_rows_text(t)}{bad})"

    listing = ", ".join(listed(t) for t in tables) or "none"
    out.append(f"  {'tables':12s} {listing}" + ("" if rep["listed"] else " (found in the folder: the manifest "
                                                                         "lists none)"))
    figures = e["figures"]
    gone = _figures_missing(p, figures)
    out.append(f"  {'figures':12s} {_text(figures)}" + (f" (missing from the folder: {', '.join(gone)})"
                                                        if gone else ""))
    t = rep["table"]
    if t is not None:
        out += ["", f"## {t.name} ({_rows_text(t)})", ""]
        out += _markdown(p, t).rstrip("\n").splitlines()
        if t.excerpt:
            out += ["", f"Every row ({_rows_text(t)}) {_where(p, t)}."]
        return out
    for t in tables:
        if not any((p / f).is_file() for f in t.files):
            out += ["", f"## {t.name}: listed in manifest.json, but its files are missing"]
            continue
        if t.excerpt:
            shown = (f"its Markdown shows {t.shown} of them" if t.shown is not None else
                     "its Markdown holds no table" if f"{t.name}.md" in t.damaged else "no Markdown")
            out += ["", f"## {t.name} ({_rows_text(t)}; not printed, {shown}): {_command(e['folder'], t.name)}"]
            continue
        out += ["", f"## {t.name} ({_rows_text(t)})", ""]
        out += _markdown(p, t).rstrip("\n").splitlines()
    return out


def _plain(v):
    """A JSON value: NaN and infinities as None, NumPy scalars as Python ones."""
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, int):
        return v
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    item = getattr(v, "item", None)  # NumPy scalars
    if callable(item):
        try:
            return _plain(item())
        except (TypeError, ValueError):
            pass
    iso = getattr(v, "isoformat", None)  # timestamps
    if callable(iso):
        return iso()
    try:
        import pandas as pd

        if pd.isna(v):
            return None
    except (TypeError, ValueError):
        pass
    return str(v)


def _notes(md: str) -> list[str]:
    """The paragraphs after the Markdown table: its notes."""
    body = md.splitlines()
    i = max((k for k, ln in enumerate(body) if ln.startswith("|")), default=-1) + 1
    return [" ".join(par.split()) for par in "\n".join(body[i:]).split("\n\n") if par.strip()]


def _table_json(p: Path, t: Table, full: bool) -> dict:
    absent = [f for f in t.files if not (p / f).is_file()]  # e.g. a raw table's Parquet, left out of git
    d = {"name": t.name, "files": list(t.files), "rows": t.rows, "shown": full,
         "missing": len(absent) == len(t.files), "absent": absent, "damaged": list(t.damaged)}
    md = p / f"{t.name}.md"
    try:
        d["notes"] = _notes(md.read_text(encoding="utf-8")) if md.is_file() and md.name not in t.damaged else []
    except (OSError, UnicodeDecodeError):
        d["notes"] = []
    if not full:
        d.update(columns=None, units=None, records=None, show=_command(str(p), t.name, "--json"))
        return d
    df, units = _frame(p, t)
    d.update(columns=[str(c) for c in df.columns], units=units,
             records=[{str(k): _plain(v) for k, v in r.items()} for r in df.to_dict("records")])
    return d


def as_json(rep: dict) -> dict:
    """The JSON form of a :func:`report`: the essentials, and the tables with
    their rows as records (only the named one, with every row; without a name,
    those the text prints, the others with ``records`` null)."""
    p = rep["folder"]
    figures = rep["essentials"]["figures"]
    out = {**_plain(rep["essentials"]), "tables_listed": rep["listed"],
           "figures_missing": _figures_missing(p, figures)}
    if rep["table"] is not None:
        out["tables"] = [_table_json(p, rep["table"], True)]
        return out
    out["tables"] = [_table_json(p, t, not t.excerpt and any((p / f).is_file() for f in t.files))
                     for t in rep["tables"]]
    return out
