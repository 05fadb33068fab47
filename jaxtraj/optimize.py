"""One entry point for the acceleration optimisation of Section 3.

:func:`solve` runs one method (the paper's subsection search, or the optax
gradient variant with Adam or L-BFGS) from one start on one problem, in either
form; :func:`describe` turns its result into the quantities a report needs
(knots, split ratio, ramp shape, exact peaks, status). Both are written for
one instance; the study layer vmaps them over starts and problems.

Starts are drawn in the unit cube and mapped onto the feasible set by the
form (:meth:`jaxtraj.objective.Form.from_unit`), so that every method of a
comparison starts from the same points (common random numbers): the key of
start ``k`` is ``fold_in(root_key, k)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtraj import gradient as _gradient
from jaxtraj import objective as O
from jaxtraj import profile as P
from jaxtraj import search as _search
from jaxtraj import status as _status
from jaxtraj._checks import _fmt, is_traced

__all__ = ["METHODS", "Options", "solve", "describe", "start_point", "endings"]

#: method names: the search, and the gradient variant with each optimiser
METHODS = ("search", "adam", "lbfgs")


class Options(NamedTuple):
    """Static settings of the methods (hashable, so that a jitted kernel can
    close over them)."""

    steps: tuple = _search.DEFAULT_STEPS
    max_sweeps: int = 200
    adam_iters: int = 500
    adam_lr: float = 0.3
    adam_decay: float = 0.99
    lbfgs_iters: int = 100

    def iteration_cap(self, method: str) -> int:
        """The cap on ``OptResult.iterations`` of ``method``: sweeps of the
        search, steps of Adam or L-BFGS. A run that is not ``converged`` ended
        there, or (the gradient variant) on ``max_skipped`` non-finite steps."""
        caps = {"search": self.max_sweeps, "adam": self.adam_iters, "lbfgs": self.lbfgs_iters}
        if method not in caps:
            raise ValueError(f"method = {method!r}: must be one of {', '.join(METHODS)}")
        return caps[method]


def endings(method: str, iterations, converged, opts: Options = Options()) -> dict:
    """How a batch of runs of ``method`` ended, counted on the host:
    ``converged`` (the method's own stopping rule), ``capped`` (ran to
    :meth:`Options.iteration_cap`) and ``nonfinite`` (the gradient variant's
    stop after ``max_skipped`` non-finite steps in a row)."""
    conv = np.asarray(converged, bool)
    capped = ~conv & (np.asarray(iterations) >= opts.iteration_cap(method))
    return {"converged": int(conv.sum()), "capped": int(capped.sum()), "nonfinite": int((~conv & ~capped).sum())}


def start_point(key, form: O.Form, prob: O.Problem):
    """A uniform start in the unit cube, and its point in the form's variables."""
    u = jax.random.uniform(key, (len(form.names),), dtype=prob.duration.dtype, minval=0.0, maxval=1.0)
    return u, form.from_unit(u, prob)


def _flag(name: str, cap, flag, what: str) -> bool:
    """The static flag of one cap: ``flag`` checked against a concrete cap, or
    derived from it when None; True when None and the cap is traced."""
    if is_traced(cap):
        return True if flag is None else bool(flag)
    arr = np.asarray(cap, dtype=float)
    capped = np.isfinite(arr)
    if flag is None:
        return bool(np.any(capped))
    if not flag and np.any(capped):
        shown = arr[capped].flat[0] if arr.ndim else float(arr)
        raise ValueError(f"{name} = {_fmt(shown)}: the problem caps the peak {what}; {what}=False would ignore it "
                         f"(pass {what}=True or leave it None)")
    return bool(flag)


def solve(method: str, form: O.Form, prob: O.Problem, u0, opts: Options = Options(), velocity: bool | None = None,
          jerk: bool | None = None, path_len: int = 0) -> O.OptResult:
    """Run ``method`` from the unit-cube start ``u0``; see :data:`METHODS`.

    Every cap of ``prob`` is honoured. ``velocity`` and ``jerk`` are static
    flags: whether the objective computes the exact peak velocity (jerk) and
    penalises ``prob.vmax`` (``prob.jmax``).

    - ``None`` (the default) derives the flag from the problem: for a concrete
      cap (a Python or NumPy number, a concrete JAX array, including one a
      jitted function closes over), whether any row of it is finite, as
      :func:`jaxtraj.objective.needs`; for a traced cap (the problem is an
      argument of ``jit``/``vmap``, so its values are unknown on the host),
      True: always correct, only slower than False for an uncapped problem.
    - ``True`` computes the peak whatever the cap (an ``inf`` cap is never
      broken).
    - ``False`` skips it. A concrete cap with a finite row raises
      ``ValueError`` naming the cap and its value; a traced cap cannot be
      checked, so pass False for a traced problem only when its cap is
      ``inf`` in every row (the flag would otherwise drop it silently).

    Raises ``ValueError`` for an unknown ``method``.
    """
    velocity = _flag("vmax", prob.vmax, velocity, "velocity")
    jerk = _flag("jmax", prob.jmax, jerk, "jerk")
    shape = jnp.shape(u0)
    if len(shape) != 1 or shape[0] != len(form.names):
        # a 2-vector start of the 4-knot form had run, its missing coordinates read by JAX's clamped indexing
        # (docs/faults.md, case 125)
        raise ValueError(f"u0 of shape {shape}: the {form.name} form's start is one point of {len(form.names)} "
                         f"coordinates in the unit cube ({', '.join(form.names)}); vmap solve over a batch")
    if method == "search":
        lo, hi = form.box(prob)
        return _search.minimize(lambda x: O.merit(form, x, prob, velocity, jerk), form.from_unit(u0, prob), lo, hi,
                                steps=opts.steps, max_sweeps=opts.max_sweeps, path_len=path_len)
    if method in _gradient.OPTIMIZERS:
        return _gradient.minimize(lambda x: O.penalised(form, x, prob, velocity, jerk),
                                  lambda u: form.from_unit(u, prob), u0, optimizer=method,
                                  max_iter=opts.iteration_cap(method),
                                  learning_rate=opts.adam_lr, decay=opts.adam_decay, path_len=path_len)
    raise ValueError(f"method = {method!r}: must be one of {', '.join(METHODS)}")


def describe(form: O.Form, x, prob: O.Problem) -> dict:
    """Knots, split ratio, ramp shape, exact peaks, violation and status of ``x``."""
    prof = form.profile(x, prob)
    kn = P.knots_of(prof)
    pk = P.peaks(prof)
    v = P.cruise_velocity(prof)
    ev = O.evaluate(form, x, prob)
    finite = jnp.isfinite(pk.acceleration) & jnp.isfinite(pk.velocity) & jnp.isfinite(pk.jerk)
    st = jnp.where(~ev.ordered | (ev.violation > 1e-9), _status.INFEASIBLE,
                   jnp.where(finite, _status.OK, _status.NONFINITE)).astype(jnp.int32)
    ramp_t = jnp.where(kn.t1 > 0, kn.t1, 1.0)
    return {
        "t1": kn.t1,
        "p1": kn.p1,
        "t2": kn.t2,
        "p2": kn.p2,
        "split": kn.t1 / prob.duration,
        "shape": kn.p1 / jnp.where(v * ramp_t != 0, v * ramp_t, 1.0),
        "cruise_velocity": v,
        "peak_velocity": pk.velocity,
        "peak_acceleration": pk.acceleration,
        "peak_jerk": pk.jerk,
        "violation": ev.violation,
        "status": st,
    }
