"""Bench: the nonlinear referee against Exudyn's geometrically exact ANCF cable (issue 11).

The paper's arm on 32 elements, 5 N m held for 1 s from rest (``--run spinup5``), 2 s at dt = 1e-4
(20 000 steps).  flexctrl: :func:`flexctrl.simulate_nonlinear` (floating chord
frame, exact inextensible kinematics, trapezoidal momentum scheme, Newton), its
residual compiled (``backend="auto"``: the library is built before the timed
rounds, as a second run finds it in the cache; the first run's build is timed
apart, in an empty cache) and on CasADi's virtual machine (``backend="vm"``,
what a machine without a C compiler runs).  Exudyn: 32
``ObjectANCFCable2D`` elements (absolute nodal coordinates, exact planar
kinematics, axial stiffness EA) clamped by a ``GenericJoint`` to a hub body on a
revolute joint, the torque a ``LoadTorqueVector`` on the hub, generalised-α
(spectral radius 1, no numerical damping), modified Newton, sparse solver, one
thread.  The hub body has 1e-6 kg and 1e-12 kg m² (the paper's arm has none).

Timings are paired (flexctrl and Exudyn alternate; the ratio is the median of
the per-round ratios), BLAS pinned to one thread with threadpoolctl.  Install the peer with ``pip install ".[bench]"``.

With ``--run bangbang20`` the run is issue 20's ±20 N m bang-bang (+20 N m for 0.5 s, −20 N m for 0.5 s,
2 s): a 5.6 rad slew at up to 11 rad/s with a 1.1 m tip deflection, where Newton works hardest.  Exudyn's
solver fails on it at spectral radius 1 (at t = 0.937 s its adaptive step reaches 1e-8 s; 1.13.6 and 1.11.0
alike) and runs at 0.98 (``--spectral-radius 0.98``: a little numerical damping of its top modes).
``--baseline TREE`` also times another checkout's ``NonlinearStepper.run`` (its own residual library and
flags) paired with this tree's on the same torque samples, and prints the largest state difference.

Measured (``--run bangbang20 --repeats 3 --spectral-radius 0.98 --baseline /work/main``, three runs on a
2-core box shared with other work, load 2–3.6): ``simulate_nonlinear`` median 2.66–2.99 s (8.42 Newton
iterations a step, 1 762 refactorings), Exudyn 4.00–5.70 s: 1.61–2.04x (paired); the stepping against
main at 7cda012 (before the per-element Newton matrix, its explicit inverse and -O2): 0.67–0.93 paired on
wall time (whole runs alternating: the box's swings dominate), 0.779–0.780 in lock step (rounds
0.772–0.820; 0.78–0.81 over five more rounds), the same iterations and refactorings, the states equal to
1.2e-12 rad and 6.6e-12; the virtual machine 10.2–13.4 s.  The answers: chord angle 0.019 rad apart,
peak tip deflection 1.125 m against 1.136 m.

Run: ``PYTHONPATH=. python bench/bench_nonlinear.py [--repeats 3] [--elements 32] [--run bangbang20]
[--spectral-radius 0.98] [--baseline /work/main]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchutil import machine_info, paired  # noqa: E402

from flexctrl import TorqueProfile, bundled_model, load_arm  # noqa: E402
from flexctrl.nonlinear import nonlinear_model, simulate_nonlinear  # noqa: E402

ELEMENTS, T_END, DT = 32, 2.0, 1e-4
#: The runs: (flexctrl's profile, the same torque as a function of time for Exudyn, a label).  ``spinup5``: 5 N m
#: held for 1 s (issue 11); ``bangbang20``: +20 N m for 0.5 s, then -20 N m for 0.5 s (issue 20: a 5.6 rad
#: slew, peak rate 11 rad/s, tip deflection 1.1 m).
RUNS = {
    "spinup5": (TorqueProfile("pulse", amplitude=5.0, duration=1.0), lambda t: 5.0 if t < 1.0 else 0.0,
                "5 N m for 1 s"),
    "bangbang20": (TorqueProfile("bangbang", amplitude=20.0, duration=1.0),
                   lambda t: 20.0 if t < 0.5 else (-20.0 if t < 1.0 else 0.0), "+20 N m for 0.5 s, -20 N m for 0.5 s"),
}


def exudyn_run(arm, elements: int, torque, t_end: float, dt: float, spectral_radius: float = 1.0
               ) -> tuple[float, dict]:
    """The same run in Exudyn (``torque(t)`` [N m] on the hub, generalised-α with this spectral radius); returns
    (solver wall time [s], histories on the same grid)."""
    import exudyn as exu
    from exudyn.beams import GenerateStraightLineANCFCable2D
    from exudyn.itemInterface import (Cable2D, GenericJoint, LoadTorqueVector, MarkerBodyRigid, MarkerNodeRigid,
                                      NodeRigidBody2D, ObjectGround, ObjectRigidBody2D, RevoluteJoint2D, SensorNode)

    seg = arm.segments[0]
    SC = exu.SystemContainer()
    mbs = SC.AddSystem()
    ground = mbs.AddObject(ObjectGround(referencePosition=[0, 0, 0]))
    template = Cable2D(physicsMassPerLength=seg.rhoA, physicsBendingStiffness=seg.EI,
                       physicsAxialStiffness=seg.youngs_modulus * seg.area, useReducedOrderIntegration=0)
    nodes = GenerateStraightLineANCFCable2D(mbs, [0, 0, 0], [arm.length, 0, 0], elements, template)[0]
    root = mbs.AddMarker(MarkerNodeRigid(nodeNumber=nodes[0]))
    hub_node = mbs.AddNode(NodeRigidBody2D(referenceCoordinates=[0, 0, 0]))
    hub_body = mbs.AddObject(ObjectRigidBody2D(nodeNumber=hub_node, physicsMass=1e-6,
                                               physicsInertia=max(arm.hub_inertia, 1e-12)))
    hub = mbs.AddMarker(MarkerBodyRigid(bodyNumber=hub_body, localPosition=[0, 0, 0]))
    mbs.AddObject(GenericJoint(markerNumbers=[root, hub], constrainedAxes=[1, 1, 0, 0, 0, 1]))
    mbs.AddObject(RevoluteJoint2D(markerNumbers=[hub, mbs.AddMarker(MarkerBodyRigid(bodyNumber=ground))]))
    mbs.AddLoad(LoadTorqueVector(markerNumber=hub, loadVector=[0, 0, 0],
                                 loadVectorUserFunction=lambda mbs, t, load: [0, 0, torque(t)]))
    tip = mbs.AddSensor(SensorNode(nodeNumber=nodes[-1], storeInternal=True,
                                   outputVariableType=exu.OutputVariableType.Position))
    shaft = mbs.AddSensor(SensorNode(nodeNumber=hub_node, storeInternal=True,
                                     outputVariableType=exu.OutputVariableType.Coordinates))
    mbs.Assemble()
    s = exu.SimulationSettings()
    s.timeIntegration.numberOfSteps = round(t_end / dt)
    s.timeIntegration.endTime = t_end
    s.timeIntegration.verboseMode = 0
    s.timeIntegration.newton.useModifiedNewton = True
    s.timeIntegration.newton.relativeTolerance = 1e-8
    s.timeIntegration.generalizedAlpha.spectralRadius = spectral_radius
    s.solutionSettings.writeSolutionToFile = False
    s.solutionSettings.sensorsWritePeriod = dt
    s.linearSolverType = exu.LinearSolverType.EigenSparse
    s.parallel.numberOfThreads = 1
    start = time.perf_counter()
    mbs.SolveDynamic(s)
    wall = time.perf_counter() - start
    p, c = mbs.GetSensorStoredData(tip), mbs.GetSensorStoredData(shaft)
    x, y, psi = p[:, 1], p[:, 2], c[:, 3]
    return wall, {"tip_x": x, "tip_y": y, "hub_angle": psi, "chord_angle": np.unwrap(np.arctan2(y, x)),
                  "tip_deflection": -np.sin(psi) * x + np.cos(psi) * y}


def baseline_stepper(tree: str):
    """Another checkout's ``NonlinearStepper`` and ``nonlinear_model`` (e.g. main's, for a paired comparison of
    the stepping), loaded beside this tree's: its ``_compiled``, ``nl_model``, ``nl_residual`` and ``nl_stepper``
    under other names, the rest of flexctrl shared."""
    import types

    renames = [(f"from .{name} import", f"from .{name}_baseline import")
               for name in ("_compiled", "nl_model", "nl_residual")]
    loaded = {}
    for name in ("_compiled", "nl_model", "nl_residual", "nl_stepper"):
        path = Path(tree) / "flexctrl" / f"{name}.py"
        source = path.read_text()
        for old, new in renames:
            source = source.replace(old, new)
        module = types.ModuleType(f"flexctrl.{name}_baseline")
        module.__package__, module.__file__ = "flexctrl", str(path)
        sys.modules[module.__name__] = module
        exec(compile(source, str(path), "exec"), module.__dict__)
        loaded[name] = module
    return loaded["nl_stepper"].NonlinearStepper, loaded["nl_model"].nonlinear_model


def main() -> None:
    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--elements", type=int, default=ELEMENTS, help=f"mesh (default {ELEMENTS}, the issue's)")
    parser.add_argument("--run", choices=sorted(RUNS), default="spinup5",
                        help="spinup5: 5 N m for 1 s (issue 11); bangbang20: ±20 N m for 0.5 s each (issue 20)")
    parser.add_argument("--spectral-radius", type=float, default=1.0,
                        help="Exudyn's generalised-α spectral radius (default 1: no numerical damping; its solver "
                             "fails on bangbang20 at 1, runs at 0.98)")
    parser.add_argument("--baseline", metavar="TREE",
                        help="also time another checkout's stepper (e.g. /work/main) paired with this tree's, on "
                             "the same torque samples")
    args = parser.parse_args()
    import os
    import tempfile

    import exudyn

    from flexctrl import _compiled

    print(machine_info())  # pins BLAS to one thread
    print(f"exudyn     {exudyn.__version__} (numberOfThreads = 1, spectral radius {args.spectral_radius:g})")
    print(f"compiler   {_compiled.find_compiler()} {' '.join(_compiled.FLAGS)}")
    elements = args.elements
    arm = load_arm(bundled_model(), elements=elements)
    torque, torque_of_t, label = RUNS[args.run]
    with tempfile.TemporaryDirectory() as empty:  # the first run on a machine: the residual is built
        os.environ["FLEXCTRL_CACHE_DIR"], cached = empty, os.environ.get("FLEXCTRL_CACHE_DIR")
        start = time.perf_counter()
        first = simulate_nonlinear(nonlinear_model(arm), torque, T_END, DT, linearity=False)
        first_wall = time.perf_counter() - start
        if cached is None:
            del os.environ["FLEXCTRL_CACHE_DIR"]
        else:
            os.environ["FLEXCTRL_CACHE_DIR"] = cached
    simulate_nonlinear(nonlinear_model(arm), torque, 1e-3, DT, linearity=False)  # built into the user's cache
    calls = {
        "flexctrl": lambda: simulate_nonlinear(nonlinear_model(arm), torque, T_END, DT, linearity=False),
        "flexctrl-vm": lambda: simulate_nonlinear(nonlinear_model(arm), torque, T_END, DT, linearity=False,
                                                  backend="vm"),
        "exudyn": lambda: exudyn_run(arm, elements, torque_of_t, T_END, DT, args.spectral_radius),
    }
    if args.baseline:
        from flexctrl import sample_torque
        from flexctrl.nonlinear import NonlinearStepper
        from flexctrl.simulation import time_grid

        Baseline, baseline_model = baseline_stepper(args.baseline)
        samples = sample_torque(torque, time_grid(T_END, DT), rule="interval")[:-1]
        Baseline(baseline_model(arm), DT).run(samples[:10])  # its residual built (its flags) before the rounds
        calls["stepping"] = lambda: _stepped(NonlinearStepper(nonlinear_model(arm), DT), samples)
        calls["stepping-baseline"] = lambda: _stepped(Baseline(baseline_model(arm), DT), samples)
    try:
        timed = paired(calls, rounds=args.repeats, budget_s=240.0)
    except exudyn.SolverError as err:  # measured: 128 elements at dt = 1e-4, modified or full Newton
        alone = simulate_nonlinear(nonlinear_model(arm), torque, T_END, DT, linearity=False)
        print(f"\nexudyn's SolveDynamic failed on {elements} elements at dt = {DT:g}, spectral radius "
              f"{args.spectral_radius:g} ({err}; --spectral-radius 0.98 runs bangbang20): no comparison; "
              f"flexctrl alone {alone.wall_time_s:.3f} s ({alone.newton_iterations / alone.steps:.2f} Newton "
              f"iterations per step, residual {alone.backend})")
        return
    ours_run, (solver_wall, exu_y) = timed["flexctrl"]["result"], timed["exudyn"]["result"]
    vm_run = timed["flexctrl-vm"]["result"]
    start = time.perf_counter()
    judged = simulate_nonlinear(arm, torque, T_END, DT)
    with_verdict = time.perf_counter() - start
    print(f"\n{elements} elements, {label}, {T_END:g} s at dt = {DT:g} "
          f"({ours_run.steps} steps); {timed['flexctrl']['pairs']} pairs")
    print(f"flexctrl.simulate_nonlinear: median {timed['flexctrl']['median']:.3f} s (model + stepping; "
          f"{ours_run.newton_iterations / ours_run.steps:.2f} Newton iterations per step; residual "
          f"{ours_run.backend}); with the linearity verdict (a second, linear run) {with_verdict:.3f} s")
    print(f"  first run on the machine (the residual built, {first.backend}): {first_wall:.3f} s")
    print(f"  on CasADi's virtual machine ({vm_run.backend}): median {timed['flexctrl-vm']['median']:.3f} s, "
          f"{timed['flexctrl-vm']['ratio']:.2f}x the compiled run; largest output difference to it "
          f"{max(np.abs(vm_run.y[k] - ours_run.y[k]).max() for k in ours_run.y):.1e}")
    print(f"exudyn ANCF cable 2D:        median {timed['exudyn']['median']:.3f} s (of which SolveDynamic "
          f"{solver_wall:.3f} s in the last call)")
    print(f"ratio exudyn / flexctrl:     {timed['exudyn']['ratio']:.2f}x (median of the paired ratios; "
          f"against the virtual machine {timed['exudyn']['ratio'] / timed['flexctrl-vm']['ratio']:.2f}x)")
    if args.baseline:
        ours, theirs = timed["stepping"]["result"], timed["stepping-baseline"]["result"]
        ratio = statistics.median(a / b for a, b in zip(timed["stepping"]["times"], timed["stepping-baseline"]["times"]))
        print(f"stepping alone (NonlinearStepper.run), this tree: median {timed['stepping']['median']:.3f} s, "
              f"{ours[0]:.2f} iterations per step, {ours[1]} refactorings")
        print(f"  {args.baseline}: median {timed['stepping-baseline']['median']:.3f} s, {theirs[0]:.2f} iterations "
              f"per step, {theirs[1]} refactorings; ratio this tree / baseline {ratio:.3f} (median of the paired "
              f"ratios); largest "
              f"state difference: angle {np.abs(ours[2] - theirs[2]).max():.1e} rad, elastic coordinates "
              f"{np.abs(ours[3] - theirs[3]).max():.1e}")
        ratios = lock_step({"baseline": lambda: Baseline(baseline_model(arm), DT),
                            "this tree": lambda: NonlinearStepper(nonlinear_model(arm), DT)}, samples, args.repeats)
        print(f"  in lock step (CPU time, 500-step chunks alternating): this tree / baseline "
              f"{statistics.median(ratios):.3f} (rounds: {', '.join(f'{x:.3f}' for x in ratios)})")
    y, lin = ours_run.y, judged.linear
    print("\ndifference to Exudyn (max over the run):")
    for name, label in (("tip_deflection", "tip deflection"), ("hub_angle", "hub angle")):
        peak = np.abs(exu_y[name]).max()
        print(f"  {label:>15}: flexctrl nonlinear {np.abs(y[name] - exu_y[name]).max() / peak:7.2%} of peak, "
              f"linear model {np.abs(lin[name] - exu_y[name]).max() / peak:7.2%}")
    print(f"  {'chord angle':>15}: flexctrl nonlinear {np.abs(y['chord_angle'] - exu_y['chord_angle']).max():.3e} rad, "
          f"linear model {np.abs(lin['chord_angle'] - exu_y['chord_angle']).max():.3e} rad "
          f"(final angle {exu_y['chord_angle'][-1]:.4f} rad)")
    print(f"  {'tip position':>15}: flexctrl nonlinear {np.hypot(y['tip_x'] - exu_y['tip_x'], y['tip_y'] - exu_y['tip_y']).max():.3e} m"
          f" (arm length {arm.length:g} m)")
    print(f"  peak tip deflection: flexctrl {np.abs(y['tip_deflection']).max():.4f} m, "
          f"exudyn {np.abs(exu_y['tip_deflection']).max():.4f} m")
    print(f"  flexctrl's own verdict: {dict(judged.linearity)}")


def lock_step(make: dict, samples: np.ndarray, rounds: int, chunk: int = 500) -> list[float]:
    """CPU time ratios (second over first of ``make``'s steppers) with the two run in lock step: 500-step chunks
    alternating (which goes first alternating too), so load that comes and goes within a run hits both."""
    ratios = []
    for r in range(rounds):
        steppers = {name: new() for name, new in make.items()}
        spent = dict.fromkeys(make, 0.0)
        for k in range(0, samples.size, chunk):
            for name in (list(make) if (k // chunk + r) % 2 == 0 else list(make)[::-1]):
                start = time.process_time()
                steppers[name].run(samples[k:k + chunk], record=False)
                spent[name] += time.process_time() - start
        first, second = spent.values()
        ratios.append(second / first)
    return ratios


def _stepped(stepper, samples: np.ndarray) -> tuple:
    phi, _, e, _, _, _ = stepper.run(samples)
    return stepper.iterations / samples.size, stepper.factorisations, phi, e


if __name__ == "__main__":
    main()
