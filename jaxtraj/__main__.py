"""``python -m jaxtraj``: the ``jaxtraj`` console script (:mod:`jaxtraj.console`)."""

import sys

from jaxtraj.console import main

sys.exit(main())
