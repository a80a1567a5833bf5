"""Torque profiles: values, exact integrals (against quadrature) and cell-mean sampling."""

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import quad

import flexctrl as fc

PROFILES = [
    fc.TorqueProfile("pulse", amplitude=0.3, duration=0.4),
    fc.TorqueProfile("bangbang", amplitude=0.1, duration=0.5),
    fc.TorqueProfile("sine", amplitude=0.2, duration=0.7, frequency=3.0),
    fc.TorqueProfile("trapezoid", amplitude=0.2, duration=0.6, ramp=0.1),
    fc.TorqueProfile("table", times=(0.1, 0.2, 0.5), values=(0.0, 1.0, -0.5)),
]


@pytest.mark.parametrize("profile", PROFILES, ids=lambda p: p.profile)
def test_integral_equals_adaptive_quadrature(profile):
    # independent: scipy's adaptive Gauss-Kronrod on u(t), with the switch points given
    points = [profile.duration / 2, profile.duration, 0.1, 0.2, 0.5, 0.6 - 0.1]
    for t in (0.05, 0.23, 0.41, 0.66, 1.0):
        expected, _ = quad(profile, 0.0, t, points=[p for p in points if p < t], limit=200, epsabs=1e-14)
        assert_allclose(profile.integral(t), expected, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("profile", PROFILES, ids=lambda p: p.profile)
def test_zero_after_duration(profile):
    assert_allclose(profile(np.array([profile.duration + 1e-9, 5.0])), 0.0, atol=0)


def test_bangbang_is_plus_then_minus():
    p = PROFILES[1]
    assert_allclose(p(np.array([0.0, 0.1, 0.2499, 0.25, 0.4])), [0.1, 0.1, 0.1, -0.1, -0.1])


@pytest.mark.parametrize("dt", [1e-4, 3e-4, 7e-3])
@pytest.mark.parametrize("profile", PROFILES, ids=lambda p: p.profile)
def test_cell_means_keep_the_impulse(profile, dt):
    # the trapezoidal sum of the samples is the exact impulse  int u dt  (a conservation property)
    t = fc.time_grid(1.0, dt)
    u = fc.sample_torque(profile, t)
    assert_allclose(np.trapezoid(u, t), profile.integral(1.0), rtol=1e-12, atol=1e-15)


def test_switch_between_nodes_gets_the_cell_mean():
    # bang-bang switch at 0.25 s inside the cell of node 833 (t = 0.2499): 0.1 on 2/3 of it, -0.1 on 1/3
    t = fc.time_grid(2.0, 3e-4)
    u = fc.sample_torque(PROFILES[1], t)
    k = int(np.argmin(np.abs(t - 0.25)))
    lo, hi = t[k] - (t[1] - t[0]) / 2, t[k] + (t[1] - t[0]) / 2
    assert_allclose(u[k], (0.1 * (0.25 - lo) - 0.1 * (hi - 0.25)) / (hi - lo), rtol=1e-12)
    assert u[k - 1] == 0.1 and u[k + 1] == -0.1


def test_callables_and_arrays():
    t = fc.time_grid(1.0, 0.1)
    assert_allclose(fc.sample_torque(lambda s: 2 * s, t), 2 * t)
    assert_allclose(fc.sample_torque(np.ones(t.size), t), 1.0)


@pytest.mark.parametrize(
    "torque, message",
    [
        (lambda s: np.nan, r"torque at t = 0 s is nan: expected a finite number"),
        (np.ones(3), r"torque samples have shape \(3,\): expected \(11,\)"),
        (np.full(11, np.inf), r"torque at t = 0 s is inf"),
    ],
)
def test_bad_samples(torque, message):
    with pytest.raises(ValueError, match=message):
        fc.sample_torque(torque, fc.time_grid(1.0, 0.1))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(profile="square"), r"torque profile = 'square': expected one of"),
        (dict(profile="pulse", amplitude=np.inf, duration=1.0), r"amplitude = inf: expected a finite number"),
        (dict(profile="pulse", amplitude=1.0, duration=0.0), r"duration = 0\.0: expected a number > 0"),
        (dict(profile="sine", amplitude=1.0, duration=1.0), r"frequency = 0\.0: expected a number > 0"),
        (dict(profile="trapezoid", amplitude=1.0, duration=1.0, ramp=0.6), r"ramp = 0\.6: expected 2 \* ramp <= duration"),
        (dict(profile="table", times=(0.0, 0.0), values=(1.0, 1.0)), r"time\[1\] = 0\.0 after 0\.0"),
        (dict(profile="table", times=(-1.0, 0.0), values=(1.0, 1.0)), r"first time = -1\.0: expected >= 0"),
        (dict(profile="pulse", amplitude=True, duration=1.0), r"amplitude = True: expected a number"),
        (dict(profile="pulse", amplitude=1.0, duration=np.bool_(True)), r"duration = (np\.)?True_?: expected a number"),
        (dict(profile="pulse", amplitude=10**400, duration=1.0), r"amplitude = an integer of 401 digits: expected a finite"),
        (dict(profile="pulse", amplitude=1.0, duration=-10**400), r"duration = an integer of 401 digits: expected a finite"),
        (dict(profile="pulse", amplitude=1.0, duration=np.nan), r"duration = nan: expected a number > 0"),
    ],
)
def test_bad_profiles(kwargs, message):
    with pytest.raises(fc.RequestError, match=message):
        fc.TorqueProfile(**kwargs)


def test_numpy_numbers_are_numbers():
    # the rule of flexctrl._validate: numpy integers and floats are accepted like Python's
    a = fc.TorqueProfile("sine", amplitude=np.float32(0.5), duration=np.int64(2), frequency=np.int8(1))
    b = fc.TorqueProfile("sine", amplitude=0.5, duration=2.0, frequency=1.0)
    t = np.linspace(0.0, 2.5, 11)
    assert_allclose(a.integral(t), b.integral(t), rtol=0, atol=0)
