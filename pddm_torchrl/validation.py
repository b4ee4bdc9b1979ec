"""Argument validators: each returns the value it accepts and raises a ``ValueError`` naming the
argument and what it accepts otherwise."""

from __future__ import annotations

import math
import numbers
from collections.abc import Collection


def check_positive_int(name: str, value, *, allow_zero: bool = False) -> int:
    """Return ``value`` if it is a positive integer (not a bool), or zero if ``allow_zero``.

    Examples:
        >>> check_positive_int("horizon", 7)
        7
        >>> check_positive_int("seed", -1, allow_zero=True)
        Traceback (most recent call last):
        ...
        ValueError: seed must be a non-negative integer, got -1.
    """
    minimum = 0 if allow_zero else 1
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        kind = "a non-negative" if allow_zero else "a positive"
        raise ValueError(f"{name} must be {kind} integer, got {value!r}.")
    return int(value)


def check_in_interval(
    name: str,
    value,
    low: float,
    high: float,
    *,
    open_low: bool = False,
    open_high: bool = False,
    expected: str | None = None,
) -> float:
    """Return ``value`` as a float if it is a finite real number (not a bool) in the interval
    from ``low`` to ``high``, each end closed unless ``open_low`` / ``open_high``; infinite and
    NaN values are rejected whatever the bounds.

    Args:
        name (str): the argument's name, for the error.
        value: the value to check.
        low (float): the lower bound.
        high (float): the upper bound (``math.inf``: none).

    Keyword Args:
        open_low (bool): exclude ``low``. Defaults to ``False``.
        open_high (bool): exclude ``high``. Defaults to ``False``.
        expected (str, optional): what the error says ``name`` must be. Defaults to "a finite
            number in" the interval.

    Examples:
        >>> check_in_interval("beta", 1, 0.0, 1.0, open_low=True)
        1.0
        >>> check_in_interval("gamma", float("inf"), 0.0, float("inf"), open_low=True)
        Traceback (most recent call last):
        ...
        ValueError: gamma must be a finite number in (0.0, inf), got inf.
    """
    if (
        isinstance(value, numbers.Real)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and (value > low if open_low else value >= low)
        and (value < high if open_high else value <= high)
    ):
        return float(value)
    if expected is None:
        opening = "(" if open_low else "["
        closing = ")" if open_high or not math.isfinite(high) else "]"
        expected = f"a finite number in {opening}{low}, {high}{closing}"
    raise ValueError(f"{name} must be {expected}, got {value!r}.")


def check_choice(name: str, value, choices: Collection):
    """Return ``value`` if it is one of ``choices``.

    Examples:
        >>> check_choice("direction", "up", ["ccw", "cw"])
        Traceback (most recent call last):
        ...
        ValueError: Unknown direction 'up'; accepted values are ['ccw', 'cw'].
    """
    if value not in choices:
        raise ValueError(f"Unknown {name} {value!r}; accepted values are {list(choices)}.")
    return value
