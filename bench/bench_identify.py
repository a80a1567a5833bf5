"""Identification of the paper's arm from a referee record (issue 21): speed, accuracy, interval coverage.

Run: ``PYTHONPATH=. python bench/bench_identify.py [--repeats N]``.  The "measured" record is the
geometrically nonlinear referee's (``fc.simulate_nonlinear``, dt 1e-4 by default) on the bundled arm at 32 elements
(``--referee-dt``) with E 5 % higher, a 0.1 kg tip mass and Rayleigh damping of 0.5 % / 0.3 % on the first two modes, under a
+-0.2 N m, 0.5 s bang-bang, read at 1 kHz with 1e-4 rad noise and a 0.01 rad offset, 3 s long.

- the 4-parameter fit (E, tip mass, Rayleigh alpha and beta, plus the offset) from the file's values: wall
  time paired with a baseline a user would write — the same ``least_squares`` on ``fc.simulate(scheme=
  "exact")`` with scipy's own finite-difference Jacobian, the offset a fifth parameter, whole record;
- the errors against the truth; the ERA route's frequencies;
- coverage of the 95 % intervals over N noise draws (default 100; each fit started from the first fit's
  values, ``staged=False``).

``--own N``: instead, the bundled 4-element file's own values (E 2e11, tip mass 0, undamped) back from
flexctrl's own records at 1 ms (hub angle, tip position, root moment): ``simulate(scheme="exact")`` with white
noise of 1e-3 of each channel's peak, N draws, default keys — coverage of the 95 % intervals (two truths at
the bound 0), how often a key sits at the bound, the z spread; and the noise-free Newmark record ``flexctrl
simulate`` writes (1e-4 s), read held and linear, against the truth (docs/identify-notes.md, third slice).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

import flexctrl as fc  # noqa: E402
from _benchutil import machine_info, paired  # noqa: E402
from flexctrl.identify import identify, with_values  # noqa: E402
from flexctrl.measurements import Measurements  # noqa: E402

FIT4 = ("arm.youngs_modulus", "arm.tip_mass", "damping.rayleigh_alpha", "damping.rayleigh_beta")


def referee(dt: float = 5e-5):
    arm = fc.load_arm(fc.bundled_model(), elements=32)
    stiffer = tuple(dataclasses.replace(s, youngs_modulus=1.05 * s.youngs_modulus) for s in arm.segments)
    undamped = dataclasses.replace(arm, segments=stiffer, tip_mass=0.1)
    w = fc.modal_analysis(fc.assemble(undamped), 2).flexible_omega
    alpha, beta = np.linalg.solve([[1 / (2 * w[0]), w[0] / 2], [1 / (2 * w[1]), w[1] / 2]], [0.005, 0.003])
    true = dataclasses.replace(undamped, damping=fc.Damping(rayleigh=(alpha, beta)))
    start = time.perf_counter()
    ref = fc.simulate_nonlinear(true, fc.TorqueProfile("bangbang", amplitude=0.2, duration=0.5), 3.0, dt,
                                linearity=False, outputs=["hub_angle"])
    step = int(round(1e-3 / dt))  # the 1 kHz encoder
    print(f"referee    {time.perf_counter() - start:.2f} s ({ref.t.size - 1} nonlinear steps of {dt:g} s, "
          f"{ref.backend})")
    return (arm, true, np.array([2.1e11, 0.1, alpha, beta]), ref.t[::step], ref.u[::step],
            ref.y["hub_angle"][::step])


def _fmt(a, precision: int = 2) -> str:
    return np.array2string(np.asarray(a), formatter={"float_kind": lambda v: f"{v:.{precision}e}"})


def noisy(t, u, hub, seed):
    y = hub + 0.01 + 1e-4 * np.random.default_rng(seed).standard_normal(t.size)
    return Measurements("", (t, u), {"hub_angle": (t, y)})


def baseline_fit(arm, data):
    """What a user would write: least_squares on flexctrl.simulate, scipy's own Jacobian, offset as a parameter."""
    t, u = data.torque
    y_meas = data.channels["hub_angle"][1]
    x0 = np.log([arm.segments[0].youngs_modulus, 0.05 * arm.mass, 0.1, 1e-5])

    def residual(x):
        model = with_values(arm, dict(zip(FIT4, np.exp(x[:4]))))
        y = fc.simulate(fc.assemble(model), u, t[-1], t[1] - t[0], scheme="exact", outputs=["hub_angle"])
        return (y.y["hub_angle"] + x[4] - y_meas) / 1e-4

    sol = scipy.optimize.least_squares(residual, np.append(x0, 0.0), x_scale=np.append(np.ones(4), 1e-2),
                                       xtol=1e-10, ftol=1e-12, gtol=1e-10, max_nfev=200)
    return np.exp(sol.x[:4]), sol.nfev


OWN_OUTPUTS = ("hub_angle", "tip_position", "root_moment")
DEFAULT_FIT = ("arm.youngs_modulus", "arm.tip_mass", "damping.modal_ratio")


def own_records(repeats: int) -> None:
    """The model's own values from its own records (``--own``)."""
    arm = fc.load_arm(fc.bundled_model())
    fe = fc.assemble(arm)
    torque = arm.scenarios["paper"].torque
    truth = np.array([2e11, 0.0, 0.0])

    def sampled(run, noise, seed):
        rng = np.random.default_rng(seed)
        t = run.t[::10]
        return Measurements("", (t, run.u[::10]), {n: (t, run.y[n][::10] + noise * np.abs(run.y[n]).max()
                                                       * rng.standard_normal(t.size)) for n in OWN_OUTPUTS})

    exact = fc.simulate(fe, torque, 2.0, 1e-4, scheme="exact", outputs=list(OWN_OUTPUTS))
    hits, bound, widened, z = np.zeros(3, int), np.zeros(3, int), 0, []
    t0 = time.perf_counter()
    for seed in range(100, 100 + repeats):
        r = identify(arm, sampled(exact, 1e-3, seed), fit=DEFAULT_FIT, bootstrap=0, frequency_route=False)
        hits += (r.ci95[:, 0] <= truth) & (truth <= r.ci95[:, 1])
        bound += np.array([k in r.at_bound for k in r.keys])
        widened += any(w.startswith("intervals widened") for w in r.warnings)
        z.append((r.values - truth) / r.std)
    z = np.array(z)
    print(f"own exact record, 1e-3 noise: coverage {dict(zip(DEFAULT_FIT, hits.tolist()))} of {repeats}; at the "
          f"bound {bound.tolist()}; widened {widened}; z mean {_fmt(z.mean(0))} std {_fmt(z.std(0))} "
          f"({time.perf_counter() - t0:.1f} s)")
    newmark = fc.simulate(fe, torque, 2.0, 1e-4, outputs=list(OWN_OUTPUTS))
    for hold in ("zoh", "linear"):
        r = identify(arm, sampled(newmark, 0.0, 0), fit=DEFAULT_FIT, bootstrap=0, frequency_route=False,
                     torque_hold=hold)
        print(f"own Newmark record, {hold:>6}: " + "; ".join(
            f"{k} {v:.6g} [{lo:.6g}, {hi:.6g}]" for k, v, (lo, hi) in zip(r.keys, r.values, r.ci95)))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--own", type=int, default=0, metavar="N",
                        help="the bundled file's own values from N noisy exact records instead (see above)")
    parser.add_argument("--referee-dt", type=float, default=5e-5,
                        help="the referee's step [s], dividing 1 ms (its trapezoidal error biases E by ~0.8 std at "
                             "1e-4, ~0.2 std at 5e-5)")
    args = parser.parse_args()
    print(machine_info())
    if args.own:
        own_records(args.own)
        return
    arm, true, truth, t, u, hub = referee(args.referee_dt)
    data = noisy(t, u, hub, 0)
    runs = paired({"flexctrl.identify": lambda: identify(arm, data, fit=FIT4),
                   "baseline": lambda: baseline_fit(arm, data),
                   "no bootstrap": lambda: identify(arm, data, fit=FIT4, bootstrap=0, frequency_route=False)},
                  rounds=3, budget_s=90.0)
    fit, (base_values, base_nfev) = runs["flexctrl.identify"]["result"], runs["baseline"]["result"]
    print(f"fit        {runs['flexctrl.identify']['median']:.2f} s median of {runs['flexctrl.identify']['pairs']}"
          f" (target <= 10 s), {fit.cost_evaluations} simulations")
    bare = runs["no bootstrap"]["median"]
    print(f"           of which the fit alone {bare:.2f} s; bootstrap (30 refits) + ERA + mode fit "
          f"{runs['flexctrl.identify']['median'] - bare:.2f} s")
    print(f"baseline   {runs['baseline']['median']:.2f} s ({runs['baseline']['ratio']:.2f}x, {base_nfev} residual "
          f"evaluations), rel. errors {_fmt(base_values / truth - 1, precision=2)}")
    modes = fc.modal_analysis(fc.assemble(true), 3)
    print(f"errors     {dict(zip(FIT4, np.round(fit.values / truth - 1, 6)))}")
    print(f"           std/value {_fmt(fit.std / fit.values, precision=2)}, bootstrap "
          f"{_fmt(fit.bootstrap_std / fit.values, precision=2)}")
    if fit.mode_fit is not None:
        print(f"frequency route errors {_fmt(fit.mode_fit.values / truth - 1, precision=2)}, std/value "
              f"{_fmt(fit.mode_fit.std / fit.mode_fit.values, precision=2)}; disagreements "
              f"{list(fit.disagreements)}")
    print(f"frequencies after/truth - 1 {_fmt(fit.frequencies_rad_s['after'] / modes.flexible_omega[:3] - 1, precision=2)}")
    print(f"damping     after/truth - 1 {_fmt(fit.damping_ratios['after'] / modes.damping_ratio[:3] - 1, precision=2)}")
    print(f"ERA         measured/fit - 1 {_fmt(fit.frequencies_rad_s['measured'] / fit.frequencies_rad_s['after'] - 1, precision=2)}"
          f", damping {_fmt(fit.damping_ratios['measured'], precision=4)}")
    print(f"warnings   {list(fit.warnings)}; fit_rms {dict(fit.fit_rms)}")
    start_values = dict(zip(fit.keys, fit.values))
    hits, z = np.zeros(4, int), []
    t0 = time.perf_counter()
    for seed in range(1, args.repeats + 1):
        r = identify(arm, noisy(t, u, hub, seed), fit=FIT4, initial=start_values, staged=False,
                     frequency_route=False, bootstrap=0)
        hits += (r.ci95[:, 0] <= truth) & (truth <= r.ci95[:, 1])
        z.append(np.log(r.values / truth) / (r.std / r.values))
    z = np.array(z)
    print(f"coverage   {dict(zip(FIT4, hits.tolist()))} of {args.repeats} ({time.perf_counter() - t0:.1f} s)")
    print(f"           z = log(value/truth)/std: mean {_fmt(z.mean(0), precision=2)}, "
          f"std {_fmt(z.std(0), precision=2)} (1 if the intervals are honest)")


if __name__ == "__main__":
    main()
