"""Discrete LQR on the reduced plant, verified against the full FE model.

The weights are physical — tip-position error, modal (vibration) energy and
torque — and the regulator acts on rigid + 6 modal states of the full model at
1 kHz with a 1 N m torque limit.  The spec verifies it on the converged
32-element arm (``verify_elements``): the 58 modes the regulator does not read
are left exactly where they are, on the unit circle of the undamped arm, so
the honest verdict is "marginal", not "unstable".  Against a rigid-model
bang-bang of the same torque, the arm is left still instead of ringing forever.
"""

import flexctrl as fc


def main() -> fc.MoveComparison:
    arm = fc.load_arm(fc.bundled_model())
    fe = fc.assemble(arm)
    comparison = fc.compare_move(fe, arm.controls["lqr"])
    ol, cl = comparison.metrics["open_loop"], comparison.metrics["closed_loop"]
    print(f"verified on {comparison.elements} elements: full-order closed loop {comparison.stability} "
          f"({len(comparison.verdict.marginal_modes)} modes untouched on the unit circle)")
    print(f"residual tip vibration: open loop {ol['residual_tip_rms_m']:.2e} m, LQR {cl['residual_tip_rms_m']:.2e} m")
    return comparison


if __name__ == "__main__":
    print("wrote", fc.plot_move_comparison(main(), "lqr.png"))
