"""Hub-torque profiles and their exact sampling onto a time grid.

A profile is a frozen description (``pulse``, ``bangbang``, ``sine``,
``trapezoid``, ``table``) that knows its value ``u(t)`` and, exactly, its
integral ``U(t) = ∫₀ᵗ u dτ``.  The integral is what makes a switching torque
safe to sample: :func:`sample_torque` gives each grid node the mean of the
torque over the node's trapezoidal cell (or each interval its mean, for a
zero-order hold), so a switch keeps its impulse instead of becoming a
one-sample ramp (see the numerics notes).

Every profile is zero after its ``duration`` (and before ``t = 0``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ._validate import positive_number
from .errors import RequestError

__all__ = ["PROFILES", "TorqueProfile", "sample_torque"]

#: Profiles a model file can name.
PROFILES = ("pulse", "bangbang", "sine", "trapezoid", "table")
#: ``steps`` (held values, as planners and shapers produce) is for Python use.
_ALL_PROFILES = (*PROFILES, "steps")


def _finite(name: str, value: float, *, positive: bool = False) -> float:
    """A finite torque parameter (> 0 if ``positive``): bool refused, numpy numbers accepted, as in :mod:`._validate`."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise RequestError(f"torque {name} = {value!r:.60}: expected a number")
    try:
        number = float(value)
    except OverflowError:  # an integer of hundreds of digits
        raise RequestError(f"torque {name} = an integer of {len(str(abs(int(value))))} digits: "
                           "expected a finite number") from None
    if positive:
        return positive_number(f"torque {name}", number, what="a number > 0")
    if not math.isfinite(number):
        raise RequestError(f"torque {name} = {number!r}: expected a finite number")
    return number


@dataclass(frozen=True)
class TorqueProfile:
    """A hub-torque history ``u(t)`` [N m], zero outside ``[0, duration)``.

    Parameters
    ----------
    profile : {"pulse", "bangbang", "sine", "trapezoid", "table", "steps"}
        ``pulse``: ``+amplitude`` on ``[0, duration)``.
        ``bangbang``: ``+amplitude`` for the first half of ``duration``,
        ``-amplitude`` for the second half.
        ``sine``: ``amplitude * sin(2 pi frequency t)``.
        ``trapezoid``: linear ramp to ``amplitude`` over ``ramp`` seconds, hold,
        ramp back to zero over the last ``ramp`` seconds.
        ``table``: piecewise-linear through ``(times, values)``; ``duration`` is
        the last time.
        ``steps``: ``values[i]`` held on ``[times[i], times[i+1])`` (one value
        fewer than times); ``duration`` is the last time.
    amplitude : float
        Peak torque [N m] (unused by ``table``).
    duration : float
        Time after which the torque is zero [s], > 0.
    frequency : float
        ``sine`` only: frequency [Hz], > 0.
    ramp : float
        ``trapezoid`` only: ramp time [s], ``0 < 2 ramp <= duration``.
    times, values : tuple of float
        ``table`` only: strictly increasing times [s] (first >= 0) and torques [N m].
    """

    profile: str
    amplitude: float = 0.0
    duration: float = 0.0
    frequency: float = 0.0
    ramp: float = 0.0
    times: tuple[float, ...] = field(default=())
    values: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.profile not in _ALL_PROFILES:
            raise RequestError(
                f"torque profile = {self.profile!r}: expected one of {', '.join(_ALL_PROFILES)}"
            )
        if self.profile in ("table", "steps"):
            self._check_table()
            object.__setattr__(self, "duration", float(self.times[-1]))
            return
        _finite("amplitude", self.amplitude)
        _finite("duration", self.duration, positive=True)
        if self.profile == "sine":
            _finite("frequency", self.frequency, positive=True)
        if self.profile == "trapezoid":
            _finite("ramp", self.ramp, positive=True)
            if 2 * self.ramp > self.duration:
                raise RequestError(
                    f"torque ramp = {self.ramp!r}: expected 2 * ramp <= duration = {self.duration!r}"
                )

    def _check_table(self) -> None:
        times = np.asarray(self.times, dtype=float)
        values = np.asarray(self.values, dtype=float)
        n_values = times.size - 1 if self.profile == "steps" else times.size
        if times.ndim != 1 or times.size < 2 or values.shape != (n_values,):
            raise RequestError(
                f"torque table has {times.size} times and {values.size} values: "
                "expected at least two (time, torque) pairs"
            )
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(values))):
            raise RequestError("torque table: expected finite times and torques (found NaN or inf)")
        if times[0] < 0:
            raise RequestError(f"torque table first time = {float(times[0])!r}: expected >= 0")
        bad = np.flatnonzero(np.diff(times) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise RequestError(
                f"torque table time[{i}] = {float(times[i])!r} after {float(times[i - 1])!r}: "
                "expected strictly increasing times"
            )

    # -- value and exact integral -------------------------------------------------
    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        """Torque ``u(t)`` [N m]; right-continuous at switches."""
        t = np.asarray(t, dtype=float)
        on = (t >= 0) & (t < self.duration)
        A, d = self.amplitude, self.duration
        if self.profile == "pulse":
            u = np.full_like(t, A)
        elif self.profile == "bangbang":
            u = np.where(t < d / 2, A, -A)
        elif self.profile == "sine":
            u = A * np.sin(2 * np.pi * self.frequency * t)
        elif self.profile == "trapezoid":
            r = self.ramp
            u = A * np.clip(np.minimum(t / r, (d - t) / r), 0.0, 1.0)
        elif self.profile == "steps":
            tk = np.asarray(self.times)
            i = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(self.values) - 1)
            u = np.asarray(self.values)[i]
            on = (t >= tk[0]) & (t < tk[-1])
        else:
            u = np.interp(t, self.times, self.values)
            on = (t >= self.times[0]) & (t <= self.times[-1])
        return np.where(on, u, 0.0)

    def integral(self, t: np.ndarray | float) -> np.ndarray:
        """Exact ``U(t) = ∫₀ᵗ u(τ) dτ`` [N m s]."""
        t = np.asarray(t, dtype=float)
        A, d = self.amplitude, self.duration
        if self.profile == "table":
            return self._table_integral(t)
        if self.profile == "steps":
            tk = np.asarray(self.times, dtype=float)
            uk = np.asarray(self.values, dtype=float)
            cum = np.concatenate([[0.0], np.cumsum(np.diff(tk) * uk)])
            s = np.clip(t, tk[0], tk[-1])
            i = np.clip(np.searchsorted(tk, s, side="right") - 1, 0, uk.size - 1)
            return cum[i] + uk[i] * (s - tk[i])
        s = np.clip(t, 0.0, d)
        if self.profile == "pulse":
            return A * s
        if self.profile == "bangbang":
            return A * np.where(s < d / 2, s, d - s)
        if self.profile == "sine":
            w = 2 * np.pi * self.frequency
            return A * (1.0 - np.cos(w * s)) / w
        r = self.ramp
        up = np.minimum(s, r)
        hold = np.clip(s - r, 0.0, d - 2 * r)
        down = np.clip(s - (d - r), 0.0, r)
        return A * (up**2 / (2 * r) + hold + down - down**2 / (2 * r))

    def cell_means(self, edges: np.ndarray) -> np.ndarray:
        """Exact mean of ``u`` over each cell ``[edges[k], edges[k + 1]]``.

        Cells of a piecewise-constant profile that hold no switch get the
        constant itself, bit for bit, so constant stretches stay constant.
        """
        edges = np.asarray(edges, dtype=float)
        means = np.diff(self.integral(edges)) / np.diff(edges)
        switches = {"pulse": (0.0, self.duration), "bangbang": (0.0, self.duration / 2, self.duration),
                    "steps": tuple(self.times)}
        if self.profile in switches:
            a, b = edges[:-1], edges[1:]
            ts = np.asarray(switches[self.profile])
            inside = np.searchsorted(ts, b, side="left") > np.searchsorted(ts, a, side="right")
            means = np.where(inside, means, self((a + b) / 2))
        if self.profile in ("table", "steps"):
            # a mean lies between the extremes of what it averages (zero outside the table); the
            # difference of integrals can overshoot them by round-off (1e-11 at 1e-5 s cells)
            means = np.clip(means, min(0.0, *self.values), max(0.0, *self.values))
        return means

    def _table_integral(self, t: np.ndarray) -> np.ndarray:
        tk = np.asarray(self.times, dtype=float)
        uk = np.asarray(self.values, dtype=float)
        cum = np.concatenate([[0.0], np.cumsum(np.diff(tk) * (uk[1:] + uk[:-1]) / 2)])
        s = np.clip(t, tk[0], tk[-1])
        i = np.clip(np.searchsorted(tk, s, side="right") - 1, 0, tk.size - 2)
        slope = (uk[i + 1] - uk[i]) / (tk[i + 1] - tk[i])
        ds = s - tk[i]
        return cum[i] + uk[i] * ds + slope * ds**2 / 2


def _torque_value(torque: Callable[[float], float], t: float) -> float:
    value = torque(t)
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TypeError(f"torque({t:.6g}) returned {value!r:.60}: expected a number [N m]") from None


def sample_torque(
    torque: TorqueProfile | Callable[[float], float] | Sequence[float] | np.ndarray,
    t: np.ndarray,
    rule: str = "node",
) -> np.ndarray:
    """Load samples on a uniform time grid.

    ``rule="node"`` (trapezoidal / Newmark schemes): for a
    :class:`TorqueProfile` node ``k`` gets the exact mean of ``u`` over its cell
    ``[t_k - dt/2, t_k + dt/2]`` (half cells at both ends), so the trapezoidal
    sum of the samples equals ``∫ u dt`` exactly and a switch keeps its
    impulse; a callable is sampled point-wise, ``u(t_k)``.

    ``rule="interval"`` (zero-order hold): sample ``k`` is the exact mean over
    ``[t_k, t_{k+1}]`` (a callable: ``u`` at the interval midpoint), held over
    the interval; the last sample repeats the one before.

    An array is taken as the samples themselves under either rule.

    Parameters
    ----------
    torque : TorqueProfile, callable or array_like, shape (n_t,)
        Torque [N m].
    t : ndarray, shape (n_t,)
        Uniform time grid [s], ``t[0] = 0``.
    rule : {"node", "interval"}
        Sampling rule, as above.

    Returns
    -------
    u : ndarray, shape (n_t,)
        Torque samples [N m].

    Raises
    ------
    ValueError
        If any sample is NaN or infinite, or an array has the wrong length.
    TypeError
        A callable returning something that is not a number (e.g. ``None``),
        or a torque that is neither a profile, a callable nor numbers.
    """
    t = np.asarray(t, dtype=float)
    if rule not in ("node", "interval"):
        raise RequestError(f"rule = {rule!r}: expected 'node' or 'interval'")
    if isinstance(torque, TorqueProfile):
        if rule == "node":
            edges = np.concatenate([[t[0]], (t[1:] + t[:-1]) / 2, [t[-1]]])
            u = torque.cell_means(edges)
        else:
            u = torque.cell_means(t)
            u = np.append(u, u[-1])
    elif callable(torque):
        times = t if rule == "node" else np.append((t[1:] + t[:-1]) / 2, t[-1])
        u = np.array([_torque_value(torque, float(tk)) for tk in times])
    else:
        try:
            u = np.asarray(torque, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"torque: expected a TorqueProfile, a callable tau(t) or an array of samples, "
                            f"got {type(torque).__name__}") from None
        if u.shape != t.shape:
            raise RequestError(
                f"torque samples have shape {u.shape}: expected {t.shape}, one per time step"
            )
    bad = np.flatnonzero(~np.isfinite(u))
    if bad.size:
        k = int(bad[0])
        raise RequestError(f"torque at t = {t[k]:.6g} s is {float(u[k])!r}: expected a finite number [N m]")
    return u
