"""Status codes that a batch row carries instead of raising.

Inside ``jit(vmap(...))`` nothing can raise, so every kernel that can meet an
infeasible or non-finite case returns one of these codes beside its metrics.
Rows whose status is not ``OK`` get NaN metrics, except ``UNSTABLE`` ones, which
keep their finite metrics, flagged (the sensitivity kind blanks those too: it
differentiates nothing of a run that means nothing). Either way they are
excluded (and counted) by the statistics of the study layer; the other rows of
the batch are untouched.
"""

OK = 0
#: parameters outside the kernel's domain (split ratio, knots out of order, ...)
INFEASIBLE = 1
#: a metric came out non-finite although the inputs were in the domain
NONFINITE = 2

#: a closed-loop run whose state grew without bound (an unstable gain set)
DIVERGED = 3
#: a closed loop unstable by its poles (spectral radius >= 1) that had not yet
#: grown past the divergence bound by the end of the run: its metrics are
#: finite but say nothing about steady tracking
UNSTABLE = 4

NAMES = {OK: "ok", INFEASIBLE: "infeasible", NONFINITE: "nonfinite", DIVERGED: "diverged", UNSTABLE: "unstable"}


def name(code: int) -> str:
    """The readable name of a status code (``"ok"``, ``"infeasible"``, ...)."""
    return NAMES.get(int(code), f"unknown({int(code)})")
