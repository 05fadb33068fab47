"""Progress on stderr: a step over a second says so and how long it took, a
fast one says nothing, a pipe hears nothing unless asked, --quiet silences."""

import time

import pytest

from jaxtraj import cli, progress


@pytest.fixture
def shown(monkeypatch):
    monkeypatch.setenv("JAXTRAJ_PROGRESS", "1")
    monkeypatch.setattr(progress, "AFTER", 0.05)
    # an earlier in-process cli.main with --no-progress or --quiet leaves progress configured quiet
    progress.configure(quiet=False)
    yield
    progress.configure(quiet=False)


def test_a_long_step_says_what_it_does_and_how_long_it_took(shown, capsys):
    with progress.step("computing the trajectories"):
        time.sleep(1.0)  # the timer thread says it after 0.05 s: a loaded machine has the margin
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "jaxtraj: computing the trajectories ...", err
    took = float(err[1].removeprefix("jaxtraj: computing the trajectories: ").removesuffix(" s"))
    assert len(err) == 2 and 0.95 <= took < 10


def test_a_fast_step_says_nothing(shown, capsys):
    with progress.step("nothing much", after=5.0):
        pass
    time.sleep(0.1)  # a timer that was not cancelled would print now
    assert capsys.readouterr().err == ""


def test_quiet_and_a_pipe_hear_nothing(monkeypatch, capsys):
    monkeypatch.setattr(progress, "AFTER", 0.0)
    monkeypatch.delenv("JAXTRAJ_PROGRESS", raising=False)
    with progress.step("piped"):  # capsys's stderr is not a terminal
        time.sleep(0.05)
    monkeypatch.setenv("JAXTRAJ_PROGRESS", "1")
    progress.configure(quiet=True)
    try:
        with progress.step("quiet"):
            time.sleep(0.05)
    finally:
        progress.configure(quiet=False)
    assert capsys.readouterr().err == ""


def test_the_cli_says_its_step_unless_quiet(shown, monkeypatch, capsys):
    monkeypatch.setattr(progress, "AFTER", 0.0)
    assert cli.main(["profile", "--split", "0.21"]) == 0
    err = capsys.readouterr().err
    assert "jaxtraj: planning the move ..." in err and "jaxtraj: planning the move: " in err
    assert cli.main(["profile", "--split", "0.21", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_a_study_draws_its_bar_only_where_asked(tmp_path, monkeypatch, capsys):
    """The sweep's tqdm bar follows the status lines' switch: not on a piped
    stderr (capsys's), shown with JAXTRAJ_PROGRESS=1 (docs/faults.md, case 44)."""
    monkeypatch.delenv("JAXTRAJ_PROGRESS", raising=False)
    assert cli.main(["study", "least_peak_map", "--quick", "--out", str(tmp_path / "piped")]) == 0
    err = capsys.readouterr().err
    assert "%|" not in err and "\r" not in err, err
    monkeypatch.setenv("JAXTRAJ_PROGRESS", "1")
    assert cli.main(["study", "least_peak_map", "--quick", "--out", str(tmp_path / "asked")]) == 0
    assert "%|" in capsys.readouterr().err
