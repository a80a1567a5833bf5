"""Measures of a rest-to-rest move, read off its histories: settling, peak deflection, residual vibration.

A move to hub angle θ is good when the tip arrives at ``L θ`` and stays
there: the residual vibration is the tip's error after the move ends (RMS
and peak), the settling time the last time the tip is outside a band around
its goal.  Pure functions of ``t``, the output histories and the torque; the
engines (:mod:`flexctrl.simulation`, :mod:`flexctrl.closed_loop`) produce the
histories, the workflows (:mod:`flexctrl.workflows`) call these.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["RESIDUAL_KEYS", "MoveMetrics", "ReplayMetrics", "bounded", "json_number", "move_metrics", "residual_after"]

#: The keys of a replay's residual (``None`` when there is no trustworthy number).
RESIDUAL_KEYS = ("residual_tip_rms_m", "residual_tip_peak_m", "final_hub_angle_rad")


@dataclass(frozen=True, eq=False)
class MoveMetrics(Mapping):
    """How a rest-to-rest move went (:func:`move_metrics`).

    Also a read-only mapping of its field names (``metrics["residual_tip_rms_m"]``, ``dict(metrics)``), as the
    JSON summaries and CSV rows are written.

    Attributes
    ----------
    settling_time_s : float
        Last time the tip is outside the settling band [s]; ``inf`` if it never settles.
    peak_tip_deflection_m : float
        Largest tip deflection from the frame [m].
    residual_tip_rms_m, residual_tip_peak_m : float
        RMS and peak of the tip's error after the move ends [m].
    peak_torque_nm : float
        Largest applied torque [N m].
    final_hub_angle_rad : float
        Hub angle at the end of the run [rad].
    energy_j : float
        ``∫ |τ θ̇_shaft| dt`` [J].
    """

    settling_time_s: float
    peak_tip_deflection_m: float
    residual_tip_rms_m: float
    residual_tip_peak_m: float
    peak_torque_nm: float
    final_hub_angle_rad: float
    energy_j: float

    def __getitem__(self, key: str) -> float:
        if key not in _METRIC_KEYS:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self):
        return iter(_METRIC_KEYS)

    def __len__(self) -> int:
        return len(_METRIC_KEYS)


_METRIC_KEYS = tuple(f.name for f in dataclasses.fields(MoveMetrics))


def move_metrics(
    t: np.ndarray,
    y: Mapping[str, np.ndarray],
    u: np.ndarray,
    target: float,
    length: float,
    move_end: float,
    band: float = 0.02,
) -> "MoveMetrics":
    """Metrics of a rest-to-rest move to ``target``.

    Parameters
    ----------
    t : ndarray, shape (n_t,)
        Time [s].
    y : mapping
        ``tip_position``, ``tip_deflection``, ``hub_angle`` histories.
    u : ndarray, shape (n_t,)
        Applied torque [N m].
    target : float
        Target hub angle [rad]; the tip should end at ``length · target``.
    length : float
        Arm length [m].
    move_end : float
        End of the nominal move [s]: residual vibration is measured after it.
    band : float
        Settling band, as a fraction of the tip's travel.

    Returns
    -------
    MoveMetrics
    """
    tip_goal = length * target
    err = y["tip_position"] - tip_goal
    tol = band * max(abs(tip_goal), 1e-12)
    outside = np.flatnonzero(np.abs(err) > tol)
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == t.size - 1:
        settling = math.inf
    else:
        settling = float(t[outside[-1] + 1])
    after = t >= move_end
    residual = err[after] if after.any() else err[-1:]
    hub = y["hub_angle"]
    return MoveMetrics(
        settling_time_s=settling,
        peak_tip_deflection_m=float(np.max(np.abs(y["tip_deflection"]))),
        residual_tip_rms_m=float(np.sqrt(np.mean(residual**2))),
        residual_tip_peak_m=float(np.max(np.abs(residual))),
        peak_torque_nm=float(np.max(np.abs(u))),
        final_hub_angle_rad=float(hub[-1]),
        energy_j=float(np.sum(np.abs(u[:-1] * np.diff(hub)))),
    )


def residual_after(t: np.ndarray, y: Mapping[str, np.ndarray], goal_tip: float, move_end: float) -> dict[str, float]:
    """The tip's error after ``move_end`` and the final hub angle: the :data:`RESIDUAL_KEYS`.

    Parameters
    ----------
    t : ndarray, shape (n_t,)
        Time [s].
    y : mapping
        ``tip_position`` and ``hub_angle`` histories, shape (n_t,) [m], [rad].
    goal_tip : float
        Where the tip should be [m].
    move_end : float
        End of the move [s] (a sample within 1e-12 s of it counts as after).

    Returns
    -------
    dict
    """
    after = t >= move_end - 1e-12
    err = y["tip_position"][after] - goal_tip
    return {
        "residual_tip_rms_m": float(np.sqrt(np.mean(err**2))),
        "residual_tip_peak_m": float(np.max(np.abs(err))),
        "final_hub_angle_rad": float(y["hub_angle"][-1]),
    }


def bounded(tip: np.ndarray, length: float) -> bool:
    """A replay that stayed finite and within a hundred arm lengths (a rotating arm's tip cannot go further)."""
    return bool(np.all(np.isfinite(tip)) and np.abs(tip).max(initial=0.0) <= 100 * length)


def json_number(x: float) -> float | None:
    """A number for JSON: ``inf`` and NaN (no such quantity) as ``None``."""
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True, eq=False)
class ReplayMetrics(Mapping):
    """How one replayed move ended (:func:`flexctrl.replay_moves`): its residual and, for a tracking loop, its verdict.

    Also a read-only mapping of the fields that apply (``replay["plan"]["residual_tip_rms_m"]``), as the JSON
    summaries are written: the residual keys and ``move_time_s`` always, the others where they are not None.

    Attributes
    ----------
    residual_tip_rms_m, residual_tip_peak_m : float or None
        The tip's error after the move ends [m] (``None``: no trustworthy number, the loop unstable or diverged).
    final_hub_angle_rad : float or None
        [rad].
    move_time_s : float
        When the move ends [s].
    linearity : mapping or None
        The linearity verdict of a nonlinear replay.
    stability : str or None
        A tracking loop's full-order verdict on the model it runs on.
    unstable_modes : list of dict or None
        Its worst eigenvalues outside the circle.
    diverged : bool or None
        Whether the tracking replay left every bound.
    """

    residual_tip_rms_m: float | None
    residual_tip_peak_m: float | None
    final_hub_angle_rad: float | None
    move_time_s: float
    linearity: Mapping | None = None
    stability: str | None = None
    unstable_modes: list | None = None
    diverged: bool | None = None

    def _present(self) -> list[str]:
        always = (*RESIDUAL_KEYS, "move_time_s")
        return [f.name for f in dataclasses.fields(self) if f.name in always or getattr(self, f.name) is not None]

    def __getitem__(self, key: str):
        if key not in self._present():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self):
        return iter(self._present())

    def __len__(self) -> int:
        return len(self._present())
