r"""The open loop's frequency response, for the Bode and Nyquist figures of
``jaxtraj simulate --figure DIR`` (study layer: it uses NumPy beside JAX).

The loop is the one whose margins :func:`jaxtraj.closed_loop.margins`
reports: the sampled open loop ``L(e^{j w T}) = C(z) G(z)`` of the
discretised plant (its carriage block, :func:`jaxtraj.build.loop_block`) and
the positional PID (the incremental form has the same transfer function
while unsaturated), built from the specs by :mod:`jaxtraj.build` exactly as
the kernel builds it, so that the figures and ``simulate``'s margins are of
the same loop. :func:`jaxtraj.closed_loop.open_loop` evaluates ``L``; this
module only chooses the frequencies and puts the phase on a readable branch.

Frequencies run on a log grid from ``1e-5`` of the Nyquist frequency
``pi / T`` up to just below it (``L`` of a sampled loop is periodic in
``w`` with period ``2 pi / T`` and conjugate-symmetric about 0, so this
covers it), with the two crossover frequencies of the margins inserted.
The phase is unwrapped along the grid and shifted by a multiple of 360
degrees so that at the gain crossover it equals ``phase_margin - 180``
(the branch on which the margin is read); without a gain crossover, so that
its median lies in (-360, 0].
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
from jaxtraj import specs as S

__all__ = ["FrequencyResponse", "open_loop_response", "N_FREQUENCIES"]

#: frequencies of the grid (before the two crossovers are inserted)
N_FREQUENCIES = 2000
#: the grid's lowest frequency, as a share of the Nyquist frequency
LOWEST = 1e-5


class FrequencyResponse(NamedTuple):
    """The sampled open loop on a frequency grid, with its margins."""

    w: np.ndarray  # rad/s, increasing, below the Nyquist frequency
    L: np.ndarray  # complex open loop at w
    magnitude_db: np.ndarray  # 20 log10 |L|
    phase_deg: np.ndarray  # arg L [deg], unwrapped (see the module docstring)
    gain_margin: float  # 1 / |L| at the phase crossover (inf: none; nan: the model is not finite)
    phase_margin: float  # deg, 180 + arg L at the gain crossover (inf: none; nan: not finite)
    phase_crossover: float  # rad/s, where arg L = -180 deg (nan: none)
    gain_crossover: float  # rad/s, where |L| = 1 (nan: none)
    L_phase_crossover: complex  # L there (nan: none)
    L_gain_crossover: complex
    nyquist: float  # pi / T [rad/s]
    dt: float  # T [s]


@functools.lru_cache(maxsize=16)
def _response(st: B.Static, n: int):
    @jax.jit
    def go(v):
        dtype = v["controller.kp"].dtype
        Ad, Bd = B.loop_block(B.discrete_plant(v, st, dtype), st)
        # a non-finite model has no margins (NaN), never the "inf" of a loop without a crossing (as build.kernel)
        finite = jnp.all(jnp.isfinite(Ad)) & jnp.all(jnp.isfinite(Bd))
        Ad, Bd = jnp.where(finite, Ad, 0.0), jnp.where(finite, Bd, 0.0)
        gains, _ = B.pid_parts(v, st)
        dt, tf = v["loop.dt"], v["controller.tf"]
        mg = CL.margins(Ad, Bd, gains, dt, tf)
        L = jax.vmap(CL.open_loop(Ad, Bd, gains, dt, tf))
        nyq = jnp.pi / dt
        grid = jnp.geomspace(nyq * LOWEST, nyq * (1 - 1e-9), n).astype(dtype)
        cross = jnp.stack([mg.phase_crossover, mg.gain_crossover])
        nan = jnp.full((), jnp.nan, dtype)
        return {"grid": grid, "L": jnp.where(finite, L(grid), nan), "cross": cross,
                "L_cross": jnp.where(finite, L(jnp.nan_to_num(cross, nan=nyq * LOWEST)), nan),
                "gain_margin": jnp.where(finite, mg.gain_margin, nan),
                "phase_margin": jnp.where(finite, mg.phase_margin, nan), "nyquist": nyq}

    return go


def open_loop_response(specs: S.Specs, n: int = N_FREQUENCIES) -> FrequencyResponse:
    """The open loop of ``specs`` (plant, PID, sample time) on ``n``
    frequencies and its margins, as :func:`jaxtraj.closed_loop.margins`
    computes them for ``simulate`` (one jitted call; new values do not
    recompile). The arithmetic is in the widest float JAX has enabled
    (``simulate`` enables float64)."""
    if isinstance(n, bool) or not isinstance(n, int) or not 10 <= n <= 1_000_000:
        raise ValueError(f"n = {n!r}: must be an integer in [10, 1000000] (frequencies of the grid)")
    st = B.static_of(specs)
    out = jax.device_get(_response(st, n)(B.traced_values(specs, jnp.result_type(float))))
    w, L = np.asarray(out["grid"], float), np.asarray(out["L"])
    wpc, wgc = (float(x) for x in out["cross"])
    Lpc, Lgc = (complex(x) for x in out["L_cross"])
    found = [(x, Lx) for x, Lx in ((wpc, Lpc), (wgc, Lgc)) if math.isfinite(x)]
    if found:  # the crossovers on the grid too, so that the curves pass through the marked points
        w = np.concatenate([w, [x for x, _ in found]])
        L = np.concatenate([L, [Lx for _, Lx in found]])
        order = np.argsort(w, kind="stable")
        w, L = w[order], L[order]
    pm = float(out["phase_margin"])
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = 20 * np.log10(np.abs(L))
    phase = np.degrees(np.unwrap(np.angle(L))) if np.isfinite(L).all() else np.full(w.shape, np.nan)
    if np.isfinite(phase).all():
        if math.isfinite(wgc) and math.isfinite(pm):
            at = phase[np.searchsorted(w, wgc)]
            phase = phase + 360.0 * np.round(((pm - 180.0) - at) / 360.0)
        else:
            phase = phase - 360.0 * np.ceil(np.median(phase) / 360.0)
    return FrequencyResponse(w, L, mag, phase, float(out["gain_margin"]), pm, wpc, wgc, Lpc, Lgc,
                             float(out["nyquist"]), float(specs.loop.dt))
