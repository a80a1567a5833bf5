"""The end-to-end demo: every stage on one arm, one self-contained HTML report.

:func:`run_demo` goes model → FE → modes → plant → designs → full-model
verification → plan, writing PNG and CSV files and ``report.html`` (figures
embedded) into a folder.  Everything is produced in a staging folder beside
the destination and published in one rename only when every stage has
succeeded (:class:`flexctrl._io.StagedOutput`), so a failed run leaves no
half-written report.
"""

from __future__ import annotations

import base64
import html
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ._io import StagedOutput, json_dumps, strict_json, write_csv, write_text
from .limits import PLAN_TORQUE_MAX, rigid_move_time
from .workflows import compare_move, default_spec, plan_and_replay
from .loop import loop_analysis
from .fe import assemble
from .modal import modal_analysis
from .errors import RequestError
from .model import Arm, ControlSpec, declared_damping, load_arm
from .plant import plant
from .plots import (
    plot_bode,
    plot_mode_shapes,
    plot_move_comparison,
    plot_paper_figures,
    plot_plan_replays,
    plot_pzmap,
    plot_sensitivity,
    plot_truncation_study,
)
from .simulation import simulate
from .analysis import pole_zero_pairs
from .theory import arm_frequencies
from .truncation import truncation_study

__all__ = ["certificate_html", "certified_spec", "render_certificate", "run_demo", "write_certificate"]


def run_demo(model: str | Path, out: str | Path, log: Callable[[str], None] | None = None,
             label: str = "out", certify: bool = False) -> dict:
    """Run the whole pipeline on ``model`` and write the report into ``out``.

    Parameters
    ----------
    model : str or Path
        Model file (TOML).
    out : str or Path
        Destination folder (created; existing files of the same names are replaced).
    log : callable, optional
        Receives one progress line per stage (default: print to stderr).
    label : str
        How an error names ``out`` (``"--out"`` from the command line).
    certify : bool
        Also certify the robustness sweep's LQG over its declared ``robust`` box (the default 13 × 5
        grid, :func:`flexctrl.certify.certify`): ``certificate.csv``, ``certificate.png`` and a report
        section.  Off by default, so it runs when asked for: it costs about three times the rest of the
        demo (docs/robust-notes.md: 31 s of CPU for the demo, 117 s with the certificate).

    Returns
    -------
    dict
        The summary also written to ``summary.json``.
    """
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    out = Path(out)
    start = time.perf_counter()
    boxed = None
    if certify:  # refused before anything is run or written
        boxed = certified_spec(load_arm(Path(model)))
    with StagedOutput(out, label=label) as staged:
        stage = staged.path
        summary = _run(Path(model), stage, log, boxed)
        summary["wall_time_s"] = time.perf_counter() - start
        summary = strict_json(summary)
        write_text(stage / "summary.json", json_dumps(summary, indent=1))
        write_text(stage / "report.html", _html(summary, stage))
        staged.publish()
    log(f"done in {summary['wall_time_s']:.1f} s: {out / 'report.html'}")
    return summary


def _run(model: Path, stage: Path, log: Callable[[str], None], boxed: tuple | None = None) -> dict:
    arm = load_arm(model)
    fe = assemble(arm)
    log(f"[1/7] modal analysis: {arm.name}, {fe.n_elements} elements, {fe.n_dof} DOFs")
    modes = modal_analysis(fe, method="dense")
    n_show = min(8, modes.n_modes)
    closed = arm_frequencies(arm, n_show)
    closed = None if closed is None else closed.tolist()
    plot_mode_shapes(modes, stage / "mode_shapes.png")
    summary: dict = {
        "model": str(model),
        "name": arm.name,
        "elements": fe.n_elements,
        "n_dof": fe.n_dof,
        "hub_axis_inertia_kg_m2": fe.hub_axis_inertia,
        "modes": {"frequencies_rad_s": modes.flexible_omega[:n_show].tolist(), "closed_form_rad_s": closed,
                  "rigid_modes": modes.n_rigid},
    }

    log("[2/7] plants: Bode plots and pole-zero maps of hub angle and tip position")
    n_plant = min(4, fe.n_dof - 1)
    summary["plant"] = {"n_modes": n_plant}
    for output in ("hub_angle", "tip_position"):
        plot_bode(fe, output, stage / f"bode_{output}.png", orders=(1, 2, n_plant))
        sys_out = plant(fe, n_plant, [output], modes=modes)
        plot_pzmap(sys_out, stage / f"pzmap_{output}.png", modes=modes)
        summary["plant"][output] = pole_zero_pairs(sys_out)

    log("[3/7] the paper's open-loop example: Newmark on the full FE model")
    name, sc = next(iter(arm.scenarios.items())) if arm.scenarios else (None, None)
    if sc is not None:
        r = simulate(fe, sc.torque, sc.t_end, sc.dt, modes=modes)
        write_csv(stage / "response.csv", r.table())
        plot_paper_figures(r, stage, fe.arm.length, title=arm.name)
        summary["simulation"] = {"scenario": name, **r.summary()}

    log("[4/7] LQR and LQG, verified in closed loop on the full FE model")
    summary["control"] = {}
    for design in ("lqr", "lqg"):
        c = compare_move(fe, default_spec(arm, design), modes)
        margins = loop_analysis(c.design)
        plot_move_comparison(c, stage / f"control_{design}.png")
        plot_sensitivity(margins, stage / f"sensitivity_{design}.png", title=design.upper())
        summary["control"][design] = c.summary(margins)

    log("[5/7] truncation study of the LQG: damping margin and vibration over mesh x design modes")
    # the whole grid of `control --study` (8..128 elements): ~12 s of the demo on a quiet 2-core box
    study = truncation_study(arm, default_spec(arm, "lqg"))
    plot_truncation_study(study, stage / "truncation_study.png")
    summary["truncation_study"] = study.summary()
    summary["truncation_study"]["table"] = study.table()

    log("[6/7] CasADi rest-to-rest plan against bang-bang and ZV/ZVD shaping")
    angle = next(iter(arm.controls.values()), ControlSpec()).target
    # 30 % above the rigid bang-bang: room for the flexible modes to come to rest
    duration = 1.3 * rigid_move_time(angle, fe.hub_axis_inertia, PLAN_TORQUE_MAX)
    n_plan = min(8, fe.n_dof - 1)
    run = plan_and_replay(fe, angle, final_time=float(duration), torque_max=PLAN_TORQUE_MAX, n_modes=n_plan,
                          modes=modes)
    summary["plan"] = {**run.plan.summary(), "angle_rad": angle, "n_modes": n_plan}
    if run.replay is not None:
        summary["plan"]["replay"] = run.replay
        plot_plan_replays(fe, run.plan, angle, stage / "plan_comparison.png", run.runs)
        write_csv(stage / "plan.csv", run.plan.table())
    summary["sweep"] = _sweep(arm, stage, log)
    summary["linearity"] = _linearity(arm, stage, log)
    if boxed is not None:
        log(f"      certificate: [control.{boxed[1].name}] on every arm of a 13 x 5 grid over its box, and beyond it")
        summary["certificate"] = render_certificate(*boxed, stage)
    log("[7/7] report")
    return summary


#: Modal damping ratio of the arms in the demo's robustness sweep [-]: a light metal structure's.
SWEEP_DAMPING = 1e-3


def _sweep(arm, stage: Path, log: Callable[[str], None]) -> dict:
    """Robustness: an LQG designed once, on payload x stiffness (Dask, local workers).

    The LQG is the model's first that declares the box it must hold over (``robust``), else its first.
    The arms carry 0.1 % modal damping when the model has none: undamped, every sampled reduced design
    is formally unstable by a damping margin far below any real structure's (the truncation study's ζ*),
    and a sweep of the undamped arm would only repeat that one fact for every sample.
    """
    from .sweep import payload_stiffness_sweep

    robust = [c for c in arm.controls.values() if c.design == "lqg" and c.robust]
    spec = robust[0] if robust else default_spec(arm, "lqg")
    arm = declared_damping(arm, SWEEP_DAMPING)
    how = "designed once" if spec.schedule is None else f"scheduled on {len(spec.schedule)} payloads"
    log(f"      robustness: {spec.design.upper()} {how}, checked on 5 payloads x 3 stiffnesses (Dask)")
    return {**payload_stiffness_sweep(arm, spec, stage).summary(), "modal_ratio": list(arm.damping.modal_ratio),
            "spec": spec.name, "schedule": spec.schedule}


def certified_spec(arm: Arm) -> tuple[Arm, ControlSpec]:
    """The arm and the LQG the demo certifies: the robustness sweep's, which must declare its ``robust`` box."""
    robust = [c for c in arm.controls.values() if c.design == "lqg" and c.robust]
    if not robust:
        raise RequestError(f"demo --certify: {arm.name}: expected an LQG spec with a robust = {{ ... }} box to "
                           "certify (or run control MODEL --certify --robust KEY=LO:HI)")
    return arm, robust[0]


def render_certificate(arm: Arm, spec: ControlSpec, stage: Path, grid: Sequence[int] | None = None) -> dict:
    """Certify ``spec`` over its ``robust`` box (as ``control --certify`` does) and write its CSV and heat map.

    Parameters
    ----------
    arm : Arm
    spec : ControlSpec
        An LQG spec with a ``robust`` box.
    stage : Path
        Folder to write ``certificate.csv`` and ``certificate.png`` into.
    grid : sequence of int, optional
        Points per key (default: :func:`flexctrl.certify.certify`'s 13 × 5).

    Returns
    -------
    dict
        :meth:`flexctrl.certify.Certificate.summary` and the spec's name (``spec``), for the report section.
    """
    from .robust import certify_design

    damping = spec.verify_damping if arm.damping.is_undamped else None
    cert = certify_design(arm, spec, spec.robust, grid=grid, damping=damping)
    write_certificate(cert, stage)
    return {**cert.summary(), "spec": spec.name}


def write_certificate(certificate, stage: Path) -> list[Path]:
    """``certificate.csv`` (a row per arm) and ``certificate.png`` (the heat map) in ``stage``; their paths."""
    from .plots import plot_certificate

    rows = certificate.rows()
    return [write_csv(stage / "certificate.csv", {k: [r[k] for r in rows] for k in rows[0]}),
            plot_certificate(certificate, stage / "certificate.png")]


def held_text(lost: float | None, certificate: dict, key: str, side: int) -> str:
    """One side of a certificate's outward search in words: where stability is lost, or how far it holds."""
    if lost is not None:
        return f"lost at {lost:.4g}"
    searched = (certificate.get("searched_to") or {}).get(key)
    if searched is None:
        return "holds as far as searched"
    to, edge = searched[side], certificate["ranges"][key][side]
    return f"holds to {to:.4g}, as far as searched" if to != edge else f"no physical arm beyond {edge:.4g}"


def certificate_html(summary: dict, stage: Path) -> str:
    """The report's certificate section (``summary["certificate"]``, from :func:`render_certificate`), or ""."""
    c = summary.get("certificate")
    if not c:
        return ""
    box = ", ".join(f"{html.escape(k)} {lo:.4g}–{hi:.4g}" for k, (lo, hi) in c["ranges"].items())
    worst = c["worst"]
    where = ", ".join(f"{html.escape(k)} = {v:.4g}" for k, v in worst["values"].items())
    holds = "".join(
        f"<tr><td>{html.escape(k)}</td>" + "".join(
            f"<td>{html.escape(held_text(v, c, k, i))}</td>" for i, v in enumerate(sides)) + "</tr>"
        for k, sides in c["holds_to"].items())
    damping = "each arm's own damping" if c["damping"] is None else f"{_fmt(100 * c['damping'])} % modal damping"
    rows = (("stable fraction", f"{100 * c['stable_fraction']:.1f} % of {c['n_arms']} arms"),
            ("worst arm", f"{where}: {worst['stability']}, max |z| {worst['max_abs_z']:.6f}"),
            ("worst arm's ζ* (undamped)", _fmt(worst["damping_margin"])),
            ("residual vibration over a per-arm redesign's, max", f"{_fmt(c['vibration_vs_redesign_max'])}×"),
            ("factor below the rigid bang-bang's, min (under 1: above it)", f"{_fmt(c['bangbang_vs_vibration_min'])}×"),
            ("gain margin, min / phase margin, min",
             f"{_fmt(c['gain_margin_min'])} / {_fmt(c['phase_margin_min_deg'])} deg"),
            ("peak |τ|, max", f"{_fmt(c['peak_torque_max_nm'])} N m"))
    table = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in rows)
    schedule = c.get("schedule")
    designed = ("designed once" if schedule is None else
                f"designed on each of its {len(schedule)} schedule payloads ({_fmt(schedule[0])}..{_fmt(schedule[-1])} "
                f"kg; each arm runs the design of the payload nearest its own)")
    return (f"<h2>Certificate: the LQG on every arm of its box</h2><p><code>[control."
            f"{html.escape(c.get('spec', 'lqg'))}]</code> {html.escape(designed)}, its full-order verdict on the full FE model "
            f"({c['elements']} elements, {html.escape(damping)}) of every arm of a grid over {box}, then an outward "
            f"search for where it stops holding; {c['wall_time_s']:.1f} s. Rows in <code>certificate.csv</code>; "
            f"<code>flexctrl control MODEL --design lqg --spec {html.escape(c.get('spec', 'lqg'))} --certify</code> prints the "
            f"same.</p><table><tr><th>measure</th><th>value</th></tr>{table}</table>"
            f"<table><tr><th>key</th><th>below the box</th><th>above the box</th></tr>{holds}</table>"
            f"{_img(stage, 'certificate.png', 'Certificate: log10(1 − max |z|) over the box; crossed: unstable')}")


#: Spin-up torques of the demo's linearity study [N m], each held 1 s from rest.
LINEARITY_TORQUES = (0.05, 0.2, 0.5, 1.0, 2.0, 5.0)


def _linearity(arm, stage: Path, log: Callable[[str], None]) -> dict:
    """Where the linear model stops being true: the arm at growing torque, linear against nonlinear."""
    from .nonlinear import linearity_study
    from .plots import plot_linearity

    elements = arm.elements  # the demo's own mesh: the 4-element arm gives the same crossing as 8 or 16
    log(f"      large motion: {len(LINEARITY_TORQUES)} spin-ups of growing torque, linear against the "
        f"geometrically nonlinear arm ({elements} elements)")
    # the verdict compares linear and nonlinear under one scheme, so a coarse step is enough (a few seconds)
    study = linearity_study(arm, LINEARITY_TORQUES, dt=5e-4)
    plot_linearity(study, stage / "linearity.png", title=f"{arm.name}: where the linear model stops being true")
    return {**study, "elements": elements}


def _linearity_html(summary: dict, stage: Path) -> str:
    s = summary.get("linearity")
    if not s:
        return ""
    rows = "".join(f"<tr><td>{_fmt(tau)}</td><td>{_fmt(rate)}</td><td>{_fmt(100 * d)}</td><td>{_fmt(100 * h)}</td>"
                   f"<td>{'yes' if ok else 'NO'}</td></tr>"
                   for tau, rate, d, h, ok in zip(s["torque_nm"], s["peak_rate_rad_s"], s["tip_deflection_rel"],
                                                  s["hub_angle_rel"], s["valid"]))
    where = ("the linear model stayed within the limit for every torque tried" if s["first_invalid_torque_nm"] is None
             else f"the linear model stops being true from {_fmt(s['first_invalid_torque_nm'])} N m "
                  f"(peak rate {_fmt(s['first_invalid_rate_rad_s'])} rad/s)")
    return (f"<h2>Large motion: where the linear model stops being true</h2><p>The arm ({s['elements']} elements) "
            f"spun up from rest by a torque held for 1 s, on the linear FE model and on the geometrically nonlinear "
            f"one (floating frame, exact inextensible kinematics and whole energies, same scheme); the difference of "
            f"the two, relative to the peak, against a {_fmt(100 * s['limit'])} % limit: {html.escape(where)}. "
            f"{s['wall_time_s']:.1f} s.</p><table><tr><th>torque [N m]</th><th>peak rate [rad/s]</th>"
            f"<th>tip deflection off [%]</th><th>hub angle off [%]</th><th>linear valid</th></tr>{rows}</table>"
            f"{_img(stage, 'linearity.png', 'Linear against nonlinear difference over the spin rate')}")


def _sweep_html(summary: dict, stage: Path) -> str:
    s = summary.get("sweep")
    if not s:
        return ""
    fraction = "—" if s["stable_fraction"] is None else (
        f"{100 * s['stable_fraction']:.0f} % not unstable (95 % CI {100 * s['stable_fraction_ci95'][0]:.0f}–"
        f"{100 * s['stable_fraction_ci95'][1]:.0f} %)")
    worst = s["worst"]
    worst_text = "" if worst is None else (
        "; worst: " + ", ".join(f"{k} = {v:.4g}" for k, v in worst["values"].items())
        + f" ({_fmt(worst['metrics']['stability'])}, max |z| {_fmt(worst['metrics']['max_abs_z'])})")
    how = ("designed once on the nominal model" if s.get("schedule") is None else
           f"scheduled on the payload ({len(s['schedule'])} designs on the nominal arm with tip masses "
           f"{_fmt(s['schedule'][0])}–{_fmt(s['schedule'][-1])} kg, each arm running its own payload's)")
    return (f"<h2>Robustness: one design, many arms</h2><p>The LQG <code>[control.{html.escape(s.get('spec', 'lqg'))}]</code> {how}, verified on "
            f"the full FE model of {s['n_samples']} perturbed arms (tip payload 0 to the beam's mass × Young's modulus "
            f"±10 %, modal damping ratio {', '.join(_fmt(z) for z in s.get('modal_ratio') or [0])}), on an in-process Dask worker in {s['wall_time_s']:.1f} s: {html.escape(fraction + worst_text)}."
            f" Rows in <code>sweep.csv</code>.</p>{_img(stage, 'sweep.png', 'Residual tip RMS over payload and stiffness; red: the stability boundary')}")


def _img(stage: Path, name: str, caption: str) -> str:
    path = stage / name
    if not path.is_file():
        return ""
    data = base64.b64encode(path.read_bytes()).decode()
    return (f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _fmt(x) -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.4g}"
    return html.escape(str(x))


def _study_section(summary: dict, stage: Path) -> str:
    study = summary.get("truncation_study")
    if not study:
        return ""
    head = "".join(f"<th>rigid + {k} modes</th>" for k in study["n_modes"])
    rows = []
    for n_el, zs, rs, vs in zip(study["elements"], study["damping_margin"], study["vibration_reduction"],
                                study["stability"]):
        cells = []
        for z, r, v in zip(zs, rs, vs):
            if v == "n/a":
                cells.append("<td>n/a</td>")
                continue
            robust = z is not None and z <= study["robust_threshold"]
            style = ' style="background:#dfd"' if robust else ""
            cells.append(f"<td{style}>ζ* {_fmt(z)}<br>{_fmt(r)}×</td>")
        rows.append(f"<tr><td>{n_el}</td>{''.join(cells)}</tr>")
    return f"""<h2>Truncation study: which n_modes holds on the converged arm</h2>
<p>The LQG spec designed on rigid + k modes and verified on the full undamped FE model of each mesh: the damping
margin ζ* (the uniform modal damping that makes the full-order loop stable; green: spillover-robust,
ζ* ≤ {study['robust_threshold']:g}) and the residual tip vibration reduction against the rigid bang-bang
(encoder noise as in the spec). {study['wall_time_s']:.1f} s; <code>flexctrl control MODEL --design lqg --study</code>
prints the same table.</p>
<table><tr><th>elements</th>{head}</tr>{''.join(rows)}</table>
{_img(stage, 'truncation_study.png', 'Truncation study heat maps: log10 ζ* and log10 vibration reduction')}
"""


def _html(summary: dict, stage: Path) -> str:
    m = summary["modes"]
    rows = []
    for k, w in enumerate(m["frequencies_rad_s"]):
        exact = m["closed_form_rad_s"][k] if m["closed_form_rad_s"] else None
        err = (w / exact - 1) if exact else None
        rows.append(f"<tr><td>{k + 1}</td><td>{w:.6g}</td><td>{w / (2 * np.pi):.6g}</td>"
                    f"<td>{'—' if exact is None else f'{exact:.6g}'}</td><td>{'' if err is None else f'{err:.2e}'}</td></tr>")
    metric_rows = []
    for design, c in summary.get("control", {}).items():
        for run in ("open_loop", "closed_loop"):
            r = c[run]
            label = "rigid bang-bang" if run == "open_loop" else design.upper()
            metric_rows.append(
                f"<tr><td>{html.escape(label)} ({design} test)</td><td>{_fmt(r['settling_time_s'])}</td>"
                f"<td>{_fmt(r['peak_tip_deflection_m'])}</td><td>{_fmt(r['residual_tip_rms_m'])}</td>"
                f"<td>{_fmt(r['peak_torque_nm'])}</td><td>{_fmt(r['final_hub_angle_rad'])}</td>"
                f"<td>{_fmt(r['energy_j'])}</td></tr>")
    plan_rows = []
    for name, r in summary.get("plan", {}).get("replay", {}).items():
        plan_rows.append(f"<tr><td>{html.escape(name)}</td><td>{_fmt(r['move_time_s'])}</td>"
                         f"<td>{_fmt(r['residual_tip_rms_m'])}</td><td>{_fmt(r['residual_tip_peak_m'])}</td>"
                         f"<td>{_fmt(r['final_hub_angle_rad'])}</td></tr>")
    sim = summary.get("simulation", {})
    ctrl = summary.get("control", {})
    plan = summary.get("plan", {})
    stability = ", ".join(f"{d.upper()} on {c['elements']} elements: {c['stability']} (max |z| "
                          f"{c['max_pole_abs']:.6f}, damping margin ζ* {_fmt(c['damping_margin'])}"
                          f"{', spillover-robust' if c['spillover_robust'] else ''}), vibration "
                          f"{_fmt(c['vibration_reduction'])}x smaller, "
                          f"phase margin {c['phase_margin_deg']:.3g} deg, max |S| {c['peak_sensitivity']:.3g}"
                          for d, c in ctrl.items())
    style = ("body{font-family:sans-serif;max-width:980px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
             "th{background:#eee}figure{display:inline-block;margin:0.5em;width:46%}img{width:100%}"
             "figcaption{font-size:0.85em;color:#555}")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>flexctrl report: {html.escape(summary['name'])}</title>
<style>{style}</style></head><body>
<h1>flexctrl report: {html.escape(summary['name'])}</h1>
<p>Model <code>{html.escape(summary['model'])}</code>: {summary['elements']} Hermite elements,
{summary['n_dof']} DOFs, I<sub>O</sub> = {summary['hub_axis_inertia_kg_m2']:.6g} kg m². Run time {summary['wall_time_s']:.1f} s.</p>
<h2>Summary</h2>
<table><tr><th>stage</th><th>result</th></tr>
<tr><td>modes</td><td>first flexible {m['frequencies_rad_s'][0]:.6g} rad/s; rigid mode exactly 0</td></tr>
<tr><td>open loop (paper)</td><td>{_fmt(sim.get('steps'))} Newmark steps; tip final {_fmt(sim.get('tip_position_final'))} m, min {_fmt(sim.get('tip_position_min'))} m</td></tr>
<tr><td>closed loop</td><td>{html.escape(stability)}</td></tr>
<tr><td>plan</td><td>{_fmt(plan.get('status'))} in {_fmt(plan.get('solve_time_s'))} s ({_fmt(plan.get('iterations'))} iterations), T = {_fmt(plan.get('final_time_s'))} s</td></tr>
</table>
<h2>Natural frequencies against closed-form beam theory</h2>
<table><tr><th>mode</th><th>FE ω [rad/s]</th><th>f [Hz]</th><th>closed form [rad/s]</th><th>rel. error</th></tr>
{''.join(rows)}</table>
{_img(stage, 'mode_shapes.png', 'Mode shapes')}
<h2>Plant</h2>
{_img(stage, 'bode_hub_angle.png', 'Bode: torque to hub angle (collocated)')}
{_img(stage, 'bode_tip_position.png', 'Bode: torque to tip position (non-collocated)')}
{_img(stage, 'pzmap_hub_angle.png', 'Poles and zeros: hub angle, interlacing on the imaginary axis')}
{_img(stage, 'pzmap_tip_position.png', 'Poles and zeros: tip position, real zero pairs (non-minimum phase)')}
<h2>The paper's open-loop example</h2>
{_img(stage, 'fig5_rigid_motion.png', 'Fig. 5: rigid model')}
{_img(stage, 'fig6_tip_displacement.png', 'Fig. 6: tip displacement')}
{_img(stage, 'fig7_hub_rotation.png', 'Fig. 7: hub rotation')}
<h2>Controllers, verified on the full FE model</h2>
<p>{html.escape(stability)}. Residual vibration: RMS tip error over the last quarter of the run.</p>
<table><tr><th>run</th><th>settling [s]</th><th>peak tip deflection [m]</th><th>residual tip RMS [m]</th>
<th>peak torque [N m]</th><th>final hub angle [rad]</th><th>energy [J]</th></tr>{''.join(metric_rows)}</table>
{_img(stage, 'control_lqr.png', 'LQR against the rigid bang-bang')}
{_img(stage, 'control_lqg.png', 'LQG (hub encoder) against the rigid bang-bang')}
{_img(stage, 'sensitivity_lqr.png', 'LQR: sensitivity at the plant input')}
{_img(stage, 'sensitivity_lqg.png', 'LQG: sensitivity at the plant input')}
{_study_section(summary, stage)}
<h2>Planned rest-to-rest move</h2>
<table><tr><th>move</th><th>duration [s]</th><th>residual tip RMS [m]</th><th>residual tip peak [m]</th>
<th>final hub angle [rad]</th></tr>{''.join(plan_rows)}</table>
{_img(stage, 'plan_comparison.png', 'CasADi plan against bang-bang and ZV/ZVD shaping (Newmark replay)')}
{_sweep_html(summary, stage)}
{certificate_html(summary, stage)}
{_linearity_html(summary, stage)}
</body></html>
"""
