"""Checks at the public boundary: the type a function was given, and finite numbers in its arrays."""

from __future__ import annotations

from typing import Any

import numpy as np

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
    wanted = " or ".join(f"{'an' if n[0].lower() in 'aeiou' else 'a'} {n}" for n in names)
    raise TypeError(f"{where}: expected {wanted}, got {type(value).__name__}")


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
        raise ValueError(f"{name} = {value!r:.60}: expected numbers") from None
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name} has shape {arr.shape}: expected {tuple(shape)}")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        where = tuple(int(i) for i in bad[0])
        at = f" at index {where[0] if len(where) == 1 else where}" if arr.ndim else ""
        raise ValueError(f"{name} contains {arr[tuple(bad[0])]!r}{at}: expected finite numbers")
    return arr
