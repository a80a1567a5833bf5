"""Discrete LQR on the reduced plant, verified against the full FE model.

The weights are physical — tip-position error, modal (vibration) energy and
torque — and the regulator acts on rigid + 6 modal states of the full model at
1 kHz with a 1 N m torque limit.  The spec verifies it on the converged
32-element arm (``verify_elements``) with the 0.1 % modal damping it declares
(``verify_damping``, a light metal link's): there the loop is stable.  On the
undamped idealisation the 58 modes the regulator does not read are left
exactly where they are, on the unit circle, so the honest verdict there is
"marginal", not "unstable".  Against a rigid-model bang-bang of the same
torque, the arm is left still instead of ringing on.
"""

import dataclasses

import flexctrl as fc


def main() -> fc.MoveComparison:
    arm = fc.load_arm(fc.bundled_model())
    fe = fc.assemble(arm)
    spec = arm.controls["lqr"]
    declared = fc.compare_move(fe, spec)
    print(f"verified on {declared.elements} elements with {100 * declared.verify_damping:g} % modal damping: "
          f"full-order closed loop {declared.stability}")
    comparison = fc.compare_move(fe, dataclasses.replace(spec, verify_damping=None))  # the undamped idealisation
    ol, cl = comparison.metrics["open_loop"], comparison.metrics["closed_loop"]
    print(f"undamped: full-order closed loop {comparison.stability} "
          f"({len(comparison.verdict.marginal_modes)} modes untouched on the unit circle)")
    print(f"residual tip vibration: open loop {ol['residual_tip_rms_m']:.2e} m, LQR {cl['residual_tip_rms_m']:.2e} m")
    return comparison


if __name__ == "__main__":
    print("wrote", fc.plot_move_comparison(main(), "lqr.png"))
