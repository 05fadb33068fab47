"""Strict validation of study files: every error names the file, the key, the
value and what is allowed, before anything compiles."""

import math
import re
from pathlib import Path

import pytest

from jaxtraj import config as C
from jaxtraj.study import STUDIES, list_studies, load_study
from jaxtraj.study.split_sweep import SCHEMA as SPLIT_SCHEMA

ROOT = Path(__file__).resolve().parents[1]

BASE = """
study = "split_sweep"
[move]
duration = 2.0
distance = 120.0
[sweep]
split = { start = 0.01, stop = 0.5, num = 100 }
"""


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _load(tmp_path, text, quick=False):
    return load_study(str(_write(tmp_path, text)), quick=quick)


def test_base_loads_with_defaults(tmp_path):
    study, cfg, path = _load(tmp_path, BASE)
    assert study.name == "split_sweep"
    assert cfg["precision"] == "float64"
    assert cfg["move"]["shape"] == 0.5
    assert cfg["sweep"]["chunk"] == 4096
    assert len(cfg["sweep"]["split"]) == 100


@pytest.mark.parametrize(
    "text,match",
    [
        (BASE.replace("[move]", "[move]\nduraton = 3.0"), r"unknown key 'move.duraton' \(did you mean 'move.duration'\?\)"),
        ("precison = 'float32'\n" + BASE, r"unknown key 'precison' \(did you mean 'precision'\?\)"),
        (BASE.replace("duration = 2.0", 'duration = "2"'), r"move.duration = '2': must be a finite number > 0"),
        (BASE.replace("duration = 2.0", "duration = -1.0"), r"move.duration = -1.0: must be a finite number > 0"),
        (BASE.replace("duration = 2.0", "duration = nan"), r"move.duration = nan"),
        (BASE.replace("distance = 120.0", "distance = inf"), r"move.distance = inf: must be a finite number"),
        (BASE.replace("duration = 2.0", "duration = true"), r"move.duration = true: must be a finite number > 0"),
        (BASE.replace("stop = 0.5", "stop = 0.6"), r"sweep.split.stop = 0.6: must be a finite number in \(0, 0.5\]"),
        (BASE.replace("start = 0.01", "start = 0.0"), r"sweep.split.start = 0.0: must be a finite number in \(0, 0.5\]"),
        (BASE.replace("num = 100", "num = 0"), r"sweep.split.num = 0: must be an integer in \[1, "),
        (BASE.replace("num = 100", "num = 10.5"), r"sweep.split.num = 10.5"),
        # one value is the start: a stop beside it had been dropped without a word
        (BASE.replace("num = 100", "num = 1"), r"sweep.split.stop = 0.5: must be equal to sweep.split.start = 0.01 "
                                               r"with num = 1 \(one value, the start; give values = \[0.01\]"),
        (BASE.replace("start = 0.01", "start = 0.4").replace("stop = 0.5", "stop = 0.3"),
         r"sweep.split.stop = 0.3: must be greater than sweep.split.start = 0.4"),
        (BASE.replace("num = 100", "nun = 100"), r"unknown key 'sweep.split.nun' \(did you mean 'num'\?\)"),
        (BASE.replace("split = { start = 0.01, stop = 0.5, num = 100 }", "split = []"),
         r"sweep.split = \[\]: must be a non-empty list"),
        (BASE.replace("split = { start = 0.01, stop = 0.5, num = 100 }", "split = [0.1, 0.2, 0.1]"),
         r"sweep.split = 0.1: must be distinct values"),
        (BASE.replace("split = { start = 0.01, stop = 0.5, num = 100 }", "split = [0.1, 0.9]"),
         r"sweep.split\[1\] = 0.9"),
        (BASE.replace("split = { start = 0.01, stop = 0.5, num = 100 }", "split = 0.2"),
         r"sweep.split = 0.2: must be a list \[V1, V2, ..\], a table \{start"),  # the list form named too
        (BASE.replace("split = { start = 0.01, stop = 0.5, num = 100 }", ""), r"sweep.split is missing"),
        ("precision = 'float16'\n" + BASE, r"precision = 'float16': must be one of 'float64', 'float32'"),
        (BASE.replace('study = "split_sweep"', 'study = "split_swep"'),
         r"study = 'split_swep' \(did you mean 'split_sweep'\?\)"),
        (BASE + "\n[quick]\nsweep = { chunk = 0 }\n", r"quick.sweep.chunk = 0: must be an integer in \[1, "),
        (BASE + "\n[quick]\nsweep = { chunks = 5 }\n", r"unknown key 'quick.sweep.chunks' \(did you mean 'quick.sweep.chunk'\?\)"),
        ("move = 3\n" + BASE.replace("[move]", "[moved]"), r"move = 3: must be a table"),
        (BASE.replace("[move]", "[moved]"), r"unknown key 'moved' \(did you mean 'move'\?\)"),
        (BASE + "\nthis is not toml", r"not valid TOML"),
    ],
)
def test_errors_name_file_key_value_and_allowed(tmp_path, text, match):
    with pytest.raises(C.ConfigError, match=match) as exc:
        _load(tmp_path, text)
    assert str(tmp_path / "s.toml") in str(exc.value)
    assert "\n" not in str(exc.value)


def test_quick_overrides_apply_only_with_quick(tmp_path):
    text = BASE + "\n[quick]\nsweep = { split = { start = 0.1, stop = 0.5, num = 7 } }\n"
    _, full, _ = _load(tmp_path, text)
    _, quick, _ = _load(tmp_path, text, quick=True)
    assert len(full["sweep"]["split"]) == 100 and len(quick["sweep"]["split"]) == 7
    assert quick["move"] == full["move"]


def test_axis_values_linspace_and_list():
    ax = C._check_axis("f", "a", {"start": 0.1, "stop": 0.5, "num": 5}, SPLIT_SCHEMA["sweep"]["split"])
    assert C.axis_values(ax).tolist() == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    ax = C._check_axis("f", "a", [0.3, 0.2], SPLIT_SCHEMA["sweep"]["split"])
    assert C.axis_values(ax).tolist() == [0.3, 0.2]
    assert math.isclose(C.axis_values(C.Axis(start=0.2, stop=0.2, num=1))[0], 0.2)


def test_missing_file_and_unknown_study_name():
    with pytest.raises(C.ConfigError, match="no such study file"):
        load_study("does/not/exist.toml")
    with pytest.raises(C.ConfigError, match=r"study = 'nope': no studies/nope.toml; available: .*split_sweep"):
        load_study("nope")


def test_every_shipped_study_validates_full_and_quick():
    found = list_studies()
    assert found, "no study files found"
    for name, _, path in found:
        for quick in (False, True):
            study, cfg, _ = load_study(str(path), quick=quick)
            assert study.name in STUDIES
    assert (ROOT / "studies" / "split_sweep.toml").is_file()


def test_search_vs_gradient_cross_key_checks(tmp_path):
    base = (ROOT / "studies" / "search_vs_gradient.toml").read_text().split("[quick]")[0]
    bad = base.replace("vmax_ratios = [1.25]", "vmax_ratios = [1.001]")
    with pytest.raises(C.ConfigError, match=r"instances.vmax_ratios = 1.001: the velocity cap cannot be met; the "
                                            r"smallest feasible ratio to distance/duration is 1.00"):
        _load(tmp_path, bad)
    bad = base.replace("steps = [0.1, 0.01, 0.001]", "steps = [0.01, 0.1]")
    with pytest.raises(C.ConfigError, match=r"methods.steps = \[0.01, 0.1\]: must be strictly descending"):
        _load(tmp_path, bad)
    bad = base.replace("steps = [0.1, 0.01, 0.001]", "steps = [0.1, 1e-300]")
    with pytest.raises(C.ConfigError, match=r"methods.steps\[1\] = 1e-300: below float64's resolution"):
        _load(tmp_path, bad)
    bad = base.replace('names = ["search", "adam", "lbfgs"]', 'names = ["search", "bfgs"]')
    with pytest.raises(C.ConfigError, match=r"methods.names\[1\] = 'bfgs': must be a non-empty list of distinct"):
        _load(tmp_path, bad)


def test_describe_shows_defaults_as_a_study_file_writes_them(capsys):
    """``study --describe``: TOML, not Python reprs (``True``, tuples, single
    quotes), and the axis syntax."""
    from jaxtraj import cli
    from jaxtraj.config import toml_value

    assert toml_value(True) == "true" and toml_value(("a", "b")) == '["a", "b"]' and toml_value({}) == "{}"
    assert toml_value(((1.0, 0.0), (0.0, 2.0))) == "[[1.0, 0.0], [0.0, 2.0]]" and toml_value(0.5) == "0.5"
    assert cli.main(["study", "--describe", "sweep"]) == 0
    out = capsys.readouterr().out
    assert "  tracking = { poles = true, margins = false }" in out and 'paths = ["measurement", "ekf"]' in out
    assert '"NAME" = { start = A, stop = B, num = N, log = false }' in out and "  peaks = {}" in out
    assert 'default "incremental"' in out and "True" not in out and "('" not in out


def test_did_you_mean_prefers_a_name_that_begins_with_what_was_typed():
    """One helper serves every unknown-name message: a truncated name gets the
    shortest candidate it begins (``tracking.rms`` had been told ``tracking.nis``,
    the closer spelling), a misspelt one the closest spelling, a far one none."""
    from jaxtraj.config import did_you_mean
    from jaxtraj.study.sensitivity import metric_names

    assert did_you_mean("tracking.rms", metric_names(), 0.5) == " (did you mean 'tracking.rms_error'?)"
    assert did_you_mean("tracking.rms_eror", metric_names(), 0.5) == " (did you mean 'tracking.rms_error'?)"
    assert did_you_mean("strat", ["start", "stop"]) == " (did you mean 'start'?)"
    assert did_you_mean("zzz", ["kp", "ki"]) == "" and did_you_mean("", ["sweep"]) == ""
    assert did_you_mean("k", ["kp", "kd"], show=lambda k: "--" + k) == " (did you mean '--kp'?)"


def test_a_utf8_file_with_a_byte_order_mark_reads_as_without_it(tmp_path):
    """A UTF-8 study file from a Windows editor starts with a byte-order mark, which TOML's parser had refused
    as "Invalid statement (at line 1, column 1)" (a review); the mark is dropped, and other encodings are still
    refused by name."""
    text = 'study = "sweep"\ntitle = "µm and °"\n[axes]\n"move.split" = [0.2, 0.3]\n'
    plain, bom, utf16 = tmp_path / "plain.toml", tmp_path / "bom.toml", tmp_path / "utf16.toml"
    plain.write_bytes(text.encode("utf-8"))
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    utf16.write_bytes(text.encode("utf-16"))
    assert C.read_toml(bom) == C.read_toml(plain) and C.read_toml(bom)["title"] == "µm and °"
    with pytest.raises(C.ConfigError, match="not a UTF-8 text file"):
        C.read_toml(utf16)
    bad = b"\xef\xbb\xbf" + b'study = "sweep"\ntitle = "\xff"\n'  # the byte counted from the file's start
    bom.write_bytes(bad)
    at = bad.index(b"\xff")
    with pytest.raises(C.ConfigError, match=rf"not a UTF-8 text file \(byte {at}\)"):
        C.read_toml(bom)


def test_an_unquoted_dotted_axis_and_an_axes_section_read_as_the_quoted_field(tmp_path):
    """``move.distance = [...]`` unquoted in [axes], or an ``[axes.move]`` section, is TOML's nested table; it
    had been refused as "unknown spec field 'move' (did you mean 'move.plan'?)" while [at] read the same form
    (a review). All three forms give the same axes; an unknown field in a group is still named."""
    from jaxtraj.study import specfile as SF

    forms = ['[axes]\n"move.distance" = [10.0, 20.0]\n', "[axes]\nmove.distance = [10.0, 20.0]\n",
             "[axes.move]\ndistance = [10.0, 20.0]\n"]
    got = []
    for i, form in enumerate(forms):
        p = tmp_path / f"s{i}.toml"
        p.write_text(f'study = "sweep"\n{form}')
        got.append(SF.plain_axes(SF.parse_axes(C.read_toml(p)["axes"], str(p))))
    assert got[0] == got[1] == got[2] and list(got[0]) == ["move.distance"]
    with pytest.raises(C.ConfigError, match="unknown spec field 'move.distanse'"):
        SF.parse_axes({"move": {"distanse": [1.0, 2.0]}}, "s.toml")


def test_a_quick_axes_group_table_replaces_one_axis_and_a_field_given_twice_is_refused(tmp_path):
    """``[quick.axes.move] distance = [10.0]`` beside ``[axes.move]`` with two axes had replaced the whole
    group, so --quick silently lost ``move.split`` (a review); the axes merge by their dotted fields. A field
    given quoted and as a group's key is two TOML keys, one of which had been dropped: refused."""
    p = tmp_path / "q.toml"
    p.write_text('study = "sweep"\n[axes.move]\ndistance = [10.0, 20.0, 30.0]\nsplit = [0.2, 0.3]\n'
                 '[outputs]\npeaks = {}\n[quick.axes.move]\ndistance = [10.0]\n')
    for quick, distances in ((False, [10.0, 20.0, 30.0]), (True, [10.0])):
        axes = load_study(str(p), quick=quick)[1]["axes"]
        assert set(axes) == {"move.distance", "move.split"}, axes
        assert axes["move.distance"]["values"] == distances, axes
    p.write_text('study = "sweep"\n[axes]\n"move.distance" = [10.0, 20.0]\nmove.distance = [30.0, 40.0]\n'
                 '[outputs]\npeaks = {}\n')
    with pytest.raises(C.ConfigError, match="axes: 'move.distance' is given twice"):
        load_study(str(p))


_SWEEP = '[axes]\n"controller.kp" = [30.0, 60.0]\n"controller.ki" = [100.0, 200.0]\n'
_ZIP = 'zip = [["controller.kp", "controller.ki"]]\n'
_SENS = 'wrt = ["controller.kp"]\nmetrics = ["tracking.rms_error"]\n'


@pytest.mark.parametrize("text,needle,fixed", [
    (f'study = "sweep"\n{_SWEEP}{_ZIP}[outputs]\ntracking = {{}}\n', "axes.zip: 'zip'",
     f'study = "sweep"\n{_ZIP}{_SWEEP}[outputs]\ntracking = {{}}\n'),
    (f'study = "sensitivity"\n[at]\n"sensor.feedback" = "ekf"\n{_SENS}', "at.wrt: 'wrt'",
     f'study = "sensitivity"\n{_SENS}[at]\n"sensor.feedback" = "ekf"\n'),
    (BASE.replace("[sweep]", 'precision = "float32"\n[sweep]'), "move.precision: 'precision'",
     'precision = "float32"\n' + BASE),
    # in [quick] too: its own tables are checked the same way (it had said "'zip' not in the file's axes")
    (f'study = "sweep"\n{_SWEEP}[outputs]\ntracking = {{}}\n[quick.axes]\n"controller.kp" = [30.0]\n'
     f'"controller.ki" = [100.0]\n{_ZIP}', "quick.axes.zip: 'zip'",
     f'study = "sweep"\n{_SWEEP}[outputs]\ntracking = {{}}\n[quick]\n{_ZIP}[quick.axes]\n'
     '"controller.kp" = [30.0]\n"controller.ki" = [100.0]\n'),
])
def test_a_file_key_written_below_a_table_line_is_refused_saying_where_it_goes(tmp_path, text, needle, fixed):
    """TOML reads every key below a [table] line as part of it: ``zip = [...]`` below [axes] is axes.zip,
    which had been refused as "unknown spec field 'zip'; fields are group.name ..." (a new-user review, who
    wrote it there as the README's sentence suggests). The refusal now says it is the file's key and where
    it goes; the same file with the keys above the first table loads."""
    with pytest.raises(C.ConfigError, match=re.escape(needle) + r" is a key of (the study file|\[quick\]), "
                       r"not of \[[\w.]+\]: write it above (the first \[table\] line|the \[quick.axes\] line)"):
        _load(tmp_path, text)
    _load(tmp_path, fixed, quick="[quick" in fixed)
