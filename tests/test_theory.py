"""flexctrl.theory (the report's "closed form" column) against the independent BVP of tests/reference.py."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
import reference

L, EI, RHOA = 1.5, 20.0, 0.8  # the paper's arm; beam mass 1.2 kg, own hub inertia rho A L^3 / 3 = 0.9 kg m^2


@pytest.mark.parametrize("loads", [
    {},
    {"hub_inertia": 0.1},
    {"tip_mass": 0.1},
    {"tip_inertia": 0.01},
    {"tip_mass": 0.5, "tip_inertia": 0.02},
    {"hub_inertia": 0.1, "tip_mass": 0.1, "tip_inertia": 0.005},  # models/bazezew_payload.toml-like
], ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()) or "bare")
def test_closed_form_matches_the_reference_bvp(loads):
    # reference.frequencies_bvp: the same boundary-value problem written independently (its own basis,
    # determinant and root finder); agreement to 1e-9 leaves no room for a wrong sign or factor in any load term
    ours = fc.uniform_arm_frequencies(L, EI, RHOA, n=5, **loads)
    theirs = reference.frequencies_bvp(L, EI, RHOA, n=5, **loads)
    assert_allclose(ours, theirs, rtol=1e-9)


@pytest.mark.parametrize("key, value", [("hub_inertia", 0.1), ("tip_mass", 0.1), ("tip_inertia", 0.01)])
def test_each_load_moves_the_first_frequency_the_right_way(key, value):
    # every added inertia lowers the first frequency (Rayleigh quotient: more kinetic energy, same strain);
    # hub inertia moves it from the hinged-free 34.26 rad/s towards the clamped-free 7.81 rad/s, not below
    bare = reference.frequencies_bvp(L, EI, RHOA, n=1)[0]
    clamped = 1.875104068711961**2 / L**2 * np.sqrt(EI / RHOA)
    loaded = fc.uniform_arm_frequencies(L, EI, RHOA, n=1, **{key: value})[0]
    assert loaded < bare and (loaded > clamped or key != "hub_inertia")
    assert_allclose(loaded, reference.frequencies_bvp(L, EI, RHOA, n=1, **{key: value})[0], rtol=1e-9)


def test_clamped_hub_is_the_clamped_free_cantilever():
    # Blevins: clamped-free roots beta L = 1.8751, 4.6941, 7.8548
    roots = np.array([1.875104068711961, 4.694091132974175, 7.854757438237613])
    expected = roots**2 / L**2 * np.sqrt(EI / RHOA)
    assert_allclose(fc.uniform_arm_frequencies(L, EI, RHOA, n=3, clamped=True), expected, rtol=1e-10)
    assert_allclose(fc.uniform_arm_frequencies(L, EI, RHOA, n=3, clamped=True, tip_mass=0.1),
                    reference.frequencies_bvp(L, EI, RHOA, n=3, tip_mass=0.1, hub="clamped"), rtol=1e-9)
