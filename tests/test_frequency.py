"""The open loop's frequency response behind `simulate --figure` (jaxtraj.frequency):
it is the loop whose margins closed_loop reports, it equals python-control's
response of the same sampled loop, and the figures mark the margins."""

import json

import jax
import numpy as np
import pytest

from jaxtraj import answers, cli
from jaxtraj import closed_loop as CL
from jaxtraj import frequency as Fq
from jaxtraj import pid as PID
from jaxtraj import plant as Pl
from jaxtraj import specs as S

DEFAULT = S.parse({})  # the CLI's default case: kp 50, ki 200, kd 0.2, T = 1 ms, ZOH plant of eq. (37)


@pytest.fixture(scope="module")
def fr():
    return Fq.open_loop_response(DEFAULT)


def _default_loop():
    c = DEFAULT.controller
    A, B = Pl.state_space(Pl.paper_servo())
    return Pl.discretize(A, B, DEFAULT.loop.dt), PID.PIDGains(c.kp, c.ki, c.kd), c.tf


def test_margins_are_those_closed_loop_reports(fr):
    d, gains, tf = _default_loop()
    mg = jax.jit(CL.margins)(d.Ad, d.Bd, gains, DEFAULT.loop.dt, tf)
    # the same function on the same loop: equal to the last bits but for the plant's build order
    assert fr.gain_margin == pytest.approx(float(mg.gain_margin), rel=1e-12)
    assert fr.phase_margin == pytest.approx(float(mg.phase_margin), rel=1e-12)
    assert fr.phase_crossover == pytest.approx(float(mg.phase_crossover), rel=1e-12)
    assert fr.gain_crossover == pytest.approx(float(mg.gain_crossover), rel=1e-12)
    assert np.isfinite([fr.gain_margin, fr.phase_margin, fr.phase_crossover, fr.gain_crossover]).all()


def test_response_at_the_crossovers_reproduces_the_margins(fr):
    # the crossovers are points of the grid, so the curves drawn pass through the marked points
    i_pc, i_gc = (int(np.flatnonzero(fr.w == x)[0]) for x in (fr.phase_crossover, fr.gain_crossover))
    # |L| = 1 at the gain crossover (60 bisection steps: to 1e-9 dB), 180 + arg L there = the phase margin
    assert abs(fr.magnitude_db[i_gc]) < 1e-9
    assert fr.phase_deg[i_gc] == pytest.approx(fr.phase_margin - 180.0, abs=1e-9)
    # arg L = -180 deg (mod 360) at the phase crossover, 1 / |L| there = the gain margin
    assert (fr.phase_deg[i_pc] + 180.0 + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-7)
    assert 10 ** (-fr.magnitude_db[i_pc] / 20) == pytest.approx(fr.gain_margin, rel=1e-9)
    assert fr.L_gain_crossover == pytest.approx(fr.L[i_gc], rel=1e-15)


def test_margins_read_off_the_grid_alone_agree(fr):
    """Without the inserted crossovers: linear interpolation in log w between grid points finds
    the same margins, to what a 2000-point grid over five decades resolves (0.05 deg, 0.1 %)."""
    keep = (fr.w != fr.phase_crossover) & (fr.w != fr.gain_crossover)
    lw, mag, ph = np.log(fr.w[keep]), fr.magnitude_db[keep], fr.phase_deg[keep]
    k = int(np.flatnonzero(np.diff(np.sign(mag)) != 0)[0])
    x = lw[k] - mag[k] * (lw[k + 1] - lw[k]) / (mag[k + 1] - mag[k])
    assert np.interp(x, lw, ph) + 180.0 == pytest.approx(fr.phase_margin, abs=0.05)
    assert np.exp(x) == pytest.approx(fr.gain_crossover, rel=1e-3)
    j = int(np.flatnonzero(np.diff(np.sign(ph + 180.0)) != 0)[0])
    y = lw[j] - (ph[j] + 180.0) * (lw[j + 1] - lw[j]) / (ph[j + 1] - ph[j])
    assert 10 ** (-np.interp(y, lw, mag) / 20) == pytest.approx(fr.gain_margin, rel=1e-3)


@pytest.mark.filterwarnings("ignore:stability_margins")
def test_response_equals_python_control(fr):
    control = pytest.importorskip("control")
    d, (kp, ki, kd), tf = _default_loop()
    dt = DEFAULT.loop.dt
    Gp = control.ss(np.asarray(d.Ad), np.asarray(d.Bd)[:, :1], np.array([[1.0, 0.0]]), np.zeros((1, 1)), dt)
    Cz = (control.tf([kp], [1], dt) + control.tf([ki * dt, 0], [1, -1], dt)
          + control.tf([kd, -kd], [tf + dt, -tf], dt))
    # in state-space form: the product as a transfer function is a polynomial ratio with a double root at
    # z = 1, which loses about 1e-5 relative when evaluated near it (at low frequency)
    ref = np.asarray(control.frequency_response(control.ss(Cz) * Gp, fr.w).complex)
    # |L| spans 10^-4 .. 10^6 over the grid: each value to 1e-10 relative (it agrees to about 3e-13)
    assert np.all(np.abs(fr.L - ref) <= 1e-10 * np.abs(ref))
    gm, pm, _, wpc, wgc, _ = control.stability_margins(Cz * Gp)
    assert (fr.gain_margin, fr.phase_margin) == pytest.approx((gm, pm), rel=1e-7)
    assert (fr.phase_crossover, fr.gain_crossover) == pytest.approx((wpc, wgc), rel=1e-7)


def test_figures_mark_the_margins(fr, tmp_path):
    from jaxtraj import plots

    bode = plots.bode(fr, "t")
    labels = [t.get_text() for ax in bode.axes for t in ax.get_legend().get_texts()]
    assert any(f"gain margin {fr.gain_margin:.3g}" in s for s in labels)
    assert any(f"phase margin {fr.phase_margin:.1f} deg" in s for s in labels)
    # the marked points lie on the drawn curves: 0 dB at the gain crossover, -180 deg at the phase crossover
    am, ap = bode.axes
    pts = {ln.get_label(): ln.get_xydata()[0] for ax in (am, ap) for ln in ax.lines if ln.get_marker() in "os"}
    gc = next(v for k, v in pts.items() if k.startswith("gain crossover"))
    pc = next(v for k, v in pts.items() if k.startswith("phase crossover"))
    assert gc[1] == pytest.approx(0.0, abs=1e-9) and pc[1] == pytest.approx(-180.0, abs=1e-6)
    ny = plots.nyquist(fr, "t")
    pm_point = next(ln for ln in ny.axes[0].lines if ln.get_label().startswith("gain crossover")).get_xydata()[0]
    assert np.hypot(*pm_point) == pytest.approx(1.0, abs=1e-9)  # on the unit circle
    assert np.degrees(np.arctan2(pm_point[1], pm_point[0])) % 360 - 180 == pytest.approx(fr.phase_margin, abs=1e-6)
    written = answers.simulate_figures(DEFAULT, tmp_path / "new" / "dir")
    assert [p.rsplit("/", 1)[1] for p in written] == ["bode.png", "nyquist.png"]
    assert all((tmp_path / "new" / "dir" / n).stat().st_size > 10_000 for n in ("bode.png", "nyquist.png"))


def test_figure_flag_refuses_a_file_in_one_line(tmp_path, capsys):
    f = tmp_path / "a.txt"
    f.write_text("x")
    for target in (f, f / "sub"):
        assert cli.main(["simulate", "--figure", str(target)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("jaxtraj: error: --figure = ") and "file" in err and len(err.splitlines()) == 1, err
    assert f.read_text() == "x"
    # a command refused for another reason leaves no folder behind
    assert cli.main(["simulate", "--figure", str(tmp_path / "not" / "made"), "--plan", "optimum", "--vmax", "50"]) == 2
    assert "--vmax = 50" in capsys.readouterr().err and not (tmp_path / "not").exists()
    # a folder that cannot be made: refused naming the flag, before the run (it had failed after it)
    assert cli.main(["simulate", "--figure", "/proc/jaxtraj-no-such/x"]) == 2  # /proc takes no new folder
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxtraj: error: --figure = '/proc/jaxtraj-no-such/x': the folder cannot be made"), err


def test_figure_flag_reaches_the_answer(tmp_path, capsys, monkeypatch):
    """The flag's wiring, without compiling the loop (answers.simulate is tested above and by test_cli)."""
    seen = {}

    def fake(specs, figure=None):
        seen["figure"] = figure
        return {"figures": [f"{figure}/bode.png", f"{figure}/nyquist.png"]}

    monkeypatch.setattr(answers, "simulate", fake)
    assert cli.main(["simulate", "--figure", str(tmp_path / "f"), "--json"]) == 0
    assert seen["figure"] == str(tmp_path / "f")
    assert json.loads(capsys.readouterr().out)["figures"][0].endswith("bode.png")
