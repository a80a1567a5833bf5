"""The robustness certificate and the robust designs (flexctrl.certify, flexctrl.robust), on small meshes.

Every verdict here is checked against direct calls of the full-order verdict
(``closed_loop_verdict(method="dense")``, the tests' oracle) on arms built by
hand with ``dataclasses.replace``, independently of the certificate's own
perturbation path.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.certify import certify, holds_along
from flexctrl.errors import RequestError
from flexctrl.robust import robust_lqg, scheduled_controller

ELEMENTS = 8
ZETA = 1e-3


@pytest.fixture(scope="module")
def arm():
    return dataclasses.replace(fc.load_arm(fc.bundled_model()), elements=ELEMENTS)


#: The wave-2 bundled [control.lqg], unscheduled: a quiet Kalman filter and a 100 rad/s roll-off, which loses
#: stability with a payload (docs/robust-notes.md): the fragile design these tests search and schedule.
QUIET_LQG = {"process_noise": 1e-3, "roll_off": {"frequency": 100.0, "order": 2},
             "weights": {"tip_position": 100.0, "modal_energy": 10.0, "torque": 1.0}, "schedule": None}


@pytest.fixture(scope="module")
def spec(arm):
    # the bundled quiet LQG, verified on 8 elements, a 2 s move (the certificate's moves stay cheap)
    return dataclasses.replace(arm.controls["lqg"], verify_elements=ELEMENTS, t_end=2.0, **QUIET_LQG)


def by_hand(arm, tip_mass=None, youngs_modulus=None, zeta=ZETA):
    """The arm with a payload, a modulus and uniform modal damping, without flexctrl.sweep.perturb."""
    changes = {"damping": fc.Damping(modal_ratio=(zeta,)) if zeta else fc.Damping()}
    if tip_mass is not None:
        changes["tip_mass"] = tip_mass
    if youngs_modulus is not None:
        changes["segments"] = tuple(dataclasses.replace(s, youngs_modulus=youngs_modulus) for s in arm.segments)
    return dataclasses.replace(arm, **changes)


def direct_stable(arm, controller, **values) -> bool:
    fe = fc.assemble(by_hand(arm, **values))
    return fc.closed_loop_verdict(fe, controller, method="dense").stable


@pytest.mark.parametrize("threshold, direction", [(0.2137, 1.0), (-0.4321, -1.0)])
def test_holds_along_brackets_a_known_threshold(threshold, direction):
    # a predicate whose loss point is known exactly: the search must land within tol, on the unstable side
    def stable(x):
        return (x < threshold) if direction > 0 else (x > threshold)

    edge, step, tol = 0.0, 0.05, 0.05 / 16
    found = holds_along(stable, edge, direction, step, 20, tol)
    assert abs(found - threshold) <= tol
    assert not stable(found)


def test_holds_along_reports_none_and_the_edge():
    assert holds_along(lambda x: True, 0.0, 1.0, 0.1, 5, 0.01) is None       # holds all the way
    assert holds_along(lambda x: x < 0.0, 0.0, 1.0, 0.1, 5, 0.01) == 0.0     # lost at the edge itself
    assert holds_along(lambda x: None if x < 0 else True, 0.0, -1.0, 0.1, 5, 0.01) is None  # unphysical


def test_outward_search_agrees_with_direct_bisection(arm, spec):
    cert = certify(arm, spec, {"arm.tip_mass": (0.0, 0.1)}, grid=(3,), reach=4.0,
                   redesign=False, bangbang=False, margins=False)
    K = fc.design_controller(fc.assemble(arm), spec).controller
    # direct bisection on the dense full-order verdict, to 1e-5 kg (the bundled LQG on 8 elements is
    # stable at 0.2 kg and unstable at 0.3 kg with 0.1 % damping)
    good, bad = 0.2, 0.3
    assert direct_stable(arm, K, tip_mass=good) and not direct_stable(arm, K, tip_mass=bad)
    while bad - good > 1e-5:
        mid = 0.5 * (good + bad)
        good, bad = (mid, bad) if direct_stable(arm, K, tip_mass=mid) else (good, mid)
    lo_side, hi_side = cert.holds_to["arm.tip_mass"]
    step = cert.search_step["arm.tip_mass"]
    assert_allclose(step, 0.05, rtol=1e-12)
    assert lo_side is None                       # below 0 kg is no arm: the search ends there
    # how far "holds" went: nowhere below 0 kg; above, reach = 4 box widths of 0.1 kg past the edge
    assert_allclose(cert.searched_to["arm.tip_mass"], (0.0, 0.1 + 4 * 0.1), rtol=0, atol=1e-12)
    from flexctrl.report import held_text

    assert held_text(None, cert.summary(), "arm.tip_mass", 0) == "no physical arm beyond 0"
    assert held_text(None, cert.summary(), "arm.tip_mass", 1) == "holds to 0.5, as far as searched"
    assert abs(hi_side - bad) <= step            # the brief's requirement: within the search step
    assert abs(hi_side - bad) <= cert.search_tol["arm.tip_mass"] + 1e-5  # and in fact within its bracket


def test_stable_fraction_and_verdicts_equal_direct_calls(arm, spec):
    masses, moduli = (0.0, 0.15, 0.3), (1.8e11, 2.2e11)
    cert = certify(arm, spec, {"arm.tip_mass": (0.0, 0.3), "arm.youngs_modulus": (1.8e11, 2.2e11)},
                   grid=(3, 2), reach=0.5, redesign=False, bangbang=False, margins=False)
    K = fc.design_controller(fc.assemble(arm), spec).controller
    direct = []
    for m in masses:
        for E in moduli:
            fe = fc.assemble(by_hand(arm, tip_mass=m, youngs_modulus=E))
            direct.append(fc.closed_loop_verdict(fe, K, method="dense"))
    assert cert.n_arms == 6
    assert [dict(a.values) for a in cert.arms] == [{"arm.tip_mass": m, "arm.youngs_modulus": E}
                                                   for m in masses for E in moduli]
    assert [a.stability for a in cert.arms] == [v.stability for v in direct]
    assert cert.stable_fraction == sum(v.stable for v in direct) / 6
    assert 0 < cert.stable_fraction < 1          # the grid straddles the loss (else the test is void)
    # the same loop eigenvalues (auto may take the structured path): |z| to round-off
    assert_allclose([a.max_abs_z for a in cert.arms], [v.max_abs_z for v in direct], rtol=0, atol=1e-10)
    worst = max(range(6), key=lambda i: direct[i].max_abs_z)
    assert dict(cert.worst.values) == dict(cert.arms[worst].values)
    # ζ* of the worst arm undamped: the dense bisection's
    m, E = masses[worst // 2], moduli[worst % 2]
    fe = fc.assemble(by_hand(arm, tip_mass=m, youngs_modulus=E, zeta=0.0))
    assert_allclose(cert.worst_damping_margin, fc.damping_margin(fe, K, method="dense"), rtol=0.02)
    summary = cert.summary()
    assert set(summary) >= {"n_arms", "stable_fraction", "worst", "holds_to", "vibration_vs_redesign_max"}
    assert set(summary["worst"]) >= {"values", "stability", "damping_margin"}


def test_redesign_on_the_nominal_arm_is_the_same_controller(arm, spec):
    # a one-arm box at the nominal payload: the per-arm redesign is the fixed design, so the ratio is exactly 1,
    # and the bang-bang residual is the open-loop move of compare_move on the same damped arm
    cert = certify(arm, spec, {"arm.tip_mass": (0.0, 0.0)}, grid=(1,), reach=0.5, margins=True)
    a = cert.arms[0]
    assert a.vibration_vs_redesign == 1.0
    move = fc.compare_move(fc.assemble(by_hand(arm, tip_mass=0.0)), dataclasses.replace(spec))
    assert_allclose(a.bangbang_residual_tip_rms_m, move.metrics["open_loop"]["residual_tip_rms_m"], rtol=1e-9)
    assert a.gain_margin > 1 and a.phase_margin_deg > 0


@pytest.mark.parametrize("ranges, grid, match", [
    ({"arm.tip_mass": (0.5, 0.1)}, (3,), r"arm.tip_mass = \(0.5, 0.1\): expected LO <= HI"),
    ({"arm.tip_mass": (-0.1, 0.1)}, (3,), r"ranges: arm.tip_mass = \(-0.1, 0.1\)"),
    ({"arm.bogus": (0, 1)}, (3,), r"unknown key 'arm.bogus'"),
    ({"control.sample_time": (1e-3, 2e-3)}, (3,), r"unknown key 'control.sample_time'"),
    ({"arm.tip_mass": ("a", 1)}, (3,), r"arm.tip_mass = .*expected a pair of numbers"),
    ({"arm.tip_mass": (0, math.inf)}, (3,), r"expected finite numbers"),
    ({}, (3,), r"ranges = \{\}"),
    ({"arm.tip_mass": (0, 0.1)}, (3, 5), r"grid = \(3, 5\): expected one whole number per key \(1\)"),
    ({"arm.tip_mass": (0, 0.1)}, (0,), r"grid\[0\] = 0"),
])
def test_bad_ranges_are_refused_in_one_line(arm, spec, ranges, grid, match):
    with pytest.raises(RequestError, match=match):
        certify(arm, spec, ranges, grid=grid)


def test_schedule_switches_at_midpoints(arm, spec):
    s = scheduled_controller(arm, spec, [0.6, 0.0, 0.1, 0.3, 1.2, 0.3])
    assert s.payloads == (0.0, 0.1, 0.3, 0.6, 1.2)
    assert_allclose(s.switch_points, [0.05, 0.2, 0.45, 0.9], rtol=1e-12)
    assert [s.index(p) for p in (0.0, 0.049, 0.05, 0.3, 0.899, 0.9, 2.0)] == [0, 0, 1, 2, 3, 4, 4]
    assert s.design_at(0.7) is s.designs[3]
    with pytest.raises(RequestError, match=r"payload = -0.1: expected a tip mass >= 0"):
        s.index(-0.1)
    with pytest.raises(RequestError, match=r"payloads\[0\] = -1: expected a tip mass >= 0"):
        scheduled_controller(arm, spec, [-1, 0.5])


@pytest.mark.parametrize("grid, holds", [
    ((0.0, 0.1, 0.3, 0.6, 1.2), True),           # refined where the frequencies move fastest (light arms)
    ((0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2), False),  # uniform: the empty arm's design fails at 0.1 kg
])
def test_schedule_holds_half_way_between_grid_points(arm, spec, grid, holds):
    # at each switch point both neighbouring designs run (one each side of it): both must be stable there,
    # by the dense full-order verdict, over the modulus range, with the declared damping
    s = scheduled_controller(arm, spec, grid)
    verdicts = [direct_stable(arm, s.designs[k].controller, tip_mass=mid, youngs_modulus=E)
                for i, mid in enumerate(s.switch_points) for E in (1.8e11, 2.2e11) for k in (i, i + 1)]
    assert all(verdicts) == holds


def test_robust_search_scores_by_direct_verdicts(arm, spec):
    box = {"arm.tip_mass": (0.0, 1.2)}
    options = {"process_noise": (1e-3, 1.0), "roll_off": ({"frequency": 60.0, "order": 2},)}
    search = robust_lqg(arm, spec, box, training=3, options=options)
    assert len(search.candidates) == 2 and [dict(t) for t in search.training] == [
        {"arm.tip_mass": 0.0}, {"arm.tip_mass": 0.6}, {"arm.tip_mass": 1.2}]
    for cand in search.candidates:
        direct = [fc.closed_loop_verdict(fc.assemble(by_hand(arm, tip_mass=m)), cand.design.controller,
                                         method="dense") for m in (0.0, 0.6, 1.2)]
        assert cand.n_stable == sum(v.stable for v in direct)
        assert_allclose(cand.worst_abs_z, max(v.max_abs_z for v in direct), rtol=0, atol=1e-10)
    quiet, fast = search.candidates
    assert quiet.n_stable < 3 and fast.n_stable == 3      # the quiet Kalman filter breaks with a payload
    assert search.best is fast
    assert search.best.options(spec) == {"process_noise": 1.0, "roll_off": {"frequency": 60.0, "order": 2}}
    with pytest.raises(RequestError, match=r"options: unknown key 'bogus'"):
        robust_lqg(arm, spec, box, options={"bogus": (1,)})


#: The robust values measured in docs/robust-notes.md (32 elements, 13 x 5 grid, 0.1 % damping): the bundled
#: [control.lqg_robust].
ROBUST_LQG = {"process_noise": 0.3, "roll_off": {"frequency": 50.0, "order": 3},
              "weights": {"tip_position": 100.0, "modal_energy": 30.0, "torque": 1.0}}


@pytest.mark.parametrize("changes, all_stable", [(ROBUST_LQG, True), (QUIET_LQG, False)])
def test_robust_lqg_values_hold_over_the_box_on_16_elements(changes, all_stable):
    # the dense full-order verdict on a 5 x 3 grid over 0-1.2 kg x E +-10 % with 0.1 % modal damping:
    # the robust values (the bundled [control.lqg_robust]) hold everywhere, the quiet [control.lqg] (the negative control) does not
    base = fc.load_arm(fc.bundled_model())
    arm16 = dataclasses.replace(base, elements=16)
    spec = dataclasses.replace(base.controls["lqg"], verify_elements=16, **changes)
    K = fc.design_controller(fc.assemble(arm16), spec).controller
    stable = [direct_stable(arm16, K, tip_mass=m, youngs_modulus=E)
              for m in (0.0, 0.3, 0.6, 0.9, 1.2) for E in (1.8e11, 2.0e11, 2.2e11)]
    assert all(stable) == all_stable


def test_the_bundled_robust_lqg_is_the_measured_one():
    spec = fc.load_arm(fc.bundled_model()).controls["lqg_robust"]
    assert spec.process_noise == ROBUST_LQG["process_noise"] and dict(spec.roll_off) == ROBUST_LQG["roll_off"]
    assert dict(spec.weights) == ROBUST_LQG["weights"]
    assert dict(spec.robust) == {"arm.tip_mass": (0.0, 1.2), "arm.youngs_modulus": (1.8e11, 2.2e11)}


# -- Monte Carlo over the paper arm's box ------------------------------------------------

def _bench():
    """bench/bench_robust.py as a module (its monte_carlo is what the 1000-arm figure of the notes runs)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "bench_robust.py"
    spec = importlib.util.spec_from_file_location("bench_robust", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PAPER_BOX = {"arm.tip_mass": (0.0, 1.2), "arm.youngs_modulus": (1.8e11, 2.2e11)}


@pytest.mark.parametrize("name, changes, all_stable", [("lqg_robust", {}, True), ("lqg", {}, True),
                                                      ("lqg", QUIET_LQG, False)])
def test_monte_carlo_arms_equal_direct_verdicts_on_16_elements(name, changes, all_stable):
    # 40 uniform arms over the box, the bench's Monte Carlo (sweep's draws, judged_arm, auto verdict) against the
    # dense full-order verdict on arms built by hand: the same verdicts and |z|.  With 0.1 % damping the bundled
    # lqg_robust holds on all of them, and so does the bundled lqg, each arm running its schedule's design of
    # the nearest grid payload (designed here by hand on the nominal arm with that tip mass); the wave-2 quiet
    # lqg, unscheduled (the negative control), does not
    base = fc.load_arm(fc.bundled_model())
    spec = dataclasses.replace(base.controls[name], verify_elements=16, **changes)
    samples, verdicts, design, _ = _bench().monte_carlo(base, spec, PAPER_BOX, 40, seed=0, damping=ZETA)
    assert len(samples) == 40 and len({tuple(s.values()) for s in samples}) == 40
    for key, (lo, hi) in PAPER_BOX.items():
        assert all(lo <= s[key] <= hi for s in samples)
    arm16 = dataclasses.replace(base, elements=16)
    designs = {}

    def controller(m):
        if spec.schedule is None:
            return design.controller
        grabbed = min(spec.schedule, key=lambda p: (abs(p - m), -p))  # the nearest, the heavier at a midpoint
        if grabbed not in designs:
            designs[grabbed] = fc.design_controller(fc.assemble(dataclasses.replace(arm16, tip_mass=grabbed)), spec)
        return designs[grabbed].controller

    direct = [fc.closed_loop_verdict(fc.assemble(by_hand(arm16, tip_mass=s["arm.tip_mass"],
                                                         youngs_modulus=s["arm.youngs_modulus"])),
                                     controller(s["arm.tip_mass"]), method="dense") for s in samples]
    assert [v.stability for v in verdicts] == [v.stability for v in direct]
    # the same loop eigenvalues (auto may take the structured path): |z| to round-off
    assert_allclose([v.max_abs_z for v in verdicts], [v.max_abs_z for v in direct], rtol=0, atol=1e-10)
    assert all(v.stable for v in direct) == all_stable


# -- the Gu-Petkov-Konstantinov arm ------------------------------------------------------

GPK = "gu_petkov_konstantinov"


def test_gpk_specs_are_the_measured_ones():
    # docs/robust-notes.md, "The Gu-Petkov-Konstantinov arm": the book's payload box (Gu, Petkov, Konstantinov,
    # Robust Control Design with MATLAB, 2nd ed., Sec. 17.1: 0.15-0.35 kg) and E +-10 %
    arm = fc.load_arm(fc.bundled_model(GPK))
    robust = arm.controls["lqg_robust"]
    assert dict(robust.robust) == {"arm.tip_mass": (0.15, 0.35), "arm.youngs_modulus": (6.21e10, 7.59e10)}
    assert dict(robust.weights) == {"tip_position": 300.0, "modal_energy": 10.0, "torque": 10.0}
    assert dict(robust.roll_off) == {"frequency": 300.0, "order": 2}
    for spec in arm.controls.values():
        assert (spec.verify_elements, spec.verify_damping, spec.sensors) == (32, 1e-3, ("encoder",))
    assert arm.control("lqg") is arm.controls["lqg"]      # what control --design lqg runs


@pytest.mark.parametrize("tip_mass, stable", [(0.15, True), (0.25, True), (0.35, True), (0.0, False)])
def test_gpk_robust_lqg_holds_over_the_book_box(tip_mass, stable):
    # the dense full-order verdict of [control.lqg_robust] on its 32-element arms with 0.1 % damping, at the
    # box's payloads x E +-10 %; the empty arm (outside the box: the certificate loses it below 0.018 kg) is
    # the negative control
    arm = fc.load_arm(fc.bundled_model(GPK))
    spec = arm.controls["lqg_robust"]
    arm32 = dataclasses.replace(arm, elements=32)
    K = fc.design_controller(fc.assemble(arm32), spec).controller
    verdicts = [direct_stable(arm32, K, tip_mass=tip_mass, youngs_modulus=E) for E in (6.21e10, 6.9e10, 7.59e10)]
    assert all(verdicts) == stable


@pytest.mark.parametrize("args", [["--design", "lqg"], ["--design", "lqg", "--spec", "lqg_robust"]])
def test_gpk_control_exits_0(args, capsys):
    from flexctrl.cli import main

    assert main(["control", str(fc.bundled_model(GPK)), *args]) == 0
    assert "stable with the declared 0.1 % modal damping" in capsys.readouterr().out


# -- a payload grabbed mid-run ------------------------------------------------------------

from flexctrl.closed_loop import PlantSwitch, simulate_closed_loop, simulate_switched_loop  # noqa: E402
from flexctrl.robust import observer_handover, payload_step  # noqa: E402

#: The schedule's grid of the notes (refined on light arms; holds half-way, test above).
GRID = (0.0, 0.1, 0.3, 0.6, 1.2)


@pytest.fixture(scope="module")
def loop_case(arm, spec):
    """The 8-element arm with 0.1 % damping and the robust LQG (stable empty and loaded): a plant to switch."""
    K = fc.design_controller(fc.assemble(arm), dataclasses.replace(spec, **ROBUST_LQG)).controller
    return fc.assemble(by_hand(arm)), K


@pytest.mark.parametrize("delay, noise", [(0, None), (2, 1e-4)])
def test_a_switch_to_the_same_plant_and_controller_replays_the_unswitched_run(loop_case, delay, noise):
    # exact replay: the state mapped through the physical coordinates onto the same basis and the identity handover
    # are no switch, so the run equals simulate_closed_loop's (its block path, another arithmetic) to round-off,
    # with the delay line and the noise draws running through the switch
    fe, K = loop_case
    kw = {"target": 0.5, "torque_max": 1.0, "delay": delay, "sensor_noise": noise}
    ref = simulate_closed_loop(fe, K, 1.0, 1e-4, **kw)
    run, state = simulate_switched_loop(fe, K, 1.0, 1e-4, PlantSwitch(0.37, fe, K), **kw)
    assert state.sample == 370
    assert_allclose(state.qd_after, state.qd_before, rtol=0, atol=1e-12 * abs(state.qd_before).max())
    for key in ("hub_angle", "tip_position", "root_moment"):
        assert_allclose(run.y[key], ref.y[key], rtol=0, atol=1e-9 * abs(ref.y[key]).max())
    assert_allclose(run.u, ref.u, rtol=0, atol=1e-9)
    assert_allclose(run.rigid_angle, ref.rigid_angle, rtol=0, atol=1e-12)


def test_the_propagators_modal_state_is_the_exact_flow():
    # what the switch reads the FE state with: after 0.5 s under a held input, from a given start, the exact
    # scheme's (d, v) of an undamped mode equal the closed-form response and the free (rigid) mode's
    # d0 + v0 t + b u t^2 / 2; at the start they are the start
    from flexctrl.newmark import ModalPropagator

    omega, b, u, t = np.array([0.0, 3.0, 10.0]), np.array([1.0, 0.5, 0.2]), 0.7, 0.5
    d0, v0 = np.array([0.1, 0.2, -0.3]), np.array([1.0, -2.0, 0.5])
    prop = ModalPropagator(omega, np.zeros(3), b, np.zeros((1, 3, 3)), 1e-3, d0=d0, v0=v0, u0=u, scheme="exact")
    assert_allclose(prop.modal_state(), (d0, v0), rtol=0, atol=1e-15)
    prop.advance(u, 500, outputs=False)
    d, v = prop.modal_state()
    w = omega[1:]
    wt = w * t
    static = b[1:] * u / w**2
    d_exact = (d0[1:] - static) * np.cos(wt) + v0[1:] / w * np.sin(wt) + static
    v_exact = -(d0[1:] - static) * w * np.sin(wt) + v0[1:] * np.cos(wt)
    assert_allclose(d[1:], d_exact, rtol=0, atol=1e-13)
    assert_allclose(v[1:], v_exact, rtol=0, atol=1e-13)
    assert_allclose([d[0], v[0]], [d0[0] + v0[0] * t + b[0] * u * t * t / 2, v0[0] + b[0] * u * t], rtol=1e-13)


@pytest.mark.parametrize("capture", ["rest", "moving"])
def test_the_grab_conserves_angular_momentum_about_the_hub(arm, loop_case, capture):
    # the payload (1.2 kg and 2e-3 kg m^2 at the tip) grabbed mid-move: the angular momentum about the hub
    # of arm + payload, computed from the EMPTY arm's mass matrix (its rigid-rotation row, e_phi^T M q') plus the
    # payload's own m x_L w'(L) + J w''(L) from the tip kinematics (fe.T), is conserved by the impulsive grab
    # (a conservation law; the capture itself uses the loaded arm's M); at rest the payload adds nothing before
    fe, K = loop_case
    m, J = 1.2, 2e-3
    loaded = fc.assemble(dataclasses.replace(by_hand(arm), tip_mass=m, tip_inertia=J))
    _, state = simulate_switched_loop(fe, K, 1.0, 1e-4, PlantSwitch(0.3, loaded, K, capture=capture), target=0.5,
                                      torque_max=1.0)
    T = fe.T.toarray()
    L = fe.x_nodes[-1]

    def payload_momentum(qd):
        return m * L * (T[-2] @ qd) + J * (T[-1] @ qd)

    hub_row = fe.M.toarray()[0]
    before = hub_row @ state.qd_before + (0.0 if capture == "rest" else payload_momentum(state.qd_before))
    after = hub_row @ state.qd_after + payload_momentum(state.qd_after)
    assert abs(before) > 0.1                       # the arm is moving at the grab
    assert_allclose(after, before, rtol=1e-12)
    if capture == "moving":
        # q'+ = Phi Phi^T M q'-: the identity up to the basis's round-off (its condition number ~1e3)
        assert_allclose(state.qd_after, state.qd_before, rtol=0, atol=1e-10 * abs(state.qd_before).max())
    else:
        # an inelastic capture loses kinetic energy
        M0, M1 = fe.M.toarray(), loaded.M.toarray()
        assert state.qd_after @ M1 @ state.qd_after < state.qd_before @ M0 @ state.qd_before


def test_the_observer_handover_of_a_rigid_rotation(arm, spec):
    # a rigid rotation at rate w, grabbed at rest by the 1.2 kg design's arm: angular momentum about the hub
    # gives the rigid rate I_0 / I_1 w (I = the arms' hub_axis_inertia), and the impulse -m x_L w on the tip
    # gives mode k the rate -m x_L w phi_k(L) (phi_k(L): the loaded mode's tip displacement from the output row,
    # mass-normalised), closed forms of the inelastic capture; the estimate of an angle stays the angle
    s = scheduled_controller(arm, spec, (0.0, 1.2))
    bases = []
    for p in s.payloads:
        fe = fc.assemble(dataclasses.replace(arm, tip_mass=p))
        bases.append((fe, fc.modal_analysis(fe, method="dense")))
    (fe0, _), (fe1, m1) = bases
    velocity = la_solve(fe1.M.toarray(), fe0.M.toarray())
    H = observer_handover(s.designs[0], s.designs[1], bases, velocity)
    labels = list(s.designs[0].controller.state_labels)
    rows = list(s.designs[1].controller.state_labels)
    angle, rate = labels.index("xhat_rigid_angle"), labels.index("xhat_rigid_rate")
    x = 0.3 * (np.arange(len(labels)) == angle) + 2.0 * (np.arange(len(labels)) == rate)
    mapped = dict(zip(rows, H @ x))
    assert_allclose(mapped["xhat_rigid_angle"], 0.3, rtol=1e-12)
    assert_allclose(mapped["xhat_rigid_rate"], 2.0 * fe0.hub_axis_inertia / fe1.hub_axis_inertia, rtol=1e-10)
    tip = fe1.outputs["tip_position"] @ m1.shapes  # w(L) of each loaded mode
    n = s.designs[1].plant.nstates // 2 - 1
    for k in range(1, n + 1):
        assert_allclose(mapped[f"xhat_eta_{k}_rate"], -1.2 * fe1.x_nodes[-1] * 2.0 * tip[k], rtol=1e-8,
                        atol=1e-10)
        assert abs(mapped[f"xhat_eta_{k}"]) < 1e-12
    for name in rows:                               # the roll-off filter's states are copied
        if not name.startswith("xhat_") or not name[5:].startswith(("rigid", "eta_")):
            assert mapped[name] == x[labels.index(name)]


def la_solve(A, B):
    return np.linalg.solve(A, B)


@pytest.fixture(scope="module")
def bundled():
    """The bundled [control.lqg] (32 elements, declared 0.1 % damping), scheduled on GRID, and the same spec without roll-off (the gains then switch on the torque directly)."""
    base = fc.load_arm(fc.bundled_model())
    spec = base.controls["lqg"]
    bare = dataclasses.replace(spec, roll_off=None)
    return base, spec, scheduled_controller(base, spec, GRID), bare, scheduled_controller(base, bare, GRID)


@pytest.mark.parametrize("payload", [1.2, 0.45])
def test_a_move_that_grabs_its_payload_mid_run_stays_stable_and_bumpless(bundled, payload):
    # the issue's check: the move starts empty, grabs the payload at rest 1 s in (moving at speed, the torque
    # near its limit), the schedule told; the loaded arm's verdict, the response dying out, the target reached,
    # |tau| <= tau_max and no command jump above tau_max at the grab.  The negative control: the same run with
    # the empty arm's design of the wave-2 quiet knobs kept (no schedule; the issue measured it unstable from
    # 0.4 kg) is unstable on the loaded arm and its vibration grows
    base, spec, schedule, _, _ = bundled
    step = payload_step(base, spec, schedule, payload, 1.0)
    c, k = step.result.u_command, step.switch.sample * round(spec.sample_time / spec.dt)
    assert step.verdict.stability == "stable"
    assert step.decay < 0.2
    assert abs(step.result.y["hub_angle"][-1] - spec.target) < 0.01 * spec.target
    assert step.torque_peak <= spec.torque_max
    assert abs(c[k] - c[k - 1]) < spec.torque_max and step.torque_jump < spec.torque_max
    quiet = dataclasses.replace(spec, process_noise=1e-3, roll_off={"frequency": 100.0, "order": 2}, schedule=None)
    fixed = payload_step(base, quiet, scheduled_controller(base, quiet, (0.0,)), payload, 1.0)
    assert fixed.verdict.stability == "unstable" and fixed.decay > 1.0


def test_the_handover_keeps_the_jump_below_tau_max_where_copying_the_state_does_not(bundled):
    # without a roll-off the torque is -K x_hat: copying the empty arm's estimate into the loaded arm's design
    # (other modal coordinates) commands a 2.3 N m jump; the estimate handed over through the FE coordinates
    # leaves only the gains' difference on the same estimate (0.54 N m, docs/robust-notes.md)
    base, _, _, bare, schedule = bundled
    jumps = []
    for handover in (True, False):
        step = payload_step(base, bare, schedule, 1.2, 1.0, handover=handover)
        c, k = step.result.u_command, step.switch.sample * round(bare.sample_time / bare.dt)
        assert step.verdict.stability == "stable"
        jumps.append(abs(c[k] - c[k - 1]))
    assert jumps[0] < bare.torque_max < jumps[1]


@pytest.mark.parametrize("changes, match", [
    ({"time": 0.3705}, r"PlantSwitch.time = 0.3705: expected a whole number of sample times"),
    ({"time": 1.0}, r"PlantSwitch.time = 1.0: expected .* between 0 and t_end"),
    ({"capture": "thrown"}, r"PlantSwitch.capture = 'thrown': expected 'rest' or 'moving'"),
    ({"handover": np.eye(2)}, r"PlantSwitch.handover"),
])
def test_a_bad_switch_is_refused_in_one_line(loop_case, changes, match):
    fe, K = loop_case
    switch = dataclasses.replace(PlantSwitch(0.3, fe, K), **changes)
    with pytest.raises(RequestError, match=match):
        simulate_switched_loop(fe, K, 1.0, 1e-4, switch)


# -- the report's certificate section -------------------------------------------------------

def test_the_report_section_shows_the_certificate_it_ships(arm, spec, tmp_path):
    # the section's numbers are those of the certificate.csv it ships, recomputed from the rows (stable fraction,
    # worst vibration ratio, the worst arm = the largest |z|); the heat map is embedded; no certificate, no section
    import csv

    from flexctrl.report import certificate_html, render_certificate

    boxed = dataclasses.replace(spec, **ROBUST_LQG, robust={"arm.tip_mass": (0.0, 0.6)})
    summary = render_certificate(arm, boxed, tmp_path, grid=(2,))
    with open(tmp_path / "certificate.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == summary["n_arms"] == 2
    fraction = sum(r["stability"] == "stable" for r in rows) / len(rows)
    ratio = max(float(r["vibration_vs_redesign"]) for r in rows)
    worst = max(rows, key=lambda r: float(r["max_abs_z"]))
    # the CSV keeps 12 significant digits
    assert_allclose([summary["stable_fraction"], summary["vibration_vs_redesign_max"]], [fraction, ratio],
                    rtol=1e-11)
    assert_allclose(summary["worst"]["values"]["arm.tip_mass"], float(worst["arm.tip_mass"]), rtol=1e-11)
    page = certificate_html({"certificate": summary}, tmp_path)
    assert f"{100 * fraction:.1f} % of 2 arms" in page and f"{ratio:.4g}×" in page
    assert f"arm.tip_mass = {float(worst['arm.tip_mass']):.4g}" in page
    assert f"ζ* (undamped)</td><td>{summary['worst']['damping_margin']:.4g}" in page
    # the box starts at 0 kg: nothing below it; above, lost or held to a stated value
    assert "no physical arm beyond 0" in page and ("lost at" in page or "as far as searched" in page)
    assert page.count("data:image/png;base64,") == 1
    assert "designed once" in page
    # a schedule's certificate ran a design per payload: the section must not say "designed once"
    scheduled = certificate_html({"certificate": {**summary, "schedule": [0.0, 0.3, 0.6]}}, tmp_path)
    assert "designed once" not in scheduled and "designed on each of its 3 schedule payloads (0..0.6 kg" in scheduled
    assert certificate_html({}, tmp_path) == ""


def test_demo_certify_without_a_robust_box_is_refused_before_anything_runs(tmp_path, write_model, capsys):
    from flexctrl.cli import main

    path = write_model(replace={'robust = { "arm.tip_mass" = [0.0, 1.2], "arm.youngs_modulus" = [1.8e11, 2.2e11] }':
                                ""})
    out = tmp_path / "out"
    assert main(["demo", str(path), "--certify", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "demo --certify: " in err and "expected an LQG spec with a robust" in err and err.count("\n") == 1
    assert not out.exists()


def test_a_schedule_on_the_certificate_runs_each_arms_design(arm, spec):
    # at grid payloads the schedule's design is the per-arm redesign (the same spec on the same arm), so its
    # vibration ratio is exactly 1; every verdict equals the dense one of the design the schedule picks there
    from flexctrl.robust import certify_schedule

    s = scheduled_controller(arm, spec, (0.0, 0.6))
    cert = certify_schedule(arm, spec, s, {"arm.tip_mass": (0.0, 0.6)}, grid=(2,))
    assert [a.values["arm.tip_mass"] for a in cert.arms] == [0.0, 0.6]
    assert [a.vibration_vs_redesign for a in cert.arms] == [1.0, 1.0]
    for a, design in zip(cert.arms, s.designs):
        direct = fc.closed_loop_verdict(fc.assemble(by_hand(arm, tip_mass=a.values["arm.tip_mass"])),
                                        design.controller, method="dense")
        assert a.stability == direct.stability
        assert_allclose(a.max_abs_z, direct.max_abs_z, rtol=0, atol=1e-10)
    # without the payload among the keys every arm carries the nominal (empty) arm's payload, and its design
    stiff = certify_schedule(arm, spec, s, {"arm.youngs_modulus": (1.9e11, 2.1e11)}, grid=(2,), redesign=False,
                             bangbang=False, margins=False)
    for a in stiff.arms:
        direct = fc.closed_loop_verdict(fc.assemble(by_hand(arm, youngs_modulus=a.values["arm.youngs_modulus"])),
                                        s.designs[0].controller, method="dense")
        assert_allclose(a.max_abs_z, direct.max_abs_z, rtol=0, atol=1e-10)


@pytest.mark.parametrize("payloads", [(0.0,), (0.0, 0.1)])
def test_a_schedules_outward_search_agrees_with_direct_bisection_on_its_heaviest_design(arm, spec, payloads):
    # beyond its heaviest payload a schedule runs its heaviest design: where that one is lost, by a direct scan
    # (the search's own 0.05 kg steps) and bisection to 1e-5 kg on the dense full-order verdict (the 0 kg
    # design is lost between 0.2 and 0.3 kg; the 0.1 kg one holds as far as the search goes, 0.5 kg)
    from flexctrl.robust import certify_schedule

    s = scheduled_controller(arm, spec, payloads)
    cert = certify_schedule(arm, spec, s, {"arm.tip_mass": (0.0, 0.1)}, grid=(3,), reach=4.0, redesign=False,
                            bangbang=False, margins=False)
    K = s.designs[-1].controller
    step = cert.search_step["arm.tip_mass"]
    assert_allclose(step, 0.05, rtol=1e-12)
    good, bad = 0.1, None
    for k in range(1, 9):  # reach 4 box widths = 8 steps
        if not direct_stable(arm, K, tip_mass=0.1 + k * step):
            bad = 0.1 + k * step
            break
        good = 0.1 + k * step
    lo_side, hi_side = cert.holds_to["arm.tip_mass"]
    assert lo_side is None  # below 0 kg is no arm
    if bad is None:
        assert hi_side is None
        return
    while bad - good > 1e-5:
        mid = 0.5 * (good + bad)
        good, bad = (mid, bad) if direct_stable(arm, K, tip_mass=mid) else (good, mid)
    assert abs(hi_side - bad) <= cert.search_tol["arm.tip_mass"] + 1e-5


def test_a_certificate_runs_the_specs_anti_windup_as_control_does():
    # issue 22's wound-up move (LQR with integral = 1e3, torque_max = 1 N m, 0.5 rad): a certificate's arm is
    # the move compare_move runs with the spec's back-calculation (the design's own arm, no perturbation,
    # undamped), not the wound-up one; 8 elements for speed
    from flexctrl.certify import check_arm
    from flexctrl.workflows import compare_move

    arm = dataclasses.replace(fc.load_arm(fc.bundled_model()), elements=8)
    spec = dataclasses.replace(arm.controls["lqr"], integral=1e3, torque_max=1.0, target=0.5, t_end=4.0,
                               anti_windup=100.0, verify_elements=None, verify_damping=None, n_modes=4)
    comparison = compare_move(fc.assemble(arm), spec)
    check = check_arm(comparison.design, arm, {}, None, bangbang=False, margins=False)
    reference = comparison.metrics["closed_loop"]
    assert_allclose(check.residual_tip_rms_m, reference["residual_tip_rms_m"], rtol=1e-9)
    assert_allclose(check.peak_torque_nm, reference["peak_torque_nm"], rtol=1e-9)
    # the per-arm redesign on the same arm is the same design, run the same way
    assert_allclose(check.redesign_residual_tip_rms_m, reference["residual_tip_rms_m"], rtol=1e-9)


@pytest.fixture(scope="module")
def bundled_schedule():
    """The bundled [control.lqg] as it runs (32 elements, its schedule) and its designs."""
    base = fc.load_arm(fc.bundled_model())
    spec = base.controls["lqg"]
    return base, spec, scheduled_controller(base, spec)


def test_the_bundled_scheduled_lqg_meets_the_issues_targets_on_the_box(bundled_schedule):
    # issue 19's targets for the practical controller, on the full 32-element arm with the declared 0.1 %
    # damping, E unknown to the schedule: stable, residual vibration within 2x of the same spec designed for
    # exactly that arm (an independent design), GM >= 2 and PM >= 30 deg at the plant input, |tau| <= tau_max.
    # A subset of the 13 x 5 grid (the bench runs all 65 arms: docs/robust-notes.md) at both E edges, where
    # the modulus mismatch is largest
    from flexctrl.robust import certify_schedule

    base, spec, schedule = bundled_schedule
    cert = certify_schedule(base, spec, schedule, {"arm.tip_mass": (0.0, 1.2), "arm.youngs_modulus": (1.8e11, 2.2e11)},
                            grid=(4, 2), damping=ZETA)
    assert cert.stable_fraction == 1.0
    assert cert.vibration_vs_redesign_max <= 2.0
    assert cert.gain_margin_min >= 2.0 and cert.phase_margin_min >= 30.0
    assert cert.peak_torque_max <= spec.torque_max
    # half-way between schedule points, with the design of either neighbour: stable (the dense verdict)
    for lo, hi in ((0.0, 0.025), (0.1, 0.15), (1.1, 1.2)):
        for E in (1.8e11, 2.2e11):
            fe = fc.assemble(by_hand(spec.verification_arm(base), tip_mass=(lo + hi) / 2, youngs_modulus=E))
            for p in (lo, hi):
                K = schedule.designs[schedule.payloads.index(p)].controller
                assert fc.closed_loop_verdict(fe, K, method="dense").stable, (lo, hi, E, p)
