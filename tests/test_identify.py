"""Identification from measured records (issue 21).

The "measured" record is made by flexctrl's geometrically NONLINEAR referee (:func:`flexctrl.simulate_nonlinear`,
exact planar kinematics, trapezoidal steps with Newton), not the linear FE model the fit simulates, on a
32-element arm whose parameters differ from the bundled file's: E 5 % higher, a 0.1 kg tip mass and Rayleigh
damping giving 0.5 % and 0.3 % on the first two modes (the referee takes Rayleigh damping only, so the truth and
the fit use the Rayleigh pair; its alpha also damps the rigid rotation, as hub friction would).  Torque: a lab's
rest-to-rest bang-bang, +-0.2 N m over 0.5 s; encoder at 1 kHz, 1e-4 rad white noise, 0.01 rad offset.  The truth
is the arm the referee ran: nothing here is tuned to the fit.
"""

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.errors import RequestError
from flexctrl.identify import era_modes, identify, propagate
from flexctrl.measurements import Measurements, read_measurements

E_NOMINAL = 2.0e11
TIP_MASS = 0.1
NOISE = 1e-4
OFFSET = 0.01
REFEREE_DT = 5e-5
FIT4 = ("arm.youngs_modulus", "arm.tip_mass", "damping.rayleigh_alpha", "damping.rayleigh_beta")


def _one_blas_thread():
    import contextlib

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def rayleigh_pair(w1, w2, z1, z2):
    """alpha, beta with alpha / (2 w) + beta w / 2 = zeta at the first two modes."""
    return tuple(np.linalg.solve([[1 / (2 * w1), w1 / 2], [1 / (2 * w2), w2 / 2]], [z1, z2]))


@pytest.fixture(scope="module")
def truth():
    arm = fc.load_arm(fc.bundled_model(), elements=32)
    stiffer = tuple(dataclasses.replace(s, youngs_modulus=1.05 * s.youngs_modulus) for s in arm.segments)
    undamped = dataclasses.replace(arm, segments=stiffer, tip_mass=TIP_MASS)
    w = fc.modal_analysis(fc.assemble(undamped), 2).flexible_omega
    alpha, beta = rayleigh_pair(w[0], w[1], 0.005, 0.003)
    true = dataclasses.replace(undamped, damping=fc.Damping(rayleigh=(alpha, beta)))
    modes = fc.modal_analysis(fc.assemble(true), 3)
    torque = fc.TorqueProfile("bangbang", amplitude=0.2, duration=0.5)
    # the referee at 5e-5 s: its trapezoidal O(dt^2) error biased E by 0.8 of the fit's std at 1e-4 s (0.2 here,
    # docs/identify-notes.md), which the intervals must not be charged with; the finer step costs ~0.6 s
    with _one_blas_thread():  # the referee's small dense solves: OpenBLAS's threads made it 51 s instead of 3 s
        ref = fc.simulate_nonlinear(true, torque, 3.0, REFEREE_DT, linearity=False,
                                    outputs=["hub_angle", "tip_position"])
    step = round(1e-3 / REFEREE_DT)
    t, u, hub = ref.t[::step], ref.u[::step], ref.y["hub_angle"][::step]  # the 1 kHz encoder; u held over 1 ms
    return dict(arm=arm, true=true, alpha=alpha, beta=beta, omega=modes.flexible_omega[:3],
                zeta=modes.damping_ratio[:3], t=t, u=u, hub=hub, tip=ref.y["tip_position"][::step])


def record(truth, seed, t_end=3.0, scale=1.0):
    rng = np.random.default_rng(seed)
    keep = truth["t"] <= t_end + 1e-9
    t = truth["t"][keep]
    hub = scale * truth["hub"][keep] + OFFSET + NOISE * rng.standard_normal(t.size)
    return Measurements("", (t, scale * truth["u"][keep]), {"hub_angle": (t, hub)})


@pytest.fixture(scope="module")
def fitted(truth):
    return identify(truth["arm"], record(truth, 0), fit=FIT4)


# -- reading records ---------------------------------------------------------------------------------------------

def test_read_measurements_keeps_channels_on_their_own_clocks(tmp_path):
    path = tmp_path / "rec.csv"
    path.write_text("t,torque,hub_angle,tip_position,rigid_angle\n"
                    "0.0,0.1,0.0,,9\n0.001,0.1,,0.5,9\n0.0025,,2e-3,0.25,9\n0.004,0.0,3e-3,nan,9\n")
    m = read_measurements(path)
    assert_allclose(m.torque[0], [0.0, 0.001, 0.004])
    assert_allclose(m.torque[1], [0.1, 0.1, 0.0])
    assert_allclose(m.channels["hub_angle"][0], [0.0, 0.0025, 0.004])
    assert_allclose(m.channels["tip_position"][1], [0.5, 0.25])
    assert m.ignored == ("rigid_angle",)


@pytest.mark.parametrize("text, match", [
    (b"\x89PNG\r\n\x1a\n\x00\x00", "not UTF-8|NUL"),
    ("time,torque,hub_angle\n0,0,0\n1,0,0\n", "no column 't'"),
    ("t,hub_angle\n0,0\n1,0\n", "no column 'torque'"),
    ("t,torque,hub_angle\n0,0,0\n2,0,0\n1,0,0\n", "row 4 column 't' = 1.0 after 2.0"),
    ("t,torque,hub_angle\n0,0,0\nnan,0,0\n1,0,0\n", "row 3 column 't' is empty or NaN"),
    ("t,torque,hub_angle\n0,0,0\n,0,0\n", "row 3 column 't' is empty"),
    ("t,torque,hub_angle\n0,0,0\n1,abc,0\n", "row 3 column 'torque' = 'abc': expected a number"),
    ("t,torque,hub_angle\n0,0,0\n1,0\n", "row 3 has 2 cells: expected 3"),
    ("t,torque,rigid_angle\n0,0,0\n1,0,0\n", "no sensor column"),
])
def test_read_measurements_refuses_bad_input_in_one_line(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(RequestError, match=match) as info:
        read_measurements(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_read_measurements_refuses_a_folder(tmp_path):
    with pytest.raises(RequestError, match="a folder"):
        read_measurements(tmp_path)


# -- the model the fit simulates ---------------------------------------------------------------------------------

def test_propagate_matches_flexctrl_exact_modal_simulation(truth):
    # independent formulation: simulate(scheme="exact") (exact per-mode flow, its own convolution code)
    fe = fc.assemble(truth["true"])
    t, u = truth["t"][:1001], truth["u"][:1001]
    ours = propagate(fe, t, u, ["hub_angle", "tip_position"])
    ref = fc.simulate(fe, u, t[-1], t[1] - t[0], scheme="exact", outputs=["hub_angle", "tip_position"])
    for name in ours:
        assert_allclose(ours[name], ref.y[name], rtol=0, atol=1e-9 * np.abs(ref.y[name]).max())


def test_the_fits_fe_model_at_trial_values_is_the_assembled_one():
    # the fit updates M, K and the output rows as affine functions of the arm.* keys instead of assembling
    # each trial: the same model as fc.assemble at a point moving every key (round-off: 1e-12 of each entry)
    from flexctrl.identify import _AffineFE, with_values

    arm = fc.load_arm(fc.bundled_model(), elements=6)
    keys = ("arm.youngs_modulus", "arm.density", "arm.hub_inertia", "arm.tip_mass", "arm.tip_inertia",
            "damping.rayleigh_alpha", "damping.rayleigh_beta")
    start = dict(zip(keys, (2e11, 8000.0, 0.01, 0.1, 1e-4, 0.3, 3e-5)))
    affine = _AffineFE(arm, keys, start)
    assert affine.ok
    trial = with_values(arm, dict(zip(keys, (2.3e11, 7100.0, 0.03, 0.02, 4e-4, 0.1, 1e-5))))
    ours, exact = affine.fe(trial), fc.assemble(trial)
    for a, b in [(ours.M.toarray(), exact.M.toarray()), (ours.K.toarray(), exact.K.toarray()), (ours.B, exact.B),
                 *((ours.outputs[n], exact.outputs[n]) for n in exact.outputs)]:
        assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
    assert ours.arm is trial and set(ours.outputs) == set(exact.outputs)


def test_tip_acceleration_is_the_second_derivative_of_tip_position():
    arm = dataclasses.replace(fc.load_arm(fc.bundled_model(), elements=6), damping=fc.Damping(modal_ratio=(0.02,)))
    fe = fc.assemble(arm)
    h = 1e-5
    t = h * np.arange(20001)
    u = 0.1 * np.sin(20 * t)  # smooth, so the held steps are an O(h) perturbation
    y = propagate(fe, t, u, ["tip_position", "tip_acceleration"])
    fd = (y["tip_position"][2:] - 2 * y["tip_position"][1:-1] + y["tip_position"][:-2]) / h**2
    # central second difference: O(h^2) from the smooth part, O(h) from the hold; 1e-3 of the peak
    assert_allclose(fd[1000:], y["tip_acceleration"][1:-1][1000:], atol=1e-3 * np.abs(fd).max())


# -- the fit against the nonlinear referee -----------------------------------------------------------------------

def test_fit_recovers_the_referees_arm(truth, fitted):
    r = fitted
    values = dict(zip(r.keys, r.values))
    # issue 21: E and tip mass within 1 %, first three frequencies within 0.2 %, two damping ratios within 20 %
    assert_allclose(values["arm.youngs_modulus"], 1.05 * E_NOMINAL, rtol=0.01)
    assert_allclose(values["arm.tip_mass"], TIP_MASS, rtol=0.01)
    assert_allclose(r.frequencies_rad_s["after"], truth["omega"], rtol=0.002)
    assert_allclose(r.damping_ratios["after"][:2], truth["zeta"][:2], rtol=0.2)
    assert_allclose(r.offsets["hub_angle"], OFFSET, atol=5 * NOISE)
    # the residual is the encoder noise (the sample std of 3001 draws is within ~3 % of 1e-4)
    assert_allclose(r.fit_rms["hub_angle"], NOISE, rtol=0.08)
    assert r.warnings == ()
    for key, truth_value in zip(FIT4, (1.05 * E_NOMINAL, TIP_MASS, truth["alpha"], truth["beta"])):
        lo, hi = r.parameters[key]["ci95"]
        assert lo <= truth_value <= hi, (key, lo, truth_value, hi)
    assert r.frequencies_rad_s["before"][0] > 1.08 * truth["omega"][0]  # the file's arm really was off
    assert isinstance(r.arm, fc.Arm) and r.arm.tip_mass == values["arm.tip_mass"]
    summary = r.summary()
    assert summary["parameters"]["arm.tip_mass"]["value"] == values["arm.tip_mass"]
    assert len(summary["frequencies_rad_s"]["measured"]) == 3 and summary["fit_rms"] == dict(r.fit_rms)


def test_frequency_route_agrees_with_the_fit(truth, fitted):
    era = fitted.era
    assert era is not None
    # issue 21: both routes agree on the first two frequencies to 0.5 %
    assert_allclose(era.frequencies_rad_s[:2], fitted.frequencies_rad_s["after"][:2], rtol=0.005)
    assert_allclose(era.frequencies_rad_s[:2], truth["omega"][:2], rtol=0.005)
    assert fitted.disagreements == ()


def test_frequency_route_fits_the_fe_parameters_to_the_modes(truth, fitted):
    # the FE parameters fitted to the ERA modes alone (no time history): the accuracy targets against
    # the referee's truth, E and tip mass within 1 %, the Rayleigh pair within 20 %; and no disagreement
    mode_fit = fitted.mode_fit
    true_values = [1.05 * E_NOMINAL, TIP_MASS, truth["alpha"], truth["beta"]]
    assert_allclose(mode_fit.values[:2], true_values[:2], rtol=0.01)
    assert_allclose(mode_fit.values[2:], true_values[2:], rtol=0.2)
    assert_allclose(mode_fit.frequencies_rad_s, fitted.era.frequencies_rad_s, rtol=2e-3)
    assert np.all(np.isfinite(mode_fit.std)) and fitted.summary()["frequency_route"]["arm.tip_mass"] > 0


def test_frequencies_alone_cannot_separate_e_and_density(truth, fitted):
    # Euler-Bernoulli: scaling E and rho alike leaves every natural frequency of the bare beam unchanged
    # (omega ~ sqrt(EI / rho A)), so the modes must refuse to give either
    from flexctrl.identify import fit_modes

    r = fit_modes(truth["arm"], fitted.era, ("arm.youngs_modulus", "arm.density"))
    assert np.all(np.isnan(r.values))
    assert any("do not pin arm.density and arm.youngs_modulus" in w for w in r.warnings), r.warnings
    # three frequencies for three stiffness parameters: nothing left to check them by
    r = fit_modes(truth["arm"], fitted.era, ("arm.youngs_modulus", "arm.tip_mass", "arm.tip_inertia"))
    assert np.all(np.isnan(r.values)) and any("no redundancy" in w for w in r.warnings), r.warnings


def test_the_routes_disagreeing_is_reported(truth, fitted):
    # modes 2 % stiffer than the record's: E from the modes alone must come out ~4 % high (omega ~ sqrt(E)),
    # beyond the 1 % the two routes are allowed, and be reported
    from flexctrl.identify import compare_routes, fit_modes

    stiff = dataclasses.replace(fitted.era, frequencies_rad_s=1.02 * fitted.era.frequencies_rad_s)
    r = fit_modes(truth["arm"], stiff, fitted.keys, initial=dict(zip(fitted.keys, fitted.initial)))
    assert_allclose(r.values[0], 1.02**2 * fitted.mode_fit.values[0], rtol=2e-3)
    lines = compare_routes(fitted.keys, fitted.values, r)
    assert any(line.startswith("arm.youngs_modulus: the frequency route gives") for line in lines), lines
    assert compare_routes(fitted.keys, fitted.values, fitted.mode_fit) == []


def test_a_tip_inertia_a_hub_record_cannot_see_is_bounded_or_warned(truth):
    # the truth has no tip inertia; a 1 s record of the hub encoder cannot tell a small one from none: the fit
    # either says so or puts it at its bound 0 with a one-sided interval that holds the truth
    fit5 = FIT4[:2] + ("arm.tip_inertia",) + FIT4[2:]
    r = identify(truth["arm"], record(truth, 0, t_end=1.0), fit=fit5, bootstrap=0)
    lo, hi = r.parameters["arm.tip_inertia"]["ci95"]
    warned = any(w.startswith("not identifiable") and "arm.tip_inertia" in w for w in r.warnings)
    assert warned or ("arm.tip_inertia" in r.at_bound and lo == 0.0 < hi), r.warnings
    assert not any("ran to the edge" in w and "arm.tip_inertia" in w for w in r.warnings), r.warnings
    assert any(w.startswith("frequency route") and "arm.tip_inertia" in w for w in r.warnings), r.warnings
    if warned:
        assert "arm.tip_inertia" not in r.summary()["robust"]


def test_intervals_cover_the_truth(truth, fitted):
    # 20 noise draws on the same referee record (bench/bench_identify.py runs 100); each parameter's 95 %
    # interval must hold the truth in >= 16 of 20 (binomial: P(<= 15 | p = 0.95) = 1.6 %)
    start = dict(zip(fitted.keys, fitted.values))
    true_values = np.array([1.05 * E_NOMINAL, TIP_MASS, truth["alpha"], truth["beta"]])
    hits = np.zeros(4, int)
    for seed in range(1, 21):
        r = identify(truth["arm"], record(truth, seed), fit=FIT4, initial=start, staged=False,
                     frequency_route=False, bootstrap=0)
        hits += (r.ci95[:, 0] <= true_values) & (true_values <= r.ci95[:, 1])
    assert np.all(hits >= 16), dict(zip(FIT4, hits))


def test_bootstrap_confirms_the_jacobian_intervals_on_white_noise(fitted):
    # white encoder noise: the residual bootstrap (30 refits) and the Jacobian estimate the same standard errors;
    # a standard deviation from 30 draws scatters by 1/sqrt(2 * 29) = 13 %, so 35 % is 2.7 sigma
    assert_allclose(fitted.bootstrap_std, fitted.std, rtol=0.35)
    assert not any("interval" in w for w in fitted.warnings)
    assert fitted.parameters["arm.tip_mass"]["bootstrap_std"] == fitted.bootstrap_std[1]


def test_bootstrap_warns_when_the_residual_is_not_white(truth, fitted):
    # an encoder whose noise is filtered (AR(1), phi = 0.9, the same 1e-4 rad std): the Jacobian's intervals
    # assume white noise and are too narrow by up to sqrt((1 + phi) / (1 - phi)) = 4.4 (the variance of a mean
    # of AR(1) samples); the block bootstrap keeps the colour and must say so
    import scipy.signal

    phi = 0.9
    t = truth["t"]
    white = np.random.default_rng(11).standard_normal(t.size)
    noise = NOISE * scipy.signal.lfilter([np.sqrt(1 - phi**2)], [1, -phi], white)
    data = Measurements("", (t, truth["u"]), {"hub_angle": (t, truth["hub"] + OFFSET + noise)})
    r = identify(truth["arm"], data, fit=FIT4, initial=dict(zip(fitted.keys, fitted.values)), staged=False,
                 frequency_route=False)
    # the coloured residual is taken for structure ("fit not at the noise") and the intervals widened by the
    # batch-means errors; the bootstrap (which keeps the colour) must then find them no longer too narrow
    assert any(w.startswith("intervals widened to the model-error floor") for w in r.warnings), r.warnings
    assert not any(w.startswith("interval not confirmed") for w in r.warnings), r.warnings
    assert np.all(r.bootstrap_std < 1.5 * r.std), r.bootstrap_std / r.std


def test_a_fit_that_leaves_the_response_unexplained_is_warned(lab_csv):
    # the lab arm carries 0.05 kg at its tip; fitting the damping alone (the tip mass left at the file's 0)
    # cannot reach the noise, and its interval must not be offered as known
    from flexctrl.measurements import read_measurements

    arm = fc.load_arm(fc.bundled_model(), elements=8)
    r = identify(arm, read_measurements(lab_csv), fit=("damping.modal_ratio",), bootstrap=0, frequency_route=False)
    assert r.fit_rms["hub_angle"] > 3 * NOISE
    assert any(w.startswith("fit not at the noise: hub_angle") for w in r.warnings), r.warnings
    good = identify(arm, read_measurements(lab_csv), fit=("arm.tip_mass", "damping.modal_ratio"), bootstrap=0,
                    frequency_route=False)
    assert not any(w.startswith("fit not at the noise") for w in good.warnings), good.warnings
    assert good.summary()["robust"] and not r.summary()["robust"]


@pytest.mark.parametrize("t_end, scale, quiet_key", [
    (0.15, 1.0, "damping.rayleigh"),  # too short: under five cycles of the first mode, the decay is not seen
    (3.0, 1e-3, "arm."),              # too quiet: 0.2 mN m moves the hub ~1e-5 rad, below the encoder noise
])
def test_a_record_that_cannot_see_a_parameter_is_warned(truth, t_end, scale, quiet_key):
    # "too quiet": the referee's small-motion record scaled (its response is linear at 1e-5 rad, which the
    # linear-vs-nonlinear difference 8e-6 rad at 0.2 N m bounds)
    r = identify(truth["arm"], record(truth, 7, t_end, scale), fit=FIT4, bootstrap=0)
    assert r.warnings, r.parameters
    assert any("not identifiable" in w and quiet_key in w for w in r.warnings), r.warnings


def test_per_mode_modal_ratios_are_fitted():
    # a linear record (propagate: the exact modal flow, checked above) of an 8-element arm with modal damping
    arm = fc.load_arm(fc.bundled_model(), elements=8)
    true = dataclasses.replace(arm, tip_mass=0.05, damping=fc.Damping(modal_ratio=(0.004, 0.002)))
    t = 1e-3 * np.arange(2001)
    u = fc.sample_torque(fc.TorqueProfile("pulse", amplitude=0.1, duration=0.05), t, rule="interval")
    y = propagate(fc.assemble(true), t, u, ["hub_angle"])["hub_angle"]
    noisy = y + NOISE * np.random.default_rng(3).standard_normal(t.size)
    r = identify(arm, Measurements("", (t, u), {"hub_angle": (t, noisy)}),
                 fit=("arm.tip_mass", "damping.modal_ratio[1]", "damping.modal_ratio[2]"), frequency_route=False)
    assert_allclose(r.values, [0.05, 0.004, 0.002], rtol=0.2)
    assert_allclose(r.values[0], 0.05, rtol=0.01)
    assert r.arm.damping.modal_ratio == tuple(r.values[1:])


@pytest.mark.parametrize("fit, match", [
    (("arm.length",), "fit key 'arm.length'"),
    (("damping.modal_ratio[2]",), r"k = 1, 2, \.\.\. without gaps"),
    (("damping.modal_ratio", "damping.rayleigh_beta"), "not both"),
    ((), "at least one key"),
])
def test_bad_fit_keys_are_refused(truth, fit, match):
    with pytest.raises(RequestError, match=match):
        identify(truth["arm"], record(truth, 0, 0.5), fit=fit)


def test_era_needs_a_free_decay(truth):
    with pytest.raises(RequestError, match="expected at least 200 of free decay"):
        era_modes(record(truth, 0, 0.6))


@pytest.fixture(scope="module")
def lab_csv(tmp_path_factory):
    """A CSV a lab would write: an 8-element arm whose tip carries 0.05 kg the model file does not know (modal
    damping 0.4 %), its hub encoder at 1 kHz with noise (the linear record: propagate, checked above)."""
    arm = fc.load_arm(fc.bundled_model(), elements=8)
    true = dataclasses.replace(arm, tip_mass=0.05, damping=fc.Damping(modal_ratio=(0.004,)))
    t = 1e-3 * np.arange(2001)
    u = fc.sample_torque(fc.TorqueProfile("pulse", amplitude=0.1, duration=0.05), t, rule="interval")
    y = propagate(fc.assemble(true), t, u, ["hub_angle"])["hub_angle"]
    y = y + NOISE * np.random.default_rng(5).standard_normal(t.size)
    data = tmp_path_factory.mktemp("lab") / "record.csv"
    data.write_text("t,torque,hub_angle\n" + "".join(f"{a:.6f},{b:.12g},{c:.12g}\n" for a, b, c in zip(t, u, y)))
    return data


@pytest.fixture(scope="module")
def cli_run(lab_csv, tmp_path_factory):
    import json
    import io
    import contextlib

    from flexctrl.cli import main

    out = tmp_path_factory.mktemp("identify") / "out"
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(["identify", str(fc.bundled_model()), "--elements", "8", "--data", str(lab_csv),
                     "--fit", "arm.tip_mass", "damping.modal_ratio", "--json", "--out", str(out)])
    return code, json.loads(buffer.getvalue()), out


def test_cli_identify_reads_a_record_and_fits_it(cli_run, lab_csv, capsys, tmp_path, monkeypatch):
    import importlib

    from flexctrl.cli import main

    code, out, _ = cli_run
    assert code == 0
    # the issue's --json keys
    assert {"parameters", "frequencies_rad_s", "damping_ratios", "warnings", "fit_rms", "robust"} <= set(out)
    assert set(out["frequencies_rad_s"]) == set(out["damping_ratios"]) == {"before", "after", "measured"}
    assert set(out["parameters"]["arm.tip_mass"]) == {"value", "std", "ci95", "bootstrap_std", "at_bound"}
    assert_allclose(out["parameters"]["arm.tip_mass"]["value"], 0.05, rtol=0.01)  # the truth, within 1 %
    lo, hi = out["parameters"]["arm.tip_mass"]["ci95"]
    assert lo < out["parameters"]["arm.tip_mass"]["value"] < hi
    assert lo <= 0.05 <= hi
    bad = tmp_path / "bad.csv"
    bad.write_text("t,hub_angle\n0,0\n0.001,0\n")
    assert main(["identify", str(fc.bundled_model()), "--data", str(bad), "--out", str(tmp_path / "no")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "torque" in err and str(bad) in err
    assert not (tmp_path / "no").exists()
    assert main(["identify", str(fc.bundled_model()), "--data", str(lab_csv), "--bootstrap", "3"]) == 2
    assert capsys.readouterr().err.startswith("flexctrl: error: --bootstrap 3: expected 0 (none) or at least 10")
    # an --out that cannot be written is refused before the fit runs
    monkeypatch.setattr(importlib.import_module("flexctrl.identify"), "identify", None)  # would raise TypeError
    assert main(["identify", str(fc.bundled_model()), "--data", str(lab_csv), "--out", "/proc/x"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("flexctrl: error: --out /proc/x: cannot write there") and err.count("\n") == 1


def test_cli_identify_out_writes_a_model_that_loads_back_with_the_fitted_values(cli_run):
    code, out, folder = cli_run
    assert sorted(p.name for p in folder.iterdir()) == ["model.toml", "modes.csv", "residuals.png"]
    assert sorted(out["files"]) == sorted(str(folder / n) for n in ("model.toml", "modes.csv", "residuals.png"))
    text = (folder / "model.toml").read_text()
    updated = fc.load_arm(folder / "model.toml", elements=8)  # the normal loader
    original = fc.load_arm(fc.bundled_model(), elements=8)
    p = out["parameters"]
    assert updated.tip_mass == p["arm.tip_mass"]["value"]  # repr round-trips a float exactly
    assert updated.damping.modal_ratio == (p["damping.modal_ratio"]["value"],)
    assert updated.segments == original.segments and updated.controls.keys() == original.controls.keys()
    lo, hi = p["arm.tip_mass"]["ci95"]
    tip_line = next(line for line in text.splitlines() if line.startswith("tip_mass ="))
    assert f"{lo:.6g}" in tip_line and f"{hi:.6g}" in tip_line and "std" in tip_line
    # the modes table against modal analyses of the file given and the file written (independent of the fit)
    table = np.genfromtxt(folder / "modes.csv", delimiter=",", names=True)
    assert_allclose(table["before_rad_s"], fc.modal_analysis(fc.assemble(original), 3).flexible_omega[:3],
                    rtol=1e-10)
    assert_allclose(table["after_rad_s"], fc.modal_analysis(fc.assemble(updated), 3).flexible_omega[:3],
                    rtol=1e-10)
    assert_allclose(table["measured_rad_s"], out["frequencies_rad_s"]["measured"], rtol=1e-10)
    assert (folder / "residuals.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_robust_range_is_what_control_certify_parses(cli_run, monkeypatch):
    # parsing only: the command is stopped where the design would start (a certificate takes minutes)
    import importlib
    import shlex

    from flexctrl.cli import main

    certify_module = importlib.import_module("flexctrl.certify")  # flexctrl.certify is also the function
    workflows = importlib.import_module("flexctrl.workflows")

    code, out, folder = cli_run
    lo, hi = out["parameters"]["arm.tip_mass"]["ci95"]
    r_lo, r_hi = out["robust"]["arm.tip_mass"]
    assert r_lo <= lo and hi <= r_hi and r_hi - r_lo <= hi - lo + 2e-5 * hi  # outward, 6 digits
    seen = {}
    check = certify_module.check_ranges

    def spy(arm, ranges):
        seen.update(check(arm, ranges))
        return seen

    class Stop(Exception):
        pass

    def stop(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(certify_module, "check_ranges", spy)
    monkeypatch.setattr(workflows, "compare_move", stop)
    argv = ["control", str(folder / "model.toml"), "--design", "lqg", "--elements", "8", "--certify", *shlex.split(out["robust_option"])]
    assert main(argv) == 3  # the Stop: the ranges were accepted
    assert seen == {k: tuple(v) for k, v in out["robust"].items()} and "arm.tip_mass" in seen


def _result_for(arm, values, warnings=()):
    """An Identification holding given values (std 1 % of each), to test the model-file rewrite alone."""
    from types import MappingProxyType

    from flexctrl.identify import Identification, with_values

    keys = tuple(values)
    v = np.array([values[k] for k in keys])
    empty = MappingProxyType({k: np.zeros(0) for k in ("before", "after", "measured")})
    t = np.linspace(0, 1, 11)
    return Identification(channels=MappingProxyType({"hub_angle": (t, t, t)}),keys=keys, values=v, std=0.01 * v, ci95=np.stack([0.98 * v, 1.02 * v], 1), initial=v,
                          correlation=np.eye(v.size), offsets=MappingProxyType({}), fit_rms=MappingProxyType({"hub_angle": 0.0}),
                          warnings=tuple(warnings), arm=with_values(arm, values), frequencies_rad_s=empty,
                          damping_ratios=empty, era=None, disagreements=(), cost_evaluations=0, wall_time_s=0.0)


SEGMENTED = """[arm]
name = "stepped"  # two segments
length = 1.0
youngs_modulus = 7.0e10
density = 2700.0

[[segment]]
length = 0.4
second_moment = 2e-10
area = 2e-4
youngs_modulus = 1.4e11  # a steel root

[[segment]]
length = 0.6
second_moment = 1e-10
area = 1e-4

[mesh]
elements = 5

[scenario.s]
torque = { profile = "pulse", amplitude = 0.1, duration = 0.1 }
t_end = 1.0
dt = 1e-3
"""


def test_the_updated_model_of_a_stepped_arm_without_damping_loads_back(tmp_path):
    from flexctrl.identify import updated_model_text, with_values

    (tmp_path / "in.toml").write_text(SEGMENTED)
    arm = fc.load_arm(tmp_path / "in.toml")
    values = {"arm.youngs_modulus": 1.5e11, "arm.tip_mass": 0.2, "damping.rayleigh_alpha": 0.3,
              "damping.rayleigh_beta": 2e-5, "arm.hub_inertia": 1e-3}
    (tmp_path / "out.toml").write_text(updated_model_text(SEGMENTED, arm, _result_for(arm, values)))
    back = fc.load_arm(tmp_path / "out.toml")
    want = with_values(arm, values)  # every segment's E scaled alike, a new [damping] table
    assert_allclose([s.youngs_modulus for s in back.segments], [s.youngs_modulus for s in want.segments], rtol=1e-15)
    assert_allclose([s.youngs_modulus for s in back.segments], [1.5e11, 7.0e10 * 1.5 / 1.4], rtol=1e-15)  # the key is the first segment's E
    assert (back.tip_mass, back.hub_inertia, back.damping.rayleigh) == (0.2, 1e-3, (0.3, 2e-5))
    assert back.scenarios.keys() == arm.scenarios.keys() and back.name == "stepped"
    # a stepped arm's E is not one number: no --robust range for it (--robust sets every segment alike)
    from flexctrl.identify import robust_ranges

    assert set(robust_ranges(_result_for(arm, values))) == {"arm.tip_mass", "arm.hub_inertia"}


def test_a_model_file_the_rewrite_cannot_edit_is_refused():
    from flexctrl.identify import updated_model_text

    arm = fc.load_arm(fc.bundled_model(), elements=4)
    inline = 'arm = { name = "a", length = 1.5, youngs_modulus = 2e11, second_moment = 1e-10, density = 8000.0, ' \
             'area = 1e-4 }\n[mesh]\nelements = 4\n'
    with pytest.raises(RequestError, match="cannot write the updated model"):
        updated_model_text(inline, arm, _result_for(arm, {"arm.tip_mass": 0.1}))


def test_cli_identify_out_copies_the_torque_tables_the_model_names(lab_csv, tmp_path, write_model, capsys,
                                                                   monkeypatch):
    # the updated model.toml must load from --out, so the table its scenario reads travels with it (the fit
    # itself is replaced by a given result: the files are what is tested here)
    import importlib

    from flexctrl.cli import main

    module = importlib.import_module("flexctrl.identify")
    monkeypatch.setattr(module, "identify", lambda arm, data, fit, **kw: _result_for(arm, {"arm.tip_mass": 0.05}))

    (tmp_path / "push.csv").write_text("time,torque\n0,0.1\n0.05,0.1\n0.0501,0\n")
    model = write_model(replace={'torque = { profile = "bangbang", amplitude = 0.1, duration = 0.5 }':
                                 'torque = { profile = "table", file = "push.csv" }'})
    out = tmp_path / "out"
    assert main(["identify", str(model), "--elements", "8", "--data", str(lab_csv), "--fit", "arm.tip_mass",
                 "damping.modal_ratio", "--out", str(out)]) == 0
    assert (out / "push.csv").read_bytes() == (tmp_path / "push.csv").read_bytes()
    back = fc.load_arm(out / "model.toml", elements=8)
    assert back.tip_mass == 0.05
    assert "wrote" in capsys.readouterr().out


# -- the model's own values from the tool's own records (new-user review) ----------------------------------------
# The bundled file (4 elements, E 2e11, no tip mass, undamped) simulated at its own values: a fit must give those
# values back.  Two of the three default keys are 0 there, which a search in the logarithm cannot reach.

DEFAULT_FIT = ("arm.youngs_modulus", "arm.tip_mass", "damping.modal_ratio")
OWN_OUTPUTS = ["hub_angle", "tip_position", "root_moment"]


@pytest.fixture(scope="module")
def own():
    arm = fc.load_arm(fc.bundled_model())
    fe = fc.assemble(arm)
    torque = arm.scenarios["paper"].torque
    exact = fc.simulate(fe, torque, 2.0, 1e-4, scheme="exact", outputs=OWN_OUTPUTS)
    newmark = fc.simulate(fe, torque, 2.0, 1e-4, outputs=OWN_OUTPUTS)  # what `flexctrl simulate` writes
    return dict(arm=arm, exact=exact, newmark=newmark,
                omega=fc.modal_analysis(fe, 3).flexible_omega[:3])


def own_record(run, step=10, noise=0.0, seed=0):
    """``run`` sampled every ``step`` samples (1 ms), each channel with white noise of ``noise`` x its peak."""
    rng = np.random.default_rng(seed)
    t = run.t[::step]
    channels = {n: (t, run.y[n][::step] + noise * np.abs(run.y[n]).max() * rng.standard_normal(t.size))
                for n in OWN_OUTPUTS}
    return Measurements("", (t, run.u[::step]), channels)


def test_a_zero_tip_mass_and_damping_are_fitted_back_to_zero_exactly(own):
    # scheme="exact" is the fit's own model (propagate agrees with it to 1e-9 of the peak, above), so the noise-free
    # record must give the file's values back to round-off: the old log search stopped at 1/100 of its seeds
    # (0.0006 kg, 1e-4) and moved E by 0.19 % to make up for them
    r = identify(own["arm"], own_record(own["exact"]), fit=DEFAULT_FIT, bootstrap=0, frequency_route=False)
    value = dict(zip(r.keys, r.values))
    assert_allclose(value["arm.youngs_modulus"], E_NOMINAL, rtol=1e-8)
    assert_allclose([value["arm.tip_mass"], value["damping.modal_ratio"]], [0.0, 0.0], atol=1e-8)
    assert not any("edge of its search range" in w for w in r.warnings), r.warnings
    # the residual here is round-off (1e-11 of the peak), so is the interval: it must hold E up to the forward
    # model's own accuracy, 1e-9 (propagate against simulate, above)
    lo, hi = r.parameters["arm.youngs_modulus"]["ci95"]
    assert lo * (1 - 1e-9) <= E_NOMINAL <= hi * (1 + 1e-9), (lo, hi)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_zero_tip_mass_and_damping_are_within_the_noise_of_zero(own, seed):
    # the same record with 1e-3 of each channel's peak as white noise: each zero must lie in its 95 % interval,
    # the value within 3 of its standard errors of 0, or exactly at the bound 0 with a one-sided interval
    # [0, 1.645 std] and the bound named; the true E in its interval
    r = identify(own["arm"], own_record(own["exact"], noise=1e-3, seed=seed), fit=DEFAULT_FIT, bootstrap=0,
                 frequency_route=False)
    for key in ("arm.tip_mass", "damping.modal_ratio"):
        p = r.parameters[key]
        assert p["ci95"][0] == 0.0 <= p["value"] <= 3 * p["std"], (key, p)
        if p["at_bound"]:
            assert p["value"] == 0.0 and key in r.at_bound
            assert_allclose(p["ci95"][1], 1.6448536 * p["std"], rtol=1e-6)  # one-sided normal 95 %
            assert any(w.startswith(f"at its bound: {key} = 0") for w in r.warnings), r.warnings
    assert not any("edge of its search range" in w for w in r.warnings), r.warnings
    lo, hi = r.parameters["arm.youngs_modulus"]["ci95"]
    assert lo <= E_NOMINAL <= hi, (lo, hi)


def test_the_interval_of_e_holds_the_truth_on_flexctrl_simulates_newmark_record(own):
    # `flexctrl simulate` integrates by Newmark at 1e-4 s: 5.4 % of the hub angle's peak from the exact flow
    # (measured; O(dt^2): 0.73 % at 2e-5 s, 0.18 % at 1e-5 s, the high modes' period error over 2 s), a
    # structure the fit's exact model cannot explain.  The white-noise interval of E, +-0.02 %, excluded 2e11
    # (2.0098e11 [2.00905, 2.01054]e11 before); the reported one must hold it, and say it was widened.  Its
    # torque column is the scheme's node samples, read as straight lines (torque_hold="linear")
    r = identify(own["arm"], own_record(own["newmark"]), fit=DEFAULT_FIT, bootstrap=0, frequency_route=False,
                 torque_hold="linear")
    lo, hi = r.parameters["arm.youngs_modulus"]["ci95"]
    assert lo <= E_NOMINAL <= hi, (lo, hi)
    assert r.parameters["arm.tip_mass"]["ci95"][0] == 0.0  # the true 0 in its interval
    assert any(w.startswith("intervals widened to the model-error floor") for w in r.warnings), r.warnings


def test_era_on_a_1e4_s_record_gives_the_fe_models_frequencies(own):
    # 1e-4 s sampling: the old default (decimate 2, 600 rows = 0.12 s, a fraction of the 0.18 s first period)
    # gave 10.65 / 58.3 / 112 rad/s for 34.3 / 111.6 / 235.7; the FE model's own (modal_analysis), within 0.1 %
    # (a fifth of the routes' 0.5 %, issue 21; measured 2e-4 at most), on the exact record and on the Newmark one
    # (its period error at 236 rad/s and 1e-4 s is (w dt)^2 / 12 = 5e-5)
    for run in (own["exact"], own["newmark"]):
        est = era_modes(own_record(run, step=1))
        assert_allclose(est.frequencies_rad_s, own["omega"], rtol=1e-3)
    with pytest.raises(RequestError, match=r"under a period of the slowest mode.*expected decimate >= \d+"):
        era_modes(own_record(own["exact"], step=1), decimate=2)


def test_propagate_with_a_linear_torque_matches_a_fine_held_one():
    # independent formulation: simulate(scheme="exact") on a 100x finer grid, the torque held at the interval
    # means of the straight lines between the 1 ms samples (midpoints): O(h^2) = 1e-10 relative from the hold
    # there; the 1 ms held torque is off by O(h) (measured 1e-2 of the peak), the straight lines must be exact
    arm = dataclasses.replace(fc.load_arm(fc.bundled_model()), damping=fc.Damping(modal_ratio=(0.01,)))
    fe = fc.assemble(arm)
    t = 1e-3 * np.arange(501)
    u = 0.1 * np.sin(20 * t) + 0.05 * (t > 0.2)
    ours = propagate(fe, t, u, ["hub_angle", "tip_position"], hold="linear")
    fine = 1e-5 * np.arange(50001)
    u_fine = np.interp(fine + 0.5e-5, t, u)
    ref = fc.simulate(fe, u_fine, fine[-1], 1e-5, scheme="exact", outputs=["hub_angle", "tip_position"])
    for name in ours:
        assert_allclose(ours[name], ref.y[name][::100], rtol=0, atol=1e-6 * np.abs(ref.y[name]).max())
    with pytest.raises(RequestError, match="torque_hold = 'foh'"):
        propagate(fe, t, u, ["hub_angle"], hold="foh")


def test_cli_identify_takes_the_torque_hold(own, tmp_path, capsys):
    import json

    from flexctrl.cli import main

    # the reviewer's record: `flexctrl simulate`'s CSV (Newmark, 1e-4 s) every 10th row, its three sensor columns
    run = own["newmark"]
    columns = [run.t, run.u] + [run.y[n] for n in OWN_OUTPUTS] + [run.rigid_angle]
    rows = "".join(",".join(f"{v:.12g}" for v in row) + "\n" for row in zip(*(c[::10] for c in columns)))
    (tmp_path / "r.csv").write_text("t,torque," + ",".join(OWN_OUTPUTS) + ",rigid_angle\n" + rows)
    # the default, auto: flexctrl simulate's own rigid_angle column says the torque is node samples
    assert main(["identify", str(fc.bundled_model()), "--data", str(tmp_path / "r.csv"), "--bootstrap", "0",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["torque_hold"] == "linear"
    lo, hi = out["parameters"]["arm.youngs_modulus"]["ci95"]
    assert lo <= E_NOMINAL <= hi and out["parameters"]["arm.tip_mass"]["ci95"][0] == 0.0
    assert main(["identify", str(fc.bundled_model()), "--data", str(tmp_path / "r.csv"), "--torque-hold", "x"]) == 2


def test_a_record_rounded_to_12_digits_fits_like_its_floats(own):
    # a well-posed fit moves by ~1e-12 when the record does (the CSV flexctrl writes keeps 12 digits).  Read held,
    # the Newmark record has two basins; from the seeds alone the floats stopped at ratio 0.018 and the 12-digit
    # copy at 7.9e-4 (measured): the fit also from the file's zeros must land both in the same, lower one
    floats = own_record(own["newmark"])
    rounded = Measurements("", tuple(np.array([float(f"{v:.12g}") for v in a]) for a in floats.torque),
                           {n: tuple(np.array([float(f"{v:.12g}") for v in a]) for a in pair)
                            for n, pair in floats.channels.items()})
    a, b = (identify(own["arm"], d, fit=DEFAULT_FIT, bootstrap=0, frequency_route=False, torque_hold="zoh")
            for d in (floats, rounded))
    assert_allclose(a.values, b.values, rtol=1e-3, atol=1e-6)
