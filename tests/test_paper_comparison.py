"""The paper comparison's root search (:func:`jaxtraj.study.paper_comparison.first_below`) against SciPy's
``brentq``, closed-form roots and the bisection it replaced. Host floats only: nothing here compiles."""

import math

import pytest
import scipy.optimize as so

from jaxtraj.study import paper_comparison as PC


def _counted(f):
    calls = []

    def g(x):
        calls.append(x)
        return f(x)

    return g, calls


def _bisection(g, lo, hi, halvings=40):
    """The comparison's search before stop 44: the upper end after ``halvings`` halvings on ``g > 0``."""
    for _ in range(halvings):
        mid = 0.5 * (lo + hi)
        if g(mid) > 0:
            lo = mid
        else:
            hi = mid
    return hi


SMOOTH = [  # (name, g, lo, hi, the root in closed form)
    ("cube root of 2", lambda x: 2 - x**3, 0.0, 3.0, 2 ** (1 / 3)),
    ("log", lambda x: math.exp(-x) - 0.3, 0.0, 10.0, math.log(1 / 0.3)),
    ("a peak's 1/(w(1-w)) against a level", lambda w: 1.5 * 120 / (4 * w * (1 - w)) - 200.0, 0.02, 0.5,
     0.5 * (1 - math.sqrt(1 - 4 * 1.5 * 120 / (4 * 200.0)))),
]


@pytest.mark.parametrize("name, g, lo, hi, root", SMOOTH, ids=[s[0] for s in SMOOTH])
def test_first_below_finds_a_smooth_root_to_the_bisections_width_in_far_fewer_evaluations(name, g, lo, hi, root):
    f, calls = _counted(g)
    x = PC.first_below(f, lo, hi)
    width = PC.ROOT_WIDTH * (hi - lo)
    # the end of the bracket at or below zero, within the width (and a few ulps) of the root
    assert g(x) <= 0 and abs(x - root) <= width + 4 * math.ulp(root), (x, root)
    assert abs(x - so.brentq(g, lo, hi, xtol=1e-15, rtol=4 * 2.220446049250313e-16)) <= width + 4 * math.ulp(root)
    assert abs(x - _bisection(g, lo, hi)) <= 2 * width
    assert len(calls) <= 15, len(calls)  # the bisection takes 40


def test_first_below_on_a_step_is_the_bisections_point_in_about_as_many_evaluations():
    """A jump (a grid's value that falls past a cap) has no root to interpolate: the search bisects, and its
    point is where the bisection ends, on the jump's lower side."""
    jump = 0.123456789
    g = (lambda x: 1.0 if x < jump else -1.0)
    f, calls = _counted(g)
    x = PC.first_below(f, 0.0, 1.0)
    assert g(x) <= 0 and 0 <= x - jump <= PC.ROOT_WIDTH and abs(x - _bisection(g, 0.0, 1.0)) <= 2 * PC.ROOT_WIDTH
    assert len(calls) <= 45, len(calls)


def test_first_below_meets_a_triple_root_and_an_exact_zero():
    g = (lambda x: (0.7 - x) ** 3)
    x = PC.first_below(g, 0.0, 1.0)
    assert g(x) <= 0 and abs(x - 0.7) <= PC.ROOT_WIDTH + 4 * math.ulp(0.7)
    # an evaluation that is exactly 0 ends the search there (0 counts as "at or below")
    f, calls = _counted(lambda x: 0.5 - x)
    assert PC.first_below(f, 0.0, 1.0) == 0.5 and calls[-1] == 0.5


@pytest.mark.parametrize("lo_value, hi_value", [(1.0, 1.0), (-1.0, -1.0), (0.0, -1.0), (-1.0, 1.0),
                                                (math.nan, -1.0)])
def test_first_below_refuses_a_bracket_without_its_sign_change(lo_value, hi_value):
    g = (lambda x: lo_value if x == 0.25 else hi_value)
    with pytest.raises(ValueError, match=r"g\(0\.25\) = .* and g\(0\.75\) = .*: g must be > 0 at the lower end"):
        PC.first_below(g, 0.25, 0.75)
