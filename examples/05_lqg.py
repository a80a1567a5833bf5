"""LQG from the hub encoder alone, and the spillover check on the converged arm.

A Kalman filter estimates rigid + 6 modes from the encoder; the LQG is one LTI
compensator (inputs ``hub_angle`` and ``target``, output ``torque``).  It is
verified on the full 32-element arm, whose 58 other modes it does not know,
with the 0.1 % modal damping the spec declares (``verify_damping``): no real
link is undamped.  On the undamped idealisation a sampled controller always
pushes some truncated modes a hair outside the unit circle (observation
spillover); what a design can do is keep that so small that a vanishing
structural damping removes it.  The bundled design puts a 2nd-order low-pass
at 100 rad/s into its design plant (``roll_off``), so the controller rolls off
above it and the truncated band sees almost no gain: its damping margin ζ* is
about 7e-6, against ~2.5e-3 for the same LQG without the roll-off on rigid + 4
modes.
"""

import flexctrl as fc


def main():
    arm = fc.load_arm(fc.bundled_model())
    spec = arm.controls["lqg"]
    fe = fc.verification_model(arm, spec)  # the 32-element arm
    modes = fc.modal_analysis(fe)
    design = fc.design_controller(fe, spec, modes)
    declared = fc.with_modal_damping(modes, spec.verify_damping)  # the arm the spec declares
    verdict = fc.closed_loop_verdict(fe, design.controller, modes=declared)
    zeta = fc.damping_margin(fe, design.controller, modes=modes)  # of the undamped idealisation
    print(f"LQG with {design.controller.nstates} states on {fe.n_elements} elements, "
          f"{100 * spec.verify_damping:g} % modal damping: {verdict.stability} (max |z| = {verdict.max_abs_z:.6f}); "
          f"undamped it needs a modal damping of {zeta:.2g}")
    result = fc.simulate_closed_loop(fe, design.controller, 4.0, 1e-4, target=0.5, torque_max=1.0, modes=declared,
                                     sensor_noise=1e-4, seed=1)
    print(f"final hub angle {result.y['hub_angle'][-1]:.5f} rad in {result.wall_time_s:.2f} s of computing")
    return result


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = main()
    fig, ax = plt.subplots()
    ax.plot(r.t, r.y["tip_position"])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tip position [m]")
    fig.savefig("lqg.png")
    print("wrote lqg.png")
