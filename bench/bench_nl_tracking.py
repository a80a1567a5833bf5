"""Benchmark: the TV-LQG tracking a plan made on the nonlinear arm, on the referee (issue 20, item 2).

The problem (issue 20)
    The paper's arm (bundled model, no hub inertia), 3 rad rest-to-rest in 1.2 s under |tau| <= 20 N m,
    planned on the nonlinear arm (120 intervals, 4 or 6 modes), tracked from the hub encoder (noise
    1e-4 rad) at 1 kHz on the 32-element referee (dt = 1e-4) with a 0.1 kg payload nobody told the
    plan or the controller; residual = tip RMS over the second after the move.

Rows (same run, BLAS pinned to one thread, paired medians)
    linearisation   the plan linearised per 1 ms period: the Runge-Kutta period map's Jacobians by
                    CasADi at every sample (``sample_map``, the strongest alternative: the first
                    implementation) against ``trajectory_model`` (one Jacobian of f at the period's
                    midpoint, held by a batched matrix exponential); ratio printed.
    build           ``tvlqg_controller(plan, ..., **TRACKING_DESIGN)``: linearisation, payload column,
                    both Riccati recursions, the goal's DAREs.
    replay          2.2 s closed loop on the loaded referee.
Then one run of each design choice on the loaded referee (final error, residual, or the referee's failure).

Run:  python bench/bench_nl_tracking.py [--rounds 3] [--modes 4]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchutil import machine_info, paired  # noqa: E402

import flexctrl as fc  # noqa: E402
from flexctrl.metrics import residual_after  # noqa: E402
from flexctrl.nl_tracking import (ENCODER_NOISE_STD, PAYLOAD_ERROR_KG, TRACKING_DESIGN, sample_map,  # noqa: E402
                                  trajectory_model, tvlqg_controller)
from flexctrl.planner import plan_move  # noqa: E402

ANGLE, TIME, TORQUE = 3.0, 1.2, 20.0


def per_sample_jacobians(plan) -> np.ndarray:
    """The first implementation: the period map and its Jacobians called sample by sample."""
    pm = plan.model
    step = sample_map(pm, 1e-3)
    n_t = round(TIME / 1e-3)
    u = plan.profile().cell_means(np.arange(n_t + 1) * 1e-3)
    x, A = np.zeros(pm.n_states), np.empty((n_t, pm.n_states, pm.n_states))
    for k in range(n_t):
        nxt, A_k, _ = step(x, u[k])
        x, A[k] = np.asarray(nxt).ravel(), np.asarray(A_k)
    return A


def replay(fe, controller):
    loaded = fc.assemble(dataclasses.replace(fe.arm, tip_mass=fe.arm.tip_mass + PAYLOAD_ERROR_KG))
    try:
        r = fc.simulate_closed_loop(loaded, controller, TIME + 1.0, 1e-4, target=ANGLE, torque_max=TORQUE,
                                    sensor_noise=ENCODER_NOISE_STD, seed=0, nonlinear=True)
    except ValueError as e:  # the referee's Newton or range: the design spilled over
        return str(e).split(":")[0]
    res = residual_after(r.t, r.y, fe.arm.length * ANGLE, TIME)
    return f"final {1e3 * (r.y['hub_angle'][-1] - ANGLE):+.2f} mrad, residual {1e3 * res['residual_tip_rms_m']:.3f} mm"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--modes", type=int, default=4)
    args = ap.parse_args()
    print(machine_info(1))
    fe = fc.assemble(fc.load_arm(fc.bundled_model(), elements=32))
    plan = plan_move(fe, ANGLE, final_time=TIME, torque_max=TORQUE, n_modes=args.modes, intervals=120,
                     model="nonlinear")
    t = paired({"per-sample Jacobians": lambda: per_sample_jacobians(plan),
                "trajectory_model": lambda: trajectory_model(plan.model, plan, ANGLE)}, args.rounds)
    ref = t["per-sample Jacobians"]["result"]
    gap = (np.abs(t["trajectory_model"]["result"].A - ref).max(axis=(1, 2)) / np.abs(ref).max(axis=(1, 2))).max()
    print(f"linearisation  per-sample {t['per-sample Jacobians']['median']:.2f} s, trajectory_model "
          f"{t['trajectory_model']['median']:.2f} s, ratio {t['trajectory_model']['ratio']:.3f}; largest |ΔA_k| / max |A_k| {gap:.2e}")
    built = {}

    def build():
        built["c"] = tvlqg_controller(plan, ANGLE, torque_max=TORQUE, **TRACKING_DESIGN)[0]

    t = paired({"build": build, "replay": lambda: replay(fe, built["c"])}, args.rounds)
    print(f"build {t['build']['median']:.2f} s, replay (2.2 s) {t['replay']['median']:.2f} s: "
          f"{t['replay']['result']}")
    bundled = {"weights": {"tip_position": 100.0, "modal_energy": 10.0, "torque": 1.0}, "process_noise": 1e-3,
               "sensor_noise": 1e-6}
    rows = {"TRACKING_DESIGN": dict(TRACKING_DESIGN),
            "without the payload state": {**TRACKING_DESIGN, "payload_std": None},
            "without the roll-off": {**TRACKING_DESIGN, "roll_off": None},
            "bundled LQG's weights and noise": bundled,
            "bundled + payload state": {**bundled, "payload_std": 0.2}}
    for name, design in rows.items():
        print(f"  {name:>32}: {replay(fe, tvlqg_controller(plan, ANGLE, torque_max=TORQUE, **design)[0])}")
    r = fc.simulate_nonlinear(fc.assemble(dataclasses.replace(fe.arm, tip_mass=fe.arm.tip_mass + PAYLOAD_ERROR_KG)),
                              plan.profile(), TIME + 1.0, 1e-4, outputs=["tip_position", "hub_angle"], linearity=False)
    res = residual_after(r.t, r.y, fe.arm.length * ANGLE, TIME)
    print(f"  {'open loop (the plan alone)':>32}: final {1e3 * (r.y['hub_angle'][-1] - ANGLE):+.2f} mrad, residual "
          f"{1e3 * res['residual_tip_rms_m']:.3f} mm")


if __name__ == "__main__":
    main()
