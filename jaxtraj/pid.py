r"""The discrete PID of Section 4.2 (eqs. 34-36), as an ``init``/``update`` pair.

Positional form (eq. 35, sampled):

.. math:: u_k = K_P e_k + I_k + D_k,\quad I_k = I_{k-1} + K_I\,\Delta\, e_k,\quad
          D_k = K_D (e_k - e_{k-1}) / \Delta

Incremental form (eq. 36): ``u_k = u_{k-1} + K_P (e_k - e_{k-1}) + K_I Delta e_k
+ K_D (e_k - 2 e_{k-1} + e_{k-2}) / Delta``. The paper's eq. (36) writes
``K_I E(n)`` with the sample time absorbed into ``K_I``; here ``K_I`` is the
continuous gain of eq. (35) and the sample time ``Delta`` is explicit, so the
two forms produce the same output while the output is not saturated (tested).

Options a real axis needs (all off by default, which reproduces the paper):

* ``derivative="measurement"``: differentiate ``-y`` instead of ``e`` (no
  derivative kick from the reference);
* ``tf > 0``: first-order derivative filter ``D_k = (tf D_{k-1} + K_D (x_k -
  x_{k-1})) / (tf + Delta)`` (backward Euler);
* output saturation ``[u_min, u_max]`` (the voltage limit) with anti-windup:
  ``"clamp"`` stops integrating while the output is saturated and the error
  drives it further (positional form); ``"backcalc"`` feeds ``kb (u_sat - u)``
  back into the integrator (positional form). In the incremental form both
  accumulate from the saturated output (the velocity-form property); with
  ``"none"`` it accumulates the unsaturated sum and winds up;
* feedforward ``kv * v_ref + ka * a_ref`` of the planned velocity and
  acceleration (:func:`inverse_model_feedforward` gives the gains that invert
  the first-order servo).

All quantities are arrays (traced), except the static choices (form,
derivative, anti-windup), so that a sweep over gains compiles once.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from jaxtraj._checks import check_real, is_traced

__all__ = ["PIDGains", "PIDOptions", "PIDState", "Controller", "pid_controller", "check_gains",
           "inverse_model_feedforward", "FORMS", "ANTIWINDUP"]

FORMS = ("positional", "incremental")
ANTIWINDUP = ("none", "clamp", "backcalc")
DERIVATIVES = ("error", "measurement")


class PIDGains(NamedTuple):
    """``kp`` [V/mm], ``ki`` [V/(mm s)], ``kd`` [V s/mm]."""

    kp: jax.Array
    ki: jax.Array
    kd: jax.Array


class PIDOptions(NamedTuple):
    """Static choices and traced limits of the controller."""

    form: str = "incremental"
    derivative: str = "error"
    antiwindup: str = "none"
    tf: float = 0.0  # derivative filter time constant [s]; 0: none
    u_min: float = -jnp.inf
    u_max: float = jnp.inf
    kb: float = 0.0  # back-calculation gain [1/s]
    kv: float = 0.0  # feedforward of the planned velocity [V s/mm]
    ka: float = 0.0  # feedforward of the planned acceleration [V s^2/mm]


class PIDState(NamedTuple):
    integral: jax.Array
    e1: jax.Array  # previous error
    d: jax.Array  # filtered derivative term
    u: jax.Array  # previous output (incremental form: the accumulator)
    prev_x: jax.Array  # previous value of the differentiated signal


class Controller(NamedTuple):
    """``init() -> state``; ``update(state, r, y, v_ref=0, a_ref=0) -> (state, u, saturated)``."""

    init: Callable
    update: Callable


def check_gains(gains: PIDGains, opts: PIDOptions, dt) -> None:
    """Raise ``ValueError`` for concrete bad gains or options."""
    for name in ("kp", "ki", "kd"):
        check_real(f"gains.{name}", getattr(gains, name))
    check_real("dt", dt, lo=0.0, lo_open=True)
    if opts.form not in FORMS:
        raise ValueError(f"form = {opts.form!r}: must be one of {', '.join(FORMS)}")
    if opts.antiwindup not in ANTIWINDUP:
        raise ValueError(f"antiwindup = {opts.antiwindup!r}: must be one of {', '.join(ANTIWINDUP)}")
    if opts.derivative not in DERIVATIVES:
        raise ValueError(f"derivative = {opts.derivative!r}: must be one of {', '.join(DERIVATIVES)}")
    check_real("tf", opts.tf, lo=0.0)
    check_real("kb", opts.kb, lo=0.0)
    check_real("kv", opts.kv)
    check_real("ka", opts.ka)
    if not (is_traced(opts.u_min) or is_traced(opts.u_max)):
        lo, hi = float(opts.u_min), float(opts.u_max)
        if lo != lo or hi != hi or not lo < hi:
            raise ValueError(f"u_min = {lo:g}, u_max = {hi:g}: the saturation band needs u_min < u_max")


def inverse_model_feedforward(Hm, N1, pitch=2.0 * jnp.pi):
    """``(kv, ka)`` that invert ``v = g N1 / (Hm s + 1) u``: ``u = (v + Hm a) / (g N1)``."""
    g = pitch / (2.0 * jnp.pi)
    return 1.0 / (g * N1), Hm / (g * N1)


def pid_controller(gains: PIDGains, dt, opts: PIDOptions = PIDOptions()) -> Controller:
    """The PID for one gain set (see the module docstring)."""
    dtype = jnp.result_type(*(jnp.asarray(g) for g in gains), float)  # integer gains become floats
    kp, ki, kd = (jnp.asarray(g, dtype) for g in gains)
    dt = jnp.asarray(dt, kp.dtype)
    tf = jnp.asarray(opts.tf, kp.dtype)
    u_min, u_max = jnp.asarray(opts.u_min, kp.dtype), jnp.asarray(opts.u_max, kp.dtype)

    def init() -> PIDState:
        z = jnp.zeros((), kp.dtype)
        return PIDState(z, z, z, z, z)

    def _deriv(s: PIDState, x):
        raw = kd * (x - s.prev_x)
        return (tf * s.d + raw) / (tf + dt)

    def update(s: PIDState, r, y, v_ref=0.0, a_ref=0.0):
        e = r - y
        x = e if opts.derivative == "error" else -y
        ff = opts.kv * v_ref + opts.ka * a_ref
        if opts.form == "positional":
            integral = s.integral + ki * dt * e
            d = _deriv(s, x)
            u = kp * e + integral + d + ff
            u_sat = jnp.clip(u, u_min, u_max)
            sat = u_sat != u
            if opts.antiwindup == "clamp":
                deeper = (u > u_max) & (e > 0) | (u < u_min) & (e < 0)
                integral = jnp.where(deeper, s.integral, integral)
            elif opts.antiwindup == "backcalc":
                integral = integral + opts.kb * dt * (u_sat - u)
            new = PIDState(integral, e, d, u_sat, x)
            return new, u_sat, sat
        # incremental: the accumulator holds the feedback part; feedforward is added on top
        d = _deriv(s, x)
        du = kp * (e - s.e1) + ki * dt * e + (d - s.d)
        acc = s.u + du
        u = acc + ff
        u_sat = jnp.clip(u, u_min, u_max)
        sat = u_sat != u
        if opts.antiwindup != "none":
            acc = u_sat - ff  # velocity form: accumulate from the saturated output
        new = PIDState(s.integral, e, d, acc, x)
        return new, u_sat, sat

    return Controller(init, update)

