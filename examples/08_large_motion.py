"""Fast, large motion: where the linear model stops being true.

The full FE model is linear about a resting arm.  A 5 N m spin-up of the
paper's arm (1 s of torque, then free) spins it to 5.6 rad/s and bends the
tip 0.28 m: the geometrically nonlinear referee runs the same 32-element mesh
and input with exact planar kinematics (foreshortening, centrifugal
stiffening, Coriolis forces), and its linearity verdict says how far the
linear replay of the same input is off.  Whatever the motion, the angular
momentum about the hub is the torque's impulse (the implicit scheme keeps it
exactly), and once the torque stops the kinetic and strain energy stay what
the torque put in (the scheme keeps that to its second-order error, which is
no part of its equations: a check).  A spinning arm is stiffer:
its first in-plane frequency with the hub driven at a constant rate, against
the published rotating-cantilever value.
"""

import numpy as np

import flexctrl as fc
from flexctrl.nonlinear import linearity_line


def main() -> fc.NonlinearResult:
    arm = fc.load_arm(fc.bundled_model(), elements=32)
    spin_up = fc.TorqueProfile("pulse", amplitude=5.0, duration=1.0)
    result = fc.simulate_nonlinear(arm, spin_up, 2.0, 2e-4, energy=True)
    print(f"{result.steps} implicit steps in {result.wall_time_s:.2f} s ({result.backend}); peak tip deflection "
          f"{np.abs(result.y['tip_deflection']).max():.3f} m")
    print(linearity_line(result.linearity))
    print(f"angular momentum about the hub at the end: {result.momentum[-1]:.9f} N m s, torque impulse "
          f"{result.impulse[-1]:.9f} N m s")
    e = result.energy
    free = result.t >= spin_up.duration
    drift = np.abs(e["kinetic"] + e["strain"] - e["work"])[free].max() / e["work"][-1]
    print(f"energy once the torque stops: {e['kinetic'][-1] + e['strain'][-1]:.6f} J against the torque's work "
          f"{e['work'][-1]:.6f} J, largest relative difference {drift:.2e}")
    segment = arm.segments[0]
    scale = np.sqrt(segment.EI / (segment.rhoA * arm.length**4))  # the beam's frequency unit [rad/s]
    spin = 2 * scale
    at_rest, spinning = (fc.spinning_frequencies(arm, s, n_modes=1)[0] for s in (0.0, spin))
    print(f"first in-plane frequency, hub clamped: {at_rest / scale:.5f} at rest, {spinning / scale:.5f} spinning "
          f"at {spin / scale:g} (units of sqrt(EI / rho A L^4) = {scale:.4f} rad/s)")
    return result


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = main()
    fig, ax = plt.subplots()
    ax.plot(r.t, r.y["tip_deflection"], label="nonlinear arm")
    ax.plot(r.t, r.linear["tip_deflection"], "--", label="linear FE model")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tip deflection [m]")
    ax.set_title("5 N m for 1 s: the same input, two models")
    ax.legend()
    fig.savefig("large_motion.png")
    print("wrote large_motion.png")
