"""Every example runs as a script, writes its figure, and prints one physical number that theory predicts."""

import re
import runpy
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
import reference

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("[0-9][0-9]_*.py"))
FIGURES = {
    "01_modes": ["mode_shapes.png"],
    "02_simulate": ["fig5_rigid_motion.png", "fig6_tip_displacement.png", "fig7_hub_rotation.png"],
    "03_plant": ["bode_tip_position.png"],
    "04_lqr": ["lqr.png"],
    "05_lqg": ["lqg.png"],
    "06_planning": ["plan.png"],
    "07_payload_robustness": ["robustness.png"],
    "08_large_motion": ["large_motion.png"],
}
L, EI, RHOA, I_O = 1.5, 20.0, 0.8, 0.9  # the paper's arm (I_O = rho A L^3 / 3)
NUMBER = r"([-+]?\d+\.?\d*(?:e[-+]?\d+)?)"


def bangbang_residual_rms(torque, duration):
    """RMS tip vibration left by a bang-bang (+torque, then -torque, over ``duration``) on the undamped 4-element arm.

    Each mode is an undamped oscillator: the three torque steps leave it ringing with amplitude
    (b c torque / omega^2) |1 - 2 e^{j omega T/2} + e^{j omega T}| = (b c torque / omega^2) 4 sin^2(omega T / 4);
    incommensurate modes add in power, a sinusoid's RMS is its amplitude / sqrt 2.
    """
    fe = fc.assemble(fc.load_arm(fc.bundled_model()))
    modes = fc.modal_analysis(fe, method="dense")
    w, shapes = modes.omega[1:], modes.shapes[:, 1:]
    gain = (shapes.T @ fe.B) * (fe.output_matrix(["tip_position"])[0] @ shapes)
    amplitude = np.abs(gain) * torque / w**2 * 4 * np.sin(w * duration / 4) ** 2
    return np.sqrt(np.sum(amplitude**2) / 2)


def check_01(out):
    # first FE frequency of the 5-element mesh against the hinged-free boundary-value problem (h^4: ~3e-6)
    fe_1 = float(re.search(rf"mode 1: FE\s+{NUMBER} rad/s", out).group(1))
    assert_allclose(fe_1, reference.frequencies_bvp(L, EI, RHOA, n=1)[0], rtol=1e-5)


def check_02(out):
    # undamped average acceleration: after the torque, energy equals the discrete work exactly (to round-off)
    energy, work = (float(x) for x in re.search(rf"energy after the torque: {NUMBER} J = work {NUMBER} J", out).groups())
    assert_allclose(energy, work, rtol=1e-8)
    # and the rigid move: theta = torque (T/2)^2 / I_O = 0.1 * 0.0625 / 0.9 rad, the tip about L theta
    final = float(re.search(rf"final {NUMBER} m", out).group(1))
    assert abs(final - L * 0.1 * 0.25**2 / I_O) < 3e-3  # the tip keeps vibrating about it (~2 mm)


def check_03(out):
    # collocated torque -> hub angle: zeros on the imaginary axis, below the first pole (interlacing);
    # torque -> tip: real zero pairs +-z (non-minimum phase)
    def zeros(output):
        inside = out.split(f"torque -> {output}:")[1].split("[")[1].split("]")[0]
        pairs = re.findall(r"([-+]?\d+\.\d*)\s*([-+]\s*\d+\.\d*)j", inside)
        return [complex(float(re_), float(im.replace(" ", ""))) for re_, im in pairs]

    hub, tip = zeros("hub_angle"), zeros("tip_position")
    assert len(hub) == 4 and all(abs(z.real) < 1e-3 for z in hub)
    assert 0 < min(abs(z.imag) for z in hub) < reference.frequencies_bvp(L, EI, RHOA, n=1)[0]
    assert len(tip) == 4 and all(abs(z.imag) < 1e-3 for z in tip)
    assert_allclose(sorted(z.real for z in tip)[:2], [-z.real for z in sorted(tip, key=lambda z: -z.real)[:2]])


def check_04(out):
    # the rigid bang-bang of 1 N m to 0.5 rad (T = 2 sqrt(0.5 I_O / 1) = 1.342 s) leaves the vibration of the
    # modal closed form; measured over the run's last quarter (finite window and 3-digit print: 3 %)
    open_loop = float(re.search(rf"open loop {NUMBER} m", out).group(1))
    assert_allclose(open_loop, bangbang_residual_rms(1.0, 2 * np.sqrt(0.5 * I_O)), rtol=3e-2)


def check_05(out):
    # the LQG's reference input drives the hub to the 0.5 rad target (encoder noise 1e-4 rad)
    assert_allclose(float(re.search(rf"final hub angle {NUMBER} rad", out).group(1)), 0.5, atol=1e-3)


def check_06(out):
    # the 2.5 s bang-bang baseline (torque 4 theta I_O / T^2) against the modal closed form; the plan ~0
    bang = float(re.search(rf"bangbang: residual tip vibration {NUMBER} m", out).group(1))
    assert_allclose(bang, bangbang_residual_rms(4 * 0.5 * I_O / 2.5**2, 2.5), rtol=3e-2)
    assert float(re.search(rf"plan: residual tip vibration {NUMBER} m", out).group(1)) < 1e-3 * bang


def check_07(out):
    # the robust plan's worst case over the payloads is smaller than the nominal plan's (what it is for)
    nominal, robust = (float(x) for x in re.search(rf"nominal plan {NUMBER} m, robust plan {NUMBER} m", out).groups())
    assert robust < nominal


def check_08(out):
    # φ is cyclic: the angular momentum about the hub is the torque's impulse, 5 N m × 1 s, to round-off
    momentum, impulse = (float(x) for x in re.search(rf"at the end: {NUMBER} N m s, torque impulse {NUMBER}", out).groups())
    assert_allclose([momentum, impulse], 5.0, rtol=0, atol=2e-9)
    # undamped and free after 1 s: T + V is the torque's work (conservation; the trapezoidal scheme's O(h²)
    # error at h = 2e-4, measured 1.4e-5; a wrong inertia or stiffness term breaks it at O(1))
    drift = float(re.search(rf"largest relative difference {NUMBER}", out).group(1))
    assert drift < 1e-4
    # Wright, Smith, Thresher & Wang (1982, J. Appl. Mech. 49), Table 1: the uniform cantilever's first
    # flapwise frequency 3.5160 at rest and 4.1373 at Ω = 2 (units sqrt(EI/ρAL⁴)); in-plane ω² = ω_flap² − Ω²
    rest, spinning = (float(x) for x in re.search(rf"hub clamped: {NUMBER} at rest, {NUMBER} spinning", out).groups())
    assert_allclose([rest, spinning], [3.5160, np.sqrt(4.1373**2 - 2**2)], rtol=5e-5)
    # 5 N m is far outside the linear model's range: the issue measured the linear tip deflection 117 % of
    # its peak off a geometrically exact multibody code's (this referee is 2.3 % off that code)
    off = float(re.search(rf"linearity: linear model NOT valid .*tip deflection off by {NUMBER} %", out).group(1))
    assert 105 < off < 130


CHECKS = {p.stem: globals()[f"check_{p.stem[:2]}"] for p in EXAMPLES}


def test_every_example_is_listed():
    assert [p.stem for p in EXAMPLES] == sorted(FIGURES)


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_runs_writes_its_figure_and_prints_the_physics(path, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    runpy.run_path(str(path), run_name="__main__")
    for name in FIGURES[path.stem]:
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    out = capsys.readouterr().out
    assert "wrote" in out
    CHECKS[path.stem](out)
