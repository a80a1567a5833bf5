"""Identification: the arm's physical parameters from a measured record, with how well the data pin them.

No real link matches its datasheet: the clamp is less stiff than the beam
formula, the payload was never weighed, the damping is whatever the joints
give.  The measured torque τ(t) and the sensors' histories fix them.  The
linear FE model ``M(p) q̈ + C(p) q̇ + K(p) q = B τ`` is simulated under the
measured torque (held between samples, as an amplifier holds a command) and
its outputs, plus a constant offset per channel (an encoder's zero), are
fitted to the measured ones by nonlinear least squares in the parameters
``p`` (output error; :func:`scipy.optimize.least_squares`, positive
parameters in logarithms so that a step is relative).  Damping is classical,
so the model propagates exactly, mode by mode, in its complete modal basis:
each mode's exact flow over a held sample is a second-order recurrence
(:func:`scipy.signal.lfilter`), no integration error at any sample rate.

Uncertainty is the linearised one: with ``J`` the Jacobian of the residuals
(each channel weighted by its own residual scatter) at the optimum and
``σ²`` the residual variance, ``cov = σ² (JᵀJ)⁻¹``; intervals are 95 % in the
fitted (log) coordinate.  A combination the record cannot see (a
near-singular ``JᵀJ``, a correlation near ±1, a parameter whose interval
spans more than its own value) is named in :attr:`Identification.warnings`,
never presented as known.

A second, independent route (:func:`era_modes`): the eigensystem realisation
(python-control's ``eigensys_realization``) of the record's free decay after
the torque ends gives the natural frequencies and damping ratios with no
model at all; :func:`identify` compares them with the fitted model's.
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

from .errors import RequestError
from .fe import FEModel, assemble
from .measurements import Measurements
from .modal import modal_analysis
from .model import Arm, Damping, ModelFileError

__all__ = ["FIT_KEYS", "Identification", "ModalEstimate", "era_modes", "identify", "propagate"]

#: Parameters :func:`identify` can fit (``damping.modal_ratio[k]``: the ratio of flexible mode k = 1, 2, ...;
#: the last one fitted applies to the higher modes, as in a model file).
FIT_KEYS = ("arm.youngs_modulus", "arm.density", "arm.hub_inertia", "arm.tip_mass", "arm.tip_inertia",
            "damping.modal_ratio", "damping.modal_ratio[k]", "damping.rayleigh_alpha", "damping.rayleigh_beta")
_MODE_KEY = re.compile(r"^damping\.modal_ratio\[([1-9][0-9]*)\]$")
_Z95 = 1.959963984540054
#: Correlation beyond which two fitted parameters are reported as not separable.
CORRELATION_LIMIT = 0.99
#: Largest standard deviation of a log-parameter (a factor e^±0.5) still reported as identified.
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
        95 % intervals ``[lo, hi]`` (log-normal for the log-fitted positive parameters).
    initial : ndarray, shape (p,)
        Values the fit started from.
    correlation : ndarray, shape (p, p)
        Correlation matrix of the fitted (log) parameters.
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
        Where the two routes disagree by more than 0.5 % in frequency.
    cost_evaluations : int
        Model simulations run.
    wall_time_s : float
        Wall-clock time [s].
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

    @property
    def parameters(self) -> dict[str, dict]:
        """``{key: {"value", "std", "ci95": [lo, hi]}}`` (the ``--json`` block)."""
        return {k: {"value": float(v), "std": float(s), "ci95": [float(lo), float(hi)]}
                for k, v, s, (lo, hi) in zip(self.keys, self.values, self.std, self.ci95)}

    def summary(self) -> dict:
        """The issue's ``--json`` keys: ``parameters``, ``frequencies_rad_s`` and ``damping_ratios`` (``before``,
        ``after``, ``measured``), ``offsets``, ``warnings``, ``disagreements``, ``fit_rms`` (an infinite interval
        end stays ``inf``: pass through :func:`flexctrl._io.strict_json` for JSON)."""
        return {"parameters": self.parameters,
                "frequencies_rad_s": {k: v.tolist() for k, v in self.frequencies_rad_s.items()},
                "damping_ratios": {k: v.tolist() for k, v in self.damping_ratios.items()},
                "offsets": dict(self.offsets), "warnings": list(self.warnings),
                "disagreements": list(self.disagreements), "fit_rms": dict(self.fit_rms)}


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


def _mode_maps(omega: np.ndarray, c: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Each mode's exact flow over a held step: ``Ad`` (n, 2, 2) and ``Bd`` (n, 2) of ``η̈ + c η̇ + ω² η = u``."""
    n = omega.size
    big = np.zeros((n, 3, 3))
    big[:, 0, 1] = 1.0
    big[:, 1, 0] = -omega**2
    big[:, 1, 1] = -c
    big[:, 1, 2] = 1.0
    flow = scipy.linalg.expm(big * h)
    return flow[:, :2, :2], flow[:, :2, 2]


def propagate(fe: FEModel, t: np.ndarray, u: np.ndarray, outputs: Sequence[str]) -> dict[str, np.ndarray]:
    """Outputs of the full linear FE model from rest under a torque held between samples, exactly.

    Parameters
    ----------
    fe : FEModel
        The full FE model (classical damping).
    t : ndarray, shape (n_t,)
        Uniform time grid [s].
    u : ndarray, shape (n_t,)
        Torque [N m]; ``u[k]`` is held on ``[t_k, t_{k+1})``.
    outputs : sequence of str
        Names from :data:`flexctrl.OUTPUTS`, or ``tip_acceleration`` [m/s²] (the tip position's second
        derivative).

    Returns
    -------
    dict of str to ndarray, shape (n_t,)
    """
    modes = modal_analysis(fe, method="dense")
    h = float(t[1] - t[0])
    Ad, Bd = _mode_maps(modes.omega, modes.modal_damping, h)
    b = modes.shapes.T @ np.asarray(fe.B).ravel()
    rows = {n: (fe.outputs["tip_position"] if n == "tip_acceleration" else fe.outputs[n]) @ modes.shapes
            for n in outputs}
    need_rate = "tip_acceleration" in outputs
    eta = np.empty((modes.omega.size, t.size))
    rate = np.empty_like(eta) if need_rate else None
    den = np.stack([np.ones_like(b), -(Ad[:, 0, 0] + Ad[:, 1, 1]), np.linalg.det(Ad)], axis=1)
    for i in range(modes.omega.size):
        a, bd = Ad[i], Bd[i] * b[i]
        # x[k+1] = Ad x[k] + Bd u[k]; H(z) = C adj(zI - Ad) Bd / det(zI - Ad)
        eta[i] = scipy.signal.lfilter([0.0, bd[0], a[0, 1] * bd[1] - a[1, 1] * bd[0]], den[i], u)
        if need_rate:
            rate[i] = scipy.signal.lfilter([0.0, bd[1], a[1, 0] * bd[0] - a[0, 0] * bd[1]], den[i], u)
    out = {}
    for name in outputs:
        if name == "tip_acceleration":
            acc = b[:, None] * u[None, :] - modes.modal_damping[:, None] * rate - (modes.omega**2)[:, None] * eta
            out[name] = rows[name] @ acc
        else:
            out[name] = rows[name] @ eta
    return out


class _Model:
    """Residuals of the record against the model at log-parameters θ, cached (one simulation per θ)."""

    def __init__(self, arm: Arm, data: Measurements, keys: tuple[str, ...]) -> None:
        self.arm, self.keys = arm, keys
        self.names = tuple(data.channels)
        tt, tv = data.torque
        dt = float(np.median(np.diff(tt)))
        for t, _ in data.channels.values():
            dt = min(dt, float(np.median(np.diff(t))))
        n = int(math.floor((data.t_end - data.t_start) / dt + 1e-9)) + 1
        self.t = data.t_start + dt * np.arange(n)
        # the torque each sample commanded, held until the next (zero before the first)
        idx = np.searchsorted(tt, self.t + 1e-9 * dt, side="right") - 1
        self.u = np.where(idx >= 0, tv[np.clip(idx, 0, None)], 0.0)
        self.data = {k: (t, v) for k, (t, v) in data.channels.items()}
        self.scale = {k: max(float(np.std(v)), 1e-300) for k, (_, v) in self.data.items()}
        self.evaluations = 0
        self._last: tuple[bytes, dict] | None = None

    def simulate(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        key = theta.tobytes()
        if self._last is None or self._last[0] != key:
            arm = with_values(self.arm, dict(zip(self.keys, np.exp(theta))))
            y = propagate(assemble(arm), self.t, self.u, self.names)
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
        for j in range(p):
            e = np.zeros_like(x)
            e[j] = step
            J[:, j] = ((self.residual(x + e) - self.residual(x - e)) / (2 * step) if central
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


def _solve(model: _Model, x0: np.ndarray, theta0: np.ndarray, max_nfev: int) -> np.ndarray:
    p = len(model.keys)
    x_scale = np.concatenate([np.ones(p), [model.scale[n] for n in model.names]])
    span = math.log(SEARCH_FACTOR)
    lo = np.concatenate([theta0 - span, np.full(x0.size - p, -np.inf)])
    hi = np.concatenate([theta0 + span, np.full(x0.size - p, np.inf)])
    sol = scipy.optimize.least_squares(model.residual, np.clip(x0, lo + 1e-12, hi - 1e-12), jac=model.jacobian,
                                       x_scale=x_scale, method="trf", bounds=(lo, hi),
                                       xtol=1e-10, ftol=1e-12, gtol=1e-10, max_nfev=max_nfev)
    return sol.x


def _fit(arm: Arm, data: Measurements, keys: tuple[str, ...], theta0: np.ndarray, max_nfev: int,
         staged: bool = True) -> tuple[_Model, np.ndarray]:
    """Output-error fit on growing windows (3 periods of the first mode, doubling), then each channel weighted by
    its own residual scatter and refitted: a long record's phase does not trap the fit in a wrong minimum."""
    omega1 = modal_analysis(assemble(with_values(arm, dict(zip(keys, np.exp(theta0))))), 1).flexible_omega[0]
    span = data.t_end - data.t_start
    window = 3 * 2 * math.pi / omega1 if staged else span
    x = None
    while True:
        part = data.window(data.t_start + window) if window < span else data
        model = _Model(arm, part, keys)
        if x is None:
            x = np.concatenate([theta0, np.zeros(len(model.names))])
            x[len(keys):] = [float(np.mean(model.data[n][1]) - np.mean(model.simulate(theta0)[n]))
                             for n in model.names]
        x = _solve(model, x, theta0, max_nfev)
        if window >= span:
            break
        window *= 2
    evaluations = model.evaluations
    r = model.residual(x)
    start = 0
    for n in model.names:  # weights from each channel's own residual scatter
        size = model.data[n][0].size
        model.scale[n] *= max(float(np.sqrt(np.mean(r[start:start + size] ** 2))), 1e-300)
        start += size
    model._last = None
    x = _solve(model, x, theta0, max_nfev)
    model.evaluations += evaluations
    return model, x


def _uncertainty(model: _Model, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Standard errors of the log-parameters, their correlation, and the identifiability warnings."""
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
    for i in range(p):
        if not std[i] <= LOG_STD_LIMIT:
            warnings.append(f"not identifiable: {model.keys[i]}: the record's sensitivity to it is below the "
                            f"noise (standard error {100 * std[i]:.3g} % of its value)")
    return std[:p], corr, warnings


def _edge_warnings(keys: tuple[str, ...], theta: np.ndarray, theta0: np.ndarray) -> list[str]:
    span = math.log(SEARCH_FACTOR)
    return [f"not identifiable: {k} ran to the edge of its search range ({SEARCH_FACTOR:g} times from its start)"
            for k, x, x0 in zip(keys, theta, theta0) if abs(x - x0) > span - 1e-3]


# -- the frequency route ----------------------------------------------------------------------------------------

def era_modes(data: Measurements, n_modes: int = 3, *, channel: str | None = None, order: int | None = None,
              t_start: float | None = None, decimate: int = 2, rows: int = 600) -> ModalEstimate:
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
    decimate : int
        Decimation factor (1: none); the modes sought must lie below the decimated Nyquist frequency.
    rows : int
        Rows and columns of the Hankel matrix (at most half the decimated samples).

    Returns
    -------
    ModalEstimate

    Raises
    ------
    RequestError
        No free decay of at least 200 samples after the torque ends.
    """
    import control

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
    if decimate > 1:
        yy = scipy.signal.decimate(yy, decimate, ftype="fir", zero_phase=True)
        dt *= decimate
    order = order or 2 * n_modes + 2
    rows = max(order + 1, min(rows, yy.size // 2 - 1))
    sysd, _ = control.eigensys_realization(yy, order, m=rows, n=rows, dt=dt)
    z = np.linalg.eigvals(sysd.A)
    z = z[(np.imag(z) > 1e-9) & (np.abs(z) > 0)]
    s = np.log(z) / dt
    omega = np.abs(s)
    zeta = -np.real(s) / omega
    take = np.argsort(omega)
    omega, zeta = omega[take], zeta[take]
    return ModalEstimate(frequencies_rad_s=omega[:n_modes], damping_ratios=zeta[:n_modes],
                         channel=channel, t_start=t_start, order=order)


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
             max_nfev: int = 50, staged: bool = True) -> Identification:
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

    Returns
    -------
    Identification

    Raises
    ------
    RequestError
        An unknown or conflicting fit key, a non-positive initial value, or a fitted arm the model file
        would refuse.
    """
    start = time.perf_counter()
    keys = _check_keys(arm, fit)
    initial = dict(initial or {})
    for key in initial:
        if key not in keys:
            raise RequestError(f"initial {key!r}: expected one of the fitted keys {', '.join(keys)}")
    x0 = []
    for key in keys:
        value = float(initial.get(key, _current(arm, key) or _seed(arm, key)))
        if not (math.isfinite(value) and value > 0):
            raise RequestError(f"initial {key} = {value!r}: expected a positive number")
        x0.append(value)
    theta0 = np.log(x0)
    model, x = _fit(arm, data, keys, theta0, max_nfev, staged)
    std, corr, warnings = _uncertainty(model, x)
    p = len(keys)
    warnings = _edge_warnings(keys, x[:p], theta0) + warnings
    values = np.exp(x[:p])
    with np.errstate(over="ignore"):  # an unidentified parameter's interval may reach infinity
        ci = np.stack([np.exp(x[:p] - _Z95 * std), np.exp(x[:p] + _Z95 * std)], axis=1)
    fitted = with_values(arm, dict(zip(keys, values)))
    r = model.residual(x)
    rms, start_row = {}, 0
    for n in model.names:
        size = model.data[n][0].size
        rms[n] = float(np.sqrt(np.mean(r[start_row:start_row + size] ** 2)) * model.scale[n])
        start_row += size
    before, zeta_before = _modes(arm, n_modes)
    after, zeta_after = _modes(fitted, n_modes)
    era = None
    if frequency_route:
        try:
            era = era_modes(data, n_modes)
        except RequestError as exc:
            warnings.append(f"frequency route not run: {exc}")
    return Identification(
        keys=keys, values=values, std=values * std, ci95=ci, initial=np.exp(theta0), correlation=corr,
        offsets=MappingProxyType({n: float(o) for n, o in zip(model.names, x[p:])}),
        fit_rms=MappingProxyType(rms), warnings=tuple(warnings), arm=fitted,
        frequencies_rad_s=MappingProxyType({"before": before, "after": after,
                                            "measured": era.frequencies_rad_s if era else np.zeros(0)}),
        damping_ratios=MappingProxyType({"before": zeta_before, "after": zeta_after,
                                         "measured": era.damping_ratios if era else np.zeros(0)}),
        era=era, disagreements=tuple(_compare(era, after)), cost_evaluations=model.evaluations,
        wall_time_s=time.perf_counter() - start)
