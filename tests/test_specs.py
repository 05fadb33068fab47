"""The typed specs (jaxtraj/specs.py): every field declared once, one message
for a bad value whichever door it comes through (study file, CLI flag, Python
keyword), the checks across fields, round trips, and plan files written by
``jaxtraj optimize --json``."""

import contextlib
import io
import json
from pathlib import Path

import pytest

from jaxtraj import build as B
from jaxtraj import cli
from jaxtraj import config as C
from jaxtraj import specs as S
from jaxtraj.config import ConfigError
from jaxtraj.study import load_study


def _main(capsys, *argv):
    rc = cli.main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def _sweep_file(tmp_path: Path, at: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text('study = "sweep"\n[at]\n' + at + '\n[axes]\n"move.distance" = [100.0, 120.0]\n'
                 "[outputs]\npeaks = {}\n", encoding="utf-8")
    return p


def _message(fn) -> str:
    with pytest.raises(ConfigError) as e:
        fn()
    return str(e.value)


# ---------------------------------------------------------------------------
# 1. the same bad value, the same message, through the three doors


@pytest.mark.parametrize("dotted,flag,value,allowed", [
    ("controller.kp", "--kp", -1.0, "must be a finite number >= 0"),
    ("move.split", "--split", 0.7, "must be a finite number in (0, 0.5]"),
    ("loop.dt", "--dt", 0.0, "must be a finite number > 0"),
])
def test_bad_value_same_message_through_three_doors(tmp_path, capsys, dotted, flag, value, allowed):
    group, name = dotted.split(".")
    tail = f" = {value!r}: {allowed}"
    # a study file: [at] of a sweep, named at.group.name
    p = _sweep_file(tmp_path, f'"{dotted}" = {value!r}')
    from_file = _message(lambda: load_study(str(p)))
    # the CLI: the flag, exit status 2, one line on stderr, nothing on stdout
    rc, out, err = _main(capsys, "simulate", flag, repr(value))
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1, err
    # Python: the dotted name
    with pytest.raises(ValueError) as e:  # a ConfigError is a ValueError
        S.make(**{group: {name: value}})
    assert type(e.value) is ConfigError
    from_make = str(e.value)
    # each names the field its own way, then the identical value and allowed range
    assert from_file == f"{p}: at.{dotted}{tail}"
    assert err.strip() == f"jaxtraj: error: {flag}{tail}"
    assert from_make == f"jaxtraj.specs.make: {dotted}{tail}"
    # dotted keys at the top are the same door as nested tables
    assert _message(lambda: S.make(**{dotted: value})) == from_make


def test_type_errors_name_the_field():
    assert _message(lambda: S.make(controller={"kp": True})) == \
        "jaxtraj.specs.make: controller.kp = True: must be a finite number >= 0"
    assert _message(lambda: S.make(seeds={"count": 8.0})).endswith("seeds.count = 8.0: must be an integer in "
                                                                   "[1, 2147483647]")
    assert "sensor.feedback = 'kalman': must be one of 'encoder', 'measurement', 'ekf', 'ekf_model'" in \
        _message(lambda: S.make(sensor={"feedback": "kalman"}))
    assert "controller.feedforward = 1: must be true or false" in _message(
        lambda: S.make(controller={"feedforward": 1}))
    assert "move.duration = nan" in _message(lambda: S.make(move={"duration": float("nan")}))


# ---------------------------------------------------------------------------
# 2. unknown keys name the nearest valid one


def test_unknown_key_names_the_nearest_valid_one(tmp_path):
    msg = _message(lambda: S.make(controller={"kpp": 80.0}))
    assert "unknown key 'controller.kpp' (did you mean 'controller.kp'?)" in msg
    msg = _message(lambda: S.make(**{"controller.kpp": 80.0}))
    assert "unknown key 'controller.kpp' (did you mean 'controller.kp'?)" in msg
    msg = _message(lambda: S.make(contoller={"kp": 80.0}))
    assert "unknown key 'contoller' (did you mean 'controller'?)" in msg
    assert "valid keys: move, plant, controller, sensor, filter, loop, seeds" in msg
    msg = _message(lambda: S.field("controler.kp"))
    assert "unknown spec field 'controler.kp' (did you mean 'controller.kp'?)" in msg
    # a study file: the hint as well
    p = _sweep_file(tmp_path, '"controller.kpp" = 80.0')
    msg = _message(lambda: load_study(str(p)))
    assert msg.startswith(str(p)) and "(did you mean " in msg and "controller.kp'?)" in msg
    # a key nothing is near gets no hint, but the list of valid keys
    msg = _message(lambda: S.make(controller={"zzzzzz": 1.0}))
    assert "did you mean" not in msg and "valid keys: controller.form, controller.kp" in msg


def test_unknown_key_in_a_study_file_is_named_as_the_file_names_it(tmp_path):
    # parse_at promises "spec fields named at.group.name in messages"; a bad value is
    # (at.controller.kp = -1.0), an unknown key should be too
    p = _sweep_file(tmp_path, '"controller.kpp" = 80.0')
    msg = _message(lambda: load_study(str(p)))
    assert "unknown key 'at.controller.kpp' (did you mean 'at.controller.kp'?)" in msg, msg


# ---------------------------------------------------------------------------
# 3. checks across fields: refused naming both fields; the partner alone passes


@pytest.mark.parametrize("bad,names,fine", [
    (dict(loop={"dt": 2.0}), ("loop.dt", "move.duration"), dict(loop={"dt": 0.1})),
    (dict(controller={"antiwindup": "clamp"}), ("controller.antiwindup", "controller.u_limit"),
     dict(controller={"antiwindup": "clamp", "u_limit": 36.0})),
    (dict(sensor={"feedback": "measurement", "y": 0.0}), ("sensor.y", "sensor.feedback"),
     dict(sensor={"feedback": "encoder", "y": 0.0})),
    (dict(plant={"inductance": 2e-3, "mode_freq": 8.0}), ("plant.mode_freq", "plant.inductance"),
     dict(plant={"mode_freq": 8.0})),
    (dict(sensor={"feedback": "ekf_model"}, plant={"inductance": 2e-3}), ("sensor.feedback", "plant.inductance"),
     dict(sensor={"feedback": "ekf"}, plant={"inductance": 2e-3})),
    # after the last sample (2.499 s of a 2.5 s run in steps of 1 ms), the step would act on nothing
    (dict(loop={"load_step_time": 2.5}), ("loop.load_step_time", "move.duration", "loop.settle", "loop.dt"),
     dict(loop={"load_step_time": 2.499})),
], ids=["dt-duration", "antiwindup-u_limit", "sensor_y-feedback", "inductance-mode", "ekf_model-inductance",
        "load_step_time-horizon"])
def test_cross_field_checks_name_both_fields(bad, names, fine):
    msg = _message(lambda: S.make(**bad))
    for n in names:
        assert n in msg, (n, msg)
    S.make(**fine)  # the same fields in an allowed combination


@pytest.mark.parametrize("p0,needle", [
    ([[1.0, 0.0], [0.0, -1.0]], "must be positive definite"),
    ([[1.0, 2.0], [2.0, 1.0]], "must be positive definite"),
    ([[1.0, 0.5], [0.0, 1.0]], "must be symmetric"),
])
def test_a_filter_prior_that_is_not_a_covariance_is_refused(p0, needle):
    msg = _message(lambda: S.make(sensor={"feedback": "ekf"}, filter={"p0": p0}))
    assert f"filter.p0 = {p0}: {needle}" in msg


def test_the_seed_range_is_checked_where_seeds_count_seeds_run():
    """``seeds.first + seeds.count <= 2**31`` binds a Monte Carlo run alone: a
    single run (simulate, tune) uses ``seeds.first`` only, and ``--seed
    2147483000`` had been refused as ``--count = 1000``, a flag those commands
    do not have."""
    late = S.make(seeds={"first": 2**31 - 10})
    S.check(late)  # one run, seed 2**31 - 10
    S.check(S.make(seeds={"first": 2**31 - 10, "count": 10}), paths=("measurement",))
    msg = _message(lambda: S.check(late, paths=("measurement",)))
    assert "seeds.count = 1000: seeds.first + seeds.count must be <= 2**31" in msg, msg


def test_cross_field_messages_name_flags_through_the_cli(capsys):
    rc, _, err = _main(capsys, "simulate", "--dt", "2")
    assert rc == 2 and err.strip() == "jaxtraj: error: --dt = 2: must be below --duration (2 s)"
    rc, _, err = _main(capsys, "simulate", "--antiwindup", "clamp")
    assert rc == 2 and "--antiwindup = 'clamp'" in err and "--u-limit > 0" in err
    assert len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------
# 4. declarations


def test_every_field_declared_with_doc_kind_unit_and_unique_flag():
    assert len(S.FIELDS) == sum(len(g) for g in S.GROUPS.values()) > 40
    for k, f in S.FIELDS.items():
        assert isinstance(f, C.Field), k
        assert f.kind in ("float", "int", "str", "bool", "matrix"), k
        assert isinstance(f.doc, str) and len(f.doc) > 5, k
        assert isinstance(f.unit, str), k
        assert isinstance(f.allowed(), str) and f.allowed(), k
        if f.kind == "str":
            assert f.choices is not None or k == "move.plan", k
    # floats carry their unit ("" for the dimensionless ones)
    units = {k: f.unit for k, f in S.FIELDS.items() if f.kind == "float"}
    assert units["move.duration"] == "s" and units["move.distance"] == "mm" and units["controller.kp"] == "V/mm"
    assert units["controller.ki"] == "V/(mm s)" and units["loop.dt"] == "s" and units["sensor.azimuth_std"] == "rad"
    for k in ("move.split", "move.shape", "plant.inertia_scale", "filter.nees_limit"):
        assert units[k] == "", k
    assert set(S.SWEEPABLE) == set(units)
    # the spec types hold the declared defaults
    assert S.flat(S.Specs()) == {k: f.default for k, f in S.FIELDS.items()}
    # describe() lists every field once, in declaration order
    d = S.describe()
    assert [r["field"] for r in d] == list(S.FIELDS)
    for r in d:
        f = S.FIELDS[r["field"]]
        assert (r["unit"], r["doc"], r["type"], r["allowed"]) == (f.unit, f.doc, f.kind, f.allowed())
    assert [r["field"] for r in S.describe(["loop"])] == [f"loop.{k}" for k in S.GROUPS["loop"]]
    # flag names are unique, and the CLI's parser takes them all (argparse refuses duplicates)
    flags = [S.flag_name(k) for k in S.FIELDS]
    assert len(set(flags)) == len(flags)
    assert S.flag_name("controller.kp") == "--kp" and S.flag_name("sensor.x") == "--sensor-x"
    assert S.flag_name("controller.u_limit") == "--u-limit" and S.flag_name("seeds.first") == "--seed"
    cli.build_parser()


# ---------------------------------------------------------------------------
# 5. round trips


def _rich_specs():
    return S.make(
        move={"duration": 1.5, "distance": -80.0, "split": 0.3, "shape": 0.6, "plan": "optimum", "vmax": 90.0},
        plant={"inertia_scale": 1.2, "discretization": "tustin", "mode_freq": 8.0},
        controller={"form": "positional", "kp": 80.0, "u_limit": 36.0, "antiwindup": "backcalc",
                    "feedforward": True, "derivative": "measurement"},
        sensor={"feedback": "ekf", "heading": -1.5, "x": 50.0},
        filter={"p0": [[0.01, 0.001], [0.001, 2.0]], "q": 10.0},
        loop={"dt": 5e-4, "settle": 0.2, "load": 0.01},
        seeds={"count": 16, "first": 3, "root": 7})


def test_to_raw_parse_round_trip():
    for specs in (S.Specs(), _rich_specs()):
        raw = S.to_raw(specs)
        assert S.parse(raw) == specs
        # and through JSON (the manifest stores the raw form)
        assert S.parse(json.loads(json.dumps(raw))) == specs
    rich = _rich_specs()
    assert rich.filter.p0 == ((0.01, 0.001), (0.001, 2.0)) and rich.sensor.heading == -1.5
    assert rich.controller.feedforward is True and rich.move.distance == -80.0
    # a base: fields not given keep the base's value
    again = S.parse({"controller": {"ki": 1.0}}, base=rich)
    assert again.controller.ki == 1.0 and again.controller.kp == 80.0 and again.move == rich.move


def test_replace_and_get():
    base = _rich_specs()
    new = S.replace(base, {"controller.kp": 120.0, "move.split": 0.25})
    assert S.get(new, "controller.kp") == 120.0 and S.get(new, "move.split") == 0.25
    assert S.get(base, "controller.kp") == 80.0 and S.get(base, "move.split") == 0.3  # unchanged
    assert isinstance(new, S.Specs) and isinstance(new.controller, S.Controller)
    changed = {k for k in S.FIELDS if S.get(new, k) != S.get(base, k)}
    assert changed == {"controller.kp", "move.split"}
    assert S.flat(new) == {**S.flat(base), "controller.kp": 120.0, "move.split": 0.25}


# ---------------------------------------------------------------------------
# 6. plan files from `jaxtraj optimize --json`


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["optimize", "--duration", "2", "--distance", "120", "--starts", "4", "--json"])
    assert rc == 0
    data = json.loads(buf.getvalue())
    p = tmp_path_factory.mktemp("plans") / "optimum.json"
    p.write_text(buf.getvalue(), encoding="utf-8")
    return p, data


def test_plan_file_is_accepted_and_reaches_the_builder(plan_file):
    p, data = plan_file
    assert data["status"] == "ok" and 0 < data["split"] <= 0.5 and 0 < data["shape"] <= 1
    assert S.read_plan(str(p)) == data
    specs = S.make(move={"plan": str(p)})
    assert specs.move.plan == str(p) and specs.move.split == 0.21  # the spec keeps its own split ...
    v = B.values_of(specs)
    assert v["move.split"] == data["split"] and v["move.shape"] == data["shape"]  # ... the builder the file's
    assert B.static_of(specs).plan == "file"
    # the family's optimum (README): 144/25 D/T^2 at split 0.5, shape 6/11
    assert data["peak_acceleration"] == pytest.approx(144 / 25 * 120 / 4, rel=1e-6)


@pytest.mark.parametrize("edit,needle", [
    (lambda d: {**d, "status": "infeasible"}, "has status 'infeasible', not 'ok'"),
    (lambda d: {**d, "split": 0.7}, "its split 0.7 / shape"),
    (lambda d: {k: v for k, v in d.items() if k != "shape"}, "must be the output of 'jaxtraj optimize --json'"),
    (lambda d: {**d, "duration": "2"}, "its duration = '2' is not a finite number"),
])
def test_bad_plan_files_are_refused(tmp_path, capsys, plan_file, edit, needle):
    _, data = plan_file
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(edit(data)), encoding="utf-8")
    msg = _message(lambda: S.read_plan(str(bad)))
    assert f"move.plan = {str(bad)!r}" in msg and needle in msg, msg
    msg = _message(lambda: S.make(move={"plan": str(bad)}))
    assert msg.startswith("jaxtraj.specs.make: move.plan = ") and needle in msg
    rc, out, err = _main(capsys, "simulate", "--plan", str(bad))
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1 and f"--plan = {str(bad)!r}" in err
    assert needle in err


def test_a_plan_files_split_is_checked_as_a_given_split_is(tmp_path, capsys, plan_file):
    """A split of 1e-300 given as move.split is refused; the same split in a plan file had run, every row
    flagged and NaN, after --check passed (a study-files review)."""
    _, data = plan_file
    bad = tmp_path / "tiny.json"
    bad.write_text(json.dumps({**data, "split": 1e-300}), encoding="utf-8")
    needle = "its split 1e-300: a ramp of 1e-300 of the duration is rounded away against it"
    msg = _message(lambda: S.make(move={"plan": str(bad), "duration": data["duration"], "distance": data["distance"]}))
    assert f"move.plan = {str(bad)!r}: {needle}" in msg, msg
    rc, out, err = _main(capsys, "simulate", "--plan", str(bad), "--duration", str(data["duration"]),
                         "--distance", str(data["distance"]))
    assert rc == 2 and out == "" and f"--plan = {str(bad)!r}: {needle}" in err, err
    study = tmp_path / "s.toml"
    study.write_text(f'study = "sweep"\ntitle = "t"\n[at]\n"move.duration" = {data["duration"]}\n'
                     f'"move.distance" = {data["distance"]}\n"move.plan" = "{bad}"\n[axes]\n'
                     '"controller.kp" = [20.0, 50.0]\n[outputs]\ntracking = {}\n')
    rc, _, err = _main(capsys, "study", str(study), "--check")
    assert rc == 2 and f"at.move.plan = {str(bad)!r}: {needle}" in err, err


def test_plan_file_missing_or_not_json_or_with_family_or_split(tmp_path, capsys, plan_file):
    p, _ = plan_file
    assert "no such file" in _message(lambda: S.make(move={"plan": str(tmp_path / "none.json")}))
    junk = tmp_path / "junk.json"
    junk.write_text("{not json", encoding="utf-8")
    assert "not a readable JSON file" in _message(lambda: S.make(move={"plan": str(junk)}))
    msg = _message(lambda: S.make(move={"plan": str(p), "family": "cubic"}))
    assert "move.plan" in msg and "move.family = 'cubic'" in msg
    assert "must be one of 'split', 'optimum'" in _message(lambda: S.make(move={"plan": "best"}))
    rc, _, err = _main(capsys, "simulate", "--plan", str(p), "--split", "0.3")
    assert rc == 2 and "--split = 0.3: --plan" in err and "sets the split and shape" in err


def test_plan_file_of_another_move_is_not_tracked_on_this_one(tmp_path, plan_file):
    # a plan file holds the optimum of one move (its duration and distance); specs whose
    # move differs must be refused (or take the file's move), not track the file's split
    # and shape on another move
    _, data = plan_file
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**data, "duration": 1.5, "distance": 80.0}), encoding="utf-8")
    try:
        specs = S.make(move={"plan": str(other)})  # move.duration 2, move.distance 120 (the defaults)
    except ConfigError as e:
        assert "duration" in str(e) or "distance" in str(e), str(e)
        return
    v = B.values_of(specs)
    assert (v["move.duration"], v["move.distance"]) == (1.5, 80.0), \
        f"plan file of 1.5 s / 80 mm tracked on a {v['move.duration']:g} s / {v['move.distance']:g} mm move"
