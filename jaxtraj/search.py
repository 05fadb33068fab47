r"""The subsection search of Section 3 and Fig. 1 of the paper.

The paper minimises the peak acceleration by searching one variable at a time
(x1, then y1, x2 and y2): from a starting point it steps in one direction
while the newly computed maximum acceleration ``a1`` improves on the previous
``a0``; when it does not, the direction is reversed and the step shortened;
the step lengths are 0.1, 0.01 and 0.001. Where the paper is vague, this
implementation chooses as follows (and :func:`minimize` documents it):

* Step lengths are relative to each variable's range (the box of the form):
  0.1 means a tenth of the range. They are configurable (``steps``),
  descending.
* At each step length the search first tries the current direction; if that
  first trial does not improve it tries the opposite direction once. It keeps
  stepping while a trial improves (strictly). When a trial fails after at
  least one accepted step, the direction is reversed and the next, shorter
  step length is taken ("reverse and shorten"). When both directions fail at
  once, the next step length keeps the direction. After the shortest step
  length the search moves to the next variable. So when a variable is left,
  neither neighbour at the shortest step improves on it: on a unimodal
  function of that variable it lies within one shortest step of the minimiser.
* Trial points are clipped into the box (projection); a trial the clip
  leaves where it was does not improve. The objective may return ``inf`` for
  an infeasible point, which is then never accepted.
* A sweep visits the variables in order; sweeps repeat until one brings no
  improvement (``converged``) or ``max_sweeps`` is reached.

The search is pure JAX (one ``lax.while_loop``, one objective evaluation per
iteration) and written for one problem; vmap it over starting points and
problem instances. Like an optax optimiser it is an ``init``/``update`` pair
(:func:`subsection_search`), and :func:`minimize` runs it to the end.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtraj import paper_values as _paper
from jaxtraj._checks import is_traced
from jaxtraj.objective import OptResult, _path_init, _path_push

__all__ = ["SearchState", "Minimizer", "subsection_search", "minimize", "DEFAULT_STEPS", "check_steps", "check_start"]

DEFAULT_STEPS = tuple(_paper.SEARCH_STEPS)  # the paper's step lengths (Sec. 3, Fig. 1)


class SearchState(NamedTuple):
    x: jax.Array  # current point (n,)
    value: jax.Array  # its objective
    start_value: jax.Array
    var: jax.Array  # variable being searched
    level: jax.Array  # index into the step lengths
    direction: jax.Array  # +1 or -1
    moved: jax.Array  # a step was accepted at this level
    flipped: jax.Array  # the opposite direction was tried at this level
    improved: jax.Array  # this sweep improved the point
    evaluations: jax.Array
    sweeps: jax.Array
    done: jax.Array
    converged: jax.Array
    path: tuple


class Minimizer(NamedTuple):
    """``init(f, x0, lo, hi) -> state``, ``update(f, state, lo, hi) -> state``
    (one trial), ``done(state) -> bool``, ``result(state) -> OptResult``."""

    init: Callable
    update: Callable
    done: Callable
    result: Callable


def check_steps(steps, dtype="float64") -> None:
    """Raise ``ValueError`` unless concrete step lengths are finite, descending
    and in [eps, 1], eps the resolution of ``dtype`` (the search's float type):
    a relative step well below it cannot move a variable of the size of its
    range, and a search of such steps had ended where it started, its every start
    reported "converged" (``optimize --steps 1e-300``)."""
    if is_traced(steps):
        return
    arr = np.asarray(steps, dtype=float)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"steps = {steps!r}: must be a non-empty list of step lengths")
    eps = float(np.finfo(np.dtype(dtype)).eps)
    for i, v in enumerate(arr):
        if not np.isfinite(v) or v <= 0 or v > 1:
            raise ValueError(f"steps[{i}] = {v:g}: must be a finite step length in (0, 1] (relative to the range)")
        if v < eps:
            raise ValueError(f"steps[{i}] = {v:g}: below {np.dtype(dtype).name}'s resolution, where a step cannot "
                             f"move a variable; must be in [{eps:.3g}, 1] (relative to the range)")
    if np.any(np.diff(arr) >= 0):
        raise ValueError(f"steps = {arr.tolist()}: must be strictly descending")


def check_start(x0, lo, hi, names=None) -> None:
    """Raise ``ValueError`` when a concrete start lies outside the box."""
    if any(is_traced(v) for v in (x0, lo, hi)):
        return
    x0, lo, hi = (np.asarray(v, dtype=float) for v in (x0, lo, hi))
    for i in range(x0.shape[-1]):
        name = names[i] if names else f"x0[{i}]"
        if not (np.isfinite(x0[..., i]).all() and (x0[..., i] >= lo[..., i]).all() and (x0[..., i] <= hi[..., i]).all()):
            bad = np.asarray(x0[..., i]).flat[0]
            raise ValueError(f"{name} = {bad:.6g}: the start must lie in the box [{np.asarray(lo[..., i]).flat[0]:.6g}, "
                             f"{np.asarray(hi[..., i]).flat[0]:.6g}]")


def subsection_search(steps=DEFAULT_STEPS, max_sweeps: int = 200, path_len: int = 0) -> Minimizer:
    """The subsection search as an ``init``/``update`` pair (see the module
    docstring for the rules). ``max_sweeps`` and ``path_len`` are static."""
    check_steps(steps)
    if isinstance(max_sweeps, bool) or not isinstance(max_sweeps, int) or max_sweeps < 1:
        raise ValueError(f"max_sweeps = {max_sweeps!r}: must be an integer >= 1")
    if isinstance(path_len, bool) or not isinstance(path_len, int) or path_len < 0:
        raise ValueError(f"path_len = {path_len!r}: must be an integer >= 0")
    n_levels = len(np.asarray(steps)) if not is_traced(steps) else steps.shape[0]

    def init(f, x0, lo, hi) -> SearchState:
        x0 = jnp.clip(x0, lo, hi)
        f0 = f(x0)
        i32 = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
        false = jnp.asarray(False)
        return SearchState(x0, f0, f0, i32(0), i32(0), jnp.ones((), x0.dtype), false, false, false, i32(1),
                           i32(0), false, false, _path_init(x0, f0, path_len))

    def update(f, s: SearchState, lo, hi) -> SearchState:
        steps_ = jnp.asarray(steps, s.x.dtype)
        n = s.x.shape[0]
        span = (hi - lo)[s.var]
        trial_i = jnp.clip(s.x[s.var] + s.direction * steps_[s.level] * span, lo[s.var], hi[s.var])
        trial = s.x.at[s.var].set(trial_i)
        ft = f(trial)
        better = (ft < s.value) & (trial_i != s.x[s.var])
        evals = s.evaluations + 1

        # on failure: flip once if nothing moved at this level, else shorten
        flip = ~better & ~s.moved & ~s.flipped
        shorten = ~better & ~flip
        new_dir = jnp.where(flip | (shorten & s.moved), -s.direction, s.direction)
        level = jnp.where(shorten, s.level + 1, s.level)
        next_var = shorten & (level >= n_levels)
        var = jnp.where(next_var, s.var + 1, s.var)
        level = jnp.where(next_var, 0, level)
        new_dir = jnp.where(next_var, jnp.ones_like(new_dir), new_dir)
        end_sweep = next_var & (var >= n)
        improved = s.improved | better
        sweeps = jnp.where(end_sweep, s.sweeps + 1, s.sweeps)
        converged = end_sweep & ~improved
        done = converged | (end_sweep & (sweeps >= max_sweeps))
        var = jnp.where(end_sweep, 0, var)

        return SearchState(
            x=jnp.where(better, trial, s.x),
            value=jnp.where(better, ft, s.value),
            start_value=s.start_value,
            var=var,
            level=level,
            direction=new_dir,
            moved=jnp.where(shorten, False, s.moved | better),
            flipped=jnp.where(shorten, False, s.flipped | flip),
            improved=jnp.where(end_sweep, False, improved),
            evaluations=evals,
            sweeps=sweeps,
            done=done,
            converged=converged,
            path=jax.tree.map(
                lambda new, old: jnp.where(better, new, old),
                _path_push(s.path, trial, ft, evals, path_len),
                s.path,
            ),
        )

    def done(s: SearchState):
        return s.done

    def result(s: SearchState) -> OptResult:
        px, pf, pe, pn = s.path
        return OptResult(s.x, s.value, s.start_value, s.evaluations, s.sweeps, s.converged,
                         jnp.zeros((), jnp.int32), px, pf, pe, pn)

    return Minimizer(init, update, done, result)


def minimize(f: Callable, x0, lo, hi, steps=DEFAULT_STEPS, max_sweeps: int = 200, path_len: int = 0) -> OptResult:
    r"""Minimise ``f`` over the box ``[lo, hi]`` by the subsection search.

    Args:
      f: objective of one point ``x`` (shape ``(n,)``), returning a scalar;
        ``inf`` marks an infeasible point.
      x0: starting point inside the box (a concrete start outside it is a
        ``ValueError``; a traced one is clipped into it).
      lo, hi: the box, shape ``(n,)``; step lengths are relative to ``hi - lo``.
      steps: descending relative step lengths (the paper: 0.1, 0.01, 0.001).
      max_sweeps: cap on the sweeps over the variables (static).
      path_len: how many accepted points to record for plots (static).

    Returns:
      :class:`jaxtraj.objective.OptResult`. ``value <= start_value`` always.

    Example:
      >>> import jax.numpy as jnp
      >>> from jaxtraj.search import minimize
      >>> r = minimize(lambda x: (x[0] - 0.3141) ** 2, jnp.array([0.9]), jnp.array([0.0]), jnp.array([1.0]))
      >>> abs(float(r.x[0]) - 0.3141) <= 0.001
      True
    """
    opt = subsection_search(steps, max_sweeps, path_len)
    check_start(x0, lo, hi)
    lo, hi = jnp.asarray(lo), jnp.asarray(hi)
    state = opt.init(f, jnp.asarray(x0, lo.dtype), lo, hi)
    state = jax.lax.while_loop(lambda s: ~opt.done(s), lambda s: opt.update(f, s, lo, hi), state)
    return opt.result(state)
