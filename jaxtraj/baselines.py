r"""The benchmark's baselines of the closed loop with the EKF (paper Sec. 4:
the EKF of eqs. 31-33, the PID of eq. 36, the ZOH plant of eq. 37): what
``jaxtraj bench montecarlo`` times jaxtraj's ``jit(vmap(seed_kernel))`` against.

One closed-loop step is the one :func:`jaxtraj.build.seed_kernel` runs on the
``"ekf"`` path: the range/azimuth sensor reads the true carriage (eq. 32, the
azimuth wrapped), the EKF's measurement update (Sec. 4.2, eqs. 32-33: two
sequential scalar Joseph-form updates, Jacobian at the prior) gives the
estimate the incremental PID (eq. 36) is fed, the filter predicts with the
constant-velocity model (eq. 31) and the ZOH plant (eq. 37 discretised) takes
the voltage. The metrics, flags and status are those of
:func:`jaxtraj.closed_loop.track` and :class:`jaxtraj.feedback.ekf`. Three
baselines, all of the same arithmetic in the same order, so that a speed
comparison compares implementations, not algorithms:

* :func:`numba_loop`: ``numba.njit(parallel=True)``, ``prange`` over seeds,
  a sequential loop over steps with every state in local scalars, on the
  noise it is given (e.g. :func:`jax_noise`, jaxtraj's own draws);
* :func:`numba_loop_drawn`: the same loop drawing its own standard normals
  (``np.random.standard_normal`` inside the loop, as a user would write it);
  its results are statistically, not exactly, those of jaxtraj;
* :func:`numpy_vectorised`: NumPy over arrays of seeds, a Python loop over
  steps.

Each runs in float64 or float32, the precision of :func:`inputs`; float32
runs in float32 throughout (numba and NumPy would promote a float32 mixed
with a float64 scalar, so every parameter and constant is cast first).
They return ``{"ekf.<metric>": per-seed array}``, the names and masking of
the kernel's outputs.

Timing them: jaxtraj draws its noise inside the kernel (threefry), so the
fair numba figure is :func:`numba_loop_drawn`'s; :func:`numba_loop` and
:func:`numpy_vectorised` leave the draws out. All of them compute every
metric, as jaxtraj does only when every output of the kernel is kept (XLA
drops the work of the outputs a caller discards).

The filtering part alone is compared with a reference library as well:
:func:`jaxtraj_filter` (jaxtraj's EKF step, scanned over given measurements)
against :func:`dynamax_filter` (dynamax's ``extended_kalman_filter`` on the
same model), both on :func:`filter_measurements` (the planned carriage read
by the sensor with jaxtraj's draws). dynamax is the optional ``bench`` extra
too, imported only when its baseline runs.

Only the configuration the benchmark builds is replicated (the ``ekf`` path,
the constant-velocity filter, the incremental PID differentiating the error
without anti-windup or feedforward, the two-state plant without random load
torque); :func:`inputs` raises ``ValueError`` naming the field otherwise. The
reference, plant, gains and sensor come from jaxtraj's own builder
(:mod:`jaxtraj.build`), in the loop's precision. numba is the optional
``bench`` extra, imported only when a numba baseline runs.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtraj import build as B
from jaxtraj import closed_loop as CL
from jaxtraj import ekf as E
from jaxtraj import feedback as FB
from jaxtraj import montecarlo as MC
from jaxtraj import profile as P
from jaxtraj import specs as S
from jaxtraj import status as _status

__all__ = ["Inputs", "PARAMS", "METRICS", "inputs", "jax_noise", "numba_loop", "numba_loop_drawn",
           "numpy_vectorised", "filter_measurements", "jaxtraj_filter", "dynamax_filter", "DYNAMAX_SCALE"]

PATH = "ekf"
#: the names of :attr:`Inputs.params`, in order
PARAMS = ("dt", "kp", "ki", "kd", "tf", "u_min", "u_max", "kv", "ka", "sensor_x", "sensor_y", "heading",
          "range_std", "azimuth_std", "q", "p0_pp", "p0_pv", "p0_vv", "x0_p", "x0_v", "nees_limit", "duration",
          "distance", "limit", "settle_band")
# the parameters as the loops read them: a namedtuple of dtype scalars (numba types it as one)
_Params = NamedTuple("_Params", [(k, float) for k in PARAMS])
#: the outputs, in the kernel's order (without the ``ekf.`` prefix)
METRICS = tuple(B.TRACKING_METRICS) + tuple(B.ESTIMATION_METRICS)
# the rows of the baselines' float output (status apart)
_ROWS = tuple(m for m in METRICS if m != "status")
_ROW = {m: i for i, m in enumerate(_ROWS)}
_TRACKING = tuple(m for m in B.TRACKING_METRICS if m != "status")
# the rows as the numba loop writes them, in this order
_NUMBA_ROWS = ("rms_error", "max_error", "final_error", "overshoot", "settling_time", "peak_control",
               "saturated_share", "peak_acceleration", "control_effort", "residual_vibration", "est_rms_position",
               "est_rms_velocity", "nees", "nees_exceed", "nis", "nis_exceed", "skipped_updates")


class Inputs(NamedTuple):
    """Everything the loop reads, as NumPy arrays in the loop's dtype."""

    position: np.ndarray  # (n_steps,) planned position r_k at t_k = k dt [mm]
    velocity: np.ndarray  # (n_steps,) planned velocity (feedforward input) [mm/s]
    acceleration: np.ndarray  # (n_steps,) planned acceleration (feedforward input) [mm/s^2]
    load: np.ndarray  # (n_steps,) load torque Fc_k [N m]
    Ad: np.ndarray  # (2, 2)
    Bd: np.ndarray  # (2, 2): columns voltage, load torque
    params: np.ndarray  # (len(PARAMS),) named by PARAMS

    @property
    def n_steps(self) -> int:
        return self.position.shape[0]

    @property
    def dtype(self) -> np.dtype:
        return self.params.dtype


# ---------------------------------------------------------------------------
# the inputs, from jaxtraj's own builder


def _check_configuration(specs: S.Specs, st: B.Static) -> None:
    wanted = (("sensor.feedback", st.feedback, PATH), ("controller.form", st.form, "incremental"),
              ("controller.derivative", st.derivative, "error"), ("controller.antiwindup", st.antiwindup, "none"),
              ("controller.feedforward", st.feedforward, False), ("plant.inductance", st.inductance, False),
              ("plant.mode_freq", st.mode, False), ("loop.load_noise", st.load_noise, False))
    for name, got, want in wanted:
        if got != want:
            need = "0" if name in ("plant.inductance", "plant.mode_freq", "loop.load_noise") else repr(want)
            raise ValueError(f"{name} = {S.get(specs, name)!r}: the baselines replicate only the benchmark's loop "
                             f"({name} = {need}); use jaxtraj.build for this configuration")


@functools.lru_cache(maxsize=8)
def _parts(st: B.Static):
    # under jit, as inside the kernel, so the reference has the kernel's bits
    def go(v):
        dtype = v["controller.kp"].dtype
        prof, plan_status = B.plan_profile(v, st)
        disc = B.discrete_plant(v, st, dtype)
        gains, popts = B.pid_parts(v, st)
        lo = B.loop_options(v, st)
        dt = jnp.asarray(lo.dt, dtype)
        t = jnp.arange(st.n_steps) * dt
        ref = P.evaluate(prof, t)
        duration = prof.breaks[-1]
        distance = jnp.sum(prof.coeffs[-1]) - prof.coeffs[0, 0]
        p0 = jnp.asarray(st.p0, dtype)
        x0 = jnp.asarray(FB.EKFConfig._field_defaults["x0"], dtype)  # build.feedback_path leaves it default
        c = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        params = {"dt": dt, "kp": gains.kp, "ki": gains.ki, "kd": gains.kd, "tf": popts.tf, "u_min": popts.u_min,
                  "u_max": popts.u_max, "kv": c(popts.kv), "ka": c(popts.ka), "sensor_x": v["sensor.x"],
                  "sensor_y": v["sensor.y"], "heading": v["sensor.heading"], "range_std": v["sensor.range_std"],
                  "azimuth_std": v["sensor.azimuth_std"], "q": v["filter.q"], "p0_pp": p0[0, 0],
                  "p0_pv": 0.5 * (p0[0, 1] + p0[1, 0]), "p0_vv": p0[1, 1], "x0_p": x0[0], "x0_v": x0[1],
                  "nees_limit": v["filter.nees_limit"], "duration": duration, "distance": distance,
                  "limit": lo.diverge * jnp.maximum(jnp.abs(distance), 1.0), "settle_band": c(lo.settle_band)}
        return (ref.position, ref.velocity, ref.acceleration, CL.load_torque(lo, t), disc.Ad, disc.Bd,
                jnp.stack([c(params[k]) for k in PARAMS]), plan_status)

    return jax.jit(go)


def inputs(specs: S.Specs, dtype) -> Inputs:
    """The loop's reference, plant and parameters for concrete ``specs``,
    computed by jaxtraj's builder in ``dtype`` (float64 needs
    ``jax_enable_x64``). Raises ``ValueError`` for a configuration the
    baselines do not replicate or an infeasible plan."""
    dtype = np.dtype(dtype)
    if dtype not in (np.float64, np.float32):
        raise ValueError(f"dtype = {dtype}: must be float64 or float32")
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        raise ValueError("dtype = float64 needs jax.config.update('jax_enable_x64', True)")
    st = B.static_of(specs)
    _check_configuration(specs, st)
    *arrays, plan_status = jax.device_get(_parts(st)(B.traced_values(specs, dtype)))
    if int(plan_status) != _status.OK:
        raise ValueError(f"move.split = {specs.move.split!r}, move.shape = {specs.move.shape!r}: the plan is "
                         f"{_status.name(plan_status)}")
    out = Inputs(*(np.asarray(a) for a in arrays))
    assert all(a.dtype == dtype for a in out), [a.dtype for a in out]
    return out


@functools.lru_cache(maxsize=8)
def _draws(n_steps: int):
    return jax.jit(jax.vmap(lambda root, s: jax.random.normal(MC.seed_key(root, s), (n_steps, 2), jnp.float32),
                            in_axes=(None, 0)))


def jax_noise(seeds, n_steps: int, root: int = 0) -> np.ndarray:
    """The standard normals jaxtraj's ``ekf`` path draws for each seed,
    ``(len(seeds), n_steps, 2)`` float32: from the seed's key itself
    (``fold_in(PRNGKey(root), seed)``, no per-path fold: ``measurement`` and
    ``ekf`` share it), as :func:`jaxtraj.feedback.ekf`'s ``draw``."""
    return np.asarray(_draws(int(n_steps))(jnp.asarray(root, jnp.int32), jnp.asarray(seeds, jnp.int32)))


def _outputs(rows: np.ndarray, status: np.ndarray) -> dict:
    """``{"ekf.<metric>": array}`` in the kernel's order, the tracking
    metrics NaN where the status is not OK (as closed_loop._loop)."""
    ok = status == _status.OK
    out = {}
    for m in METRICS:
        if m == "status":
            out[f"{PATH}.status"] = status.astype(np.int32)
        elif m in _TRACKING:
            out[f"{PATH}.{m}"] = np.where(ok, rows[_ROW[m]], np.nan).astype(rows.dtype)
        else:
            out[f"{PATH}.{m}"] = rows[_ROW[m]]
    return out


def _check_noise(inp: Inputs, noise) -> np.ndarray:
    noise = np.asarray(noise)
    if noise.ndim != 3 or noise.shape[1:] != (inp.n_steps, 2) or noise.dtype.kind != "f":
        raise ValueError(f"noise: must be floats of shape (seeds, {inp.n_steps}, 2); got {noise.dtype} "
                         f"{noise.shape}")
    return noise


# ---------------------------------------------------------------------------
# numba


def _numba():
    try:
        import numba
    except ModuleNotFoundError:
        raise ModuleNotFoundError("numba is not installed: pip install 'jaxtraj[bench]'") from None
    return numba


@functools.lru_cache(maxsize=4)
def _numba_kernel(dtype_name: str):
    """``run(...)``: the parallel loop in one precision; with ``draw`` it draws
    its noise inside (a runtime flag: one compile serves both, and the branch
    costs nothing measurable)."""
    nb = _numba()
    T = np.dtype(dtype_name).type
    # numba promotes float32 op float64 (and op int) to float64: every constant is a T
    ZERO, ONE, HALF, TWO = T(0.0), T(1.0), T(0.5), T(2.0)
    PI, TWO_PI, NAN, INF = T(math.pi), T(2.0 * math.pi), T(math.nan), T(math.inf)
    CHI2, MIN_R2 = T(E.CHI2_99_2DOF), T(E.MIN_RANGE**2)
    OK, NONFINITE, DIVERGED = _status.OK, _status.NONFINITE, _status.DIVERGED
    if _ROWS != _NUMBA_ROWS:
        raise RuntimeError(f"jaxtraj's metrics are now {_ROWS}: the numba loop writes {_NUMBA_ROWS}")
    R_EST = _ROW["est_rms_position"]
    jit = functools.partial(nb.njit, fastmath=False, cache=False)

    @jit
    def wrap(a):
        # Python's float modulo is jnp.mod's (the sign of the divisor)
        return (a + PI) % TWO_PI - PI

    @jit
    def observe(p, sx, sy, heading):
        """ekf.observe_position and its derivative (what jax.jacfwd gives,
        in its order of operations: d sqrt(u) = du * (0.5 / sqrt(u)), d atan2)."""
        dx = p - sx
        dy = -sy
        r2 = dx * dx + dy * dy
        if not r2 > MIN_R2:
            return ZERO, ZERO, ZERO, ZERO, False
        rng = math.sqrt(r2)
        return rng, wrap(math.atan2(dy, dx) - heading), (dx + dx) * (HALF / rng), -dy / (dy * dy + dx * dx), True

    @jit
    def scalar_update(p, v, a, b, c, r, h, R, valid):
        """ekf._scalar_update: H = [h, 0], Joseph form in closed form."""
        s = h * h * a + R
        ok = valid and s > ZERO and math.isfinite(s)
        si = ONE / (s if ok else ONE)
        k0, k1 = a * h * si, b * h * si
        g0, g1 = ONE - k0 * h, -k1 * h
        t = g1 * a + b
        np_, nv = p + k0 * r, v + k1 * r
        na, nb_, nc = g0 * g0 * a + R * k0 * k0, g0 * t + R * k0 * k1, g1 * t + g1 * b + c + R * k1 * k1
        if ok and math.isfinite(np_) and math.isfinite(nv) and math.isfinite(na) and math.isfinite(nb_) \
                and math.isfinite(nc):
            return np_, nv, na, nb_, nc, r * r * si, True
        return p, v, a, b, c, ZERO, False

    @jit
    def one_seed(i, ref_p, ref_v, ref_a, load, Ad, Bd, prm, noise, draw, first_seed, out, status):
        dt, kp, ki, kd, tf, kv, ka = prm.dt, prm.kp, prm.ki, prm.kd, prm.tf, prm.kv, prm.ka
        sx, sy, heading, rs, az_s = prm.sensor_x, prm.sensor_y, prm.heading, prm.range_std, prm.azimuth_std
        duration, distance, limit, band = prm.duration, prm.distance, prm.limit, prm.settle_band
        R0, R1 = rs * rs, az_s * az_s
        kidt = ki * dt
        a00, a01, a10, a11 = Ad[0, 0], Ad[0, 1], Ad[1, 0], Ad[1, 1]
        b00, b01, b10, b11 = Bd[0, 0], Bd[0, 1], Bd[1, 0], Bd[1, 1]
        if draw:
            # seeded per seed, so a seed's result does not depend on the thread that ran it
            np.random.seed(first_seed + i)
        x0 = x1 = ZERO  # the plant: position, velocity
        p, v, a, b, c = prm.x0_p, prm.x0_v, prm.p0_pp, prm.p0_pv, prm.p0_vv  # the filter: estimate, covariance
        e1 = d1 = acc = prev = ZERO  # the incremental PID
        sq = mx = over = umax = nsat = amax = effort = last = ZERO
        settle = duration
        unsettled = False
        bad = nonfin = False
        s_pos = s_vel = s_nees = s_nees_exc = s_nis = s_nis_exc = s_skip = s_fail = s_nonfin = ZERO
        for k in range(ref_p.shape[0]):
            if draw:
                w0, w1 = T(np.random.standard_normal()), T(np.random.standard_normal())
            else:
                w0, w1 = T(noise[i, k, 0]), T(noise[i, k, 1])
            r = ref_p[k]
            t_k = T(k) * dt  # never accumulated
            # sense the true carriage (feedback._sense)
            zr, za, _, _, _ = observe(x0, sx, sy, heading)
            zr = zr + rs * w0
            za = wrap(za + az_s * w1)
            # measurement update at the prior p_ (ekf.update_scalars)
            p_ = p
            hr, ha, h0, h1, valid = observe(p_, sx, sy, heading)
            res0, res1 = zr - hr, wrap(za - ha)
            p, v, a, b, c, nis0, good0 = scalar_update(p, v, a, b, c, res0 - h0 * (p - p_), h0, R0, valid)
            p, v, a, b, c, nis1, good1 = scalar_update(p, v, a, b, c, res1 - h1 * (p - p_), h1, R1, valid)
            skipped = not (good0 and good1)
            failed = valid and skipped
            nis = NAN if skipped else nis0 + nis1
            # per-step terms of the posterior (feedback.ekf.read, ekf.nees_scalars)
            ep, ev = p - x0, v - x1
            tp, tv = x0 - p, x1 - v
            det = a * c - b * b
            ne = (c * tp * tp - TWO * b * tp * tv + a * tv * tv) / det if a > ZERO and det > ZERO else NAN
            s_pos += ep * ep
            s_vel += ev * ev
            s_nees += ne
            s_nees_exc += ONE if ne > CHI2 else ZERO
            s_nis += ZERO if skipped else nis
            s_nis_exc += ONE if nis > CHI2 else ZERO
            s_skip += ONE if skipped else ZERO
            s_fail += ONE if failed else ZERO
            s_nonfin += ZERO if math.isfinite(a) and math.isfinite(b) and math.isfinite(c) else ONE
            # the PID on the estimate (pid.pid_controller, incremental, derivative of the error)
            e_true = r - x0
            e = r - p
            ff = kv * ref_v[k] + ka * ref_a[k]
            d = (tf * d1 + kd * (e - prev)) / (tf + dt)
            acc = acc + (kp * (e - e1) + kidt * e + (d - d1))
            u = acc + ff
            u_sat = prm.u_min if u < prm.u_min else (prm.u_max if u > prm.u_max else u)
            sat = u_sat != u
            u = u_sat
            e1, d1, prev = e, d, e
            # the time update, F = [[1, dt], [0, 1]], Q = diag(0, q) (ekf.predict_scalars; the
            # products by the literal 1 and 0 dropped, which leaves every finite value unchanged)
            p = p + dt * v
            a, b, c = (a + dt * b) + dt * (b + dt * c), b + dt * c, c + prm.q
            # the ZOH plant (Ad @ x + Bd @ [u, Fc])
            fc = load[k]
            n0 = a00 * x0 + a01 * x1 + (b00 * u + b01 * fc)
            n1 = a10 * x0 + a11 * x1 + (b10 * u + b11 * fc)
            # the metrics (closed_loop._loop's acc); a NaN is caught by the status, which masks them
            ae = abs(e_true)
            after = t_k > duration
            sq += e_true * e_true
            if ae > mx:
                mx = ae
            o = x0 - distance if distance >= ZERO else distance - x0
            if after and o > over:
                over = o
            unsettled = ae > band  # the last sample's decides (jaxtraj.closed_loop)
            if after and unsettled:
                settle = t_k + dt
            if abs(u) > umax:
                umax = abs(u)
            nsat += ONE if sat else ZERO
            ak = abs((n1 - x1) / dt)
            if ak > amax:
                amax = ak
            effort += u * u * dt
            bad = bad or abs(n0) > limit
            nonfin = nonfin or not (math.isfinite(n0) and math.isfinite(n1))
            last = e_true
            x0, x1 = n0, n1
        n = T(ref_p.shape[0])
        used = max(n - s_skip, ONE)
        nees = s_nees / n
        est_bad = s_nonfin > ZERO or s_fail > ZERO or not math.isfinite(nees) or nees > prm.nees_limit
        if bad or est_bad:
            status[i] = DIVERGED
        elif nonfin or not math.isfinite(sq):
            status[i] = NONFINITE
        else:
            status[i] = OK
        settling = INF if unsettled else settle - duration  # inf: not settled in the window
        for j, val in enumerate((math.sqrt(sq / n), mx, last, over, settling, umax, nsat / n, amax, effort, NAN)):
            out[j, i] = val
        for j, val in enumerate((math.sqrt(s_pos / n), math.sqrt(s_vel / n), nees, s_nees_exc / n, s_nis / used,
                                 s_nis_exc / used, s_skip)):
            out[R_EST + j, i] = val

    @nb.njit(parallel=True, fastmath=False, cache=False)
    def run(ref_p, ref_v, ref_a, load, Ad, Bd, prm, noise, draw, n_seeds, first_seed, out, status):
        for i in nb.prange(n_seeds):
            one_seed(i, ref_p, ref_v, ref_a, load, Ad, Bd, prm, noise, draw, first_seed, out, status)

    return run


def _frozen(a):
    # C-contiguous and read-only, as jaxtraj's arrays come: numba compiles again for another layout
    a = np.ascontiguousarray(a).view()
    a.flags.writeable = False
    return a


def _run_numba(inp: Inputs, noise, n_seeds: int, first_seed: int, draw: bool) -> dict:
    run = _numba_kernel(inp.dtype.name)
    out = np.empty((len(_ROWS), n_seeds), inp.dtype)
    status = np.empty(n_seeds, np.int32)
    arrays = (inp.position, inp.velocity, inp.acceleration, inp.load, inp.Ad, inp.Bd)
    run(*map(_frozen, arrays), _Params(*inp.params), _frozen(noise), draw, n_seeds, first_seed, out, status)
    return _outputs(out, status)


def numba_loop(inp: Inputs, noise) -> dict:
    """The loop in numba on the standard normals ``noise`` ``(seeds,
    n_steps, 2)`` (e.g. :func:`jax_noise`; cast to the loop's dtype per step,
    as jaxtraj casts its float32 draws): ``{"ekf.<metric>": (seeds,)}``."""
    noise = _check_noise(inp, noise)
    return _run_numba(inp, noise, noise.shape[0], 0, draw=False)


def numba_loop_drawn(inp: Inputs, n_seeds: int, first_seed: int = 0) -> dict:
    """The loop in numba drawing its own noise (``np.random.standard_normal``
    in the loop, numba's generator seeded with ``first_seed + i`` for seed
    ``i``): the same statistics as jaxtraj, not the same draws."""
    if not 1 <= int(n_seeds) <= 2**31 - 1:
        raise ValueError(f"n_seeds = {n_seeds}: must be in [1, 2**31)")
    if int(first_seed) < 0 or int(first_seed) + int(n_seeds) > 2**32:
        raise ValueError(f"first_seed = {first_seed}: the seeds must be in [0, 2**32)")
    dummy = np.zeros((1, 1, 2), np.float32)  # jaxtraj's noise type: the fed loop's compile serves
    return _run_numba(inp, dummy, int(n_seeds), int(first_seed), draw=True)


# ---------------------------------------------------------------------------
# NumPy, vectorised over seeds


def _np_wrap(a):
    return np.mod(a + np.pi, 2.0 * np.pi) - np.pi


def _np_observe(p, sx, sy, heading):
    """ekf.observe_position and its jax.jacfwd derivative (double where)."""
    dx = p - sx
    dy = -sy
    ok = dx * dx + dy * dy > E.MIN_RANGE**2
    dx_s = np.where(ok, dx, 1.0)
    dy_s = np.where(ok, dy, 0.0)
    r = np.sqrt(dx_s * dx_s + dy_s * dy_s)
    rng = np.where(ok, r, 0.0)
    az = np.where(ok, _np_wrap(np.arctan2(dy_s, dx_s) - heading), 0.0)
    h0 = np.where(ok, (dx_s + dx_s) * (0.5 / r), 0.0)
    h1 = np.where(ok, -dy_s / (dy_s * dy_s + dx_s * dx_s), 0.0)
    return rng, az, h0, h1, ok


def _np_scalar_update(x, P, r, h, R, valid):
    # ekf._scalar_update written again in NumPy on purpose: the baseline must run NumPy's
    # arithmetic, not call the jnp kernel it is compared with (the tests check both agree)
    p, v = x
    a, b, c = P
    s = h * h * a + R
    ok = valid & (s > 0) & np.isfinite(s)
    si = 1.0 / np.where(ok, s, 1.0)
    k0, k1 = a * h * si, b * h * si
    g0, g1 = 1.0 - k0 * h, -k1 * h
    t = g1 * a + b
    new = (p + k0 * r, v + k1 * r, g0 * g0 * a + R * k0 * k0, g0 * t + R * k0 * k1, g1 * t + g1 * b + c + R * k1 * k1)
    good = ok
    for y in new:
        good = good & np.isfinite(y)
    p, v, a, b, c = (np.where(good, y, o) for y, o in zip(new, (p, v, a, b, c)))
    return (p, v), (a, b, c), np.where(good, r * r * si, 0.0), good


def numpy_vectorised(inp: Inputs, noise) -> dict:
    """The loop in NumPy, each step on arrays of shape ``(seeds,)``, on the
    standard normals ``noise`` ``(seeds, n_steps, 2)``: ``{"ekf.<metric>":
    (seeds,)}``."""
    noise = _check_noise(inp, noise)
    dtype = inp.dtype
    prm = _Params(*inp.params)  # dtype scalars: float32 stays float32 (NEP 50)
    dt, kp, ki, kd, tf = prm.dt, prm.kp, prm.ki, prm.kd, prm.tf
    sx, sy, heading, rs, az_s = prm.sensor_x, prm.sensor_y, prm.heading, prm.range_std, prm.azimuth_std
    duration, distance, limit, band = prm.duration, prm.distance, prm.limit, prm.settle_band
    Ad, Bd = inp.Ad, inp.Bd
    R = (rs * rs, az_s * az_s)
    m = noise.shape[0]
    z = np.zeros(m, dtype)
    x0, x1 = z.copy(), z.copy()
    xs = (z + prm.x0_p, z + prm.x0_v)
    Ps = (z + prm.p0_pp, z + prm.p0_pv, z + prm.p0_vv)
    e1, d1, acc, prev = z, z, z, z
    s = {k: z for k in ("pos", "vel", "nees", "nees_exc", "nis", "nis_exc", "skip", "fail", "nonfin")}
    sq, mx, over, umax, nsat, amax, effort, last = z, z, z, z, z, z, z, z
    settle = z + duration
    bad, nonfin, unsettled = np.zeros(m, bool), np.zeros(m, bool), np.zeros(m, bool)
    with np.errstate(all="ignore"):
        for k in range(inp.n_steps):
            w = noise[:, k, :].astype(dtype)
            r = inp.position[k]
            t_k = dtype.type(k) * dt
            zr, za, _, _, _ = _np_observe(x0, sx, sy, heading)
            zr, za = zr + rs * w[:, 0], _np_wrap(za + az_s * w[:, 1])
            p_ = xs[0]
            hr, ha, h0, h1, valid = _np_observe(p_, sx, sy, heading)
            res = (zr - hr, _np_wrap(za - ha))
            nis, skipped, failed = z, np.zeros(m, bool), np.zeros(m, bool)
            for j, h in enumerate((h0, h1)):
                xs, Ps, nis_j, good = _np_scalar_update(xs, Ps, res[j] - h * (xs[0] - p_), h, R[j], valid)
                nis = nis + nis_j
                skipped = skipped | ~good
                failed = failed | (valid & ~good)
            nis = np.where(skipped, np.nan, nis)
            (p, v), (a, b, c) = xs, Ps
            ep, ev = p - x0, v - x1
            tp, tv = x0 - p, x1 - v
            det = a * c - b * b
            ne = np.where((a > 0) & (det > 0), (c * tp * tp - 2 * b * tp * tv + a * tv * tv) / np.where(
                (a > 0) & (det > 0), det, 1.0), np.nan)
            s["pos"] = s["pos"] + ep * ep
            s["vel"] = s["vel"] + ev * ev
            s["nees"] = s["nees"] + ne
            s["nees_exc"] = s["nees_exc"] + np.where(ne > E.CHI2_99_2DOF, 1.0, 0.0).astype(dtype)
            s["nis"] = s["nis"] + np.where(skipped, 0.0, nis)
            s["nis_exc"] = s["nis_exc"] + np.where(nis > E.CHI2_99_2DOF, 1.0, 0.0).astype(dtype)
            s["skip"] = s["skip"] + skipped.astype(dtype)
            s["fail"] = s["fail"] + failed.astype(dtype)
            s["nonfin"] = s["nonfin"] + (~(np.isfinite(a) & np.isfinite(b) & np.isfinite(c))).astype(dtype)
            e_true = r - x0
            e = r - p
            ff = prm.kv * inp.velocity[k] + prm.ka * inp.acceleration[k]
            d = (tf * d1 + kd * (e - prev)) / (tf + dt)
            acc = acc + (kp * (e - e1) + ki * dt * e + (d - d1))
            u_raw = acc + ff
            u = np.clip(u_raw, prm.u_min, prm.u_max)
            sat = u != u_raw
            e1, d1, prev = e, d, e
            # F = [[1, dt], [0, 1]] with the products by the literal 1 and 0 dropped (as in the numba loop)
            xs = (p + dt * v, v)
            Ps = ((a + dt * b) + dt * (b + dt * c), b + dt * c, c + prm.q)
            fc = inp.load[k]
            n0 = Ad[0, 0] * x0 + Ad[0, 1] * x1 + (Bd[0, 0] * u + Bd[0, 1] * fc)
            n1 = Ad[1, 0] * x0 + Ad[1, 1] * x1 + (Bd[1, 0] * u + Bd[1, 1] * fc)
            after = t_k > duration
            o = x0 - distance if distance >= 0 else distance - x0
            sq = sq + e_true * e_true
            mx = np.maximum(mx, np.abs(e_true))
            over = np.where(after, np.maximum(over, o), over)
            unsettled = np.abs(e_true) > band  # the last sample's decides (jaxtraj.closed_loop)
            settle = np.where(after & unsettled, t_k + dt, settle)
            umax = np.maximum(umax, np.abs(u))
            nsat = nsat + sat.astype(dtype)
            amax = np.maximum(amax, np.abs((n1 - x1) / dt))
            effort = effort + u * u * dt
            bad = bad | (np.abs(n0) > limit)
            nonfin = nonfin | ~(np.isfinite(n0) & np.isfinite(n1))
            last = e_true
            x0, x1 = n0, n1
        n = dtype.type(inp.n_steps)
        used = np.maximum(n - s["skip"], 1.0)
        nees = s["nees"] / n
        est_bad = (s["nonfin"] > 0) | (s["fail"] > 0) | ~np.isfinite(nees) | (nees > prm.nees_limit)
        status = np.where(bad | est_bad, _status.DIVERGED,
                          np.where(nonfin | ~np.isfinite(sq), _status.NONFINITE, _status.OK))
        vals = {"rms_error": np.sqrt(sq / n), "max_error": mx, "final_error": last, "overshoot": over,
                "settling_time": np.where(unsettled, np.inf, settle - duration), "peak_control": umax,
                "saturated_share": nsat / n,
                "peak_acceleration": amax, "control_effort": effort, "residual_vibration": np.full(m, np.nan, dtype),
                "est_rms_position": np.sqrt(s["pos"] / n), "est_rms_velocity": np.sqrt(s["vel"] / n), "nees": nees,
                "nees_exceed": s["nees_exc"] / n, "nis": s["nis"] / used, "nis_exceed": s["nis_exc"] / used,
                "skipped_updates": s["skip"]}
    # a float64 here would be a promotion inside the float32 loop, not a cast to hide
    assert all(vals[k].dtype == dtype for k in _ROWS), {k: vals[k].dtype for k in _ROWS}
    rows = np.stack([vals[k] for k in _ROWS])
    return _outputs(rows, status.astype(np.int32))


# ---------------------------------------------------------------------------
# the filtering part alone: jaxtraj's EKF against dynamax's


def _sensor(inp: Inputs) -> E.Sensor:
    prm = _Params(*inp.params)
    return E.Sensor(prm.sensor_x, prm.sensor_y, prm.heading, prm.range_std, prm.azimuth_std)


def filter_measurements(inp: Inputs, noise) -> np.ndarray:
    """What the filter-only comparison filters: the loop's sensor
    (``feedback._sense``: eq. 32 plus the noise ``noise`` ``(seeds, n_steps,
    2)`` scaled by its standard deviations, the azimuth wrapped) reading the
    planned carriage instead of the true one: ``(seeds, n_steps, 2)``
    ``[range, azimuth]`` [mm, rad] in the loop's dtype."""
    noise = _check_noise(inp, noise)
    sensor = _sensor(inp)
    x = jnp.stack([inp.position, inp.velocity], axis=-1)
    sense = jax.vmap(lambda xk, wk: FB._sense(sensor, xk, wk.astype(inp.dtype)))  # over steps
    return np.asarray(jax.jit(jax.vmap(lambda w: sense(x, w)))(noise))


def jaxtraj_filter(inp: Inputs):
    """jaxtraj's EKF alone: the filter of the loop's ``ekf`` path
    (:func:`jaxtraj.feedback.ekf`: its start and its constant-velocity
    prediction) with its measurement update
    (:func:`jaxtraj.ekf.update_scalars`, two sequential scalar Joseph
    updates), on given measurements ``(seeds, n_steps, 2)``: a jitted
    function returning the posterior means ``(seeds, n_steps, 2)`` [mm, mm/s]."""
    prm = _Params(*inp.params)
    sensor = _sensor(inp)
    cfg = FB.EKFConfig(prm.q, np.array([[prm.p0_pp, prm.p0_pv], [prm.p0_pv, prm.p0_vv]]), (prm.x0_p, prm.x0_v))
    path = FB.ekf(sensor, prm.dt, cfg)

    def one(z):
        def step(state, zk):
            x, P, _, _, _ = E.update_scalars(*state, zk, sensor)
            return path.advance((x, P), None), jnp.stack(x)  # the constant-velocity prediction ignores u

        return jax.lax.scan(step, path.init(inp.dtype)[0], z)[1]

    return jax.jit(jax.vmap(one))


#: dynamax sees the measurements in these units per mm and per rad (micrometres, microradians); see dynamax_filter
DYNAMAX_SCALE = (1e3, 1e6)


def dynamax_filter(inp: Inputs):
    """dynamax's ``extended_kalman_filter`` on the same model (the
    constant-velocity dynamics ``F``, ``Q = diag(0, q)``, the range/azimuth
    observation and its Jacobian by ``jax.jacfwd``, the same start): a
    jitted function of measurements ``(seeds, n_steps, 2)`` [mm, rad]
    returning its filtered means ``(seeds, n_steps, 2)`` [mm, mm/s].

    dynamax updates jointly in the standard form ``P - K S K^T`` and solves
    with ``S + 1e-9 I`` (its ``psd_solve``). The azimuth variance here is
    ``(3e-4 rad)^2 = 9e-8``, so in mm and rad that boost is about 1 % of the
    azimuth's ``S`` and moves the estimate by up to 4e-4 mm. The filter is
    invariant to the measurement's units, so dynamax is given them in
    micrometres and microradians (:data:`DYNAMAX_SCALE`), where the boost is
    below 1e-12 of ``S``: the same filter as jaxtraj's (1e-13 mm apart on
    200 seeds here; ``tests/test_baselines.py`` asserts 1e-9 mm). Needs
    dynamax (the ``bench`` extra)."""
    import warnings

    with warnings.catch_warnings():  # tensorflow_probability (dynamax's) uses a deprecated jax.core name
        warnings.simplefilter("ignore", DeprecationWarning)
        from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, extended_kalman_filter

    prm = _Params(*inp.params)
    sensor = _sensor(inp)
    scale = jnp.asarray(DYNAMAX_SCALE, inp.dtype)
    F = jnp.asarray([[1.0, prm.dt], [0.0, 1.0]], inp.dtype)
    params = ParamsNLGSSM(
        initial_mean=jnp.asarray([prm.x0_p, prm.x0_v], inp.dtype),
        initial_covariance=jnp.asarray([[prm.p0_pp, prm.p0_pv], [prm.p0_pv, prm.p0_vv]], inp.dtype),
        dynamics_function=lambda x: F @ x,
        dynamics_covariance=jnp.diag(jnp.asarray([0.0, prm.q], inp.dtype)),
        emission_function=lambda x: E.observe_position(sensor, x[0]) * scale,
        emission_covariance=jnp.diag(jnp.asarray([prm.range_std**2, prm.azimuth_std**2], inp.dtype) * scale**2))

    def one(z):
        return extended_kalman_filter(params, z * scale, output_fields=["filtered_means"]).filtered_means

    return jax.jit(jax.vmap(one))
