"""Measured time histories of a real arm: what a lab records when it drives the hub.

A record is the hub torque the amplifier applied and what the sensors saw —
the hub encoder, optionally a tip position, a tip accelerometer and a root
strain gauge — each a sampled channel with its own clock.  Real loggers drop
samples and run channels at different rates, so a channel is kept as its own
``(times, values)`` pair: an empty cell is a missing sample, not a zero.

:func:`read_measurements` reads the CSV that flexctrl itself writes (a header,
SI units, one row per time): columns ``t, torque, hub_angle`` and optionally
``tip_position``, ``tip_acceleration``, ``root_moment``; other columns
(``rigid_angle``, ...) are listed in :attr:`Measurements.ignored` and not used.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from ._io import read_regular_file
from .errors import RequestError

__all__ = ["MAX_MEASUREMENT_BYTES", "MEASURED_CHANNELS", "MEASUREMENT_UNITS", "Measurements", "read_measurements"]

#: Largest measurement file read [bytes] (a 10-minute, 10 kHz, six-column record is ~150 MiB of text).
MAX_MEASUREMENT_BYTES = 256 * 2**20
#: Sensor channels a record may carry, besides ``t`` and ``torque``.
MEASURED_CHANNELS = ("hub_angle", "tip_position", "tip_acceleration", "root_moment")
MEASUREMENT_UNITS = MappingProxyType({"t": "s", "torque": "N m", "hub_angle": "rad", "tip_position": "m",
                                      "tip_acceleration": "m/s^2", "root_moment": "N m"})


@dataclass(frozen=True, eq=False)
class Measurements:
    """A measured record: the applied torque and the sensor channels, each on its own samples.

    Attributes
    ----------
    source : str
        The file read ("" if built in Python).
    torque : tuple of ndarray
        ``(times [s], values [N m])``, shape (n,) each, missing samples removed.
    channels : mapping of str to tuple of ndarray
        Sensor name (from :data:`MEASURED_CHANNELS`) to ``(times [s], values)``, missing samples removed;
        units in :data:`MEASUREMENT_UNITS`.
    ignored : tuple of str
        Columns of the file that are not used.
    """

    source: str
    torque: tuple[np.ndarray, np.ndarray]
    channels: Mapping[str, tuple[np.ndarray, np.ndarray]]
    ignored: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        where = self.source or "measurements"
        torque = _channel(where, "torque", *self.torque)
        channels = {name: _channel(where, name, *pair) for name, pair in self.channels.items()}
        unknown = [n for n in channels if n not in MEASURED_CHANNELS]
        if unknown:
            raise RequestError(f"{where}: channel {unknown[0]!r}: expected one of {', '.join(MEASURED_CHANNELS)}")
        if not channels:
            raise RequestError(f"{where}: no sensor column: expected at least one of {', '.join(MEASURED_CHANNELS)}")
        object.__setattr__(self, "torque", torque)
        object.__setattr__(self, "channels", MappingProxyType(channels))

    @property
    def t_start(self) -> float:
        """First torque time [s]: the arm is taken at rest there."""
        return float(self.torque[0][0])

    @property
    def t_end(self) -> float:
        """Last time of any channel [s]."""
        return max(float(self.torque[0][-1]), *(float(t[-1]) for t, _ in self.channels.values()))

    def window(self, t_end: float) -> Measurements:
        """The record up to ``t_end`` [s] (channels with fewer than 2 samples left are dropped)."""
        keep = {n: (t[t <= t_end], v[t <= t_end]) for n, (t, v) in self.channels.items()}
        keep = {n: pair for n, pair in keep.items() if pair[0].size >= 2}
        tt, tv = self.torque
        return Measurements(self.source, (tt[tt <= t_end], tv[tt <= t_end]), keep, self.ignored)


def _channel(where: str, name: str, t, v) -> tuple[np.ndarray, np.ndarray]:
    t = np.array(t, dtype=float).ravel()
    v = np.array(v, dtype=float).ravel()
    if t.shape != v.shape:
        raise RequestError(f"{where}: {name}: {t.size} times and {v.size} values: expected as many")
    if t.size < 2:
        raise RequestError(f"{where}: column {name!r} has {t.size} samples: expected at least 2")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise RequestError(f"{where}: column {name!r}: expected finite numbers")
    if np.any(np.diff(t) <= 0):
        raise RequestError(f"{where}: column {name!r}: expected strictly increasing times")
    t.flags.writeable = False
    v.flags.writeable = False
    return t, v


def _cell(where: str, row: int, column: str, text: str) -> float:
    text = text.strip()
    if not text:
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise RequestError(f"{where}: row {row} column {column!r} = {text[:40]!r}: expected a number") from None
    if math.isinf(value):
        raise RequestError(f"{where}: row {row} column {column!r} = {text[:40]!r}: expected a finite number")
    return value


def _parse(where: str, text: str) -> tuple[list[str], np.ndarray]:
    rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
    if not rows:
        raise RequestError(f"{where}: empty: expected a CSV header and rows")
    header = [c.strip() for c in rows[0]]
    if len(header) < 2 or any(not c for c in header):
        raise RequestError(f"{where}: header {','.join(header)[:80]!r}: expected comma-separated column names "
                           "(t, torque, hub_angle, ...)")
    duplicate = [c for c in header if header.count(c) > 1]
    if duplicate:
        raise RequestError(f"{where}: column {duplicate[0]!r} appears twice")
    for name in ("t", "torque"):
        if name not in header:
            raise RequestError(f"{where}: no column {name!r}: expected t, torque and at least one sensor column")
    values = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise RequestError(f"{where}: row {i} has {len(row)} cells: expected {len(header)} (the header's)")
        values[i - 2] = [_cell(where, i, c, x) for c, x in zip(header, row)]
    return header, values


def read_measurements(path: str | os.PathLike) -> Measurements:
    """Read a measured record from CSV.

    Parameters
    ----------
    path : str or path-like
        CSV with a header row; columns ``t`` [s] and ``torque`` [N m], and at least one of
        :data:`MEASURED_CHANNELS`; SI units.  An empty cell (or ``nan``) is a missing sample of that
        column; a row's ``t`` must be present.  Channels may be sampled unevenly.

    Returns
    -------
    Measurements

    Raises
    ------
    RequestError
        One line naming the file and the column or row: not a regular file or too large, not UTF-8
        CSV, no ``t`` or ``torque`` column, a cell that is not a number, a missing or NaN ``t``, times
        that do not increase, or no sensor column.
    OSError
        The file cannot be read (missing, permissions).
    """
    where = str(path)
    try:
        raw = read_regular_file(path, MAX_MEASUREMENT_BYTES)
    except RequestError as exc:
        raise RequestError(f"{where}: {exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise RequestError(f"{where}: not UTF-8 text: expected a CSV file") from None
    if "\x00" in text:
        raise RequestError(f"{where}: contains NUL bytes: expected a CSV text file")
    header, values = _parse(where, text)
    col = {name: values[:, i] for i, name in enumerate(header)}
    t = col["t"]
    bad = np.flatnonzero(np.isnan(t))
    if bad.size:
        raise RequestError(f"{where}: row {int(bad[0]) + 2} column 't' is empty or NaN: expected a time [s]")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        k = int(back[0])
        raise RequestError(f"{where}: row {k + 3} column 't' = {float(t[k + 1])!r} after {float(t[k])!r}: expected strictly "
                           "increasing times")

    def present(name: str) -> tuple[np.ndarray, np.ndarray]:
        ok = ~np.isnan(col[name])
        if ok.sum() < 2:
            raise RequestError(f"{where}: column {name!r} has {int(ok.sum())} samples: expected at least 2")
        return t[ok], col[name][ok]

    sensors = {n: present(n) for n in MEASURED_CHANNELS if n in col}
    if not sensors:
        raise RequestError(f"{where}: no sensor column: expected at least one of {', '.join(MEASURED_CHANNELS)}")
    ignored = tuple(c for c in header if c not in ("t", "torque", *MEASURED_CHANNELS))
    return Measurements(str(Path(path)), present("torque"), sensors, ignored)
