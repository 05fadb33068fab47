"""Trace a kernel's building block once per program, not once per call.

The subsection search, the gradient methods and the grid evaluate the move's
exact peaks (:func:`jaxtraj.profile.peak_acceleration`, :func:`jaxtraj.profile.peaks`)
at several places of one program: the start, each step's candidates, the
line search's points, the answer's description. Each call traced the same
unrolled closed-form code again, and under ``jvp``, ``vmap`` or ``grad``
again; tracing was a fifth of the test suite's time (results/bench/README.md,
"The test suite"). :func:`once` wraps such a block in a nested ``jax.jit``
inside a jit trace: JAX traces it once per input shape (and once per
transformation), and XLA inlines the call.

Inlined is not always the same program. The peaks give the same bits
nested or not (tests/test_profile.py; the committed tables of seven
shipped studies regenerated in full, and of search_vs_gradient and tuning
in their quick forms), but the closed loop (:func:`jaxtraj.build.track`)
nested in a sensitivity's program, whose fields are constants of the outer
program, moved NEES values by 3.5e-12 relative. The memory estimate of a
traced program (:func:`jaxtraj.memory.estimate_jaxpr`) can move too: the
tuning's evaluation nested in its L-BFGS descent gave the same bits and
traced in half the time, but its estimate fell from 0.70 to 0.52 of XLA's
figure (256 seeds), a weaker guard of the memory budget. So a block is
wrapped only where its bits and its estimate were checked (the peaks: the
estimates of the search, L-BFGS and grid optima within 5 %).

Outside a jit trace the block runs as it did (op by op, eagerly or under an
eager ``vmap`` or ``grad``): jitting those calls would change their last
bits, and the committed results computed that way with them.
"""

from __future__ import annotations

import functools

import jax

__all__ = ["once", "under_jit"]


def under_jit() -> bool:
    """Whether a ``jax.jit`` trace is under way. JAX has no public test for
    it; where its private one is missing (another JAX version) this is False
    and :func:`once` traces each call, as plain code does: slower, the same
    program."""
    try:
        from jax._src import core
    except ImportError:  # pragma: no cover - a JAX without the module
        return False
    test = getattr(core, "unsafe_am_i_under_a_jit", None)
    return bool(test()) if test is not None else False


def once(fn):
    """``fn`` (arrays or pytrees of arrays in, the same out; no static
    arguments) as a nested ``jax.jit`` inside a jit trace, and as itself
    outside one (see the module docstring)."""
    jitted = jax.jit(fn)

    @functools.wraps(fn)
    def wrapper(*args):
        return jitted(*args) if under_jit() else fn(*args)

    return wrapper
