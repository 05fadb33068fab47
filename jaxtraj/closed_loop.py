r"""Closed-loop tracking (Section 4.2, Fig. 6): one ``lax.scan`` over time.

Loop timing (``docs/conventions.md``): at step ``k`` (time ``t_k = k dt``, never
accumulated) the sensor reads the state ``x_k``, the controller computes
``u_k`` from ``e_k = r_k - y_k``, and ``u_k`` is held over ``[t_k, t_{k+1})``:
``x_{k+1} = Ad x_k + Bd [u_k, Fc_k]`` (zero-order hold; ``Fc_k`` the load
torque: constant, a step, and white random torque, :func:`load_torque`).
The reference ``r_k`` is the planned position of a
:class:`jaxtraj.profile.Profile`; the planned velocity and acceleration feed
the optional feedforward. The sensor is exact, or an encoder with Gaussian
noise of standard deviation ``noise`` [mm]: the run's noise is the array
``jax.random.normal(key, (n_steps, width))``, each step computing its own row
(:mod:`jaxtraj.noise`). :func:`track` takes the sensor and estimator as a pluggable
:class:`jaxtraj.feedback.Feedback` (range/azimuth measurement, or the EKF of
:mod:`jaxtraj.ekf`), which reads ``x_k`` and gives the controller its
feedback ``y_k``, and is advanced with ``u_k``.

``record="trajectory"`` keeps the time series; ``record="metrics"`` keeps
running sums only, so memory does not grow with the horizon. Metrics:
RMS, maximum and final tracking error; overshoot and settling time after the
move ends (when the error last came into the ``settle_band``; ``inf`` when it
is still outside the band at the last sample, i.e. not settled within
``loop.settle``, which may be 0); peak |u|; share of steps saturated; peak carriage acceleration;
control effort ``sum(u^2) dt``; the residual vibration of the arm tip after
the move (with :class:`jaxtraj.plant.FlexMode`; the encoder still reads the
carriage); and a status (non-finite or diverged runs are flagged, not raised,
so a batch goes on).

:func:`stability` gives the closed-loop poles, spectral radius and a stable
flag of each gain set without simulating, and :func:`margins` the open
loop's gain and phase margins (both checked against python-control).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtraj import feedback as _fb
from jaxtraj import noise as _noise
from jaxtraj import pid as _pid
from jaxtraj import profile as P
from jaxtraj import status as _status
from jaxtraj._checks import check_real

__all__ = ["LoopOptions", "Metrics", "Trajectory", "step_acceleration", "simulate", "track", "load_torque",
           "LOAD_STREAM", "Stability", "stability", "controller_state_space", "Margins", "margins", "open_loop"]


class LoopOptions(NamedTuple):
    """Traced settings of one closed-loop run (``n_steps`` is static)."""

    dt: float = 1e-3
    n_steps: int = 2500
    load: float = 0.0  # constant load torque Fc [N m]
    load_step: float = 0.0  # a load torque step [N m] added from load_step_time on
    load_step_time: float = 0.0  # [s]
    load_noise: float = 0.0  # white random load torque, standard deviation per step [N m] (needs a key)
    noise: float = 0.0  # encoder noise standard deviation [mm]
    settle_band: float = 0.01  # settling band [mm]
    diverge: float = 1e3  # |position| beyond diverge * |distance| (and 1 mm): diverged


class Metrics(NamedTuple):
    rms_error: jax.Array
    max_error: jax.Array
    final_error: jax.Array
    overshoot: jax.Array
    settling_time: jax.Array
    peak_control: jax.Array
    saturated_share: jax.Array
    peak_acceleration: jax.Array
    control_effort: jax.Array
    residual_vibration: jax.Array  # max |arm tip - distance| after the move (NaN without a flexible mode)
    status: jax.Array


class Trajectory(NamedTuple):
    """Time on the leading axis."""

    t: jax.Array
    reference: jax.Array
    position: jax.Array
    velocity: jax.Array
    control: jax.Array
    error: jax.Array
    feedback: jax.Array  # what the controller was fed (measured or estimated position)


def step_acceleration(velocity, dt) -> np.ndarray:
    """A recorded run's acceleration as its ``peak_acceleration`` takes it:
    over each step, ``(v[k+1] - v[k]) / dt``, at the step's start (time on the
    last axis); NaN at the last sample, whose step's end state is not recorded.
    On the host, for figures: ``np.gradient``'s central difference averages two
    steps, which halves a step-to-step noise, so a panel drawn from it showed
    half the peak that the metric reports for a loop fed a noisy measurement."""
    v = np.asarray(velocity, dtype=float)
    a = np.full(v.shape, np.nan)
    a[..., :-1] = np.diff(v, axis=-1) / dt
    return a


def simulate(profile: P.Profile, Ad, Bd, gains: _pid.PIDGains, pid_opts: _pid.PIDOptions = _pid.PIDOptions(),
             opts: LoopOptions = LoopOptions(), key=None, record: str = "metrics"):
    """Run the loop for ``opts.n_steps`` steps with the encoder sensor; see
    the module docstring.

    ``Ad``, ``Bd`` are the discretised plant (position first, velocity
    second; inputs voltage and load torque). Returns :class:`Metrics`, or
    ``(Metrics, Trajectory)`` with ``record="trajectory"``.
    """
    m, _, tr = _loop(profile, Ad, Bd, gains, pid_opts, opts, _fb.encoder(opts.noise), key, record)
    return m if record == "metrics" else (m, tr)


def track(profile: P.Profile, Ad, Bd, gains: _pid.PIDGains, feedback: _fb.Feedback,
          pid_opts: _pid.PIDOptions = _pid.PIDOptions(), opts: LoopOptions = LoopOptions(), key=None,
          record: str = "metrics", n_active=None):
    """The loop with a pluggable sensor and estimator (:mod:`jaxtraj.feedback`):
    returns ``(Metrics, estimation)``, or ``(Metrics, estimation, Trajectory)``
    with ``record="trajectory"``; ``estimation`` maps the feedback path's
    metric names (e.g. :data:`jaxtraj.feedback.ESTIMATION_METRICS`) to
    scalars. A diverged estimator sets the status to ``DIVERGED``. With
    ``key=None`` the noise is zero.

    ``n_active`` (traced, clipped to 1 ... ``opts.n_steps``): the metrics are
    those of the run's first ``n_active`` steps, as a run of that many steps
    gives them (the same noise: step k draws its own numbers, which needs the
    noise drawn in the step, :func:`jaxtraj.noise.in_step`), while the scan
    runs ``opts.n_steps``. Points of one compiled call with different
    horizons (the sensitivity kind's one-at-a-time durations) each get their
    own. A recorded trajectory is the whole run's."""
    m, est, tr = _loop(profile, Ad, Bd, gains, pid_opts, opts, feedback, key, record, n_active)
    return (m, est) if record == "metrics" else (m, est, tr)


#: the random load torque's noise comes from fold_in(key, LOAD_STREAM), independent of the sensor's
LOAD_STREAM = 0x10AD


def load_torque(opts: LoopOptions, t, key=None):
    """The load torque [N m] at the sample times ``t``, held over each step:
    the constant ``load``, plus ``load_step`` from ``load_step_time`` on,
    plus white Gaussian torque of standard deviation ``load_noise`` drawn
    from ``fold_in(key, LOAD_STREAM)`` (zero without a key)."""
    dtype = t.dtype
    fc = jnp.asarray(opts.load, dtype) + jnp.where(t >= opts.load_step_time, jnp.asarray(opts.load_step, dtype), 0.0)
    if not _draws_load(opts, key):
        return fc
    w = jax.random.normal(jax.random.fold_in(key, LOAD_STREAM), t.shape, jnp.float32).astype(dtype)
    return fc + jnp.asarray(opts.load_noise, dtype) * w


def _draws_load(opts: LoopOptions, key) -> bool:
    # no draw for a static zero: random numbers are a large share of a loop step's cost
    return key is not None and not (isinstance(opts.load_noise, (int, float)) and opts.load_noise == 0)


def _check_loop(Ad, gains, pid_opts, opts: LoopOptions):
    """Raise ``ValueError`` for bad concrete inputs of a direct call, naming the
    field (traced values, a sweep's rows, are not checked: the specs checked
    them). A misspelt option (``derivative="Error"``) had run another
    controller, and a negative ``dt`` or zero ``n_steps`` had given metrics
    with status OK (an API review; docs/faults.md, case 126)."""
    _pid.check_gains(gains, pid_opts, opts.dt)
    n = opts.n_steps
    # a whole number in any spelling (2500, 2500.0, np.int64, a concrete 0-d array) is a step count; a string
    # is not a number (float("2500") would have read it as one, and float("abc") failed in Python's words)
    number = not isinstance(n, (bool, str, bytes)) and np.ndim(n) == 0 and np.issubdtype(np.asarray(n).dtype,
                                                                                           np.number)
    if not number or not (np.isfinite(v := float(n)) and v == int(v) and v >= 1):
        if number:  # as typed where it is a Python number, else its value (a 0-d array: -3.0)
            shown = n if isinstance(n, (int, float)) else v
        else:  # a string as typed, a sequence as a list
            shown = n if isinstance(n, (str, bytes)) or np.ndim(n) == 0 else np.asarray(n).tolist()
        raise ValueError(f"n_steps = {shown!r}: must be a whole number >= 1")
    for name in ("settle_band", "noise", "load_noise", "load_step_time"):
        check_real(name, getattr(opts, name), lo=0.0)
    check_real("diverge", opts.diverge, lo=0.0, lo_open=True)
    for name in ("load", "load_step"):
        check_real(name, getattr(opts, name))
    if not jnp.issubdtype(jnp.result_type(Ad), jnp.floating):
        raise ValueError(f"Ad of dtype {jnp.dtype(jnp.result_type(Ad)).name}: the plant sets the loop's float dtype "
                         "(float32 or float64)")


def _loop(profile, Ad, Bd, gains, pid_opts, opts, fb, key, record, n_active=None):
    if record not in ("metrics", "trajectory"):
        raise ValueError(f"record = {record!r}: must be 'metrics' or 'trajectory'")
    _check_loop(Ad, gains, pid_opts, opts)
    dtype = Ad.dtype
    # the loop runs in the plant's dtype: the input matrix, the gains and the plan take it (a float64 plan with
    # a float32 plant, or float32 gains with a float64 one, had met a scan carry of two dtypes: a cryptic
    # TypeError). Where they already share it, as in every sweep, nothing is cast
    Bd = jnp.asarray(Bd, dtype)
    gains = _pid.PIDGains(*(jnp.asarray(g, dtype) for g in gains))
    profile = P.Profile(*(jnp.asarray(a, dtype) for a in profile))
    dt = jnp.asarray(opts.dt, dtype)
    n = int(opts.n_steps)
    ctrl = _pid.pid_controller(gains, dt, pid_opts)
    duration = profile.breaks[-1]
    distance = jnp.sum(profile.coeffs[-1]) - profile.coeffs[0, 0]
    k = jnp.arange(n)
    t = k * dt  # never accumulated
    ref = P.evaluate(profile, t)
    if n * fb.width > _noise.MAX_COUNTER:
        raise ValueError(f"loop.n_steps = {n}: at most {_noise.MAX_COUNTER // fb.width} steps "
                         "(the noise counters are 32-bit)")
    # the noise is drawn inside the step (jaxtraj.noise: the numbers of
    # jax.random.normal(key, (n, width)), row k at step k), not before the scan;
    # otherwise (another generator, or threefry not partitionable) before the scan: the same numbers
    in_step = key is None or _noise.in_step(key)
    if n_active is not None and not in_step:
        # drawn before the scan, the first rows of an (n, width) draw are not those of a shorter one
        raise ValueError("n_active: a shorter horizon inside a longer run needs the noise drawn in the step "
                         "(jax_threefry_partitionable on, the default; see jaxtraj.noise)")
    if in_step:
        feed = k  # the step's counter
        load = load_torque(opts, t)  # the deterministic part; its noise is drawn in the step too
        load_key = jax.random.fold_in(key, LOAD_STREAM) if _draws_load(opts, key) else None
    else:
        feed = _fb.draws(fb, key, n, dtype)
        load, load_key = load_torque(opts, t, key), None
    load_std = jnp.asarray(opts.load_noise, dtype)
    limit = opts.diverge * jnp.maximum(jnp.abs(distance), 1.0)
    after = t > duration
    flexible = Ad.shape[0] == 4  # plant.state_space(..., mode=FlexMode): the arm tip is state 3
    tip = 2 if flexible else 0
    fs0, sums0 = fb.init(dtype)
    # at least one step and at most the run's (a traced count cannot be refused here)
    n_last = None if n_active is None else jnp.clip(jnp.asarray(n_active, jnp.int32), 1, n)

    def step(carry, inp):
        x, cs, fs, sums, acc = carry
        r, v_ref, a_ref, f_k, fc, t_k, is_after, *k_live = inp
        if key is None:
            w = (jnp.zeros((), dtype),) * fb.width
        elif in_step:
            w = _noise.normal_block(key, f_k, fb.width, dtype)
        else:
            w = tuple(f_k[j] for j in range(fb.width))
        if load_key is not None:
            fc = fc + load_std * _noise.normal(load_key, f_k).astype(dtype)
        fs, y, terms = fb.read(fs, x, w)
        e_true = r - x[0]
        cs, u, sat = ctrl.update(cs, r, y, v_ref, a_ref)
        fs = fb.advance(fs, u)
        x_new = Ad @ x + Bd @ jnp.stack([u, fc])
        a_k = (x_new[1] - x[1]) / dt
        over = jnp.where(distance >= 0, x[0] - distance, distance - x[0])
        off_band = jnp.abs(e_true) > opts.settle_band
        out_of_band = is_after & off_band
        acc = {
            "sq": acc["sq"] + e_true**2,
            "max": jnp.maximum(acc["max"], jnp.abs(e_true)),
            "over": jnp.where(is_after, jnp.maximum(acc["over"], over), acc["over"]),
            "settle": jnp.where(out_of_band, t_k + dt, acc["settle"]),
            # the last sample's, after the move or not: outside the band when the run ends (with no
            # sample after the move, a loop off the band at the move's end has not settled either)
            "unsettled": off_band,
            "umax": jnp.maximum(acc["umax"], jnp.abs(u)),
            "nsat": acc["nsat"] + sat,
            "amax": jnp.maximum(acc["amax"], jnp.abs(a_k)),
            "effort": acc["effort"] + u**2 * dt,
            "resid": jnp.where(is_after, jnp.maximum(acc["resid"], jnp.abs(x[tip] - distance)), acc["resid"]),
            "bad": acc["bad"] | (jnp.abs(x_new[0]) > limit),
            "nonfinite": acc["nonfinite"] | ~jnp.all(jnp.isfinite(x_new)),
            "last": e_true,
        }
        new_sums = {name: sums[name] + terms[name] for name in sums}
        if k_live:  # beyond n_active the metrics stand as they were at its last step
            live = k_live[0] < n_last
            acc = jax.tree.map(lambda a, b: jnp.where(live, a, b), acc, carry[4])
            new_sums = jax.tree.map(lambda a, b: jnp.where(live, a, b), new_sums, sums)
        out = (x[0], x[1], u, e_true, y) if record == "trajectory" else None
        return (x_new, cs, fs, new_sums, acc), out

    z = jnp.zeros((), dtype)
    acc0 = {"sq": z, "max": z, "over": z, "settle": duration + z, "umax": z, "nsat": jnp.zeros((), jnp.int32),
            "amax": z, "effort": z, "resid": z, "bad": jnp.zeros((), bool), "nonfinite": jnp.zeros((), bool),
            "last": z, "unsettled": jnp.zeros((), bool)}
    x0 = jnp.zeros((Ad.shape[0],), dtype)
    xs = (ref.position, ref.velocity, ref.acceleration, feed, load, t, after) + ((k,) if n_active is not None else ())
    (_, _, _, sums, acc), outs = jax.lax.scan(step, (x0, ctrl.init(), fs0, sums0, acc0), xs)
    n_run = n if n_active is None else n_last.astype(dtype)  # the steps the metrics are over
    est, est_bad = fb.finish(sums, jnp.asarray(n_run, dtype))
    # diverged: the loop left its bound (before any overflow) or the estimator diverged;
    # non-finite: NaN or inf without either (e.g. a NaN parameter in the row)
    bad = acc["bad"] | est_bad
    nonfinite = acc["nonfinite"] | ~jnp.isfinite(acc["sq"])
    st = jnp.where(bad, _status.DIVERGED, jnp.where(nonfinite, _status.NONFINITE, _status.OK)).astype(jnp.int32)
    nan = jnp.nan

    def m(v):
        return jnp.where(st == _status.OK, v, nan)

    metrics = Metrics(
        rms_error=m(jnp.sqrt(acc["sq"] / n_run)),
        max_error=m(acc["max"]),
        final_error=m(acc["last"]),
        overshoot=m(acc["over"]),
        # a loop still outside the band at its last sample has not settled in the window: inf, not the
        # window's length (which would read as a settling time)
        settling_time=m(jnp.where(acc["unsettled"], jnp.inf, acc["settle"] - duration)),
        peak_control=m(acc["umax"]),
        saturated_share=m(acc["nsat"].astype(dtype) / n_run),
        peak_acceleration=m(acc["amax"]),
        control_effort=m(acc["effort"]),
        residual_vibration=m(acc["resid"]) if flexible else jnp.full_like(acc["resid"], nan),
        status=st,
    )
    # estimation metrics stay visible for a flagged run: they are how a diverged filter is diagnosed
    tr = None
    if record == "trajectory":
        pos, vel, u, e, y = outs
        tr = Trajectory(t, ref.position, pos, vel, u, e, y)
    return metrics, est, tr


class Stability(NamedTuple):
    """Closed-loop poles of the sampled loop, without simulating."""

    poles: jax.Array  # complex, (n_plant + 3,)
    spectral_radius: jax.Array
    stable: jax.Array


def _check_sample(dt, tf) -> None:
    # margins at dt = 0 had raised ZeroDivisionError (pi / dt), a negative dt had given margins
    # (docs/faults.md, case 134)
    check_real("dt", dt, lo=0.0, lo_open=True)
    check_real("tf", tf, lo=0.0)


def controller_state_space(gains: _pid.PIDGains, dt, tf=0.0):
    """``(Ac, Bc, Cc, Dc)`` of the positional PID (derivative on the error,
    filter ``tf``), state ``[I_{k-1}, e_{k-1}, D_{k-1}]``: ``u_k = Cc xc_k + Dc e_k``.
    The incremental form has the same transfer function while unsaturated."""
    _check_sample(dt, tf)
    kp, ki, kd = (jnp.asarray(g, jnp.result_type(float)) for g in gains)
    dt = jnp.asarray(dt, kp.dtype)
    den = jnp.asarray(tf, kp.dtype) + dt
    a = tf / den
    z = jnp.zeros_like(kp)
    # without integral action the integrator state stays 0 and its mode is
    # uncontrollable; give it a pole at 0 rather than a spurious one at 1;
    # likewise the filter's mode without derivative action (at tf / (tf + dt),
    # which had become the spectral radius of a slow loop with kd = 0, tf > 0)
    Ac = jnp.array([[jnp.where(ki == 0, 0.0, 1.0) + z, z, z], [z, z, z],
                    [z, -kd / den, jnp.where(kd == 0, 0.0, a) + z]])
    Bc = jnp.stack([ki * dt, 1.0 + z, kd / den])
    Cc = jnp.stack([1.0 + z, -kd / den, a + z])
    Dc = kp + ki * dt + kd / den
    return Ac, Bc, Cc, Dc


def stability(Ad, Bd, gains: _pid.PIDGains, dt, tf=0.0) -> Stability:
    """Poles of the loop ``e = r - x[0]``, ``u = PID(e)`` held by the ZOH.

    With the plant ``x+ = Ad x + b u`` (``b`` the voltage column) and the
    controller of :func:`controller_state_space`, the closed-loop matrix is
    ``[[Ad - b Dc c, b Cc], [-Bc c, Ac]]`` with ``c = [1, 0, ...]``. The
    realisation is not minimal: besides the poles of ``1 + C(z) G(z) = 0`` it
    has poles at 0, which do not change the spectral radius. Uses a general
    eigenvalue solver (CPU only in JAX; not differentiable).
    """
    Ac, Bc, Cc, Dc = controller_state_space(gains, dt, tf)
    n = Ad.shape[0]
    b = Bd[:, 0]
    c = jnp.zeros((n,), Ad.dtype).at[0].set(1.0)
    top = jnp.concatenate([Ad - Dc * jnp.outer(b, c), jnp.outer(b, Cc)], axis=1)
    bottom = jnp.concatenate([-jnp.outer(Bc, c), Ac], axis=1)
    poles = jnp.linalg.eigvals(jnp.concatenate([top, bottom], axis=0))
    radius = jnp.max(jnp.abs(poles))
    return Stability(poles, radius, radius < 1.0)


class Margins(NamedTuple):
    """Classical margins of the sampled open loop ``L(z) = C(z) G(z)``."""

    gain_margin: jax.Array  # 1 / |L| at the phase crossover (inf: none)
    phase_margin: jax.Array  # degrees, 180 + arg L at the gain crossover (inf: none)
    phase_crossover: jax.Array  # rad/s (nan: none)
    gain_crossover: jax.Array  # rad/s (nan: none)


def _det(M, magnitudes: bool = False):
    """Determinant of a small square matrix by cofactor expansion (closed
    form: no LU, which XLA compiles slowly for complex batched matrices).
    ``magnitudes``: the same expansion of ``|M|`` with every sign +, the sum
    of its terms' magnitudes: the scale the determinant's rounding error is
    relative to (a determinant far below it is a rounding of 0)."""
    if magnitudes:
        M = jnp.abs(M)
    n = M.shape[0]
    if n == 1:
        return M[0, 0]
    if n == 2:
        return M[0, 0] * M[1, 1] + M[0, 1] * M[1, 0] if magnitudes else M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    total = 0.0
    for j in range(n):
        minor = jnp.concatenate([M[1:, :j], M[1:, j + 1:]], axis=1)
        total = total + (1 if magnitudes else (-1) ** j) * M[0, j] * _det(minor, magnitudes)
    return total


def open_loop(Ad, Bd, gains: _pid.PIDGains, dt, tf=0.0):
    """``L(w) = C(e^{jw dt}) G(e^{jw dt})``, a function of frequency ``w`` [rad/s].
    ``G(z) = [1, 0, ..] (zI - Ad)^{-1} b`` by Cramer's rule (plants of up to a
    few states)."""
    _check_sample(dt, tf)
    kp, ki, kd = (jnp.asarray(g, jnp.result_type(float)) for g in gains)
    n = Ad.shape[0]
    cdt = jnp.complex128 if Ad.dtype == jnp.float64 else jnp.complex64
    b = Bd[:, 0].astype(cdt)
    eye = jnp.eye(n, dtype=cdt)

    def L(w):
        z = jnp.exp(1j * w * dt)
        M = z * eye - Ad.astype(cdt)
        G = _det(M.at[:, 0].set(b)) / _det(M)
        C = kp + ki * dt * z / (z - 1) + kd * (z - 1) / ((tf + dt) * z - tf)
        return C * G

    return L


def margins(Ad, Bd, gains: _pid.PIDGains, dt, tf=0.0, n_grid: int = 4096, max_crossings: int = 8) -> Margins:
    """Gain and phase margins: crossings found on a log grid of ``n_grid``
    frequencies from 1e-6 of Nyquist up to it, the first ``max_crossings`` of
    each kind then refined by 60 bisection steps, and a gain crossover below
    the grid (down to 1e-12 of Nyquist) by one bracket more. Where several crossings exist the margin
    reported is the one ``control.stability_margins`` reports (the gain
    margin nearest 1 on a log scale, the smallest absolute phase margin;
    checked against it, also for the three-state plant with the inductance).
    Nyquist, z = -1, is a phase crossover where L is negative there (python-
    control leaves it out of its crossings): with a sample time slow against
    the servo it is the only one, and the margin is the gains' factor that
    puts a closed-loop pole at -1 (checked by the poles of the scaled loop).
    Cheap enough to run for every gain set of a sweep."""
    L = open_loop(Ad, Bd, gains, dt, tf)
    dtype = Ad.dtype
    nyq = jnp.pi / dt
    w = jnp.geomspace(nyq * 1e-6, nyq * (1 - 1e-9), n_grid).astype(dtype)
    Lw = jax.vmap(L)(w)
    # phase crossover: Im L changes sign with Re L < 0; gain crossover: |L| - 1 changes sign
    im, mag = jnp.imag(Lw), jnp.abs(Lw) - 1.0

    def refine(f, lo, hi):
        flo = f(lo)

        def body(_, c):
            lo, hi, flo = c
            mid = 0.5 * (lo + hi)
            fm = f(mid)
            same = jnp.sign(fm) == jnp.sign(flo)
            return jnp.where(same, mid, lo), jnp.where(same, hi, mid), jnp.where(same, fm, flo)

        lo, hi, _ = jax.lax.fori_loop(0, 60, body, (lo, hi, flo))
        return 0.5 * (lo + hi)

    def crossings(vals, f, select):
        s = jnp.sign(vals)
        change = (s[:-1] * s[1:]) < 0
        (idx,) = jnp.nonzero(change, size=max_crossings, fill_value=0)
        found = jnp.arange(max_crossings) < jnp.sum(change)
        wc = jax.vmap(lambda i: refine(f, w[i], w[i + 1]))(idx)
        return wc, found & select(wc)

    wpc, okp = crossings(im, lambda x: jnp.imag(L(x)), lambda wc: jnp.real(jax.vmap(L)(wc)) < 0)
    # Nyquist, z = -1: L is real there, and where it is negative the Nyquist curve crosses the negative real
    # axis at the band's end (it goes on as the mirror image), a phase crossover no sign change inside the
    # band shows: the gains times 1/|L(-1)| put a closed-loop pole at z = -1. A loop whose phase reached
    # -180 deg only there had been given an infinite margin 0.3 % from instability (a review). Not where
    # G(-1) is a rounding of 0: a Tustin plant has its zeros at z = -1, and the sign of the rounding had
    # given margins of 1e21 (the numerator of G(-1) is 11 eps of its terms' scale at most there, against
    # 3.5e-5 and more for a held plant)
    n = Ad.shape[0]
    num = (-jnp.eye(n, dtype=dtype) - Ad).at[:, 0].set(Bd[:, 0])
    zero_at_nyq = jnp.abs(_det(num)) <= 64 * jnp.finfo(dtype).eps * _det(num, magnitudes=True)
    wpc = jnp.append(wpc, jnp.asarray(nyq, dtype))
    okp = jnp.append(okp, (jnp.real(L(wpc[-1])) < 0) & ~zero_at_nyq)
    gm_all = jnp.where(okp, 1.0 / jnp.abs(jax.vmap(L)(wpc)), jnp.inf)
    wgc, okg = crossings(mag, lambda x: jnp.abs(L(x)) - 1.0, lambda wc: jnp.ones_like(wc, bool))
    # below the grid: the plant integrates, so |L| grows without bound as w -> 0 and a low gain's crossover
    # (about 1.95 kp rad/s on the paper's servo) can lie under the grid's first point; it had read "no
    # crossover", an infinite phase margin (kp 0.1 at dt = 1e-5, a kernel review). One bracket of six
    # decades more, bisected on log w, outside the grid so that the crossings in it keep their bits
    lo_w = jnp.asarray(nyq * 1e-12, dtype)
    below = jnp.sign(jnp.abs(L(lo_w)) - 1.0) * jnp.sign(mag[0]) < 0
    log_w = refine(lambda x: jnp.abs(L(jnp.exp(x))) - 1.0, jnp.log(lo_w), jnp.log(w[0]))
    wgc, okg = jnp.append(wgc, jnp.exp(log_w)), jnp.append(okg, below)
    pm_all = jnp.where(okg, jnp.degrees(jnp.angle(jax.vmap(L)(wgc))) % 360.0 - 180.0, jnp.inf)
    # python-control's choice: the gain margin closest to 1 on a log scale, the smallest |phase margin|
    ip, ig = jnp.argmin(jnp.abs(jnp.log(gm_all))), jnp.argmin(jnp.abs(pm_all))
    return Margins(gm_all[ip], pm_all[ig], jnp.where(okp.any(), wpc[ip], jnp.nan), jnp.where(okg.any(), wgc[ig], jnp.nan))
