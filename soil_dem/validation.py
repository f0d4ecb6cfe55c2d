"""One vocabulary for refusing bad input: every message names the key path, the value given and
what is allowed (``simulation.skin_fraction = 3 must be > 0 and <= 2``).  Taichi-free."""
from __future__ import annotations

import math

__all__ = ["check_number", "check_integer", "check_choice"]


def check_number(value, key: str, *, low: float = 0.0, low_open: bool = True, high: float = math.inf,
                 high_open: bool = False) -> float:
    """A finite number above ``low`` (or at it, ``low_open=False``) and at most ``high`` (below
    it, ``high_open=True``), as a float; else a ValueError naming ``key``, the value and the range."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if (not ok or (value <= low if low_open else value < low)
            or (value >= high if high_open else value > high)):
        bound = f"> {low:g}" if low_open else f">= {low:g}"
        if high < math.inf:
            bound += f" and < {high:g}" if high_open else f" and <= {high:g}"
        raise ValueError(f"{key} = {value!r} must be {bound}")
    return float(value)


def check_integer(value, key: str, *, low: int = 0) -> int:
    """An integer (not a bool) >= ``low``; else a ValueError naming ``key``, the value and the bound."""
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= low):
        raise ValueError(f"{key} = {value!r} must be an integer >= {low}")
    return int(value)


def check_choice(value, key: str, allowed) -> str:
    """One of ``allowed``; else a ValueError naming ``key``, the value and the allowed ones."""
    if value not in allowed:
        raise ValueError(f"{key} = {value!r}: allowed {', '.join(map(str, allowed))}")
    return value
