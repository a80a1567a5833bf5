"""Checks at the public boundary: the type a function was given, and finite numbers in its arrays."""

from __future__ import annotations

from typing import Any

import numpy as np
from .errors import RequestError

__all__ = ["expect_type", "finite_array"]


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
