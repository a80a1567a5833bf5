"""What a robustness sweep varies and how: the ``--vary`` grammar, the samples, and a sample applied to the arm.

A sweep perturbs the physics of the nominal arm — a material constant
(``arm.youngs_modulus``), the payload (``arm.tip_mass``), the modal damping,
the mesh — or the controller's side of the loop (its clock
``control.sample_time``, a measurement ``control.delay`` in samples, the
torque bound, the sensor noise), each named by its model-file table and key
(:data:`SWEEP_KEYS`).  One ``--vary`` spec is a grid (``KEY=LO:HI:N``, linear
or ``:log``) or a distribution (``KEY=normal:MEAN:STD``,
``KEY=uniform:LO:HI``); the samples are made up front from the specs and the
seed (:func:`grid_samples`, :func:`monte_carlo_samples`), so a result never
depends on how the work is scheduled.  :func:`perturb` applies one sample to
the nominal arm and control spec, validated as the model loader validates a
file; :func:`check_varies` refuses specs that could not run, before anything
starts, and the sample count (:data:`MAX_SAMPLES`) is refused from the
product of the grids' sizes before any point is made.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from ._validate import whole_number
from .errors import RequestError
from .model import Arm, ControlSpec, Damping, ModelFileError

__all__ = [
    "MAX_SAMPLES",
    "SWEEP_KEYS",
    "SweepKey",
    "Vary",
    "check_varies",
    "grid_samples",
    "monte_carlo_samples",
    "parse_vary",
    "perturb",
    "sample_count",
]


@dataclass(frozen=True)
class SweepKey:
    """A quantity a sweep can vary.

    Attributes
    ----------
    name : str
        ``table.key`` as in the model file (``control.*``: the controller side).
    unit : str
        SI unit, for labels.
    integer : bool
        Whole numbers only (grids of whole numbers; no Monte Carlo).
    """

    name: str
    unit: str
    integer: bool = False

    @property
    def controller_side(self) -> bool:
        """A quantity of the control loop, not of the arm."""
        return self.name.startswith("control.")


#: Every key a sweep can vary, by name.
SWEEP_KEYS: Mapping[str, SweepKey] = MappingProxyType({k.name: k for k in (
    SweepKey("arm.length", "m"),
    SweepKey("arm.youngs_modulus", "Pa"),
    SweepKey("arm.second_moment", "m^4"),
    SweepKey("arm.density", "kg/m^3"),
    SweepKey("arm.area", "m^2"),
    SweepKey("arm.hub_inertia", "kg m^2"),
    SweepKey("arm.tip_mass", "kg"),
    SweepKey("arm.tip_inertia", "kg m^2"),
    SweepKey("mesh.elements", "", integer=True),
    SweepKey("mesh.mass_quadrature", "", integer=True),
    SweepKey("damping.modal_ratio", ""),
    SweepKey("control.sample_time", "s"),
    SweepKey("control.torque_max", "N m"),
    SweepKey("control.delay", "samples", integer=True),
    SweepKey("control.noise_std", "sensor units"),
)})

# [arm] keys every segment takes, and those of a uniform arm's only segment
_SEGMENT_FIELDS = {"youngs_modulus", "density"}
_UNIFORM_FIELDS = {"length", "second_moment", "area"}

_FORMS = "KEY=LO:HI:N, KEY=LO:HI:N:log, KEY=normal:MEAN:STD or KEY=uniform:LO:HI"

#: Most samples one sweep takes (a row each; ~0.1 core-second each on a 32-element arm).
MAX_SAMPLES = 10**6

# a normal draw beyond MEAN +- 40 STD has probability ~1e-350: the spec's values stay finite below this
_NORMAL_REACH = 40.0


def _check_count(n: int, what: str) -> None:
    if n > MAX_SAMPLES:
        raise RequestError(f"sweep: {what} = {n:.3g} samples: expected at most {MAX_SAMPLES} (split the sweep)")


@dataclass(frozen=True)
class Vary:
    """How one key varies: a grid or a distribution.

    Attributes
    ----------
    key : str
        A name in :data:`SWEEP_KEYS`.
    kind : {"linear", "log", "normal", "uniform"}
    a, b : float
        ``LO, HI`` (grids, uniform) or ``MEAN, STD`` (normal).
    n : int or None
        Grid points (grids only).
    """

    key: str
    kind: str
    a: float
    b: float
    n: int | None = None

    @property
    def is_grid(self) -> bool:
        """A grid (else a distribution for Monte Carlo)."""
        return self.kind in ("linear", "log")

    def points(self) -> np.ndarray:
        """The grid's values, shape (n,) (whole-number keys: rounded to the nearest whole number)."""
        if self.kind == "log":
            values = np.geomspace(self.a, self.b, self.n)
        else:
            values = np.linspace(self.a, self.b, self.n)
        if SWEEP_KEYS[self.key].integer:
            return np.rint(values)
        # to 15 significant digits: 0:1.2:7 is 0.2, 0.4, 0.8, 1.0 as written, not linspace's 0.39999999999999997
        return np.array([float(f"{v:.15g}") for v in values])


def _spec_number(text: str, spec: str, what: str) -> float:
    try:
        value = float(what)
    except ValueError:
        raise RequestError(f"--vary {spec!r:.80}: {text} = {what!r:.40}: expected a number") from None
    if not math.isfinite(value):
        raise RequestError(f"--vary {spec!r:.80}: {text} = {what!r:.40}: expected a finite number")
    return value


def _parse_distribution(spec: str, key: str, fields: list[str]) -> Vary:
    if len(fields) != 3:
        raise RequestError(f"--vary {spec!r:.80}: expected {key}={fields[0]}:"
                           f"{'MEAN:STD' if fields[0] == 'normal' else 'LO:HI'}")
    names = ("MEAN", "STD") if fields[0] == "normal" else ("LO", "HI")
    a, b = (_spec_number(n, spec, f) for n, f in zip(names, fields[1:]))
    if fields[0] == "normal":
        if b < 0:
            raise RequestError(f"--vary {spec!r:.80}: STD = {b:g}: expected a standard deviation >= 0")
        if not math.isfinite(abs(a) + _NORMAL_REACH * b):
            raise RequestError(f"--vary {spec!r:.80}: MEAN = {a:g}, STD = {b:g}: expected |MEAN| + "
                               f"{_NORMAL_REACH:g} STD finite (draws would overflow)")
    else:
        if a > b:
            raise RequestError(f"--vary {spec!r:.80}: LO = {a:g} > HI = {b:g}: expected LO <= HI")
        if not math.isfinite(b - a):
            raise RequestError(f"--vary {spec!r:.80}: HI - LO overflows: expected a finite range")
    if SWEEP_KEYS[key].integer:
        raise RequestError(f"--vary {spec!r:.80}: {key} takes whole numbers: expected a grid {key}=LO:HI:N")
    return Vary(key, fields[0], a, b)


def _parse_grid(spec: str, key: str, fields: list[str]) -> Vary:
    if len(fields) not in (3, 4) or (len(fields) == 4 and fields[3] != "log"):
        raise RequestError(f"--vary {spec!r:.80}: expected {_FORMS}")
    lo, hi = (_spec_number(n, spec, f) for n, f in zip(("LO", "HI"), fields[:2]))
    try:
        n = int(fields[2])
    except ValueError:
        raise RequestError(f"--vary {spec!r:.80}: N = {fields[2]!r:.40}: expected a whole number of points "
                           ">= 1") from None
    if n < 1:
        raise RequestError(f"--vary {spec!r:.80}: N = {n}: expected a whole number of points >= 1")
    if n > MAX_SAMPLES:  # before a single point is made
        raise RequestError(f"--vary {spec!r:.80}: N = {n:.3g}: expected at most {MAX_SAMPLES} points "
                           "(the sample limit of one sweep; split the sweep)")
    if lo > hi:
        raise RequestError(f"--vary {spec!r:.80}: LO = {lo:g} > HI = {hi:g}: expected LO <= HI")
    kind = "log" if len(fields) == 4 else "linear"
    if kind == "log" and lo <= 0:
        raise RequestError(f"--vary {spec!r:.80}: LO = {lo:g}: a log grid expects LO > 0")
    if kind == "linear" and not math.isfinite(hi - lo):
        raise RequestError(f"--vary {spec!r:.80}: HI - LO overflows: expected a finite range")
    vary = Vary(key, kind, lo, hi, n)
    if SWEEP_KEYS[key].integer:
        raw = np.geomspace(lo, hi, n) if kind == "log" else np.linspace(lo, hi, n)
        if np.any(np.abs(raw - np.rint(raw)) > 1e-9 * np.maximum(1.0, np.abs(raw))):
            shown = ", ".join(f"{v:g}" for v in raw[:8]) + (", ..." if n > 8 else "")
            raise RequestError(f"--vary {spec!r:.80}: {key} takes whole numbers: expected LO, HI and N that give "
                               f"whole-number points (got {shown})")
    return vary


def parse_vary(spec: str) -> Vary:
    """Parse one ``--vary`` spec.

    Parameters
    ----------
    spec : str
        ``KEY=LO:HI:N`` (N points, linear), ``KEY=LO:HI:N:log``,
        ``KEY=normal:MEAN:STD`` or ``KEY=uniform:LO:HI``.

    Returns
    -------
    Vary

    Raises
    ------
    RequestError
        Not a string, unknown key, non-numeric or non-finite field, ``LO > HI``,
        ``N < 1`` or ``N >`` :data:`MAX_SAMPLES`, ``STD < 0``, a log grid
        through 0, a range that overflows, or a non-integral grid of a
        whole-number key.
    """
    if not isinstance(spec, str):
        raise RequestError(f"--vary {spec!r:.60}: expected a string {_FORMS}")
    key, sep, rest = spec.partition("=")
    key = key.strip()
    if not sep or not key:
        raise RequestError(f"--vary {spec!r:.80}: expected {_FORMS}")
    if key not in SWEEP_KEYS:
        raise RequestError(f"--vary {spec!r:.80}: unknown key {key!r:.40}: expected one of {', '.join(SWEEP_KEYS)}")
    fields = [f.strip() for f in rest.split(":")]
    if fields[0] in ("normal", "uniform"):
        return _parse_distribution(spec, key, fields)
    return _parse_grid(spec, key, fields)


def sample_count(varies: Sequence[Vary], samples: int | None = None) -> int:
    """How many samples the specs make, refused beyond :data:`MAX_SAMPLES` before any is made.

    Parameters
    ----------
    varies : sequence of Vary
    samples : int, optional
        Monte Carlo draws (``None``: the grid's product of point counts).

    Returns
    -------
    int

    Raises
    ------
    RequestError
        More than :data:`MAX_SAMPLES` samples.
    """
    if samples is not None:
        n = whole_number("samples", samples, 1, what="a whole number of samples >= 1")
        _check_count(n, "--samples")
        return n
    grids = [v for v in varies if v.is_grid]
    n = math.prod(v.n for v in grids)
    _check_count(n, "grid " + " x ".join(str(v.n) for v in grids))
    return n


def grid_samples(varies: Sequence[Vary]) -> list[dict[str, float]]:
    """Every combination of the grids' points, the first key varying slowest.

    Parameters
    ----------
    varies : sequence of Vary
        Grids, distinct keys.

    Returns
    -------
    list of dict
        One ``{key: value}`` per sample, in sample-id order.
    """
    sample_count(varies)
    axes = [v.points().tolist() for v in varies]
    return [dict(zip((v.key for v in varies), combo)) for combo in itertools.product(*axes)]


def monte_carlo_samples(varies: Sequence[Vary], n: int, seed: int) -> list[dict[str, float]]:
    """``n`` independent draws, made up front from ``seed`` (key by key, in order).

    Parameters
    ----------
    varies : sequence of Vary
        Distributions, distinct keys.
    n : int
        Samples, >= 1.
    seed : int
        Seed of :func:`numpy.random.default_rng`, >= 0.

    Returns
    -------
    list of dict
        One ``{key: value}`` per sample, in sample-id order.

    Raises
    ------
    RequestError
        ``n`` not a whole number in 1 … :data:`MAX_SAMPLES`, ``seed`` not a whole number >= 0.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise RequestError(f"samples = {n!r:.40}: expected a whole number >= 1")
    n = sample_count(varies, int(n))
    seed = whole_number("seed", seed, 0, what="a whole number >= 0 (the Monte Carlo seed, --seed)")
    rng = np.random.default_rng(seed)
    columns = {}
    for v in varies:
        columns[v.key] = rng.normal(v.a, v.b, n) if v.kind == "normal" else rng.uniform(v.a, v.b, n)
    return [{k: float(col[i]) for k, col in columns.items()} for i in range(n)]


def _apply_sample_time(spec: ControlSpec, changes: dict) -> None:
    """A new controller period also shortens the integration step, if need be, to divide it."""
    Ts = changes.get("sample_time")
    if Ts is not None and Ts > 0:
        n_sub = round(Ts / spec.dt)
        if n_sub < 1 or abs(n_sub * spec.dt - Ts) > 1e-9 * Ts:
            changes["dt"] = Ts / math.ceil(Ts / spec.dt - 1e-9)


def perturb(arm: Arm, spec: ControlSpec | None, values: Mapping[str, float]) -> tuple[Arm, ControlSpec | None]:
    """The arm and control spec with some keys set, validated as the model loader validates them.

    Parameters
    ----------
    arm : Arm
        Nominal arm.
    spec : ControlSpec or None
        Nominal control spec (``None`` for a plan: then no ``control.*`` key).
    values : mapping of str to float
        ``{key: value}``, keys from :data:`SWEEP_KEYS`.  ``arm.youngs_modulus``
        and ``arm.density`` set every segment; ``arm.length``,
        ``arm.second_moment``, ``arm.area`` need a uniform arm;
        ``damping.modal_ratio`` replaces the model's damping by that ratio on
        every mode; ``control.sample_time`` also shortens the integration step,
        if need be, to divide the new period.

    Returns
    -------
    arm : Arm
    spec : ControlSpec or None

    Raises
    ------
    ModelFileError
        A value the model file would refuse, or a key that does not apply.
    """
    arm_changes: dict = {}
    segment_changes: dict = {}
    spec_changes: dict = {}
    for key, value in values.items():
        table, name = key.split(".")
        if SWEEP_KEYS[key].integer:
            if value != round(value):
                raise ModelFileError(f"{key} = {value!r}: expected a whole number")
            value = int(round(value))
        if table == "arm" and name in _SEGMENT_FIELDS | _UNIFORM_FIELDS:
            if name in _UNIFORM_FIELDS and len(arm.segments) > 1:
                raise ModelFileError(f"{key}: this arm has {len(arm.segments)} [[segment]] tables: "
                                     "expected a uniform arm (vary arm.youngs_modulus or arm.density instead)")
            segment_changes[name] = value
        elif table in ("arm", "mesh"):
            arm_changes[name] = value
        elif table == "damping":
            arm_changes["damping"] = Damping(modal_ratio=(value,))
        elif spec is None:
            raise ModelFileError(f"{key}: a controller quantity: expected arm.*, mesh.* or damping.* for a plan")
        elif name == "noise_std":
            spec_changes[name] = (value,)
        else:
            spec_changes[name] = value
    if segment_changes:
        arm_changes["segments"] = tuple(dataclasses.replace(s, **segment_changes) for s in arm.segments)
    if arm_changes:
        arm = dataclasses.replace(arm, **arm_changes)
    if spec_changes:
        _apply_sample_time(spec, spec_changes)
        spec = dataclasses.replace(spec, **spec_changes)
    return arm, spec


def check_varies(arm: Arm, spec: ControlSpec | None, varies: Sequence[Vary]) -> None:
    """Refuse specs that could not run, before anything starts.

    The grid's sample count is refused first, from the product of the point
    counts alone (:data:`MAX_SAMPLES`).  Then every grid point, a uniform
    distribution's bounds and a normal's mean are applied alone to the nominal
    model (Monte Carlo draws beyond them are checked per sample and fail as
    rows).

    Raises
    ------
    RequestError
        Too many samples, a repeated key, a value the model loader refuses, a
        key that does not apply.
    """
    seen = set()
    for v in varies:
        if v.key in seen:
            raise RequestError(f"--vary {v.key}: given twice: expected each key once")
        seen.add(v.key)
    sample_count(varies)
    for v in varies:
        probe = v.points().tolist() if v.is_grid else ([v.a] if v.kind == "normal" else [v.a, v.b])
        for value in dict.fromkeys(probe):
            try:
                perturb(arm, spec, {v.key: value})
            except ModelFileError as exc:
                raise RequestError(f"--vary {v.key}: {exc}") from None
