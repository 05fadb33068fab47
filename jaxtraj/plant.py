r"""The DC servo of Section 4.1 (eqs. 19-27, 37, Table 1) and its discretisation.

Physical model (eqs. 19-22): rotor circuit ``e = L dI/dt + R I + Ae w``,
torque ``F = Am I``, torque balance ``Bm dw/dt + fm w = F - Fc``. With the
inductance neglected (eq. 23) the velocity obeys ``Hm dw/dt + w = N1 e - N2 Fc``
with (eq. 24)

.. math:: H_m = \frac{R B_m}{R f_m + A_m A_e},\quad
          N_1 = \frac{A_m}{R f_m + A_m A_e},\quad
          N_2 = \frac{R}{R f_m + A_m A_e},

so ``G(s) = N1 / (Hm s + 1)`` from voltage to velocity (eq. 26) and
``N1 / (s (Hm s + 1))`` to position (eq. 27).

**Defaults.** Table 1 gives Am = 0.926 N m/A, Bm = 53.321e-4 kg m^2 and
fm = 9.361e-5 N m s/rad but neither R nor Ae. They are chosen so that eq. (24)
gives the paper's N1 = 1.95 and Hm = 0.0236 exactly (eq. 37):
``R = Hm Am / (N1 Bm)`` = 2.1018 ohm and ``Ae = 1/N1 - R fm / Am`` =
0.51261 V s/rad. The inductance defaults to 0 (the paper's first-order
model). The paper applies G(s) to the carriage position in millimetres
directly, so the default lead-screw pitch is 2 pi mm per revolution (1 mm per
radian); set ``pitch`` for a real screw.

**State space** (position first, millimetres and mm/s; input the voltage,
and the load torque Fc as a second, disturbance input):

* first order (``L = 0``): ``x = [p, v]``;
* with the inductance (``L > 0``): ``x = [p, w, I]`` (eq. 22's electrical part).

**Discretisation** of ``dx/dt = A x + B u`` with the input held over each
sample: exact zero-order hold by the matrix exponential of the augmented
matrix ``[[A, B], [0, 0]] dt``, Tustin (bilinear) and forward Euler, with the
conventions of ``scipy.signal.cont2discrete``. All are pure JAX and
differentiable with respect to the plant parameters and the sample time.

A lightly damped flexible mode between the carriage and the arm tip
(:class:`FlexMode`) adds two states, so that studies can measure the residual
vibration that the paper's smooth profile is meant to avoid. The load torque
is the second input; :func:`jaxtraj.closed_loop.load_torque` makes it
constant, a step or random.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from jaxtraj import paper_values as _paper
from jaxtraj._checks import check_real, is_traced

__all__ = ["ServoParams", "FlexMode", "paper_servo", "first_order", "transfer_functions", "state_space", "Discrete",
           "discretize", "METHODS"]

METHODS = ("zoh", "tustin", "euler")
#: squarings the zero-order hold's matrix exponential may take (see discretize)
MAX_SQUARINGS = 64

# Table 1 and eq. (37), from jaxtraj.paper_values
_AM, _BM, _FM = _paper.TORQUE_CONSTANT, _paper.ROTOR_INERTIA, _paper.VISCOUS_FRICTION
_N1, _HM = _paper.N1, _paper.HM
_R = _HM * _AM / (_N1 * _BM)
_AE = 1.0 / _N1 - _R * _FM / _AM


class FlexMode(NamedTuple):
    """A lightly damped mode between the driven carriage and the arm tip.

    The arm tip ``q`` follows the carriage ``p`` through a spring-damper,
    ``q'' = wn^2 (p - q) + 2 zeta wn (p' - q')``, with ``wn = 2 pi freq``. The
    arm's reaction on the motor is neglected (a light arm on a stiff screw),
    so the motor side is unchanged and the encoder still reads ``p``.
    """

    freq: jax.Array  # natural frequency [Hz], > 0
    damping: jax.Array  # damping ratio, >= 0


class ServoParams(NamedTuple):
    """Physical parameters of the servo (SI, except the pitch in mm/rev).

    Attributes:
      R: rotor resistance [ohm], > 0.
      L: rotor inductance [H], >= 0 (0: first-order model, eq. 23).
      Am: torque constant [N m / A], > 0.
      Ae: EMF constant [V s / rad], >= 0.
      Bm: rotor inertia [kg m^2], > 0.
      fm: viscous friction [N m s / rad], >= 0.
      pitch: carriage travel per motor revolution [mm], > 0.
    """

    R: jax.Array
    L: jax.Array
    Am: jax.Array
    Ae: jax.Array
    Bm: jax.Array
    fm: jax.Array
    pitch: jax.Array


def paper_servo(L: float = 0.0, pitch: float = 2.0 * math.pi) -> ServoParams:
    """Table 1 of the paper, with R and Ae chosen so that N1 = 1.95 and
    Hm = 0.0236 (eq. 37); see the module docstring."""
    return ServoParams(_R, L, _AM, _AE, _BM, _FM, pitch)


def check_params(p: ServoParams) -> None:
    """Raise ``ValueError`` for concrete parameters out of their ranges."""
    for name in ("R", "Am", "Bm", "pitch"):
        check_real(f"plant.{name}", getattr(p, name), lo=0.0, lo_open=True)
    for name in ("L", "Ae", "fm"):
        check_real(f"plant.{name}", getattr(p, name), lo=0.0)


def first_order(p: ServoParams):
    """``(Hm, N1, N2)`` of eq. (24)."""
    den = p.R * p.fm + p.Am * p.Ae
    return p.R * p.Bm / den, p.Am / den, p.R / den


def transfer_functions(p: ServoParams):
    """Eqs. (26)-(27) as ``(num, den)`` coefficient arrays (highest power
    first, as ``scipy.signal``): the velocity ``Omega(s)/E(s) = N1 / (Hm s +
    1)`` [rad/s per V] and the angle ``P(s)/E(s) = N1 / (s (Hm s + 1))``
    [rad per V]. Multiply by ``pitch / (2 pi)`` for millimetres."""
    Hm, N1, _ = first_order(ServoParams(*(jnp.asarray(v, jnp.result_type(float)) for v in p)))
    one, zero = jnp.ones_like(Hm), jnp.zeros_like(Hm)
    return {"velocity": (jnp.stack([N1]), jnp.stack([Hm, one])),
            "position": (jnp.stack([N1]), jnp.stack([Hm, one, zero]))}


def state_space(p: ServoParams, inductance: bool = False, mode: FlexMode | None = None):
    """Continuous ``(A, B)`` with inputs ``[voltage, load torque]``.

    ``inductance`` (static) keeps the electrical state (eq. 22); otherwise the
    first-order model of eq. (23) is used whatever ``p.L`` is. ``mode`` adds
    the arm tip's position and velocity as states 3 and 4 (first-order model
    only): ``x = [p, v, q, q']``.
    """
    check_params(p)
    if inductance:
        # the electrical state divides by L: L = 0 had given an A of inf (docs/faults.md, case 130)
        check_real("plant.L", p.L, lo=0.0, lo_open=True)
    p = ServoParams(*(jnp.asarray(v, jnp.result_type(float)) for v in p))
    g = p.pitch / (2.0 * jnp.pi)  # mm per rad
    z = jnp.zeros_like(p.R)
    if mode is not None and inductance:
        raise ValueError("mode: the flexible mode is modelled on the first-order servo; use inductance=False")
    if not inductance:
        Hm, N1, N2 = first_order(p)
        A = jnp.array([[z, 1.0 + z], [z, -1.0 / Hm]])
        B = jnp.array([[z, z], [g * N1 / Hm, -g * N2 / Hm]])
        if mode is None:
            return A, B
        check_real("mode.freq", mode.freq, lo=0.0, lo_open=True)
        check_real("mode.damping", mode.damping, lo=0.0)
        wn = 2.0 * jnp.pi * jnp.asarray(mode.freq, A.dtype)
        c = 2.0 * jnp.asarray(mode.damping, A.dtype) * wn
        k = wn**2
        A = jnp.array([[z, 1.0 + z, z, z], [z, -1.0 / Hm, z, z], [z, z, z, 1.0 + z], [k, c, -k, -c]])
        B = jnp.concatenate([B, jnp.zeros((2, 2), B.dtype)], axis=0)
        return A, B
    A = jnp.array(
        [
            [z, g, z],
            [z, -p.fm / p.Bm, p.Am / p.Bm],
            [z, -p.Ae / p.L, -p.R / p.L],
        ]
    )
    B = jnp.array([[z, z], [z, -1.0 / p.Bm], [1.0 / p.L, z]])
    return A, B


class Discrete(NamedTuple):
    """``x[k+1] = Ad x[k] + Bd u[k]``, ``u`` held over ``[k dt, (k+1) dt)``."""

    Ad: jax.Array
    Bd: jax.Array


def _check_dt(dt, A, method) -> None:
    check_real("dt", dt, lo=0.0, lo_open=True)
    # the zero-order hold is exact at any dt; the approximations are not
    if method == "zoh" or is_traced(dt) or is_traced(A):
        return
    eig = jnp.linalg.eigvals(jnp.asarray(A))
    fastest = float(jnp.max(jnp.abs(eig)))
    if fastest * float(dt) > 0.5:
        warnings.warn(
            f"dt = {float(dt):g}: the plant's fastest mode has time constant {1 / fastest:.3g} s; "
            "dt is coarse for it (Euler may be unstable, Tustin warps it)",
            stacklevel=3,
        )


def _balance(M, sweeps: int = 8):
    """log2 of a diagonal similarity ``D`` that balances ``M`` (Parlett and
    Reinsch: each state's off-diagonal row and column sums made alike, one
    state at a time, by powers of two, so the transform itself is exact)."""
    n = M.shape[0]
    off = jnp.abs(M) * (1.0 - jnp.eye(n, dtype=M.dtype))

    def sweep(_, d):
        for i in range(n):
            S = off * jnp.exp2(d[None, :] - d[:, None])
            c, r = jnp.sum(S[:, i]), jnp.sum(S[i, :])
            ok = (c > 0) & (r > 0)
            d = d.at[i].add(jnp.where(ok, jnp.round(0.5 * jnp.log2(jnp.where(ok, r, 1.0) / jnp.where(ok, c, 1.0))),
                                      0.0))
        return d

    return jax.lax.fori_loop(0, sweeps, sweep, jnp.zeros(n, M.dtype))


#: the 1-norm up to which JAX's highest Pade approximant is accurate to rounding (Higham 2005), per dtype
_PADE_NORM = {"float64": 5.371920351148152, "float32": 3.925724783138660}


def _expm(M):
    """``expm(M)`` of the zero-order hold, exact for stiff and fast modes.

    Scaling and squaring needs about log2(||M|| / 5.4) squarings: 16 (JAX's
    default) left a stiff or fast mode (a 10 kHz arm mode at 1 ms) as NaN, and
    many squarings of a badly balanced matrix lose digits (1.5e-5 relative at
    10 kHz). Balancing first (``expm(M) = D expm(D^-1 M D) D^-1``) brings the
    norm of that case from 4e6 to 70; up to ``MAX_SQUARINGS`` squarings cover
    any balanced norm up to ``theta 2^64`` (9.9e19 in float64, 7.2e19 in
    float32; NaN beyond).

    The scaling is done here, not by ``jax.scipy.linalg.expm``: JAX halves the
    matrix ``floor(log2(||M|| / theta))`` times, which leaves its norm up to
    twice the Pade approximant's bound ``theta``, where Higham's rule takes the
    ceiling. An undamped 10 kHz mode at 10 ms (balanced norm 655) then came
    out 6.7e-11 off in the balanced frame and 5.7e-3 of the largest entry after
    it (a review, against a 60-digit reference). Scaled by the ceiling, JAX's
    expm takes no squaring of its own, and the squarings below restore it:
    5.2e-9 there (scipy: 1.7e-9). A matrix already within the bound runs as before,
    bit for bit."""
    d = _balance(M)
    Mb = M * jnp.exp2(d[None, :] - d[:, None])
    theta = _PADE_NORM[jnp.dtype(M.dtype).name]
    s = jnp.maximum(0.0, jnp.ceil(jnp.log2(jnp.linalg.norm(Mb, 1) / theta)))
    E = jsl.expm(Mb / jnp.exp2(s).astype(M.dtype), max_squarings=0)

    def square(E, i):
        return jnp.where(i < s, jnp.dot(E, E, precision=jax.lax.Precision.HIGHEST), E), None

    E, _ = jax.lax.scan(square, E, jnp.arange(MAX_SQUARINGS, dtype=s.dtype))
    E = jnp.where(s > MAX_SQUARINGS, jnp.nan, E)  # beyond the squarings allowed: NaN, as JAX's expm gives
    return E * jnp.exp2(d[:, None] - d[None, :])


def discretize(A, B, dt, method: str = "zoh") -> Discrete:
    """Discretise ``(A, B)`` with sample time ``dt`` (``method`` static).

    ``"zoh"``: exact for an input held over each sample; ``"tustin"``: the
    bilinear transform (``scipy.signal.cont2discrete(..., "bilinear")``);
    ``"euler"``: forward Euler. A concrete ``dt`` that is not positive and
    finite raises ``ValueError``; one that is coarse for the fastest mode
    warns for Tustin and Euler (the hold is exact at any ``dt``).
    """
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {', '.join(METHODS)}")
    _check_dt(dt, A, method)
    A, B = jnp.asarray(A), jnp.asarray(B)
    dt = jnp.asarray(dt, A.dtype)
    n, m = A.shape[0], B.shape[1]
    eye = jnp.eye(n, dtype=A.dtype)
    if method == "zoh":
        M = jnp.zeros((n + m, n + m), A.dtype).at[:n, :n].set(A * dt).at[:n, n:].set(B * dt)
        E = _expm(M)
        return Discrete(E[:n, :n], E[:n, n:])
    if method == "tustin":
        ima = eye - 0.5 * dt * A
        return Discrete(jnp.linalg.solve(ima, eye + 0.5 * dt * A), jnp.linalg.solve(ima, dt * B))
    return Discrete(eye + dt * A, dt * B)
