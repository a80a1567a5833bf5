"""The arm model: parameters as frozen dataclasses, and the TOML model file.

A model file (``models/*.toml``, SI units) is read with :mod:`tomllib`; nothing
in it is executed.  Every key is checked at this boundary, and a bad one is
refused with a :class:`ModelFileError` that names the file, the key, the value
and what was expected.  Model files travel between people, so loading one reads
nothing its folder does not hold: a data file it names (a torque table) must be
a regular file inside the model file's own folder, and every size (the file,
its tables, names, strings, nesting) is bounded (:mod:`flexctrl.limits`).

File format (``[arm]`` and ``[mesh]`` are required)::

    [arm]
    name = "Bazezew pin-pin arm"
    length = 1.5            # m
    youngs_modulus = 2.0e11 # Pa
    second_moment = 1.0e-10 # m^4
    density = 8000.0        # kg/m^3
    area = 1.0e-4           # m^2
    hub_inertia = 0.0       # kg m^2, motor/hub beyond the beam itself
    tip_mass = 0.0          # kg, point payload at the tip
    tip_inertia = 0.0       # kg m^2, payload rotary inertia

    [mesh]
    elements = 4
    frame = "chord"         # or "tangent"
    mass_quadrature = 4     # Gauss points for the element mass, 4..32

    [[segment]]             # optional, instead of [arm] second_moment/area
    length = 0.75           # m; segment lengths add up to [arm] length
    second_moment = 2e-10   # m^4
    area = 1.5e-4           # m^2
    youngs_modulus = 7e10   # Pa, optional (default: [arm])
    density = 2700.0        # kg/m^3, optional (default: [arm])

    [damping]               # optional; default undamped, as in the paper
    modal_ratio = 0.01      # one ratio, or a list for the first flexible modes
    # rayleigh = [alpha, beta]   # C = alpha M + beta K  (not with modal_ratio)

    [scenario.paper]        # optional, any number of named scenarios
    torque = { profile = "bangbang", amplitude = 0.1, duration = 0.5 }
    t_end = 2.0             # s
    dt = 1.0e-4             # s
"""

from __future__ import annotations

import bisect
import csv
import importlib.resources
import math
import os
import re
import sys
import tomllib
from collections.abc import Mapping, Sequence
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from ._io import RefusedFile, read_confined_file, read_regular_file
from ._validate import expect_type, positive_number, whole_number
from .errors import RequestError
from .limits import (MAX_DATA_BYTES, MAX_KEY_PARTS, MAX_MODEL_BYTES, MAX_NAME_CHARS, MAX_NESTING, MAX_QUADRATURE,
                     MAX_STRING_CHARS, MIN_QUADRATURE, check_elements, check_steps)
from .torque import PROFILES, TorqueProfile

__all__ = [
    "FRAMES",
    "Arm",
    "ControlSpec",
    "Damping",
    "ModelFileError",
    "Scenario",
    "Segment",
    "bundled_model",
    "load_arm",
    "schedule_index",
]

FRAMES = ("chord", "tangent")

#: Range of ``sqrt(EI / rhoA) / L^2`` [rad/s] (the paper's arm: 2.2); the first flexible frequency (hinged-free) is ~15x it.
OMEGA_SCALE = (1e-4, 1e8)

#: Largest payload or hub inertia, as a multiple of the beam's own mass or inertia about the hub.
MAX_LOAD_RATIO = 1e9


class ModelFileError(RequestError):
    """A model file (or a model parameter) that cannot be used, with the reason."""


def _show(value: Any, width: int = 80) -> str:
    """``repr(value)`` (a table as the file writes it), cut to ``width`` characters: one short line whatever it held."""
    text = ("{ " + ", ".join(f"{k} = {v!r}" for k, v in value.items()) + " }" if isinstance(value, Mapping)
            else repr(value))
    return text if len(text) <= width else f"{text[:width - 3]}..."


def _file_key(check: Any, *args: Any, **kwargs: Any) -> Any:
    """A :mod:`._validate` check whose refusal is a :class:`ModelFileError` (same message)."""
    try:
        return check(*args, **kwargs)
    except ModelFileError:
        raise
    except RequestError as exc:
        raise ModelFileError(str(exc)) from None


def _as_float(where: str, key: str, value: Any, expected: str) -> Any:
    """A Python or numpy integer or float as a float (a bool, or any other type, is returned as it is)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        return value
    try:
        return float(value)
    except OverflowError:  # an integer of hundreds of digits
        raise ModelFileError(f"{where}{key} = an integer of {len(str(abs(int(value))))} digits: "
                             f"expected {expected}") from None


def _number(where: str, key: str, value: Any, *, strict: bool = True) -> float:
    """Check one scalar parameter (> 0, or >= 0 if not ``strict``); ``where`` says which file/table it came from."""
    expected = f"a finite number {'>' if strict else '>='} 0"
    value = _as_float(where, key, value, expected)
    return _file_key(positive_number, f"{where}{key}", value, what=expected, allow_zero=not strict)


def _finite(where: str, key: str, value: Any, expected: str) -> float:
    """A finite real number of any sign (bool refused, numpy numbers accepted)."""
    number = _as_float(where, key, value, expected)
    if not isinstance(number, float) or not math.isfinite(number):
        raise ModelFileError(f"{where}{key} = {_show(number)}: expected {expected}")
    return number


def _whole(name: str, value: Any, minimum: int, maximum: int | None = None, *, what: str) -> int:
    """:func:`._validate.whole_number` as a :class:`ModelFileError`, an integer of many digits shown by its length."""
    if (isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**30
            and (value < minimum or (maximum is not None and value > maximum))):
        sign = "-" if value < 0 else ""
        raise ModelFileError(f"{name} = {sign}an integer of {len(str(abs(value)))} digits: expected {what}")
    return _file_key(whole_number, name, value, minimum, maximum, what=what)


def _quadrature(where: str, value: Any) -> int:
    return _whole(f"{where}mass_quadrature", value, MIN_QUADRATURE, MAX_QUADRATURE,
                  what=f"an integer from {MIN_QUADRATURE} (fewer Gauss points under-integrate the degree-6 "
                       f"Hermite mass) to {MAX_QUADRATURE} (more add nothing)")


def _integer(where: str, key: str, value: Any, *, minimum: int) -> int:
    return _whole(f"{where}{key}", value, minimum, what=f"an integer >= {minimum}")


def _name(where: str, key: str, value: Any) -> str:
    """A name (of the arm, a scenario, a control spec): a string of at most :data:`MAX_NAME_CHARS` characters."""
    if not isinstance(value, str):
        raise ModelFileError(f"{where}{key} = {_show(value)}: expected a string")
    if len(value) > MAX_NAME_CHARS:
        raise ModelFileError(f"{where}{key} = {_show(value, 40)} ({len(value)} characters): expected a name of "
                             f"at most {MAX_NAME_CHARS} characters")
    return value


@dataclass(frozen=True)
class Segment:
    """A uniform stretch of the beam.

    Parameters
    ----------
    length : float
        Segment length [m], > 0.
    youngs_modulus : float
        Young's modulus [Pa], > 0.
    second_moment : float
        Second moment of area of the cross-section [m^4], > 0.
    density : float
        Mass density [kg/m^3], > 0.
    area : float
        Cross-section area [m^2], > 0.
    """

    length: float
    youngs_modulus: float
    second_moment: float
    density: float
    area: float

    def __post_init__(self) -> None:
        for key in ("length", "youngs_modulus", "second_moment", "density", "area"):
            object.__setattr__(self, key, _number("[[segment]] ", key, getattr(self, key)))

    @property
    def EI(self) -> float:
        """Bending stiffness [N m^2]."""
        return self.youngs_modulus * self.second_moment

    @property
    def rhoA(self) -> float:
        """Mass per unit length [kg/m]."""
        return self.density * self.area


@dataclass(frozen=True)
class Damping:
    """Structural damping of the flexible modes (classical, so modes decouple).

    Parameters
    ----------
    modal_ratio : tuple of float
        Damping ratios [-] of the flexible modes in ascending order; the last
        one applies to all higher modes.  Empty: no modal damping.
    rayleigh : tuple of float or None
        ``(alpha, beta)`` of ``C = alpha M + beta K`` [1/s, s].  ``alpha`` also
        damps the rigid rotation.
    """

    modal_ratio: tuple[float, ...] = ()
    rayleigh: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        ratios = tuple(_number("[damping] ", "modal_ratio", z, strict=False) for z in self.modal_ratio)
        object.__setattr__(self, "modal_ratio", ratios)
        if self.rayleigh is not None:
            if len(self.rayleigh) != 2:
                raise ModelFileError(
                    f"[damping] rayleigh = {list(self.rayleigh)!r}: expected [alpha, beta]"
                )
            pair = tuple(_number("[damping] ", "rayleigh", c, strict=False) for c in self.rayleigh)
            object.__setattr__(self, "rayleigh", pair)
            if ratios:
                raise ModelFileError(
                    "[damping] expected either modal_ratio or rayleigh, not both"
                )

    @property
    def is_undamped(self) -> bool:
        """True when no damping is specified (the paper's case)."""
        return not self.modal_ratio and (self.rayleigh is None or self.rayleigh == (0.0, 0.0))


@dataclass(frozen=True)
class Scenario:
    """A named open-loop run from a model file.

    Parameters
    ----------
    name : str
        Scenario name (the ``NAME`` of ``[scenario.NAME]``).
    torque : TorqueProfile
        Hub torque [N m].
    t_end : float
        Simulated time [s], > 0.
    dt : float
        Largest integration step [s], ``0 < dt <= t_end``.
    """

    name: str
    torque: TorqueProfile
    t_end: float
    dt: float

    def __post_init__(self) -> None:
        _name(f"[scenario.{_show(self.name, 40)}] ", "name", self.name)



def _robust_ranges(where: str, ranges: Any) -> Mapping[str, tuple[float, float]]:
    """``robust = { "arm.tip_mass" = [LO, HI], ... }``: names and finite, ordered pairs (which keys an arm takes,
    and whether its edges are physical, is the certificate's check)."""
    if not isinstance(ranges, Mapping):
        raise ModelFileError(f"{where}robust = {_show(ranges)}: expected an inline table {{ \"arm.tip_mass\" = [LO, HI] }}")
    out = {}
    if isinstance(ranges.get("arm"), Mapping):  # robust = { arm.tip_mass = [...] }: TOML nests a dotted key
        ranges = {**{k: v for k, v in ranges.items() if k != "arm"},
                  **{f"arm.{k}": v for k, v in ranges["arm"].items()}}
    for key, pair in ranges.items():
        if not isinstance(key, str) or not key.startswith("arm."):
            raise ModelFileError(f"{where}robust: key {_show(key)}: expected an arm.* key of sweep --vary "
                                 "(arm.tip_mass, arm.youngs_modulus, ...)")
        if isinstance(pair, (str, bytes)) or not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise ModelFileError(f"{where}robust.{key} = {_show(pair)}: expected [LO, HI]")
        lo, hi = (_finite(where, f"robust.{key}", v, "a finite number") for v in pair)
        if lo > hi:
            raise ModelFileError(f"{where}robust.{key} = [{lo!r}, {hi!r}]: expected LO <= HI")
        out[key] = (lo, hi)
    return MappingProxyType(out)


def _schedule(where: str, payloads: Any, design: str) -> tuple[float, ...]:
    """``schedule = [0.0, 0.1, ...]``: tip masses [kg], finite, >= 0, strictly ascending; LQR/LQG only."""
    if isinstance(payloads, (str, bytes)) or not isinstance(payloads, (list, tuple)) or not payloads:
        raise ModelFileError(f"{where}schedule = {_show(payloads)}: expected a list of tip masses [kg], e.g. "
                             "[0.0, 0.1, 0.3]")
    grid = tuple(_finite(where, "schedule", p, "a tip mass >= 0 [kg]") for p in payloads)
    for i, p in enumerate(grid):
        if p < 0:
            raise ModelFileError(f"{where}schedule[{i}] = {p!r}: expected a tip mass >= 0 [kg]")
        if i and p <= grid[i - 1]:
            raise ModelFileError(f"{where}schedule[{i}] = {p!r}: expected tip masses in ascending order, each once "
                                 f"(after {grid[i - 1]!r})")
    if design == "mpc":
        raise ModelFileError(f"{where}schedule: only for design = 'lqr' or 'lqg' (an MPC is not scheduled)")
    return grid


def schedule_index(payloads: Sequence[float], payload: float) -> int:
    """Which grid point's design a schedule runs with ``payload`` [kg] at the tip: the nearest of the ascending
    ``payloads``, the heavier one at a midpoint (where a robot's schedule switches)."""
    midpoints = [0.5 * (a + b) for a, b in zip(payloads[:-1], payloads[1:])]
    return bisect.bisect_right(midpoints, payload)


def declared_damping(arm: "Arm", zeta: float | None) -> "Arm":
    """The arm with the modal damping ratio ``zeta`` a user declares for verification, where the model file
    gives it none (``arm`` itself when it has its own damping or ``zeta`` is None)."""
    if zeta is None or not arm.damping.is_undamped:
        return arm
    return dataclasses.replace(arm, damping=Damping(modal_ratio=(zeta,)))

@dataclass(frozen=True)
class ControlSpec:
    """A controller design and its closed-loop test, as a model file states it.

    Parameters
    ----------
    name : str
        The ``NAME`` of ``[control.NAME]``.
    design : {"lqr", "lqg", "mpc"}
        State feedback of the kept modes (measured exactly), LQG from sensors, or linear MPC on the
        reduced plant with the LQG's Kalman filter for its state (:mod:`flexctrl.mpc`).
    n_modes : int or None
        Flexible modes of the design plant (default: up to 8).
    sample_time : float
        Controller period [s].
    target : float
        Target hub angle [rad].
    t_end, dt : float
        Simulated time and integration step [s].
    torque_max : float
        Actuator limit [N m]; also the open-loop bang-bang torque.
    sensors : tuple of str
        Sensor set name or outputs (LQG).
    weights : mapping of str to float
        LQR weights: ``tip_position``, ``hub_angle``, ``tip_deflection``,
        ``modal_energy``, ``rigid_rate``, ``torque``.
    integral : float or None
        Weight of integral action on the hub angle.
    process_noise : float
        Kalman disturbance-torque variance per sample [(N m)²].
    sensor_noise : tuple of float
        Kalman sensor-noise variances per sample.
    noise_std : tuple of float
        Standard deviations of the noise added in simulation.
    delay : int
        Measurement delay [samples].
    seed : int
        Noise seed.
    roll_off : mapping or None
        ``{"frequency": ω_c [rad/s], "order": n}``: a digital Butterworth
        low-pass at the controller's output, part of the LQG's design plant (LQG only).
    truncation_noise : float or None
        Damping ratio assumed for the modes the observer leaves out; their
        response to the process noise is added to the Kalman sensor noise (LQG only).
    residual_modes : int
        Modes beyond ``n_modes`` the observer tracks but the regulator does
        not feed back (a residual-mode filter; LQG only).
    verify_elements : int or None
        Mesh of the full FE model the design is verified on (default: the model's ``[mesh] elements``).
    verify_damping : float or None
        Modal damping ratio of the arm the design is judged on [-], where the model file has no
        ``[damping]``: an undamped FE model is an idealisation no real link has (steel or aluminium:
        1e-3 to 1e-2), and on it every sampled reduced controller pushes some truncated mode out by a hair.
        The verdict, the runs and the exit status are the declared arm's; the damping margin ζ* stays the
        model file's arm's.  None: the model file's damping.
    anti_windup : float or None
        Back-calculation tracking rate [1/s] on the integral action (``integral``), ``0 < rate · sample_time
        <= 1`` (:mod:`flexctrl.control_law`); None: no anti-windup.
    horizon : int
        MPC: prediction horizon [samples], 1 … 2000.
    torque_rate_max : float or None
        MPC: hard torque-rate bound [N m/s].
    tip_deflection_max : float or None
        MPC: soft bound on the tip deflection [m] (a slack at ``slack_weight``).
    slack_weight : float
        MPC: exact-penalty weight of the deflection slack [1/m].
    qp_solver : {"piqp", "osqp"}
        MPC: the QP solver (PIQP by measurement, ``bench/bench_mpc.py``).
    move_blocks : tuple of int or None
        MPC: move blocking, the torque held over blocks of these many samples (MATLAB's control-horizon
        vector; a last block fills the horizon); their sum at most ``horizon``.  None: a move per sample.
    robust : mapping of str to (float, float)
        The uncertainty the design must hold over: ``{KEY: (LO, HI)}`` with ``arm.*`` keys of ``sweep
        --vary`` (``arm.tip_mass``, ``arm.youngs_modulus``, …), SI units; what ``control --certify``
        checks (:func:`flexctrl.certify`).  Empty: none declared.
    """

    name: str = "default"
    design: str = "lqg"
    n_modes: int | None = None
    sample_time: float = 1e-3
    target: float = 0.5
    t_end: float = 5.0
    dt: float = 1e-4
    torque_max: float = 1.0
    sensors: tuple[str, ...] = ("encoder",)
    weights: Mapping[str, float] = field(default_factory=lambda: MappingProxyType(
        {"tip_position": 100.0, "modal_energy": 10.0, "torque": 1.0}))
    integral: float | None = None
    process_noise: float = 1e-2
    sensor_noise: tuple[float, ...] = (1e-6,)
    noise_std: tuple[float, ...] = (0.0,)
    delay: int = 0
    seed: int = 0
    roll_off: Mapping[str, float] | None = None
    truncation_noise: float | None = None
    residual_modes: int = 0
    verify_elements: int | None = None
    verify_damping: float | None = None
    anti_windup: float | None = None
    robust: Mapping[str, tuple[float, float]] = field(default_factory=lambda: MappingProxyType({}))
    horizon: int = 50
    torque_rate_max: float | None = None
    tip_deflection_max: float | None = None
    slack_weight: float = 1e4
    qp_solver: str = "piqp"
    move_blocks: tuple[int, ...] | None = None
    schedule: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _name(f"[control.{_show(self.name, 40)}] ", "name", self.name)
        where = f"[control.{self.name}] "
        if self.design not in ("lqr", "lqg", "mpc"):
            raise ModelFileError(f"{where}design = {_show(self.design)}: expected 'lqr', 'lqg' or 'mpc'")
        self._check_mpc_options(where)
        if self.n_modes is not None:
            object.__setattr__(self, "n_modes", _integer(where, "n_modes", self.n_modes, minimum=1))
        for key in ("sample_time", "t_end", "dt", "torque_max", "process_noise"):
            object.__setattr__(self, key, _number(where, key, getattr(self, key)))
        object.__setattr__(self, "target", _finite(where, "target", self.target, "a finite angle [rad]"))
        if self.dt > self.sample_time:
            raise ModelFileError(f"{where}dt = {self.dt!r}: expected dt <= sample_time = {self.sample_time!r}")
        if self.sample_time > self.t_end:
            raise ModelFileError(f"{where}sample_time = {self.sample_time!r}: expected <= t_end = {self.t_end!r}")
        try:
            check_steps(self.t_end, self.dt)
        except ValueError as exc:
            raise ModelFileError(f"{where}{exc}") from None
        if self.integral is not None:
            object.__setattr__(self, "integral", _number(where, "integral", self.integral))
        for key in ("sensor_noise",):
            object.__setattr__(self, key, tuple(_number(where, key, v) for v in getattr(self, key)))
        object.__setattr__(self, "noise_std", tuple(_number(where, "noise_std", v, strict=False) for v in self.noise_std))
        object.__setattr__(self, "delay", _integer(where, "delay", self.delay, minimum=0))
        object.__setattr__(self, "seed", _integer(where, "seed", self.seed, minimum=0))
        known = {"tip_position", "hub_angle", "tip_deflection", "modal_energy", "rigid_rate", "torque"}
        for key, value in self.weights.items():
            if key not in known:
                raise ModelFileError(f"{where}weights: unknown key {key!r}: expected one of {', '.join(sorted(known))}")
            _number(where, f"weights.{key}", value, strict=key == "torque")  # checked, stored as given
        object.__setattr__(self, "weights", MappingProxyType(dict(self.weights)))
        object.__setattr__(self, "sensors", tuple(self.sensors))
        self._check_spillover_options(where)

    def _check_mpc_options(self, where: str) -> None:
        """``horizon``, ``torque_rate_max``, ``tip_deflection_max``, ``slack_weight``, ``qp_solver``."""
        object.__setattr__(self, "horizon", _whole(f"{where}horizon", self.horizon, 1, 2000,
                                                   what="a whole number of samples from 1 to 2000"))
        for key in ("torque_rate_max", "tip_deflection_max"):
            if getattr(self, key) is not None:
                object.__setattr__(self, key, _number(where, key, getattr(self, key)))
        object.__setattr__(self, "slack_weight", _number(where, "slack_weight", self.slack_weight))
        if self.qp_solver not in ("piqp", "osqp"):
            raise ModelFileError(f"{where}qp_solver = {_show(self.qp_solver)}: expected 'piqp' or 'osqp'")
        if self.move_blocks is not None:
            blocks = self.move_blocks
            if isinstance(blocks, (str, bytes)) or not isinstance(blocks, (list, tuple)) or not blocks:
                raise ModelFileError(f"{where}move_blocks = {_show(blocks)}: expected a list of whole numbers of "
                                     "samples >= 1")
            blocks = tuple(_whole(f"{where}move_blocks", b, 1, self.horizon, what="whole numbers of samples >= 1 "
                                  f"and <= horizon = {self.horizon}") for b in blocks)
            if sum(blocks) > self.horizon:
                raise ModelFileError(f"{where}move_blocks: they sum to {sum(blocks)} samples: expected at most "
                                     f"horizon = {self.horizon}")
            object.__setattr__(self, "move_blocks", blocks)

    def _check_spillover_options(self, where: str) -> None:
        """``roll_off``, ``truncation_noise``, ``residual_modes`` (LQG only) and ``verify_elements``."""
        if self.verify_elements is not None:
            object.__setattr__(self, "verify_elements", _integer(where, "verify_elements", self.verify_elements,
                                                                 minimum=1))
            try:  # a mesh, bounded as [mesh] elements is
                check_elements(self.verify_elements, name=f"{where}verify_elements", warn=False)
            except RequestError as exc:
                raise ModelFileError(str(exc)) from None
        object.__setattr__(self, "residual_modes", _integer(where, "residual_modes", self.residual_modes, minimum=0))
        if self.verify_damping is not None:
            zeta = _finite(where, "verify_damping", self.verify_damping, "a damping ratio >= 0 and < 1")
            if not 0 <= zeta < 1:
                raise ModelFileError(f"{where}verify_damping = {zeta!r}: expected a damping ratio >= 0 and < 1")
            object.__setattr__(self, "verify_damping", zeta)
        object.__setattr__(self, "robust", _robust_ranges(where, self.robust))
        if self.schedule is not None:
            object.__setattr__(self, "schedule", _schedule(where, self.schedule, self.design))
        if self.anti_windup is not None:
            rate = _number(where, "anti_windup", self.anti_windup)
            if self.integral is None:
                raise ModelFileError(f"{where}anti_windup = {rate!r}: only with integral action (integral = ...)")
            if rate * self.sample_time > 1 + 1e-12:
                raise ModelFileError(f"{where}anti_windup = {rate!r}: expected a tracking rate <= 1/sample_time "
                                     f"= {1 / self.sample_time:.6g} [1/s]")
            object.__setattr__(self, "anti_windup", rate)
        if self.truncation_noise is not None:
            object.__setattr__(self, "truncation_noise", _number(where, "truncation_noise", self.truncation_noise))
        if self.roll_off is not None:
            if not isinstance(self.roll_off, Mapping):
                raise ModelFileError(f"{where}roll_off = {_show(self.roll_off)}: expected an inline table "
                                     "{ frequency = RAD_S, order = N }")
            unknown = sorted(set(self.roll_off) - {"frequency", "order"})
            if unknown:
                raise ModelFileError(f"{where}roll_off: unknown key {unknown[0]!r}: expected frequency, order")
            frequency = _number(where, "roll_off.frequency", self.roll_off.get("frequency"))
            order = _whole(f"{where}roll_off.order", self.roll_off.get("order", 2), 1, 8, what="an integer from 1 to 8")
            nyquist = math.pi / self.sample_time
            if frequency >= nyquist:
                raise ModelFileError(f"{where}roll_off.frequency = {frequency!r}: expected below the Nyquist "
                                     f"frequency pi/sample_time = {nyquist:.6g} rad/s")
            object.__setattr__(self, "roll_off", MappingProxyType({"frequency": frequency, "order": order}))
        if self.design == "lqr":
            for key, off in (("roll_off", None), ("truncation_noise", None), ("residual_modes", 0)):
                if getattr(self, key) != off:
                    raise ModelFileError(f"{where}{key} = {_show(getattr(self, key))}: only for design = 'lqg' "
                                         "(state feedback has no filter or observer to shape)")


    def verification_arm(self, arm: "Arm") -> "Arm":
        """The arm a design of this spec is verified on: its ``verify_elements`` mesh, the model file's damping."""
        if self.verify_elements is None or self.verify_elements == arm.elements:
            return arm
        return dataclasses.replace(arm, elements=self.verify_elements)

    def scheduled_arm(self, arm: "Arm") -> "Arm":
        """The arm a design of this spec is made on: with a ``schedule``, ``arm`` with the tip mass of the
        schedule's payload that runs at ``arm.tip_mass`` (:func:`schedule_index`); else ``arm`` itself."""
        if self.schedule is None:
            return arm
        payload = self.schedule[schedule_index(self.schedule, arm.tip_mass)]
        return arm if payload == arm.tip_mass else dataclasses.replace(arm, tip_mass=payload)

    def declared_arm(self, arm: "Arm") -> "Arm":
        """The arm the verdict is judged on: :meth:`verification_arm` with ``verify_damping`` where it has none."""
        return declared_damping(self.verification_arm(arm), self.verify_damping)

@dataclass(frozen=True)
class Arm:
    """A hub-driven flexible link and its mesh.

    Parameters
    ----------
    name : str
        Human-readable name.
    segments : tuple of Segment
        Beam segments from hub to tip (one for a uniform arm).
    hub_inertia : float
        Rotary inertia of motor and hub beyond the beam itself [kg m^2], >= 0.
    tip_mass : float
        Point payload at the tip [kg], >= 0.
    tip_inertia : float
        Rotary inertia of the payload about the tip [kg m^2], >= 0.
    elements : int
        Number of Hermite beam elements, >= number of segments.
    frame : {"chord", "tangent"}
        Elastic coordinates: ``chord`` (the paper's; v = 0 at hub and tip) or
        ``tangent`` (v = v' = 0 at the hub).  Same physics either way.
    mass_quadrature : int
        Gauss points for the element mass (the paper uses 4, exact for a
        uniform element).
    damping : Damping
        Structural damping; default undamped.
    scenarios : mapping of str to Scenario
        Named open-loop runs.
    controls : mapping of str to ControlSpec
        Named controller designs (``[control.NAME]``).
    source : str
        The file the arm was read from ("" if built in Python).
    """

    name: str
    segments: tuple[Segment, ...]
    hub_inertia: float = 0.0
    tip_mass: float = 0.0
    tip_inertia: float = 0.0
    elements: int = 4
    frame: str = "chord"
    mass_quadrature: int = 4
    damping: Damping = field(default_factory=Damping)
    scenarios: Mapping[str, Scenario] = field(default_factory=lambda: MappingProxyType({}))
    controls: Mapping[str, ControlSpec] = field(default_factory=lambda: MappingProxyType({}))
    source: str = ""

    def __post_init__(self) -> None:
        _name("[arm] ", "name", self.name)
        if not self.segments:
            raise ModelFileError("arm segments = (): expected at least one segment")
        for key in ("hub_inertia", "tip_mass", "tip_inertia"):
            object.__setattr__(self, key, _number("[arm] ", key, getattr(self, key), strict=False))
        object.__setattr__(self, "elements", _integer("[mesh] ", "elements", self.elements,
                                                      minimum=len(self.segments)))
        try:
            check_elements(self.elements, name="[mesh] elements", warn=False)
        except ValueError as exc:
            raise ModelFileError(str(exc)) from None
        object.__setattr__(self, "mass_quadrature", _quadrature("[mesh] ", self.mass_quadrature))
        if self.frame not in FRAMES:
            raise ModelFileError(f"[mesh] frame = {_show(self.frame)}: expected one of {', '.join(FRAMES)}")
        object.__setattr__(self, "segments", tuple(self.segments))
        self._check_scales()
        object.__setattr__(self, "scenarios", MappingProxyType(dict(self.scenarios)))
        object.__setattr__(self, "controls", MappingProxyType(dict(self.controls)))

    def _check_scales(self) -> None:
        """Refuse magnitudes the eigensolver cannot resolve in float64, before anything is assembled."""
        for s in self.segments:
            try:
                scale = math.sqrt(s.EI / s.rhoA) / self.length**2
            except (OverflowError, ZeroDivisionError):  # a length of 1e300 or 1e-300 m
                scale = math.inf if self.length < 1 else 0.0
            if not (math.isfinite(scale) and OMEGA_SCALE[0] <= scale <= OMEGA_SCALE[1]):
                raise ModelFileError(
                    f"[arm] youngs_modulus * second_moment / (density * area) = {s.EI:.3g} / {s.rhoA:.3g}: "
                    f"sqrt(EI / rhoA) / length^2 = {scale:.3g} rad/s, expected {OMEGA_SCALE[0]:g} to "
                    f"{OMEGA_SCALE[1]:g} rad/s (the first flexible frequency is ~15 times it; outside that range float64 "
                    f"cannot resolve the modes against the rigid one)")
        beam = self.mass
        own = sum(s.rhoA * s.length for s in self.segments) * self.length**2 / 3
        for key, value, ref, unit in (("tip_mass", self.tip_mass, beam, "kg"),
                                      ("hub_inertia", self.hub_inertia, own, "kg m^2"),
                                      ("tip_inertia", self.tip_inertia, own, "kg m^2")):
            if value > MAX_LOAD_RATIO * ref:
                raise ModelFileError(
                    f"[arm] {key} = {value!r}: expected at most {MAX_LOAD_RATIO:g} times the beam's own "
                    f"({ref:.3g} {unit}): beyond that the beam's modes are lost to round-off")

    @classmethod
    def uniform(
        cls,
        *,
        length: float,
        youngs_modulus: float,
        second_moment: float,
        density: float,
        area: float,
        name: str = "uniform arm",
        **kwargs: Any,
    ) -> Arm:
        """A uniform arm; keyword arguments as for :class:`Arm` and :class:`Segment`."""
        segment = Segment(length, youngs_modulus, second_moment, density, area)
        return cls(name=name, segments=(segment,), **kwargs)

    @property
    def length(self) -> float:
        """Total length hub to tip [m]."""
        return sum(s.length for s in self.segments)

    @property
    def mass(self) -> float:
        """Beam mass without payload [kg]."""
        return sum(s.rhoA * s.length for s in self.segments)

    @property
    def hub_axis_inertia(self) -> float:
        """Rigid-body inertia about the hub axis, I_O, including hub and payload [kg m^2]."""
        inertia, x0 = 0.0, 0.0
        for s in self.segments:
            x1 = x0 + s.length
            inertia += s.rhoA * (x1**3 - x0**3) / 3
            x0 = x1
        return inertia + self.hub_inertia + self.tip_mass * x0**2 + self.tip_inertia

    def elements_per_segment(self) -> tuple[int, ...]:
        """Elements of each segment: proportional to its length, at least one each."""
        total, n_seg = self.elements, len(self.segments)
        share = [total * s.length / self.length for s in self.segments]
        counts = [max(1, int(math.floor(x))) for x in share]
        # hand the remaining elements to the segments that are most under-meshed
        while sum(counts) < total:
            i = max(range(n_seg), key=lambda j: share[j] - counts[j])
            counts[i] += 1
        while sum(counts) > total:
            i = max((j for j in range(n_seg) if counts[j] > 1), key=lambda j: counts[j] - share[j])
            counts[i] -= 1
        return tuple(counts)

    def control(self, design: str) -> "ControlSpec":
        """The spec a design starts from: the model file's first ``[control.NAME]`` of that design, else the
        defaults (``design`` ``"lqr"`` or ``"lqg"``)."""
        matching = [c for c in self.controls.values() if c.design == design]
        return matching[0] if matching else ControlSpec(name=design, design=design)


# -- the TOML file -------------------------------------------------------------

def bundled_model(name: str = "bazezew_pinpin") -> Path:
    """Path of a model file shipped with flexctrl (the repository's ``models/``).

    Parameters
    ----------
    name : str
        File stem, e.g. ``"bazezew_pinpin"`` (the paper's arm).

    Returns
    -------
    Path
    """
    candidates = [Path(__file__).resolve().parents[1] / "models" / f"{name}.toml"]
    try:
        candidates.append(Path(str(importlib.resources.files("flexctrl.models") / f"{name}.toml")))
    except ModuleNotFoundError:
        pass
    for path in candidates:
        if path.is_file():
            return path
    raise ModelFileError(f"bundled model {name!r}: no file {name}.toml in {candidates[0].parent}")


_ARM_KEYS = {
    "name", "length", "youngs_modulus", "second_moment", "density", "area",
    "hub_inertia", "tip_mass", "tip_inertia",
}
_MESH_KEYS = {"elements", "frame", "mass_quadrature"}
_SEGMENT_KEYS = {"length", "youngs_modulus", "second_moment", "density", "area"}
_DAMPING_KEYS = {"modal_ratio", "rayleigh"}
_SCENARIO_KEYS = {"torque", "t_end", "dt"}
_TORQUE_KEYS = {
    "pulse": {"profile", "amplitude", "duration"},
    "bangbang": {"profile", "amplitude", "duration"},
    "sine": {"profile", "amplitude", "duration", "frequency"},
    "trapezoid": {"profile", "amplitude", "duration", "ramp"},
    "table": {"profile", "file"},
}
_TABLES = {"arm", "mesh", "segment", "damping", "scenario", "control"}
_CONTROL_KEYS = {
    "design", "n_modes", "sample_time", "target", "t_end", "dt", "torque_max", "sensors", "weights",
    "integral", "process_noise", "sensor_noise", "noise_std", "delay", "seed",
    "roll_off", "truncation_noise", "residual_modes", "verify_elements", "verify_damping", "anti_windup", "robust",
    "horizon", "torque_rate_max", "tip_deflection_max", "slack_weight", "qp_solver", "move_blocks",
    "schedule",
}


def _check_keys(where: str, table: Mapping[str, Any], allowed: set[str], required: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ModelFileError(
            f"{where}unknown key {unknown[0]!r}: expected one of {', '.join(sorted(allowed))}"
        )
    missing = sorted(required - set(table))
    if missing:
        raise ModelFileError(f"{where}missing key {missing[0]!r}")


def _table(path: str, data: Mapping[str, Any], key: str, *, required: bool) -> dict[str, Any]:
    value = data.get(key)
    if value is None:
        if required:
            raise ModelFileError(f"{path}: missing table [{key}]")
        return {}
    if not isinstance(value, dict):
        raise ModelFileError(f"{path}: {key} = {_show(value)}: expected a table [{key}]")
    return value


# -- reading: the model file, its structure, the data files it names -----------

def _read_text(path: Path) -> str:
    """The model file's text: a regular file of at most :data:`MAX_MODEL_BYTES`, UTF-8."""
    try:
        raw = read_regular_file(path, MAX_MODEL_BYTES)
    except RefusedFile as exc:
        raise ModelFileError(f"{path}: model file {exc}") from None
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read model file: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelFileError(f"{path}: not a text (UTF-8) TOML file: undecodable byte at offset {exc.start}") from None
    return text.replace("\r\n", "\n").replace("\r", "\n")  # universal newlines, as text mode reads them


# More than MAX_KEY_PARTS key parts (bare or quoted, on one line) joined by dots, refused before tomllib sees
# them (it parses an n-part key in O(n^2) time); the look-behind starts a try only
# at the first character of a part, and the possessive quantifiers never backtrack, so the search is linear
_DOTTED_KEY = re.compile(r"""(?<![\w"'.-])(?:(?:[A-Za-z0-9_-]++|"[^"\n]*+"|'[^'\n]*+')[ \t]*+\.[ \t]*+){%d}"""
                         % MAX_KEY_PARTS)


def _parse(path: Path, text: str) -> dict[str, Any]:
    """The TOML document, refused whole if it is not TOML or nests deeper than any model needs."""
    long_key = _DOTTED_KEY.search(text)
    if long_key:
        line = text.count("\n", 0, long_key.start()) + 1
        raise ModelFileError(f"{path}: line {line}: a dotted key of more than {MAX_KEY_PARTS} parts: expected at "
                             f"most {MAX_KEY_PARTS} (a model file needs 3)")
    try:
        data = tomllib.loads(text)
    except RecursionError:  # tomllib recurses once per nested array or inline table
        raise ModelFileError(f"{path}: not a valid TOML file: nested too deeply to parse (a model file needs "
                             f"at most {MAX_NESTING} levels of tables and arrays)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ModelFileError(f"{path}: not a valid TOML file: {exc}") from None
    except ValueError:  # int() refuses a literal of more than sys.get_int_max_str_digits() digits
        raise ModelFileError(f"{path}: not a valid TOML file: an integer of more than "
                             f"{sys.get_int_max_str_digits()} digits") from None
    _check_structure(path, data)
    return data


def _check_structure(path: Path, data: dict[str, Any]) -> None:
    """Bound what the rest of the loader (and every message that shows a value) can meet, without recursing.

    Tables and arrays nest at most :data:`MAX_NESTING` deep, keys (the names of scenarios and
    control specs among them) are printable and at most :data:`MAX_NAME_CHARS` long, strings at
    most :data:`MAX_STRING_CHARS`.
    """
    stack: list[tuple[tuple[str, ...], Any]] = [((), data)]
    while stack:
        keys, value = stack.pop()
        dotted = ".".join(keys[:4]) + (".(...)" if len(keys) > 4 else "")
        if isinstance(value, str) and len(value) > MAX_STRING_CHARS:
            raise ModelFileError(f"{path}: {dotted} = {_show(value, 40)} ({len(value)} characters): expected a "
                                 f"string of at most {MAX_STRING_CHARS} characters")
        if not isinstance(value, (dict, list)):
            continue
        if len(keys) > MAX_NESTING:
            raise ModelFileError(f"{path}: {dotted} is nested {len(keys)} tables or arrays deep: expected at most "
                                 f"{MAX_NESTING} (a model file needs 3)")
        if isinstance(value, list):
            stack.extend((keys + (f"#{i + 1}",), item) for i, item in enumerate(value))
            continue
        for key, item in value.items():
            if len(key) > MAX_NAME_CHARS or not key.isprintable():
                problem = "" if key.isprintable() else "control characters, "
                raise ModelFileError(
                    f"{path}: {dotted + '.' if keys else ''}{_show(key, 40)} ({problem}{len(key)} characters): "
                    f"expected a key of at most {MAX_NAME_CHARS} printable characters")
            stack.append((keys + (key,), item))


class _DataBudget:
    """What is left of the :data:`MAX_DATA_BYTES` the data files of one model file may add up to."""

    def __init__(self) -> None:
        self.left = MAX_DATA_BYTES


def _read_torque_table(path: Path, where: str, name: Any,
                       budget: _DataBudget) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Times [s] and torques [N m] of a CSV file in the model's folder; a message never shows what it holds."""
    if not isinstance(name, str):
        raise ModelFileError(f"{where}torque.file = {_show(name)}: expected a CSV file name")
    key = f"{where}torque.file = {_show(name, 120)}"
    folder = Path(os.path.realpath(path)).parent
    try:
        _, raw = read_confined_file(folder, name, budget.left)
    except RefusedFile as exc:
        used = MAX_DATA_BYTES - budget.left
        share = (f" (the data files of one model may add up to {MAX_DATA_BYTES} bytes; the tables before it "
                 f"hold {used})" if exc.too_large and used else "")
        raise ModelFileError(f"{key}: {exc}{share}") from None
    except OSError as exc:
        raise ModelFileError(f"{key}: cannot read it in {folder}: {exc.strerror or exc}") from None
    budget.left -= len(raw)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelFileError(f"{key}: not a text (UTF-8) CSV file: undecodable byte at offset {exc.start}"
                             ) from None
    times: list[float] = []
    values: list[float] = []
    row_no = 0
    try:
        for row_no, row in enumerate(csv.reader(text.splitlines()), start=1):
            if not row or all(not cell.strip() for cell in row) or row[0].lstrip().startswith("#"):
                continue
            try:
                t_k, u_k = (float(cell) for cell in row)
            except ValueError:
                if not times:  # a header row
                    continue
                raise ModelFileError(f"{key}: row {row_no}: expected two numbers, time [s] and torque [N m]"
                                     ) from None
            times.append(t_k)
            values.append(u_k)
    except csv.Error as exc:  # a NUL byte, a field beyond csv's field size limit
        raise ModelFileError(f"{key}: row {row_no + 1}: not a CSV row ({exc})") from None
    return tuple(times), tuple(values)


# -- the tables ------------------------------------------------------------------

def _scenario(path: Path, name: str, table: Any, budget: _DataBudget) -> Scenario:
    where = f"{path}: [scenario.{name}] "
    if not isinstance(table, dict):
        raise ModelFileError(f"{where}expected a table")
    _check_keys(where, table, _SCENARIO_KEYS, _SCENARIO_KEYS)
    torque = table["torque"]
    if not isinstance(torque, dict):
        raise ModelFileError(f"{where}torque = {_show(torque)}: expected an inline table {{ profile = ... }}")
    profile = torque.get("profile")
    if profile not in PROFILES:
        raise ModelFileError(f"{where}torque.profile = {_show(profile)}: expected one of {', '.join(PROFILES)}")
    _check_keys(f"{where}torque: ", torque, _TORQUE_KEYS[profile], _TORQUE_KEYS[profile])
    try:
        if profile == "table":
            times, values = _read_torque_table(path, where, torque["file"], budget)
            try:
                profile_obj = TorqueProfile("table", times=times, values=values)
            except RequestError as exc:
                raise ModelFileError(f"{where}torque.file = {_show(torque['file'], 120)}: {exc}") from None
        else:
            kwargs = {k: v for k, v in torque.items() if k != "profile"}
            for k, v in kwargs.items():
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise RequestError(f"torque {k} = {_show(v)}: expected a number")
            profile_obj = TorqueProfile(profile, **kwargs)
    except ModelFileError:
        raise
    except ValueError as exc:
        raise ModelFileError(f"{where}{exc}") from None
    t_end = _number(where, "t_end", table["t_end"])
    dt = _number(where, "dt", table["dt"])
    if dt > t_end:
        raise ModelFileError(f"{where}dt = {dt!r}: expected dt <= t_end = {t_end!r}")
    try:
        check_steps(t_end, dt)
    except ValueError as exc:
        raise ModelFileError(f"{where}{exc}") from None
    return Scenario(name=name, torque=profile_obj, t_end=t_end, dt=dt)


def _control(path: Path, name: str, table: Any) -> ControlSpec:
    where = f"{path}: [control.{name}] "
    if not isinstance(table, dict):
        raise ModelFileError(f"{where}expected a table")
    _check_keys(where, table, _CONTROL_KEYS, set())
    kwargs = dict(table)
    for key in ("sensors", "sensor_noise", "noise_std"):
        if key in kwargs:
            value = kwargs[key]
            if isinstance(value, (str, int, float)) and not isinstance(value, bool):
                value = [value]
            if not isinstance(value, list):
                raise ModelFileError(f"{where}{key} = {_show(value)}: expected a value or a list")
            kwargs[key] = tuple(value)
    if "weights" in kwargs and not isinstance(kwargs["weights"], dict):
        raise ModelFileError(f"{where}weights = {_show(kwargs['weights'])}: expected an inline table "
                             "{ tip_position = ... }")
    if "weights" in kwargs:
        kwargs["weights"] = {"torque": 1.0, **kwargs["weights"]}
    for key in ("design", "qp_solver"):
        if key in kwargs and not isinstance(kwargs[key], str):
            raise ModelFileError(f"{where}{key} = {_show(kwargs[key])}: expected a string")
    for s in kwargs.get("sensors", ()):
        if not isinstance(s, str):
            raise ModelFileError(f"{where}sensors = {_show(list(kwargs['sensors']))}: expected sensor names")
    try:
        return ControlSpec(name=name, **kwargs)
    except ModelFileError as exc:
        raise ModelFileError(f"{path}: {exc}") from None


def _tables(path: Path, data: Mapping[str, Any]) -> tuple[dict[str, Any], ...]:
    """``[arm]``, ``[mesh]``, ``[damping]``, ``[scenario]``, ``[control]`` (``{}`` if absent) and the ``[[segment]]`` list."""
    unknown = sorted(set(data) - _TABLES)
    if unknown:
        raise ModelFileError(
            f"{path}: unknown table [{unknown[0]}]: expected {', '.join(sorted(_TABLES))}"
        )
    tables = tuple(_table(str(path), data, key, required=key in ("arm", "mesh"))
                   for key in ("arm", "mesh", "damping", "scenario", "control"))
    segment_list = data.get("segment", [])
    if not isinstance(segment_list, list) or not all(isinstance(s, dict) for s in segment_list):
        raise ModelFileError(f"{path}: segment = {_show(segment_list)}: expected [[segment]] tables")
    return (*tables, segment_list)


def _arm_table(path: Path, arm_t: dict[str, Any], segment_list: list[dict[str, Any]]
               ) -> tuple[list[Segment], dict[str, float]]:
    """The beam's segments (from ``[arm]`` alone, or its ``[[segment]]`` tables) and the loads of ``[arm]``."""
    where = f"{path}: [arm] "
    required = {"name", "length", "youngs_modulus", "density"}
    if not segment_list:
        required |= {"second_moment", "area"}
    _check_keys(where, arm_t, _ARM_KEYS, required)
    _name(where, "name", arm_t["name"])
    length = _number(where, "length", arm_t["length"])
    E = _number(where, "youngs_modulus", arm_t["youngs_modulus"])
    rho = _number(where, "density", arm_t["density"])
    if segment_list:
        segments = _segments(path, arm_t, segment_list, length, E, rho)
    else:
        segments = [Segment(length=length, youngs_modulus=E,
                            second_moment=_number(where, "second_moment", arm_t["second_moment"]),
                            density=rho, area=_number(where, "area", arm_t["area"]))]
    loads = {k: _number(where, k, arm_t.get(k, 0.0), strict=False) for k in ("hub_inertia", "tip_mass", "tip_inertia")}
    return segments, loads


def _segments(path: Path, arm_t: dict[str, Any], segment_list: list[dict[str, Any]], length: float, E: float,
              rho: float) -> list[Segment]:
    """The ``[[segment]]`` tables, hub to tip (``E``, ``rho``: the ``[arm]`` defaults)."""
    both = sorted({"second_moment", "area"} & set(arm_t))
    if both:
        raise ModelFileError(
            f"{path}: [arm] {both[0]} = {_show(arm_t[both[0]])}: expected it in the [[segment]] tables only"
        )
    segments = []
    for i, seg in enumerate(segment_list, start=1):
        w = f"{path}: [[segment]] #{i} "
        _check_keys(w, seg, _SEGMENT_KEYS, {"length", "second_moment", "area"})
        segments.append(
            Segment(
                length=_number(w, "length", seg["length"]),
                youngs_modulus=_number(w, "youngs_modulus", seg.get("youngs_modulus", E)),
                second_moment=_number(w, "second_moment", seg["second_moment"]),
                density=_number(w, "density", seg.get("density", rho)),
                area=_number(w, "area", seg["area"]),
            )
        )
    total = sum(s.length for s in segments)
    if not math.isclose(total, length, rel_tol=1e-9, abs_tol=0.0):
        raise ModelFileError(
            f"{path}: [[segment]] lengths add up to {total!r} m: expected [arm] length = {length!r} m"
        )
    return segments


def _mesh(path: Path, mesh_t: dict[str, Any], n_segments: int, elements: Any, frame: Any) -> tuple[int, str, int]:
    """Elements, frame and mass quadrature of ``[mesh]`` (``elements``, ``frame``: the caller's overrides)."""
    where = f"{path}: [mesh] "
    _check_keys(where, mesh_t, _MESH_KEYS, {"elements"})
    n_el = _integer(where, "elements", mesh_t["elements"] if elements is None else elements, minimum=1)
    if n_el < n_segments:
        raise ModelFileError(
            f"{where}elements = {n_el!r}: expected at least one per segment (>= {n_segments})"
        )
    mesh_frame = mesh_t.get("frame", "chord") if frame is None else frame
    if mesh_frame not in FRAMES:
        raise ModelFileError(f"{where}frame = {_show(mesh_frame)}: expected one of {', '.join(FRAMES)}")
    return n_el, mesh_frame, _quadrature(where, mesh_t.get("mass_quadrature", 4))


def _damping(path: Path, damping_t: dict[str, Any]) -> Damping:
    where = f"{path}: [damping] "
    _check_keys(where, damping_t, _DAMPING_KEYS, set())
    ratio = damping_t.get("modal_ratio", ())
    ratio = tuple(ratio) if isinstance(ratio, list) else ((ratio,) if "modal_ratio" in damping_t else ())
    rayleigh = damping_t.get("rayleigh")
    if rayleigh is not None and not isinstance(rayleigh, list):
        raise ModelFileError(f"{where}rayleigh = {_show(rayleigh)}: expected [alpha, beta]")
    try:
        return Damping(modal_ratio=ratio, rayleigh=tuple(rayleigh) if rayleigh is not None else None)
    except ModelFileError as exc:
        raise ModelFileError(f"{path}: {exc}") from None


def load_arm(path: str | Path, *, elements: int | None = None, frame: str | None = None) -> Arm:
    """Read an arm model file.

    The file must be a regular file of at most :data:`~flexctrl.limits.MAX_MODEL_BYTES`; a data
    file it names (a torque table) must lie in the model file's own folder (after resolving ``..``
    and symbolic links; the folder of the file a symbolic link to the model points to), be a
    regular file, and all of them together hold at most :data:`~flexctrl.limits.MAX_DATA_BYTES`.

    Parameters
    ----------
    path : str or Path
        TOML model file, SI units (format in this module's docstring).
    elements : int, optional
        Overrides ``[mesh] elements``.
    frame : {"chord", "tangent"}, optional
        Overrides ``[mesh] frame``.

    Returns
    -------
    Arm
        The validated model.

    Raises
    ------
    ModelFileError
        Unreadable file, not a regular file or too large, invalid TOML, nested too deeply,
        unknown table or key, missing key, wrong type, out-of-range value, a name or string too
        long, segments that do not add up to the length, or a data file outside the model's folder.
    """
    expect_type("load_arm(path)", path, (str, Path))
    path = Path(path)
    data = _parse(path, _read_text(path))
    arm_t, mesh_t, damping_t, scenario_t, control_t, segment_list = _tables(path, data)
    segments, loads = _arm_table(path, arm_t, segment_list)
    n_el, mesh_frame, quadrature = _mesh(path, mesh_t, len(segments), elements, frame)
    damping = _damping(path, damping_t)
    budget = _DataBudget()
    scenarios = {name: _scenario(path, name, table, budget) for name, table in scenario_t.items()}
    controls = {name: _control(path, name, table) for name, table in control_t.items()}
    try:
        return Arm(
            name=arm_t["name"],
            segments=tuple(segments),
            elements=n_el,
            frame=mesh_frame,
            mass_quadrature=quadrature,
            damping=damping,
            scenarios=scenarios,
            controls=controls,
            source=str(path),
            **loads,
        )
    except ModelFileError as exc:
        raise ModelFileError(f"{path}: {exc}") from None
