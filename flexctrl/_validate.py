"""Checks at the public boundary: the type a function was given, its scalars, and finite numbers in its arrays.

Every module checks its arguments with these, so one kind of value gets one
rule (a ``bool`` is never a number; ``numpy`` integers and floats are) and one
message shape: ``NAME = VALUE: expected WHAT``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from .errors import RequestError

__all__ = ["expect_type", "finite_array", "positive_number", "whole_number"]


def expect_type(where: str, value: Any, expected: type | tuple[type, ...]) -> None:
    """Refuse a value of the wrong type, naming the call and argument.

    Parameters
    ----------
    where : str
        The call and argument, e.g. ``"assemble(arm)"``.
    value : object
    expected : type or tuple of type

    Raises
    ------
    TypeError
        ``assemble(arm): expected an Arm, got str``.
    """
    if isinstance(value, expected):
        return
    names = [t.__name__ for t in (expected if isinstance(expected, tuple) else (expected,))]
    wanted = " or ".join(f"{_article(n)} {n}" for n in names)
    raise TypeError(f"{where}: expected {wanted}, got {type(value).__name__}")


def whole_number(name: str, value: Any, minimum: int = 0, maximum: int | None = None,
                 what: str | None = None) -> int:
    """``value`` as an ``int``, refusing booleans, non-integers and values out of ``[minimum, maximum]``.

    Parameters
    ----------
    name : str
        Argument name, for the message.
    value : object
        A Python or numpy integer.
    minimum, maximum : int
        Allowed range (``maximum`` None: unbounded).
    what : str, optional
        What is expected, for the message (default: "a whole number >= MINIMUM[ and <= MAXIMUM]").

    Returns
    -------
    int

    Raises
    ------
    RequestError
        ``delay = 1.5: expected a whole number >= 0``.
    """
    if what is None:
        what = f"a whole number >= {minimum}" + ("" if maximum is None else f" and <= {maximum}")
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise RequestError(f"{name} = {value!r:.60}: expected {what}")
    if value < minimum or (maximum is not None and value > maximum):
        raise RequestError(f"{name} = {value!r:.60}: expected {what}")
    return int(value)


def positive_number(name: str, value: Any, what: str | None = None, *, allow_zero: bool = False) -> float:
    """``value`` as a finite ``float`` > 0 (or >= 0), refusing booleans, non-numbers, NaN and inf.

    Parameters
    ----------
    name : str
        Argument name, for the message.
    value : object
        A Python or numpy real number.
    what : str, optional
        What is expected, with its unit, e.g. ``"a time > 0 [s]"`` (default: "a finite number > 0").
    allow_zero : bool
        Accept 0.

    Returns
    -------
    float

    Raises
    ------
    RequestError
        ``torque_max = -1.0: expected a torque > 0 [N m]``.
    """
    if what is None:
        what = "a finite number >= 0" if allow_zero else "a finite number > 0"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise RequestError(f"{name} = {value!r:.60}: expected {what}")
    try:
        number = float(value)
    except OverflowError:  # an integer beyond float range (10**400)
        raise RequestError(f"{name} = an integer of {len(str(abs(int(value))))} digits: expected {what}") from None
    if not math.isfinite(number) or number < 0 or (number == 0 and not allow_zero):
        raise RequestError(f"{name} = {value!r}: expected {what}")
    return number


def _article(name: str) -> str:
    # an Arm, an FEModel (an acronym read letter by letter: "ef-ee"), a StateSpace
    acronym = len(name) > 1 and name[:2].isupper()
    return "an" if name[0] in "AEIOUaeiou" or (acronym and name[0] in "FHLMNRSX") else "a"


def finite_array(name: str, value: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``value`` as a float array, refusing non-numbers, NaN and inf by name.

    Parameters
    ----------
    name : str
        Argument name, for the message.
    value : array_like
    shape : tuple of int, optional
        Required shape.

    Returns
    -------
    ndarray of float

    Raises
    ------
    ValueError
        Not numeric, the wrong shape, or a NaN or inf entry (its index is named).
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise RequestError(f"{name} = {value!r:.60}: expected numbers") from None
    if shape is not None and arr.shape != tuple(shape):
        raise RequestError(f"{name} has shape {arr.shape}: expected {tuple(shape)}")
    finite = np.isfinite(arr)
    if not finite.all():
        if arr.ndim == 0:
            raise RequestError(f"{name} contains {float(arr)!r}: expected finite numbers")
        where = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise RequestError(f"{name} contains {float(arr[where])!r} at index {where[0] if len(where) == 1 else where}: "
                         f"expected finite numbers")
    return arr
