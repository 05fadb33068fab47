"""The ``jaxtraj`` console script: :func:`jaxtraj.cli.main`, imported inside
a guard.

``jaxtraj.cli`` installs its Ctrl-C and SIGTERM handlers once it has parsed
the command (:mod:`jaxtraj.interrupts`). A Ctrl-C in the fraction of a second
before, while the CLI's modules import and its parser is built, ends the
command here in the same one line and exit status 130, not with Python's
traceback.
"""

from __future__ import annotations

import sys


def main() -> int:
    try:
        from jaxtraj import cli

        return cli.main()
    except KeyboardInterrupt:
        print("jaxtraj: interrupted", file=sys.stderr)
        return 130
