"""The committed results are what their manifests say: made from a clean tree
at a commit of this history, from the study file as it is now, and holding
exactly the files they list. A result regenerated from a dirty tree, or a
study file edited without regenerating its results, fails here."""

import json
import subprocess
from pathlib import Path

import pytest

from jaxtraj import config as _config
from jaxtraj import results as R
from jaxtraj.study import load_study

ROOT = Path(__file__).resolve().parents[1]
MANIFESTS = sorted((ROOT / "results").glob("*/manifest.json"))


def _git(*argv) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *argv], cwd=ROOT, capture_output=True, text=True, timeout=30)


def _in_git() -> bool:
    try:
        return _git("rev-parse", "--is-inside-work-tree").stdout.strip() == "true"
    except OSError:
        return False


def test_every_default_study_has_committed_results():
    # the studies/ folder's files are the default studies; each has its results folder
    names = {p.stem for p in (ROOT / "studies").glob("*.toml")}
    assert names == {m.parent.name for m in MANIFESTS}


@pytest.mark.parametrize("manifest", MANIFESTS, ids=lambda p: p.parent.name)
def test_committed_manifest_is_clean_and_matches_its_study_file(manifest):
    m = json.loads(manifest.read_text())
    assert m["quick"] is False, "a committed result is the full study, not its --quick form"
    assert m["git"]["dirty"] is False, f"{manifest}: made from a tree with local changes"
    assert m["git"]["commit"], f"{manifest}: no commit recorded"
    # the study file as it is now gives the configuration the results were made from
    study, cfg, path = load_study(str(ROOT / m["source"]))
    assert study.name == m["study"]
    assert R.config_hash(study.name, _config.to_plain(cfg)) == m["config_hash"], (
        f"{m['source']} changed since {manifest.parent} was made: regenerate it (results/README.md)")
    # the folder holds what the manifest lists (a raw table over ~1 MB may be left out of git)
    listed = R.written_files(m)
    present = {p.name for p in manifest.parent.iterdir()}
    assert present <= listed, present - listed
    missing = listed - present
    assert all(f.endswith((".parquet", ".csv")) for f in missing), missing


@pytest.mark.skipif(not _in_git(), reason="not a git checkout")
@pytest.mark.parametrize("manifest", MANIFESTS, ids=lambda p: p.parent.name)
def test_committed_manifest_names_a_commit_of_this_history(manifest):
    sha = json.loads(manifest.read_text())["git"]["commit"]
    r = _git("merge-base", "--is-ancestor", sha, "HEAD")
    if r.returncode == 128 and _git("rev-parse", "--is-shallow-repository").stdout.strip() == "true":
        pytest.skip("a shallow clone holds only part of the history")
    assert r.returncode == 0, f"{manifest}: commit {sha} is not an ancestor of HEAD ({r.stderr.strip()})"


def test_the_gallery_shows_one_existing_figure_of_every_study():
    import re

    text = (ROOT / "results" / "README.md").read_text()
    gallery = text.split("## Gallery", 1)[1].split("\n## ", 1)[0]
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", gallery)
    assert sorted(Path(i).parts[0] for i in images) == sorted(m.parent.name for m in MANIFESTS)
    for i in images:
        assert (ROOT / "results" / i).is_file(), i
        m = json.loads((ROOT / "results" / Path(i).parts[0] / "manifest.json").read_text())
        assert Path(i).name in m["figures"], i


def test_the_readme_quotes_the_committed_runs_times():
    """Where README.md quotes a committed run's times, they are that run's: a
    regenerated ``pid_gains`` and ``least_peak_map`` had left the README
    quoting the runs they replaced (56 s and 7.61 s, where the committed
    files said 67 s and 8.04 s)."""
    import re

    readme = (ROOT / "README.md").read_text()
    gains = (ROOT / "results" / "pid_gains" / "gains.md").read_text()
    run_s, per_s = re.search(r"closed-loop steps in ([\d.]+) s \(([\d.e+]+) steps/s\)", gains).groups()
    quoted = re.search(r"of each, in (\d+) s, ([\d.]+)e(\d+) steps/s, compile apart, as the committed\s+`gains.md`",
                       readme)
    assert quoted, "README.md no longer quotes the pid_gains run's time in the form this test reads"
    assert int(quoted[1]) == round(float(run_s)), (quoted[0], run_s)
    assert f"{float(quoted[2]):.1f}e{int(quoted[3])}" == f"{float(per_s):.1e}".replace("e+0", "e"), (quoted[0], per_s)
    timings = json.loads((ROOT / "results" / "least_peak_map" / "manifest.json").read_text())["timings_s"]
    line = f"400 rows (1 compile(s) {timings['compile']:.2f} s, run {timings['run']:.2f} s)"
    assert line in readme, line
