"""Ctrl-C and SIGTERM in the CLI: an interrupt that is never lost.

Python raises a signal's ``KeyboardInterrupt`` in whatever code runs when it
arrives. When that is a garbage-collector callback (JAX registers one, which
runs at every collection while a program is traced), Python reports the
exception as "ignored" and goes on: a Ctrl-C 0.6 s into ``jaxtraj study`` was
lost and the study ran to its end. So the handlers here also record the
signal, and :func:`checkpoint` raises it again where it is safe: at every
JAX tracing and compile event (a :mod:`jax.monitoring` listener) and between
a sweep's chunks (the report Python prints of the swallowed one is left
out). SIGTERM (a batch scheduler's stop, ``kill``) ends a run as
Ctrl-C does, as :class:`Terminated`, so that the CLI exits with 143, not
Ctrl-C's 130.
"""

from __future__ import annotations

import signal
import sys

__all__ = ["Terminated", "install", "checkpoint"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised as a Ctrl-C is (the same cleanup) and told apart at the end: exit status 143."""


#: signals caught and not yet raised to the end (a KeyboardInterrupt swallowed on the way stays here)
_PENDING: list[int] = []
_LISTENING = False


def _raise(signum: int):
    raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt


def _handler(signum, frame):
    _PENDING.append(signum)
    _raise(signum)


def checkpoint() -> None:
    """Raise a caught interrupt again if it was swallowed (see the module docstring); a no-op otherwise."""
    if _PENDING:
        _raise(_PENDING[-1])


def _listen(*args, **kwargs) -> None:
    checkpoint()


def install(sigterm: bool = True):
    """Handle SIGINT (and SIGTERM) as above; returns a function that puts the
    previous handlers back and forgets what was caught. Outside the main
    thread (an embedding application) nothing is changed."""
    global _LISTENING
    signals = (signal.SIGINT, signal.SIGTERM) if sigterm else (signal.SIGINT,)
    try:
        old = {s: signal.signal(s, _handler) for s in signals}
    except ValueError:  # not the main thread: leave its handlers alone
        return lambda: None
    hook = sys.unraisablehook

    def unraisable(u):
        # the KeyboardInterrupt Python swallows in a gc callback, which it reports with a traceback: said
        # nothing of here, as it is raised again at the next checkpoint
        if not (isinstance(u.exc_value, KeyboardInterrupt) and _PENDING):
            hook(u)

    sys.unraisablehook = unraisable
    if not _LISTENING:
        from jax import monitoring

        monitoring.register_event_listener(_listen)
        monitoring.register_event_duration_secs_listener(_listen)
        _LISTENING = True

    def restore():
        for s, h in old.items():
            signal.signal(s, h)
        sys.unraisablehook = hook
        _PENDING.clear()

    return restore
