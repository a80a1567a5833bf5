"""The ``flexctrl`` command line: ``demo``, ``modes``, ``simulate``, ``bode``, ``pzmap``, ``control``, ``plan``, ``sweep``, ``export``, ``identify``.

Exit status: 0 done; 1 a verdict the command reports as a failure (an
unstable loop, an infeasible plan); 2 a refused request — a bad model file,
option or value (:class:`flexctrl.errors.RequestError`), a file that cannot be
read or written, not enough memory — one line ``flexctrl: error: …``, no
traceback; 3 an internal error — anything else (a LAPACK failure, an implicit
step that does not converge, a bug), one line ``flexctrl: internal error: …``
and, with ``--debug`` or ``FLEXCTRL_DEBUG=1``, the traceback; 130 on Ctrl-C
and 143 on SIGTERM.  A sweep none of whose rows ran exits 3 too (no verdict was reached), after its
summary says why.

The heavy packages (python-control, scipy.signal, CasADi, matplotlib) are
imported inside the commands that use them, after the arguments and the model
are checked, so ``--help``, ``modes``, ``simulate``, ``pzmap --json`` and every
refusal start quickly.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import signal
import sys
import traceback
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import __version__
from ._io import StagedOutput, json_dumps, write_csv
from .limits import (PLAN_TORQUE_MAX, check_elements, check_intervals, check_move_time, check_replay, check_steps,
                     rigid_move_time)
from .errors import RequestError
from .model import Arm, ControlSpec, ModelFileError, bundled_model, declared_damping, load_arm
from .signals import PLANT_OUTPUTS
from .theory import arm_frequencies

if TYPE_CHECKING:
    from .fe import FEModel
    from .modal import ModalResult
    from .simulation import SimulationResult

__all__ = ["EXIT_INTERNAL", "EXIT_REFUSED", "main"]

#: Exit status of a refused request (the user's input) and of an internal error (not the user's).
EXIT_REFUSED = 2
EXIT_INTERNAL = 3


def _whole_number(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number >= {minimum}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number >= {minimum}")
    return value


def _positive_int(text: str) -> int:
    return _whole_number(text, 1)


def _non_negative_int(text: str) -> int:
    return _whole_number(text, 0)


def _block_list(text: str) -> tuple[int, ...]:
    """``--move-blocks 1,1,2,4``: whole numbers of samples >= 1, comma-separated."""
    try:
        return tuple(_positive_int(part) for part in text.split(","))
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected whole numbers of samples >= 1, comma-separated "
                                         "(e.g. 1,1,2,4)") from None


def _schedule_list(text: str) -> tuple[float, ...]:
    """``--schedule 0,0.1,0.3``: tip masses [kg] >= 0, ascending, comma-separated; ``none``: unscheduled (empty)."""
    if text.strip().lower() == "none":
        return ()
    try:
        grid = tuple(float(part) for part in text.split(","))
    except ValueError:
        grid = ()
    if not grid or not all(math.isfinite(p) and p >= 0 for p in grid):
        raise argparse.ArgumentTypeError(f"{text!r:.80}: expected tip masses >= 0 [kg], comma-separated (e.g. "
                                         "0,0.1,0.3), or none")
    if any(b <= a for a, b in zip(grid, grid[1:])):
        raise argparse.ArgumentTypeError(f"{text!r:.80}: expected tip masses in ascending order, each once")
    return grid


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number > 0") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number > 0")
    return value


def _damping_ratio(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a damping ratio >= 0 and < 1") from None
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a damping ratio >= 0 and < 1")
    return value


def modal_table(modes: ModalResult, n_show: int) -> str:
    """Text table of the flexible modes, against closed-form theory when available."""
    arm = modes.fe.arm
    n_show = min(n_show, modes.n_modes)
    exact = arm_frequencies(arm, n_show)
    lines = [
        f"{arm.name}: {modes.fe.n_elements} elements, {modes.fe.frame} frame, "
        f"{modes.fe.n_dof} DOFs, I_O = {modes.fe.hub_axis_inertia:.6g} kg m^2",
        f"rigid modes: {modes.n_rigid} (omega = 0 exactly)",
    ]
    head = f"{'mode':>4} {'omega [rad/s]':>15} {'f [Hz]':>12}"
    if exact is not None:
        head += f" {'closed form [rad/s]':>20} {'rel. error':>11}"
    lines.append(head)
    for k in range(n_show):
        w = modes.flexible_omega[k]
        row = f"{k + 1:>4} {w:>15.6f} {w / (2 * np.pi):>12.6f}"
        if exact is not None:
            row += f" {exact[k]:>20.6f} {w / exact[k] - 1:>11.2e}"
        lines.append(row)
    return "\n".join(lines)


def _load(args: argparse.Namespace) -> Arm:
    path = args.model if args.model is not None else bundled_model()
    stand_in = _bundled_stand_in(path)
    if stand_in is not None:
        print(f"flexctrl: no {path} here: the bundled {stand_in.name} ({stand_in})", file=sys.stderr)
        path = stand_in
    elements = getattr(args, "elements", None)
    if elements is not None:
        check_elements(elements, name="--elements", warn=False)
    return load_arm(path, elements=elements)


def _bundled_stand_in(path: str | Path) -> Path | None:
    """The bundled model a missing ``NAME``, ``NAME.toml`` or ``models/NAME.toml`` names, else None.

    The README's commands name the repository's ``models/NAME.toml``; after ``pip install`` they are run
    from anywhere, and the bundled files live in the installed package.
    """
    given = Path(path)
    if given.exists() or given.parent not in (Path("."), Path("models")) or given.suffix not in ("", ".toml"):
        return None
    try:
        return bundled_model(given.stem)
    except ModelFileError:
        return None


def _as_options(exc: RequestError, names: dict[str, str]) -> RequestError:
    """A library refusal with its parameters named as the command line names them (``n_modes = 20`` ->
    ``--n-modes 20``): each ``names`` key replaced by its value."""
    message = str(exc)
    for library, option in names.items():
        message = message.replace(library, option)
    return RequestError(message)


def _value(x) -> str:
    """A metric for the text output: 6 significant digits (not the float's 17), ``None`` as "none"."""
    return "none" if x is None else f"{x:.6g}" if isinstance(x, float) else str(x)


def _num(x: float | None) -> str:
    """A number for the text output; ``None`` (no such quantity) as "none"."""
    return "none" if x is None else f"{x:.3g}"


def _key(option: str, given: object, where: str) -> str:
    """How a message names a value: the option if the user gave it, else the model-file key."""
    return option if given is not None else where


def cmd_spin_modes(args: argparse.Namespace) -> int:
    """``modes --spin``: in-plane frequencies with the hub driven at a constant rate."""
    from .nonlinear import spinning_frequencies

    spin = args.spin
    if not math.isfinite(spin) or spin < 0:
        raise RequestError(f"--spin {spin!r}: expected a finite hub rate >= 0 [rad/s]")
    arm = _load(args)
    n = args.n_modes or min(10, 2 * arm.elements)  # the in-plane modes a mesh has
    try:
        omega = spinning_frequencies(arm, spin, n)
    except RequestError as exc:
        raise _as_options(exc, {f"spin = {float(spin)!r}": f"--spin {spin:g}", "n_modes = ": "--n-modes "}) from None
    still = spinning_frequencies(arm, 0.0, n)  # the table and the file compare with the arm at rest
    files = []
    if args.out:  # the spinning arm has no mode-shape figure here: its frequencies as a table
        with StagedOutput(args.out, label="--out") as stage:
            files.append(write_csv(stage / "spin_frequencies.csv", {
                "mode": np.arange(1, n + 1), "omega_rad_s": omega, "f_hz": omega / (2 * np.pi),
                "at_rest_rad_s": still}))
            stage.publish()
        files = [stage.final(f) for f in files]
    if args.json:
        print(json_dumps({
            "model": str(arm.source),
            "name": arm.name,
            "elements": arm.elements,
            "frame": arm.frame,
            "n_dof": 2 * arm.elements,
            "rigid_modes": 0,
            "frequencies_rad_s": omega.tolist(),
            "frequencies_hz": (omega / (2 * np.pi)).tolist(),
            "spin_rad_s": spin,
            "files": [str(f) for f in files],
        }))
        return 0
    print(f"{arm.name}: {arm.elements} elements, hub clamped to a shaft turning at {spin:g} rad/s "
          f"(in-plane, in the rotating frame)")
    print(f"{'mode':>4} {'omega [rad/s]':>15} {'f [Hz]':>12} {'at rest [rad/s]':>16} {'ratio':>8}")
    for k, (w, w0) in enumerate(zip(omega, still)):
        print(f"{k + 1:>4} {w:>15.6f} {w / (2 * np.pi):>12.6f} {w0:>16.6f} {w / w0:>8.4f}")
    for f in files:
        print(f"wrote {f}")
    return 0


def cmd_modes(args: argparse.Namespace) -> int:
    if args.spin is not None:
        return cmd_spin_modes(args)
    arm = _load(args)
    from .fe import assemble  # scipy: after the model file is checked
    from .modal import modal_analysis

    fe = assemble(arm)
    _check_n_modes(fe, args.n_modes)
    modes = modal_analysis(fe, args.n_modes)
    files = []
    if args.out:
        from .plots import plot_mode_shapes

        with StagedOutput(args.out, label="--out") as stage:
            files.append(plot_mode_shapes(modes, stage / "mode_shapes.png"))
            stage.publish()
        files = [stage.final(f) for f in files]
    if args.json:
        flex = modes.flexible_omega
        print(json_dumps({
            "model": str(arm.source),
            "name": arm.name,
            "elements": fe.n_elements,
            "frame": fe.frame,
            "n_dof": fe.n_dof,
            "rigid_modes": modes.n_rigid,
            "frequencies_rad_s": flex.tolist(),
            "frequencies_hz": (flex / (2 * np.pi)).tolist(),
            "files": [str(f) for f in files],
        }))
    else:
        print(modal_table(modes, args.n_modes or 10))
        for f in files:
            print(f"wrote {f}")
    return 0


def _scenario_run(arm: Arm, args: argparse.Namespace, progress: bool) -> tuple[FEModel, SimulationResult, str]:
    if not arm.scenarios:
        raise ModelFileError(f"{arm.source}: no [scenario.NAME] table: a simulation needs a torque scenario")
    name = args.scenario or next(iter(arm.scenarios))
    if name not in arm.scenarios:
        raise ModelFileError(
            f"{arm.source}: --scenario {name!r}: expected one of {', '.join(arm.scenarios)}"
        )
    sc = arm.scenarios[name]
    t_end = args.t_end if args.t_end is not None else sc.t_end
    dt = args.dt if args.dt is not None else sc.dt
    where = f"[scenario.{name}] "
    check_steps(t_end, dt, rows=len(PLANT_OUTPUTS) + 3, dt_name=_key("--dt", args.dt, where + "dt"),
                t_end_name=_key("--t-end", args.t_end, where + "t_end"))
    if dt > t_end:
        raise RequestError(f"{_key('--dt', args.dt, where + 'dt')} {dt:g}: expected dt <= t_end = {t_end:g} s")
    from .fe import assemble  # scipy: after the request is checked

    fe = assemble(arm)
    if getattr(args, "nonlinear", False):
        from .nonlinear import simulate_nonlinear

        return fe, simulate_nonlinear(fe, sc.torque, t_end, dt, progress=progress), name
    from .simulation import simulate

    return fe, simulate(fe, sc.torque, t_end, dt, progress=progress), name


def simulation_summary(result: SimulationResult, fe: FEModel, scenario: str) -> dict:
    """The ``--json`` summary of a simulation."""
    return {"scenario": scenario, "elements": fe.n_elements, "n_dof": fe.n_dof, **result.summary()}


def _write_simulation(fe: FEModel, result: SimulationResult, out: str) -> list[Path]:
    from .plots import plot_paper_figures

    with StagedOutput(out, label="--out") as stage:
        files = [write_csv(stage / "response.csv", result.table())]
        files += plot_paper_figures(result, stage.path, fe.arm.length, title=fe.arm.name).values()
        stage.publish()
    return [stage.final(f) for f in files]


def _simulation_unit(key: str) -> str:
    """The unit of a :func:`simulation_summary` entry, for the text output."""
    if key in ("t_end", "dt") or key.endswith("_s"):
        return " s"
    if key.startswith("tip_"):
        return " m"
    return " rad" if "angle" in key else ""


def cmd_simulate(args: argparse.Namespace) -> int:
    arm = _load(args)
    fe, result, name = _scenario_run(arm, args, progress=not args.json)
    files = _write_simulation(fe, result, args.out) if args.out else []
    summary = simulation_summary(result, fe, name)
    if args.json:
        summary["files"] = [str(f) for f in files]
        print(json_dumps(summary))
    else:
        linearity = summary.pop("linearity", None)
        for key, value in summary.items():
            print(f"{key:>22}: {_value(value)}{_simulation_unit(key)}")
        if linearity is not None:
            from .nonlinear import linearity_line

            print(linearity_line(linearity))
        for f in files:
            print(f"wrote {f}")
    return 0


def _check_n_modes(fe: FEModel, n_modes: int | None) -> None:
    n_max = fe.n_dof - 1
    if n_modes is not None and n_modes > n_max:
        raise RequestError(f"--n-modes {n_modes}: expected at most {n_max} (the flexible DOFs of this "
                         f"{fe.n_elements}-element model)")


def _plant_orders(fe: FEModel, n_modes: int | None) -> tuple[int, int]:
    _check_n_modes(fe, n_modes)
    return 4 if n_modes is None else n_modes, fe.n_dof - 1


def cmd_bode(args: argparse.Namespace) -> int:
    arm = _load(args)
    from .fe import assemble
    from .plots import plot_bode

    fe = assemble(arm)
    k, _ = _plant_orders(fe, args.n_modes)
    orders = sorted({1, max(1, k // 2), k})
    from .analysis import reduction_report

    report = reduction_report(fe, orders, outputs=[args.output], static_correction=args.static_correction)
    with StagedOutput(args.out, label="--out") as stage:
        path = stage.final(plot_bode(fe, args.output, stage / f"bode_{args.output}.png", orders=tuple(orders),
                                     static_correction=args.static_correction))
        stage.publish()
    lo, hi = report["band_rad_s"]
    print(f"reduced plants against the full FE model, torque -> {args.output}, {lo:.4g}..{hi:.4g} rad/s:")
    for k, entry in report["orders"].items():
        e = entry[args.output]
        print(f"  rigid + {k:>2} modes: peak error {e['peak_relative_error']:.3e}, H2 error {e['h2_relative_error']:.3e}"
              " (relative to the full model)")
    print(f"wrote {path}")
    return 0


def cmd_pzmap(args: argparse.Namespace) -> int:
    arm = _load(args)
    from .analysis import pole_zero_pairs  # scipy: after the model file is checked
    from .fe import assemble
    from .modal import modal_analysis

    fe = assemble(arm)
    k, _ = _plant_orders(fe, args.n_modes)
    modes = modal_analysis(fe, k)
    files = []
    if args.out:
        from .plant import plant
        from .plots import plot_pzmap

        sys = plant(fe, k, [args.output], modes=modes, static_correction=args.static_correction)
        summary = pole_zero_pairs(sys)
        with StagedOutput(args.out, label="--out") as stage:
            files.append(stage.final(plot_pzmap(sys, stage / f"pzmap_{args.output}.png", modes=modes)))
            stage.publish()
    else:  # the matrices alone: no python-control import without a figure
        from .plant import plant_matrices

        summary = pole_zero_pairs(plant_matrices(fe, k, [args.output], modes=modes,
                                                 static_correction=args.static_correction))
    if args.json:
        print(json_dumps({"output": args.output, "n_modes": k, "static_correction": args.static_correction,
                          **summary, "files": [str(f) for f in files]}))
    else:
        for kind in ("poles", "zeros"):
            print(f"{kind}:")
            for re, im in summary[kind]:
                print(f"  {re: .6g} {im:+.6g}j   |s| = {abs(complex(re, im)):.6g} rad/s")
        for f in files:
            print(f"wrote {f}")
    return 0


def control_spec(arm: Arm, args: argparse.Namespace) -> ControlSpec:
    """The [control.NAME] table asked for (or defaults), with command-line overrides."""
    if args.spec is not None:
        if args.spec not in arm.controls:
            raise ModelFileError(f"{arm.source}: --spec {args.spec!r}: expected one of "
                                 f"{', '.join(arm.controls) or '(no [control.NAME] tables)'}")
        spec = arm.controls[args.spec]
    elif args.design == "mpc" and not any(c.design == "mpc" for c in arm.controls.values()):
        # no [control.*] MPC table: the model's LQG gives the move, the sensors, the Kalman filter, the meshes
        spec = dataclasses.replace(arm.control("lqg"), name="mpc")
    else:
        spec = arm.control(args.design)
    changes = {"design": args.design}
    for key, value in (("target", args.target), ("t_end", args.t_end), ("sample_time", args.sample_time),
                       ("torque_max", args.torque_max), ("n_modes", args.n_modes)):
        if value is not None:
            changes[key] = value
    if args.sensors:
        if args.design == "lqr":
            raise RequestError(f"--sensors {' '.join(args.sensors)}: only for --design lqg or mpc (an LQR reads the "
                               "plant's modal states, not sensors)")
        changes["sensors"] = tuple(args.sensors)
    if args.design in ("lqr", "mpc") and spec.design == "lqg":
        # an LQG table's filter options mean nothing to state feedback or to the MPC's prediction model
        changes |= {"roll_off": None, "truncation_noise": None, "residual_modes": 0}
    if args.design == "mpc":
        changes["schedule"] = None  # one prediction model: an LQG table's payload schedule is not the MPC's
    if getattr(args, "schedule", None) is not None:
        if args.design == "mpc" and args.schedule:
            raise RequestError("--schedule: only for --design lqr or lqg (an MPC is not scheduled)")
        changes["schedule"] = args.schedule or None
    # the spillover and MPC options exist on `control` only (other commands reuse this function)
    for key in ("process_noise", "truncation_noise", "residual_modes", "verify_damping", "anti_windup", "horizon",
                "torque_rate_max", "tip_deflection_max", "move_blocks"):
        if getattr(args, key, None) is not None:
            changes[key] = getattr(args, key)
    order = getattr(args, "roll_off_order", None)
    if getattr(args, "roll_off", None) is not None:
        changes["roll_off"] = {"frequency": args.roll_off, "order": 2 if order is None else order}
    elif order is not None:
        if spec.roll_off is None:
            raise RequestError("--roll-off-order: expected --roll-off RAD_S too (the spec has no roll_off)")
        changes["roll_off"] = {**spec.roll_off, "order": order}
    where = f"[control.{spec.name}] "
    check_steps(changes.get("t_end", spec.t_end), spec.dt, rows=2 * len(PLANT_OUTPUTS) + 8, dt_name=where + "dt",
                t_end_name=_key("--t-end", args.t_end, where + "t_end"))
    return dataclasses.replace(spec, **changes)


def cmd_control(args: argparse.Namespace) -> int:
    if not args.certify and (args.workers is not None or args.scheduler is not None):
        raise RequestError(f"{'--workers' if args.workers is not None else '--scheduler'}: runs the certificate's "
                           "arms: expected --certify")
    _check_cluster_options(args)
    arm = _load(args)
    spec = control_spec(arm, args)
    if args.elements is not None:  # the command line's mesh wins over the spec's verify_elements
        spec = dataclasses.replace(spec, verify_elements=None)
    where = f"[control.{spec.name}] "
    if spec.design in ("lqg", "mpc"):
        from .design import sensor_names

        try:
            sensor_names(spec.sensors[0] if len(spec.sensors) == 1 else spec.sensors)
        except ValueError as exc:
            raise RequestError(f"--sensors: {exc}" if args.sensors else f"{arm.source}: {where}sensors: {exc}") from None
    # the mesh the design is made and verified on (workflows.verification_model, assembled once here: the
    # workflows are not imported before the checks, so a refusal stays quick); the study has its own meshes
    from .fe import assemble

    fe = assemble(arm if args.study else spec.verification_arm(arm))
    check_move_time(spec.target, spec.torque_max, fe.hub_axis_inertia, spec.t_end,
                    target_name=_key("--target", args.target, where + "target"),
                    torque_name=_key("--torque-max", args.torque_max, where + "torque_max"),
                    t_end_name=_key("--t-end", args.t_end, where + "t_end"))
    _check_n_modes(fe, spec.n_modes)
    if args.study:
        return _control_study(arm, spec, args)
    from .workflows import compare_move
    from .loop import loop_analysis

    ranges = None
    if args.certify:
        from .certify import check_ranges

        ranges = check_ranges(arm, _robust_ranges(args, spec))  # refused before the design is made
    comparison = compare_move(fe, spec, progress=not args.json, nonlinear=args.nonlinear)
    margins = loop_analysis(comparison.design)
    summary = comparison.summary(margins)
    if spec.schedule is not None:  # which payload's design ran here: the arm's nearest schedule point
        summary["schedule"] = {"payloads_kg": list(spec.schedule),
                               "designed_at_kg": spec.scheduled_arm(fe.arm).tip_mass, "arm_tip_mass_kg": fe.arm.tip_mass}
    certificate = None
    if ranges is not None:
        from .robust import certify_design

        # judged on the arm the spec declares, as the verdict above; each arm its own damping where it has one
        damping = spec.verify_damping if arm.damping.is_undamped else None
        certificate = certify_design(arm, comparison.design, ranges, damping=damping, workers=args.workers,
                                     scheduler=args.scheduler, progress=not args.json)
        summary["certificate"] = certificate.summary()
    files = _control_files(args.out, comparison, margins, certificate) if args.out else []
    summary["files"] = [str(f) for f in files]
    if args.json:
        print(json_dumps(summary))
    else:
        _print_control(comparison, summary, files)
    failed = summary["stability"] == "unstable" or (certificate is not None and certificate.stable_fraction < 1)
    return 1 if failed else 0


def _check_cluster_options(args: argparse.Namespace) -> None:
    """``--workers`` / ``--scheduler`` (sweep, control --certify), by sweep's rules, before the model is loaded."""
    if args.scheduler is not None and args.workers is not None:
        raise RequestError("--workers: caps the local cluster only; expected no --workers with --scheduler")
    from .sweep_cluster import check_scheduler, check_workers

    if args.scheduler is not None:
        check_scheduler(args.scheduler)
    elif args.workers:  # control --certify --workers 0: in this process
        check_workers(args.workers)


def _robust_ranges(args: argparse.Namespace, spec: ControlSpec) -> dict[str, tuple[float, float]]:
    """The box ``--certify`` checks: ``--robust KEY=LO:HI`` (repeatable), else the spec's ``robust`` table."""
    if not args.robust:
        if not spec.robust:
            raise RequestError(f"--certify: expected --robust KEY=LO:HI or a [control.{spec.name}] robust = "
                               '{ "arm.tip_mass" = [LO, HI] }')
        return dict(spec.robust)
    ranges = {}
    for text in args.robust:
        key, _, span = text.partition("=")
        fields = span.split(":")
        try:
            lo, hi = (float(v) for v in fields) if len(fields) == 2 else (None, None)
        except ValueError:
            lo = hi = None
        if lo is None or not (math.isfinite(lo) and math.isfinite(hi)):
            raise RequestError(f"--robust {text!r:.80}: expected KEY=LO:HI with finite numbers, e.g. arm.tip_mass=0:1.2")
        if lo > hi:
            raise RequestError(f"--robust {text!r:.80}: LO = {lo:g} > HI = {hi:g}: expected LO <= HI")
        if key in ranges:
            raise RequestError(f"--robust {key}: given twice: expected each key once")
        ranges[key] = (lo, hi)
    return ranges


def _control_files(out: str, comparison, margins, certificate) -> list[Path]:
    """``control --out``: the run's CSV and figures (and the certificate's), published whole."""
    from .plots import plot_move_comparison, plot_sensitivity  # matplotlib only when figures are written

    with StagedOutput(out, label="--out") as stage:
        estimates = {f"{k}_estimate": v for k, v in comparison.estimates.items()}
        files = [write_csv(stage / "response.csv", {**comparison.closed_loop.table(), **estimates}),
                 plot_move_comparison(comparison, stage / "comparison.png"),
                 plot_sensitivity(margins, stage / "sensitivity.png", title=comparison.design.spec.design.upper())]
        if certificate is not None:
            from .report import write_certificate

            files += write_certificate(certificate, stage)
        stage.publish()
    return [stage.final(f) for f in files]


def _print_control(comparison, summary: dict, files: list[Path]) -> None:
    spec = comparison.design.spec
    print(f"{spec.design.upper()} on rigid + {comparison.design.plant.nstates // 2 - 1} modes, "
          f"sensors {', '.join(comparison.design.sensors) if spec.design != 'lqr' else '(modal states)'}, "
          f"{1 / spec.sample_time:g} Hz, verified on {comparison.elements} elements; {stability_line(summary)}")
    if "schedule" in summary:
        s = summary["schedule"]
        print(f"scheduled on {len(s['payloads_kg'])} payloads ({s['payloads_kg'][0]:g}..{s['payloads_kg'][-1]:g} kg): "
              f"the arm's tip mass {s['arm_tip_mass_kg']:g} kg runs the design of {s['designed_at_kg']:g} kg")
    for key in summary["closed_loop"]:
        print(f"{key:>24}: open loop {_value(summary['open_loop'][key])}  closed loop {_value(summary['closed_loop'][key])}")
    reduction = summary["vibration_reduction"]
    change = ("none open loop" if reduction is None else f"reduced {reduction:.3g}x" if reduction >= 1
              else f"{1 / reduction:.3g}x the open loop's (increased)")
    print(f"residual vibration {change}"
          f"; at the plant input: gain margin {_num(summary['gain_margin'])}, phase margin "
          f"{_num(summary['phase_margin_deg'])} deg, max |S| {_num(summary['peak_sensitivity'])}")
    if "linearity" in summary:
        from .nonlinear import linearity_line

        print(f"closed loop {linearity_line(summary['linearity'])}")
        print(f"open loop {linearity_line(summary['open_loop_linearity'])}")
    if "certificate" in summary:
        print(certificate_lines(summary["certificate"]))
    for f in files:
        print(f"wrote {f}")


def certificate_lines(c: dict) -> str:
    """A certificate (:meth:`flexctrl.Certificate.summary`) in words."""
    box = ", ".join(f"{k} {lo:g}..{hi:g}" for k, (lo, hi) in c["ranges"].items())
    w = c["worst"]
    worst = ", ".join(f"{k} = {v:.4g}" for k, v in w["values"].items())
    from .report import held_text

    holds = "; ".join(f"{k}: " + " / ".join(held_text(v, c, k, i) for i, v in enumerate(sides))
                      for k, sides in c["holds_to"].items())
    if c.get("schedule") is not None:  # each arm ran its own payload's design, the heaviest beyond the schedule
        holds += f" (scheduled on {len(c['schedule'])} payloads, {c['schedule'][0]:g}..{c['schedule'][-1]:g} kg)"
    damping = "each arm's own damping" if c["damping"] is None else f"{100 * c['damping']:.3g} % modal damping"
    on = f" on {c['workers']} Dask workers" if c.get("workers") else ""
    return (f"certificate over {box} ({c['n_arms']} arms, {c['elements']} elements, {damping}): "
            f"{100 * c['stable_fraction']:.1f} % stable; worst arm {worst}: {w['stability']}, max |z| = "
            f"{w['max_abs_z']:.6f}, undamped zeta* {_num(w['damping_margin'])}\n"
            f"  outside the box: {holds}\n"
            f"  residual vibration at most {_num(c['vibration_vs_redesign_max'])}x a per-arm redesign's, and below "
            f"the rigid bang-bang's by a factor of at least {_num(c['bangbang_vs_vibration_min'])}"
            f"{' (under 1: above it on some arm)' if (c['bangbang_vs_vibration_min'] or 1) < 1 else ''}; gain margin >= "
            f"{_num(c['gain_margin_min'])}, phase margin >= {_num(c['phase_margin_min_deg'])} deg "
            f"({c['wall_time_s']:.1f} s{on})")


def _control_study(arm: Arm, spec: ControlSpec, args: argparse.Namespace) -> int:
    """``control --study``: the truncation study of the spec, printed, plotted with ``--out``."""
    from . import truncation

    study = truncation.truncation_study(arm, spec, elements=truncation.STUDY_ELEMENTS, n_modes=truncation.STUDY_MODES,
                                        progress=not args.json)
    files = []
    if args.out:
        from .plots import plot_truncation_study

        with StagedOutput(args.out, label="--out") as stage:
            files.append(plot_truncation_study(study, stage / "truncation_study.png"))
            stage.publish()
        files = [stage.final(f) for f in files]
    if args.json:
        print(json_dumps({**study.summary(), "files": [str(f) for f in files]}))
    else:
        print(study.table())
        print(f"({study.wall_time_s:.1f} s)")
        for f in files:
            print(f"wrote {f}")
    return 0


def stability_line(summary: dict) -> str:
    """The full-order verdict and damping margin of a ``control`` summary, in words."""
    worst = summary["unstable_modes"][0] if summary["unstable_modes"] else None
    verdict = {
        "stable": "stable",
        "marginal": f"marginally stable ({summary['marginal_modes']} undamped modes the loop does not touch)",
        "unstable": "UNSTABLE" + (f" (worst mode {worst['omega_rad_s']:.5g} rad/s, |z| = {worst['abs_z']:.6f})"
                                  if worst else ""),
    }[summary["stability"]]
    zeta = summary["damping_margin"]
    declared = summary.get("verify_damping")
    from .stability import ZETA_FLOOR

    if zeta is None:
        margin = "no modal damping up to 0.5 makes the undamped loop stable: NOT spillover-robust"
    else:
        robust = "spillover-robust" if summary["spillover_robust"] else "NOT spillover-robust"
        # at the floor the bisection stopped: the loop is stable with that much, and needs at most it
        needs = f"<= {ZETA_FLOOR:.3g}, the least resolved" if zeta <= ZETA_FLOOR else f">= {zeta:.3g}"
        if declared is None:
            margin = f"damping margin zeta* {'<=' if zeta <= ZETA_FLOOR else '='} {zeta:.3g} ({robust}, threshold 1e-4)"
        elif zeta == 0:
            margin = "undamped it is not unstable either (zeta* = 0)"
        else:
            margin = f"undamped it needs zeta {needs} ({robust}, threshold 1e-4)"
    arm = "" if declared is None else f" with the declared {100 * declared:.3g} % modal damping"
    return f"full-order closed loop {verdict}{arm}, max |z| = {_pole_radius(summary['max_pole_abs'])}; {margin}"


def _pole_radius(r: float) -> str:
    """``|z|`` with the digits that tell it from 1 (six at least: 1.000000 says nothing of a loop at 1 - 1e-8)."""
    gap = abs(1.0 - r)
    digits = 6 if gap == 0 or gap >= 1e-5 else min(15, 1 - math.floor(math.log10(gap)))  # 2 digits of the gap
    return f"{r:.{digits}f}"


def plan_options(fe: FEModel, args: argparse.Namespace, torque_max: float) -> dict:
    """Keyword arguments of :func:`flexctrl.plan_move` from the ``plan`` options, with the plan's torque bound."""
    # minimum time: the free-time problem's exact flows oscillate in T, so fewer modes keep IPOPT fast
    # and out of local minima; fixed time: up to 8 modes, so mesh modes are left at rest too
    default_modes = 4 if args.min_time else 8
    _check_n_modes(fe, args.n_modes)
    n_modes = args.n_modes if args.n_modes is not None else min(default_modes, fe.n_dof - 1)
    check_intervals(args.intervals, 2 * (n_modes + 1), free_time=args.min_time, name="--intervals",
                    n_modes_name="--n-modes")
    options = {"torque_max": torque_max, "torque_rate_max": args.torque_rate_max, "n_modes": n_modes,
               "intervals": args.intervals}
    if args.min_time:
        return {"final_time": None, "objective": {"time": 1.0, "energy": 1e-3}, **options}
    return {"final_time": args.time, **options}


def _check_plan_request(fe: FEModel, args: argparse.Namespace, modes: ModalResult) -> None:
    """A plan the rigid arm already rules out, or whose replay would not fit the work budget, is refused before
    CasADi is imported, naming the options."""
    if args.time is not None:
        check_move_time(args.angle, args.torque_max, fe.hub_axis_inertia, args.time, target_name="--angle",
                        torque_name="--torque-max", t_end_name="--time")
    duration = args.time if args.time is not None else rigid_move_time(args.angle, fe.hub_axis_inertia, args.torque_max)
    check_replay(duration, modes.flexible_omega[0], duration_name=f"--time {args.time:g}" if args.time is not None
                 else f"--angle {args.angle:g} with --torque-max {args.torque_max:g} (at least the rigid bang-bang)")


def _plan_nonlinear_run(fe: FEModel, args: argparse.Namespace, modes: ModalResult):
    """``plan --model nonlinear``: planned on the nonlinear arm, every move replayed on the referee."""
    if args.verify_damping is not None:
        raise RequestError("--verify-damping: not offered with --model nonlinear (its plan and replays run on the "
                           "model file's arm, with the model file's damping)")
    _check_n_modes(fe, args.n_modes)
    from .nl_planner import DEFAULT_MODES

    n_modes = args.n_modes if args.n_modes is not None else min(DEFAULT_MODES, fe.n_dof - 1)
    # the same work budget and end-condition count as the linear plan's, before anything is solved
    check_intervals(args.intervals, 2 * (n_modes + 1), free_time=args.min_time, name="--intervals",
                    n_modes_name="--n-modes")
    _check_plan_request(fe, args, modes)
    from .workflows import plan_nonlinear_and_replay  # CasADi: after the checks

    if not args.json:  # one IPOPT solve and six referee replays, with nothing to show between: say so first
        print(f"plan: optimising on the geometrically exact arm (rigid + {n_modes} assumed modes), then every move "
              "replayed on the nonlinear referee; this takes a minute or more", file=sys.stderr, flush=True)
    return plan_nonlinear_and_replay(fe, args.angle, final_time=args.time, torque_max=args.torque_max,
                                     torque_rate_max=args.torque_rate_max, intervals=args.intervals,
                                     n_modes=n_modes), None


def cmd_plan(args: argparse.Namespace) -> int:
    if args.time is None and not args.min_time:
        raise RequestError("plan: expected --time S or --min-time")
    arm = _load(args)
    from .fe import assemble  # scipy: after the model file is checked
    from .modal import modal_analysis

    fe = assemble(arm)
    modes = modal_analysis(fe, method="dense")
    if args.plan_model == "nonlinear":
        run, judged = _plan_nonlinear_run(fe, args, modes)
    else:
        options = plan_options(fe, args, args.torque_max)
        _check_plan_request(fe, args, modes)
        from .workflows import plan_and_replay  # CasADi, python-control: after the checks

        declared = declared_damping(fe.arm, args.verify_damping)  # the arm the replays are judged on
        judged = None if declared is fe.arm else assemble(declared)
        from .planner import AliasedIntervals

        try:
            run = plan_and_replay(fe, args.angle, modes=modes, nonlinear=args.nonlinear, judged=judged, **options)
        except AliasedIntervals as exc:
            raise _as_options(exc, {"intervals = ": "--intervals ", "intervals >= ": "--intervals >= ",
                                    "n_modes <= ": "--n-modes <= "}) from None
    plan, replay, runs = run.plan, run.replay, run.runs
    files = []
    if args.out and plan.status == "optimal":
        from .plots import plot_plan_replays

        with StagedOutput(args.out, label="--out") as stage:
            files.append(write_csv(stage / "plan.csv", plan.table()))
            files.append(plot_plan_replays(fe, plan, args.angle, stage / "plan_comparison.png", runs))
            stage.publish()
        files = [stage.final(f) for f in files]
    summary = {**plan.summary(), "replay": replay, "verify_damping": None if judged is None else args.verify_damping}
    if replay and "plan_model_error" in replay and args.plan_model != "nonlinear":
        from .workflows import PAYLOAD_ERROR_KG

        summary["model_error"] = {"tip_mass_added_kg": PAYLOAD_ERROR_KG}
    summary["files"] = [str(f) for f in files]
    if args.json:
        print(json_dumps(summary))
    else:
        print(f"plan: {plan.status} ({plan.solver_status}), T = {plan.final_time_s:.4f} s, "
              f"{plan.iterations} {'QP' if plan.solver_status.startswith('QP') else 'IPOPT'} iterations in "
              f"{plan.solve_time_s:.3f} s, peak torque "
              f"{summary['torque_peak_nm']:.4g} N m")
        if plan.message:
            print(f"  {plan.message}")
        if summary.get("reduction_error"):
            err, p = summary["reduction_error"], summary["planning"]
            print(f"  planned on rigid + {p['n_modes']} assumed modes of {p['elements']} elements (exact kinematics): "
                  f"{err['tip_position_max_m']:.3g} m from the referee's tip on this torque (elastic tip motion "
                  f"{err['elastic_tip_peak_m']:.3g} m)")
        if summary.get("model_error"):
            print(f"  plan_model_error and plan_lqr run on the arm with an unplanned "
                  f"{summary['model_error']['tip_mass_added_kg']:g} kg at the tip (the model error they test)")
        for name, m in (replay or {}).items():
            if m.get("stability") == "unstable":
                worst = m["unstable_modes"][0] if m["unstable_modes"] else None
                print(f"  {name:>16}: tracking loop UNSTABLE on the full model"
                      + (f" (worst mode {worst['omega_rad_s']:.5g} rad/s, |z| = {worst['abs_z']:.6f})" if worst else "")
                      + ": not replayed")
            elif m.get("diverged"):
                print(f"  {name:>16}: replay DIVERGED" + (f" (tracking loop {m['stability']} by its eigenvalues)"
                                                          if "stability" in m else " (the referee could not follow)"))
            else:
                print(f"  {name:>16}: residual tip rms {m['residual_tip_rms_m']:.3e} m, peak {m['residual_tip_peak_m']:.3e}"
                      f" m, final hub {m['final_hub_angle_rad']:.6f} rad (move {m['move_time_s']:.3f} s)"
                      + (f", tracking loop {m['stability']}" if "stability" in m else ""))
                if "linearity" in m:
                    from .nonlinear import linearity_line

                    print(f"  {'':>16}  {linearity_line(m['linearity'])}")
        for f in files:
            print(f"wrote {f}")
    return 1 if run.failed else 0


def _sweep_samples(args: argparse.Namespace):
    """The ``--vary`` specs and how they sample: parsed before anything starts."""
    from .sweep_grammar import parse_vary  # light: the refusals before anything heavy is imported

    if not args.vary:
        raise RequestError("sweep: expected at least one --vary KEY=LO:HI:N (grid) or KEY=normal:MEAN:STD (Monte Carlo)")
    varies = [parse_vary(text) for text in args.vary]
    grids = [v for v in varies if v.is_grid]
    if args.samples is None:
        if len(grids) < len(varies):
            other = next(v for v in varies if not v.is_grid)
            raise RequestError(f"--vary {other.key}={other.kind}:...: a distribution: expected --samples N (Monte Carlo)")
        kind = "grid"
    else:
        if grids:
            raise RequestError(f"--vary {grids[0].key}=LO:HI:N: a grid: with --samples N (Monte Carlo) expected "
                             "KEY=normal:MEAN:STD or KEY=uniform:LO:HI")
        kind = "monte_carlo"
    if args.design == "plan" and args.time is None and not args.min_time:
        raise RequestError("sweep --design plan: expected --time S or --min-time")
    _check_cluster_options(args)  # before the model is loaded and the design made
    return varies, kind


def cmd_sweep(args: argparse.Namespace) -> int:
    from ._io import write_text
    from .sweep_grammar import check_varies, grid_samples, monte_carlo_samples

    varies, kind = _sweep_samples(args)
    arm = _load(args)
    spec = None if args.design == "plan" else control_spec(arm, args)
    if spec is not None and args.elements is not None:  # as for control: the command line's mesh wins
        spec = dataclasses.replace(spec, verify_elements=None)
    check_varies(arm, spec, varies)
    samples = grid_samples(varies) if kind == "grid" else monte_carlo_samples(varies, args.samples, args.seed)
    from .plots import plot_sweep  # python-control, matplotlib, Dask: after the request is checked
    from .sweep import make_setup, run_sweep

    if args.design == "plan":
        from .fe import assemble

        torque_max = PLAN_TORQUE_MAX if args.torque_max is None else args.torque_max
        setup = make_setup(arm, "plan", angle=args.angle, plan_options=plan_options(assemble(arm), args, torque_max),
                           replay_t_end=args.t_end, redesign=args.redesign, nonlinear=args.nonlinear)
    else:
        setup = make_setup(arm, args.design, spec=spec, redesign=args.redesign, nonlinear=args.nonlinear)
    out = Path(args.out)
    result = run_sweep(setup, samples, out, kind=kind, scheduler=args.scheduler, workers=args.workers,
                       resume=args.resume, batch_size=args.batch_size)
    summary = result.summary()
    # the damping the arms were judged on, where the spec declared one and the model file has none
    summary["verify_damping"] = (spec.verify_damping if spec is not None and arm.damping.is_undamped else None)
    summary["files"] = [str(result.csv_path), str(out / "sweep.png"), str(out / "summary.json")]
    # sweep.csv stays where it is (the resume point); the figure and summary are published whole
    with StagedOutput(out, label="--out") as stage:
        plot_sweep(result, stage / "sweep.png")
        write_text(stage / "summary.json", json_dumps(summary, indent=1))
        stage.publish()
    n_samples, n_failed = summary["n_samples"], summary["n_failed"]
    # every row failed: no verdict was reached on any arm (not 1, a failed verdict, nor 0), though the request
    # passed every check before the work started (not 2): an internal failure, the rows say what it was
    code = EXIT_INTERNAL if n_samples and n_failed == n_samples else 0
    if args.json:
        print(json_dumps(summary))
        return code
    how = ("designed per sample" if args.redesign else
           f"scheduled on {len(spec.schedule)} payloads (each sample runs its payload's design)"
           if spec is not None and spec.schedule is not None else "designed once on the nominal model")
    arms = "perturbed nonlinear arms" if args.nonlinear else "perturbed full models"
    print(f"{args.design.upper()} {how}, checked on {n_samples} {arms} "
          f"({'grid' if kind == 'grid' else 'Monte Carlo'} over {', '.join(result.keys)}), {summary['computed']} "
          f"computed on {summary['workers']} workers ({summary['scheduler']}) in {summary['wall_time_s']:.1f} s")
    if code:
        print(f"0 of {n_samples} ran; {n_failed} failed: {summary['first_failure']}")
    else:
        if summary["stable_fraction"] is not None:
            lo, hi = summary["stable_fraction_ci95"]
            print(f"not unstable: {summary['n_stable']} of {summary['n_judged']} that ran "
                  f"({100 * summary['stable_fraction']:.1f} %, 95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)")
        if n_failed:
            print(f"failed: {n_failed} of {n_samples} samples, left out of the fraction unless found unstable "
                  f"(first: {summary['first_failure']}; all reasons in the CSV)")
        if summary["n_unsettled"]:
            print(f"not settled: {summary['n_unsettled']} of {n_samples - n_failed} moves still outside their "
                  "settling band at the end of the run (settling_time_s inf in the CSV)")
    worst = summary["worst"]
    if worst is not None:
        values = ", ".join(f"{k} = {v:.6g}" for k, v in worst["values"].items())
        m = worst["metrics"]
        verdict = f"{m['stability']}, max |z| = {m['max_abs_z']:.6g}, " if m["stability"] else ""
        rms = "not measured" if m["residual_tip_rms_m"] is None else f"{m['residual_tip_rms_m']:.3e} m"
        print(f"worst: sample {worst['sample']} ({values}): {verdict}residual tip RMS {rms}")
    for f in summary["files"]:
        print(f"wrote {f}")
    return code


def export_spec(arm: Arm, name: str) -> ControlSpec:
    """``export --design NAME``: the ``[control.NAME]`` table, or the defaults of ``lqr`` / ``lqg``."""
    if name in arm.controls:
        return arm.controls[name]
    if name in ("lqr", "lqg"):
        return arm.control(name)
    raise ModelFileError(f"{arm.source}: --design {name!r}: expected a [control.NAME] of this model "
                         f"({', '.join(arm.controls) or 'none'}) or lqr / lqg")


def cmd_export(args: argparse.Namespace) -> int:
    arm = _load(args)
    spec = export_spec(arm, args.design)
    from .workflows import export_design

    run = export_design(arm, spec, args.out, label="--out")
    sensors = [n for n in run.design.controller.input_labels if n != "target"]
    n_states = run.design.plant.nstates if spec.design == "mpc" else run.design.controller.nstates
    summary = {"name": spec.name, "design": spec.design, "sample_time_s": spec.sample_time,
               "torque_max_nm": spec.torque_max, "n_states": n_states, "not_exported": run.note,
               "sensors": sensors, "samples": int(run.closed_loop.t_sample.size), "files": [str(f) for f in run.files]}
    if args.json:
        print(json_dumps(summary))
        return 0
    print(f"{spec.name}: {spec.design.upper()} at {1 / spec.sample_time:g} Hz, {summary['n_states']} states, "
          f"y[] = {', '.join(sensors)}; |torque| <= {spec.torque_max:g} N m; test vectors from "
          f"{summary['samples']} samples of the closed-loop move")
    for f in run.files:
        print(f"wrote {f}")
    if run.note:
        print(f"not exported: {run.note}")
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    """``identify``: the model's parameters fitted to a measured record, with their uncertainty."""
    from .measurements import read_measurements

    if args.bootstrap < 0 or 0 < args.bootstrap < 10:
        raise RequestError(f"--bootstrap {args.bootstrap}: expected 0 (none) or at least 10 replicates")
    arm = _load(args)
    data = read_measurements(args.data)
    from .identify import identify  # scipy.optimize, python-control: after the record is read

    fit = tuple(args.fit) if args.fit else ("arm.youngs_modulus", "arm.tip_mass", "damping.modal_ratio")
    def starting() -> None:  # a long record is a long fit, with nothing to show until it ends
        if not args.json:
            print(f"identify: fitting {', '.join(fit)} to {args.data} ({data.torque[0].size} torque samples"
                  f"{', ' + str(args.bootstrap) + ' bootstrap replicates' if args.bootstrap else ''})",
                  file=sys.stderr, flush=True)

    if args.out:  # the folder and the model's tables checked before the fit, the files published after it
        model_text = _model_text(arm)  # read once: the tables it names and the updated copy come from one text
        tables = _torque_files(model_text)
        with StagedOutput(args.out, label="--out") as stage:
            starting()
            result = identify(arm, data, fit=fit, bootstrap=args.bootstrap, torque_hold=args.torque_hold)
            files = _identify_files(stage, args, arm, model_text, result, tables)
            stage.publish()
        files = [stage.final(f) for f in files]
    else:
        starting()
        result, files = identify(arm, data, fit=fit, bootstrap=args.bootstrap, torque_hold=args.torque_hold), []
    summary = {"model": str(arm.source), "data": str(args.data), "elements": arm.elements, **result.summary()}
    summary["files"] = [str(f) for f in files]
    if args.json:
        print(json_dumps(summary))
        return 0
    print(f"{arm.name}: {', '.join(fit)} fitted to {args.data} ({arm.elements} elements, torque read "
          f"{result.torque_hold}, {result.wall_time_s:.1f} s)")
    for key, p in summary["parameters"].items():
        lo, hi = p["ci95"]
        route, boot = summary["frequency_route"].get(key), p["bootstrap_std"]
        boot = boot if boot is not None and math.isfinite(boot) else None  # none with --bootstrap 0
        print(f"  {key:>24} = {p['value']:.6g} +- {p['std']:.2g} (95 %: {lo:.6g} .. {hi:.6g}; "
              f"bootstrap std {_num(boot)}; frequency route {_num(route)})")
    from .identify import modes_table

    print(f"  {'mode':>4} {'before [rad/s]':>15} {'after [rad/s]':>15} {'change':>9} {'free decay':>12} "
          f"{'zeta after':>11} {'zeta decay':>11}")
    table = modes_table(result)
    for k in range(table["mode"].size):
        print(f"  {k + 1:>4} {table['before_rad_s'][k]:>15.6g} {table['after_rad_s'][k]:>15.6g} "
              f"{100 * table['change'][k]:>+8.3f}% {table['measured_rad_s'][k]:>12.6g} "
              f"{table['zeta_after'][k]:>11.4g} {table['zeta_measured'][k]:>11.4g}")
    print("  fit rms: " + ", ".join(f"{k} {v:.3g}" for k, v in summary["fit_rms"].items()))
    if summary["robust_option"]:
        print(f"  robust range (95 % intervals): flexctrl control MODEL --certify {summary['robust_option']}")
    for w in summary["warnings"]:
        print(f"  warning: {w}")
    for d in summary["disagreements"]:
        print(f"  the routes disagree: {d}")
    for f in files:
        print(f"wrote {f}")
    return 0


def _add_identify_options(p: argparse.ArgumentParser) -> None:
    """``identify``'s own options (beside the shared ones)."""
    p.add_argument("--bootstrap", type=int, default=30, metavar="N",
                   help="residual-bootstrap refits that check the standard errors (0: none; default 30)")
    p.add_argument("--torque-hold", choices=("auto", "zoh", "linear"), default="auto",
                   help="the torque between its samples: zoh, held (an amplifier's command), linear (a sampled "
                        "continuous torque) or auto (default: linear for flexctrl simulate's own CSV, else zoh)")


def _identify_files(stage: StagedOutput, args: argparse.Namespace, arm: Arm, model_text: str, result,
                    tables: list[str]) -> list[Path]:
    """``identify --out``: the updated model.toml, the residual plot, the modes table and the torque tables."""
    from ._io import atomic_write, read_confined_file, write_text
    from .identify import modes_table, updated_model_text
    from .limits import MAX_DATA_BYTES
    from .plots import plot_identification

    text = updated_model_text(model_text, arm, result, source=str(args.data))
    files = [write_text(stage / "model.toml", text),
             plot_identification(result, stage / "residuals.png"),
             write_csv(stage / "modes.csv", modes_table(result))]
    for name in tables:  # the torque tables it names, beside it, so that it loads from there
        _, table = read_confined_file(Path(arm.source).parent, name, MAX_DATA_BYTES)
        files.append(atomic_write(stage / name, lambda tmp, table=table: Path(tmp).write_bytes(table)))
    return files


def _model_text(arm: Arm) -> str:
    from ._io import read_regular_file
    from .limits import MAX_MODEL_BYTES

    raw = read_regular_file(arm.source, MAX_MODEL_BYTES)  # the file load_arm has just read and accepted
    return raw.decode("utf-8").replace("\r\n", "\n").replace("\r", "\n")


def _torque_files(model_text: str) -> list[str]:
    """The ``torque.file`` names of the model's scenarios (each a name inside the model's folder)."""
    import tomllib

    scenarios = tomllib.loads(model_text).get("scenario", {}).values()
    names = {s.get("torque", {}).get("file") for s in scenarios}
    names.discard(None)
    for name in names:
        if Path(name).name != name:
            raise RequestError(f"--out: the model's torque table {name!r} is in a subfolder: the updated "
                               "model.toml is written only beside torque tables named by file name alone")
    return sorted(names)


def cmd_demo(args: argparse.Namespace) -> int:
    from .report import run_demo

    model = args.model if args.model is not None else bundled_model()
    summary = run_demo(model, args.out, label="--out", certify=args.certify)
    m = summary["modes"]
    print(f"{summary['name']}: {summary['elements']} elements, {summary['n_dof']} DOFs")
    print(f"{'mode':>4} {'omega [rad/s]':>15} {'closed form':>15} {'rel. error':>11}")
    for k, w in enumerate(m["frequencies_rad_s"]):
        exact = m["closed_form_rad_s"][k] if m["closed_form_rad_s"] else None
        print(f"{k + 1:>4} {w:>15.6f} " + (f"{exact:>15.6f} {w / exact - 1:>11.2e}" if exact else ""))
    sim = summary.get("simulation")
    if sim:
        print(f"open loop ({sim['scenario']}): {sim['steps']} Newmark steps in {sim['wall_time_s']:.3f} s; "
              f"tip final {sim['tip_position_final']:.4e} m, rigid arm {sim['rigid_angle_final']:.4e} rad")
    for design, c in summary["control"].items():
        print(f"{design.upper()}: {stability_line(c)}; residual vibration {_num(c['vibration_reduction'])}x below "
              "the rigid bang-bang")
    plan = summary["plan"]
    print(f"plan: {plan['status']}, T = {plan['final_time_s']:.3f} s, solved in {plan['solve_time_s']:.3f} s")
    study = summary.get("linearity")
    if study:
        where = ("valid at every torque tried" if study["first_invalid_torque_nm"] is None else
                 f"stops being true from {study['first_invalid_torque_nm']:g} N m "
                 f"(peak rate {study['first_invalid_rate_rad_s']:.3g} rad/s)")
        print(f"large motion: the linear model {where} against the nonlinear arm ({study['wall_time_s']:.1f} s)")
    if "certificate" in summary:
        print(certificate_lines(summary["certificate"]))
    print(f"report: {Path(args.out) / 'report.html'} ({summary['wall_time_s']:.1f} s)")
    if "certificate" in summary and summary["certificate"]["stable_fraction"] < 1:
        return 1  # as control --certify: a certificate with an arm that is not stable is a failed verdict
    return 0


class _Parser(argparse.ArgumentParser):
    """An argument parser whose refusals are one line, ``flexctrl: error: …``, like every other refusal."""

    def error(self, message: str):
        command = self.prog.removeprefix("flexctrl").strip()
        where = f"{command}: " if command else ""
        self.exit(2, f"flexctrl: error: {where}{message} (see flexctrl {command + ' ' if command else ''}--help)\n")


#: Where a command's files go when ``--out`` is not given: the commands whose result *is* files write to
#: ``flexctrl-COMMAND``; every other command writes files only when asked.
FILE_COMMANDS = ("demo", "bode", "sweep", "export")


def _add_model(p: argparse.ArgumentParser, *, optional: bool = False) -> None:
    if optional:
        p.add_argument("model", nargs="?", type=Path, help="model file (default: the bundled paper's arm)")
    else:
        p.add_argument("model", type=Path, help="model file (TOML)")


def _add_out(p: argparse.ArgumentParser, command: str, files: str) -> None:
    """``--out DIR``, one rule for every command (:data:`FILE_COMMANDS`)."""
    if command in FILE_COMMANDS:
        p.add_argument("--out", default=f"flexctrl-{command}", help=f"folder for {files} (default: flexctrl-{command})")
    else:
        p.add_argument("--out", help=f"folder for {files} (nothing is written without it)")


#: The options several commands share, declared once: name -> (flag, argparse keywords).
_SHARED = {
    "elements": ("--elements", dict(type=_positive_int, help="override [mesh] elements")),
    "json": ("--json", dict(action="store_true", help="print one JSON object")),
    "n_modes": ("--n-modes", dict(type=_positive_int, help="flexible modes (the rigid mode is always in)")),
    "nonlinear": ("--nonlinear", dict(action="store_true",
                                      help="run on the geometrically nonlinear arm and judge the linear model")),
}


def _add_shared(p: argparse.ArgumentParser, *names: str, **helps: str) -> None:
    """Add shared options by name; a keyword gives one of them a command's own help text."""
    for name in names:
        flag, kwargs = _SHARED[name]
        p.add_argument(flag, **{**kwargs, **({"help": helps[name]} if name in helps else {})})


def _add_control_options(p: argparse.ArgumentParser) -> None:
    """The design and move options of ``control`` (also ``sweep``'s)."""
    p.add_argument("--spec", help="[control.NAME] table to start from (default: the first with this design)")
    p.add_argument("--target", type=float, help="target hub angle [rad]")
    p.add_argument("--t-end", type=_positive_float, help="simulated time of the move [s]")
    p.add_argument("--sensors", nargs="+", help="sensor set (encoder, encoder+strain, encoder+accelerometer) or outputs")
    p.add_argument("--sample-time", type=_positive_float, help="controller period [s]")
    p.add_argument("--torque-max", type=_positive_float, help="actuator limit [N m]")
    _add_shared(p, "n_modes", n_modes="flexible modes in the design plant")
    p.add_argument("--process-noise", type=_positive_float, help="Kalman disturbance-torque variance [(N m)^2]")
    p.add_argument("--roll-off", type=_positive_float, metavar="RAD_S",
                   help="LQG: Butterworth low-pass at the controller output, corner [rad/s], in the design plant")
    p.add_argument("--roll-off-order", type=_positive_int, metavar="N", help="order of --roll-off (default 2)")
    p.add_argument("--truncation-noise", type=_positive_float, metavar="ZETA",
                   help="LQG: treat the truncated modes (damping ratio ZETA) as Kalman sensor noise")
    p.add_argument("--residual-modes", type=_non_negative_int, metavar="N",
                   help="LQG: modes the observer tracks but the regulator ignores (residual-mode filter)")
    p.add_argument("--verify-damping", type=_damping_ratio, metavar="ZETA",
                   help="modal damping ratio of the arm the verdict is judged on, where the model has no [damping] "
                        "(real links: 1e-3 to 1e-2); the damping margin stays the undamped arm's")
    p.add_argument("--anti-windup", type=_positive_float, metavar="RATE",
                   help="back-calculation tracking rate [1/s] on the integral action")
    p.add_argument("--schedule", type=_schedule_list, metavar="KG,KG,...|none",
                   help="gain scheduling on the known payload: design on these tip masses, run the nearest one's "
                        "(none: one design on the arm as given); overrides the spec's schedule")


def _add_mpc_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--horizon", type=_positive_int, help="MPC: prediction horizon [samples] (default 50)")
    p.add_argument("--torque-rate-max", type=_positive_float, help="MPC: hard torque-rate bound [N m/s]")
    p.add_argument("--tip-deflection-max", type=_positive_float, help="MPC: soft tip-deflection bound [m]")
    p.add_argument("--move-blocks", type=_block_list, metavar="M1,M2,...",
                   help="MPC: move blocking, the torque held over blocks of these many samples (a last block fills "
                        "the horizon)")


def _add_plan_options(p: argparse.ArgumentParser) -> None:
    """The planning options of ``plan`` (also ``sweep --design plan``'s)."""
    group = p.add_mutually_exclusive_group()
    group.add_argument("--time", type=_positive_float, help="move duration [s] (minimum-energy plan)")
    group.add_argument("--min-time", action="store_true", help="minimum-time plan")
    p.add_argument("--torque-rate-max", type=_positive_float, help="torque-rate bound [N m/s]")
    p.add_argument("--intervals", type=_positive_int, default=200, help="held-torque intervals (default 200)")


def _add_debug(p: argparse.ArgumentParser, *, top: bool = False) -> None:
    # after the command too; SUPPRESS keeps a command's default from hiding `flexctrl --debug COMMAND`
    p.add_argument("--debug", action="store_true", default=False if top else argparse.SUPPRESS,
                   help="print the traceback of an internal error (also FLEXCTRL_DEBUG=1)")


def _add_cluster_options(p: argparse.ArgumentParser, what: str, workers_type, default: str) -> None:
    """``--scheduler ADDR`` / ``--workers N``: where a sweep's samples (or a certificate's arms) are computed."""
    p.add_argument("--scheduler", help=f"{what}address of an existing Dask scheduler, tcp://HOST:PORT or tls://HOST:PORT")
    p.add_argument("--workers", type=workers_type, help=f"{what}local Dask worker processes (default: {default})")


def _command(sub, name: str, run, help_text: str) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help_text)
    _add_debug(p)
    p.set_defaults(run=run)
    return p


def _add_plan_command(sub) -> None:
    """``flexctrl plan``'s parser."""
    p = _command(sub, "plan", cmd_plan, "rest-to-rest plan, replayed on the full FE model against bang-bang and ZV/ZVD, "
                 "and tracked by an LQR on the arm with an unplanned 0.05 kg payload")
    _add_model(p)
    p.add_argument("--angle", type=float, required=True, help="target hub angle [rad]")
    p.add_argument("--verify-damping", type=_damping_ratio, metavar="ZETA",
                   help="modal damping ratio of the arm the replays are judged on, where the model has no [damping]")
    p.add_argument("--torque-max", type=_positive_float, default=PLAN_TORQUE_MAX,
                   help=f"torque bound [N m] (default {PLAN_TORQUE_MAX:g})")
    _add_shared(p, "n_modes", n_modes="flexible modes in the plan (default: up to 8, or 4 with --min-time)")
    _add_plan_options(p)
    _add_shared(p, "elements", "json", "nonlinear",
                nonlinear="replay on the geometrically nonlinear arm (dt 1e-4 s) and judge the linear model")
    p.add_argument("--model", dest="plan_model", choices=["linear", "nonlinear"], default="linear",
                   help="the model the plan is optimised on: the linear modal plant (default) or the geometrically "
                        "exact arm (rigid + --n-modes assumed modes, default 6; every move then replayed on the "
                        "nonlinear referee)")
    _add_out(p, "plan", "plan.csv and plan_comparison.png")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``flexctrl`` command."""
    parser = _Parser(prog="flexctrl", description="From a finite-element model of a flexible robot arm to a verified "
                     "controller. Each command takes a model file (TOML); 'flexctrl COMMAND --help' for its options.")
    parser.add_argument("--version", action="version", version=f"flexctrl {__version__}")
    _add_debug(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True)

    p = _command(sub, "demo", cmd_demo, "run the pipeline on the bundled paper's arm")
    _add_model(p, optional=True)
    _add_out(p, "demo", "report.html and its figures and tables")
    p.add_argument("--certify", action="store_true",
                   help="also certify the model's [control.lqg] (each arm its payload's design if it is scheduled) "
                        "over its robust box (13 x 5 arms and an outward search; about doubles the run time): "
                        "certificate.csv/.png and a report section")

    p = _command(sub, "modes", cmd_modes, "natural frequencies and mode shapes")
    _add_model(p)
    _add_shared(p, "elements", "n_modes", n_modes="flexible modes to compute")
    _add_out(p, "modes", "mode_shapes.png")
    _add_shared(p, "json")
    p.add_argument("--spin", type=float, metavar="OMEGA",
                   help="in-plane frequencies with the hub driven at OMEGA rad/s (clamped to the shaft)")

    for command, run, help_text, files in (
        ("bode", cmd_bode, "Bode plot of torque -> output, reduced plants over the full FE model", "bode_OUTPUT.png"),
        ("pzmap", cmd_pzmap, "poles and zeros of torque -> output", "pzmap_OUTPUT.png"),
    ):
        p = _command(sub, command, run, help_text)
        _add_model(p)
        p.add_argument("--output", required=True, choices=PLANT_OUTPUTS, help="plant output")
        _add_shared(p, "n_modes", "elements", n_modes="flexible modes (default 4); the rigid mode is always in")
        p.add_argument("--static-correction", action="store_true", help="add the truncated modes' static response")
        _add_out(p, command, files)
        if command == "pzmap":
            _add_shared(p, "json")

    p = _command(sub, "control", cmd_control,
                 "design LQR/LQG, verify it on the full FE model, compare with open loop")
    _add_model(p)
    p.add_argument("--design", required=True, choices=["lqr", "lqg", "mpc"])
    _add_control_options(p)
    _add_mpc_options(p)
    p.add_argument("--study", action="store_true",
                   help="truncation study: zeta* and residual vibration over mesh x n_modes (table, heat map)")
    p.add_argument("--certify", action="store_true",
                   help="check the design on the full FE model of every arm of a grid over --robust (or the spec's "
                        "robust table), search outward for where it stops holding; certificate.csv/.png")
    p.add_argument("--robust", action="append", metavar="KEY=LO:HI",
                   help="uncertainty box of --certify, arm.* keys of sweep --vary (e.g. arm.tip_mass=0:1.2); repeatable")
    _add_cluster_options(p, "--certify's arms: ", _non_negative_int, "0: in this process")
    _add_shared(p, "elements", "json", "nonlinear", elements="override [mesh] elements and the spec's verify_elements",
                nonlinear="close the loop around the geometrically nonlinear arm (and judge the linear model)")
    _add_out(p, "control", "response.csv and comparison.png")

    _add_plan_command(sub)

    p = _command(sub, "sweep", cmd_sweep,
                 "robustness sweep: one design checked on many perturbed full FE models (Dask)")
    _add_model(p)
    p.add_argument("--design", required=True, choices=["lqr", "lqg", "plan"])
    p.add_argument("--vary", action="append", metavar="KEY=SPEC",
                   help="KEY=LO:HI:N, KEY=LO:HI:N:log (grid) or KEY=normal:MEAN:STD, KEY=uniform:LO:HI "
                        "(Monte Carlo); KEY e.g. arm.tip_mass, arm.youngs_modulus, damping.modal_ratio, "
                        "mesh.elements, control.sample_time, control.delay; repeatable")
    p.add_argument("--samples", type=_positive_int, help="Monte Carlo samples")
    p.add_argument("--seed", type=int, default=0, help="Monte Carlo seed (default 0)")
    p.add_argument("--redesign", action="store_true", help="design on each perturbed model instead of once")
    _add_cluster_options(p, "", _positive_int, "one per core")
    p.add_argument("--batch-size", type=_positive_int, help="samples per Dask task (default: automatic)")
    p.add_argument("--resume", action="store_true", help="keep the rows of DIR/sweep.csv, compute the missing ones")
    # lqr/lqg: the move's options; plan: --t-end is the replay's simulated time, --torque-max the plan's bound
    _add_control_options(p)
    p.add_argument("--angle", type=float, default=0.5, help="plan: target hub angle [rad] (default 0.5)")
    _add_plan_options(p)
    _add_shared(p, "elements", "json", "nonlinear", elements="override [mesh] elements of the nominal model",
                nonlinear="run each move on the geometrically nonlinear arm (the verdict stays the linearised loop's)")
    _add_out(p, "sweep", "sweep.csv, sweep.png, summary.json")

    p = _command(sub, "export", cmd_export, "write a design as dependency-free C99 for the real-time target")
    _add_model(p)
    p.add_argument("--design", required=True, metavar="NAME",
                   help="the [control.NAME] to export (or lqr / lqg: the first of that design, else the defaults)")
    _add_shared(p, "elements", "json")
    _add_out(p, "export", "NAME.h, NAME.c, driver.c and test_vectors.csv")

    p = _command(sub, "identify", cmd_identify, "fit the model's parameters to a measured record, with uncertainty")
    _add_model(p)
    p.add_argument("--data", required=True, type=Path, metavar="FILE.csv",
                   help="measured record: CSV with t, torque, hub_angle [, tip_position, tip_acceleration, "
                        "root_moment] in SI units")
    p.add_argument("--fit", nargs="+", metavar="KEY",
                   help="parameters to fit (default arm.youngs_modulus arm.tip_mass damping.modal_ratio)")
    _add_shared(p, "elements", "json")
    _add_identify_options(p)
    _add_out(p, "identify", "model.toml (the fitted values, their intervals in comments), residuals.png, modes.csv")

    p = _command(sub, "simulate", cmd_simulate, "open-loop Newmark simulation of the full FE model")
    _add_model(p)
    p.add_argument("--scenario", help="[scenario.NAME] to run (default: the first)")
    p.add_argument("--t-end", type=_positive_float, help="final time [s]")
    p.add_argument("--dt", type=_positive_float, help="time step [s]")
    _add_shared(p, "elements", "json", "nonlinear",
                nonlinear="the geometrically nonlinear arm (implicit trapezoidal steps), with a linearity verdict")
    _add_out(p, "simulate", "response.csv and the figures")
    return parser


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    return text.splitlines()[0] if text.strip() else type(exc).__name__


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"flexctrl: warning: {message}", file=sys.stderr)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is so that it unwinds like Ctrl-C (staging folders removed)."""


def _terminate(signum, frame) -> None:
    raise _Terminated


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``flexctrl`` console script.

    Returns the exit status of the module docstring: 0, 1 (a failed verdict),
    :data:`EXIT_REFUSED` (2), :data:`EXIT_INTERNAL` (3), 130 or 143.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a refused option (already printed)
        return exc.code if isinstance(exc.code, int) else EXIT_REFUSED
    debug = args.debug or os.environ.get("FLEXCTRL_DEBUG", "") not in ("", "0")
    previous = signal.getsignal(signal.SIGTERM)
    handler_set = False
    try:
        signal.signal(signal.SIGTERM, _terminate)
        handler_set = True
    except ValueError:  # not the main thread: leave SIGTERM alone
        pass
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return args.run(args)
    except (RequestError, OSError, MemoryError) as exc:
        message = _first_line(exc)
        if isinstance(exc, MemoryError):
            message = f"out of memory: {message}: ask for a smaller problem"
        print(f"flexctrl: error: {message}", file=sys.stderr)
        return EXIT_REFUSED
    except Exception as exc:  # not the user's input: say so, and keep the traceback within reach
        if debug:
            traceback.print_exc()
        print(f"flexctrl: internal error: {type(exc).__name__}: {_first_line(exc)}"
              + ("" if debug else " (run with --debug for the traceback)"), file=sys.stderr)
        return EXIT_INTERNAL
    except _Terminated:
        print("flexctrl: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("flexctrl: interrupted (Ctrl-C)", file=sys.stderr)
        return 130
    finally:
        if handler_set:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
