"""How far below the rigid bang-bang the scheduled LQG's residual vibration can go: the encoder-noise floor.

Run: ``PYTHONPATH=. python bench/bench_residual_floor.py [--quick]``.

Issue 19 asks the bundled ``[control.lqg]`` of the paper's arm to leave, on every arm of the 13 × 5 grid
(tip mass 0–1.2 kg, E 1.8e11–2.2e11 Pa, modal damping 1e-3, 32 elements), a residual tip vibration
(RMS tip error over the last quarter of the 5 s run, as :func:`flexctrl.verify_move` measures it) at least
100× below the rigid bang-bang's.  The bang-bang (±τ_max, the rigid minimum time) ends at the target exactly
and leaves whatever the flexible modes hold at that instant: near zero where its duration is close to a
whole number of first-mode periods.  The loop, however, reads a hub encoder with the spec's simulated noise
(``noise_std`` 1e-4 rad at 1 kHz) and turns some of it into tip motion even when told to stay still.  So for
each grid arm this measures, for the schedule's design at that payload:

* ``bangbang``: the rigid bang-bang's residual, open loop (the certificate's);
* ``floor``: the loop told to stay put (target 0), with the declared encoder noise, seeds 0-2: the smallest
  residual any move measured this way can show with this design and sensor;
* ``step``: the spec's move, as the certificate runs it (:func:`flexctrl.certify.check_arm`: the target as
  a step, the torque saturating);
* ``step_clean``: the same without the encoder noise;
* ``tracked``, ``tracked_clean``: the move as a two-degree-of-freedom loop — a rest-to-rest plan on the
  design model (:func:`flexctrl.plan_move`, minimum energy, ``|τ| <= 0.7 τ_max``, 1.15 × its rigid
  time) as feedforward torque, the design plant's hub angle under it as the reference the LQG regulates
  the encoder's reading to.

and prints per arm the factor ``bangbang / 100 / floor``: below 1, the issue's 100× is under the noise
floor of this sensor on that arm.  The plan is made on the schedule's arm (nominal E), as the design is.

Measured (2026-12-24, 65 arms in 14 s):

* the floor is 7.0e-6 to 1.2e-5 m over the grid (the three seeds' smallest), and on **15 of the 65 arms the
  bang-bang leaves less than 100x it** — down to 7.3e-5 m at 0.3 kg, 2.2e11 Pa, where 100x below is
  7.3e-7 m, 14x under the floor.  Slower observers do not move it: process noise 1e-2 … 1e-5 gives
  3.8e-6 to 1.5e-5 m at 0.3 and 1.0 kg, E 2.2e11 (the floor is the rigid loop answering the encoder);
* ``step``: >= 100x on 3 of 65 arms, down to 0.009x; the heavy arms are still finishing their move
  (2.6e-2 m at 1.2 kg: at most 1 N m on up to 3.6 kg m^2 of hub inertia).  Without noise the same to 3
  digits: it is the move, not the noise;
* ``tracked``: the move finishes at the floor where the plan's model is right (1.0e-5 to 1.3e-5 m at
  nominal E, every payload but 0.2 kg: 4.3e-5 m) but on the arms with E off by 5-10 % the loop regulates the reading to the nominal
  model's hub angle and rings (up to 3.6e-3 m): >= 100x on 19 of 65 arms.  It would also be far more
  than 2x above a per-arm redesign, whose plan is exact.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

import flexctrl as fc  # noqa: E402
from flexctrl.certify import check_arm, grid_values, judged_arm  # noqa: E402
from flexctrl.limits import rigid_move_time  # noqa: E402
from flexctrl.metrics import move_metrics  # noqa: E402
from flexctrl.workflows import anti_windup_vector, verify_move  # noqa: E402


BOX = {"arm.tip_mass": (0.0, 1.2), "arm.youngs_modulus": (1.8e11, 2.2e11)}
ZETA = 1e-3
PLAN_TORQUE = 0.7  # of torque_max: the feedback keeps the rest
PLAN_STRETCH = 1.15  # of the plan's own rigid minimum time


def planned_move(fe_design, modes_design, spec):
    """Feedforward torque and hub-angle reference on the controller's samples, from a plan on the design model."""
    T = PLAN_STRETCH * rigid_move_time(spec.target, fe_design.hub_axis_inertia, PLAN_TORQUE * spec.torque_max)
    plan = fc.plan_move(fe_design, spec.target, final_time=T, torque_max=PLAN_TORQUE * spec.torque_max,
                        n_modes=spec.n_modes, modes=modes_design)
    ts = spec.sample_time
    n_s = round(spec.t_end / ts)
    profile = plan.profile()
    u_ff = profile.cell_means(np.arange(n_s + 1) * ts)
    reference = fc.simulate(fe_design, profile, n_s * ts, ts, modes=modes_design, outputs=["hub_angle"]).y["hub_angle"]
    return plan, u_ff, reference[None, :n_s]


def residual(cl, spec, fe, target):
    return move_metrics(cl.t, cl.y, cl.u, target, fe.arm.length, 0.75 * spec.t_end)["residual_tip_rms_m"]


def main(quick: bool = False) -> None:
    base = fc.load_arm(fc.bundled_model())
    spec = base.controls["lqg"]
    arm = dataclasses.replace(base, elements=spec.verify_elements)
    values = grid_values(BOX, (4, 2) if quick else (13, 5))
    print(f"[control.lqg] of the paper arm, {spec.verify_elements} elements, zeta {ZETA}, encoder noise "
          f"{spec.noise_std} rad, target {spec.target} rad, residual over the last quarter of {spec.t_end} s")
    print(f"{'kg':>5} {'E':>8} {'bangbang':>9} {'floor':>17} {'step':>9} {'step_cl':>9} {'tracked':>9} {'trk_cl':>9}"
          f" {'T_plan':>6}  bangbang/100/floor")
    rows = []
    start = time.perf_counter()
    for m in values["arm.tip_mass"]:
        designed = fc.assemble(spec.scheduled_arm(dataclasses.replace(arm, tip_mass=float(m))))
        designed_modes = fc.modal_analysis(designed, method="dense")
        design = fc.design_controller(designed, spec, designed_modes)
        K, aw = design.controller, anti_windup_vector(design)
        plan, u_ff, reference = planned_move(designed, designed_modes, spec)
        for E in values["arm.youngs_modulus"]:
            here = {"arm.tip_mass": float(m), "arm.youngs_modulus": float(E)}
            # the certificate's own numbers of this arm: the step move and the bang-bang
            check = check_arm(design, arm, here, ZETA, redesign=False, bangbang=True, margins=False)
            step, bb = check.residual_tip_rms_m, check.bangbang_residual_tip_rms_m
            fe = fc.assemble(judged_arm(arm, here, ZETA))
            modes = fc.modal_analysis(fe, method="dense")
            run = dict(torque_max=spec.torque_max, modes=modes, anti_windup=aw)
            floor = [residual(fc.simulate_closed_loop(fe, K, spec.t_end, spec.dt, target=0.0, sensor_noise=spec.noise_std,
                                                      seed=seed, **run), spec, fe, 0.0) for seed in (0, 1, 2)]
            step_clean = verify_move(fe, K, dataclasses.replace(spec, noise_std=(0.0,)), modes, anti_windup=aw)[1][
                "residual_tip_rms_m"]
            tracked = [residual(fc.simulate_closed_loop(fe, K, reference.shape[1] * spec.sample_time, spec.dt, target=0.0,
                                                        sensor_noise=noise, seed=spec.seed, feedforward=u_ff,
                                                        reference=reference, **run), spec, fe, spec.target)
                       for noise in (spec.noise_std, 0.0)]
            rows.append((m, E, bb, min(floor), step, step_clean, *tracked))
            print(f"{m:5.2f} {E:8.2e} {bb:9.2e} {min(floor):8.2e}-{max(floor):8.2e} {step:9.2e} {step_clean:9.2e} "
                  f"{tracked[0]:9.2e} {tracked[1]:9.2e} {plan.final_time_s:6.2f}  {bb / 100 / min(floor):8.3g}",
                  flush=True)
    r = np.array(rows)
    below = r[:, 2] / 100 < r[:, 3]
    print(f"\n{len(rows)} arms in {time.perf_counter() - start:.0f} s")
    print(f"arms where 100x below the bang-bang is under the noise floor (bangbang/100 < floor): {below.sum()} of "
          f"{len(rows)}; the smallest bangbang/100/floor {np.min(r[:, 2] / 100 / r[:, 3]):.3g} at "
          f"{r[np.argmin(r[:, 2] / r[:, 3]), 0]:.2f} kg, {r[np.argmin(r[:, 2] / r[:, 3]), 1]:.2e} Pa")
    print(f"noise floor over the grid: {r[:, 3].min():.2e} to {r[:, 3].max():.2e} m")
    for i, name in ((4, "step"), (5, "step, no noise"), (6, "tracked plan"), (7, "tracked plan, no noise")):
        ratio = r[:, 2] / r[:, i]
        print(f"{name:>24}: smallest factor below the bang-bang {ratio.min():.3g}, arms at >= 100x "
              f"{(ratio >= 100).sum()} of {len(rows)}; largest residual {r[:, i].max():.2e} m")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
