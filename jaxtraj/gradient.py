r"""Gradient-based variant of the acceleration optimisation (not in the paper).

The same objective as the subsection search (:mod:`jaxtraj.objective`),
minimised by optax, Adam or L-BFGS (with optax's zoom line search, evaluated once
per step: :mod:`jaxtraj.linesearch`).

How the non-smooth parts are handled:

* **The max.** The objective is the exact peak |acceleration| of
  :func:`jaxtraj.profile.peak_acceleration`: a maximum over segments and
  critical points. Its gradient, which JAX computes through the envelope
  theorem (critical points under ``stop_gradient``), is the gradient of the
  active peak: exact almost everywhere, a subgradient on the kinks where two
  peaks tie. No smoothing temperature is needed on the symmetric form, where
  the two stages' peaks are equal by construction; on the knots form the
  accel/decel tie is a genuine kink, where Adam (with a decaying step) copes
  better than L-BFGS, whose line search can stall there.
* **The box and ordering.** The optimiser sees unbounded variables ``z``;
  ``u = (1 - cos z) / 2`` maps them onto the unit cube and
  ``x = form.from_unit(u)`` onto the feasible set (box, ordered knots,
  minimum cruise), so every iterate is feasible and no projection is needed.
  Unlike a sigmoid, this bounded map reaches the bounds at finite ``z``
  (u = 1 at z = pi, with zero slope), so an optimum on a bound (the split
  ratio 0.5 of the unconstrained problem) is an ordinary stationary point
  rather than a point at infinity.
* **Caps on velocity and jerk.** An exact L1 penalty
  (:func:`jaxtraj.objective.penalised`); the best iterate is kept by the
  lexicographic merit, so a feasible iterate always wins over an infeasible
  one and the result is never worse than the start.
* **Non-finite steps.** A step whose loss or gradient is not finite is not
  applied; it is counted in ``skipped``, and after ``max_skipped`` in a row the
  run stops (its row keeps the best point and is flagged by the caller).

Like the search, :func:`minimize` is written for one problem and one start;
vmap it. ``evaluations`` counts value-and-gradient evaluations: the start's,
then one per Adam step, or an L-BFGS step's line-search steps (the line search
leaves the value and gradient of the point it accepts in optax's state, and
the next step reads them there; in float32, where that point is a float64 one,
the step evaluates them at its own point, one evaluation more). Ranking each new iterate by its merit is
bookkeeping and not counted. L-BFGS in float32 ranks it with one more forward evaluation per step; L-BFGS in
float64 reads the merit that its line search computed, beside the value, at the point it accepted
(:func:`jaxtraj.linesearch.zoom`, ``merit=True``); Adam ranks it one step later, from the merit that the next
step's value-and-gradient computes at it (a run's last iterate takes one pass more of the loop, which ranks
it and changes nothing else). Those forward passes are fused with the gradient's, so the merit may differ
from a forward pass alone at the returned point by an ulp or a few (L-BFGS: 270 of 1,000 random starts on
the paper's case, up to 3.3e-16 relative).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxtraj import linesearch
from jaxtraj.objective import OptResult, _path_init, _path_push

__all__ = ["minimize", "OPTIMIZERS"]

OPTIMIZERS = ("adam", "lbfgs")


class _State(NamedTuple):
    z: jax.Array
    opt_state: object
    best_x: jax.Array
    best: jax.Array
    start: jax.Array
    it: jax.Array
    evals: jax.Array
    skipped: jax.Array
    run_skipped: jax.Array
    done: jax.Array
    converged: jax.Array
    path: tuple
    pending: jax.Array  # Adam: z is an iterate still to rank (by the next step's merit at it)
    finishing: jax.Array  # Adam: the run has ended; this pass ranks its last iterate, then stops


def _unit(z):
    return 0.5 * (1.0 - jnp.cos(z))


def _from_unit_inv(u):
    return jnp.arccos(jnp.clip(1.0 - 2.0 * u, -1.0, 1.0))


def minimize(
    loss: Callable,
    to_x: Callable,
    u0,
    optimizer: str = "adam",
    max_iter: int = 500,
    learning_rate: float = 0.3,
    decay: float = 0.99,
    tol: float = 1e-9,
    max_skipped: int = 5,
    path_len: int = 0,
    log_scale: bool = True,
) -> OptResult:
    r"""Minimise ``loss(x)`` over ``x = to_x(u)``, ``u`` in the open unit cube.

    Args:
      loss: ``loss(x) -> (value, rank)``: the (penalised) value to descend and
        the merit that ranks iterates (see :func:`jaxtraj.objective.penalised`).
      to_x: the map from the unit cube onto the feasible set.
      u0: starting point in the unit cube (shape ``(n,)``); a coordinate on
        the cube's edge (0 or 1) starts sqrt(eps) inside it, where the map
        ``u = (1 - cos z) / 2`` has a slope.
      optimizer: ``"adam"`` or ``"lbfgs"`` (static).
      max_iter: iteration cap (static).
      learning_rate: Adam's initial step in ``z``; it decays by ``decay`` per
        step so that the iterates settle. Unused by L-BFGS (line search).
      tol: stop when the largest change of ``z`` in a step is below ``tol``
        (Adam), or the gradient norm or the change of the value is (L-BFGS).
      max_skipped: stop after this many non-finite steps in a row.
      path_len: accepted points to record for plots (static).
      log_scale: descend ``log(value)`` (static). The minimiser is the same,
        but the gradient no longer scales with the objective, which spans
        decades over the box (the peak acceleration grows like 1 / split); with
        the raw value Adam's second-moment estimate remembers the steep start
        and crawls near the optimum (on the paper's case 93.7 % of 2,000
        random starts reached the optimum within 0.1 %, against 100 % with the
        log).

    Returns:
      :class:`jaxtraj.objective.OptResult`; ``x`` is the best iterate by rank.
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer = {optimizer!r}: must be one of {', '.join(OPTIMIZERS)}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter = {max_iter!r}: must be an integer >= 1")
    if not isinstance(u0, jax.core.Tracer):
        u = jnp.asarray(u0)
        if not bool(jnp.all(jnp.isfinite(u) & (u >= 0) & (u <= 1))):
            raise ValueError(f"u0 = {u.tolist()}: the start must lie in the unit cube [0, 1]^{u.shape[-1]}")

    def z_loss(z):
        value, rank = loss(to_x(_unit(z)))
        if log_scale:
            value = jnp.log(jnp.maximum(value, jnp.finfo(value.dtype).tiny))
        return value, rank

    # a start on the cube's edge begins sqrt(eps) inside it: there the map's slope, sin(z) / 2, is 0, and a
    # coordinate started exactly at 0 or 1 had never moved (4545 against the grid's 172.97 from u0 = [0, 0.5],
    # "converged"; an API review; docs/faults.md, case 124). Every other start is its own point, bit for bit
    u0 = jnp.asarray(u0)
    edge = jnp.sqrt(jnp.finfo(jnp.result_type(u0, float)).eps)
    z0 = _from_unit_inv(jnp.where(u0 <= 0, edge, jnp.where(u0 >= 1, 1 - edge, u0)))
    x0 = to_x(_unit(z0))
    vg = jax.value_and_grad(z_loss, has_aux=True)

    if optimizer == "adam":
        opt = optax.adam(optax.exponential_decay(learning_rate, 1, decay))
    else:
        # one evaluation per line-search step under vmap, which also gives the merit of the point it accepts
        opt = optax.lbfgs(linesearch=linesearch.zoom(merit=True))
    # L-BFGS in float64: the line search leaves the value and gradient of the
    # point it accepts in its state (optax.value_and_grad_from_state's idiom),
    # and a step reads them there instead of evaluating them again. The
    # idiom's own lax.cond for the first step would run both branches under
    # vmap, so the start's value and gradient go into the state here. Not in
    # float32: with x64 on, the line search takes float32 parameters a float64
    # step, so the point it evaluated is not the float32 point the step moves
    # to (its stored gradient was off by up to 3.7x in a review's capped
    # float32 runs); there the step evaluates at its own point, as Adam does.
    reuse = optimizer == "lbfgs" and jnp.asarray(z0).dtype == jnp.float64
    if reuse:
        (v0, r0), g0 = vg(z0)
        opt_state = optax.tree_utils.tree_set(opt.init(z0), value=v0, grad=g0, merit=r0)
    else:
        (_, r0) = z_loss(z0)
        opt_state = opt.init(z0)

    i32 = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
    no = jnp.asarray(False)
    state = _State(z0, opt_state, x0, r0, r0, i32(0), i32(1), i32(0), i32(0), no, no,
                   _path_init(x0, r0, path_len), no, no)
    # Adam ranks each iterate one step later, from the merit that the next step's value-and-gradient computes
    # at it: one forward pass fewer in every step (and in the compiled loop). Not L-BFGS in float32, whose
    # convergence test needs the new iterate's value in the step that makes it
    defer = optimizer == "adam"

    def ranked(s: _State, rank_z) -> _State:
        """``s`` with its pending iterate ``s.z``, of merit ``rank_z``, ranked (kept where it is the best; its
        path row takes ``s.evals``, the count it came with)."""
        x_z = to_x(_unit(s.z))
        better = s.pending & (rank_z < s.best)
        path = jax.tree.map(lambda a, b: jnp.where(better, a, b),
                            _path_push(s.path, x_z, rank_z, s.evals, path_len), s.path)
        return s._replace(best_x=jnp.where(better, x_z, s.best_x), best=jnp.where(better, rank_z, s.best),
                          path=path, pending=no)

    def step(s: _State) -> _State:
        if not reuse:
            (value, rank_z), grad = vg(s.z)
        else:
            value = optax.tree_utils.tree_get(s.opt_state, "value")
            grad = optax.tree_utils.tree_get(s.opt_state, "grad")
        if defer:
            s = ranked(s, rank_z)
        finite = jnp.isfinite(value) & jnp.all(jnp.isfinite(grad))
        grad = jnp.where(finite, grad, 0.0)
        if optimizer == "adam":
            updates, new_opt = opt.update(grad, s.opt_state, s.z)
            extra = 0
        else:
            updates, new_opt = opt.update(grad, s.opt_state, s.z, value=jnp.where(finite, value, 0.0), grad=grad,
                                          value_fn=z_loss)
            extra = jnp.asarray(optax.tree_utils.tree_get(new_opt, "num_linesearch_steps"), jnp.int32)
        z_new = s.z + updates
        ok = finite & jnp.all(jnp.isfinite(z_new))
        z_new = jnp.where(ok, z_new, s.z)
        new_opt = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_opt, s.opt_state)
        x_new = to_x(_unit(z_new))
        if defer:
            r_new = None  # ranked by the next pass of the loop
        elif reuse:
            # the line search's value and merit at the point it accepted, z_new (the line search forms
            # it in its own kernel, which may round it an ulp otherwise; a step not applied restored the
            # state of s.z): read, not evaluated again
            v_new = optax.tree_utils.tree_get(new_opt, "value")
            r_new = optax.tree_utils.tree_get(new_opt, "merit")
        else:
            (v_new, r_new) = z_loss(z_new)  # ranks the new iterate (bookkeeping, not counted)
        better = no if defer else ok & (r_new < s.best)
        # the line search's steps (L-BFGS: each a value and gradient), and the
        # step's own evaluation at s.z unless it read the line search's
        evals = s.evals + extra + (0 if reuse else 1)
        run_skipped = jnp.where(ok, 0, s.run_skipped + 1)
        change = jnp.max(jnp.abs(z_new - s.z))
        if optimizer == "adam":
            conv = ok & (change < tol)
        else:
            conv = ok & ((jnp.linalg.norm(grad) < tol) | (change < tol) |
                         (jnp.abs(v_new - value) <= tol * jnp.maximum(jnp.abs(value), 1e-300)))
        it = s.it + 1
        done = conv | (it >= max_iter) | (run_skipped >= max_skipped)
        # a run that ends on a new iterate takes one pass more, to rank it (counted nowhere)
        finishing = done & ok if defer else no
        new = _State(
            z_new,
            new_opt,
            s.best_x if defer else jnp.where(better, x_new, s.best_x),
            s.best if defer else jnp.where(better, r_new, s.best),
            s.start,
            it,
            evals,
            s.skipped + jnp.where(ok, 0, 1),
            run_skipped,
            done,
            conv,
            s.path if defer else jax.tree.map(lambda a, b: jnp.where(better, a, b),
                                              _path_push(s.path, x_new, r_new, evals, path_len), s.path),
            ok if defer else no,
            finishing,
        )
        if defer:
            new = new._replace(done=done & ~finishing)
            # the pass that ranks a finished run's last iterate changes nothing else
            new = jax.tree.map(lambda a, b: jnp.where(s.finishing, a, b), s._replace(done=~no, finishing=no), new)
        return new

    s = jax.lax.while_loop(lambda s: ~s.done, step, state)
    px, pf, pe, pn = s.path
    return OptResult(s.best_x, s.best, s.start, s.evals, s.it, s.converged, s.skipped, px, pf, pe, pn)
