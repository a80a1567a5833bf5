"""The geometrically nonlinear referee (flexctrl.nonlinear).

References nobody here tuned: the linear FE model (at rest the nonlinear one must be it), conservation
of angular momentum and energy, the scheme's order, an independent ODE solver on the continuous
equations, and published rotating-cantilever frequencies.
"""

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from flexctrl import (Arm, RequestError, Segment, TorqueProfile, assemble, bundled_model, load_arm, sample_torque,
                      simulate)
from flexctrl.cli import main
from flexctrl.nonlinear import (
    LINEARITY_LIMIT,
    SLOPE_LIMIT,
    NewtonError,
    NonlinearStepper,
    equations_of_motion,
    linearity_line,
    nonlinear_model,
    nonlinear_outputs,
    simulate_nonlinear,
    spinning_frequencies,
)
from flexctrl._compiled import find_compiler
from flexctrl.nl_model import Kinematics

needs_compiler = pytest.mark.skipif(find_compiler() is None, reason="no C compiler on this machine")

SPIN_UP = TorqueProfile("pulse", amplitude=5.0, duration=1.0)  # the 5 N m spin-up


def paper_arm(elements: int = 8, **changes) -> Arm:
    return dataclasses.replace(load_arm(bundled_model(), elements=elements), **changes)


def stepped_arm(frame: str) -> Arm:
    """Two segments, hub inertia, tip mass and tip inertia: every term of the linear model."""
    segments = (Segment(0.8, 7e10, 2e-10, 2700.0, 1.5e-4), Segment(0.7, 2e11, 1e-10, 8000.0, 1e-4))
    return Arm("stepped", segments, hub_inertia=0.02, tip_mass=0.1, tip_inertia=1e-4, elements=6, frame=frame)


def _jacobian(f, x, h=1e-6):
    return np.stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(x.size)], axis=-1)


@pytest.mark.parametrize("frame", ["chord", "tangent"])
def test_at_rest_the_nonlinear_model_is_the_linear_fe_model(frame):
    """Linearised about rest: M, K, B and every output row equal flexctrl.assemble's, to round-off."""
    arm = stepped_arm(frame)
    nl = nonlinear_model(arm)
    fe = assemble(dataclasses.replace(arm, frame="chord"))  # the referee's coordinates
    n = fe.n_dof
    zero = np.zeros(n)
    M, f0 = equations_of_motion(nl, zero, zero, 0.0)
    assert_allclose(M, fe.M.toarray(), rtol=0, atol=1e-15)
    assert_allclose(f0, 0.0, atol=0)
    K = -_jacobian(lambda q: equations_of_motion(nl, q, zero, 0.0)[1], zero)
    assert_allclose(K, fe.K.toarray(), rtol=0, atol=1e-8 * abs(fe.K).max())
    assert_allclose(-_jacobian(lambda v: equations_of_motion(nl, zero, v, 0.0)[1], zero), 0.0, atol=1e-12)
    assert_allclose(equations_of_motion(nl, zero, zero, 1.0)[1], fe.B, rtol=0, atol=1e-15)
    for name, row in fe.outputs.items():
        rows = _jacobian(lambda q: np.array([nonlinear_outputs(nl, q[:1], q[1:, None])[name][0]]), zero)[0]
        assert_allclose(rows, row, rtol=0, atol=1e-9 * max(1.0, abs(row).max()), err_msg=name)
    y = nonlinear_outputs(nl, np.zeros(1), np.zeros((n - 1, 1)))
    assert_allclose([y["tip_x"][0], y["tip_y"][0]], [arm.length, 0.0], atol=0)
    # and the same physics as the file's own frame: both frames span one Hermite space
    fe_file = assemble(arm)
    W_file = fe_file.T.toarray()
    R = np.linalg.lstsq(fe.T.toarray(), W_file, rcond=None)[0]  # q_chord = R q_file
    assert_allclose(R.T @ fe.M.toarray() @ R, fe_file.M.toarray(), atol=1e-13)
    assert_allclose(R.T @ fe.B, fe_file.B, atol=1e-13)


def test_small_motion_difference_vanishes_with_the_torque():
    """At small motion the nonlinear run is the linear one, and the relative difference falls as τ².

    Not τ¹: mirroring the torque mirrors the planar motion (y → −y), so hub angle and tip
    deflection are odd in τ; the linear model is their first term and the next one is cubic.
    The slope of the relative difference is therefore 2 (the exact energies' nonlinear terms
    are of fourth and higher order in the amplitude).
    """
    arm = paper_arm(8)
    amps = np.array([0.01, 0.1, 1.0])
    rel = []
    for a in amps:
        r = simulate_nonlinear(arm, TorqueProfile("bangbang", amplitude=a, duration=1.0), 1.5, 5e-4, rtol=1e-13)
        rel.append([r.linearity["tip_deflection_rel"], r.linearity["hub_angle_rel"]])
    rel = np.array(rel)
    slopes = np.diff(np.log(rel), axis=0) / np.diff(np.log(amps))[:, None]
    assert_allclose(slopes[0], 2.0, atol=0.01)  # measured 2.0001, 2.0001 over 0.01 -> 0.1 N m
    assert rel[0].max() < 1e-5  # measured 1.7e-6 at 0.01 N m


def test_energy_balance_with_hub_and_tip_bodies_converges_at_second_order():
    """Every inertia term at once (two segments, hub inertia, tip mass and tip inertia): the kinetic plus strain
    energy against the shaft torque's work, which the scheme does not impose (it imposes p_φ = ∫ τ dt, so a
    momentum-equals-impulse check passes whatever the inertia formulas are; the trapezoidal rule's energy error
    is O(h²) only if the momenta are the gradient of the kinetic energy the balance reads)."""
    ramped = TorqueProfile("trapezoid", amplitude=5.0, duration=1.0, ramp=0.2)
    errors = []
    for dt in (8e-4, 4e-4, 2e-4):
        E = simulate_nonlinear(stepped_arm("chord"), ramped, 1.5, dt, energy=True, linearity=False, rtol=1e-12).energy
        errors.append(np.abs(E["kinetic"] + E["strain"] - E["work"]).max() / E["work"][-1])
    assert_allclose(np.log2(np.array(errors[:-1]) / errors[1:]), 2.0, atol=0.05)  # measured 2.000, 2.005
    assert errors[-1] < 5e-9  # measured 1.9e-9


@pytest.mark.parametrize("arm", [paper_arm(32), stepped_arm("chord")], ids=["paper32", "stepped"])
def test_outputs_from_the_recorded_foreshortening_are_those_of_the_states(arm):
    """The tip's foreshortening the residual recorded at each step gives the outputs that recomputing
    ∫ (√(1 − v'²) − 1) from the recorded states gives (nonlinear_outputs' own integral)."""
    r = simulate_nonlinear(arm, SPIN_UP, 1.5, 2.5e-4, linearity=False, states=True)
    again = nonlinear_outputs(nonlinear_model(arm), r.q[0], r.q[1:])
    for name in ("tip_x", "tip_y", "tip_deflection", "chord_angle"):
        assert_allclose(r.y[name], again[name], rtol=0, atol=1e-13)
    assert r.y["hub_angle"][-1] > 4  # large motion: several radians


def rayleigh_arm() -> Arm:
    arm = stepped_arm("chord")
    return dataclasses.replace(arm, damping=dataclasses.replace(arm.damping, rayleigh=(0.3, 2e-4)))


@pytest.mark.parametrize("backend", ["vm", pytest.param("compiled", marks=needs_compiler)])
@pytest.mark.parametrize("arm", [paper_arm(8), stepped_arm("chord"), rayleigh_arm(), stepped_arm("tangent"),
                                 paper_arm(1), paper_arm(2, mass_quadrature=9)],
                         ids=["paper8", "stepped", "stepped-rayleigh", "tangent-file", "one-element", "9-point"])
def test_step_residual_is_the_kinematics_arithmetic(arm, backend):
    """The CasADi residual each Newton iterate calls (compiled or CasADi's virtual machine) against the
    numpy kinematics it was written from (Kinematics, checked above against independent inertial
    velocities), at a large-motion state with damping, hub and tip inertia: to round-off."""
    nl = nonlinear_model(arm)
    n, h, hh, tau = nl.n_dof, 1e-3, 5e-4, 1.7
    rng = np.random.default_rng(3)
    q0 = np.concatenate([[0.3], 0.01 * rng.standard_normal(n - 1)])
    qd0 = np.concatenate([[2.0], 0.5 * rng.standard_normal(n - 1)])
    stepper = NonlinearStepper(nl, h, q0=q0, qd0=qd0, backend=backend)
    assert stepper.backend.startswith("compiled" if backend == "compiled" else "casadi-vm")
    x = q0[1:] + h * qd0[1:] + 1e-3 * rng.standard_normal(n - 1)
    stepper._x[:], stepper._tau[0] = x, tau
    stepper._evaluate()
    known = stepper.p + hh * stepper.F
    known[0] += h * tau
    known[1 + nl.root] += hh * tau / np.sqrt(1 - q0[1 + nl.root] ** 2)
    ed = 2 / h * (x - q0[1:]) - qd0[1:]
    kin = Kinematics(nl, x, ed)
    C = nl.fe.C.toarray()
    w = (known[0] - kin.offset - hh * (C[0, 1:] @ ed)) / (kin.inertia + hh * C[0, 0])
    p_e, force = kin.finish(w)
    F_e = force - (C[1:, 0] * w + C[1:, 1:] @ ed)
    R = p_e - hh * F_e - known[1:]
    R[nl.root] -= hh * tau / kin.c0
    scale = np.abs(known[1:]).max()
    assert_allclose(stepper._R, R, rtol=0, atol=1e-13 * scale)
    z1 = np.concatenate([[q0[0] + hh * (qd0[0] + w)], x, [w], ed, [kin.inertia * w + kin.offset], p_e,
                         [-(C[0, 0] * w + C[0, 1:] @ ed)], F_e])
    assert_allclose(stepper._z1, z1, rtol=1e-13, atol=1e-13 * np.abs(z1).max())
    assert_allclose(stepper._info, [np.abs(R).max(), 2 * scale + h * tau, kin.slope2, kin.inertia, kin.uL],
                    rtol=1e-12)
    assert np.abs(R).max() > 1e3 * 1e-13 * scale  # a state far from the step's solution: R is not round-off


@needs_compiler
def test_compiled_and_virtual_machine_runs_agree():
    """Same arithmetic, two evaluators: the spin-up's outputs and iteration counts agree."""
    runs = [simulate_nonlinear(paper_arm(8), SPIN_UP, 0.5, 2.5e-4, linearity=False, backend=b)
            for b in ("compiled", "vm")]
    assert runs[0].backend == "compiled" and runs[1].backend.startswith("casadi-vm")
    for name in ("tip_deflection", "hub_angle", "tip_x"):
        assert_allclose(runs[0].y[name], runs[1].y[name], rtol=0, atol=1e-12 * np.abs(runs[1].y[name]).max())
    assert runs[0].newton_iterations == runs[1].newton_iterations


@pytest.mark.parametrize("backend", ["vm", pytest.param("compiled", marks=needs_compiler)])
def test_a_nan_iterate_is_refused_not_accepted(backend):
    """CasADi's max skips NaN: a NaN iterate must still end the run with the range error, state untouched."""
    stepper = NonlinearStepper(nonlinear_model(paper_arm(4)), 1e-3, backend=backend)
    stepper.run(np.full(5, 1.0))
    before = stepper.z.copy()
    stepper._departure[:] = np.nan
    with pytest.raises(NewtonError, match=r"left the model's range at t = 0\.005 s: .*use a smaller --dt"):
        stepper.run(np.full(3, 1.0))
    assert_allclose(stepper.z, before, rtol=0, atol=0)


def test_an_end_slope_out_of_range_is_refused():
    """The hub and tip sections' slopes (not at any Gauss point) are checked too."""
    nl = nonlinear_model(paper_arm(4))
    q0 = np.zeros(nl.n_dof)
    q0[1 + nl.tip] = 1.2  # beyond 90°: sqrt(1 − v'(L)²) is not real
    with pytest.raises(ValueError, match=r"q0: elastic slope beyond sin\(1\.4 rad\)"):
        NonlinearStepper(nl, 1e-3, q0=q0)


def test_bad_backend_is_refused():
    with pytest.raises(ValueError, match="backend = 'fast': expected 'auto', 'compiled' or 'vm'"):
        NonlinearStepper(nonlinear_model(paper_arm(4)), 1e-3, backend="fast")


def test_compiled_backend_without_a_compiler_is_an_error(monkeypatch):
    monkeypatch.setenv("FLEXCTRL_COMPILE", "0")
    with pytest.raises(ValueError, match=r"backend = 'compiled': .*could not be compiled: .*FLEXCTRL_COMPILE=0"):
        NonlinearStepper(nonlinear_model(paper_arm(4)), 1e-3, backend="compiled")
    assert NonlinearStepper(nonlinear_model(paper_arm(4)), 1e-3).backend == "casadi-vm (FLEXCTRL_COMPILE=0)"


def test_energy_balance_converges_at_second_order():
    """Kinetic + strain − work: exact for the linear model, O(h²) for the nonlinear one (trapezoidal rule)."""
    arm = paper_arm(8)
    ramped = TorqueProfile("trapezoid", amplitude=5.0, duration=1.0, ramp=0.2)
    errors = []
    for dt in (8e-4, 4e-4, 2e-4):
        E = simulate_nonlinear(arm, ramped, 1.5, dt, energy=True, linearity=False, rtol=1e-12).energy
        errors.append(np.abs(E["kinetic"] + E["strain"] - E["work"]).max() / E["work"][-1])
    orders = np.log2(np.array(errors[:-1]) / errors[1:])
    assert_allclose(orders, 2.0, atol=0.05)  # measured 2.001, 2.001
    assert errors[-1] < 1e-9
    E = simulate_nonlinear(arm, ramped, 1.5, 4e-4, energy=True, linear=True).energy
    # exact in exact arithmetic; 3750 solves at condition ~1e6 leave ~1e-11 (measured 1.3e-11)
    assert_allclose(E["kinetic"] + E["strain"], E["work"], rtol=0, atol=1e-10 * E["work"][-1])


@pytest.mark.parametrize("frame", ["chord", "tangent"])
def test_linear_scheme_is_todays_newmark(frame):
    """With D = 0 the scheme is flexctrl.simulate's average-acceleration Newmark, to round-off.

    Newmark's displacements depend on the loads only through f_n + f_{n+1}, so node samples u_k
    and held torques (u_k + u_{k+1}) / 2 give the same motion.
    """
    arm = stepped_arm(frame)
    t = np.linspace(0.0, 0.5, 501)
    u_nodes = 0.3 * np.sin(7 * t) + 0.1 * (t > 0.2)
    linear = simulate(assemble(arm), u_nodes, 0.5, 1e-3)
    held = np.append((u_nodes[1:] + u_nodes[:-1]) / 2, 0.0)
    mine = simulate_nonlinear(arm, held, 0.5, 1e-3, linear=True)
    for name in ("hub_angle", "tip_position", "tip_deflection", "root_moment", "chord_angle"):
        scale = np.abs(linear.y[name]).max()
        assert_allclose(mine.y[name], linear.y[name], rtol=0, atol=1e-10 * scale, err_msg=name)


def test_trapezoidal_steps_converge_to_an_independent_ode_solver():
    """The same continuous equations integrated by DOP853 (rtol 1e-11): the stepper converges to it at order 2."""
    arm = paper_arm(4, hub_inertia=0.05, tip_mass=0.05)
    nl = nonlinear_model(arm)
    n = nl.n_dof
    tau = 5.0

    def rhs(t, y):
        M, f = equations_of_motion(nl, y[:n], y[n:], tau)
        return np.concatenate([y[n:], np.linalg.solve(M, f)])

    T = 0.5
    ref = solve_ivp(rhs, (0, T), np.zeros(2 * n), method="DOP853", rtol=1e-11, atol=1e-13).y[:, -1]
    errs = []
    for dt in (5e-4, 2.5e-4):  # the 4-element mesh's top mode is resolved from here (at 1e-3 it is not)
        r = simulate_nonlinear(nl, TorqueProfile("pulse", amplitude=tau, duration=10.0), T, dt, states=True,
                               linearity=False, rtol=1e-13)
        errs.append(np.abs(r.q[:, -1] - ref[:n]).max())
    assert errs[1] < 1e-3
    assert_allclose(np.log2(errs[0] / errs[1]), 2.0, atol=0.15)
    # the continuous equations conserve energy: E(T) = τ (shaft angle at T), with the exact bending
    # energy ½ ∫ EI κ², κ = v''/√(1 − v'²), and the shaft angle φ + asin v'(0), written out here again
    q, v = ref[:n], ref[n:]
    M, _ = equations_of_motion(nl, q, v, 0.0)
    k = nl.n_points
    slope, curvature = nl.shapes[k:2 * k] @ q[1:], nl.shapes[2 * k:] @ q[1:]
    bending = 0.5 * nl.bending @ (curvature**2 / (1 - slope**2))
    energy = 0.5 * v @ M @ v + bending
    assert_allclose(energy, tau * (q[0] + np.arcsin(q[1 + nl.root])), rtol=1e-8)


def test_spin_up_converges_in_dt_and_mesh():
    """5 N m spin-up of the paper's arm with a 0.05 kg m² motor: hub angle second order in dt, faster in h.

    Without hub inertia the torque step rings the mesh's top modes at the shaft and the max-norm
    orders drop (measured 0.1-1.3 in dt, ~0.5 in h for hub angle and tip deflection).
    """
    arm = paper_arm(8, hub_inertia=0.05)
    # Newton converged far below the differences measured (the default 1e-8 moves the order by ~0.1)
    runs = [simulate_nonlinear(arm, SPIN_UP, 1.5, dt, linearity=False, rtol=1e-12).y["hub_angle"]
            for dt in (4e-4, 2e-4, 1e-4)]
    d1 = np.abs(runs[0] - runs[1][::2]).max()
    d2 = np.abs(runs[1][::2] - runs[2][::4]).max()
    assert_allclose(np.log2(d1 / d2), 2.0, atol=0.1)  # measured 2.05
    meshes = [simulate_nonlinear(dataclasses.replace(arm, elements=n), SPIN_UP, 1.5, 1e-4, linearity=False)
              .y["hub_angle"] for n in (4, 8, 16)]
    m1, m2 = np.abs(meshes[0] - meshes[1]).max(), np.abs(meshes[1] - meshes[2]).max()
    assert np.log2(m1 / m2) > 3.0  # measured 3.75


def test_chord_and_tangent_files_give_the_same_run():
    """The same small initial deflection and rate, each in its own file's coordinates, then a spin-up.

    The two linear FE models span one Hermite space, ``T_c q_c = T_t q_t`` (both are the nodal values
    of w), which maps one file's coordinates to the other's; the runs must be one motion.
    """
    fe_c, fe_t = assemble(stepped_arm("chord")), assemble(stepped_arm("tangent"))
    rng = np.random.default_rng(3)
    q_c, qd_c = 1e-3 * rng.standard_normal(fe_c.n_dof), 1e-2 * rng.standard_normal(fe_c.n_dof)
    to_tangent = np.linalg.lstsq(fe_t.T.toarray(), fe_c.T.toarray(), rcond=None)[0]
    runs = [simulate_nonlinear(stepped_arm("chord"), SPIN_UP, 0.5, 2e-4, q0=q_c, qd0=qd_c, linearity=False),
            simulate_nonlinear(stepped_arm("tangent"), SPIN_UP, 0.5, 2e-4, q0=to_tangent @ q_c, qd0=to_tangent @ qd_c,
                               linearity=False)]
    assert runs[0].y["hub_angle"][0] != 0.0
    for name in ("tip_x", "tip_y", "hub_angle", "tip_deflection"):
        assert_allclose(runs[0].y[name], runs[1].y[name], rtol=0, atol=1e-9)
    assert_allclose(runs[0].rigid_angle, runs[1].rigid_angle, rtol=0, atol=1e-12)


def test_momentum_and_kinetic_energy_from_inertial_velocities():
    """p_φ and T against the beam's inertial point velocities, computed here independently.

    Inertial positions R(φ)(s + u, v) on a fine grid (u by the trapezoidal rule of √(1 − v'²) − 1,
    from the Hermite interpolant evaluated with flexctrl.elements' shape functions), velocities by
    central differences along (q̇): H = ∫ ρA (r × ṙ) + hub, tip terms; T = ½ ∫ ρA |ṙ|² + ....
    """
    from flexctrl.elements import hermite_shape, hermite_shape_d

    # 12 Gauss points: the default 5 integrate the foreshortening of this wiggly state (slopes to 0.7)
    # to 5e-5 in H and 2.5e-4 in T (measured; 6e-7 and 4e-6 with 8 points)
    arm = paper_arm(6, hub_inertia=0.03, tip_mass=0.2, tip_inertia=2e-3, mass_quadrature=12)
    nl = nonlinear_model(arm)
    fe = nl.fe
    rng = np.random.default_rng(7)
    q = np.concatenate([[0.4], 0.05 * rng.standard_normal(fe.n_dof - 1)])  # slopes up to ~0.4
    qd = np.concatenate([[1.7], 0.5 * rng.standard_normal(fe.n_dof - 1)])
    x = fe.x_nodes
    fine = 400  # points per element

    def positions(qq):
        W = fe.T.toarray()[:, 1:] @ qq[1:]  # nodal v, v' in the frame
        pts, slopes, vals = [], [], []
        for k in range(x.size - 1):
            xi = np.linspace(0, 1, fine, endpoint=k == x.size - 2)
            L_e = x[k + 1] - x[k]
            pts.append(x[k] + L_e * xi)
            vals.append(hermite_shape(xi, L_e) @ W[2 * k:2 * k + 4])
            slopes.append(hermite_shape_d(xi, L_e) @ W[2 * k:2 * k + 4])
        s_, v, vp = map(np.concatenate, (pts, vals, slopes))
        f = np.sqrt(1 - vp**2) - 1
        u = np.concatenate([[0.0], np.cumsum((f[1:] + f[:-1]) / 2 * np.diff(s_))])
        c, sn = np.cos(qq[0]), np.sin(qq[0])
        X, Y = s_ + u, v
        return s_, np.stack([c * X - sn * Y, sn * X + c * Y]), qq[0] + np.arcsin(vp[[0, -1]])

    eps = 1e-6
    s_, r, _ = positions(q)
    r_plus, r_minus = positions(q + eps * qd)[1], positions(q - eps * qd)[1]
    rdot = (r_plus - r_minus) / (2 * eps)
    angles_rate = (positions(q + eps * qd)[2] - positions(q - eps * qd)[2]) / (2 * eps)
    rho_a = arm.segments[0].rhoA
    weights = np.diff(s_)
    trap = np.zeros_like(s_)
    trap[:-1] += weights / 2
    trap[1:] += weights / 2
    H = rho_a * trap @ (r[0] * rdot[1] - r[1] * rdot[0]) + arm.tip_mass * (r[0, -1] * rdot[1, -1] - r[1, -1] * rdot[0, -1])
    H += arm.hub_inertia * angles_rate[0] + arm.tip_inertia * angles_rate[1]
    T = 0.5 * rho_a * trap @ np.sum(rdot**2, axis=0) + 0.5 * arm.tip_mass * np.sum(rdot[:, -1] ** 2)
    T += 0.5 * arm.hub_inertia * angles_rate[0] ** 2 + 0.5 * arm.tip_inertia * angles_rate[1] ** 2
    r_nl = simulate_nonlinear(nl, np.zeros(2), 1e-5, 1e-5, q0=q, qd0=qd, linearity=False, energy=True)
    M, _ = equations_of_motion(nl, q, qd, 0.0)
    assert_allclose(r_nl.momentum[0], H, rtol=1e-6)  # measured 7e-8 (the fine grid's trapezoid)
    assert_allclose(0.5 * qd @ M @ qd, T, rtol=1e-6)  # measured 7e-9
    assert_allclose(r_nl.energy["kinetic"][0], T, rtol=1e-6)


# Wright, Smith, Thresher & Wang, "Vibration modes of centrifugally stiffened beams", J. Appl. Mech. 49
# (1982) 197-202, Table 1 (uniform cantilever, no hub radius, flapwise), as reproduced by Hodges &
# Rutkowski (1981, AIAA J. 19) and Banerjee (2000, J. Sound Vib. 233, Table 1): ω/√(EI/ρAL⁴) at
# Ω/√(EI/ρAL⁴).  In-plane (chordwise, inextensible): ω² = ω_flap² − Ω².
SOUTHWELL_TABLE = {
    0: (3.5160, 22.0345, 61.6972),
    1: (3.6816, 22.1810),
    2: (4.1373, 22.6149),
    3: (4.7973, 23.3203),
    4: (5.5850, 24.2734),
    5: (6.4495, 25.4461),
    6: (7.3604, 26.8091),
    7: (8.2996, 28.3341),
    8: (9.2568, 29.9954),
    9: (10.2257, 31.7705),
    10: (11.2023, 33.6404),
}


@pytest.mark.parametrize("spin_nd", sorted(SOUTHWELL_TABLE))
def test_spinning_frequencies_match_published_rotating_cantilever(spin_nd):
    arm = paper_arm(24)
    seg = arm.segments[0]
    scale = np.sqrt(seg.EI / (seg.rhoA * arm.length**4))
    spin = spin_nd * scale
    expected = np.array(SOUTHWELL_TABLE[spin_nd])
    in_plane = spinning_frequencies(arm, spin, expected.size)
    flap = np.sqrt(in_plane**2 + spin**2) / scale
    assert_allclose(flap, expected, rtol=3e-5)  # the table's 5 significant digits


def test_linearity_verdict_flips_as_torque_grows():
    """The paper's arm: a ±0.02 N m bang-bang is linear, the 5 N m spin-up is not (issue 11's measurements)."""
    arm = paper_arm(16)
    small = simulate_nonlinear(arm, TorqueProfile("bangbang", amplitude=0.02, duration=1.0), 2.0, 2e-4)
    big = simulate_nonlinear(arm, SPIN_UP, 2.0, 2e-4)
    assert small.linearity["valid"] and not big.linearity["valid"]
    assert small.linearity["tip_deflection_rel"] < LINEARITY_LIMIT < big.linearity["tip_deflection_rel"]
    assert big.linearity["tip_deflection_rel"] > 1.0  # the linear tip deflection is off by its whole peak
    assert big.linearity["referee_valid"]
    assert "NOT valid" in linearity_line(big.linearity) and "NOT" not in linearity_line(small.linearity)


def elastic_rotation_max(nl, e: np.ndarray) -> float:
    """Largest elastic rotation [rad] of the deformed centreline over the histories ``e`` (n_e, n_t), written
    out here: the Hermite cubic's slope v' at each element's Gauss points and at the hub and tip sections (the
    points where the model evaluates its energies), and the rotation as the arctangent of the centreline's
    slope dY/dX = v' / √(1 − v'²) (inextensible: (dX/ds)² + (dY/ds)² = 1)."""
    fe = nl.fe
    xg, _ = np.polynomial.legendre.leggauss(max(5, fe.arm.mass_quadrature))
    nodal = fe.T.toarray()[:, 1:] @ e  # v_0, v'_0, v_1, v'_1, ... in the frame, (n_w, n_t)
    x = fe.x_nodes
    slopes = [nodal[1], nodal[-1]]  # the hub and tip sections
    for k in range(x.size - 1):
        L_e, xi = x[k + 1] - x[k], (xg[:, None] + 1) / 2
        v1, t1, v2, t2 = nodal[2 * k:2 * k + 4]
        # d/ds of (1 − 3ξ² + 2ξ³) v1 + L_e (ξ − 2ξ² + ξ³) t1 + (3ξ² − 2ξ³) v2 + L_e (ξ³ − ξ²) t2
        slopes.append(((6 * xi**2 - 6 * xi) * (v1 - v2)) / L_e + (1 - 4 * xi + 3 * xi**2) * t1
                      + (3 * xi**2 - 2 * xi) * t2)
    vp = np.concatenate([np.atleast_2d(a) for a in slopes])
    return float(np.abs(np.arctan(vp / np.sqrt(1 - vp**2))).max())


@pytest.mark.parametrize("amplitude, within", [(15.0, True), (20.0, False)])
def test_referee_reports_the_elastic_rotation_angle_and_its_limit(amplitude, within):
    """A bang-bang that bends the paper's arm to 0.82 rad (15 N m) and past SLOPE_LIMIT = 1 rad (20 N m):
    the verdict's elastic_slope_max_rad is the angle (its sine is 11 % and 16 % smaller), computed again from
    the recorded states, and referee_valid says whether it stayed within the limit."""
    arm = paper_arm(8)
    r = simulate_nonlinear(arm, TorqueProfile("bangbang", amplitude=amplitude, duration=1.0), 1.0, 2e-4, states=True)
    expected = elastic_rotation_max(nonlinear_model(arm), r.q[1:])
    assert_allclose(r.linearity["elastic_slope_max_rad"], expected, rtol=1e-12)  # the same points: round-off
    assert expected > 0.8 and (expected <= SLOPE_LIMIT) == within  # measured 0.819, 1.007
    assert r.linearity["referee_valid"] is within
    assert ("the nonlinear referee itself is stretched" in linearity_line(r.linearity)) is not within


def test_hub_rate_is_the_rate_of_the_hub_angle_at_large_slope():
    """hub_rate = d/dt (φ + asin v'(0)) against the hub angle's own increments: the trapezoidal rule makes
    (ψ_{n+1} − ψ_n)/h the mean of the rates to O(h²) (exactly for φ, to O(h²) for the nonlinear asin v'(0)),
    so the difference must fall fourfold as dt halves.  A root slope of 0.75 rad: leaving out the
    1/√(1 − v'(0)²) would leave a difference of 2.5 rad/s at every dt (measured)."""
    arm = paper_arm(8, hub_inertia=0.05)  # a motor's inertia: no ringing of the top modes at the shaft
    nl = nonlinear_model(arm)
    gaps = []
    for dt in (4e-4, 2e-4):
        r = simulate_nonlinear(nl, TorqueProfile("bangbang", amplitude=20.0, duration=1.0), 1.0, dt, states=True,
                               linearity=False, rtol=1e-12)
        psi, rate = r.y["hub_angle"], r.hub_rate
        gaps.append(np.abs(np.diff(psi) / dt - (rate[1:] + rate[:-1]) / 2).max())
        assert np.abs(r.q[1 + nl.root]).max() > 0.7  # measured 0.75
    assert_allclose(np.log2(gaps[0] / gaps[1]), 2.0, atol=0.15)  # measured 2.03
    assert gaps[1] < 1e-4 * np.abs(rate).max()  # measured 2.8e-5 rad/s at a peak rate of 18 rad/s


def rotating_cantilever_ritz(rhoA, EI, L, tip_mass, tip_inertia, spin, n_basis=14, n_gauss=60):
    """In-plane frequencies [rad/s] of a uniform cantilever clamped to a shaft turning at ``spin``, with a tip
    body, by Rayleigh–Ritz on clamped polynomials ξ² P_k(2ξ − 1) (an independent formulation: global basis,
    no mesh).  Energies (inextensible, second order about the straight arm):
    T = ½ ∫ ρA v̇² + ½ m_tip v̇_L² + ½ I_tip v̇'_L², and
    V = ½ ∫ EI v''² + ½ Ω² [∫ P v'² − ∫ ρA v² − m_tip v_L²] with the centrifugal tension
    P(x) = ρA (L² − x²)/2 + m_tip L (the payload's pull at the tip included)."""
    from numpy.polynomial import Legendre, Polynomial
    from scipy.linalg import eigh

    xg, wg = np.polynomial.legendre.leggauss(n_gauss)
    xi, dx = (xg + 1) / 2, wg / 2 * L
    basis = [Polynomial([0, 0, 1]) * Legendre.basis(k, domain=[0, 1]).convert(kind=Polynomial) for k in range(n_basis)]
    v, v1, v2 = (np.array([b.deriv(d)(xi) for b in basis]) / L**d for d in range(3))
    end, end_slope = np.array([b(1.0) for b in basis]), np.array([b.deriv()(1.0) for b in basis]) / L
    P = rhoA * (L**2 - (xi * L) ** 2) / 2 + tip_mass * L
    M = (v * rhoA * dx) @ v.T + tip_mass * np.outer(end, end) + tip_inertia * np.outer(end_slope, end_slope)
    K = (v2 * EI * dx) @ v2.T + spin**2 * ((v1 * P * dx) @ v1.T - (v * rhoA * dx) @ v.T - tip_mass * np.outer(end, end))
    return np.sqrt(eigh(K, M, eigvals_only=True))


@pytest.mark.parametrize("spin_nd", [0, 5, 10])
def test_spinning_frequencies_with_a_payload_match_an_independent_ritz_solution(spin_nd):
    """A 0.6 kg, 2e-3 kg m² payload (half the beam's mass) at the tip of the paper's arm spinning at up to
    10 √(EI/ρAL⁴): its centrifugal pull m_tip Ω² L tensions the whole beam.  The FE model (48 elements)
    against the Ritz solution above (converged to 1e-9 at 14 polynomials, measured)."""
    arm = paper_arm(48, tip_mass=0.6, tip_inertia=2e-3)
    seg = arm.segments[0]
    scale = np.sqrt(seg.EI / (seg.rhoA * arm.length**4))
    expected = rotating_cantilever_ritz(seg.rhoA, seg.EI, arm.length, 0.6, 2e-3, spin_nd * scale)[:4]
    # the FE error is h⁴ (measured 2.6e-6 on mode 1 at 48 elements and Ω = 10, 16x less than at 24)
    assert_allclose(spinning_frequencies(arm, spin_nd * scale, 4), expected, rtol=1e-5)


def test_closed_loop_plant_reports_the_elastic_slope_its_states_reached():
    """The sampled-plant interface of the nonlinear arm, driven by a sample-by-sample bang-bang: its
    elastic_slope_max is the largest elastic rotation of the states it went through (replayed here: the
    same steps under the torques it held), measured as the open-loop run's verdict measures it."""
    from flexctrl import OUTPUTS, modal_analysis
    from flexctrl.nonlinear import ClosedLoopPlant

    fe = assemble(paper_arm(8))
    modes = modal_analysis(fe, method="dense")
    names = [*OUTPUTS, "encoder"]
    W = np.zeros((len(names), 3, modes.omega.size))
    W[:, 0] = fe.output_matrix([*OUTPUTS, "hub_angle"]) @ modes.shapes
    dt, n_steps, n_samples = 2e-4, 5, 1000
    plant = ClosedLoopPlant(fe, modes, names, W, dt)
    assert plant.supports_blocks is False and dict(plant.extra_outputs) == {} and plant.elastic_slope_max == 0.0
    readings = []

    def decide(s, reading):
        readings.append(reading.copy())
        return 15.0 if s < n_samples // 2 else -15.0

    y, _, u_hist = plant.run_held(n_samples, n_steps, np.array([len(OUTPUTS)]), decide)
    assert_allclose(u_hist[[0, -1]], [15.0, -15.0], rtol=0)
    assert_allclose(readings[0], 0.0, atol=0)  # the encoder at rest
    replay = NonlinearStepper(plant.nl, dt)
    e = np.concatenate([np.zeros((1, fe.n_dof - 1)), replay.run(np.repeat(u_hist, n_steps))[2]]).T
    expected = elastic_rotation_max(plant.nl, e)
    assert expected > 0.7  # measured 0.82: the angle and its sine differ by 11 %
    assert_allclose(plant.elastic_slope_max, expected, rtol=1e-12)
    assert set(plant.extra_outputs) == {"tip_x", "tip_y"}
    assert all(h.shape == (n_samples * n_steps + 1,) for h in plant.extra_outputs.values())
    assert_allclose(np.hypot(plant.extra_outputs["tip_x"], plant.extra_outputs["tip_y"])[0], fe.arm.length, atol=0)
    assert_allclose(plant.held_outputs(y, None, u_hist, n_steps), y, atol=0)


def test_newton_failure_names_time_residual_and_remedy():
    """A step Newton cannot finish in its iterations: the time, the residual and the remedy (here no smaller
    step helps: one iteration never converges)."""
    stepper = NonlinearStepper(nonlinear_model(paper_arm(4)), 1e-2, max_iterations=1)
    with pytest.raises(NewtonError, match=r"at t = \d[\d.e+-]* s: Newton did not converge .*residual .*smaller --dt"
                                          r".*it does not converge at dt = 0\.000625 s either$"):
        stepper.run(np.full(100, 50.0))
    assert not issubclass(NewtonError, RequestError)  # a numerical failure, not the user's input


def test_newton_failure_names_a_step_that_works():
    """A payload 1e8 times the beam's mass (within the model file's limit, 1e9) under the paper's 0.1 N m
    bang-bang: Newton stalls at the default dt = 1e-4 s right after the torque reverses; the error names a
    smaller step, and that step (replayed here from the state the error left) does finish the interval."""
    import re

    arm = load_arm(bundled_model())
    nl = nonlinear_model(dataclasses.replace(arm, tip_mass=1e8 * arm.mass))
    stepper = NonlinearStepper(nl, 1e-4)
    u = sample_torque(arm.scenarios["paper"].torque, np.arange(4001) * 1e-4, rule="interval")
    with pytest.raises(NewtonError, match=r"this step converges at dt = (\S+) s: try --dt \1 or smaller$") as err:
        stepper.run(u[:-1])
    k = round(stepper.t / 1e-4)
    assert 2500 <= k < 2600  # measured 2503: after the reversal at 0.25 s
    small = float(re.search(r"converges at dt = (\S+) s", str(err.value)).group(1))
    assert small < 1e-4
    replay = NonlinearStepper(nl, small, q0=stepper.q, qd0=stepper.qd)
    replay.run(np.full(round(1e-4 / small), u[k]))  # no NewtonError
    assert np.isfinite(replay.q).all()


@pytest.mark.parametrize("amplitude", [1e4, 1e5])
def test_a_run_outside_the_model_is_refused(amplitude):
    with pytest.raises(NewtonError, match=r"left the model's range at t = .* elastic slope .*smaller --dt"):
        simulate_nonlinear(paper_arm(4), TorqueProfile("pulse", amplitude=amplitude, duration=1.0), 0.1, 1e-2)


@pytest.mark.parametrize("spin", [-1.0, float("nan"), float("inf"), True, "5"])
def test_bad_spin_is_refused(spin):
    with pytest.raises(ValueError, match=r"spin = .*expected a finite hub rate >= 0"):
        spinning_frequencies(paper_arm(4), spin)


def test_a_spin_that_overflows_or_stretches_the_arm_is_refused():
    """Ω² must be finite, and the centrifugal strain at the root of the paper's (uniform) arm,
    Ω² ρA L² / 2 / (E A) in closed form, at most SPIN_STRAIN_LIMIT = 1 %."""
    arm = paper_arm(4)
    seg = arm.segments[0]
    limit = np.sqrt(0.01 * seg.youngs_modulus * seg.area / (seg.rhoA * arm.length**2 / 2))  # 471 rad/s
    for spin in (1e200, np.float64(1e200)):
        with pytest.raises(RequestError, match=r"^spin = .*: expected a hub rate whose square is finite"):
            spinning_frequencies(arm, spin)
    with pytest.raises(RequestError, match=r"^spin = .*: the centrifugal pull stretches the arm by 0\.0101 at "
                                           r"x = 0 m \(expected at most 0\.01"):
        spinning_frequencies(arm, 1.005 * limit)
    assert spinning_frequencies(arm, 0.995 * limit).size == 8


def test_more_spinning_modes_than_the_mesh_has_are_refused():
    arm = paper_arm(4)  # 8 elastic coordinates
    assert spinning_frequencies(arm, 1.0, 8).size == 8
    for n in (9, 0, 2.5):
        with pytest.raises(RequestError, match=rf"^n_modes = {n}: expected a whole number of modes in \[1, 8\] "
                                               r"\(the elastic coordinates of this 4-element mesh\)"):
            spinning_frequencies(arm, 1.0, n)


def test_modal_damping_leaves_the_spin_undamped_and_dissipates():
    # modal damping (C = (M Phi) diag(2 zeta omega) (M Phi)^T, the rigid mode omega = 0 undamped): at large
    # motion the angular momentum about the hub is still the torque's impulse (Euler's law: no external moment
    # but the torque), and the energy the balance finds missing (work - kinetic - strain) only grows
    # (C is positive semi-definite); small-motion checks are tests/test_nl_damping.py
    arm = load_arm(bundled_model(), elements=4)
    damped = dataclasses.replace(arm, damping=dataclasses.replace(arm.damping, modal_ratio=(0.01,)))
    r = simulate_nonlinear(damped, SPIN_UP, 0.5, 1e-3, energy=True, linearity=False)
    assert r.hub_rate.max() > 10.0  # large motion (measured 15.4 rad/s; the linear model is off from ~2 rad/s)
    assert_allclose(r.momentum, r.impulse, rtol=0, atol=1e-12 * np.abs(r.impulse).max())
    dissipated = r.energy["dissipated"]
    assert dissipated[-1] > 1e-3 * r.energy["work"][-1]
    assert np.all(np.diff(dissipated) >= -1e-9 * r.energy["work"][-1])  # the balance is O(h^2), not exact


def test_bad_output_name_is_refused():
    with pytest.raises(ValueError, match="output 'tip_z': expected one of"):
        simulate_nonlinear(paper_arm(4), SPIN_UP, 0.1, 1e-3, outputs=["tip_z"])


# --- the nonlinear referee wherever the linear one is: closed loop and command line ---------------

PAPER = str(bundled_model())


def _cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_closed_loop_on_the_nonlinear_arm_is_the_linear_loop_at_small_motion():
    """The bundled LQR, a 0.05 rad move: nonlinear and linear loops agree to the (τ²-small) nonlinearity."""
    from flexctrl import design_controller, modal_analysis, simulate_closed_loop

    arm = load_arm(bundled_model())
    fe = assemble(arm)
    modes = modal_analysis(fe, method="dense")
    spec = dataclasses.replace(arm.controls["lqr"], target=0.05, t_end=2.0)
    controller = design_controller(fe, spec, modes).controller
    runs = [simulate_closed_loop(fe, controller, 2.0, 1e-4, target=0.05, torque_max=1.0, modes=modes, nonlinear=nl)
            for nl in (False, True)]
    for name in ("hub_angle", "tip_position", "tip_deflection"):
        peak = np.abs(runs[0].y[name]).max()
        assert_allclose(runs[1].y[name], runs[0].y[name], rtol=0, atol=2e-3 * peak, err_msg=name)
    assert set(runs[1].y) == set(runs[0].y) | {"tip_x", "tip_y"}
    assert_allclose(np.hypot(runs[1].y["tip_x"], runs[1].y["tip_y"]), arm.length, rtol=1e-4)


def test_simulate_nonlinear_cli_has_the_linear_columns_and_keys_plus_the_tip(capsys, tmp_path):
    import csv
    import json

    code, out, _ = _cli(capsys, "simulate", PAPER, "--json", "--dt", "1e-3", "--out", str(tmp_path / "lin"))
    linear = json.loads(out)
    code_nl, out, _ = _cli(capsys, "simulate", PAPER, "--json", "--dt", "1e-3", "--nonlinear",
                           "--out", str(tmp_path / "nl"))
    nl = json.loads(out)
    assert code == code_nl == 0
    assert set(nl) >= set(linear) | {"tip_x_final", "tip_y_final", "linearity"}
    assert set(nl["linearity"]) >= {"tip_deflection_rel", "hub_angle_rel", "peak_rate_rad_s", "valid"}
    assert nl["linearity"]["valid"] is True  # the paper's 0.1 N m move
    assert_allclose(nl["tip_position_final"], linear["tip_position_final"], rtol=2e-3)
    header = lambda name: next(csv.reader(open(tmp_path / name / "response.csv")))  # noqa: E731
    assert set(header("nl")) == set(header("lin")) | {"tip_x", "tip_y"}
    code, out, _ = _cli(capsys, "simulate", PAPER, "--dt", "1e-3", "--nonlinear")
    assert "linearity: linear model valid" in out


def test_modes_spin_cli(capsys):
    import json

    _, out, _ = _cli(capsys, "modes", PAPER, "--json", "--elements", "16")
    still = json.loads(out)
    code, out, _ = _cli(capsys, "modes", PAPER, "--json", "--elements", "16", "--spin", "0")
    spun = json.loads(out)
    assert code == 0 and set(spun) == set(still) | {"spin_rad_s"}
    # Ω = 0: the clamped-free cantilever, β₁L = 1.8751, β₂L = 4.6941 (any vibration text, e.g. Blevins)
    seg = load_arm(bundled_model()).segments[0]
    scale = np.sqrt(seg.EI / (seg.rhoA * 1.5**4))
    assert_allclose(spun["frequencies_rad_s"][:2], np.array([1.87510407, 4.69409113]) ** 2 * scale, rtol=1e-5)  # 16 elements: h^4 error 5e-6 on mode 2
    code, out, _ = _cli(capsys, "modes", PAPER, "--elements", "16", "--spin", "5")
    assert code == 0 and "shaft turning at 5 rad/s" in out


@pytest.mark.parametrize("spin", ["-1", "nan", "inf"])
def test_modes_bad_spin_is_one_line_exit_2(capsys, spin):
    code, out, err = _cli(capsys, "modes", PAPER, "--spin", spin)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith(f"flexctrl: error: --spin {float(spin)!r}: expected a finite")


def test_newton_failure_cli_is_one_line_exit_2_and_writes_nothing(capsys, tmp_path):
    """A motion beyond the referee's range is the request's (ModelRangeError): exit 2, one line, the remedy."""
    model = tmp_path / "violent.toml"
    text = open(PAPER).read().split("[scenario.paper]")[0]
    model.write_text(text + '[scenario.violent]\ntorque = { profile = "pulse", amplitude = 1e4, duration = 1.0 }\n'
                     "t_end = 1.0\ndt = 1e-2\n")
    code, out, err = _cli(capsys, "simulate", str(model), "--nonlinear", "--json", "--elements", "4",
                          "--out", str(tmp_path / "out"))
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "left the model's range" in err and "use a smaller --dt" in err
    assert not (tmp_path / "out").exists()


def test_linearity_study_finds_where_the_linear_model_stops(tmp_path):
    """Growing spin-ups: the difference rises as τ², and the first torque over the limit is named."""
    from flexctrl.nonlinear import linearity_study
    from flexctrl.plots import plot_linearity

    study = linearity_study(paper_arm(4), [0.05, 0.5, 5.0], dt=1e-3)
    assert study["valid"] == [True, True, False]
    assert study["first_invalid_torque_nm"] == 5.0
    assert_allclose(study["peak_rate_rad_s"][0], 0.05 / assemble(paper_arm(4)).hub_axis_inertia, rtol=1e-3)
    assert_allclose(np.log10(study["tip_deflection_rel"][1] / study["tip_deflection_rel"][0]), 2.0, atol=0.05)
    assert plot_linearity(study, tmp_path / "linearity.png").stat().st_size > 1000


@pytest.mark.parametrize("bend", [0.3, 1.0])
def test_a_circular_arc_has_the_exact_chord_energy_and_moment(bend):
    """Kinematics against plane geometry: a uniform arc of curvature κ (turning ``bend`` = κL in all).

    In the chord frame the arc's slope is θ(s) = κ(s − L/2), so v = (cos(κL/2) − cos(κ(s − L/2)))/κ
    and v' = sin θ at the nodes.  Circle geometry: the tip sits at the chord length 2 sin(κL/2)/κ,
    sin(κL/2) × that from the hub tangent; the bending energy is ½ EI κ² L and the root moment EI κ.
    The Hermite interpolation of v converges to them at the mesh's rates.
    """
    errors = []
    for elements in (4, 8, 16):
        nl = nonlinear_model(paper_arm(elements))
        L, EI = nl.fe.arm.length, nl.fe.arm.segments[0].EI
        kappa = bend / L
        x = nl.fe.x_nodes
        nodal = {**{f"v_{i}": (np.cos(bend / 2) - np.cos(kappa * (xi - L / 2))) / kappa for i, xi in enumerate(x)},
                 **{f"theta_{i}": np.sin(kappa * (xi - L / 2)) for i, xi in enumerate(x)}}
        e = np.array([nodal[name] for name in nl.fe.dof_names[1:]])
        y = nonlinear_outputs(nl, np.zeros(1), e[:, None])
        chord = 2 * np.sin(bend / 2) / kappa
        k = nl.n_points
        slope, curvature = nl.shapes[k:2 * k] @ e, nl.shapes[2 * k:] @ e
        energy = 0.5 * nl.bending @ (curvature**2 / (1 - slope**2))
        errors.append([abs(y["tip_x"][0] - chord) / L, abs(y["tip_deflection"][0] - np.sin(bend / 2) * chord) / L,
                       abs(energy / (0.5 * EI * kappa**2 * L) - 1), abs(y["root_moment"][0] / (EI * kappa) - 1)])
    errors = np.array(errors)
    orders = np.log2(errors[1] / errors[2])
    # tip and energy are integrals of the interpolant: h⁴ (measured 4.00); the root moment is v'' at a point: h²
    assert_allclose(errors[-1, :3], 0.0, atol=1e-7)  # measured 2.2e-8 at κL = 1
    assert_allclose(orders[:3], 4.0, atol=0.1)
    assert_allclose(errors[-1, 3], 0.0, atol=1e-3)  # measured 3.3e-4
    assert_allclose(orders[3], 2.0, atol=0.1)


def test_a_non_finite_torque_is_refused_with_its_time():
    """A controller that returns NaN (the closed loop's decide) is named, not reported as a slope."""
    stepper = NonlinearStepper(nonlinear_model(paper_arm(4)), 1e-3)
    with pytest.raises(ValueError, match=r"torque at t = 0\.002 s is nan: expected a finite torque"):
        stepper.run(np.array([0.1, 0.1, np.nan]))


@pytest.mark.parametrize("rtol", [0.0, 1.0, -1e-8, float("nan"), True, "1e-8"])
def test_bad_newton_tolerance_is_refused(rtol):
    with pytest.raises(ValueError, match=r"rtol = .*expected a relative tolerance in \(0, 1\)"):
        NonlinearStepper(nonlinear_model(paper_arm(4)), 1e-3, rtol=rtol)
