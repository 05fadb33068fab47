"""What a long call is doing, on stderr: one status line per step that takes
over a second (study layer; the kernels never print).

A step is a ``with progress.step("computing the trajectories"):`` block. If
it is still running after :data:`AFTER` seconds it says
``jaxtraj: computing the trajectories ...``, and when it ends
``jaxtraj: computing the trajectories: 3.2 s``; a step that ends sooner says
nothing, so a fast answer prints only its answer. The sweeps show a tqdm bar
per chunk loop and XLA's compiles say ``compiling NAME ...``
(:class:`jaxtraj.compile_cache.CompileNotice`) under the same switch.

Like a progress bar, it speaks only when stderr is a terminal (a script or a
pipe that reads stderr gets the answer's own lines; an error stays one line),
or when ``JAXTRAJ_PROGRESS=1`` asks for it anyway (a batch job's log).
``--quiet`` (``configure(quiet=True)``) silences all of it.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time

__all__ = ["AFTER", "configure", "enabled", "step"]

#: seconds a step runs before it says so
AFTER = 1.0

_quiet = False


def configure(quiet: bool = False) -> None:
    """``quiet=True``: no status lines, bars or compile notices for this process."""
    global _quiet
    _quiet = bool(quiet)


def enabled(stream=None) -> bool:
    """Whether status lines are shown: not quiet, and stderr a terminal or ``JAXTRAJ_PROGRESS=1``."""
    if _quiet:
        return False
    if os.environ.get("JAXTRAJ_PROGRESS", "") == "1":
        return True
    stream = stream or sys.stderr
    return bool(getattr(stream, "isatty", lambda: False)())


@contextlib.contextmanager
def step(what: str, after: float | None = None):
    """Say ``what`` is running once it has run ``after`` (default :data:`AFTER`) seconds, and how long it took."""
    if not enabled():
        yield
        return
    t0 = time.perf_counter()
    lock = threading.Lock()
    said = []

    def announce():
        with lock:
            if said is not None:
                said.append(True)
                print(f"jaxtraj: {what} ...", file=sys.stderr, flush=True)

    timer = threading.Timer(AFTER if after is None else after, announce)
    timer.daemon = True  # a timer must never keep an interrupted process alive
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
        with lock:
            shown, said = bool(said), None  # a late timer thread sees None and stays silent
        if shown:
            print(f"jaxtraj: {what}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
