"""Robust LQG from the hub encoder for the paper's arm: the search, the candidates' certificates, the times.

Run: ``PYTHONPATH=. python bench/bench_robust.py [--quick] [--gpk] [--monte-carlo [N]]``.

Default: the paper's arm.  The box of issue 19: tip mass 0–1.2 kg,
Young's modulus 1.8e11–2.2e11 Pa, declared modal damping 1e-3, the full 32-element arm, a 13 × 5 grid.
For each candidate: stable fraction on the grid, worst arm and its undamped ζ*, the outward search's
``holds_to``, the largest residual vibration over the per-arm redesign, the smallest factor below the
rigid bang-bang, the smallest gain and phase margins over the grid arms, peak torque, and ζ* on the
undamped nominal 32- and 128-element arms.

``--gpk``: the Gu–Petkov–Konstantinov arm (``models/gu_petkov_konstantinov.toml``) instead: the
``robust_lqg`` search its robust spec came from, its ``[control.lqg]`` and ``[control.lqg_robust]`` and a python-control H∞ (mixsyn) peer on the same
certificate over the robust box of ``[control.lqg_robust]`` (payload 0.15–0.35 kg, E ±10 %).

``--schedule``: the gain schedule on the same 13 × 5 certificate as the fixed designs
(:func:`flexctrl.robust.certify_schedule`: at each arm the design the schedule runs at its payload), for the
paper model's ``[control.lqg]`` on its own 18-point schedule, the wave-2 quiet knobs and ``[control.lqg_robust]``
on the notes' 5-point payload grid and on the
certificate's own 13 payloads, the quiet knobs with other observer speeds and roll-offs, the 1e-2 schedule
half-way between its points (both neighbours, 5 moduli), and the payload grab (:func:`flexctrl.robust.payload_step`).

``--monte-carlo [N] [--spec NAME]``: only the Monte Carlo check, N (default 1000) uniform arms over the paper
arm's box, the full-order verdict of the paper model's ``[control.NAME]`` (default ``lqg_robust``; a scheduled
spec runs each arm's payload's design) on 32 elements with 0.1 % damping (seed 0).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

# one BLAS thread (set before numpy loads; _benchutil's pinning needs threadpoolctl, optional here)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import flexctrl as fc  # noqa: E402
from flexctrl.certify import certify, judged_arm  # noqa: E402
from flexctrl.robust import robust_lqg, scheduled_controller  # noqa: E402
from flexctrl.stability import closed_loop_verdict  # noqa: E402
from flexctrl.sweep import monte_carlo_samples, parse_vary, perturb  # noqa: E402

BOX = {"arm.tip_mass": (0.0, 1.2), "arm.youngs_modulus": (1.8e11, 2.2e11)}
ZETA = 1e-3
SCHEDULE = (0.0, 0.1, 0.3, 0.6, 1.2)
#: The wave-2 bundled [control.lqg] of the paper model (before it was scheduled): the quiet knobs these
#: measurements start from.
WAVE2_LQG = {"process_noise": 1e-3, "schedule": None}


def candidates(spec, search):
    R = dataclasses.replace
    return {
        "bundled (quiet Kalman 1e-3, roll-off 100/2)": (spec, 0.0),
        "bundled knobs, designed at 0.2 kg": (spec, 0.2),
        "bundled knobs, designed at 0.6 kg": (spec, 0.6),
        "LTR direction: Kalman 10, roll-off 50/2": (R(spec, process_noise=10.0,
                                                     roll_off={"frequency": 50.0, "order": 2}), 0.0),
        "Kalman 1.0, roll-off 60/2": (R(spec, process_noise=1.0, roll_off={"frequency": 60.0, "order": 2}), 0.0),
        "Kalman 0.3, roll-off 50/3, modal_energy 30": (R(spec, process_noise=0.3,
                                                        roll_off={"frequency": 50.0, "order": 3},
                                                        weights={"tip_position": 100.0, "modal_energy": 30.0,
                                                                 "torque": 1.0}), 0.0),
        f"robust_lqg default search's best {search.best.options(spec)}": (search.best.spec,
                                                                         search.best.design_payload),
    }


def hinf_controller(arm, spec, w1=0.3):
    """python-control mixed-sensitivity H-infinity (mixsyn, slycot) from the hub encoder, for comparison.

    Continuous design on rigid + 6 modes of ``arm`` (its own tip mass) on ``spec.verify_elements`` elements
    with every pole shifted left by 0.05 1/s (mixsyn needs no poles on the axis; the rigid double integrator
    has two), W1 = (s/2 + w1)/(s + 1e-3 w1) on S, a 2nd-order rise above 10 rad/s on KS,
    (s/20 + 1)/(s/2000 + 1)/2 on T; Tustin at the sample time; u = K (target - hub_angle).  Weights by
    hand: on the paper's arm w1 = 0.3 (27 sets tried, the only one stable on 0, 0.6 and 1.2 kg); on the
    Gu–Petkov–Konstantinov arm w1 = 1 (16 sets tried, w1 0.3–3, KS corner 5/10/30, T corner 20/60: the
    fastest stable on the 6 arms 0.15/0.25/0.35 kg x E +-10 % of its box; w1 >= 1.5 with the KS corner at 10
    and every set with it at 30 are unstable there, the KS corner at 5 is stable and slower).
    """
    import control as ct
    import numpy as np

    P = fc.plant(fc.assemble(dataclasses.replace(arm, elements=spec.verify_elements)), 6, ["hub_angle"])
    Pg = ct.ss(np.asarray(P.A) - 0.05 * np.eye(P.nstates), P.B, P.C, P.D)
    s = ct.tf("s")
    W1 = ct.ss((s / 2.0 + w1) / (s + w1 * 1e-3))
    W2 = ct.ss(ct.tf([1 / 10.0**2, 1.4 / 10.0, 1], [1 / 1000.0**2, 1.4 / 1000.0, 1]))
    W3 = ct.ss(ct.tf([1 / 20.0, 1], [1 / 2000.0, 1]) * 0.5)
    K, _, info = ct.mixsyn(Pg, W1, W2, W3)
    Kd = ct.c2d(K, spec.sample_time, method="tustin")
    Ak, Bk, Ck, Dk = (np.asarray(m) for m in (Kd.A, Kd.B, Kd.C, Kd.D))
    return ct.ss(Ak, np.hstack([-Bk, Bk]), Ck, np.hstack([-Dk, Dk]), spec.sample_time,
                 inputs=["hub_angle", "target"], outputs=["torque"], name="hinf"), float(info[0])


def monte_carlo(arm, spec, box, n, *, seed=0, damping=ZETA):
    """The full-order verdict of one design (or a spec's schedule) on ``n`` arms drawn uniformly from ``box``.

    Drawn as ``flexctrl sweep --samples n --seed seed --vary KEY=uniform:LO:HI`` draws them
    (:func:`flexctrl.sweep.monte_carlo_samples`); each arm on ``spec.verify_elements`` elements with modal
    damping ``damping`` on every mode (:func:`flexctrl.certify.judged_arm`), judged by
    :func:`flexctrl.closed_loop_verdict` of the design made once on the nominal arm, or with a
    ``schedule`` in the spec, of the schedule's design at the arm's payload.

    Returns
    -------
    samples : list of dict
    verdicts : list of Verdict
    design : Design
        The nominal arm's.
    wall_time_s : float
        Verdicts only (the designs excluded).
    """
    from flexctrl.robust import Schedule, scheduled_controller

    nominal = dataclasses.replace(arm, elements=spec.verify_elements)
    fe = fc.assemble(nominal)
    design = fc.design_controller(fe, spec, fc.modal_analysis(fe, method="dense"))
    schedule = (scheduled_controller(arm, spec) if spec.schedule is not None
                else Schedule((nominal.tip_mass,), (design,)))
    varies = [parse_vary(f"{k}=uniform:{lo!r}:{hi!r}") for k, (lo, hi) in box.items()]
    samples = monte_carlo_samples(varies, n, seed)
    t = time.perf_counter()
    verdicts = [closed_loop_verdict(fc.assemble(judged_arm(nominal, values, damping)),
                                    schedule.design_at(values.get("arm.tip_mass", nominal.tip_mass)).controller,
                                    delay=spec.delay) for values in samples]
    return samples, verdicts, design, time.perf_counter() - t


def main_monte_carlo(n: int, name: str = "lqg_robust") -> None:
    arm = fc.load_arm(fc.bundled_model())
    spec = arm.controls[name]
    samples, verdicts, _, elapsed = monte_carlo(arm, spec, BOX, n)
    stable = sum(v.stability == "stable" for v in verdicts)
    worst = max(range(n), key=lambda i: verdicts[i].max_abs_z)
    print(f"Monte Carlo, [control.{name}] of the paper arm, {spec.verify_elements} elements, zeta {ZETA}: "
          f"{stable} of {n} stable ({n - stable} not) in {elapsed:.1f} s ({1e3 * elapsed / n:.1f} ms per arm); "
          f"worst |z| {verdicts[worst].max_abs_z:.9f} at {samples[worst]}")


GPK_W1 = 1.0

#: The GPK search (its design payload the arm's nominal 0.25 kg: robust_lqg's default is 0 kg).  The 36-candidate
#: search with DEFAULT_OPTIONS' process noise 0.3-3 and roll-off 50-60 rad/s is unstable on every training arm here.
GPK_OPTIONS = {
    "process_noise": (1e-4, 1e-3),
    "roll_off": ({"frequency": 200.0, "order": 2}, {"frequency": 300.0, "order": 2}),
    "weights": tuple({"tip_position": tp, "modal_energy": 10.0, "torque": tq}
                     for tp in (30.0, 100.0, 300.0) for tq in (1.0, 10.0, 100.0)),
    "design_payload": (0.25,),
}


def gpk_search(arm, spec, box, zeta) -> None:
    """robust_lqg on the GPK arm: the candidates ranked (all stable ones with their margins)."""
    search = robust_lqg(arm, spec, box, damping=zeta, options=GPK_OPTIONS)
    ranked = sorted(search.candidates, key=lambda c: c.score)
    print(f"robust_lqg, {len(ranked)} candidates x {len(search.training)} training arms: {search.wall_time_s:.1f} s; "
          f"{sum(c.n_stable == c.n_arms for c in ranked)} stable on all")
    for c in ranked[:8]:
        w = c.spec.weights
        print(f"  process noise {c.spec.process_noise:g}, roll-off {c.spec.roll_off['frequency']:g} rad/s, weights tip "
              f"{w['tip_position']:g} torque {w['torque']:g}: {c.n_stable}/{c.n_arms} stable, GM min "
              f"{c.gain_margin_min:.2f}, PM min {c.phase_margin_min:.1f} deg, worst |z| {c.worst_abs_z:.9f}")


def main_gpk(quick: bool = False) -> None:
    """The Gu–Petkov–Konstantinov arm: its two LQGs and the H-infinity peer, one certificate each."""
    import importlib.util

    arm = fc.load_arm(fc.bundled_model("gu_petkov_konstantinov"))
    robust = arm.controls["lqg_robust"]
    box, zeta = dict(robust.robust), robust.verify_damping
    grid = (5, 3) if quick else (13, 5)
    gpk_search(arm, arm.controls["lqg"], box, zeta)
    contenders = {name: (arm.controls[name], None) for name in ("lqg", "lqg_robust")}
    if importlib.util.find_spec("slycot") is None:
        print("H-infinity: skipped (python-control's mixsyn needs slycot: pip install slycot)")
    else:
        t = time.perf_counter()
        K, gamma = hinf_controller(arm, robust, w1=GPK_W1)
        print(f"H-infinity mixsyn: gamma {gamma:.3f}, {K.nstates} states, synthesis {time.perf_counter() - t:.1f} s")
        contenders["hinf mixsyn"] = (K, robust)
    rows = []
    for name, (what, spec) in contenders.items():
        t = time.perf_counter()
        cert = certify(arm, what, box, grid=grid, damping=zeta, spec=spec)
        elapsed = time.perf_counter() - t
        K = what if spec is not None else fc.design_controller(fc.verification_model(arm, what), what).controller
        z32, z128 = (fc.damping_margin(fc.assemble(dataclasses.replace(arm, elements=n)), K) for n in (32, 128))
        here = {"arm.tip_mass": arm.tip_mass, "arm.youngs_modulus": arm.segments[0].youngs_modulus}
        nominal = min(cert.arms, key=lambda a: sum(abs(a.values[k] / here[k] - 1) for k in a.values))
        row = {"candidate": name, "certificate_s": elapsed, "zeta_32": z32, "zeta_128": z128,
               "nominal_residual_m": nominal.residual_tip_rms_m,
               "residual_max_m": max(a.residual_tip_rms_m for a in cert.arms), **cert.summary()}
        rows.append(row)
        print(f"\n{name}: certificate {elapsed:.1f} s\n  stable {cert.stable_fraction:.3f} of {cert.n_arms}; "
              f"worst {dict(cert.worst.values)} |z| {cert.worst.max_abs_z:.9f} ({cert.worst.stability}), "
              f"undamped zeta* {cert.worst_damping_margin:.2e}\n  holds_to {dict(cert.holds_to)}\n"
              f"  vibration/redesign max {cert.vibration_vs_redesign_max:.3g}, bang-bang/vibration min "
              f"{cert.bangbang_vs_vibration_min:.3g}, residual max {row['residual_max_m']:.3g} m, nominal "
              f"{row['nominal_residual_m']:.3g} m at {dict(nominal.values)}\n  GM min {cert.gain_margin_min:.3g}, "
              f"PM min {cert.phase_margin_min:.3g} deg, peak torque {cert.peak_torque_max:.3g} N m\n"
              f"  nominal undamped zeta*: {z32:.2e} (32 el), {z128:.2e} (128 el)", flush=True)
    out = Path("bench_robust_gpk.json")
    out.write_text(json.dumps(rows, indent=1, default=str))
    print(f"\nwrote {out}")


def schedule_cells(arm, spec, payloads, grid):
    """Gain scheduling: each grid design certified on its own cell (between the switch points) x the modulus range."""
    s = scheduled_controller(arm, spec, payloads)
    edges = (payloads[0], *s.switch_points, payloads[-1])
    out = []
    for k, design in enumerate(s.designs):
        box = {"arm.tip_mass": (edges[k], edges[k + 1]), "arm.youngs_modulus": BOX["arm.youngs_modulus"]}
        cert = certify(arm, design, box, grid=grid, damping=ZETA, reach=0.25)
        out.append((s.payloads[k], cert))
    return out


def zeta_star(arm, spec, design, elements):
    fe = fc.assemble(dataclasses.replace(arm, elements=elements))
    return fc.damping_margin(fe, design.controller, delay=spec.delay)


def main(quick: bool = False) -> None:
    print(f"cpu count {os.cpu_count()}, load avg {' '.join(f'{x:.2f}' for x in os.getloadavg())}, "
          f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")
    arm = fc.load_arm(fc.bundled_model())
    spec = dataclasses.replace(arm.controls["lqg"], **WAVE2_LQG)
    nominal = dataclasses.replace(arm, elements=spec.verify_elements)
    t = time.perf_counter()
    search = robust_lqg(arm, spec, BOX, damping=ZETA)
    print(f"\nrobust_lqg default search: {len(search.candidates)} candidates x {len(search.training)} training arms "
          f"in {time.perf_counter() - t:.1f} s; best {search.best.options(spec)} worst |z| {search.best.worst_abs_z:.6f}")
    grid = (5, 3) if quick else (13, 5)
    rows = []
    for name, (cand, payload) in candidates(spec, search).items():
        fe = fc.assemble(perturb(nominal, None, {"arm.tip_mass": payload})[0])
        design = fc.design_controller(fe, cand, fc.modal_analysis(fe, method="dense"))
        t = time.perf_counter()
        cert = certify(arm, design, BOX, grid=grid, damping=ZETA)
        elapsed = time.perf_counter() - t
        z32 = zeta_star(arm, cand, design, 32)
        z128 = zeta_star(arm, cand, design, 128)
        s = cert.summary()
        rows.append({"candidate": name, "certificate_s": elapsed, "zeta_32": z32, "zeta_128": z128, **s})
        print(f"\n{name}: certificate {elapsed:.1f} s\n  stable {cert.stable_fraction:.3f} of {cert.n_arms}; "
              f"worst {dict(cert.worst.values)} |z| {cert.worst.max_abs_z:.6f} ({cert.worst.stability}), "
              f"undamped zeta* {cert.worst_damping_margin:.2e}\n  holds_to {dict(cert.holds_to)}\n"
              f"  vibration/redesign max {cert.vibration_vs_redesign_max:.3g}, bang-bang/vibration min "
              f"{cert.bangbang_vs_vibration_min:.3g}, GM min {cert.gain_margin_min:.3g}, PM min "
              f"{cert.phase_margin_min:.3g} deg, peak torque {cert.peak_torque_max:.3g} N m\n"
              f"  nominal undamped zeta*: {z32:.2e} (32 el), {z128:.2e} (128 el)", flush=True)
    import importlib.util

    if importlib.util.find_spec("slycot") is None:
        print("\nH-infinity: skipped (python-control's mixsyn needs slycot: pip install slycot)")
    else:
        K, gamma = hinf_controller(arm, spec)
        t = time.perf_counter()
        cert = certify(arm, K, BOX, grid=grid, damping=ZETA, spec=spec)
        z32, z128 = (fc.damping_margin(fc.assemble(dataclasses.replace(arm, elements=n)), K) for n in (32, 128))
        print(f"\nH-infinity mixsyn (gamma {gamma:.3f}, {K.nstates} states): certificate {time.perf_counter() - t:.1f} s"
              f"\n  {json.dumps(cert.summary())}\n  nominal undamped zeta*: {z32:.2e} (32 el), {z128:.2e} (128 el)")
        rows.append({"candidate": "hinf mixsyn", "zeta_32": z32, "zeta_128": z128, **cert.summary()})
    t = time.perf_counter()
    cells = schedule_cells(arm, spec, SCHEDULE, (3, 3))
    print(f"\ngain schedule, bundled knobs, payload grid {SCHEDULE}: {time.perf_counter() - t:.1f} s")
    for payload, cert in cells:
        print(f"  design at {payload} kg on tip mass {cert.ranges['arm.tip_mass']}: stable "
              f"{cert.stable_fraction:.3f} of {cert.n_arms}, vibration/redesign max {cert.vibration_vs_redesign_max:.3g}, "
              f"bang-bang/vibration min {cert.bangbang_vs_vibration_min:.3g}, GM min {cert.gain_margin_min:.3g}, "
              f"PM min {cert.phase_margin_min:.3g} deg, holds_to {dict(cert.holds_to)}", flush=True)
        rows.append({"candidate": f"schedule cell {payload}", **cert.summary()})
    out = Path("bench_robust.json")
    out.write_text(json.dumps(rows, indent=1, default=str))
    print(f"\nwrote {out}")


#: The certificate's own payloads (0, 0.1, ..., 1.2 kg), and a schedule refined on light arms.
GRID13 = tuple(round(0.1 * k, 10) for k in range(13))
GRID18 = (0.0, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2)


def schedule_midpoints(arm, spec, schedule, moduli=5):
    """Both neighbouring designs at every switch point of a schedule x ``moduli`` values of E: (payload, E, index, check)."""
    import numpy as np

    from flexctrl.certify import check_arm
    from flexctrl.workflows import verification_model

    nominal = verification_model(arm, spec).arm
    out = []
    for i, mid in enumerate(schedule.switch_points):
        for E in np.linspace(*BOX["arm.youngs_modulus"], moduli):
            for k in (i, i + 1):
                design = dataclasses.replace(schedule.designs[k], spec=spec)
                out.append((mid, float(E), k, check_arm(design, nominal, {"arm.tip_mass": mid,
                                                                          "arm.youngs_modulus": float(E)}, ZETA)))
    return out


def _print_schedule_certificate(label, cert, t_design):
    worst = {k: min(cert.arms, key=f) for k, f in (("GM", lambda a: a.gain_margin), ("PM", lambda a: a.phase_margin_deg),
                                                   ("vibration", lambda a: -a.vibration_vs_redesign))}
    print(f"\n{label}: designs {t_design:.1f} s, certificate {cert.wall_time_s:.1f} s\n  stable {cert.stable_fraction:.3f} "
          f"of {cert.n_arms}; worst {dict(cert.worst.values)} |z| {cert.worst.max_abs_z:.6f}, undamped zeta* "
          f"{cert.worst_damping_margin:.2e}\n  vibration/redesign max {cert.vibration_vs_redesign_max:.3g}, bang-bang/"
          f"vibration min {cert.bangbang_vs_vibration_min:.3g}, GM min {cert.gain_margin_min:.3g}, PM min "
          f"{cert.phase_margin_min:.3g} deg, peak torque {cert.peak_torque_max:.3g} N m\n  worst at: "
          + ", ".join(f"{k} {dict(a.values)}" for k, a in worst.items()), flush=True)


def main_schedule() -> None:
    """The schedule on the certificate's metrics, half-way between its points, and the mid-move grab."""
    from flexctrl.robust import Schedule, certify_schedule

    print(f"cpu count {os.cpu_count()}, load avg {' '.join(f'{x:.2f}' for x in os.getloadavg())}, "
          f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")
    arm = fc.load_arm(fc.bundled_model())
    R = dataclasses.replace
    bundled = arm.controls["lqg"]
    quiet = R(bundled, **WAVE2_LQG)
    cases = [("lqg (bundled, its own schedule)", bundled, bundled.schedule),
             ("lqg", quiet, SCHEDULE), ("lqg", quiet, GRID13),
             ("lqg_robust", arm.controls["lqg_robust"], SCHEDULE), ("lqg_robust", arm.controls["lqg_robust"], GRID13)]
    cases += [(f"lqg, process noise {p:g}", R(quiet, process_noise=p), GRID13) for p in (3e-3, 1e-2, 3e-2, 0.1)]
    cases += [("lqg, roll-off 150/2", R(quiet, roll_off={"frequency": 150.0, "order": 2}), GRID13),
              ("lqg, no roll-off", R(quiet, roll_off=None), GRID13)]
    rows = []
    for name, spec, grid in cases:
        t = time.perf_counter()
        schedule = scheduled_controller(arm, spec, grid)
        t_design = time.perf_counter() - t
        cert = certify_schedule(arm, spec, schedule, BOX, damping=ZETA)
        rows.append({"spec": name, "grid": grid, "design_s": t_design, **cert.summary()})
        _print_schedule_certificate(f"schedule of [control.{name}] on {len(grid)} payloads {grid}", cert, t_design)
    fast = R(quiet, process_noise=1e-2)
    for grid in (GRID13, GRID18):
        t = time.perf_counter()
        checks = schedule_midpoints(arm, fast, scheduled_controller(arm, fast, grid))
        a = [c[3] for c in checks]
        worst = {k: min(checks, key=f)[:3] for k, f in (("vibration", lambda c: -c[3].vibration_vs_redesign),
                                                        ("GM", lambda c: c[3].gain_margin),
                                                        ("PM", lambda c: c[3].phase_margin_deg))}
        print(f"\nhalf-way, process noise 1e-2 on {len(grid)} payloads: {sum(c.stability == 'stable' for c in a)}/{len(a)} "
              f"stable; vibration/redesign max {max(c.vibration_vs_redesign for c in a):.3g}, GM min "
              f"{min(c.gain_margin for c in a):.3g}, PM min {min(c.phase_margin_deg for c in a):.3g} deg; worst (payload, "
              f"E, design index) {worst}; {time.perf_counter() - t:.1f} s", flush=True)
    schedule = scheduled_controller(arm, quiet, SCHEDULE)
    fixed = Schedule((0.0,), (schedule.designs[0],))
    print("\nthe grab: [control.lqg] scheduled on", SCHEDULE, "empty until t_grab, then the payload (at rest before)")
    for payload in (0.45, 1.2):
        for t_grab in (0.5, 1.0, 2.0):
            for label, sched, handover in (("handover", schedule, True), ("state copied", schedule, False),
                                           ("unscheduled", fixed, True)):
                _print_grab(arm, quiet, sched, payload, t_grab, label, handover)
    bare = R(quiet, roll_off=None)
    bare_schedule = scheduled_controller(arm, bare, SCHEDULE)
    for handover in (True, False):
        _print_grab(arm, bare, bare_schedule, 1.2, 1.0, "no roll-off, " + ("handover" if handover else "state copied"),
                    handover)
    Path("bench_robust_schedule.json").write_text(json.dumps(rows, indent=1, default=str))


def _print_grab(arm, spec, schedule, payload, t_grab, label, handover):
    from flexctrl.robust import payload_step

    t = time.perf_counter()
    r = payload_step(arm, spec, schedule, payload, t_grab, handover=handover)
    k = r.switch.sample * round(spec.sample_time / spec.dt)
    c = r.result.u_command
    print(f"  {payload} kg at {t_grab} s, {label}: {r.verdict.stability} (|z| {r.verdict.max_abs_z:.6f}), torque jump "
          f"{r.torque_jump:.3g} N m, command jump {abs(c[k] - c[k - 1]):.3g} N m, peak |tau| {r.torque_peak:.3g}, "
          f"decay {r.decay:.3g}, final hub {r.result.y['hub_angle'][-1]:.4f} rad ({time.perf_counter() - t:.2f} s)",
          flush=True)


if __name__ == "__main__":
    if "--monte-carlo" in sys.argv:
        i = sys.argv.index("--monte-carlo")
        n = int(sys.argv[i + 1]) if i + 1 < len(sys.argv) and sys.argv[i + 1].isdigit() else 1000
        main_monte_carlo(n, sys.argv[sys.argv.index("--spec") + 1] if "--spec" in sys.argv else "lqg_robust")
    elif "--schedule" in sys.argv:
        main_schedule()
    elif "--gpk" in sys.argv:
        main_gpk(quick="--quick" in sys.argv)
    else:
        main(quick="--quick" in sys.argv)
