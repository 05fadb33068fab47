"""The numbers the paper reports, each once, with where it reports them.

*Three-Stage Tracking Control for the LED Wafer Transporting Robot*. Code,
notes and verdicts take the paper's values from here; nothing else restates
them. A study compares its own results with these values and computes its
verdicts from the two (``jaxtraj.study.paper_comparison``).

The paper writes time as x and position as y: x3 is the duration of the move
[s], y3 its distance [mm], and w = x1/x3 the split ratio (the share of the
duration spent in the acceleration stage).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["DURATION", "DISTANCE", "SPLIT", "PEAK_ACCELERATION", "OPTIMISED_SPLIT", "OPTIMISED_PEAK_ACCELERATION",
           "REDUCTION_PCT", "SEARCH_STEPS", "N1", "HM", "TORQUE_CONSTANT", "ROTOR_INERTIA", "VISCOUS_FRICTION",
           "Case", "CASE"]

# ------------------------------------------------------------------ Sec. 5: the simulated move

#: x3 [s], the duration of the move (Sec. 5: "x3 = 2 s").
DURATION = 2.0
#: y3 [mm], the distance of the move (Sec. 5: "y3 = 120 mm").
DISTANCE = 120.0
#: w before the optimisation (Sec. 5, and the caption of Fig. 4: "before optimization (w = 0.21)").
SPLIT = 0.21
#: maximum acceleration before the optimisation [mm/s^2] (Sec. 5, the text on Figs. 4 and 5; Fig. 4).
PEAK_ACCELERATION = 270.0
#: w after the subsection search (Sec. 5, and the caption of Fig. 5: "after optimization (w = 0.305)").
OPTIMISED_SPLIT = 0.305
#: maximum acceleration after the search [mm/s^2] (Sec. 5, the text on Figs. 4 and 5; Fig. 5).
OPTIMISED_PEAK_ACCELERATION = 200.0
#: the reduction the text states [%] (Sec. 5: "Maximum acceleration reduces 26 %"), i.e. -26 %;
#: 1 - 200/270 is 25.9 %.
REDUCTION_PCT = 26.0

# ------------------------------------------------------------------ Sec. 3, Fig. 1: the subsection search

#: step lengths of the subsection search (Sec. 3, text on Fig. 1: "0.1, 0.01, or 0.001").
SEARCH_STEPS = (0.1, 0.01, 0.001)

# ------------------------------------------------------------------ Sec. 5, Table 1 and eq. (37): the servo

#: N1 of G(s) = N1 / (Hm s + 1), voltage to motor speed [rad/s per V] (Sec. 5, eq. (37): 1.95 / (0.0236 s + 1)).
N1 = 1.95
#: Hm of G(s) [s] (Sec. 5, eq. (37)).
HM = 0.0236
#: torque constant Am [N m/A] (Sec. 5, Table 1).
TORQUE_CONSTANT = 0.926
#: rotation inertia Bm [kg m^2] (Sec. 5, Table 1: 53.321 x 10^-4).
ROTOR_INERTIA = 53.321e-4
#: damping coefficient fm [N m s/rad] (Sec. 5, Table 1: 9.361 x 10^-5).
VISCOUS_FRICTION = 9.361e-5


class Case(NamedTuple):
    """The paper's Sec. 5 case: its move and the peaks it reports (Figs. 4 and 5)."""

    duration: float  # x3 [s]
    distance: float  # y3 [mm]
    split: float  # w before the optimisation (Fig. 4)
    peak_acceleration: float  # [mm/s^2] at ``split`` (Fig. 4)
    optimised_split: float  # w after the search (Fig. 5)
    optimised_peak_acceleration: float  # [mm/s^2] at ``optimised_split`` (Fig. 5)
    reduction_pct: float  # the reduction the text states [%]


#: the Sec. 5 case in one value.
CASE = Case(DURATION, DISTANCE, SPLIT, PEAK_ACCELERATION, OPTIMISED_SPLIT, OPTIMISED_PEAK_ACCELERATION, REDUCTION_PCT)
