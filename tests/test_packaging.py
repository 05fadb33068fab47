"""jaxtraj as a user gets it: a wheel that holds the default studies and runs
one outside the source tree, the README's install step with the
distribution's own python3, the licence, the pinned versions, and the
quantiles that scipy now gives."""

import importlib.metadata as md
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from jaxtraj import cli

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SYSTEM_PYTHON = Path("/usr/bin/python3")

# what a build of the wheel does not need (and what would make the copy slow)
_NOT_BUILT = shutil.ignore_patterns(".git", ".venv", "results", "build", "dist", "*.egg-info", "__pycache__",
                                    ".pytest_cache", ".hypothesis", "*.pyc")


def _run(argv, timeout=600, **kw) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return subprocess.run([str(a) for a in argv], capture_output=True, text=True, timeout=timeout, env=env, **kw)


def _ok(r: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert r.returncode == 0, f"{shlex.join(r.args)}: exit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


def _copy_source(dest: Path) -> Path:
    # a build writes build/ and *.egg-info beside pyproject.toml: into a copy, not the checkout others use
    shutil.copytree(ROOT, dest, ignore=_NOT_BUILT)
    return dest


def _pins() -> dict:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            m = re.fullmatch(r"([A-Za-z0-9_.-]+)==([A-Za-z0-9_.+!-]+)", line)
            assert m, f"constraints.txt: {line!r} is not an exact pin NAME==VERSION"
            pins[canonicalize_name(m[1])] = m[2]
    return pins


def _site_dirs() -> list[str]:
    """The folders this interpreter imports its dependencies from: the site-packages on its path
    (its own, the base's or a user's when it sees them; never the source tree)."""
    return [p for p in dict.fromkeys(sys.path) if p and Path(p).name in ("site-packages", "dist-packages")
            and Path(p).is_dir()]


def _declared() -> list[Requirement]:
    proj = PYPROJECT["project"]
    extras = proj["optional-dependencies"]
    return [Requirement(r) for r in [*proj["dependencies"], *extras["test"], *extras["bench"]]]


# --- the default studies ship in the package -------------------------------------------------------------------


def test_packaged_studies_are_a_copy_of_the_studies_folder():
    src = {p.name: p.read_bytes() for p in (ROOT / "studies").glob("*.toml")}
    pkg = {p.name: p.read_bytes() for p in (ROOT / "jaxtraj" / "studies").iterdir()}
    assert src, "no studies/*.toml"
    differ = sorted(set(src) ^ set(pkg) | {n for n in src.keys() & pkg.keys() if src[n] != pkg[n]})
    # studies/ is the source of truth (the README quotes it, the manifests name it)
    assert not differ, (f"jaxtraj/studies/ (the packaged copy) differs from studies/ in {differ}: run "
                        "rm jaxtraj/studies/*.toml && cp studies/*.toml jaxtraj/studies/")


def test_list_and_lookup_take_the_working_folder_first_then_the_packaged(tmp_path, monkeypatch, capsys):
    from jaxtraj.study import find_study, load_study, packaged_dir, study_files

    names = sorted(p.stem for p in (ROOT / "studies").glob("*.toml"))
    monkeypatch.chdir(tmp_path)  # no studies/ here: everything is packaged
    assert cli.main(["list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines] == names
    for name, ln in zip(names, lines):
        assert ln.split()[1] == "packaged" and ln.endswith(f"[jaxtraj:studies/{name}.toml]"), ln
    assert find_study("paper") == packaged_dir() / "paper.toml"

    mine = tmp_path / "studies"
    mine.mkdir()
    (mine / "split_sweep.toml").write_text((ROOT / "studies" / "split_sweep.toml").read_text()
                                           .replace("[move]", "[move]  # my own", 1))
    shutil.copy(ROOT / "studies" / "paper.toml", mine / "paper.toml")
    (mine / "mine.toml").write_text('study = "split_sweep"\ntitle = "my sweep"\n[move]\nduration = 2.0\n'
                                    "distance = 120.0\n")
    assert cli.main(["list"]) == 0
    rows = {ln.split()[0]: ln for ln in capsys.readouterr().out.splitlines()}
    assert sorted(rows) == sorted([*names, "mine"])
    assert rows["split_sweep"].split()[1] == "./studies"
    assert rows["split_sweep"].endswith("[studies/split_sweep.toml; overrides the packaged one]")
    assert rows["paper"].endswith("[studies/paper.toml; same as the packaged one]")
    assert rows["mine"].split()[1] == "./studies" and rows["mine"].endswith("my sweep  [studies/mine.toml]")
    assert rows["tuning"].split()[1] == "packaged"
    assert find_study("split_sweep").resolve() == (mine / "split_sweep.toml").resolve()
    by_name = {s.name: s for s in study_files()}
    assert by_name["split_sweep"].source == "studies/split_sweep.toml"
    assert by_name["tuning"].source == "jaxtraj:studies/tuning.toml"
    # a user's copy runs as the same configuration: the path never enters the config hash
    from jaxtraj import config as C, results as R

    hashes = {R.config_hash(s.name, C.to_plain(c)) for s, c, _ in
              (load_study(str(p), quick=True) for p in (mine / "paper.toml", packaged_dir() / "paper.toml"))}
    assert len(hashes) == 1


# --- the wheel, installed outside the source tree ----------------------------------------------------------------


def _build_requirements_met() -> bool:
    for r in PYPROJECT["build-system"]["requires"]:
        req = Requirement(r)
        try:
            have = md.version(req.name)
        except md.PackageNotFoundError:
            return False
        if not req.specifier.contains(have, prereleases=True):
            return False
    return True


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel of this source tree, built from a copy of it."""
    base = tmp_path_factory.mktemp("wheel")
    src = _copy_source(base / "src")
    # offline with the test extra's setuptools; without it pip fetches build-system.requires, as `pip install .` does
    offline = ["--no-build-isolation"] if _build_requirements_met() else []
    _ok(_run([sys.executable, "-m", "pip", "wheel", "--no-deps", *offline, "-w", base / "dist", src], cwd=base))
    (whl,) = (base / "dist").glob("jaxtraj-*.whl")
    return whl


def test_wheel_holds_the_studies_and_the_licence(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
        metadata = z.read(meta).decode()
    for p in (ROOT / "studies").glob("*.toml"):
        assert f"jaxtraj/studies/{p.name}" in names, p.name
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), sorted(names)[-8:]
    assert "License-Expression: MIT" in metadata
    assert not any(n.startswith(("studies/", "tests/", "results/")) for n in names)


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory) -> Path:
    """A fresh virtual environment holding the wheel; the dependencies are this
    environment's, seen through a .pth file (nothing is downloaded)."""
    venv = tmp_path_factory.mktemp("venv") / "env"
    r = _run([sys.executable, "-m", "venv", "--without-pip", venv])
    if r.returncode != 0 and "venv" in r.stderr and "No module named" in r.stderr:
        pytest.skip(f"this python has no venv module: {r.stderr.strip()}")
    _ok(r)
    py = venv / "bin" / "python"
    # pip of this environment installs into the new one (--python); --no-index: the wheel only
    _ok(_run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", wheel]))
    site = Path(_ok(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])).stdout.strip())
    # a path in a .pth is only appended to sys.path: the .pth files in it (this environment's editable
    # finder for the source tree among them) are not run, so the wheel's jaxtraj comes first
    (site / "_jaxtraj_test_deps.pth").write_text("\n".join(_site_dirs()) + "\n")
    return venv


def test_installed_wheel_lists_and_runs_the_packaged_paper_study(installed, tmp_path):
    py, exe = installed / "bin" / "python", installed / "bin" / "jaxtraj"
    work = tmp_path / "work"
    work.mkdir()  # no studies/ here, and outside the source tree
    probe = ("import json, jaxtraj; from jaxtraj.results import git_commit; from jaxtraj.study import packaged_dir; "
             "print(json.dumps({'file': jaxtraj.__file__, 'version': jaxtraj.__version__, "
             "'studies': str(packaged_dir()), 'git': git_commit()}))")
    info = json.loads(_ok(_run([py, "-c", probe], cwd=work)).stdout.strip().splitlines()[-1])
    site = installed.resolve()
    assert Path(info["file"]).resolve().is_relative_to(site), info  # the wheel's copy, not the source tree
    assert not Path(info["file"]).resolve().is_relative_to(ROOT.resolve()), info
    assert Path(info["studies"]).resolve().is_relative_to(site), info
    assert info["version"] == PYPROJECT["project"]["version"]
    in_git = _run(["git", "rev-parse", "--is-inside-work-tree"], cwd=site).stdout.strip() == "true" \
        if shutil.which("git") else False
    if not in_git:  # an installed copy has no commit: recorded as None, not a crash
        assert info["git"] == {"commit": None, "dirty": None}, info

    out = _ok(_run([exe, "list"], cwd=work)).stdout.splitlines()
    names = sorted(p.stem for p in (ROOT / "studies").glob("*.toml"))
    assert [ln.split()[0] for ln in out] == names, out
    assert all(ln.split()[1] == "packaged" and "[jaxtraj:studies/" in ln for ln in out), out

    r = _ok(_run([exe, "study", "paper", "--quick", "--no-progress"], cwd=work))
    assert "results written to results/paper_quick/" in r.stdout
    m = json.loads((work / "results" / "paper_quick" / "manifest.json").read_text())
    assert m["source"] == "jaxtraj:studies/paper.toml" and m["quick"] is True
    assert m["git"] == info["git"]
    assert (work / "results" / "paper_quick" / "paper_claims.csv").is_file()
    # the packaged file is the configuration the source tree's studies/paper.toml gives
    from jaxtraj import config as C, results as R
    from jaxtraj.study import load_study

    study, cfg, _ = load_study(str(ROOT / "studies" / "paper.toml"), quick=True)
    assert m["config_hash"] == R.config_hash(study.name, C.to_plain(cfg))


# --- the README's install step with the distribution's python3 --------------------------------------------------


def _quickstart_first_command() -> list[list[str]]:
    text = (ROOT / "README.md").read_text()
    quick = text.split("## Quickstart", 1)[1].split("```bash", 1)[1].split("```", 1)[0].strip().splitlines()
    return [shlex.split(step) for step in quick[0].split(" && ")]


def test_readme_install_step_works_with_the_system_python3(tmp_path):
    if not SYSTEM_PYTHON.is_file():
        pytest.skip(f"no system python3 ({SYSTEM_PYTHON})")
    probe = _run([SYSTEM_PYTHON, "-c", "import sys, venv, ensurepip; print(*sys.version_info[:2])"])
    if probe.returncode != 0:
        pytest.skip(f"{SYSTEM_PYTHON} lacks venv/ensurepip (python3-venv): {probe.stderr.strip()[-200:]}")
    version = tuple(int(x) for x in probe.stdout.split())
    need = PYPROJECT["project"]["requires-python"]
    if not Requirement(f"python{need}").specifier.contains(".".join(map(str, version))):
        pytest.skip(f"{SYSTEM_PYTHON} is {'.'.join(map(str, version))}; jaxtraj needs python{need}")

    steps = _quickstart_first_command()
    make, install = steps[0], steps[1]
    assert make == ["python3", "-m", "venv", ".venv"], make
    assert install[:5] == [".venv/bin/python", "-m", "pip", "install", "-e"] and install[5].startswith("."), install
    assert steps[-1][0].startswith(".venv/bin/jaxtraj")
    src = _copy_source(tmp_path / "clone")
    venv = tmp_path / "venv"

    def here(tok: str) -> str:
        # the README's relative paths, run from the clone: .venv -> venv, "." -> the clone
        if tok == ".venv" or tok.startswith(".venv/"):
            return str(venv) + tok[len(".venv"):]
        if tok == "." or tok.startswith(".["):
            return str(src) + tok[1:]
        return tok

    _ok(_run([SYSTEM_PYTHON, *map(here, make[1:])], cwd=src))
    # --no-deps: fast (the README's full install is what .ci/run exercises)
    argv = [here(t) for t in install]
    r = _run([*argv[:4], "--no-deps", *argv[4:]], cwd=src)
    if r.returncode != 0 and re.search(r"NewConnectionError|Failed to establish a new connection|"
                                       r"Temporary failure in name resolution|Network is unreachable|"
                                       r"No matching distribution found for setuptools", r.stdout + r.stderr):
        pytest.skip("no package index to fetch the build backend from (the README's install needs one)")
    _ok(r)
    vpy = venv / "bin" / "python"
    if version == sys.version_info[:2]:
        # the same ABI: this environment's dependencies serve it (a .pth), so that jaxtraj imports
        site = _ok(_run([vpy, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])).stdout.strip()
        (Path(site) / "_jaxtraj_test_deps.pth").write_text("\n".join(_site_dirs()) + "\n")
        r = _ok(_run([venv / "bin" / "jaxtraj", "--version"], cwd=tmp_path))
        assert r.stdout.strip() == f"jaxtraj {PYPROJECT['project']['version']}"
        probe = "import jaxtraj; from jaxtraj.study import packaged_dir; print(jaxtraj.__file__); print(packaged_dir())"
        where = _ok(_run([vpy, "-c", probe], cwd=tmp_path)).stdout.split()[-2:]
        # the editable install of the clone, and its studies found through importlib.resources
        assert [Path(w).resolve() for w in where] == [(src / "jaxtraj" / "__init__.py").resolve(),
                                                      (src / "jaxtraj" / "studies").resolve()], where
    else:  # another python's dependencies cannot be borrowed: the install itself is what is checked
        assert (venv / "bin" / "jaxtraj").is_file()
        _ok(_run([vpy, "-c", "import importlib.metadata as m; print(m.version('jaxtraj'))"]))


# --- licence and pins ---------------------------------------------------------------------------------------


def test_licence_is_declared_in_the_current_form():
    proj = PYPROJECT["project"]
    assert proj["license"] == "MIT" and proj["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Copyright (c) 2026 the jaxtraj developers" in text
    # PEP 639's fields need setuptools >= 77
    (backend,) = [Requirement(r) for r in PYPROJECT["build-system"]["requires"] if r.startswith("setuptools")]
    assert not backend.specifier.contains("76.9") and backend.specifier.contains("77.0")


def test_every_declared_dependency_is_pinned_in_constraints():
    pins = _pins()
    assert "jaxtraj" not in pins
    missing = sorted({r.name for r in _declared() if canonicalize_name(r.name) not in pins})
    assert not missing, f"constraints.txt has no pin for {missing}"
    for r in _declared():
        assert r.specifier.contains(pins[canonicalize_name(r.name)], prereleases=True), (str(r), pins[r.name])


# --- the Monte Carlo quantiles are scipy's ------------------------------------------------------------------


@pytest.mark.parametrize("p,dof", [(0.975, 1), (0.975, 2), (0.975, 10), (0.975, 11), (0.975, 47), (0.975, 999),
                                   (0.025, 10), (0.5, 10), (0.995, 10), (0.005, 2), (0.999, 40000)])
def test_quantiles_equal_scipy(p, dof):
    from scipy import stats

    from jaxtraj import ekf as E
    from jaxtraj import montecarlo as MC

    assert MC.chi2_quantile(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-10)
    if p == 0.975:
        assert MC.t_quantile_975(dof) == pytest.approx(stats.t.ppf(p, dof), rel=1e-10)
    if dof == 2:
        assert E.chi2_2dof_quantile(p) == pytest.approx(stats.chi2.ppf(p, 2), rel=1e-10)
    lo, hi = MC.nees_band(dof)  # dof seeds: 2 dof degrees of freedom
    assert (lo, hi) == pytest.approx((stats.chi2.ppf(0.025, 2 * dof) / dof, stats.chi2.ppf(0.975, 2 * dof) / dof),
                                     rel=1e-10)


def test_quantile_bad_input_names_the_value():
    from jaxtraj import montecarlo as MC

    assert math.isnan(MC.t_quantile_975(0))
    with pytest.raises(ValueError, match=r"p = 1.0: must be in \(0, 1\)"):
        MC.chi2_quantile(1.0, 3)
    with pytest.raises(ValueError, match=r"k = 0: must be a finite number > 0"):
        MC.chi2_quantile(0.5, 0)


def test_scipy_stays_out_of_import_jaxtraj_and_the_core_kernels():
    # scipy is a runtime dependency of the study layer only; the kernels import jax/numpy/optax
    code = ("import sys, jaxtraj, jaxtraj.profile, jaxtraj.plant, jaxtraj.pid, jaxtraj.ekf, jaxtraj.closed_loop, "
            "jaxtraj.search, jaxtraj.gradient, jaxtraj.montecarlo; "
            "print(sorted(m for m in sys.modules if m == 'scipy' or m.startswith('scipy.')))")
    r = _ok(_run([sys.executable, "-c", code], cwd=ROOT))
    assert r.stdout.strip() == "[]", r.stdout


def test_an_installed_copy_inside_another_checkout_records_no_commit(monkeypatch):
    """A wheel installed into a .venv inside a clone runs from site-packages: the clone's commit is not
    the code that ran, so the manifest records none (not the clone's, and never "clean")."""
    import jaxtraj
    from jaxtraj import results

    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    here = results.git_commit()
    assert here["commit"] and isinstance(here["dirty"], bool)  # the source tree itself: its commit
    # an existing folder inside the checkout stands for its site-packages (git runs there)
    monkeypatch.setattr(jaxtraj, "__file__", str(ROOT / "tests" / "data" / "jaxtraj" / "__init__.py"))
    assert results.git_commit() == {"commit": None, "dirty": None}
