"""Is the linear model still true?  The same input on the linear and the nonlinear arm, compared.

The linear FE model is the nonlinear arm's linearisation about rest: its error
grows with the motion (as τ² relative to the peak at small torque, since the
planar motion is odd in the torque).  A verdict compares the two runs'
``tip_deflection`` and ``hub_angle`` histories, relative to the nonlinear
run's peak, against :data:`LINEARITY_LIMIT`; it also says whether the
nonlinear referee itself stayed within its own range (elastic rotations up to
:data:`flexctrl.nl_model.SLOPE_LIMIT`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .nl_model import SLOPE_LIMIT

__all__ = ["LINEARITY_LIMIT", "linearity_line", "linearity_verdict"]

#: Largest relative linear-vs-nonlinear difference for which the linear model is called valid.
LINEARITY_LIMIT = 0.05


def linearity_verdict(nonlinear: Mapping[str, np.ndarray], linear: Mapping[str, np.ndarray],
                      peak_rate: float, slope: float = 0.0, limit: float = LINEARITY_LIMIT) -> dict:
    """Is the linear model still true?  Largest difference of the same input, relative to the peak.

    Parameters
    ----------
    nonlinear, linear : mapping of str to ndarray, shape (n_t,)
        ``tip_deflection`` and ``hub_angle`` of both runs.
    peak_rate : float
        Largest rotation rate of the nonlinear run [rad/s].
    slope : float
        Largest elastic slope of the nonlinear run [rad].
    limit : float
        Largest relative difference called valid.

    Returns
    -------
    dict
        ``tip_deflection_rel``, ``hub_angle_rel``, ``peak_rate_rad_s``, ``valid`` (the linear
        model), and ``elastic_slope_max_rad``, ``referee_valid`` (the nonlinear model itself:
        slopes up to :data:`SLOPE_LIMIT`).
    """
    out = {}
    for name in ("tip_deflection", "hub_angle"):
        peak = float(np.max(np.abs(nonlinear[name])))
        diff = float(np.max(np.abs(nonlinear[name] - linear[name])))
        out[f"{name}_rel"] = diff / peak if peak > 0 else 0.0
    out["peak_rate_rad_s"] = float(peak_rate)
    out["valid"] = bool(max(out["tip_deflection_rel"], out["hub_angle_rel"]) <= limit)
    out["elastic_slope_max_rad"] = float(slope)
    out["referee_valid"] = bool(slope <= SLOPE_LIMIT)
    return out


def linearity_line(verdict: Mapping) -> str:
    """The one printed line of a linearity verdict."""
    state = "valid" if verdict["valid"] else f"NOT valid (above {100 * LINEARITY_LIMIT:g} %)"
    line = (f"linearity: linear model {state}: tip deflection off by {100 * verdict['tip_deflection_rel']:.3g} %, "
            f"hub angle by {100 * verdict['hub_angle_rel']:.3g} % of peak; peak rate "
            f"{verdict['peak_rate_rad_s']:.3g} rad/s")
    if not verdict.get("referee_valid", True):
        line += (f"; the nonlinear referee itself is stretched (elastic slope {verdict['elastic_slope_max_rad']:.3g} "
                 f"rad > {SLOPE_LIMIT:g})")
    return line
