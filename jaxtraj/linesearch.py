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
   zero gradient where they are not), so that the step keeps the trial length and does
   not fall back to its safe step. The stand-in's
   arithmetic is left out by XLA wherever it does not reach the length;
2. the objective is evaluated once, at ``params + length * updates``, as
   optax forms the trial point;
3. optax's step runs again, each branch reading that value and gradient.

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

import jax
import jax.numpy as jnp
import optax
from optax._src import linesearch as _optax_linesearch

__all__ = ["zoom"]


def zoom(max_linesearch_steps: int = 20, initial_guess_strategy: str = "one") -> optax.GradientTransformationExtraArgs:
    """optax's ``scale_by_zoom_linesearch`` (its other settings at their
    defaults) with one value and gradient per line-search step; the defaults
    here are the ones ``optax.lbfgs()`` uses. Its state is optax's
    ``ScaleByZoomLinesearchState``, so ``value``, ``grad`` and
    ``num_linesearch_steps`` are read from it as from optax's."""
    own = optax.scale_by_zoom_linesearch(max_linesearch_steps=max_linesearch_steps,
                                         initial_guess_strategy=initial_guess_strategy)
    init_ls, step_ls, cond_ls = _optax_linesearch.zoom_linesearch(max_linesearch_steps=max_linesearch_steps)

    def update(updates, state, params, *, value, grad, value_fn):
        value_and_grad = jax.value_and_grad(value_fn)
        value_dtype = jnp.asarray(value).dtype

        def stand_in(step):
            return jnp.asarray(-jnp.inf, value_dtype), jax.tree.map(jnp.zeros_like, step)

        def search_step(s):
            length = step_ls(s, value_and_grad_fn=stand_in, fn_kwargs={}).stepsize
            at_trial = value_and_grad(jax.tree.map(lambda p, u: p + length * u, s.params, s.updates))
            return step_ls(s, value_and_grad_fn=lambda _step: at_trial, fn_kwargs={})

        s = init_ls(updates, params, value=value, grad=grad, prev_stepsize=state.learning_rate,
                    initial_guess_strategy=initial_guess_strategy)
        s = jax.lax.while_loop(cond_ls, search_step, s)
        info = optax.ZoomLinesearchInfo(num_linesearch_steps=s.count, decrease_error=s.decrease_error,
                                        curvature_error=s.curvature_error)
        new_state = optax.ScaleByZoomLinesearchState(learning_rate=s.stepsize, value=s.value, grad=s.grad, info=info)
        return jax.tree.map(lambda u: s.stepsize * u, updates), optax.tree_utils.tree_cast_like(new_state, state)

    return optax.GradientTransformationExtraArgs(own.init, update)
