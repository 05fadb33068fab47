"""Ctrl-C and SIGTERM in the CLI: an interrupt that is never lost.

Python raises a signal's ``KeyboardInterrupt`` in whatever code runs when it
arrives. When that is a garbage-collector callback (JAX registers one, which
runs at every collection while a program is traced), Python reports the
exception as "ignored" and goes on: a Ctrl-C 0.6 s into ``jaxtraj study`` was
lost and the study ran to its end. So the handlers here also record the
signal, and :func:`checkpoint` raises it again where it is safe: as each
JAX trace, lowering or compile ends (a :mod:`jax.monitoring` listener),
between a sweep's chunks, and when the command returns (the report Python
prints of the swallowed one is left out). A signal the parent set to be
ignored stays ignored. SIGTERM (a batch scheduler's stop, ``kill``) ends a run as
Ctrl-C does, as :class:`Terminated`, so that the CLI exits with 143, not
Ctrl-C's 130.

Two more guards keep an interrupt from turning into an error. A write that
must not be cut halfway (a sweep's part file and its journal line, the swap
of the finished results into place) runs under :func:`deferred`: a signal
there is recorded and raised as the block ends. And where one still lands inside library code that fails on its way
out (``np.savez`` cut inside its ZIP writer's close raises "Can't close the
ZIP file while there is an open writing handle", with the interrupt as its
context), :func:`cause` finds the interrupt in the chain, so that the CLI
reports it as an interrupt (exit 130 or 143), not as an error.
"""

from __future__ import annotations

import contextlib
import signal
import sys

__all__ = ["Terminated", "install", "listen", "checkpoint", "deferred", "cause"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised as a Ctrl-C is (the same cleanup) and told apart at the end: exit status 143."""


#: signals caught and not yet raised to the end (a KeyboardInterrupt swallowed on the way stays here)
_PENDING: list[int] = []
_LISTENING = False
_DEFERRED = [0]  # deferred() blocks open: a signal is recorded only, and raised as the outermost one ends


def _raise(signum: int):
    raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt


def _handler(signum, frame):
    _PENDING.append(signum)
    if not _DEFERRED[0]:
        _raise(signum)


@contextlib.contextmanager
def deferred():
    """A block a signal does not cut: one that arrives inside is raised as the block ends. Where the block
    fails on its own meanwhile (a full disk under the write), the signal is raised from that error, so
    that the run still ends as the interrupt the user asked for (exit 130 or 143). Only with the handlers
    of :func:`install` in place (the CLI): Python's own SIGINT handler raises at once."""
    _DEFERRED[0] += 1
    try:
        yield
    except BaseException as exc:
        _DEFERRED[0] -= 1
        if _PENDING and not _DEFERRED[0] and not isinstance(exc, KeyboardInterrupt):
            _raise_from(_PENDING[-1], exc)
        raise
    _DEFERRED[0] -= 1
    if not _DEFERRED[0]:
        checkpoint()


def _raise_from(signum: int, exc: BaseException):
    raise (Terminated if signum == signal.SIGTERM else KeyboardInterrupt)() from exc


def cause(exc: BaseException) -> KeyboardInterrupt | None:
    """The interrupt ``exc`` was raised while handling (its ``__context__``/``__cause__`` chain), or None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def checkpoint() -> None:
    """Raise a caught interrupt again if it was swallowed (see the module docstring); a no-op otherwise,
    and inside a :func:`deferred` block (its end raises it)."""
    if _PENDING and not _DEFERRED[0]:
        _raise(_PENDING[-1])


#: the JAX events at which a swallowed interrupt is raised again: each is recorded as a trace, a lowering or
#: a compile ends, where stopping leaves no JAX state half set (a plain event, such as the compilation
#: cache's first use, is recorded between two of its settings, so none is listened to)
_EVENTS = frozenset({"/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                     "/jax/core/compile/backend_compile_duration"})
_DEPTH = [0]  # installs in force: a nested run (cli.main inside cli.main) leaves the outer one's in place


def _listen(event, duration, **kwargs) -> None:
    if event in _EVENTS:
        checkpoint()


def listen() -> None:
    """Make JAX's trace, lowering and compile ends checkpoints (once per process; imports JAX). The CLI
    installs the handlers before it loads JAX (so that a SIGTERM during its import ends as 143 too) and
    calls this after; :func:`install` calls it itself where JAX is imported already."""
    global _LISTENING
    if _LISTENING:
        return
    from jax import monitoring

    monitoring.register_event_duration_secs_listener(_listen)
    _LISTENING = True


def install(sigterm: bool = True):
    """Handle SIGINT (and SIGTERM) as above; returns a function that puts the
    previous handlers back and forgets what was caught. Outside the main
    thread (an embedding application) nothing is changed."""
    if _DEPTH[0]:
        return lambda: None
    signals = (signal.SIGINT, signal.SIGTERM) if sigterm else (signal.SIGINT,)
    try:
        # a signal the parent set to be ignored (a shell script's background job ignores SIGINT) stays ignored
        old = {s: signal.signal(s, _handler) for s in signals if signal.getsignal(s) is not signal.SIG_IGN}
    except ValueError:  # not the main thread: leave its handlers alone
        return lambda: None
    _DEPTH[0] += 1
    hook = sys.unraisablehook

    def unraisable(u):
        # the KeyboardInterrupt Python swallows in a gc callback, which it reports with a traceback: said
        # nothing of here, as it is raised again at the next checkpoint
        if not (isinstance(u.exc_value, KeyboardInterrupt) and _PENDING):
            hook(u)

    sys.unraisablehook = unraisable
    if "jax" in sys.modules:
        listen()

    def restore():
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)  # None: a handler set outside Python
        sys.unraisablehook = hook
        _PENDING.clear()
        _DEFERRED[0] = 0  # a block cut by a second signal as it closed is not open any more
        _DEPTH[0] -= 1

    return restore
