"""jaxtraj: batch studies of the three-stage move of
"Three-Stage Tracking Control for the LED Wafer Transporting Robot", in JAX.

The public API is re-exported here; see ``README.md`` for the map from the
paper's sections to the modules.
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("jaxtraj")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

from jaxtraj import bounds as bounds
from jaxtraj import closed_loop as closed_loop
from jaxtraj import ekf as ekf
from jaxtraj import feedback as feedback
from jaxtraj import gradient as gradient
from jaxtraj import grid as grid
from jaxtraj import objective as objective
from jaxtraj import pid as pid
from jaxtraj import plant as plant
from jaxtraj import search as search
from jaxtraj import status as status
from jaxtraj.objective import (
    KNOTS as KNOTS,
    SYMMETRIC as SYMMETRIC,
    OptResult as OptResult,
    Problem as Problem,
    make_problem as make_problem,
)
from jaxtraj.optimize import describe as describe, solve as solve, start_point as start_point
from jaxtraj.profile import (
    DEFAULT_SHAPE as DEFAULT_SHAPE,
    Knots as Knots,
    Peaks as Peaks,
    Profile as Profile,
    Sample as Sample,
    cruise_velocity as cruise_velocity,
    cubic as cubic,
    evaluate as evaluate,
    knots_of as knots_of,
    knots_status as knots_status,
    peak_acceleration as peak_acceleration,
    peaks as peaks,
    quintic as quintic,
    split_knots as split_knots,
    split_status as split_status,
    three_stage as three_stage,
    three_stage_split as three_stage_split,
    trapezoid as trapezoid,
)
