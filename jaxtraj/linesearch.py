r"""optax's zoom line search with one value and gradient per step, also under vmap (not in the paper).

The L-BFGS variant of the gradient optimum (:mod:`jaxtraj.gradient`) takes
its step length from optax's zoom line search (Nocedal and Wright's
algorithms 3.5 and 3.6). Each step of that search is a ``lax.cond``: it
either widens the interval (3.5) or zooms into it (3.6), and each branch
evaluates the objective's value and gradient at its own trial step. jaxtraj
vmaps the descent over starts and rows, and a ``cond`` whose predicate is
batched runs both branches and selects: every line-search step evaluated the
objective twice, and the compiled program held the objective's forward and
reverse pass once more than it needs (the closed loop of the gains' tuning
among them).

:func:`zoom` is the same search with the evaluation taken out of the branches:

1. a first pass of optax's step with a stand-in for the objective gives the
   trial step length. Both branches choose it from the state alone, before
   they evaluate anything; the stand-in's value (-inf, a zero gradient)
   satisfies both of the search's conditions wherever the value and slope
   at the line's origin are finite (:mod:`jaxtraj.gradient` passes 0 and a
   zero gradient where they are not), so that the step keeps the trial
   length and does not fall back to its safe step. The stand-in's
   arithmetic is left out by XLA wherever it does not reach the length;
2. the objective is evaluated once, at ``params + length * updates``, as
   optax forms the trial point;
3. optax's step runs again, each branch reading that value and gradient.

With ``merit=True`` the objective also returns the merit that ranks
:func:`jaxtraj.gradient.minimize`'s iterates, computed in the same forward
pass, and the state keeps the merit of the point the search accepts (its
last trial, its safe point or the line's origin), so that the descent ranks
its new iterate without one more forward pass through the objective.

So the search is optax's, decision for decision. On one start (no vmap) it
takes optax's line-search counts, and the same iterates to the bit where
the objective is smooth; on a kink one iterate rounded one ulp otherwise
(the same arithmetic in other fused kernels), which the descent then grows
(``tests/test_optimize.py``). Under vmap XLA fuses the program otherwise
again, which moves the last bits of a descent. It relies on optax's
``zoom_linesearch`` (``optax._src.linesearch``, the same pieces optax's
``scale_by_zoom_linesearch`` is made of), as it stands from optax 0.2.5 on
(the tests run on the version ``constraints.txt`` pins).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from optax._src import linesearch as _optax_linesearch

__all__ = ["zoom", "MeritZoomState"]


class MeritZoomState(NamedTuple):
    """optax's ``ScaleByZoomLinesearchState`` with the merit of the point the
    line search accepted (``zoom(merit=True)``)."""

    learning_rate: jax.Array
    value: jax.Array
    grad: object
    merit: jax.Array
    info: optax.ZoomLinesearchInfo


def zoom(max_linesearch_steps: int = 20, initial_guess_strategy: str = "one",
         merit: bool = False) -> optax.GradientTransformationExtraArgs:
    """optax's ``scale_by_zoom_linesearch`` (its other settings at their
    defaults) with one value and gradient per line-search step; the defaults
    here are the ones ``optax.lbfgs()`` uses. Its state is optax's
    ``ScaleByZoomLinesearchState``, so ``value``, ``grad`` and
    ``num_linesearch_steps`` are read from it as from optax's.

    With ``merit=True`` the ``value_fn`` the update is given returns
    ``(value, merit)``, a scalar that ranks points and is computed in the
    same forward pass (:func:`jaxtraj.gradient.minimize` ranks its iterates
    so). The state is then a :class:`MeritZoomState`: beside the value and
    gradient of the point the search accepts it keeps that point's merit, so
    that a descent ranks the point without evaluating it again. The merit of
    the line's origin (the accepted point is the origin where the search
    falls back on a zero step) is the state's own ``merit``: the caller sets
    it for the start (``tree_set(..., merit=...)``), and each update leaves
    the next origin's."""
    own = optax.scale_by_zoom_linesearch(max_linesearch_steps=max_linesearch_steps,
                                         initial_guess_strategy=initial_guess_strategy)
    init_ls, step_ls, cond_ls = _optax_linesearch.zoom_linesearch(max_linesearch_steps=max_linesearch_steps)

    def init(params):
        st = own.init(params)
        if not merit:
            return st
        return MeritZoomState(st.learning_rate, st.value, st.grad, jnp.full_like(st.value, jnp.inf), st.info)

    def update(updates, state, params, *, value, grad, value_fn):
        value_and_grad = jax.value_and_grad(value_fn, has_aux=merit)
        value_dtype = jnp.asarray(value).dtype

        def stand_in(step):
            return jnp.asarray(-jnp.inf, value_dtype), jax.tree.map(jnp.zeros_like, step)

        def search_step(carry):
            s, _, _, merit_safe = carry
            length = step_ls(s, value_and_grad_fn=stand_in, fn_kwargs={}).stepsize
            v, g = value_and_grad(jax.tree.map(lambda p, u: p + length * u, s.params, s.updates))
            v, m = v if merit else (v, jnp.zeros((), value_dtype))
            s = step_ls(s, value_and_grad_fn=lambda _step: (v, g), fn_kwargs={})
            # the search keeps a safe point (sufficient decrease met) to fall back on: the trial's merit
            # is that point's where the safe step length is the trial's (the same point)
            return s, length, m, jnp.where(s.safe_stepsize == length, m, merit_safe)

        s = init_ls(updates, params, value=value, grad=grad, prev_stepsize=state.learning_rate,
                    initial_guess_strategy=initial_guess_strategy)
        origin_merit = state.merit if merit else jnp.zeros((), value_dtype)
        zero = jnp.zeros((), value_dtype)
        s, length, merit_trial, merit_safe = jax.lax.while_loop(
            lambda c: cond_ls(c[0]), search_step, (s, zero, zero, jnp.asarray(origin_merit, value_dtype)))
        info = optax.ZoomLinesearchInfo(num_linesearch_steps=s.count, decrease_error=s.decrease_error,
                                        curvature_error=s.curvature_error)
        if merit:
            # the search ends on its last trial or falls back on its safe point (the origin if none)
            new_state = MeritZoomState(s.stepsize, s.value, s.grad,
                                       jnp.where(s.stepsize == length, merit_trial, merit_safe), info)
        else:
            new_state = optax.ScaleByZoomLinesearchState(learning_rate=s.stepsize, value=s.value, grad=s.grad,
                                                         info=info)
        return jax.tree.map(lambda u: s.stepsize * u, updates), optax.tree_utils.tree_cast_like(new_state, state)

    return optax.GradientTransformationExtraArgs(init, update)
