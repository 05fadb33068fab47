"""The ``jaxtraj`` console script: :func:`jaxtraj.cli.main`, imported inside
a guard.

``jaxtraj.cli`` installs its Ctrl-C and SIGTERM handlers once it has parsed
the command (:mod:`jaxtraj.interrupts`). A Ctrl-C in the fraction of a second
before, while the CLI's modules import and its parser is built, ends the
command here in the same one line and exit status 130, not with Python's
traceback.
"""

from __future__ import annotations

import os
import sys

#: the exit statuses of a command ended by Ctrl-C (128 + SIGINT) or SIGTERM (128 + 15)
INTERRUPTED = (130, 143)


def main() -> int:
    try:
        from jaxtraj import cli

        rc = cli.main()
    except KeyboardInterrupt:
        print("jaxtraj: interrupted", file=sys.stderr)
        rc = 130
    return finish(rc)


def finish(rc: int) -> int:
    """``rc``, or, for an interrupted command, the process ended at once with it.

    A signal that lands while XLA compiles or runs leaves its native threads
    at work: the interpreter's finalisation then tore down the runtime under
    them and the process died of a segmentation fault (exit 139) after
    printing "jaxtraj: terminated" (3 of 3 tries of ``timeout -s TERM 4
    jaxtraj simulate --no-cache --feedback ekf``). Every cleanup of the
    command (the folder's lock, the staging folder, the resume hint) has run
    by the time :func:`jaxtraj.cli.main` returns, so an interrupted command
    skips finalisation (``os._exit``) once its output is flushed. What it
    skips with it: the ``atexit`` handlers, JAX's among them (a distributed
    run's shutdown: its peers see the process end, as on a kill); jaxtraj's
    one, the copy of the packaged studies a zip install makes, is removed
    here."""
    if rc not in INTERRUPTED:
        return rc
    catalog = sys.modules.get("jaxtraj.catalog")
    for folder in getattr(catalog, "_EXTRACTED", ()):
        import shutil

        shutil.rmtree(folder, ignore_errors=True)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a reader that left, a closed stream: nothing more to say
            pass
    os._exit(rc)
