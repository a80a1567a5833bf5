"""Identification: the arm's physical parameters from a measured record, with how well the data pin them.

No real link matches its datasheet: the clamp is less stiff than the beam
formula, the payload was never weighed, the damping is whatever the joints
give.  The measured torque τ(t) and the sensors' histories fix them.  The
linear FE model ``M(p) q̈ + C(p) q̇ + K(p) q = B τ`` is simulated under the
measured torque (held between samples, as an amplifier holds a command, or
``torque_hold="linear"``: straight lines between them, a sampled continuous
torque) and its outputs, plus a constant offset per channel (an encoder's
zero), are fitted to the measured ones by nonlinear least squares in the
parameters ``p`` (output error; :func:`scipy.optimize.least_squares`).  E and
the density are fitted in logarithms (a step is relative); the tip mass, the
inertias and the damping in their value, bounded below by 0, so that a payload
that is not there or an undamped mode is reached and reported at its bound
(a search in the logarithm stops 100 times below its start).  Damping is
classical, so the model propagates exactly, mode by mode, in its complete
modal basis: each mode's exact flow over a sample is a second-order
recurrence (:func:`scipy.signal.lfilter`), no integration error at any sample
rate.

Uncertainty is the linearised one: with ``J`` the Jacobian of the residuals
(each channel weighted by its own residual scatter) at the optimum and
``σ²`` the residual variance, ``cov = σ² (JᵀJ)⁻¹``; intervals are 95 % in the
fitted coordinate (log-normal for E and density; cut at 0, and one-sided
``[0, 1.645 σ]`` at the bound, for the others).  Where the residual is not
the sensors' noise but structure the model does not explain (a Newmark
record's own integration error, an unmodelled effect), those intervals are
widened to the batch-means ("cluster-robust") errors over 10 time blocks and
a warning says so.  A combination the record cannot see (a near-singular
``JᵀJ``, a correlation near ±1, a parameter whose interval spans more than
its own value) is named in :attr:`Identification.warnings`, never presented
as known.

A second, independent route (:func:`era_modes`): the eigensystem realisation
(python-control's ``eigensys_realization``) of the record's free decay after
the torque ends gives the natural frequencies and damping ratios with no
model at all; :func:`identify` compares them with the fitted model's.

What a user takes away (``flexctrl identify --out``): :func:`updated_model_text` (the model file with the
fitted values in place and their intervals in comments, parsed back and checked), :func:`modes_table`
(the first modes before and after) and :func:`robust_ranges` / :func:`robust_option` (the 95 % intervals as
``control --certify --robust KEY=LO:HI``).
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal

from ._validate import whole_number
from .errors import RequestError
from .fe import FEModel, assemble
from .measurements import Measurements
from .modal import modal_analysis
from .model import Arm, Damping, ModelFileError

__all__ = ["FIT_KEYS", "Identification", "ModalEstimate", "ModeFit", "compare_routes", "era_modes", "fit_modes",
           "identify",
           "modes_table", "propagate",
           "robust_option", "robust_ranges", "updated_model_text"]

#: Parameters :func:`identify` can fit (``damping.modal_ratio[k]``: the ratio of flexible mode k = 1, 2, ...;
#: the last one fitted applies to the higher modes, as in a model file).
FIT_KEYS = ("arm.youngs_modulus", "arm.density", "arm.hub_inertia", "arm.tip_mass", "arm.tip_inertia",
            "damping.modal_ratio", "damping.modal_ratio[k]", "damping.rayleigh_alpha", "damping.rayleigh_beta")
_MODE_KEY = re.compile(r"^damping\.modal_ratio\[([1-9][0-9]*)\]$")
_Z95 = 1.959963984540054
#: Correlation beyond which two fitted parameters are reported as not separable.
CORRELATION_LIMIT = 0.99
#: Largest standard deviation of a log-parameter (a factor e^±0.5) still reported as identified; for a key fitted
#: in its value, the largest standard deviation relative to the larger of its value and its start.
LOG_STD_LIMIT = 0.5


@dataclass(frozen=True, eq=False)
class ModalEstimate:
    """Natural frequencies and damping ratios of the flexible modes from the frequency route (ERA).

    Attributes
    ----------
    frequencies_rad_s : ndarray, shape (k,)
        Natural frequencies [rad/s], ascending.
    damping_ratios : ndarray, shape (k,)
        Damping ratios [-].
    channel : str
        The channel realised.
    t_start : float
        Start of the free decay used [s].
    order : int
        Order of the realisation.
    """

    frequencies_rad_s: np.ndarray
    damping_ratios: np.ndarray
    channel: str
    t_start: float
    order: int


@dataclass(frozen=True, eq=False)
class Identification:
    """The result of :func:`identify`.

    Attributes
    ----------
    keys : tuple of str
        Fitted parameters, in order.
    values, std : ndarray, shape (p,)
        Fitted values and their standard errors (SI units of each key).
    ci95 : ndarray, shape (p, 2)
        95 % intervals ``[lo, hi]``: log-normal for :data:`LOG_KEYS`; ``value ± 1.96 std`` cut at 0 for the
        others, one-sided ``[0, 1.645 std]`` for a key at its bound 0 (named in ``at_bound``).
    initial : ndarray, shape (p,)
        Values the fit started from.
    correlation : ndarray, shape (p, p)
        Correlation matrix of the fitted coordinates (log for :data:`LOG_KEYS`, else the value).
    offsets : mapping of str to float
        Fitted constant sensor offset of each channel (its unit).
    fit_rms : mapping of str to float
        RMS residual of each channel after the fit (its unit).
    warnings : tuple of str
        Identifiability warnings (empty when every parameter is pinned by the data).
    arm : Arm
        The arm with the fitted values.
    frequencies_rad_s : mapping of str to ndarray
        ``before`` (the given arm), ``after`` (the fitted arm): first flexible frequencies [rad/s];
        ``measured``: the frequency route's (empty if it did not run).
    damping_ratios : mapping of str to ndarray
        The same for the damping ratios [-].
    era : ModalEstimate or None
        The frequency route's estimate.
    disagreements : tuple of str
        Where the two routes disagree: by more than 0.5 % in a frequency, or in a fitted parameter by more
        than :data:`ROUTE_TOLERANCE`.
    cost_evaluations : int
        Model simulations run.
    wall_time_s : float
        Wall-clock time [s].
    mode_fit : ModeFit or None
        The fitted keys from the frequency route's modes alone (:func:`fit_modes`), started from the same
        values as the time-domain fit.
    bootstrap_std : ndarray, shape (p,), or None
        Standard errors by the residual bootstrap (NaN if it was not run), to compare with ``std``.
    channels : mapping of str to tuple of ndarray
        Per channel ``(times [s], measured, fitted)``, shape (n,) each; ``fitted`` includes the fitted offset.
    at_bound : tuple of str
        Keys fitted at their lower bound 0 (the record asks for a negative value or for none).
    torque_hold : str
        How the torque was read between its samples (``zoh`` or ``linear``).
    """

    keys: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    ci95: np.ndarray
    initial: np.ndarray
    correlation: np.ndarray
    offsets: Mapping[str, float]
    fit_rms: Mapping[str, float]
    warnings: tuple[str, ...]
    arm: Arm
    frequencies_rad_s: Mapping[str, np.ndarray]
    damping_ratios: Mapping[str, np.ndarray]
    era: ModalEstimate | None
    disagreements: tuple[str, ...]
    cost_evaluations: int
    wall_time_s: float
    bootstrap_std: np.ndarray | None = None
    mode_fit: "ModeFit | None" = None
    at_bound: tuple[str, ...] = ()
    torque_hold: str = "zoh"
    channels: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = dataclasses.field(
        default_factory=lambda: MappingProxyType({}))

    @property
    def parameters(self) -> dict[str, dict]:
        """``{key: {"value", "std", "ci95": [lo, hi], "bootstrap_std", "at_bound"}}`` (the ``--json`` block)."""
        boot = self.bootstrap_std if self.bootstrap_std is not None else np.full(len(self.keys), np.nan)
        return {k: {"value": float(v), "std": float(s), "ci95": [float(lo), float(hi)], "bootstrap_std": float(b),
                    "at_bound": k in self.at_bound}
                for k, v, s, (lo, hi), b in zip(self.keys, self.values, self.std, self.ci95, boot)}

    def summary(self) -> dict:
        """The issue's ``--json`` keys: ``parameters``, ``frequencies_rad_s`` and ``damping_ratios`` (``before``,
        ``after``, ``measured``), ``offsets``, ``warnings``, ``disagreements``, ``fit_rms``, and ``robust``
        (``{key: [lo, hi]}``, :func:`robust_ranges`) with ``robust_option`` (the same as ``control --certify``
        options); an infinite interval end stays ``inf``: pass through :func:`flexctrl._io.strict_json`."""
        ranges = robust_ranges(self)
        return {"parameters": self.parameters,
                "frequencies_rad_s": {k: v.tolist() for k, v in self.frequencies_rad_s.items()},
                "damping_ratios": {k: v.tolist() for k, v in self.damping_ratios.items()},
                "offsets": dict(self.offsets), "warnings": list(self.warnings),
                "disagreements": list(self.disagreements), "fit_rms": dict(self.fit_rms),
                "robust": {k: list(v) for k, v in ranges.items()}, "robust_option": robust_option(ranges),
                "torque_hold": self.torque_hold,
                "frequency_route": ({k: float(v) for k, v in zip(self.mode_fit.keys, self.mode_fit.values)}
                                    if self.mode_fit is not None else {})}


# -- the model: parameters -> arm -> outputs --------------------------------------------------------------------

def _check_keys(arm: Arm, fit: Sequence[str]) -> tuple[str, ...]:
    keys = (fit,) if isinstance(fit, str) else tuple(fit)
    if not keys:
        raise RequestError("fit = (): expected at least one key of " + ", ".join(FIT_KEYS))
    for key in keys:
        if key not in FIT_KEYS and not _MODE_KEY.match(str(key)):
            raise RequestError(f"fit key {key!r}: expected one of {', '.join(FIT_KEYS)}")
    if len(set(keys)) != len(keys):
        raise RequestError(f"fit = {list(keys)!r}: a key appears twice")
    modes = sorted(int(_MODE_KEY.match(k).group(1)) for k in keys if _MODE_KEY.match(k))
    modal = "damping.modal_ratio" in keys or modes
    if modes and (modes != list(range(1, len(modes) + 1)) or "damping.modal_ratio" in keys):
        raise RequestError(f"fit damping.modal_ratio[k] = {modes}: expected k = 1, 2, ... without gaps, and not "
                           "with damping.modal_ratio")
    if modal and any(k.startswith("damping.rayleigh") for k in keys):
        raise RequestError("fit: expected either modal_ratio or rayleigh damping keys, not both")
    return keys


def _seed(arm: Arm, key: str) -> float:
    """Where a fit of a parameter the model file leaves at zero starts (log fitting needs a positive start)."""
    own = sum(s.rhoA * s.length for s in arm.segments) * arm.length**2 / 3
    return {"arm.tip_mass": 0.05 * arm.mass, "arm.hub_inertia": 0.05 * own, "arm.tip_inertia": 1e-3 * own,
            "damping.rayleigh_alpha": 0.1, "damping.rayleigh_beta": 1e-5}.get(key, 0.01)


def _current(arm: Arm, key: str) -> float:
    table, name = key.split(".", 1)
    if name in ("youngs_modulus", "density"):
        return float(getattr(arm.segments[0], name))
    if table == "arm":
        return float(getattr(arm, name))
    ratios, rayleigh = arm.damping.modal_ratio, arm.damping.rayleigh or (0.0, 0.0)
    if name.startswith("rayleigh"):
        return float(rayleigh[0 if name.endswith("alpha") else 1])
    k = int(_MODE_KEY.match(key).group(1)) - 1 if "[" in key else 0
    return float(ratios[min(k, len(ratios) - 1)]) if ratios else 0.0


def with_values(arm: Arm, values: Mapping[str, float]) -> Arm:
    """The arm with fitted keys set (scaling every segment's E or density by the same factor).

    Raises
    ------
    RequestError
        A value the model file would refuse.
    """
    changes: dict = {}
    ratios: dict[int, float] = {}
    rayleigh = list(arm.damping.rayleigh or (0.0, 0.0))
    for key, value in values.items():
        table, name = key.split(".", 1)
        if name in ("youngs_modulus", "density"):
            factor = value / getattr(arm.segments[0], name)
            changes["segments"] = tuple(dataclasses.replace(s, **{name: getattr(s, name) * factor})
                                        for s in changes.get("segments", arm.segments))
        elif table == "arm":
            changes[name] = value
        elif name.startswith("rayleigh"):
            rayleigh[0 if name.endswith("alpha") else 1] = value
            changes["damping"] = Damping(rayleigh=tuple(rayleigh))
        else:
            ratios[int(_MODE_KEY.match(key).group(1)) if "[" in key else 1] = value
    if ratios:
        changes["damping"] = Damping(modal_ratio=tuple(ratios[k] for k in sorted(ratios)))
    try:
        return dataclasses.replace(arm, **changes)
    except ModelFileError as exc:
        raise RequestError(f"fitted arm: {exc}") from None


def _mode_maps(omega: np.ndarray, c: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each mode's exact flow over a step of ``η̈ + c η̇ + ω² η = u``: ``Ad`` (n, 2, 2), and ``B0``, ``B1``
    (n, 2) such that ``x[k+1] = Ad x[k] + B0 u[k] + B1 (u[k+1] - u[k]) / h`` for ``u`` linear over the step
    (``B0`` alone for ``u`` held)."""
    n = omega.size
    big = np.zeros((n, 4, 4))
    big[:, 0, 1] = 1.0
    big[:, 1, 0] = -omega**2
    big[:, 1, 1] = -c
    big[:, 1, 2] = 1.0
    big[:, 2, 3] = 1.0
    flow = scipy.linalg.expm(big * h)
    return flow[:, :2, :2], flow[:, :2, 2], flow[:, :2, 3]


#: How :func:`propagate` and :func:`identify` read the torque between its samples.
TORQUE_HOLDS = ("zoh", "linear")


def _hold_samples(hold: str) -> None:
    if hold not in TORQUE_HOLDS:
        raise RequestError(f"torque_hold = {hold!r}: expected 'zoh' (each sample held until the next, as an "
                           "amplifier holds a command) or 'linear' (straight lines between samples, as a sampled "
                           "continuous torque or flexctrl simulate's Newmark record)")


def propagate(fe: FEModel, t: np.ndarray, u: np.ndarray, outputs: Sequence[str],
              hold: str = "zoh") -> dict[str, np.ndarray]:
    """Outputs of the full linear FE model from rest under a sampled torque, exactly.

    Parameters
    ----------
    fe : FEModel
        The full FE model (classical damping).
    t : ndarray, shape (n_t,)
        Uniform time grid [s].
    u : ndarray, shape (n_t,)
        Torque [N m]; with ``hold="zoh"`` ``u[k]`` is held on ``[t_k, t_{k+1})``; with ``hold="linear"``
        the torque is the straight line from ``u[k]`` to ``u[k+1]`` there.
    outputs : sequence of str
        Names from :data:`flexctrl.OUTPUTS`, or ``tip_acceleration`` [m/s²] (the tip position's second
        derivative).
    hold : {"zoh", "linear"}
        The torque between samples (:data:`TORQUE_HOLDS`).

    Returns
    -------
    dict of str to ndarray, shape (n_t,)
    """
    _hold_samples(hold)
    modes = modal_analysis(fe, method="dense")
    h = float(t[1] - t[0])
    Ad, B0, B1 = _mode_maps(modes.omega, modes.modal_damping, h)
    b = modes.shapes.T @ np.asarray(fe.B).ravel()
    rows = {n: (fe.outputs["tip_position"] if n == "tip_acceleration" else fe.outputs[n]) @ modes.shapes
            for n in outputs}
    need_rate = "tip_acceleration" in outputs
    eta = np.empty((modes.omega.size, t.size))
    rate = np.empty_like(eta) if need_rate else None
    den = np.stack([np.ones_like(b), -(Ad[:, 0, 0] + Ad[:, 1, 1]), np.linalg.det(Ad)], axis=1)
    # x[k+1] = Ad x[k] + g0 u[k] + g1 u[k+1] (g1 = 0 held), each input through C adj(zI - Ad) g / det(zI - Ad)
    inputs = [(B0, u)] if hold == "zoh" else [(B0 - B1 / h, u), (B1 / h, np.append(u[1:], u[-1]))]
    eta[:] = 0.0
    if need_rate:
        rate[:] = 0.0
    for i in range(modes.omega.size):
        a = Ad[i]
        for g, signal in inputs:
            bd = g[i] * b[i]
            eta[i] += scipy.signal.lfilter([0.0, bd[0], a[0, 1] * bd[1] - a[1, 1] * bd[0]], den[i], signal)
            if need_rate:
                rate[i] += scipy.signal.lfilter([0.0, bd[1], a[1, 0] * bd[0] - a[0, 0] * bd[1]], den[i], signal)
    out = {}
    for name in outputs:
        if name == "tip_acceleration":
            acc = b[:, None] * u[None, :] - modes.modal_damping[:, None] * rate - (modes.omega**2)[:, None] * eta
            out[name] = rows[name] @ acc
        else:
            out[name] = rows[name] @ eta
    return out


#: Keys fitted in the logarithm (strictly positive, a step relative); every other key is fitted in its value,
#: bounded below by 0 (a payload that is not there, an undamped mode: 0 is reachable and reported as a bound).
LOG_KEYS = ("arm.youngs_modulus", "arm.density")
#: One-sided 95 % normal quantile (the upper limit of a parameter at its bound 0).
_Z95_ONE_SIDED = 1.6448536269514722


@dataclass(frozen=True, eq=False)
class _Coordinates:
    """The fitted coordinate ``θ`` of each key: ``log(value)`` for :data:`LOG_KEYS`, else ``value / scale``
    (``scale`` the start, or its seed when the start is 0), bounded to ``[0, SEARCH_FACTOR × start]``."""

    keys: tuple[str, ...]
    log: np.ndarray
    scale: np.ndarray
    theta0: np.ndarray

    @classmethod
    def at(cls, arm: Arm, keys: tuple[str, ...], start: Sequence[float]) -> "_Coordinates":
        log = np.array([k in LOG_KEYS for k in keys])
        start = np.asarray(start, float)
        scale = np.array([1.0 if lg else (v if v > 0 else _seed(arm, k)) for k, lg, v in zip(keys, log, start)])
        return cls(keys, log, scale, np.where(log, np.log(np.where(log, start, 1.0)), start / scale))

    def values(self, theta: np.ndarray) -> np.ndarray:
        return np.where(self.log, np.exp(np.where(self.log, theta, 0.0)), theta * self.scale)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        span = math.log(SEARCH_FACTOR)
        top = SEARCH_FACTOR * np.maximum(self.theta0, 1.0)
        return (np.where(self.log, self.theta0 - span, 0.0), np.where(self.log, self.theta0 + span, top))

    def std_values(self, theta: np.ndarray, std: np.ndarray) -> np.ndarray:
        """Standard errors in SI units (a log key's: value × std of its log)."""
        return np.where(self.log, self.values(theta) * std, self.scale * std)

    def at_bound(self, theta: np.ndarray, std: np.ndarray) -> np.ndarray:
        """Keys at their lower bound 0 (within a thousandth of their standard error, or exactly)."""
        return ~self.log & (theta <= np.maximum(1e-3 * std, 1e-12))

    def ci95(self, theta: np.ndarray, std: np.ndarray) -> np.ndarray:
        """95 % intervals ``(p, 2)``: log-normal for a log key; ``value ± 1.96 std`` cut at 0 for a value key,
        and one-sided ``[0, 1.645 std]`` for one at its bound 0."""
        with np.errstate(over="ignore"):  # an unidentified parameter's interval may reach infinity
            log_ci = np.exp(np.stack([theta - _Z95 * std, theta + _Z95 * std], axis=1))
        value, sd = self.values(theta), self.scale * std
        lin = np.stack([np.maximum(value - _Z95 * sd, 0.0), value + _Z95 * sd], axis=1)
        bound = self.at_bound(theta, std)
        lin[bound] = np.stack([np.zeros(bound.sum()), value[bound] + _Z95_ONE_SIDED * sd[bound]], axis=1)
        return np.where(self.log[:, None], log_ci, lin)


class _AffineFE:
    """The FE model at trial values of the fitted ``arm.*`` keys without assembling it again.

    ``M`` and ``K`` (and the output rows, a root moment's EI) are linear in E, the density and the point
    loads, so each is its value at the start plus one slope per key, taken from one extra assembly.  The
    affinity is checked once against an assembly at a point moving every key (1e-9 of each matrix's
    largest entry); where it fails, or no ``arm.*`` key is fitted, :meth:`fe` assembles as before.
    Damping keys change only ``arm.damping``, which the modal solve reads.
    """

    def __init__(self, arm: Arm, keys: tuple[str, ...], start: Mapping[str, float]) -> None:
        self.keys = [k for k in keys if k.startswith("arm.")]
        self.start = {k: float(start[k]) for k in self.keys}
        self.fe0 = assemble(with_values(arm, self.start)) if self.keys else None
        self.ok = False
        if not self.keys:
            return
        base = self._parts(self.fe0)
        self.base, self.slopes = base, {}
        for k in self.keys:
            step = self.start[k] or _seed(arm, k)  # a key started at 0: the slope over its seed
            moved = self._parts(assemble(with_values(arm, {**self.start, k: self.start[k] + step})))
            self.slopes[k] = {n: (moved[n] - base[n]) / step for n in base}
        probe = {k: v * (1.3 + 0.1 * i) + 0.2 * _seed(arm, k) * (v == 0) for i, (k, v) in enumerate(self.start.items())}
        exact = self._parts(assemble(with_values(arm, probe)))
        guess = self._combine(probe)
        self.ok = all(np.abs(guess[n] - exact[n]).max() <= 1e-9 * max(np.abs(exact[n]).max(), 1e-300)
                      for n in exact)

    @staticmethod
    def _parts(fe: FEModel) -> dict[str, np.ndarray]:
        return {"M": fe.M.toarray(), "K": fe.K.toarray(), "B": np.asarray(fe.B, float),
                **{"y:" + n: np.asarray(row, float) for n, row in fe.outputs.items()}}

    def _combine(self, values: Mapping[str, float]) -> dict[str, np.ndarray]:
        out = {n: a.copy() for n, a in self.base.items()}
        for k in self.keys:
            step = values[k] - self.start[k]
            for n, slope in self.slopes[k].items():
                out[n] += step * slope
        return out

    def fe(self, arm: Arm) -> FEModel:
        """The FE model of ``arm`` (the fitted arm at trial values)."""
        if not self.ok:
            return assemble(arm)
        parts = self._combine({k: _current(arm, k) for k in self.keys})
        import scipy.sparse as sp

        outputs = MappingProxyType({n[2:]: v for n, v in parts.items() if n.startswith("y:")})
        return dataclasses.replace(self.fe0, arm=arm, M=sp.csr_array(parts["M"]), K=sp.csr_array(parts["K"]),
                                   C=None, B=parts["B"], outputs=outputs)


class _Model:
    """Residuals of the record against the model at log-parameters θ, cached (one simulation per θ)."""

    def __init__(self, arm: Arm, data: Measurements, coords: _Coordinates, hold: str = "zoh") -> None:
        self.arm, self.keys, self.coords, self.hold = arm, coords.keys, coords, hold
        self.names = tuple(data.channels)
        tt, tv = data.torque
        dt = float(np.median(np.diff(tt)))
        for t, _ in data.channels.values():
            dt = min(dt, float(np.median(np.diff(t))))
        n = int(math.floor((data.t_end - data.t_start) / dt + 1e-9)) + 1
        self.t = data.t_start + dt * np.arange(n)
        if hold == "linear":  # straight lines between the torque's samples
            self.u = np.interp(self.t, tt, tv, left=0.0)
        else:  # the torque each sample commanded, held until the next (zero before the first)
            idx = np.searchsorted(tt, self.t + 1e-9 * dt, side="right") - 1
            self.u = np.where(idx >= 0, tv[np.clip(idx, 0, None)], 0.0)
        self.data = {k: (t, v) for k, (t, v) in data.channels.items()}
        self.scale = {k: max(float(np.std(v)), 1e-300) for k, (_, v) in self.data.items()}
        self.evaluations = 0
        self._last: tuple[bytes, dict] | None = None
        self.affine: _AffineFE | None = None  # set by _fit: one for all its windows

    def simulate(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        key = theta.tobytes()
        if self._last is None or self._last[0] != key:
            arm = with_values(self.arm, dict(zip(self.keys, self.coords.values(theta))))
            y = propagate(self.affine.fe(arm) if self.affine is not None else assemble(arm), self.t, self.u,
                          self.names, hold=self.hold)
            self.evaluations += 1
            self._last = (key, {n: np.interp(self.data[n][0], self.t, y[n]) for n in self.names})
        return self._last[1]

    def residual(self, x: np.ndarray) -> np.ndarray:
        theta, offsets = x[:len(self.keys)], x[len(self.keys):]
        y = self.simulate(theta)
        return np.concatenate([(y[n] + o - self.data[n][1]) / self.scale[n] for n, o in zip(self.names, offsets)])

    def jacobian(self, x: np.ndarray, step: float = 1e-6, central: bool = False) -> np.ndarray:
        p = len(self.keys)
        r0 = self.residual(x)
        J = np.zeros((r0.size, x.size))
        lower = self.coords.bounds()[0]
        for j in range(p):
            e = np.zeros_like(x)
            e[j] = step
            # one-sided at the lower bound (a negative mass or damping is not a model)
            J[:, j] = ((self.residual(x + e) - self.residual(x - e)) / (2 * step) if central and x[j] - step >= lower[j]
                       else (self.residual(x + e) - r0) / step)
        start = 0
        for i, n in enumerate(self.names):
            size = self.data[n][0].size
            J[start:start + size, p + i] = 1.0 / self.scale[n]
            start += size
        self.residual(x)  # leave the cache at x
        return J


# -- the fit and its uncertainty --------------------------------------------------------------------------------

#: The fit searches each parameter within this factor of its start (a record that cannot see a parameter
#: would otherwise walk it to values the model file refuses).
SEARCH_FACTOR = 100.0


def _solve(model: _Model, x0: np.ndarray, max_nfev: int) -> np.ndarray:
    p = len(model.keys)
    x_scale = np.concatenate([np.ones(p), [model.scale[n] for n in model.names]])
    lo_p, hi_p = model.coords.bounds()
    lo = np.concatenate([lo_p, np.full(x0.size - p, -np.inf)])
    hi = np.concatenate([hi_p, np.full(x0.size - p, np.inf)])
    sol = scipy.optimize.least_squares(model.residual, np.clip(x0, lo, hi), jac=model.jacobian,
                                       x_scale=x_scale, method="trf", bounds=(lo, hi),
                                       xtol=1e-10, ftol=1e-12, gtol=1e-10, max_nfev=max_nfev)
    return sol.x


def _fit(arm: Arm, data: Measurements, coords: _Coordinates, max_nfev: int, staged: bool = True,
         hold: str = "zoh") -> tuple[_Model, np.ndarray]:
    """Output-error fit on growing windows (3 periods of the first mode, doubling), then each channel weighted by
    its own residual scatter and refitted: a long record's phase does not trap the fit in a wrong minimum."""
    keys, theta0 = coords.keys, coords.theta0
    start = dict(zip(keys, coords.values(theta0)))
    omega1 = modal_analysis(assemble(with_values(arm, start)), 1).flexible_omega[0]
    span = data.t_end - data.t_start
    window = 3 * 2 * math.pi / omega1 if staged else span
    x = None
    affine = _AffineFE(arm, keys, start)
    while True:
        part = data.window(data.t_start + window) if window < span else data
        model = _Model(arm, part, coords, hold)
        model.affine = affine
        if x is None:
            x = np.concatenate([theta0, np.zeros(len(model.names))])
            x[len(keys):] = [float(np.mean(model.data[n][1]) - np.mean(model.simulate(theta0)[n]))
                             for n in model.names]
        x = _solve(model, x, max_nfev)
        if window >= span:
            break
        window *= 2
    x = _from_the_files_zeros(arm, model, x, max_nfev)
    evaluations = model.evaluations
    r = model.residual(x)
    start = 0
    for n in model.names:  # weights from each channel's own residual scatter
        size = model.data[n][0].size
        model.scale[n] *= max(float(np.sqrt(np.mean(r[start:start + size] ** 2))), 1e-300)
        start += size
    if len(model.names) > 1:  # one channel: a common scale leaves the optimum where it is
        x = _solve(model, x, max_nfev)
    model.evaluations += evaluations
    return model, x


def _from_the_files_zeros(arm: Arm, model: _Model, x: np.ndarray, max_nfev: int) -> np.ndarray:
    """The whole-record fit again with the value keys the model file leaves at 0 put back at 0; the lower cost
    wins.  The staged windows start those keys from a seed (a tip mass 5 % of the arm's, a ratio 0.01); on a
    short first window that seed can hold the fit in another basin (flexctrl simulate's Newmark record:
    ratio 0.018, E +0.67 %, cost 2.7e3, where from 0 it stops at 4e-4, cost 0.3e3, measured)."""
    p = len(model.keys)
    zero = np.array([not lg and _current(arm, k) == 0 for k, lg in zip(model.keys, model.coords.log)])
    if not zero.any() or np.all(x[:p][zero] == 0):
        return x
    alt = x.copy()
    alt[:p][zero] = 0.0
    alt = _solve(model, alt, max_nfev)
    cost = [float(np.sum(model.residual(v) ** 2)) for v in (x, alt)]
    return alt if cost[1] < cost[0] else x


def _uncertainty(model: _Model, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """Standard errors of the log-parameters, their correlation, the identifiability warnings, the Jacobian."""
    p = len(model.keys)
    J = model.jacobian(x, central=True)
    r = model.residual(x)
    sigma2 = float(r @ r) / max(r.size - x.size, 1)
    norms = np.linalg.norm(J, axis=0)
    norms[norms == 0] = 1.0
    Js = J / norms
    U, s, Vt = np.linalg.svd(Js, full_matrices=False)
    warnings: list[str] = []
    cond = s[0] / s[-1] if s[-1] > 0 else math.inf
    if cond > 1e8:
        v = Vt[-1, :p]
        names = [model.keys[i] for i in np.argsort(-np.abs(v))[:2] if abs(v[i]) > 0.1]
        warnings.append(f"not identifiable: the record does not separate {' and '.join(names) or 'the parameters'} "
                        f"(condition number {cond:.2g} of the scaled Jacobian)")
    cov_s = np.linalg.pinv(Js.T @ Js, rcond=1e-15, hermitian=True)
    cov = sigma2 * cov_s / np.outer(norms, norms)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr = np.nan_to_num(corr[:p, :p])
    for i in range(p):
        for j in range(i + 1, p):
            if abs(corr[i, j]) > CORRELATION_LIMIT:
                warnings.append(f"not identifiable: {model.keys[i]} and {model.keys[j]} are correlated "
                                f"{corr[i, j]:+.4f} in this record (only their combination is known)")
    relative = np.where(model.coords.log, 1.0, np.maximum(x[:p], 1.0))  # a value key: of max(value, its start)
    for i in range(p):
        if not std[i] <= LOG_STD_LIMIT * relative[i]:
            what = "its value" if model.coords.log[i] else "the larger of its value and its start (or seed)"
            warnings.append(f"not identifiable: {model.keys[i]}: the record's sensitivity to it is below the "
                            f"noise (standard error {100 * std[i] / relative[i]:.3g} % of {what})")
    return std[:p], corr, warnings, J


def _bound_notes(coords: _Coordinates, theta: np.ndarray, std: np.ndarray) -> list[str]:
    upper = coords.ci95(theta, std)[:, 1]
    return [f"at its bound: {k} = 0 (the record asks for no more; one-sided 95 % upper limit {hi:.3g})"
            for k, b, hi in zip(coords.keys, coords.at_bound(theta, std), upper) if b]


def _edge_warnings(coords: _Coordinates, theta: np.ndarray) -> list[str]:
    """A key at an edge of its search range that is not a physical bound (a value key's lower bound 0 is one)."""
    lo, hi = coords.bounds()
    edge = (theta >= hi - 1e-3 * np.where(coords.log, 1.0, hi)) | (coords.log & (theta <= lo + 1e-3))
    return [f"not identifiable: {k} ran to the edge of its search range ({SEARCH_FACTOR:g} times from its start)"
            for k, e in zip(coords.keys, edge) if e]


#: Contiguous time blocks of the batch-means covariance when the residual is model error (:func:`_model_error_std`).
MODEL_ERROR_BLOCKS = 10
#: Two-sided 95 % Student t quantile for MODEL_ERROR_BLOCKS - 1 = 9 degrees of freedom.
_T95_9 = 2.2621571627409915


def _model_error_std(model: _Model, x: np.ndarray, J: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, str]:
    """Standard errors that hold when the residual is the model's (or the record's) own error, not white noise.

    A systematic residual (a record from an integrator with its own period error, an unmodelled effect)
    is correlated over the whole record, so ``σ² (JᵀJ)⁻¹`` (white noise) claims a precision the fit does
    not have.  The batch-means ("cluster-robust") sandwich ``A (Σ_b g_b g_bᵀ) A b/(b-1)``, ``A = (JᵀJ)⁻¹``,
    ``g_b = J_bᵀ r_b`` over :data:`MODEL_ERROR_BLOCKS` contiguous time blocks (every channel's samples
    in the same time block together), measures how much that structure moves the parameters; it is
    used where it exceeds the white-noise error, scaled by ``t₉ / 1.96`` (9 degrees of freedom).  On a
    white-noise record it is 0.8-0.9 of the Jacobian's (measured), so the white-noise error stands there.
    """
    p = len(model.keys)
    r = model.residual(x)
    times = np.concatenate([model.data[n][0] for n in model.names])
    t0, t1 = float(times.min()), float(times.max())
    block = np.minimum(((times - t0) / max(t1 - t0, 1e-300) * MODEL_ERROR_BLOCKS).astype(int), MODEL_ERROR_BLOCKS - 1)
    scores = np.stack([J[block == b].T @ r[block == b] for b in range(MODEL_ERROR_BLOCKS)])
    A = np.linalg.pinv(J.T @ J, rcond=1e-15, hermitian=True)
    cov = A @ (scores.T @ scores) @ A * MODEL_ERROR_BLOCKS / (MODEL_ERROR_BLOCKS - 1)
    robust = np.sqrt(np.clip(np.diag(cov)[:p], 0, None)) * _T95_9 / _Z95
    widened = np.maximum(std, robust)
    factor = float(np.max(widened / np.where(std > 0, std, 1.0)))
    note = (f"intervals widened to the model-error floor: the residual is structure the model does not explain, "
            f"not noise; the standard errors are the batch-means ones over {MODEL_ERROR_BLOCKS} time blocks "
            f"(up to {factor:.3g} times the white-noise ones)")
    return widened, note


#: Bootstrap standard errors differing from the Jacobian's by more than this factor are warned of.
BOOTSTRAP_FACTOR = 1.5


def _bootstrap(model: _Model, x: np.ndarray, J: np.ndarray, std: np.ndarray, replicates: int,
               seed: int, iterations: int = 6) -> np.ndarray:
    """Standard errors of the log-parameters by a moving-block residual bootstrap.

    Each replicate is the fitted outputs plus the record's own residuals resampled in blocks of
    ``n^(1/3)`` samples (circular; a block keeps what colour the residual has), refitted from the optimum
    by Gauss-Newton steps with the optimum's Jacobian held (one simulation a step, the chord method:
    it converges to the replicate's own nonlinear optimum, which a linear refit would not see).
    """
    p = len(model.keys)
    lo, hi = model.coords.bounds()
    step = -np.linalg.pinv(J)
    rng = np.random.default_rng(seed)
    measured = dict(model.data)
    y = model.simulate(x[:p])
    fitted = {n: y[n] + o for n, o in zip(model.names, x[p:])}
    draws = np.empty((replicates, p))
    try:
        for b in range(replicates):
            for n in model.names:
                t, v = measured[n]
                e = v - fitted[n]
                block = max(1, round(e.size ** (1 / 3)))
                starts = rng.integers(0, e.size, size=-(-e.size // block))
                idx = (starts[:, None] + np.arange(block)[None, :]).ravel()[:e.size] % e.size
                model.data[n] = (t, fitted[n] + e[idx])
            xb = x.copy()
            for _ in range(iterations):
                dx = step @ model.residual(xb)
                xb = xb + dx
                xb[:p] = np.clip(xb[:p], lo, hi)
                if np.all(np.abs(dx[:p]) < 0.01 * std):  # converged well inside the spread sought
                    break
            draws[b] = xb[:p]
    finally:
        model.data.update(measured)
        model.residual(x)
    return draws.std(axis=0, ddof=1)


def _bootstrap_warnings(coords: _Coordinates, theta: np.ndarray, std: np.ndarray, boot: np.ndarray,
                        widened: bool = False) -> list[str]:
    """Where the bootstrap's errors and the reported ones differ; after a widening to the model-error floor
    the bootstrap's short blocks cannot see the record-long structure, so only a bootstrap above is said."""
    out = []
    std_si, boot_si = coords.std_values(theta, std), coords.std_values(theta, boot)
    for key, s, b, s_si, b_si in zip(coords.keys, std, boot, std_si, boot_si):
        if b > BOOTSTRAP_FACTOR * s:
            out.append(f"interval not confirmed: {key}: the bootstrap's standard error {b_si:.3g} is "
                       f"{b / s:.2g} times the Jacobian's {s_si:.3g} (more than {BOOTSTRAP_FACTOR:g}): the "
                       "record pins it less than its 95 % interval says")
        elif s > BOOTSTRAP_FACTOR * b and not widened:
            out.append(f"interval conservative: {key}: the bootstrap's standard error {b_si:.3g} is "
                       f"{s / b:.2g} times below the Jacobian's {s_si:.3g}: its 95 % interval is conservative")
    return out


#: A channel's fit RMS beyond this multiple of the record's own noise level is warned of.
NOISE_FLOOR_FACTOR = 1.5


def _noise_floor_warnings(channels: Mapping[str, tuple], rms: Mapping[str, float]) -> list[str]:
    """A fit whose residual is well above the sensor's noise has left part of the response unexplained (a
    local minimum, a parameter not fitted, a model that does not fit): its intervals describe the wrong arm.

    The noise level is read off the record itself: the second difference of white noise has variance
    6 σ², and at a sample rate well above the modes the signal's own second difference is small beside it.
    """
    out = []
    for name, (_, measured, _) in channels.items():
        noise = float(np.std(np.diff(measured, 2))) / math.sqrt(6)
        if measured.size > 10 and rms[name] > NOISE_FLOOR_FACTOR * noise:
            out.append(f"fit not at the noise: {name}: the residual rms {rms[name]:.3g} is {rms[name] / noise:.2g} "
                       f"times the record's own noise {noise:.3g} (from its second differences): part of the "
                       "response is not explained by the fitted parameters; their white-noise intervals do not hold")
    return out


# -- the frequency route ----------------------------------------------------------------------------------------

def era_modes(data: Measurements, n_modes: int = 3, *, channel: str | None = None, order: int | None = None,
              t_start: float | None = None, decimate: int | None = None, rows: int = 600) -> ModalEstimate:
    """Natural frequencies and damping ratios from the record's free decay by eigensystem realisation.

    After the torque ends, the sensors see free vibration: a sum of damped modes plus the rigid motion (a
    constant angle and, with Rayleigh ``alpha``, a decaying rate) and the sensor offset.  That free response
    is realised as if it were an impulse response (python-control ``eigensys_realization``), with two real
    poles for the rigid motion beside the ``n_modes`` complex pairs; the pairs' poles ``z = exp(s dt)``
    give ``ω = |s|`` and ``ζ = -Re s / |s|``.  No model of the arm is used.  The record is first
    low-passed and decimated (``scipy.signal.decimate``, zero phase), which halves the white noise's power
    per factor 2 and keeps the modes' poles.

    Parameters
    ----------
    data : Measurements
    n_modes : int
        Flexible modes wanted.
    channel : str, optional
        Channel to realise (default ``hub_angle`` if present, else the first).
    order : int, optional
        Realisation order (default ``2 n_modes + 2``).
    t_start : float, optional
        Start of the free decay [s] (default the sample after the last non-zero torque).
    decimate : int, optional
        Decimation factor (1: none); the modes sought must lie below the decimated Nyquist frequency.  Default:
        at least 2, and as many as leave ``2 rows`` samples of free decay, so that the Hankel matrix spans
        half the decay whatever the sample rate (at 1e-4 s a factor 2 spanned 0.12 s, under one period of
        a 34 rad/s mode, and returned 10.6 / 58 / 112 rad/s for 34 / 112 / 236); then, if that estimate's
        highest mode allows, enough to put the decimated Nyquist frequency near :data:`NYQUIST_PER_MODE` times
        it, and realised again.
    rows : int
        Rows and columns of the Hankel matrix (at most half the decimated samples).

    Returns
    -------
    ModalEstimate

    Raises
    ------
    RequestError
        No free decay of at least 200 samples after the torque ends, or under two periods of the slowest mode
        found; a Hankel matrix spanning less than a period of it, or a mode found above half the decimated
        Nyquist frequency (the line names the ``decimate`` / ``rows`` to use).
    """

    channel = channel or ("hub_angle" if "hub_angle" in data.channels else next(iter(data.channels)))
    tt, tv = data.torque
    if t_start is None:
        active = np.flatnonzero(tv != 0)
        t_start = float(tt[min(active[-1] + 1, tt.size - 1)]) if active.size else float(tt[0])
    t, y = data.channels[channel]
    keep = t >= t_start
    t, y = t[keep], y[keep]
    if t.size < 200:
        raise RequestError(f"{data.source or 'measurements'}: {t.size} samples of {channel} after the torque "
                           f"ends (t = {t_start:.4g} s): expected at least 200 of free decay for the frequency route")
    dt = float(np.median(np.diff(t)))
    grid = t[0] + dt * np.arange(int((t[-1] - t[0]) / dt + 1e-9) + 1)
    yy = np.interp(grid, t, y)
    order = order or 2 * n_modes + 2
    auto = decimate is None
    decimate = max(2, yy.size // (2 * rows)) if auto else whole_number("decimate", decimate, minimum=1)
    omega, zeta, used = _realise(yy, dt, decimate, order, rows)
    if auto and omega.size >= n_modes:
        # modes above the n_modes sought, left in the band, bias a realisation of this order (at 1e-4 s and a
        # factor 12 the third mode came out 0.2 % off, 1.5e-4 at 16): a band of ~6 times the highest mode found
        wider = min(int(math.pi / (NYQUIST_PER_MODE * omega[n_modes - 1] * dt)), yy.size // (2 * order + 4))
        if wider > decimate:
            decimate = wider
            omega, zeta, used = _realise(yy, dt, decimate, order, rows)
    _check_era_window(data, channel, omega[:n_modes], used, dt, decimate, float(t[-1] - t[0]))
    return ModalEstimate(frequencies_rad_s=omega[:n_modes], damping_ratios=zeta[:n_modes],
                         channel=channel, t_start=t_start, order=order)


#: The decimated Nyquist frequency :func:`era_modes` aims at, in multiples of the highest mode sought.
NYQUIST_PER_MODE = 6.0


def _realise(yy: np.ndarray, dt: float, decimate: int, order: int, rows: int) -> tuple[np.ndarray, np.ndarray, int]:
    """ERA of ``yy`` (step ``dt``) decimated by ``decimate``: the complex pairs' ω and ζ, ascending, and the
    Hankel rows used."""
    import control

    if decimate > 1:
        yy = scipy.signal.decimate(yy, decimate, ftype="fir", zero_phase=True)
        dt *= decimate
    rows = max(order + 1, min(rows, yy.size // 2 - 1))
    sysd, _ = control.eigensys_realization(yy, order, m=rows, n=rows, dt=dt)
    z = np.linalg.eigvals(sysd.A)
    z = z[(np.imag(z) > 1e-9) & (np.abs(z) > 0)]
    s = np.log(z) / dt
    omega = np.abs(s)
    zeta = -np.real(s) / omega
    take = np.argsort(omega)
    return omega[take], zeta[take], rows


def _check_era_window(data: Measurements, channel: str, omega: np.ndarray, rows: int, dt: float,
                      decimate: int, decay: float) -> None:
    """Refuse an estimate whose Hankel window (``rows`` decimated samples of the record's step ``dt``) cannot
    resolve the slowest mode, or whose decimation filter cuts the fastest (both give frequencies that look
    plausible and are wrong)."""
    where = f"{data.source or 'measurements'}: frequency route on {channel}"
    span, nyquist = rows * decimate * dt, math.pi / (decimate * dt)
    period = 2 * math.pi / omega[0] if omega.size else 0.0
    if span < period:
        if decay < 2 * period:  # no decimation helps: the Hankel matrix spans at most half the decay
            raise RequestError(f"{where}: {decay:.3g} s of free decay, under two periods of the slowest mode found "
                               f"({omega[0]:.4g} rad/s): expected a record at least {2 * period:.3g} s past the torque")
        need = math.ceil(period / (rows * dt))
        raise RequestError(f"{where}: the Hankel matrix spans {span:.3g} s, under a period of the slowest mode "
                           f"found ({omega[0]:.4g} rad/s): expected decimate >= {max(need, decimate + 1)}, more rows, "
                           "or the default decimate")
    if omega.size and omega[-1] > 0.5 * nyquist:
        raise RequestError(f"{where}: mode at {omega[-1]:.4g} rad/s above half the decimated Nyquist frequency "
                           f"{nyquist:.4g} rad/s (decimate = {decimate}): expected a smaller decimate or fewer modes")


@dataclass(frozen=True, eq=False)
class ModeFit:
    """FE parameters fitted to the frequency route's natural frequencies and damping ratios (:func:`fit_modes`).

    Attributes
    ----------
    keys : tuple of str
    values : ndarray, shape (p,)
        Fitted values (SI); NaN for a parameter the frequencies alone do not pin.
    std : ndarray, shape (p,)
        Standard errors from the modes' scatter about the fitted arm (NaN where there is no redundancy).
    frequencies_rad_s, damping_ratios : ndarray, shape (k,)
        The fitted arm's first modes, to compare with the estimate's.
    warnings : tuple of str
        Identifiability from the modes alone (each starting "frequency route").
    """

    keys: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    frequencies_rad_s: np.ndarray
    damping_ratios: np.ndarray
    warnings: tuple[str, ...]


#: Scaled-Jacobian condition number beyond which the modes are said not to separate two parameters.
MODE_CONDITION_LIMIT = 1e6


def _fit_block(arm: Arm, fixed: Mapping[str, float], keys: list[str], start: Sequence[float], residual,
               what: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Least squares of one block of the mode fit in the coordinates of :func:`identify`: values and standard
    errors (from the modes' scatter about the fit), NaN where the block cannot pin a key."""
    if not keys:
        return np.zeros(0), np.zeros(0), []
    coords = _Coordinates.at(arm, tuple(keys), start)
    x0 = coords.theta0

    def r(theta):
        return residual(with_values(arm, {**fixed, **dict(zip(keys, coords.values(theta)))}))

    # an absolute step (diff_step is relative: nothing at a value 0), one-sided (3-point would step below 0)
    def solve(start):
        return scipy.optimize.least_squares(r, start, bounds=coords.bounds(), x_scale=1.0, xtol=1e-12, ftol=1e-14,
                                            gtol=1e-14, jac=lambda th: _forward_jacobian(r, th), max_nfev=200)

    sol = solve(x0)
    zero = np.array([not lg and _current(arm, k) == 0 for k, lg in zip(keys, coords.log)])
    if zero.any():  # also from the file's zeros, as identify (E and a tip mass are nearly one direction here)
        other = solve(np.where(zero, 0.0, x0))
        sol = other if other.cost < sol.cost else sol
    _, sv, Vt = np.linalg.svd(sol.jac, full_matrices=True)
    sv = np.concatenate([sv, np.zeros(len(keys) - sv.size)])  # more parameters than data: blind directions
    blind = Vt[sv <= sv[0] / MODE_CONDITION_LIMIT]
    weak = {keys[i] for v in blind for i in np.flatnonzero(np.abs(v) > 0.1)}
    weak |= {k for k in keys if any(k in w for w in _edge_warnings(coords, sol.x))}  # ran to the edge
    dof = sol.fun.size - len(keys)
    std = np.full(len(keys), np.nan)
    if dof > 0 and not weak:  # the scatter of the modes about the fitted arm is the only noise estimate
        cov = float(sol.fun @ sol.fun) / dof * np.linalg.pinv(sol.jac.T @ sol.jac)
        std = np.sqrt(np.clip(np.diag(cov), 0, None))
        relative = np.where(coords.log, 1.0, np.maximum(sol.x, 1.0))
        weak |= {k for k, sd, rel in zip(keys, std, relative) if not sd <= LOG_STD_LIMIT * rel}
    values = coords.values(sol.x)
    warnings = []
    if weak:
        weak = sorted(weak)
        values[[keys.index(k) for k in weak]] = np.nan
        warnings.append(f"frequency route: the {what} alone do not pin {' and '.join(weak)} "
                        f"({sol.fun.size} measured for {len(keys)} parameters, condition number "
                        f"{sv[0] / max(sv[-1], 1e-300):.2g}): not reported")
    elif dof <= 0:
        values[:] = np.nan
        warnings.append(f"frequency route: {sol.fun.size} {what} for {len(keys)} parameters ({', '.join(keys)}) "
                        "leave no redundancy to check them by: not reported (ask for more modes)")
    return values, coords.std_values(sol.x, std), warnings


def _forward_jacobian(r, theta: np.ndarray, step: float = 1e-6) -> np.ndarray:
    r0 = np.asarray(r(theta))
    return np.stack([(np.asarray(r(theta + step * e)) - r0) / step for e in np.eye(theta.size)], axis=1)


def fit_modes(arm: Arm, estimate: ModalEstimate, keys: Sequence[str],
              initial: Mapping[str, float] | None = None) -> ModeFit:
    """Fit FE parameters to the natural frequencies and damping ratios of :func:`era_modes` (the frequency route).

    The stiffness and inertia keys (``arm.*``) are fitted to the log of the measured natural frequencies;
    then, with them fixed, the damping keys to the measured damping ratios (relative).  Where the modes
    cannot tell parameters apart — E and density (the frequencies see only E/ρ), more parameters than
    modes, a near-singular Jacobian — the values are NaN and a warning names them.

    Parameters
    ----------
    arm : Arm
    estimate : ModalEstimate
    keys : sequence of str
        Keys of :data:`FIT_KEYS`.
    initial : mapping of str to float, optional
        Start (default the arm's values, a zero from the same seed as :func:`identify`'s).

    Returns
    -------
    ModeFit
    """
    with _one_blas_thread():
        return _fit_modes(arm, estimate, _check_keys(arm, keys), dict(initial or {}))


def _fit_modes(arm: Arm, estimate: ModalEstimate, keys: tuple[str, ...], initial: dict[str, float]) -> ModeFit:
    start = {k: float(initial.get(k, _current(arm, k) or _seed(arm, k))) for k in keys}
    k = estimate.frequencies_rad_s.size
    w_meas, z_meas = estimate.frequencies_rad_s, estimate.damping_ratios
    stiff = [key for key in keys if key.startswith("arm.")]
    damp = [key for key in keys if key.startswith("damping.")]
    v_stiff, s_stiff, warn = _fit_block(arm, {}, stiff, [start[key] for key in stiff],
                               lambda a: np.log(_modes(a, k)[0] / w_meas), "natural frequencies")
    fixed = {key: (v if math.isfinite(v) else start[key]) for key, v in zip(stiff, v_stiff)}
    v_damp, s_damp, warn_d = _fit_block(arm, fixed, damp, [start[key] for key in damp],
                                lambda a: _modes(a, k)[1] / z_meas - 1, "damping ratios")
    values = dict(zip(stiff, v_stiff)) | dict(zip(damp, v_damp))
    std = dict(zip(stiff, s_stiff)) | dict(zip(damp, s_damp))
    known = {key: (v if math.isfinite(v) else start[key]) for key, v in values.items()}
    w, z = _modes(with_values(arm, known), k)
    return ModeFit(keys=keys, values=np.array([values[key] for key in keys]),
                   std=np.array([std[key] for key in keys]), frequencies_rad_s=w,
                   damping_ratios=z, warnings=tuple(warn + warn_d))


#: How far the frequency route's parameter may lie from the time-domain fit's before it is reported: the
#: issue's accuracy targets (1 % for stiffness and masses, 20 % for damping).
ROUTE_TOLERANCE = MappingProxyType({"arm": 0.01, "damping": 0.2})


def compare_routes(keys: Sequence[str], time_values: np.ndarray, mode_fit: ModeFit) -> list[str]:
    """Where the frequency route's parameters differ from the time-domain fit's by more than
    :data:`ROUTE_TOLERANCE` (one line each; a parameter the modes do not pin is not compared)."""
    out = []
    for key, a, b in zip(keys, time_values, mode_fit.values):
        tol = ROUTE_TOLERANCE[key.split(".", 1)[0]]
        rel = (b - a) / max(abs(a), abs(b), 1e-300)  # of the larger: a value key may be fitted at 0
        if math.isfinite(b) and abs(rel) > tol:
            out.append(f"{key}: the frequency route gives {b:.6g}, the time-domain fit {a:.6g} "
                       f"({100 * rel:+.2f} %, more than {100 * tol:g} %)")
    return out


# -- the public entry -------------------------------------------------------------------------------------------

def _modes(arm: Arm, k: int) -> tuple[np.ndarray, np.ndarray]:
    m = modal_analysis(assemble(arm), k)
    return m.flexible_omega[:k].copy(), m.damping_ratio[:k].copy()


def _compare(era: ModalEstimate | None, after: np.ndarray, limit: float = 5e-3) -> list[str]:
    if era is None:
        return []
    lines = []
    for i, (w_era, w_fit) in enumerate(zip(era.frequencies_rad_s, after), start=1):
        if abs(w_era - w_fit) > limit * w_fit:
            lines.append(f"mode {i}: the frequency route gives {w_era:.5g} rad/s, the fitted model {w_fit:.5g} "
                         f"rad/s ({100 * (w_era / w_fit - 1):+.2f} %)")
    return lines


def identify(arm: Arm, data: Measurements,
             fit: Sequence[str] = ("arm.youngs_modulus", "arm.tip_mass", "damping.modal_ratio"), *,
             initial: Mapping[str, float] | None = None, n_modes: int = 3, frequency_route: bool = True,
             max_nfev: int = 50, staged: bool = True, bootstrap: int = 30, seed: int = 0,
             torque_hold: str = "auto") -> Identification:
    """Fit the arm's physical parameters to a measured record (time-domain output error), with uncertainty.

    Parameters
    ----------
    arm : Arm
        The model to update (its mesh is the one simulated).
    data : Measurements
        The record (:func:`flexctrl.measurements.read_measurements`); the arm is taken at rest at the first
        torque sample, each torque sample held until the next.
    fit : sequence of str
        Keys from :data:`FIT_KEYS`: ``arm.youngs_modulus`` / ``arm.density`` (every segment scaled alike),
        ``arm.hub_inertia``, ``arm.tip_mass``, ``arm.tip_inertia`` [SI]; ``damping.modal_ratio`` (one ratio
        for all flexible modes) or ``damping.modal_ratio[1]``, ``[2]``, ... (per mode, the last for the
        higher ones); or ``damping.rayleigh_alpha`` [1/s], ``damping.rayleigh_beta`` [s].
    initial : mapping of str to float, optional
        Starting values (default the arm's; a zero is started from a small positive seed).
    n_modes : int
        Flexible modes reported before / after and by the frequency route.
    frequency_route : bool
        Also run :func:`era_modes` and compare.
    max_nfev : int
        Largest number of least-squares iterations per stage.
    staged : bool
        Fit first on the record's start (3 periods of the first mode, doubling), so that a start whose
        frequencies are a few % off does not lock onto a wrong cycle late in the record; ``False``: the
        whole record at once (a start already close, e.g. a previous fit's values).
    bootstrap : int
        Replicates of the residual bootstrap that checks the Jacobian's standard errors (0: none; at least 10
        otherwise); a disagreement by more than :data:`BOOTSTRAP_FACTOR` is warned of.
    seed : int
        The bootstrap's random seed (a run is reproducible).
    torque_hold : {"auto", "zoh", "linear"}
        The torque between its samples (:data:`TORQUE_HOLDS`): ``zoh`` held until the next sample (an
        amplifier's command, ``simulate(scheme="exact")``'s record); ``linear`` straight lines between
        samples (a sampled continuous torque; ``flexctrl simulate``'s Newmark record, whose torque column
        is the node samples the trapezoidal scheme integrates linearly: read held, a switch is late by half
        a sample, and on that record E came out 0.47 % high with an interval excluding the truth);
        ``auto``: ``linear`` for a record carrying ``flexctrl simulate``'s own ``rigid_angle`` column, else
        ``zoh`` (:attr:`Identification.torque_hold` says which).

    Returns
    -------
    Identification

    Raises
    ------
    RequestError
        An unknown or conflicting fit key, a non-positive initial value, or a fitted arm the model file
        would refuse.
    """
    with _one_blas_thread():
        return _identify(arm, data, fit, initial, n_modes, frequency_route, max_nfev, staged, bootstrap, seed,
                         torque_hold)


def _one_blas_thread():
    """One BLAS thread for the fit (threadpoolctl, if installed): its solves are 64-DOF eigenproblems and 3x3
    exponentials, which OpenBLAS's threads slow down; measured on the shared 2-core box at load 7, one fit
    from a close start took 2-30 s with the default threads and 0.55-0.66 s with one."""
    import contextlib

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it the BLAS default applies
        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def _identify(arm: Arm, data: Measurements, fit: Sequence[str], initial: Mapping[str, float] | None, n_modes: int,
              frequency_route: bool, max_nfev: int, staged: bool, bootstrap: int, seed: int,
              torque_hold: str) -> Identification:
    start = time.perf_counter()
    keys = _check_keys(arm, fit)
    bootstrap = whole_number("bootstrap", bootstrap, minimum=0)
    if 0 < bootstrap < 10:
        raise RequestError(f"bootstrap = {bootstrap}: expected 0 (none) or at least 10 replicates")
    initial = dict(initial or {})
    for key in initial:
        if key not in keys:
            raise RequestError(f"initial {key!r}: expected one of the fitted keys {', '.join(keys)}")
    if torque_hold not in ("auto", *TORQUE_HOLDS):
        raise RequestError(f"torque_hold = {torque_hold!r}: expected 'auto', 'zoh' or 'linear'")
    if torque_hold == "auto":  # flexctrl simulate's CSV (always Newmark: node samples) carries rigid_angle
        torque_hold = "linear" if "rigid_angle" in data.ignored else "zoh"
    _hold_samples(torque_hold)
    x0 = []
    for key in keys:
        value = float(initial.get(key, _current(arm, key) or _seed(arm, key)))
        if key in LOG_KEYS and not (math.isfinite(value) and value > 0):
            raise RequestError(f"initial {key} = {value!r}: expected a positive number")
        if not (math.isfinite(value) and value >= 0):
            raise RequestError(f"initial {key} = {value!r}: expected a number >= 0")
        x0.append(value)
    coords = _Coordinates.at(arm, keys, x0)
    model, x = _fit(arm, data, coords, max_nfev, staged, torque_hold)
    std, corr, warnings, J = _uncertainty(model, x)
    p = len(keys)
    x[:p][coords.at_bound(x[:p], std)] = 0.0  # the solver stays a hair inside its bounds: the bound is the value
    warnings = _edge_warnings(coords, x[:p]) + warnings
    boot = np.full(p, np.nan)
    if bootstrap:
        boot = _bootstrap(model, x, J, std, bootstrap, seed)
    values = coords.values(x[:p])
    r = model.residual(x)
    rms, start_row = {}, 0
    for n in model.names:
        size = model.data[n][0].size
        rms[n] = float(np.sqrt(np.mean(r[start_row:start_row + size] ** 2)) * model.scale[n])
        start_row += size
    y = model.simulate(x[:p])
    channels = {n: (model.data[n][0], model.data[n][1], y[n] + o) for n, o in zip(model.names, x[p:])}
    floor = _noise_floor_warnings(channels, rms)
    if floor:  # the residual is model error, not noise: the intervals widened to what it moves the fit by
        std, note = _model_error_std(model, x, J, std)
        warnings += floor + [note]
    if bootstrap:  # against the errors reported (widened or not)
        warnings += _bootstrap_warnings(coords, x[:p], std, boot, widened=bool(floor))
    ci = coords.ci95(x[:p], std)
    warnings = _bound_notes(coords, x[:p], std) + warnings
    fitted = with_values(arm, dict(zip(keys, values)))
    before, zeta_before = _modes(arm, n_modes)
    after, zeta_after = _modes(fitted, n_modes)
    era, mode_fit, route = None, None, []
    if frequency_route:
        try:
            era = era_modes(data, n_modes)
        except RequestError as exc:
            warnings.append(f"frequency route not run: {exc}")
        else:
            mode_fit = fit_modes(arm, era, keys, initial=dict(zip(keys, x0)))
            warnings += mode_fit.warnings
            route = compare_routes(keys, values, mode_fit)
    return Identification(
        keys=keys, values=values, std=coords.std_values(x[:p], std), bootstrap_std=coords.std_values(x[:p], boot),
        ci95=ci, initial=np.asarray(x0), correlation=corr,
        at_bound=tuple(k for k, b in zip(keys, coords.at_bound(x[:p], std)) if b), torque_hold=torque_hold,
        offsets=MappingProxyType({n: float(o) for n, o in zip(model.names, x[p:])}),
        fit_rms=MappingProxyType(rms), warnings=tuple(warnings), arm=fitted,
        frequencies_rad_s=MappingProxyType({"before": before, "after": after,
                                            "measured": era.frequencies_rad_s if era else np.zeros(0)}),
        damping_ratios=MappingProxyType({"before": zeta_before, "after": zeta_after,
                                         "measured": era.damping_ratios if era else np.zeros(0)}),
        era=era, mode_fit=mode_fit, disagreements=tuple(_compare(era, after) + route), cost_evaluations=model.evaluations,
        wall_time_s=time.perf_counter() - start, channels=MappingProxyType(channels))


# -- outputs a user takes away ----------------------------------------------------------------------------------

def _not_identified(result: Identification, key: str) -> bool:
    return any((w.startswith(("not identifiable", "interval not confirmed")) and key in w)
               or w.startswith("fit not at the noise") for w in result.warnings)


def robust_ranges(result: Identification, multiple: float = 1.0) -> dict[str, tuple[float, float]]:
    """The fitted ``arm.*`` parameters' 95 % intervals as the box ``control --certify --robust`` checks.

    Parameters
    ----------
    result : Identification
    multiple : float
        Widen each interval by this factor in the fitted coordinate (the log for :data:`LOG_KEYS`, else the
        value, still >= 0; 1: the 95 % interval itself).

    Returns
    -------
    dict of str to (float, float)
        ``{key: (lo, hi)}`` in SI units, rounded outward to 6 significant digits; a parameter named in a
        "not identifiable" warning, an infinite end, a damping key (``--robust`` takes ``arm.*`` keys only)
        and ``arm.youngs_modulus`` / ``arm.density`` of an arm whose segments differ in it (``--robust`` sets
        every segment alike) are left out.
    """
    out = {}
    for key, value, std, (lo, hi) in zip(result.keys, result.values, result.std, result.ci95):
        if not key.startswith("arm.") or _not_identified(result, key):
            continue
        if key in ("arm.youngs_modulus", "arm.density") and \
                len({getattr(s, key[4:]) for s in result.arm.segments}) > 1:
            continue
        if multiple != 1.0 and key in LOG_KEYS:
            log_std = math.log(hi / lo) / (2 * _Z95) if lo > 0 else math.inf
            lo, hi = value * math.exp(-multiple * _Z95 * log_std), value * math.exp(multiple * _Z95 * log_std)
        elif multiple != 1.0:  # a value key: widened about its value, still >= 0
            lo, hi = max(value - multiple * (value - lo), 0.0), value + multiple * (hi - value)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            continue
        out[key] = (_round_to(lo, math.floor), _round_to(hi, math.ceil))
    return out


def _round_to(x: float, direction, digits: int = 6) -> float:
    if x == 0:
        return 0.0
    scale = 10.0 ** (math.floor(math.log10(abs(x))) - digits + 1)
    return float(f"{direction(x / scale) * scale:.{digits}g}")


def robust_option(ranges: Mapping[str, tuple[float, float]]) -> str:
    """``--robust KEY=LO:HI ...`` for ``flexctrl control MODEL --certify`` ("" for no range)."""
    return " ".join(f"--robust {k}={lo:.6g}:{hi:.6g}" for k, (lo, hi) in ranges.items())


def modes_table(result: Identification) -> dict[str, np.ndarray]:
    """The first modes before and after the fit and from the frequency route, as CSV columns.

    Returns
    -------
    dict of str to ndarray, shape (k,)
        ``mode``, ``before_rad_s``, ``after_rad_s``, ``change``, ``measured_rad_s`` (NaN where the frequency
        route gave none), ``zeta_before``, ``zeta_after``, ``zeta_measured``.
    """
    f, z = result.frequencies_rad_s, result.damping_ratios
    k = f["after"].size

    def padded(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a[:k], np.full(max(k - a.size, 0), np.nan)])

    return {"mode": np.arange(1, k + 1), "before_rad_s": f["before"], "after_rad_s": f["after"],
            "change": f["after"] / f["before"] - 1, "measured_rad_s": padded(f["measured"]),
            "zeta_before": z["before"], "zeta_after": z["after"], "zeta_measured": padded(z["measured"])}


_HEADER = re.compile(r"""^\s*(\[\[?)\s*([A-Za-z0-9_."' -]+?)\s*\]\]?\s*(#.*)?$""")
_KEY_LINE = re.compile(r"^(\s*)([A-Za-z0-9_-]+)(\s*=\s*)(.*?)\s*(#.*)?$")


def _note(arm: Arm, result: Identification, key: str, label: str = "") -> str:
    i = result.keys.index(key)
    lo, hi = result.ci95[i]
    return (f"{label}fitted {result.values[i]:.6g}, std {result.std[i]:.2g}, 95 % [{lo:.6g}, {hi:.6g}]"
            f" (the file had {_current(arm, key):.6g})")


def _model_changes(data: dict, arm: Arm, result: Identification) -> tuple[dict, dict, dict | None, dict]:
    """What the fit changes in the file: ``[arm]`` keys, ``[[segment]]`` keys by index, a new ``[damping]``
    table (or None), and the comment of each changed line."""
    arm_t, segments = {}, {}
    notes: dict = {}
    for key in result.keys:
        name = key.split(".", 1)[1]
        if name in ("youngs_modulus", "density"):
            factor = getattr(result.arm.segments[0], name) / getattr(arm.segments[0], name)
            arm_t[name] = float(data["arm"][name]) * factor
            for i, seg in enumerate(data.get("segment", [])):
                if name in seg:
                    segments.setdefault(i, {})[name] = float(seg[name]) * factor
                    notes[("segment", i, name)] = f"scaled x {factor:.8g} with [arm] {name}"
            notes[("arm", name)] = _note(arm, result, key)
        elif key.startswith("arm."):
            arm_t[name] = float(getattr(result.arm, name))
            notes[("arm", name)] = _note(arm, result, key)
    damping = None
    fitted_damping = [k for k in result.keys if k.startswith("damping.")]
    if fitted_damping:
        d = result.arm.damping
        damping = ({"rayleigh": [float(v) for v in d.rayleigh]} if d.rayleigh is not None
                   else {"modal_ratio": [float(v) for v in d.modal_ratio]})
        notes[("damping", next(iter(damping)))] = "; ".join(_note(arm, result, k, k.split(".", 1)[1] + ": ")
                                                            for k in fitted_damping)
    return arm_t, segments, damping, notes


def _toml_value(v) -> str:
    return "[" + ", ".join(repr(float(x)) for x in v) + "]" if isinstance(v, list) else repr(float(v))


def updated_model_text(text: str, arm: Arm, result: Identification, *, source: str = "") -> str:
    """The model file's text with the fitted values substituted, each with its std and 95 % interval beside it.

    Every other line (comments, scenarios, control specs) is kept as written; a key the file left out (a
    tip mass, a ``[damping]`` table) is added.  The new text is parsed back and must differ from the old
    only in the fitted values.

    Parameters
    ----------
    text : str
        The model file ``arm`` was loaded from.
    arm : Arm
        The arm the fit started from (the file's).
    result : Identification
    source : str
        The record's name, for the header comment.

    Returns
    -------
    str

    Raises
    ------
    RequestError
        A file whose ``[arm]``, ``[[segment]]`` or ``[damping]`` tables are not written one ``key = value`` a
        line (an inline table, a dotted key, a value over several lines), which this rewrite does not edit.
    """
    import copy
    import tomllib

    data = tomllib.loads(text)
    arm_t, segments, damping, notes = _model_changes(data, arm, result)
    lines = text.split("\n")
    out: list[str] = []
    table, last_key = None, {}
    seg_index = -1
    pending = {("arm", None): dict(arm_t), ("damping", None): dict(damping or {})}
    for i, seg in segments.items():
        pending[("segment", i)] = dict(seg)
    for line in lines:
        header = _HEADER.match(line)
        if header:
            table = header.group(2)
            if table == "segment" and header.group(1) == "[[":
                seg_index += 1
            where = ("segment", seg_index) if table == "segment" else (table, None)
            last_key[where] = len(out)
            out.append(line)
            continue
        where = ("segment", seg_index) if table == "segment" else (table, None)
        m = _KEY_LINE.match(line)
        if m and where in pending:
            indent, key, eq, _, comment = m.groups()
            changes = pending[where]
            if where[0] == "damping" and damping is not None and key in ("modal_ratio", "rayleigh") \
                    and key not in changes:
                continue  # the other kind of damping, replaced
            if key in changes:
                note = notes.get((where[0], where[1], key) if where[0] == "segment" else (where[0], key), "")
                old = (comment or "#")[1:].strip()
                comment = "# " + "; ".join(c for c in (old, note) if c)
                line = f"{indent}{key}{eq}{_toml_value(changes.pop(key))}  {comment}"
            last_key[where] = len(out)
        out.append(line)
    inserts = []
    for where, changes in pending.items():
        if not changes:
            continue
        if where not in last_key and where[0] != "damping":
            raise RequestError(f"{arm.source}: cannot write the updated model: no [{where[0]}] table written as "
                               "a [header] with one key = value a line")
        new = [f"{k} = {_toml_value(v)}  # " + notes.get((where[0], k), "") for k, v in changes.items()]
        if where not in last_key:
            out += ["", "[damping]"] + new
        else:
            inserts.append((last_key[where] + 1, new))
    for at, new in sorted(inserts, reverse=True):
        out[at:at] = new
    head = [f"# Updated by flexctrl identify{' from ' + source if source else ''}: {', '.join(result.keys)} fitted "
            "(std and 95 % interval beside each value; fit rms " +
            ", ".join(f"{k} {v:.3g}" for k, v in result.fit_rms.items()) + ")."]
    head += [f"# warning: {w}" for w in result.warnings]
    new_text = "\n".join(head + out).rstrip("\n") + "\n"
    expected = copy.deepcopy(data)
    expected["arm"].update(arm_t)
    for i, seg in segments.items():
        expected["segment"][i].update(seg)
    if damping is not None:
        expected["damping"] = damping
    try:
        ok = tomllib.loads(new_text) == expected
    except tomllib.TOMLDecodeError:
        ok = False
    if not ok:
        raise RequestError(f"{arm.source}: cannot write the updated model: its [arm], [[segment]] or [damping] "
                           "tables are not one key = value a line (the fitted values are in --json)")
    return new_text
