"""Robustness to the payload: one torque plan for several payloads.

A plan made for the bare arm rings when the arm carries a payload it did not
know of.  Planning over several plant variants at once (a robust plan) keeps
the residual vibration small across the range.  The plans use rigid + 2 modes
and are replayed on the full 32-element arm (every mode of a converged mesh).
"""

import dataclasses

import numpy as np

import flexctrl as fc


def worst_vibration(plan, variants):
    worst = 0.0
    for fe in variants:
        r = fc.simulate(fe, plan.profile(), plan.final_time_s + 1.5, 1e-4, scheme="exact", outputs=["tip_deflection"])
        worst = max(worst, np.abs(r.y["tip_deflection"][r.t >= plan.final_time_s]).max())
    return worst


def main(payloads=(0.02, 0.04)):
    arm = fc.load_arm(fc.bundled_model(), elements=32)  # a converged mesh for the replays
    fe = fc.assemble(arm)
    variants = [fc.assemble(dataclasses.replace(arm, tip_mass=m)) for m in payloads]
    nominal = fc.plan_move(fe, 0.5, final_time=2.0, torque_max=0.6, n_modes=2)
    robust = fc.plan_move(fe, 0.5, final_time=2.0, torque_max=0.6, n_modes=2, variants=variants,
                          objective={"energy": 1e-6, "vibration": 1.0})
    result = {"nominal": worst_vibration(nominal, variants), "robust": worst_vibration(robust, variants)}
    print(f"worst residual tip deflection over payloads {payloads} kg: "
          f"nominal plan {result['nominal']:.2e} m, robust plan {result['robust']:.2e} m")
    return result


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    result = main()
    fig, ax = plt.subplots()
    ax.bar(list(result), [v * 1e3 for v in result.values()])
    ax.set_ylabel("worst residual tip deflection [mm]")
    fig.savefig("robustness.png")
    print("wrote robustness.png")
