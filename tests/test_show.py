"""``jaxtraj show``: a results folder's manifest essentials and tables, from
the committed results (read only), a synthetic folder and an older manifest;
every error one line with exit status 2."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxtraj import cli
from jaxtraj.tables import write_table

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "results" / "paper"
COMMITTED = sorted(d for d in (ROOT / "results").iterdir() if (d / "manifest.json").is_file())


def _main(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _snapshot(folder: Path) -> dict:
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.iterdir()}


@pytest.fixture
def mine(tmp_path):
    """A folder an older jaxtraj could have written: a manifest with few keys, a
    short table with units and a NaN, and a long one (its Markdown an excerpt)."""
    d = tmp_path / "mine"
    small = pd.DataFrame({"kp": [50.0, 300.0], "rms_error": [0.2, np.nan], "verdict": ["holds", "fails"]})
    big = pd.DataFrame({"seed": np.arange(300), "rms_error": np.linspace(0.1, 0.2, 300)})
    files = write_table(d, "small", small, notes=["A note."], units={"kp": "V/mm", "rms_error": "mm"})
    files += write_table(d, "big", big, units={"rms_error": "mm"})
    (d / "manifest.json").write_text(json.dumps({"study": "mine", "title": "an old folder", "tables": files}))
    return d


def test_committed_paper_folder(capsys):
    before = _snapshot(PAPER)
    rc, out, err = _main(capsys, "show", PAPER)
    assert rc == 0 and err == ""
    lines = out.splitlines()
    assert lines[0] == str(PAPER)
    for key in ("study", "title", "source", "quick", "config_hash", "created_utc", "backend", "devices", "cpu",
                "git.commit", "git.dirty", "timings_s", "tables", "figures"):
        assert any(ln.split()[:1] == [key] for ln in lines[1:20]), key
    man = json.loads((PAPER / "manifest.json").read_text())
    assert f"  study        {man['study']}" in lines and f"  config_hash  {man['config_hash']}" in lines
    # every summary table's Markdown, as written
    for name in ("paper_comparison", "paper_claims", "tracking"):
        assert (PAPER / f"{name}.md").read_text().splitlines()[0] in lines, name
    assert _snapshot(PAPER) == before  # read only


@pytest.mark.parametrize("name", ["paper_claims", "paper_claims.md", "paper_claims.parquet", "paper_claims.csv"])
def test_one_table_with_or_without_extension(capsys, name):
    rc, out, _ = _main(capsys, "show", PAPER, name)
    assert rc == 0
    md = (PAPER / "paper_claims.md").read_text().rstrip("\n")
    assert md in out and "## paper_comparison" not in out and "## tracking" not in out
    assert "Every row" not in out  # 9 rows: the Markdown holds them all


def test_json_of_the_paper_folder(capsys):
    rc, out, _ = _main(capsys, "show", PAPER, "--json")
    d = json.loads(out)
    assert rc == 0 and d["study"] == "paper" and d["git"]["commit"] and "total" in d["timings_s"]
    claims = {t["name"]: t for t in d["tables"]}["paper_claims"]
    ref = pd.read_parquet(PAPER / "paper_claims.parquet")
    assert claims["rows"] == len(ref) == len(claims["records"]) and claims["columns"] == list(ref.columns)
    assert claims["records"][0]["paper"] == ref["paper"][0]
    assert all(r["paper"] is None for r in claims["records"] if "Kalman" in r["claim"])  # NaN -> null
    rc, out, _ = _main(capsys, "show", PAPER, "paper_claims", "--json")
    one = json.loads(out)
    assert [t["name"] for t in one["tables"]] == ["paper_claims"] and one["tables"][0]["records"] == claims["records"]


@pytest.mark.parametrize("folder", COMMITTED, ids=[d.name for d in COMMITTED])
def test_every_committed_folder(capsys, folder):
    rc, out, err = _main(capsys, "show", folder)
    assert rc == 0 and err == "" and out.startswith(str(folder))
    rc, out, _ = _main(capsys, "show", folder, "--json")
    d = json.loads(out)
    assert rc == 0 and [t["name"] for t in d["tables"]]
    for t in d["tables"]:  # a table is printed whole, or named with the command that shows it
        whole = t["records"] is not None and len(t["records"]) == t["rows"]
        assert whole or t["show"].endswith(f"{t['name']} --json"), t["name"]


def test_older_manifest_prints_na(capsys, mine):
    rc, out, _ = _main(capsys, "show", mine)
    assert rc == 0
    lines = out.splitlines()
    for key in ("source", "config_hash", "created_utc", "backend", "devices", "cpu", "git.commit", "git.dirty",
                "timings_s"):
        assert f"  {key:12s} n/a" in lines, key
    assert "  study        mine" in lines and "  quick        n/a" in lines
    # the short table in full, with its units and notes; the long one named, with its command
    assert "| kp [V/mm] | rms_error [mm] | verdict |" in lines and "A note." in lines
    assert f"## big (300 rows; not printed, its Markdown shows 40 of them): jaxtraj show {mine} big" in lines
    rc, out, _ = _main(capsys, "show", mine, "--json")
    d = json.loads(out)
    assert d["source"] is None and d["git"] == {"commit": None, "dirty": None} and d["timings_s"] is None
    small, big = ({t["name"]: t for t in d["tables"]}[k] for k in ("small", "big"))
    assert small["units"] == {"kp": "V/mm", "rms_error": "mm"} and small["notes"] == ["A note."]
    assert small["records"] == [{"kp": 50.0, "rms_error": 0.2, "verdict": "holds"},
                                {"kp": 300.0, "rms_error": None, "verdict": "fails"}]
    assert big["records"] is None and big["rows"] == 300


def test_a_long_table_by_name(capsys, mine):
    rc, out, _ = _main(capsys, "show", mine, "big")
    assert rc == 0
    assert "Showing 40 of 300 rows" in out and f"Every row (300 rows) is in {mine / 'big.parquet'}" in out
    rc, out, _ = _main(capsys, "show", mine, "big.md", "--json")
    t = json.loads(out)["tables"][0]
    assert rc == 0 and len(t["records"]) == 300 and t["records"][-1] == {"seed": 299, "rms_error": 0.2}


def test_a_long_table_whose_data_files_are_not_there(capsys, mine):
    # as in a fresh clone: the raw run tables' Parquet files are not committed (results/README.md)
    (mine / "big.parquet").unlink()
    (mine / "big.csv").unlink()
    rc, out, _ = _main(capsys, "show", mine)
    assert rc == 0 and "## big (300 rows; not printed, its Markdown shows 40 of them)" in out
    rc, out, _ = _main(capsys, "show", mine, "big")
    assert rc == 0 and "Showing 40 of 300 rows" in out
    assert f"Every row (300 rows) would be in {mine / 'big.parquet'}, which is not in the folder" in out
    rc, _, err = _main(capsys, "show", mine, "big", "--json")
    assert rc == 2 and "TABLE = 'big': no big.parquet or big.csv in" in err and len(err.strip().splitlines()) == 1
    # the folder's summary says which of its files are gone ("missing" only when all are)
    rc, out, _ = _main(capsys, "show", mine, "--json")
    big = {t["name"]: t for t in json.loads(out)["tables"]}["big"]
    assert rc == 0 and big["missing"] is False and sorted(big["absent"]) == ["big.csv", "big.parquet"], big


def test_manifest_without_a_table_list(capsys, mine):
    (mine / "manifest.json").write_text(json.dumps({"study": "older"}))
    rc, out, _ = _main(capsys, "show", mine)
    assert rc == 0 and "big (300 rows), small (2 rows) (found in the folder: the manifest lists none)" in out
    assert "| kp [V/mm] | rms_error [mm] | verdict |" in out


def test_show_needs_no_compile_cache(capsys, monkeypatch):
    from jaxtraj import compile_cache

    def boom(*a, **k):
        raise AssertionError("show enabled the compilation cache")

    monkeypatch.setattr(compile_cache, "enable", boom)
    assert _main(capsys, "show", PAPER, "paper_claims")[0] == 0


def _bad(tmp_path, mine):
    (tmp_path / "empty").mkdir()
    (tmp_path / "a_file").write_text("x")
    for name, text in (("broken", "{not json"), ("listed", "[1, 2]")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "manifest.json").write_text(text)
    gone = tmp_path / "gone"
    gone.mkdir()
    (gone / "manifest.json").write_text(json.dumps({"study": "x", "tables": ["lost.csv", "lost.parquet"]}))
    return [
        ([tmp_path / "nope"], "no such folder"),
        ([""], "FOLDER = '': empty; must be a study's results folder"),  # it had been named '.'
        ([tmp_path / "a_file"], "not a folder"),
        ([tmp_path / "empty"], "no manifest.json; must be a folder that `jaxtraj study` wrote"),
        ([ROOT / "results" / "bench"], "no manifest.json"),
        ([tmp_path / "broken"], "unreadable manifest: Expecting property name"),
        ([tmp_path / "listed"], "unreadable manifest: a JSON list, not an object"),
        ([mine, "smal"], "TABLE = 'smal' (did you mean 'small'?): no such table in"),
        ([mine, "nope", "--json"], "must be one of small, big"),
        ([mine, "small.png"], "TABLE = 'small.png'"),
        ([gone, "lost"], "the manifest lists it but its files (lost.csv, lost.parquet) are missing"),
    ]


def test_errors_one_line_exit_2(capsys, tmp_path, mine):
    for argv, needle in _bad(tmp_path, mine):
        rc, out, err = _main(capsys, "show", *argv)
        assert rc == 2 and out == "", argv
        assert err.startswith("jaxtraj: error: ") and needle in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def test_error_exit_status_of_the_command(tmp_path):
    r = subprocess.run([sys.executable, "-m", "jaxtraj.cli", "show", str(tmp_path)], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr
    assert r.stderr.strip() == f"jaxtraj: error: FOLDER = {str(tmp_path)!r}: no manifest.json; must be a folder " \
                               "that `jaxtraj study` wrote"


def test_damaged_or_missing_files_are_named_not_papered_over(capsys, tmp_path):
    """A review found `show` saying untrue things of a damaged folder: "rendered from rows.parquet" when
    there was none (it was the CSV), "Every row is in rows.parquet" when that file was garbage (while --json
    refused it), "rows (0 rows)" and the word "garbage" printed as the table when its Markdown was garbled,
    and deleted figures listed as if there."""
    import shutil

    src = ROOT / "results" / "least_peak_map"
    n = len(pd.read_csv(src / "rows.csv"))
    folders = {}
    for name in ("no_pq_md", "bad_pq", "bad_pq_md", "no_png"):
        folders[name] = tmp_path / name
        shutil.copytree(src, folders[name])
    (folders["no_pq_md"] / "rows.parquet").unlink()
    (folders["no_pq_md"] / "rows.md").unlink()
    (folders["bad_pq"] / "rows.parquet").write_text("garbage")
    (folders["bad_pq_md"] / "rows.parquet").write_text("garbage")
    (folders["bad_pq_md"] / "rows.md").write_text("garbage")
    for png in folders["no_png"].glob("*.png"):
        png.unlink()

    rc, out, _ = _main(capsys, "show", folders["no_pq_md"], "rows")
    assert rc == 0 and "(rendered from rows.csv, without units: no rows.md)" in out and "rows.parquet" not in out
    rc, out, _ = _main(capsys, "show", folders["bad_pq"], "rows")
    assert rc == 0 and f"rows ({n} rows; rows.parquet unreadable)" in out
    assert f"Every row ({n} rows) is in {folders['bad_pq'] / 'rows.csv'}." in out, out
    rc, out, _ = _main(capsys, "show", folders["bad_pq"], "rows", "--json")  # the CSV's rows, the damage named
    t = json.loads(out)["tables"][0]
    assert rc == 0 and t["damaged"] == ["rows.parquet"] and len(t["records"]) == n and t["units"] == {}
    rc, out, _ = _main(capsys, "show", folders["bad_pq_md"], "rows")
    assert rc == 0 and f"rows ({n} rows; rows.parquet, rows.md unreadable)" in out and "garbage" not in out
    assert "(rendered from rows.csv, without units: rows.md holds no table)" in out, out
    rc, out, _ = _main(capsys, "show", folders["no_png"])
    gone = sorted(p.name for p in src.glob("*.png"))
    assert rc == 0 and f"(missing from the folder: {', '.join(gone)})" in out, out
    rc, out, _ = _main(capsys, "show", folders["no_png"], "--json")
    assert json.loads(out)["figures_missing"] == gone
    rc, out, _ = _main(capsys, "show", src, "--json")  # an intact folder: nothing named
    d = json.loads(out)
    assert d["figures_missing"] == [] and all(t["damaged"] == [] for t in d["tables"])


def test_show_and_help_start_without_importing_jax():
    """`import jaxtraj` loads its names on first use: show, list, --help and the parser take a fraction of
    a second (2.5-2.7 s when the package imported JAX at once; list 3 s while it imported the study kinds),
    and a Ctrl-C while JAX loads meets the CLI's one-line handler. The re-exported names still resolve."""
    code = ("import sys, contextlib, io\n"
            "import jaxtraj\n"
            "from jaxtraj import cli\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    assert cli.main(['show', {str(PAPER)!r}]) == 0\n"
            "    assert cli.main(['list']) == 0\n"
            "    cli.build_parser().format_help()\n"
            "print('jax' in sys.modules)\n"
            "print(jaxtraj.peaks.__module__, jaxtraj.status.__name__, sorted(set(jaxtraj.__all__) - set(dir(jaxtraj))))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["False", "jaxtraj.profile jaxtraj.status []"], r.stdout
