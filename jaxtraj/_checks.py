"""Host-side input checks shared by the kernels and the study layer.

A kernel is traced under ``jit``/``vmap``, where nothing can be raised; these
helpers check values that are concrete (Python or NumPy numbers, concrete JAX
arrays) and skip traced ones, so that a direct call with a bad value fails at
once with a message naming the field, its value and what is allowed, while a
traced batch reports infeasible rows through a status flag instead.
"""

from __future__ import annotations

import math

import jax
import numpy as np


def is_traced(value) -> bool:
    """True when ``value`` is a JAX tracer (inside jit, vmap or grad)."""
    return isinstance(value, jax.core.Tracer)


def _describe(lo, hi, lo_open, hi_open) -> str:
    if lo is not None and hi is not None:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        return f"a finite number in {left}{lo:g}, {hi:g}{right}"
    if lo is not None:
        return f"a finite number {'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"a finite number {'<' if hi_open else '<='} {hi:g}"
    return "a finite number"


def check_real(
    name: str,
    value,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """Raise ``ValueError`` unless every element of a concrete ``value`` is
    finite and within the given bounds. Traced values are not checked."""
    if is_traced(value):
        return
    allowed = _describe(lo, hi, lo_open, hi_open)
    if value is None:  # np.asarray(None, float) is NaN: the message had read "duration = nan"
        raise ValueError(f"{name} = None: must be {allowed}")
    arr = np.asarray(value, dtype=float)
    bad = ~np.isfinite(arr)
    if lo is not None:
        bad |= (arr <= lo) if lo_open else (arr < lo)
    if hi is not None:
        bad |= (arr >= hi) if hi_open else (arr > hi)
    if np.any(bad):
        shown = arr[bad].flat[0] if arr.ndim else float(arr)
        raise ValueError(f"{name} = {_fmt(shown)}: must be {allowed}")


def check_order(names: tuple[str, ...], values: tuple, strict: tuple[bool, ...]) -> None:
    """Raise ``ValueError`` unless concrete ``values`` are ordered.

    ``strict[i]`` says whether ``values[i] < values[i + 1]`` (True) or
    ``values[i] <= values[i + 1]`` (False) is required.
    """
    if any(is_traced(v) for v in values):
        return
    arrs = [np.asarray(v, dtype=float) for v in values]
    for i, is_strict in enumerate(strict):
        a, b = arrs[i], arrs[i + 1]
        bad = (a >= b) if is_strict else (a > b)
        if np.any(bad):
            rel = "<" if is_strict else "<="
            chain = f" {rel} ".join(names)
            av = np.broadcast_to(a, bad.shape)[bad].flat[0] if bad.ndim else float(a)
            bv = np.broadcast_to(b, bad.shape)[bad].flat[0] if bad.ndim else float(b)
            # a bound that is a number ("0") is not a field: name only the fields
            shown = ", ".join(f"{n} = {_fmt(v)}" for n, v in ((names[i], av), (names[i + 1], bv))
                              if not _is_number(n))
            raise ValueError(f"{shown}: knots must satisfy {chain}")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _fmt(x) -> str:
    x = float(x)
    if math.isnan(x) or math.isinf(x):
        return str(x)
    short = f"{x:.6g}"
    # six digits where they name the value; all of them where six would round it onto the bound it broke
    # (split = 0.5000000001 had read "split = 0.5: must be ... in (0, 0.5]"); a float32 value as float32
    # writes it (0.7, not 0.699999988079071)
    if float(short) == x:
        return short
    f32 = np.float32(x)
    return str(f32) if np.isfinite(f32) and float(f32) == x else repr(x)
