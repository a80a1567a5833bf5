"""Linear MPC (flexctrl.mpc): its QP against an independent formulation, its linear law, its fallback.

Oracles: the principle of
optimality (with the DARE's terminal cost, the unconstrained first move is the LQR's, -K e0); the
full-order verdict of flexctrl.stability on the linear law.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.workflows import verification_model
from flexctrl.errors import RequestError
from flexctrl.mpc import mpc_controller
from flexctrl.stability import closed_loop_verdict

N = 30
TIGHT = {"eps_abs": 1e-11, "eps_rel": 1e-11, "max_iter": 200000, "polishing": True}


@pytest.fixture(scope="module")
def setup():
    arm = fc.load_arm(fc.bundled_model())
    spec = arm.controls["lqr"]
    fe = verification_model(arm, spec)
    return arm, spec, fe, fc.modal_analysis(fe, method="dense")


def _mpc(setup, **kw):
    _, spec, fe, modes = setup
    args = dict(sample_time=spec.sample_time, horizon=N, weights=spec.weights, torque_max=1.0, modes=modes,
                settings=TIGHT)
    args.update(kw)
    return mpc_controller(fe, 4, **args)


def test_unconstrained_first_move_is_the_lqr(setup):
    # principle of optimality: with terminal cost S (the DARE's), the finite-horizon optimum is the LQR law
    m = _mpc(setup, torque_max=1e6)
    e0 = np.zeros(m.plant.nstates)
    e0[0] = -1e-3  # 1 mrad from the target: far from every bound
    z, status = m.solve(e0, 0.0)
    assert status == "solved"
    assert_allclose(z[0], -(m.K @ e0)[0], rtol=1e-6)


def test_solver_failure_falls_back_to_the_clipped_lqr_and_is_counted(setup):
    m = _mpc(setup, torque_rate_max=40.0, settings={"max_iter": 1})
    x = np.zeros(m.plant.nstates)
    torque = m.step(x, 0.5)
    assert m.fallback_samples == 1
    e0 = -0.5 * np.eye(m.plant.nstates)[m.plant.state_labels.index("rigid_angle")]
    lqr = float(-(m.K @ e0)[0])
    assert lqr > 0.04
    assert torque == pytest.approx(min(lqr, 40.0 * 1e-3))  # the LQR, clipped to the rate bound from rest


def test_linear_law_is_the_lqr_and_its_full_order_verdict(setup):
    _, spec, fe, modes = setup
    m = _mpc(setup)
    law = m.linear_law()
    K = np.asarray(law.D)[:, :-1]
    assert_allclose(K, -m.K, rtol=0, atol=0)
    verdict = closed_loop_verdict(fe, law, modes=modes)
    assert verdict.stability != "unstable"


@pytest.mark.parametrize("kw, match", [
    ({"horizon": 0}, r"horizon = 0: expected a whole number of samples from 1 to 2000"),
    ({"torque_max": 0.0}, r"torque_max = 0.0: expected a torque > 0 \[N m\]"),
    ({"torque_rate_max": -1.0}, r"torque_rate_max = -1.0: expected a torque rate > 0"),
])
def test_refused(setup, kw, match):
    with pytest.raises(RequestError, match=match):
        _mpc(setup, **kw)
