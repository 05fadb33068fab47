"""The README stays true: its Python snippets run, and its Quickstart test
command is the one that .ci/run executes."""

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_readme_python_snippets_run():
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks
    exec(compile("\n".join(blocks), "README.md", "exec"), {})


def test_quickstart_has_two_commands_and_ci_runs_the_test_one():
    text = (ROOT / "README.md").read_text()
    quick = text.split("## Quickstart", 1)[1].split("```bash", 1)[1].split("```", 1)[0].strip().splitlines()
    assert len(quick) == 2
    # a fresh machine may have only the distribution's python3 (no `python`, and pip refuses the system one)
    for line in quick:
        assert line.startswith("python3 -m venv .venv && .venv/bin/python -m pip install -e "), line
        assert " python " not in f" {line} " and "sudo" not in line
    assert quick[0].endswith(".venv/bin/jaxtraj study paper")
    assert quick[1].endswith(".venv/bin/python -m pytest -q")
    ci = (ROOT / ".ci" / "run").read_text()
    assert "grep -m1 -E '^python3 -m venv \\.venv && .* -m pytest' README.md" in ci
    assert "rm -rf .venv" in ci


def _section(text: str, title: str) -> str:
    return text.split(f"## {title}", 1)[1].split("\n## ", 1)[0]


@pytest.mark.slow
def test_your_own_study_files_are_the_shipped_ones_and_run_as_written(tmp_path):
    """The README's TOML blocks are the files in studies/, and its commands run
    as written (in a copy, so that results/ here is not touched)."""
    sec = _section((ROOT / "README.md").read_text(), "Your own study")
    blocks = re.findall(r"```toml\n(.*?)```", sec, re.S)
    assert len(blocks) == 2
    for b in blocks:
        first, rest = b.split("\n", 1)
        path = ROOT / first.removeprefix("# ").strip()
        assert path.parent.name == "studies" and rest == path.read_text(), path
        assert len(rest.strip().splitlines()) < 20  # "each as a TOML file of under 20 lines"
    shutil.copytree(ROOT / "studies", tmp_path / "studies")
    cmds = re.findall(r"```bash\n(.*?)```", sec, re.S)[0].strip().splitlines()
    assert cmds
    for cmd in cmds:
        argv = shlex.split(cmd)
        assert argv[0] == "jaxtraj"
        r = subprocess.run([sys.executable, "-m", "jaxtraj.cli", *argv[1:], *(["--no-progress"] if "--check" not in argv
                                                                           else [])],
                           cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, (cmd, r.stderr[-2000:])
    rows = pd.read_parquet(tmp_path / "results" / "least_peak_map" / "rows.parquet")
    # the map's optimum is the family's closed form (see the README's claim under the map)
    np.testing.assert_allclose(rows["optimum.peak_acceleration"],
                               144 / 25 * rows["move.distance"] / rows["move.duration"] ** 2, rtol=1e-6)
    sens = pd.read_csv(tmp_path / "results" / "tracking_sensitivity" / "sensitivity.csv")
    shown = {(p, m): (v, e) for p, m, v, e in re.findall(
        r"^\| ([\w.]+) \| ([\w.]+) \| (\S+) [^|]*\| [^|]+ \| ([^|]+) \|", sec, re.M) if p != "parameter"}
    assert len(shown) >= 5
    for (p, m), (v, e) in shown.items():  # the excerpt shows this run's numbers (4 digits)
        r = sens[(sens["parameter"] == p) & (sens["metric"] == m)].iloc[0]
        assert float(v.replace("−", "-")) == pytest.approx(r["value"], rel=1e-3), (p, m)
        assert float(e.replace("−", "-")) == pytest.approx(r["elasticity"], rel=1e-3, abs=1e-12), (p, m)
    cis = re.findall(r"^\| ([\w.]+) \| ([\w.]+) \|.*\| (—|(\S+) to (\S+)) \|$", sec, re.M)
    assert len(cis) == len(shown) and sum(c[2] != "—" for c in cis) >= 2
    for p, m, _, lo, hi in cis:  # the elasticity's interval where the metric is a mean over seeds, else none
        r = sens[(sens["parameter"] == p) & (sens["metric"] == m)].iloc[0]
        if not lo:
            assert pd.isna(r["elasticity_ci_lo"]) and not m.startswith("montecarlo."), (p, m)
            continue
        assert float(lo) == pytest.approx(r["elasticity_ci_lo"], rel=1e-3), (p, m)
        assert float(hi) == pytest.approx(r["elasticity_ci_hi"], rel=1e-3), (p, m)
