"""Acceleration optimisation (Section 3): the subsection search and the optax
gradient variant against the refined grid, closed forms, constraints,
scale invariance, minimum time and the S-curve bound (against ruckig)."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxtraj import bounds as B
from jaxtraj import gradient as G
from jaxtraj import grid as Gd
from jaxtraj import linesearch as L
from jaxtraj import objective as O
from jaxtraj import optimize as Opt
from jaxtraj import profile as P
from jaxtraj import search as S
from jaxtraj import status

T0, D0 = 2.0, 120.0
_grid = jax.jit(Gd.optimum, static_argnames=("n", "refine", "velocity", "jerk"))


# ---------------------------------------------------------------- the search on known functions


# the minimiser and the power are arguments, not constants of the objective: one compile for every example
_unimodal_1d = jax.jit(lambda xstar, x0, p: S.minimize(lambda x: jnp.abs(x[0] - xstar) ** p, jnp.stack([x0]),
                                                       jnp.array([0.0]), jnp.array([1.0])))


@settings(max_examples=25, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(0.5, 5.0))
def test_search_converges_within_last_step_on_unimodal_1d(xstar, x0, p):
    # |x - x*|^p is unimodal on [0, 1] for any p > 0
    r = _unimodal_1d(xstar, x0, p)
    assert bool(r.converged)
    assert abs(float(r.x[0]) - xstar) <= 0.001 + 1e-12
    assert float(r.value) <= float(r.start_value)


def test_search_respects_box_and_rejects_infinite_points():
    # minimiser outside the box: ends on the bound; inf region is never entered
    f = lambda x: jnp.where(x[1] > 0.6, jnp.inf, (x[0] - 2.0) ** 2 + (x[1] - 0.9) ** 2)  # noqa: E731
    r = S.minimize(f, jnp.array([0.2, 0.1]), jnp.array([0.0, 0.0]), jnp.array([1.0, 1.0]))
    assert float(r.x[0]) == pytest.approx(1.0, abs=1e-12)
    assert 0.599 - 1e-12 <= float(r.x[1]) <= 0.6
    assert np.isfinite(float(r.value))


def test_search_path_records_accepted_points():
    f = lambda x: (x[0] - 0.3) ** 2 + (x[1] - 0.7) ** 2  # noqa: E731
    r = S.minimize(f, jnp.array([0.9, 0.1]), jnp.zeros(2), jnp.ones(2), path_len=100)
    n = int(r.path_len)
    assert 2 < n <= 100
    vals = np.asarray(r.path_value[:n])
    assert np.all(np.diff(vals) < 0)  # each accepted point improves
    assert np.asarray(r.path_evals[:n]).tolist() == sorted(np.asarray(r.path_evals[:n]).tolist())


@pytest.mark.parametrize("bad,match", [
    ((0.1, 0.0), r"steps\[1\] = 0: must be a finite step length in \(0, 1\]"),
    ((0.1, -0.01), r"steps\[1\] = -0.01"),
    ((0.01, 0.1), r"must be strictly descending"),
    ((), r"must be a non-empty list"),
    ((math.nan,), r"steps\[0\] = nan"),
    # below float64's resolution: the search had ended where it started, every start "converged"
    ((0.1, 1e-300), r"steps\[1\] = 1e-300: below float64's resolution, where a step cannot move a variable; "
                    r"must be in \[2.22e-16, 1\]"),
])
def test_bad_steps(bad, match):
    with pytest.raises(ValueError, match=match):
        S.subsection_search(bad)


def test_the_finest_step_is_the_search_dtypes_resolution():
    """A step below float32's resolution is refused for a float32 search and kept for a float64 one, where it
    still moves a variable the size of its range; eps itself is allowed."""
    S.check_steps((0.1, 1e-8))
    S.check_steps((0.1, float(np.finfo(np.float32).eps)), "float32")
    with pytest.raises(ValueError, match=r"steps\[1\] = 1e-08: below float32's resolution.* \[1.19e-07, 1\]"):
        S.check_steps((0.1, 1e-8), "float32")
    # why: a shape of 0.75 (its range [0, 1]) stepped by 1e-8 of the range moves in float64, not in float32
    assert np.float64(0.75) + 1e-8 != 0.75 and np.float32(0.75) + np.float32(1e-8) == np.float32(0.75)


def test_starts_outside_the_box_are_errors():
    f = lambda x: jnp.sum(x**2)  # noqa: E731
    with pytest.raises(ValueError, match=r"x0\[1\] = 1.5: the start must lie in the box \[0, 1\]"):
        S.minimize(f, jnp.array([0.5, 1.5]), jnp.zeros(2), jnp.ones(2))
    with pytest.raises(ValueError, match=r"x0\[0\] = nan"):
        S.minimize(f, jnp.array([jnp.nan, 0.5]), jnp.zeros(2), jnp.ones(2))
    with pytest.raises(ValueError, match=r"u0 = \[-0.1, 0.5\]: the start must lie in the unit cube"):
        G.minimize(lambda x: (jnp.sum(x**2), jnp.sum(x**2)), lambda u: u, jnp.array([-0.1, 0.5]))


def test_bad_method_options():
    with pytest.raises(ValueError, match="max_sweeps = 0"):
        S.subsection_search(max_sweeps=0)
    with pytest.raises(ValueError, match="optimizer = 'sgd'"):
        G.minimize(lambda x: (x[0], x[0]), lambda u: u, jnp.array([0.5]), optimizer="sgd")
    with pytest.raises(ValueError, match="method = 'nelder'"):
        Opt.solve("nelder", O.SYMMETRIC, O.make_problem(T0, D0), jnp.array([0.5, 0.5]))


def test_gradient_skips_nonfinite_steps_and_returns_finite_best():
    # the loss is NaN beyond x = 0.7 on the way to its minimiser at 0.9
    def loss(x):
        v = jnp.where(x[0] > 0.7, jnp.nan, (x[0] - 0.9) ** 2)
        return v, jnp.where(jnp.isfinite(v), v, jnp.inf)

    r = G.minimize(loss, lambda u: u, jnp.array([0.2]), optimizer="adam", max_iter=300, log_scale=False)
    assert int(r.skipped) > 0
    assert np.isfinite(float(r.value)) and float(r.x[0]) <= 0.7
    assert float(r.value) <= float(r.start_value)


def test_the_peak_velocitys_gradient_is_the_same_inside_a_vmapped_while_loop():
    """The gradient of the exact peak velocity, taken inside a ``while_loop`` (as every descent
    does) under ``vmap`` over problems, equals the same gradient taken alone, and central
    differences on three rows. With the peaks taken by a chain of ``jnp.maximum``, XLA's CPU
    backend (jaxlib 0.8.3 to 0.10.2, AVX2 and up; right at AVX, SSE4.2 and optimisation level
    0) got 102 of 400 random capped moves wrong in the loop (62 of the 203 here), the second row below
    ``[-27.05, 0]`` for ``[9.949, -21.424]``; :func:`jaxtraj.profile._largest` takes the peak
    by a chain of selects instead (results/bench/README.md, "A miscompiled gradient")."""
    prob = O.make_problem(T0, D0, vmax=80.0, jmax=3000.0, min_cruise=0.5)
    rng = np.random.default_rng(1)
    n = 200
    dur, dist = rng.uniform(0.3, 8.0, n), rng.uniform(5.0, 1000.0, n)
    probs = O.Problem(*(jnp.asarray(np.concatenate([np.full(3, float(a)), b])) for a, b in zip(prob, (
        dur, dist, dist / dur * rng.uniform(1.05, 2.0, n), np.full(n, np.inf), np.zeros(n)))))
    fixed = np.array([[2.38221324, 1.83387203], [2.48683265, 1.23550854], [2.78683265, 1.53550854]])
    z = jnp.asarray(np.concatenate([fixed, rng.normal(size=(n, 2))]))

    def f(p, z):
        return P.peaks(O.SYMMETRIC.profile(O.SYMMETRIC.from_unit(G._unit(z), p), p)).velocity

    def in_loop(p, z0):
        def body(c):
            i, z, g0 = c
            g = jax.grad(lambda zz: f(p, zz))(z)
            return i + 1, z - 1e-12 * g, jnp.where(i == 0, g, g0)

        return jax.lax.while_loop(lambda c: c[0] < 3, body, (0, z0, jnp.zeros(2)))[2]

    looped = np.asarray(jax.jit(jax.vmap(in_loop))(probs, z))
    alone = np.asarray(jax.jit(jax.vmap(lambda p, zz: jax.grad(lambda q: f(p, q))(zz)))(probs, z))
    assert np.isfinite(alone).all()
    np.testing.assert_allclose(looped, alone, rtol=1e-7, atol=1e-9)
    eps = 1e-6
    for i, zi in enumerate(fixed):
        fd = [(float(f(prob, jnp.asarray(zi + eps * e))) - float(f(prob, jnp.asarray(zi - eps * e)))) / (2 * eps)
              for e in np.eye(2)]
        np.testing.assert_allclose(looped[i], fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_gradient_keeps_the_best_of_every_iterate_as_a_python_loop_does(optimizer):
    """The best point and merit are those of a plain Python loop of the same optax steps over
    every iterate, the start and the last included; ``evaluations`` counts the start and one
    value-and-gradient per Adam step or per L-BFGS line-search step (none beyond them)."""
    import optax

    target = jnp.array([0.8, 0.3])

    def loss(x):
        v = jnp.sum((x - target) ** 2 * jnp.array([1.0, 30.0])) + 0.1 * jnp.sin(7 * x[0])
        return v, v + 0.01 * x[1]  # a merit that is not the descended value

    to_x = lambda u: u  # noqa: E731
    u0 = jnp.array([0.15, 0.9])
    n = 12
    r = G.minimize(loss, to_x, u0, optimizer=optimizer, max_iter=n, tol=0.0, log_scale=False, learning_rate=0.05)
    assert int(r.iterations) == n and not bool(r.converged)

    # the reference: the same steps, one at a time in Python, every iterate ranked
    z = G._from_unit_inv(u0)
    opt = optax.adam(optax.exponential_decay(0.05, 1, 0.99)) if optimizer == "adam" else optax.lbfgs()
    state = opt.init(z)
    z_loss = lambda zz: loss(to_x(G._unit(zz)))  # noqa: E731
    vg = jax.value_and_grad(z_loss, has_aux=True)
    # L-BFGS as optax's docs write its loop: the value and gradient read from
    # the line search's state (optax.value_and_grad_from_state), evaluated
    # only at the start
    value_fn = lambda zz: z_loss(zz)[0]  # noqa: E731
    from_state = optax.value_and_grad_from_state(value_fn)
    ranks, xs, evals = [], [], 1
    for _ in range(n):
        ranks.append(float(z_loss(z)[1]))
        xs.append(np.asarray(to_x(G._unit(z))))
        if optimizer == "adam":
            g = vg(z)[1]
            upd, state = opt.update(g, state, z)
            evals += 1
        else:
            v, g = from_state(z, state=state)
            upd, state = opt.update(g, state, z, value=v, grad=g, value_fn=value_fn)
            evals += int(optax.tree_utils.tree_get(state, "num_linesearch_steps"))
        z = z + upd
    ranks.append(float(z_loss(z)[1]))
    xs.append(np.asarray(to_x(G._unit(z))))
    best = int(np.argmin(ranks))
    # the start and one value-and-gradient per Adam step, or per line-search step of L-BFGS
    assert int(r.evaluations) == evals
    assert float(r.start_value) == pytest.approx(ranks[0], rel=1e-12)
    assert float(r.value) == pytest.approx(ranks[best], rel=1e-12)
    np.testing.assert_allclose(np.asarray(r.x), xs[best], rtol=1e-10, atol=1e-12)


def test_float32_lbfgs_evaluates_at_its_own_point():
    """In float32 (x64 on) optax's line search evaluates at a float64 point, not at the float32 one the
    step moves to, so minimize evaluates the value and gradient there itself: the same iterates as a
    Python loop that does, one evaluation per step beyond the line search's."""
    import optax

    target = jnp.array([0.8, 0.3], jnp.float32)

    def loss(x):
        v = jnp.sum((x - target) ** 2 * jnp.array([1.0, 30.0], jnp.float32)) + 0.1 * jnp.sin(7 * x[0])
        return v, v

    u0, n = jnp.array([0.15, 0.9], jnp.float32), 12
    r = G.minimize(loss, lambda u: u, u0, optimizer="lbfgs", max_iter=n, tol=0.0, log_scale=False)
    assert r.x.dtype == jnp.float32
    z_loss = lambda zz: loss(G._unit(zz))  # noqa: E731
    vg = jax.value_and_grad(z_loss, has_aux=True)
    opt = optax.lbfgs()
    z = G._from_unit_inv(u0)
    state, ranks, evals = opt.init(z), [], 1
    for _ in range(n):
        ranks.append(float(z_loss(z)[1]))
        (v, _), g = vg(z)
        upd, state = opt.update(g, state, z, value=v, grad=g, value_fn=lambda zz: z_loss(zz)[0])
        evals += 1 + int(optax.tree_utils.tree_get(state, "num_linesearch_steps"))
        z = z + upd
        assert z.dtype == jnp.float32
    ranks.append(float(z_loss(z)[1]))
    # the compiled loop rounds float32 otherwise than this eager one, so the line searches may take
    # a step more or less (25 against 27 here); but every step evaluates at its own point once and
    # its line search at least once (reading optax's state would give about 1 + n)
    assert 1 + 2 * n <= int(r.evaluations) <= evals + n
    assert float(r.value) == pytest.approx(min(ranks), rel=1e-6)



# ---------------------------------------------------------------- the line search, one evaluation per step


def _rosenbrock(x):
    return jnp.sum(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2) + jnp.sin(3 * x[0])


def _barrier(x):
    # a weak barrier against a pull to x0 = 2: the minimiser lies just inside the log's domain (|x| < 1), and
    # trial steps past the edge give NaN values
    return -0.01 * jnp.log(1 - x @ x) + (x[0] - 2) ** 2 + 3 * x[1] ** 2


def _kinked(x):
    # the exact peak acceleration of the knots form: a max over segments, with a kink where the
    # acceleration's and the deceleration's peaks tie
    prob = O.make_problem(T0, D0)
    return O.penalised(O.KNOTS, O.KNOTS.from_unit(G._unit(x), prob), prob)[0]


def _lbfgs_run(linesearch, f, x0, n=30):
    """n L-BFGS steps of optax's loop on f from x0: the iterates and each step's line-search count."""
    import optax

    opt = optax.lbfgs() if linesearch is None else optax.lbfgs(linesearch=linesearch)
    vg = jax.value_and_grad(f)

    def step(carry, _):
        x, state = carry
        v, g = vg(x)
        upd, state = opt.update(g, state, x, value=v, grad=g, value_fn=f)
        x = x + upd
        return (x, state), (x, optax.tree_utils.tree_get(state, "num_linesearch_steps"))

    return jax.lax.scan(step, (x0, opt.init(x0)), None, n)[1]


@pytest.mark.parametrize("f, x0, rtol", [(_rosenbrock, [-1.2, 1.0, 0.3, -0.5], 0.0),
                                         (_rosenbrock, [2.0, -1.0, 1.5, 0.1], 0.0),
                                         (_barrier, [0.1, 0.5], 0.0), (_kinked, [0.4, 1.1, 2.0, 1.9], 1e-7)])
def test_the_line_search_that_evaluates_once_makes_optaxs_decisions(f, x0, rtol):
    """jaxtraj.linesearch.zoom makes the decisions of optax's zoom line search: on one start (no vmap, where
    optax's cond runs one branch) 30 L-BFGS steps take the same line-search counts, and the same iterates
    to the bit where the objective is smooth. The cases widen and zoom (Rosenbrock), try steps past a NaN
    edge (the barrier: 8 of its trials in 30 steps) and descend onto a kink (the knots form's exact peak
    acceleration, where line searches take up to 16 trials). On the kink the programs round one iterate
    otherwise by one ulp (step 9, 1.4e-16 relative), which the descent's conditioning grows to 5.4e-9 by
    step 30."""
    x0 = jnp.asarray(x0, jnp.float64)
    own_x, own_n = jax.jit(lambda x: _lbfgs_run(None, f, x))(x0)
    x, n = jax.jit(lambda x: _lbfgs_run(L.zoom(), f, x))(x0)
    assert int(own_n.sum()) > 30  # each case searches (more than one trial per step on the whole)
    np.testing.assert_array_equal(np.asarray(n), np.asarray(own_n))
    np.testing.assert_allclose(np.asarray(x), np.asarray(own_x), rtol=rtol, atol=0)



@pytest.mark.parametrize("f", [_rosenbrock, _barrier, _kinked], ids=["rosenbrock", "barrier", "kinked"])
def test_the_line_search_keeps_the_merit_of_the_point_it_accepts(f):
    """zoom(merit=True) evaluates value_fn's (value, merit) once per trial and keeps the merit of the point it
    accepts: after every L-BFGS step, vmapped over 8 starts, the state's value and merit are those of the new
    iterate evaluated afresh (to 1e-12: the trial point may round one ulp otherwise). Searches also end on
    their fallbacks (more of them with at most 2 trials per step): a merit always taken from the last trial
    fails the barrier's and the kink's cases, one that never takes the safe point's the kink's."""
    import optax

    m = lambda x: f(x) + 0.01 * jnp.sum(jnp.abs(x))  # noqa: E731  (a merit that is not the value)
    value_fn = lambda x: (f(x), m(x))  # noqa: E731
    x0 = jax.random.uniform(jax.random.key(3), (8, 2 if f is _barrier else 4), minval=-0.6, maxval=0.6)
    if f is _kinked:
        x0 = x0 + jnp.array([0.4, 1.1, 2.0, 1.9])
    for steps in (20, 2):
        opt = optax.lbfgs(linesearch=L.zoom(max_linesearch_steps=steps, merit=True))

        def run(x):
            state = optax.tree_utils.tree_set(opt.init(x), value=f(x), grad=jax.grad(f)(x), merit=m(x))

            def step(carry, _):
                x, state = carry
                v, g = optax.tree_utils.tree_get(state, "value"), optax.tree_utils.tree_get(state, "grad")
                upd, state = opt.update(g, state, x, value=v, grad=g, value_fn=value_fn)
                x = x + upd
                return (x, state), (x, optax.tree_utils.tree_get(state, "value"),
                                    optax.tree_utils.tree_get(state, "merit"))

            return jax.lax.scan(step, (x, state), None, 15)[1]

        xs, vs, ms = jax.jit(jax.vmap(run))(x0)
        fresh_v, fresh_m = jax.vmap(jax.vmap(f))(xs), jax.vmap(jax.vmap(m))(xs)
        np.testing.assert_allclose(np.asarray(vs), np.asarray(fresh_v), rtol=1e-12, atol=0)
        np.testing.assert_allclose(np.asarray(ms), np.asarray(fresh_m), rtol=1e-12, atol=0)


def _adam_by_hand(loss, u0, max_iter, tol, lr=0.3, decay=0.99):
    """gradient.minimize's Adam as a plain loop, each new iterate ranked by a forward pass of its own: the best
    point, its merit, the iterations and every improving iterate's merit, in order."""
    import optax

    def z_loss(z):
        v, r = loss(G._unit(z))  # to_x is the identity here
        return jnp.log(jnp.maximum(v, jnp.finfo(v.dtype).tiny)), r

    z = G._from_unit_inv(jnp.asarray(u0))
    opt = optax.adam(optax.exponential_decay(lr, 1, decay))
    state = opt.init(z)
    best_x, best = G._unit(z), z_loss(z)[1]
    improving = [float(best)]
    for it in range(1, max_iter + 1):
        upd, state = opt.update(jax.grad(lambda z: z_loss(z)[0])(z), state, z)
        z_new = z + upd
        r = z_loss(z_new)[1]
        if r < best:
            best_x, best = G._unit(z_new), r
            improving.append(float(r))
        if float(jnp.max(jnp.abs(z_new - z))) < tol:
            break
        z = z_new
    return np.asarray(best_x), float(best), it, improving


@pytest.mark.parametrize("max_iter, tol", [(1, 1e-9), (6, 1e-9), (400, 1e-4)], ids=["one-step", "capped", "converged"])
def test_adam_ranks_each_iterate_from_the_next_steps_pass_its_last_included(max_iter, tol):
    """Adam ranks an iterate from the merit that the next step's value-and-gradient computes at it, and a run's
    last iterate by one pass more of the loop. On a bowl every step improves, so the best point of a run cut
    off by its cap is its last iterate (a run without that pass returns the one before it, or the start); the
    best point, its merit, the iterations, the evaluations and the path agree with a plain loop that ranks each
    iterate with a forward pass of its own (to 1e-12: the fused pass may round an ulp otherwise)."""
    c = jnp.array([0.71, 0.23, 0.52])

    def loss(x):
        v = 1.0 + jnp.sum((x - c) ** 2 * jnp.array([1.0, 2.0, 3.0]))
        return v, v * (1 + 0.1 * x[0])  # a merit that is not the value

    u0 = jnp.array([0.05, 0.95, 0.1])
    want_x, want, iters, improving = _adam_by_hand(loss, u0, max_iter, tol)
    assert len(improving) > 1 and improving[-1] < improving[0]
    if max_iter < 400:
        assert iters == max_iter and len(improving) == max_iter + 1  # every iterate the best so far
    else:
        assert iters < max_iter  # stopped by its rule
    run = jax.jit(jax.vmap(lambda u: G.minimize(loss, lambda u: u, u, "adam", max_iter, tol=tol, path_len=512)))
    r = run(jnp.stack([u0, u0]))
    for k in range(2):
        assert int(r.iterations[k]) == iters and int(r.evaluations[k]) == iters + 1
        assert bool(r.converged[k]) == (max_iter == 400)
        np.testing.assert_allclose(np.asarray(r.x[k]), want_x, rtol=1e-12, atol=0)
        np.testing.assert_allclose(float(r.value[k]), want, rtol=1e-12, atol=0)
        n = int(r.path_len[k])
        np.testing.assert_allclose(np.asarray(r.path_value[k, :n]), improving[:n], rtol=1e-12, atol=0)
        assert n == min(len(improving), 512)
        # each path row's evaluation count is the one its iterate came with
        if max_iter < 400:
            np.testing.assert_array_equal(np.asarray(r.path_evals[k, :n]), np.arange(1, n + 1))


def test_under_vmap_the_line_search_holds_the_objective_once_where_optaxs_holds_it_twice():
    """optax's zoom line search evaluates in both branches of a cond, which vmap turns into a select that runs
    both: its vmapped program traces the objective twice per line-search step. jaxtraj's traces it once (the
    stand-in that finds the trial step is not the objective)."""
    import optax

    for ls, want in ((None, 2), (L.zoom(), 1)):
        traced = []

        def f(x):
            traced.append(1)
            return _rosenbrock(x)

        opt = optax.lbfgs() if ls is None else optax.lbfgs(linesearch=ls)

        def one(x):
            v, g = jax.value_and_grad(_rosenbrock)(x)
            return opt.update(g, opt.init(x), x, value=v, grad=g, value_fn=f)[0]

        jax.make_jaxpr(jax.vmap(one))(jnp.ones((8, 4)))
        assert len(traced) == want, ls


# ---------------------------------------------------------------- the grid reference


def test_grid_optimum_of_the_paper_case_closed_form():
    g = _grid(O.make_problem(T0, D0))
    # observed: the optimum is split 0.5, shape 6/11, peak 144/25 * y3 / x3^2
    # (at shape 6/11 the ramp's acceleration is y3 (8s - 13s^2 + 5s^3) 4/x3^2, peaking at s = 0.4)
    assert float(g.value) == pytest.approx(144 / 25 * D0 / T0**2, rel=1e-9)
    assert float(g.x[0]) == pytest.approx(0.5, abs=1e-12)
    assert float(g.x[1]) == pytest.approx(6 / 11, abs=1e-6)
    a = float(P.peak_acceleration(P.three_stage_split(T0, D0, 0.5, 6 / 11)))
    assert a == pytest.approx(172.8, rel=1e-12)


def test_grid_refinement_matches_a_dense_unrefined_grid():
    prob = O.make_problem(T0, D0, vmax=80.0)
    fine = jax.jit(Gd.landscape, static_argnums=(1, 2))(prob, 1201, True)
    dense_min = float(np.min(np.asarray(fine[2])))
    g = _grid(prob, velocity=True)
    # the refined grid is at least as good as a 1201^2 grid, and not far below it
    assert float(g.value) <= dense_min * (1 + 1e-12)
    assert float(g.value) >= dense_min * (1 - 1e-3)


@jax.jit
def _peaks_and_jacobian(x, prob):
    def peaks(x):
        pk = P.peaks(O.SYMMETRIC.profile(x, prob))
        return jnp.stack([pk.acceleration, pk.velocity, pk.jerk])

    return peaks(x), jax.jacfwd(peaks)(x)


def _slsqp_optimum(prob, cap: int, starts):
    """SciPy's SLSQP on the symmetric form: least peak acceleration with peak
    velocity (``cap`` 1) or jerk (2) at most the problem's cap, JAX's exact
    derivatives, the best feasible end of ``starts``: ``(value, x)``."""
    from scipy import optimize as so

    limit = float(prob.vmax if cap == 1 else prob.jmax)
    lo, hi = (np.asarray(b, float) for b in O.SYMMETRIC.box(prob))

    def ev(x):
        return tuple(np.asarray(a) for a in _peaks_and_jacobian(jnp.asarray(x), prob))

    best = (math.inf, None)
    for x0 in starts:
        r = so.minimize(lambda x: ev(x)[0][0], x0, jac=lambda x: ev(x)[1][0], method="SLSQP", bounds=list(zip(lo, hi)),
                        constraints=[{"type": "ineq", "fun": lambda x: 1.0 - ev(x)[0][cap] / limit,
                                      "jac": lambda x: -ev(x)[1][cap] / limit}],
                        options={"ftol": 1e-15, "maxiter": 200})
        pk = ev(r.x)[0]
        if pk[cap] <= limit * (1 + 1e-10) and pk[0] < best[0]:
            best = (float(pk[0]), r.x)
    return best


@pytest.mark.parametrize("cap, limit", [("vmax", 86.75), ("vmax", 70.0), ("jmax", 900.0), ("jmax", 780.0)])
def test_a_capped_grid_optimum_is_the_best_point_on_the_caps_boundary(cap, limit):
    """Under an active cap the 2-D zoom had followed the grid point nearest the
    boundary: with vmax = 86.75 on the paper's move it gave 200.00201 at split
    0.3674, 1.3e-5 above the boundary's optimum, 199.99939 at split 0.3649
    (1.7e-5 at vmax = 70). The grid now searches along the boundary and agrees
    with SciPy's SLSQP to 1e-9 (measured: 2e-10 at most). Along the boundary
    the merit is flat to first order, so the split agrees less closely: 2e-5
    (measured: 2e-6)."""
    prob = O.make_problem(T0, D0, **{cap: limit})
    velocity = cap == "vmax"
    un = _grid(O.make_problem(T0, D0))
    pk = P.peaks(O.SYMMETRIC.profile(un.x, prob))
    assert float(pk.velocity if velocity else pk.jerk) > limit  # the cap is active: the uncapped optimum breaks it
    g = _grid(prob, velocity=velocity, jerk=not velocity)
    ref, x_ref = _slsqp_optimum(prob, 1 if velocity else 2, [(0.3, 0.5), (0.45, 0.6), (0.2, 0.7)])
    assert float(g.value) == pytest.approx(ref, rel=1e-9)
    assert abs(float(g.x[0]) - x_ref[0]) <= 2e-5 and abs(float(g.x[1]) - x_ref[1]) <= 2e-5, (np.asarray(g.x), x_ref)
    # the value is the returned point's own, within the cap
    at = P.peaks(O.SYMMETRIC.profile(g.x, prob))
    assert float(O.merit(O.SYMMETRIC, g.x, prob, velocity, not velocity)) == pytest.approx(float(g.value), rel=1e-13)
    assert float(at.velocity if velocity else at.jerk) <= limit


@pytest.mark.parametrize("limit", [60.6, 60.7])
def test_a_barely_feasible_velocity_cap_is_searched_over_every_shape(limit):
    """A cap just above the least peak velocity the family can reach (60.479 mm/s on the paper's move)
    leaves a thin feasible sliver at splits near 0.012, and the best shape (0.5775) lay beyond the boundary
    search's window of 4 coarse cells around the 2-D zoom's point: the grid gave 4373.45 mm/s^2 at vmax =
    60.6, 0.51 % above SciPy's SLSQP (0.76 % at 60.7; a review found it). Searched again over every shape
    at those splits, it agrees with SLSQP to 1e-7. Here the value moves about 94 times faster than the cap
    (4373 -> 3742 mm/s^2 from 60.6 to 60.7), so SLSQP's feasibility tolerance, 1e-10 of the cap, is about
    1e-8 of the value: SLSQP's point lies that much below the grid's (measured: 5.3e-9 at 60.6)."""
    prob = O.make_problem(T0, D0, vmax=limit)
    g = _grid(prob, velocity=True)
    ref, x_ref = _slsqp_optimum(prob, 1, [(0.011, 0.55), (0.0125, 0.6), (0.014, 0.5), (0.3, 0.5)])
    assert float(g.value) == pytest.approx(ref, rel=1e-7)
    assert abs(float(g.x[0]) - x_ref[0]) <= 2e-5 and abs(float(g.x[1]) - x_ref[1]) <= 2e-5, (np.asarray(g.x), x_ref)
    assert float(P.peaks(O.SYMMETRIC.profile(g.x, prob)).velocity) <= limit


def test_knots_form_never_beats_the_symmetric_grid():
    prob = O.make_problem(T0, D0)
    g = float(_grid(prob).value)
    keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.PRNGKey(3), k))(jnp.arange(64))

    def one(k):
        u0, _ = Opt.start_point(k, O.KNOTS, prob)
        return Opt.solve("lbfgs", O.KNOTS, prob, u0).value

    vals = np.asarray(jax.jit(jax.vmap(one))(keys))
    assert np.all(vals >= g * (1 - 1e-9))


# ---------------------------------------------------------------- methods reach the grid optimum


def _instances(n, seed=0):
    rng = np.random.default_rng(seed)
    T = 10 ** rng.uniform(-1, 1, n)
    D = 10 ** rng.uniform(0, 3, n) * rng.choice([-1, 1], n)
    vmax = np.where(rng.uniform(size=n) < 0.5, np.inf, rng.uniform(1.1, 1.6, n) * np.abs(D) / T)
    return T, D, vmax


#: rows of every batch the methods' tests solve: one shape, so that the tests of a method share one compile
ROWS = 200


@functools.lru_cache(maxsize=None)
def _solver(method):
    """Each row a problem and a start key, in one flat vmap (a nested vmap traces
    the solver's nested while loops twice over). The velocity and jerk flags are
    on for every row: an ``inf`` cap is never broken, so an uncapped row solves
    the same problem. One jitted function per method, called with ROWS rows by
    every test below: one compile per method for all of them."""
    def one(T, D, vmax, jmax, min_cruise, key):
        prob = O.Problem(T, D, vmax, jmax, min_cruise)
        u0, _ = Opt.start_point(key, O.SYMMETRIC, prob)
        r = Opt.solve(method, O.SYMMETRIC, prob, u0, velocity=True, jerk=True)
        return r.value, r.start_value, Opt.describe(O.SYMMETRIC, r.x, prob), (r.iterations, r.converged, r.skipped)

    return jax.jit(jax.vmap(one))


def _solve_rows(method, T, D, vmax=np.inf, jmax=np.inf, min_cruise=0.0, seed=0, k=np.arange(ROWS)):
    """``(value, start value, describe, (iterations, converged, skipped))`` of one start per row (row i starts
    from key ``k[i]`` of ``seed``)."""
    T, D, vmax, jmax, min_cruise = (jnp.broadcast_to(jnp.asarray(a, jnp.float64), (ROWS,))
                                    for a in (T, D, vmax, jmax, min_cruise))
    keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.PRNGKey(seed), k))(jnp.asarray(k))
    return jax.device_get(_solver(method)(T, D, vmax, jmax, min_cruise, keys))


def _best_of(method, T, D, vmax, starts):
    """Every start of every instance, ``starts`` per instance (``len(T) * starts == ROWS``)."""
    assert len(T) * starts == ROWS
    rows = np.repeat(np.arange(len(T)), starts)
    val, start, d, _ = _solve_rows(method, T[rows], D[rows], vmax[rows], k=np.tile(np.arange(starts), len(T)))
    return [np.asarray(a).reshape(len(T), starts) for a in (val, start, d["status"], d["peak_velocity"])]


@pytest.mark.slow
@pytest.mark.parametrize("method", Opt.METHODS)
def test_methods_reach_grid_optimum_paper_case_and_random_instances(method):
    T, D, vmax = _instances(24)
    T, D, vmax = np.r_[T0, T], np.r_[D0, D], np.r_[np.inf, vmax]  # the paper's case first
    val, start, st_, vpk = _best_of(method, T, D, vmax, 8)
    for i, (t, d, v) in enumerate(zip(T, D, vmax)):
        capped = bool(np.isfinite(v))
        g = float(_grid(O.make_problem(t, d, vmax=v if capped else None), velocity=capped).value)
        ok = st_[i] == status.OK
        assert ok.any()
        best = val[i][ok].min()
        assert best <= g * (1 + 1e-3), (method, t, d, v, best, g)
        # never worse than the start; caps hold exactly where flagged ok
        assert np.all(val[i] <= start[i])
        if capped:
            assert np.all(vpk[i][ok] <= v * (1 + 1e-12))
    assert (~np.isfinite(vmax)).sum() >= 10 and np.isfinite(vmax).sum() >= 10


def test_endings_tell_a_stop_on_non_finite_steps_from_the_cap():
    """A gradient run that is not converged and stopped short of its cap stopped on
    non-finite steps (``max_skipped`` in a row); the search has no such stop."""
    cap = Opt.Options().iteration_cap("adam")
    assert Opt.endings("adam", [3, cap, 10, cap], [False, False, True, True]) == {"converged": 2, "capped": 1,
                                                                                  "nonfinite": 1}
    assert Opt.Options(max_sweeps=7).iteration_cap("search") == 7
    with pytest.raises(ValueError, match="method = 'newton': must be one of search, adam, lbfgs"):
        Opt.Options().iteration_cap("newton")


def test_optimal_shape_is_scale_invariant():
    ref = _grid(O.make_problem(T0, D0))
    for T, D in ((0.01, 3.0), (50.0, 1e5), (1.0, -7.0)):
        g = _grid(O.make_problem(T, D))
        np.testing.assert_allclose(np.asarray(g.x), np.asarray(ref.x), atol=1e-9)
        assert float(g.value) * T**2 / abs(D) == pytest.approx(float(ref.value) * T0**2 / D0, rel=1e-9)
    # the search from the same unit-cube start ends at the same shape at any
    # scale (paths may part where rounding breaks a tie between equal values)
    u0 = jnp.array([0.3, 0.8])
    a = Opt.solve("search", O.SYMMETRIC, O.make_problem(T0, D0), u0)
    b = Opt.solve("search", O.SYMMETRIC, O.make_problem(0.3, 4.5), u0)
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), atol=2e-3)
    assert float(a.value) * T0**2 / D0 == pytest.approx(float(b.value) * 0.3**2 / 4.5, rel=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("method", Opt.METHODS)
def test_constraints_hold_at_the_returned_optimum(method):
    prob = O.make_problem(T0, D0, vmax=80.0, jmax=3000.0, min_cruise=0.5)
    val, _, d, (iters, conv, skipped) = _solve_rows(method, *prob, seed=1)
    ok = d["status"] == status.OK
    assert ok.mean() >= 0.75
    # every start ended by its rule or at its cap (none skipped a step here), and the count says which;
    # Adam's gradient does not vanish on the caps' penalty kink, so its decaying steps reach the cap
    ended = Opt.endings(method, iters, conv)
    cap = Opt.Options().iteration_cap(method)
    assert np.all(skipped == 0) and np.all(conv | (iters == cap)) and np.all(iters <= cap)
    assert ended == {"converged": int(conv.sum()), "capped": int((~conv).sum()), "nonfinite": 0}, ended
    if method == "adam":
        assert ended["capped"] > 0
    assert np.all(d["peak_velocity"][ok] <= 80.0 * (1 + 1e-12))
    assert np.all(d["peak_jerk"][ok] <= 3000.0 * (1 + 1e-12))
    assert np.all(d["t2"][ok] - d["t1"][ok] >= 0.5 - 1e-12)
    g = float(_grid(prob, velocity=True, jerk=True).value)
    assert val[ok].min() <= g * (1 + 1e-3)


_CAPPED = O.make_problem(T0, D0, vmax=80.0)  # the uncapped optimum peaks at 110 mm/s
_FEASIBLE_U0 = jnp.array([0.418, 0.216])  # a start inside the cap (peak velocity below 80 mm/s)


def _check_capped_optimum(x, prob=_CAPPED):
    pk = P.peaks(O.SYMMETRIC.profile(x, prob))
    assert float(pk.velocity) <= 80.0 * (1 + 1e-9)
    # the cap binds: the capped optimum lies above the uncapped one (172.8 mm/s^2)
    assert float(pk.acceleration) > float(_grid(O.make_problem(T0, D0)).value) * (1 + 1e-3)
    assert int(Opt.describe(O.SYMMETRIC, x, prob)["status"]) == status.OK


@pytest.mark.parametrize("method", ["search", "lbfgs"])
def test_solve_derives_the_cap_flags_from_a_concrete_problem(method):
    # regression: velocity/jerk defaulted to False and silently dropped vmax
    r = Opt.solve(method, O.SYMMETRIC, _CAPPED, _FEASIBLE_U0, Opt.Options(max_sweeps=50, lbfgs_iters=30))
    _check_capped_optimum(r.x)


def test_in_float32_the_merit_resolves_a_small_violation_and_the_search_leaves_an_infeasible_start():
    """The merit put an infeasible point at the barrier plus its violation: beside a 1e6 offset float32
    resolved a violation only to about 0.07, and the search stopped at 36 of 200 infeasible starts under a
    velocity cap, reporting the start (merit 3.0e7; an API review). The barrier times (1 + violation)
    resolves it to float32's eps, and every start ends feasible, as in float64."""
    prob = O.make_problem(T0, D0, vmax=80.0, dtype=jnp.float32)
    x = jnp.array([0.3, 0.9], jnp.float32)
    base = float(O.merit(O.SYMMETRIC, x, prob, velocity=True))
    cap = O.make_problem(T0, D0, vmax=80.0 * (1 + 1e-5), dtype=jnp.float32)  # a violation smaller by about 1e-5
    assert base > 1e6 * D0 / T0**2 and float(O.merit(O.SYMMETRIC, x, cap, velocity=True)) < base
    u0 = jax.random.uniform(jax.random.key(0), (64, 2), jnp.float32)
    r = jax.jit(jax.vmap(lambda u: Opt.solve("search", O.SYMMETRIC, prob, u, Opt.Options(max_sweeps=50))))(u0)
    ok = jax.vmap(lambda x: Opt.describe(O.SYMMETRIC, x, prob)["status"])(r.x)
    assert r.value.dtype == jnp.float32 and (np.asarray(ok) == status.OK).all(), np.asarray(r.value)


@pytest.mark.parametrize("method", ["adam", "lbfgs"])  # the search steps in x, where an edge has no trap
def test_a_start_on_the_unit_cubes_edge_moves_off_it(method):
    """u = (1 - cos z) / 2 has no slope at u = 0 or 1: a gradient start with a coordinate exactly there had
    never moved it (4545 against the optimum's 172.8 from u0 = [0, 0.5], reported converged; an API review).
    Such a coordinate starts sqrt(eps) inside the cube, and every edge start reaches the grid's optimum."""
    prob = O.make_problem(T0, D0)
    u0 = jnp.array([[0.0, 0.5], [0.5, 0.0], [1.0, 1.0], [0.0, 1.0]])
    r = jax.jit(jax.vmap(lambda u: Opt.solve(method, O.SYMMETRIC, prob, u, Opt.Options(max_sweeps=60))))(u0)
    g = float(_grid(prob).value)
    np.testing.assert_array_less(np.asarray(r.value), g * (1 + 1e-3))  # every start within 0.1 % of the grid


def test_solve_refuses_a_start_that_is_not_one_point_of_the_form():
    # a 2-vector start of the 4-knot form had run, its missing coordinates read by JAX's clamped indexing
    prob = O.make_problem(T0, D0)
    with pytest.raises(ValueError, match=r"u0 of shape \(2,\): the knots form's start is one point of 4 "
                                         r"coordinates in the unit cube \("):
        Opt.solve("search", O.KNOTS, prob, jnp.array([0.5, 0.5]))
    with pytest.raises(ValueError, match=r"u0 of shape \(3, 2\): .*vmap solve over a batch"):
        Opt.solve("lbfgs", O.SYMMETRIC, prob, jnp.full((3, 2), 0.5))


def test_solve_honours_the_cap_of_a_traced_problem():
    # inside jit the caps are unknown on the host: both peaks are computed
    f = jax.jit(lambda prob, u0: Opt.solve("search", O.SYMMETRIC, prob, u0, Opt.Options(max_sweeps=50)).x)
    _check_capped_optimum(f(_CAPPED, _FEASIBLE_U0))


def test_solve_refuses_a_false_flag_that_drops_a_cap():
    u0 = jnp.array([0.5, 0.5])
    with pytest.raises(ValueError, match=r"vmax = 80: the problem caps the peak velocity; velocity=False would "
                                         r"ignore it \(pass velocity=True or leave it None\)"):
        Opt.solve("search", O.SYMMETRIC, _CAPPED, u0, velocity=False)
    with pytest.raises(ValueError, match=r"jmax = 3000: the problem caps the peak jerk; jerk=False"):
        Opt.solve("lbfgs", O.SYMMETRIC, O.make_problem(T0, D0, jmax=3000.0), u0, velocity=True, jerk=False)
    # a batch with one capped row is capped
    two = lambda v: jnp.full(2, v)  # noqa: E731
    batch = O.Problem(two(T0), two(D0), jnp.array([jnp.inf, 90.0]), two(jnp.inf), two(0.0))
    with pytest.raises(ValueError, match=r"vmax = 90: "):
        Opt.solve("search", O.SYMMETRIC, batch, u0, velocity=False)
    # False is fine where the cap is inf (the flag check passes; the method name then fails)
    with pytest.raises(ValueError, match="method = 'nelder'"):
        Opt.solve("nelder", O.SYMMETRIC, O.make_problem(T0, D0), u0, velocity=False, jerk=False)


def test_infeasible_caps_are_errors_naming_the_smallest_value():
    with pytest.raises(ValueError, match=r"vmax = 55: the velocity cap cannot be met.*smallest feasible value .*60\.4"):
        Gd.check_feasible(O.make_problem(T0, D0, vmax=55.0))
    with pytest.raises(ValueError, match=r"jmax = 100: the jerk cap cannot be met.*smallest feasible value is 720"):
        Gd.check_feasible(O.make_problem(T0, D0, jmax=100.0))
    with pytest.raises(ValueError, match="each cap can be met alone but not both at once"):
        Gd.check_feasible(O.make_problem(T0, D0, vmax=61.0, jmax=800.0))
    assert Gd.check_feasible(O.make_problem(T0, D0, vmax=80.0))[0] == pytest.approx(60.4, abs=0.1)  # feasible
    # at the infimum itself the cap is feasible in principle, one profile in practice: no start meets it, and
    # the answer says why (it had read "status infeasible" a line after naming 720 as feasible)
    from jaxtraj import answers

    out = answers.optimize(T0, D0, jmax=720.0, starts=4)
    assert out["status"] == "infeasible" and len(out["warnings"]) == 1, out
    assert "no start meets the caps" in out["warnings"][0] and "(the least any profile reaches: 720)" in \
        out["warnings"][0], out["warnings"]
    for kw, match in ((dict(vmax=0.0), "vmax = 0"), (dict(jmax=-1.0), "jmax = -1"),
                      (dict(min_cruise=2.5), r"min_cruise = 2.5: must be a finite number in \[0, 1.96\]")):
        with pytest.raises(ValueError, match=match):
            O.make_problem(T0, D0, **kw)


def test_a_minimum_cruise_is_checked_row_by_row_and_under_vmap():
    # make_problem had called float(duration): a batch of durations, or make_problem under vmap, failed there
    T = jnp.array([2.0, 1.0, 4.0])
    prob = O.make_problem(T, D0, min_cruise=jnp.array([0.5, 0.5, 3.0]))
    assert prob.min_cruise.shape == (3,)
    with pytest.raises(ValueError, match=r"min_cruise = 1.5: must be a finite number in \[0, 0.98\]"):
        O.make_problem(T, D0, min_cruise=jnp.array([0.5, 1.5, 3.0]))
    mc = jax.vmap(lambda t, c: O.make_problem(t, D0, min_cruise=c).min_cruise)(T, jnp.array([0.5, 0.5, 3.0]))
    np.testing.assert_array_equal(np.asarray(mc), [0.5, 0.5, 3.0])


def test_zero_cruise_velocity_knots_have_finite_peaks():
    # regression: all end velocities zero once flagged a spurious velocity jump
    prob = O.make_problem(T0, D0)
    x = O.KNOTS.from_unit(0.5 * (1 - jnp.cos(jnp.array([1.0, 1.0, 1.0, 0.0]))), prob)  # p2 == p1: cruise at rest
    assert float(x[1]) == float(x[3])
    a = float(P.peak_acceleration(O.KNOTS.profile(x, prob)))
    dense = np.max(np.abs(np.asarray(P.evaluate(O.KNOTS.profile(x, prob), np.linspace(0, T0, 200001)).acceleration)))
    assert a == pytest.approx(dense, rel=1e-6)


def test_vmapped_search_equals_python_loop():
    prob = O.make_problem(T0, D0)
    us = jax.random.uniform(jax.random.PRNGKey(5), (5, 2))
    batched = jax.jit(jax.vmap(lambda u: Opt.solve("search", O.SYMMETRIC, prob, u)))(us)
    for i in range(5):
        one = Opt.solve("search", O.SYMMETRIC, prob, us[i])
        # equal up to the last bit that XLA's batched fusion may round differently
        np.testing.assert_allclose(np.asarray(one.x), np.asarray(batched.x[i]), rtol=0, atol=1e-12)
        assert abs(int(one.evaluations) - int(batched.evaluations[i])) <= 1


# ---------------------------------------------------------------- minimum time and bounds


def test_min_duration_meets_the_limit_and_nothing_shorter_does():
    m = B.min_duration(D0, 200.0)
    assert m.peak_acceleration == pytest.approx(200.0, rel=1e-9)
    # closed form from the optimum: T = sqrt(5.76 D / amax)
    assert m.duration == pytest.approx(math.sqrt(5.76 * D0 / 200.0), rel=1e-9)
    shorter = _grid(O.make_problem(0.99 * m.duration, D0))
    assert float(shorter.value) > 200.0
    mv = B.min_duration(D0, 200.0, vmax=80.0, jmax=2000.0)
    assert mv.peak_velocity <= 80.0 * (1 + 1e-9) and mv.peak_jerk <= 2000.0 * (1 + 1e-9)
    assert mv.peak_acceleration <= 200.0 * (1 + 1e-9)
    assert mv.duration > m.duration
    with pytest.raises(ValueError, match="amax = 0"):
        B.min_duration(D0, 0.0)


@pytest.mark.parametrize("vmax", [70.0, 100.0])
def test_the_shortest_move_under_a_velocity_cap_is_slsqps(vmax):
    """The shortest move lies where the acceleration's and the velocity's terms
    meet; the 2-D zoom had followed the grid point nearest that ridge: 2.21205 s
    at split 0.278 for vmax = 70, where the shortest is 2.21192 s at 0.266
    (a review's brute force). Against SciPy's SLSQP over (split, shape, T)
    with each term at most T (unit move: peaks scale as D / T^k), to 1e-9."""
    from scipy import optimize as so

    amax, unit = 200.0, O.make_problem(1.0, 1.0)
    lo, hi = (np.asarray(b, float) for b in O.SYMMETRIC.box(unit))

    def ev(z):
        return tuple(np.asarray(a) for a in _peaks_and_jacobian(jnp.asarray(z[:2]), unit))

    def cons(z):  # T^2 >= a D / amax, T >= v D / vmax, in units of the limits
        (a, v, _), T = ev(z)[0], z[2]
        return np.array([T * T - a * D0 / amax, T - v * D0 / vmax])

    def cons_jac(z):
        (da, dv, _), T = ev(z)[1], z[2]
        return np.array([[*(-da * D0 / amax), 2 * T], [*(-dv * D0 / vmax), 1.0]])

    best = math.inf
    for x0 in [(w, s) for w in (0.1, 0.25, 0.4) for s in (0.5, 0.7)]:
        r = so.minimize(lambda z: z[2], [*x0, 3.0], jac=lambda z: np.array([0.0, 0.0, 1.0]), method="SLSQP",
                        bounds=[*zip(lo, hi), (0.1, 10.0)], constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                        options={"ftol": 1e-15, "maxiter": 300})
        if np.all(cons(r.x) >= -1e-10):
            best = min(best, float(r.x[2]))
    m = B.min_duration(D0, amax, vmax=vmax)
    assert m.duration == pytest.approx(best, rel=1e-9)
    assert m.peak_velocity <= vmax * (1 + 1e-12) and m.peak_acceleration <= amax * (1 + 1e-12)


@pytest.mark.parametrize("call,match", [
    (lambda: B.bang_bang_duration(120.0, 0.0), "amax = 0: must be a finite number > 0"),
    (lambda: B.bang_bang_duration(120.0, -200.0), "amax = -200"),
    (lambda: B.bang_bang_duration(120.0, 200.0, vmax=-5.0), "vmax = -5"),
    (lambda: B.scurve_duration(math.nan, 200.0, 720.0), "distance = nan: must be a finite number"),
    (lambda: B.scurve_duration(120.0, 200.0, 0.0), "jmax = 0: must be a finite number > 0"),
    (lambda: B.scurve_peak_acceleration(120.0, -2.0, 720.0), "duration = -2: must be a finite number >= 0"),
])
def test_the_closed_form_bounds_refuse_limits_that_are_not_positive(call, match):
    # a zero limit had raised ZeroDivisionError and a negative one had returned a duration (an API review)
    with pytest.raises(ValueError, match=match):
        call()


def test_the_closed_form_bounds_take_an_infinite_cap_as_none():
    # inf is how make_problem spells "no cap": a first form of the checks had refused it (a diff review)
    assert B.bang_bang_duration(120.0, 100.0, math.inf) == B.bang_bang_duration(120.0, 100.0)
    assert B.scurve_duration(120.0, 100.0, 1000.0, math.inf) == B.scurve_duration(120.0, 100.0, 1000.0)
    assert B.scurve_duration(120.0, 100.0, math.inf) == pytest.approx(B.bang_bang_duration(120.0, 100.0),
                                                                       rel=1e-12)  # no jerk limit
    assert math.isinf(B.scurve_peak_acceleration(120.0, 0.0, 1000.0))  # no acceleration does it in no time


def test_bang_bang_closed_forms():
    assert B.bang_bang_duration(120.0, 200.0) == pytest.approx(2 * math.sqrt(0.6))
    # with a cruise at vmax: D/v + v/a
    assert B.bang_bang_duration(120.0, 200.0, vmax=50.0) == pytest.approx(120 / 50 + 50 / 200)
    assert B.bang_bang_duration(120.0, 200.0, vmax=1e3) == pytest.approx(2 * math.sqrt(0.6))


@pytest.mark.parametrize("D,a,j,v", [(120, 200, 720, None), (120, 200, 5000, None), (120, 200, 100, None),
                                     (120, 200, 720, 70.0), (1.0, 3.0, 1e4, None), (1e4, 50.0, 20.0, 400.0)])
def test_scurve_equals_ruckig(D, a, j, v):
    ruckig = pytest.importorskip("ruckig")  # a test extra: installed by `pip install -e .[test]`
    otg, inp, traj = ruckig.Ruckig(1), ruckig.InputParameter(1), ruckig.Trajectory(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [float(D)], [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v or 1e12], [a], [j]
    otg.calculate(inp, traj)
    assert B.scurve_duration(D, a, j, v) == pytest.approx(traj.duration, rel=1e-9)


def test_scurve_duration_of_an_unbounded_acceleration_is_the_jerk_limited_closed_form():
    """An acceleration limit of 1e300 had overflowed ((a / j) ** 2: `mintime --amax 1e300 --vmax 0.5` ended
    in an internal error). Where the acceleration is never reached the rise to v takes 2 sqrt(v / j)."""
    assert B.scurve_duration(120.0, 1e300, 1.0, 0.5) == pytest.approx(2 * math.sqrt(0.5) + 120.0 / 0.5, rel=1e-12)
    v = (120.0 * math.sqrt(4.0) / 2.0) ** (2.0 / 3.0)  # no velocity cap: the rise and the fall meet
    assert B.scurve_duration(120.0, 1e300, 4.0) == pytest.approx(2 * math.sqrt(v / 4.0) + 120.0 / v, rel=1e-12)


@pytest.mark.parametrize("args,match", [
    ((1e-300, 200.0), r"^distance = 1e-300: outside the validity envelope; \|distance\| must be in \[0.001, 1e\+06\]"),
    ((120.0, 1e-300), r"^amax = 1e-300: the shortest move of 120 mm within these limits takes 2.63e\+151 s, outside"),
    ((120.0, 200.0, None, 1e-300), r"^amax = 200, jmax = 1e-300: the shortest move .* takes 1.79e\+101 s"),
])
def test_min_duration_outside_the_envelope_names_what_was_given(args, match):
    # the profile's check had refused "duration = 2.62907e+151, distance = 120", a duration never given
    with pytest.raises(ValueError, match=match):
        B.min_duration(*args)


def test_min_duration_peaks_are_at_or_below_the_limits_exactly():
    """The grid's shortest duration met its limits to rounding: 200.00000000000009 for 200 mm/s^2; it is
    raised by a few eps until every peak is at or below its limit, as the docstring promises."""
    for D, a, v, j in ((120.0, 200.0, None, None), (120.0, 172.8, 110.0, None), (-1.0, 200.0, None, None),
                       (120.0, 200.0, None, 500.0), (1e4, 1.0, None, None)):
        m = B.min_duration(D, a, v, j)
        assert m.peak_acceleration <= a and (v is None or m.peak_velocity <= v) and (j is None or m.peak_jerk <= j)
        limit = max(m.peak_acceleration / a, (m.peak_velocity / v) if v else 0.0, (m.peak_jerk / j) if j else 0.0)
        assert limit > 1 - 1e-9, (D, a, v, j, limit)  # and still the shortest: the binding limit is met


def test_scurve_peak_acceleration_inverts_the_duration():
    a = B.scurve_peak_acceleration(120.0, 2.0, 1000.0)
    assert B.scurve_duration(120.0, a, 1000.0) == pytest.approx(2.0, rel=1e-9)
    assert a > 4 * 120.0 / 4.0  # above the bang-bang bound
    assert math.isinf(B.scurve_peak_acceleration(120.0, 0.5, 10.0))  # jerk too low for that time
