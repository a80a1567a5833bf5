"""Work budgets: a request whose size would exhaust memory or time is refused before any heavy work.

Each check estimates the size a request implies from its parameters alone
(steps of a time grid, DOFs of a mesh, intervals of a plan) and raises a
:class:`ValueError` naming the parameter (or, from the command line, the
option or model-file key), the implied size and the limit.  The limits are
documented in ``docs/model-file.md``; they sit far above every bundled use
and well below what a 2-core, few-GB machine can do in minutes.
"""

from __future__ import annotations

import math
import warnings
from .errors import RequestError

__all__ = [
    "PLAN_TORQUE_MAX",
    "MAX_DATA_BYTES",
    "MAX_ELEMENTS",
    "MAX_INTERVALS",
    "MAX_KEY_PARTS",
    "MAX_MODEL_BYTES",
    "MAX_NAME_CHARS",
    "MAX_NESTING",
    "MAX_OUTPUT_BYTES",
    "MAX_QUADRATURE",
    "MAX_STEPS",
    "MAX_STRING_CHARS",
    "MIN_QUADRATURE",
    "ROUNDOFF_ELEMENTS",
    "check_elements",
    "check_intervals",
    "check_move_time",
    "check_replay",
    "check_steps",
    "rigid_move_time",
]

MAX_STEPS = 10**7
"""Largest time grid of one run [steps]."""

MAX_OUTPUT_BYTES = 4 * 2**30
"""Largest recorded history of one run [bytes] (float64 rows × steps)."""

MAX_ELEMENTS = 20_000
"""Largest mesh: above it round-off (cond K ~ N⁴) leaves the first frequency off by more than 1e-2."""

ROUNDOFF_ELEMENTS = 1_000
"""Meshes above this warn: round-off, not truncation, then dominates the first frequencies (>= 1e-7)."""

MIN_QUADRATURE = 4
"""Gauss points the Hermite element mass needs (its integrand is of degree 6)."""

MAX_QUADRATURE = 32
"""More Gauss points than this add nothing (4 already integrate the mass exactly)."""

MAX_INTERVALS = 5_000
"""Largest number of held-torque intervals of a plan (IPOPT's problem grows with it)."""

MAX_MODEL_BYTES = 2**18
"""Largest model file [bytes]: the bundled ones are under 4 KiB; tomllib parses 256 KiB in 0.1-0.6 s."""

MAX_DATA_BYTES = 16 * 2**20
"""Largest total of the data files (torque tables) one model file names [bytes]: about 10⁶ rows, parsed in ~1 s."""

MAX_NAME_CHARS = 200
"""Longest name (``[arm] name``, a table key such as ``[scenario.NAME]``) [characters]: names become plot titles and file labels."""

MAX_STRING_CHARS = 4096
"""Longest other string of a model file (a data file's path: Linux's PATH_MAX) [characters]."""

MAX_KEY_PARTS = 32
"""Most parts of a dotted TOML key (tomllib parses an n-part key in O(n²) time: 4000 parts take a second,
the parts a 256 KiB file can hold, minutes); the format needs 3."""

MAX_NESTING = 8
"""Deepest nesting of tables and arrays in a model file (the format itself needs 3: ``[control.NAME] roll_off``)."""


def _bytes(n: float) -> str:
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.0f} B"


def _g(x: float) -> str:
    try:
        return f"{x:.3g}"
    except OverflowError:  # an integer beyond float64
        return f"~1e+{len(str(abs(int(x)))) - 1}"


def _named(name: str, value: object) -> str:
    """``--option value`` for a command-line option, ``key = value`` otherwise (an integer of many digits: its length)."""
    if isinstance(value, int) and abs(value) > 10**30:
        value = f"an integer of {len(str(abs(value)))} digits"
    return f"{name} {value}" if name.startswith("--") else f"{name} = {value}"


def check_steps(t_end: float, dt: float, *, rows: int = 8, dt_name: str = "dt", t_end_name: str = "t_end",
                advice: str | None = None, limit: int = MAX_STEPS) -> int:
    """Refuse a time grid longer than :data:`MAX_STEPS` or whose history exceeds :data:`MAX_OUTPUT_BYTES`.

    Parameters
    ----------
    t_end, dt : float
        Final time and step [s] (both finite and > 0).
    rows : int
        Recorded float64 histories per step (outputs, torque, states).
    dt_name, t_end_name : str
        How the message names the two (a parameter, an option or a model-file key).
    advice : str, optional
        What to change (default: a larger ``dt_name`` or a shorter ``t_end_name``).
    limit : int
        Largest number of steps.

    Returns
    -------
    int
        The number of steps, ``ceil(t_end / dt)`` (0 when either time is not
        a finite positive number: the caller's own check refuses those).

    Raises
    ------
    ValueError
        Above either limit.
    """
    try:
        t_end, dt = float(t_end), float(dt)
    except (TypeError, ValueError):
        return 0
    if not (math.isfinite(t_end) and math.isfinite(dt) and t_end > 0 and dt > 0):
        return 0
    steps = t_end / dt
    size = steps * max(rows, 1) * 8
    if steps > limit or size > MAX_OUTPUT_BYTES:
        advice = advice or f"use a larger {dt_name} or a shorter {t_end_name}"
        raise RequestError(
            f"{dt_name} {_g(dt)} with {t_end_name} {_g(t_end)} s is {_g(steps)} steps ({_bytes(size)} of outputs); "
            f"the limit is {_g(limit)} steps and {_bytes(MAX_OUTPUT_BYTES)}: {advice}"
        )
    return max(1, math.ceil(steps - 1e-9))


def check_elements(elements: int, *, name: str = "elements", warn: bool = True) -> None:
    """Refuse a mesh above :data:`MAX_ELEMENTS`; warn above :data:`ROUNDOFF_ELEMENTS`.

    Raises
    ------
    ValueError
        Above the limit.
    """
    if elements > MAX_ELEMENTS:
        raise RequestError(
            f"{_named(name, elements)} is {_g(2 * elements + 1)} DOFs; the limit is {MAX_ELEMENTS} elements "
            f"(round-off, cond(K) ~ N^4, already moves the first frequency by ~1e-3 at 1e4): use fewer elements"
        )
    if warn and elements > ROUNDOFF_ELEMENTS:
        warnings.warn(
            f"{_named(name, elements)}: above {ROUNDOFF_ELEMENTS} elements round-off (cond(K) ~ N^4) dominates "
            f"the first frequencies' error (1e-7 at 1e3, 1e-3 at 1e4); 32-256 elements converge them to ~1e-8",
            RuntimeWarning, stacklevel=3)


def check_intervals(intervals: int, n_states: int, *, free_time: bool, hold: str = "linear",
                    name: str = "intervals", n_modes_name: str = "n_modes") -> None:
    """Refuse a plan with more intervals than :data:`MAX_INTERVALS`, or too few to meet its end conditions.

    A rest-to-rest move has ``n_states`` terminal conditions (rigid mode and
    each kept mode, position and rate).  Its unknowns are the torques: one
    per interval (``hold="zero"``) or one per inner node (``hold="linear"``,
    zero at both ends: ``intervals - 1``), plus the duration if it is free.
    With fewer unknowns than conditions IPOPT stops at
    ``Not_Enough_Degrees_Of_Freedom`` and reports an uninitialised iteration
    count (measured: exactly below this count, for both holds).

    Raises
    ------
    ValueError
        Above :data:`MAX_INTERVALS`, or fewer unknowns than end conditions.
    """
    if intervals > MAX_INTERVALS:
        raise RequestError(f"{_named(name, intervals)}: the limit is {MAX_INTERVALS} intervals: use fewer")
    linear = hold == "linear"
    needed = n_states - (1 if free_time else 0) + (1 if linear else 0)
    if intervals < needed:
        unknowns = "one torque per inner node, zero at both ends" if linear else "one torque each"
        raise RequestError(
            f"{_named(name, intervals)}: a rest-to-rest plan of {n_states // 2 - 1} modes has {n_states} end "
            f"conditions, so it needs at least {needed} intervals ({unknowns}"
            f"{', plus the free duration' if free_time else ''}): use more intervals or a smaller {n_modes_name}"
        )


#: Torque bound of a planned move when the request names none [N m] (``plan``, ``sweep --design plan``,
#: the demo): the paper's arm then moves 0.5 rad in about 2.7 s, as a rigid bang-bang.
PLAN_TORQUE_MAX = 0.5


def rigid_move_time(angle: float, inertia: float, torque_max: float) -> float:
    """Shortest rest-to-rest time of a rigid arm, the bang-bang ``2 √(|angle| I_O / τ_max)`` [s]."""
    return 2 * math.sqrt(abs(angle) * inertia / torque_max)


def check_move_time(target: float, torque_max: float, inertia: float, t_end: float, *, target_name: str = "target",
                    torque_name: str = "torque_max", t_end_name: str = "t_end") -> float:
    """Refuse a move that even a rigid arm cannot finish within the run.

    Parameters
    ----------
    target : float
        Target angle [rad].
    torque_max : float
        Actuator limit [N m], > 0.
    inertia : float
        Hub-axis inertia ``I_O`` [kg m²].
    t_end : float
        Simulated time [s].

    Returns
    -------
    float
        The rigid bang-bang time [s].

    Raises
    ------
    ValueError
        If the rigid bang-bang time exceeds ``t_end``.
    """
    T = rigid_move_time(target, inertia, torque_max)
    if T > t_end:
        raise RequestError(
            f"{target_name} {target:g} rad with {torque_name} {torque_max:g} N m needs {T:.4g} s even for a rigid "
            f"arm (bang-bang, I_O = {inertia:.4g} kg m^2), longer than {t_end_name} = {t_end:g} s: use a longer "
            f"{t_end_name}, a larger {torque_name} or a smaller {target_name}"
        )
    return T


def check_replay(duration: float, first_omega: float, *, dt: float = 1e-5, duration_name: str = "final_time",
                 limit: int = MAX_STEPS) -> int:
    """Refuse a plan whose replays (the move, its ZV/ZVD versions, 2 s of rest) would exceed :data:`MAX_STEPS`.

    Parameters
    ----------
    duration : float
        Move duration [s] (for a free-time plan, the rigid bang-bang time: a lower bound).
    first_omega : float
        First flexible frequency [rad/s]: ZVD shaping lengthens the move by its period.
    dt : float
        Replay step [s].

    Returns
    -------
    int
        Steps of each replay.
    """
    t_end = duration + 2 * math.pi / first_omega + 2.0
    steps = t_end / dt
    if not steps <= limit:
        raise RequestError(
            f"{duration_name}: a move of {duration:.4g} s is replayed (with its ZVD version and 2 s at rest) over "
            f"{t_end:.4g} s at dt = {dt:g} s, {steps:.3g} steps ({_bytes(steps * 12 * 8)} of outputs); the limit is "
            f"{limit:.3g} steps: ask for a shorter move")
    return math.ceil(steps)
