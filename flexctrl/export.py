"""The discrete controller as dependency-free C99 for a real-time target, with saturation and anti-windup.

Every design here ends as one discrete linear system clocked at the sample
time ``T``: the hub torque ``τ`` is what the drive applies to the arm, the
readings ``y`` are the sensors (hub encoder, strain gauge, accelerometer, or
the plant's modal states for state feedback), and between samples the torque
is held.  Per sample, with ``u = [y…, target]`` in the controller's input order::

    command  = C x + D u                       (N m, what the linear law asks)
    torque   = min(max(command, −τ_max), τ_max) (what the drive can give)
    x⁺       = A x + B u + a (torque − command)

``a`` is zero without anti-windup.  With integral action (the state
``hub_angle_integral`` = ``∫(hub_angle − target) dt`` of
:func:`flexctrl.lqr` / :func:`flexctrl.lqg`) a saturated drive lets the
integral grow while the arm cannot follow: it winds up and the move
overshoots.  **Back-calculation** (Åström & Hägglund, *Advanced PID
Control*, 2006, §3.5 "integrator windup: back-calculation and tracking"):
the integrator is driven back by the excess ``torque − command`` at the
tracking rate ``k_aw = 1/T_t`` [1/s]: in the integrator's torque units
``v = k_i ξ`` (``k_i`` the torque per unit integral the regulator commands,
``−K_i``) the discrete update is ``v⁺ = v + k_i h e + k_aw h (torque − command)``,
so ``a = e_ξ · k_aw h / k_i``.  While saturated the integrator's share of the
torque relaxes to the saturation by ``(1 − k_aw h)`` per sample; ``0 < k_aw h ≤ 1``.

:func:`saturated_step` is that sample as a pure numpy function (the
reference: the closed-loop engine and the tests call it); :func:`export_c`
writes the same arithmetic, the same sums in the same order, as C with
every matrix printed round-trip exactly (``%.17g``), so the C torque equals
the Python one to round-off (1e-12 relative is tested), plus a file of test
vectors from a closed-loop run and a driver that replays them.

An MPC (:class:`flexctrl.mpc.MPCController`) is not one linear system: :func:`export_mpc_c` writes its
condensed QP as fixed arrays, affine in the estimated state and the last torque, its Kalman filter, the
unconstrained minimiser with its feasibility test, the clipped-LQR fallback and the step, which takes the QP
solver as a callback; with ``qp_solver="osqp"`` also OSQP's own generated solver.  PIQP, the default
solver, generates no code (:data:`MPC_SOLVER_NOTE`).
"""

from __future__ import annotations

import keyword
import re
from pathlib import Path

import control
import numpy as np

from . import __version__
from ._io import StagedOutput
from ._validate import finite_array, positive_number
from .closed_loop import ClosedLoopResult
from .control_law import back_calculation, balanced_realization, controller_matrices, saturated_step
from .errors import RequestError

__all__ = ["MPC_OSQP_NOTE", "MPC_SOLVER_NOTE", "check_c_name", "export_c", "export_mpc_c", "exported_realization",
           "mpc_replay", "replay"]


_C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if inline int long "
    "register restrict return short signed sizeof static struct switch typedef union unsigned void volatile while "
    "_Bool _Complex _Imaginary main".split())

#: Readings of the test vectors when no closed-loop run is given: samples, seed.
_RANDOM_SAMPLES, _RANDOM_SEED = 1000, 20261222


def _sensors(controller) -> list[str]:
    return [n for n in controller.input_labels if n != "target"]


def replay(controller: control.StateSpace, readings: np.ndarray, target: float | np.ndarray, *,
           torque_max: float | None = None, aw: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run the controller alone on recorded readings, sample by sample by :func:`saturated_step`, from rest.

    Parameters
    ----------
    controller : control.StateSpace
    readings : array_like, shape (n_y, n_s)
        One row per sensor (the controller's inputs without ``target``, in order), time last.
    target : float or array_like, shape (n_s,)
        Target hub angle [rad].
    torque_max : float, optional
        Saturation [N m].
    aw : ndarray, shape (n_x,), optional
        Anti-windup vector.

    Returns
    -------
    torque, command : ndarray, shape (n_s,)
        Applied and commanded torque [N m].
    """
    A, B, C, D = controller_matrices(controller)
    names = list(controller.input_labels)
    sensors = _sensors(controller)
    readings = finite_array("readings", readings)
    if readings.ndim != 2 or readings.shape[0] != len(sensors):
        raise RequestError(f"readings has shape {readings.shape}: expected ({len(sensors)}, n_samples), "
                           f"rows {', '.join(sensors)}")
    n_s = readings.shape[1]
    targets = np.broadcast_to(finite_array("target", target), (n_s,))
    rows = [sensors.index(n) if n != "target" else -1 for n in names]
    u_all = np.vstack([readings, targets])[rows]  # (n_u, n_s) in input order (-1: the target row)
    x = np.zeros(A.shape[0])
    torque, command = np.empty(n_s), np.empty(n_s)
    for s in range(n_s):
        x, torque[s], command[s] = saturated_step(A, B, C, D, x, u_all[:, s], torque_max, aw)
    return torque, command


def _num(v: float) -> str:
    """A C double literal that reads back to exactly ``v``."""
    text = format(float(v), ".17g")
    return text if any(c in text for c in ".en") else text + ".0"


def _array(name: str, M: np.ndarray) -> str:
    if M.ndim == 1:
        return f"static const double {name}[{M.size}] = {{{', '.join(map(_num, M))}}};\n"
    rows = ",\n".join("    {" + ", ".join(map(_num, row)) + "}" for row in M)
    return f"static const double {name}[{M.shape[0]}][{M.shape[1]}] = {{\n{rows}\n}};\n"


def _header(name: str, controller: control.StateSpace, torque_max: float | None, aw: np.ndarray | None) -> str:
    N = name.upper()
    sensors = _sensors(controller)
    n_x = controller.nstates
    lines = [
        f"/* {name}.h: discrete controller exported by flexctrl {__version__}; C99, no dynamic memory.",
        " *",
        f" * Call {name}_step once per sample, every {controller.dt!r} s, with the sensor readings taken at",
        " * the sample (SI units: rad, m, N m, m/s^2, or the modal states of a state-feedback design) and the",
        " * target hub angle [rad]; apply the returned torque [N m] until the next sample (zero-order hold).",
        " *   command = C x + D u,  u = [readings..., target] in the controller's input order",
        " *   torque  = " + ("min(max(command, -TORQUE_MAX), TORQUE_MAX)" if torque_max is not None else "command"),
        " *   x+      = A x + B u" + (" + AW (torque - command)   (back-calculation anti-windup)" if aw is not None else ""),
        " *",
        f" * Readings y[0 .. {N}_NY - 1], in this order:",
        *[f" *   y[{k}] = {s}" for k, s in enumerate(sensors)],
    ]
    if n_x and all(s.startswith("balanced_") for s in controller.state_labels):
        lines += [" *", " * The state x is the design's law in balanced coordinates (its Gramians equal and diagonal: the",
                  " * realization least sensitive to round-off), not the design's state estimates."]
    lines += [
        " */",
    ]
    guard = f"{N}_H_INCLUDED"
    lines += [f"#ifndef {guard}", f"#define {guard}", "",
              f"#define {N}_NY {len(sensors)}  /* readings per sample */",
              f"#define {N}_NX {n_x}  /* controller states */",
              f"#define {N}_SAMPLE_TIME {_num(controller.dt)}  /* s */"]
    if torque_max is not None:
        lines.append(f"#define {N}_TORQUE_MAX {_num(torque_max)}  /* N m */")
    lines += [f"#define {N}_Y_{s.upper()} {k}" for k, s in enumerate(sensors) if re.fullmatch(r"\w+", s)]
    strings = ", ".join('"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"' for s in sensors)
    lines += ["", "/* sensor names, in the order of y[] */",
              f"static const char *const {N}_SENSORS[{N}_NY] = {{{strings}}};", "",
              "typedef struct {", f"    double x[{max(n_x, 1)}];  /* state ({n_x} used) */", f"}} {name}_state;", "",
              "/* set the state to rest (all zeros): call before the first sample */",
              f"void {name}_init({name}_state *s);", "",
              "/* one sample: returns the torque to apply [N m] */",
              f"double {name}_step({name}_state *s, const double y[{N}_NY], double target);", "",
              f"#endif /* {guard} */", ""]
    return "\n".join(lines)


def _source(name: str, controller: control.StateSpace, torque_max: float | None, aw: np.ndarray | None) -> str:
    A, B, C, D = controller_matrices(controller)
    N = name.upper()
    n_x, n_u = B.shape
    names = list(controller.input_labels)
    sensors = _sensors(controller)
    parts = [f"/* {name}.c: generated by flexctrl {__version__} (flexctrl.export); the sums in the order of\n"
             " * flexctrl.export.saturated_step, every constant printed round-trip exactly (%.17g). */\n",
             f'#include "{name}.h"\n']
    if torque_max is not None:
        parts.append("#include <math.h>\n")
    parts.append("\n")
    if n_x:
        parts += [_array(f"{name}_A", A), _array(f"{name}_B", B), _array(f"{name}_C", C[0])]
        if aw is not None:
            parts.append(_array(f"{name}_AW", aw))
    parts.append(_array(f"{name}_D", D[0]))
    loads = [f"    u[{j}] = " + ("target" if n == "target" else f"y[{sensors.index(n)}]") + ";" for j, n in enumerate(names)]
    body = [f"void {name}_init({name}_state *s)", "{", "    int i;",
            f"    for (i = 0; i < {max(n_x, 1)}; ++i) s->x[i] = 0.0;", "}", "",
            f"double {name}_step({name}_state *s, const double y[{N}_NY], double target)", "{",
            f"    double u[{n_u}];", "    double cx = 0.0, du = 0.0, command, torque;", "    int i, j;"]
    if n_x:
        body.append(f"    double xn[{n_x}];")
    body += loads
    if "target" not in names:
        body.append("    (void)target;")
    if not n_x:
        body += ["    (void)s;", "    (void)i;"]
    else:
        body.append(f"    for (j = 0; j < {n_x}; ++j) cx += {name}_C[j] * s->x[j];")
    body += [f"    for (j = 0; j < {n_u}; ++j) du += {name}_D[j] * u[j];", "    command = cx + du;"]
    if n_x:
        body += [f"    for (i = 0; i < {n_x}; ++i) {{", "        double ax = 0.0, bu = 0.0;",
                 f"        for (j = 0; j < {n_x}; ++j) ax += {name}_A[i][j] * s->x[j];",
                 f"        for (j = 0; j < {n_u}; ++j) bu += {name}_B[i][j] * u[j];",
                 "        xn[i] = ax + bu;", "    }"]
    body.append(f"    torque = fmin(fmax(command, -{N}_TORQUE_MAX), {N}_TORQUE_MAX);" if torque_max is not None
                else "    torque = command;")
    if n_x:
        update = f"xn[i] + {name}_AW[i] * (torque - command)" if aw is not None else "xn[i]"
        body.append(f"    for (i = 0; i < {n_x}; ++i) s->x[i] = {update};")
    body += ["    return torque;", "}", ""]
    return "".join(parts) + "\n" + "\n".join(body)


def _c_open_record(name: str) -> str:
    """C, in a driver's ``main``: open the record (``path``) and skip its header, or exit 2 saying why; then
    ``NAME_init(&s)``."""
    return f"""    FILE *f = fopen(path, "r");
    if (!f) {{
        perror(path);
        return 2;
    }}
    if (!fgets(line, sizeof line, f)) {{
        fprintf(stderr, "%s: empty\\n", path);
        return 2;
    }}
    {name}_init(&s);
"""


def _c_parse_row(N: str, targets: list[str]) -> str:
    """C, in a driver's row loop: the readings into ``y[N_NY]``, then the columns after them into ``targets``
    (C addresses), each checked to be a number, or exit 2 naming the row and column."""
    assigns = "".join(f"        cols[{N}_NY{f' + {i}' if i else ''}] = {t};\n" for i, t in enumerate(targets))
    n = len(targets)
    return f"""        char *p = line, *end;
        double *cols[{N}_NY + {n}];
        for (k = 0; k < {N}_NY; ++k) cols[k] = &y[k];
{assigns}        for (k = 0; k < {N}_NY + {n}; ++k) {{
            *cols[k] = strtod(p, &end);
            if (end == p) {{
                fprintf(stderr, "%s: row %ld, column %d: not a number\\n", path, n + 1, k + 1);
                return 2;
            }}
            p = (*end == ',') ? end + 1 : end;
        }}
"""


def _driver(name: str) -> str:
    N = name.upper()
    return f"""/* driver.c: replays test_vectors.csv through {name}_step and prints the largest error.
 * Build:  cc -std=c99 -O2 {name}.c driver.c -lm -o driver
 * Run:    ./driver [test_vectors.csv] [--dump]   (--dump: each torque, %.17g, one a line)
 * Exit status 0 when every torque is within 1e-12 of the largest |torque| of the file. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "{name}.h"

static char line[1 << 16];

int main(int argc, char **argv)
{{
    const char *path = argc > 1 ? argv[1] : "test_vectors.csv";
    int dump = argc > 2 && strcmp(argv[2], "--dump") == 0;
    double y[{N}_NY], target, expected, torque, err, max_err = 0.0, max_torque = 0.0;
    long n = 0;
    int k;
    {name}_state s;
{_c_open_record(name)}    while (fgets(line, sizeof line, f)) {{
{_c_parse_row(N, ["&target", "&expected"])}        torque = {name}_step(&s, y, target);
        if (dump) printf("%.17g\\n", torque);
        err = fabs(torque - expected);
        if (err > max_err) max_err = err;
        if (fabs(expected) > max_torque) max_torque = fabs(expected);
        ++n;
    }}
    fclose(f);
    printf("samples %ld max_abs_error %.3g max_abs_torque %.6g relative %.3g\\n", n, max_err, max_torque,
           max_torque > 0.0 ? max_err / max_torque : max_err);
    return max_err <= 1e-12 * max_torque ? 0 : 1;
}}
"""


def check_c_name(name: str, what: str = "name") -> str:
    """Refuse a name that cannot name the exported files and C functions.

    Parameters
    ----------
    name : str
    what : str
        How the message names it (``name``, or the spec's table).

    Returns
    -------
    str
    """
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,62}", name) \
            or name in _C_KEYWORDS or keyword.iskeyword(name):
        raise RequestError(f"{what} = {name!r:.60}: expected a C identifier (letters, digits, '_', not first a "
                           "digit, at most 63 characters, not a C keyword)")
    return name


def _test_readings(controller, test_run) -> tuple[np.ndarray, np.ndarray]:
    """Readings (n_y, n_s) and targets (n_s,) for the test vectors of a controller (a StateSpace or an MPC: its
    ``input_labels`` are the readings and ``target``)."""
    sensors = _sensors(controller)
    if test_run is None:  # seeded readings no simulation produced, so the file exists for any controller
        rng = np.random.default_rng(_RANDOM_SEED)
        return 0.1 * rng.standard_normal((len(sensors), _RANDOM_SAMPLES)), rng.uniform(-1, 1, _RANDOM_SAMPLES)
    if isinstance(test_run, ClosedLoopResult):
        if list(test_run.input_names) != sensors:
            raise RequestError(f"test_run read {', '.join(test_run.input_names)}: expected the controller's "
                               f"sensors {', '.join(sensors)}")
        readings = np.asarray(test_run.measurements, dtype=float)
        return readings, np.full(readings.shape[1], test_run.target)
    arr = finite_array("test_run", test_run)
    if arr.ndim != 2 or arr.shape[0] != len(sensors) + 1:
        raise RequestError(f"test_run has shape {arr.shape}: expected a ClosedLoopResult or rows "
                           f"[{', '.join(sensors)}, target] x samples, shape ({len(sensors) + 1}, n)")
    return arr[:-1], arr[-1]


def exported_realization(controller: control.StateSpace, aw: np.ndarray | None = None) -> control.StateSpace:
    """The realization :func:`export_c` writes: the balanced one, unless there is none or anti-windup is on.

    The same law in the coordinates least sensitive to round-off (:func:`flexctrl.control_law.balanced_realization`):
    a 4th-order 50 rad/s roll-off behind the paper arm's LQG, written in the design's coordinates, made the C torque
    differ from Python's by 4.3e-10 of the largest, balanced 8.8e-14.  A controller with an integrator (integral
    action, the only one with anti-windup) or a state it cannot reach or see has no balanced form: those are
    written as they are, and so is any controller given an anti-windup vector (its entries name the design's
    integral state).

    Parameters
    ----------
    controller : control.StateSpace
    aw : ndarray, shape (n_x,), optional
        The anti-windup vector (:func:`back_calculation`).

    Returns
    -------
    control.StateSpace
    """
    balanced = balanced_realization(controller) if aw is None else None
    return controller if balanced is None else balanced


def export_c(controller: control.StateSpace, name: str, out_dir: str | Path, *, torque_max: float | None = None,
             anti_windup_gain: float | None = None, integral_gain: float | None = None,
             test_run: ClosedLoopResult | np.ndarray | None = None, label: str = "out_dir") -> list[Path]:
    """Write the discrete controller as C99: ``NAME.h``, ``NAME.c``, ``driver.c`` and ``test_vectors.csv``.

    The folder is written whole or not at all (staged beside ``out_dir``, then renamed).

    Parameters
    ----------
    controller : control.StateSpace
        Discrete, output ``torque`` [N m], inputs ``[*sensors, "target"]`` (any LQR / LQG of
        :func:`flexctrl.design_controller`, roll-off filter included).  The sensor order of ``y[]`` in
        C is its input order without ``target``.
    name : str
        C identifier: the files, ``NAME_state``, ``NAME_init``, ``NAME_step``, ``NAME_NY`` (macros in upper case).
    out_dir : str or Path
    torque_max : float, optional
        Saturation [N m], > 0 (``fmin``/``fmax`` in C).
    anti_windup_gain : float, optional
        Back-calculation tracking rate [1/s] on ``hub_angle_integral`` (see :func:`back_calculation`);
        needs ``torque_max``.  None: no anti-windup.
    integral_gain : float, optional
        ``k_i`` for :func:`back_calculation` (needed behind a roll-off filter).
    test_run : ClosedLoopResult or array_like, shape (n_y + 1, n_s), optional
        The readings for ``test_vectors.csv``: a closed-loop run's ``measurements`` and ``target``
        (run without ``reference`` and ``feedforward``), or rows ``[*sensors, target]``; default
        1000 seeded random readings.  Its ``torque`` column is :func:`replay` of them (with the
        saturation and anti-windup) by the realization written (:func:`exported_realization`): what the C
        driver must reproduce.
    label : str
        How an error names ``out_dir`` (``--out`` from the command line).

    Returns
    -------
    list of Path
        ``NAME.h``, ``NAME.c``, ``driver.c``, ``test_vectors.csv`` in ``out_dir``.
    """
    name = check_c_name(name)
    controller_matrices(controller)
    if torque_max is not None:
        torque_max = positive_number("torque_max", torque_max, "a torque > 0 [N m]")
    aw = None
    if anti_windup_gain is not None:
        if torque_max is None:
            raise RequestError("anti_windup_gain: expected a torque_max (anti-windup acts on the saturation)")
        aw = back_calculation(controller, anti_windup_gain, integral_gain=integral_gain)
    readings, targets = _test_readings(controller, test_run)
    written = exported_realization(controller, aw)
    torque, _ = replay(written, readings, targets, torque_max=torque_max, aw=aw)
    table = np.vstack([readings, targets, torque]).T
    csv = ",".join([*_sensors(controller), "target", "torque"]) + "\n" + "".join(
        ",".join(format(float(v), ".17g") for v in row) + "\n" for row in table)
    files = {f"{name}.h": _header(name, written, torque_max, aw), f"{name}.c": _source(name, written, torque_max, aw),
             "driver.c": _driver(name), "test_vectors.csv": csv}
    with StagedOutput(out_dir, label=label) as stage:
        for fname, text in files.items():
            (stage / fname).write_text(text)
        stage.publish()
    return [Path(out_dir) / f for f in files]


# --- MPC -------------------------------------------------------------------------------------------------------------
#: Why the QP solver itself is not in the exported C (the MPC's data and every other part of its step are).
MPC_SOLVER_NOTE = ("the QP solver is not exported: PIQP (the shipped qp_solver) generates no code; OSQP does, but "
                   "fails on 21-57 % of the samples with the soft tip bound (docs/export-notes.md). NAME_step takes "
                   "your solver as a callback (e.g. OSQP's generated code for P, G fixed and q, l, u updated); "
                   "without one it uses the unconstrained minimiser where it meets every bound and else the "
                   "clipped LQR, as the Python controller's fallback")
#: The same when the QP solver is OSQP: its own generated code is exported, beside ours.
MPC_OSQP_NOTE = ("the QP solver is OSQP's own generated code (osqp/, parameters 'vectors'), called by "
                 "NAME_osqp_solve (NAME_osqp.c, driver_osqp.c runs the whole MPC); it does not adapt rho as the "
                 "Python OSQP does (embedded mode 1 cannot refactor), so its torques agree with Python's to the "
                 "solver's tolerance (5e-6 N m measured), to round-off with settings adaptive_rho = false; OSQP "
                 "fails on 21-57 % of the samples with the soft tip bound (docs/export-notes.md)")
_KINDS = {"unconstrained": 0, "qp": 1, "fallback": 2}
_C_INF = 1e30  # "no bound" in the exported arrays (OSQP_INFTY's convention): C99 without INFINITY's libm


def _finite_bound(v: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(v, dtype=float), -_C_INF, _C_INF)


def mpc_replay(m, readings: np.ndarray, target: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Run the MPC alone on recorded readings from rest: torques (n_s,) and what gave each (0 the unconstrained
    minimiser, 1 the QP solver, 2 the fallback)."""
    readings = finite_array("readings", readings)
    n_s = readings.shape[1]
    targets = np.broadcast_to(finite_array("target", target), (n_s,))
    m.reset()
    torque, kind = np.empty(n_s), np.empty(n_s, dtype=int)
    for s in range(n_s):
        torque[s] = m.step(readings[:, s], float(targets[s]))
        kind[s] = _KINDS[m.last_kind]
    m.reset()
    return torque, kind


def _mpc_header(name: str, m, data: dict, sensors: list[str]) -> str:
    N = name.upper()
    nz, nc = data["G"].shape[1], data["G"].shape[0]
    n = m.plant.nstates
    lines = [f"/* {name}.h: linear MPC exported by flexctrl {__version__}; C99, no dynamic memory, libm: fabs.",
             " * The QP's data (QP.md for the layout), the state estimate and the step; the QP solver is yours.",
             f" * Per sample (every {m.dt!r} s): torque = {name}_step(&s, y, target, solver, ctx) with the readings",
             " * y taken at the sample; apply it until the next sample. Readings y[], in this order:",
             *[f" *   y[{k}] = {s}" for k, s in enumerate(sensors)], " */",
             f"#ifndef {N}_H_INCLUDED", f"#define {N}_H_INCLUDED", "",
             f"#define {N}_NY {len(sensors)}  /* readings per sample */",
             f"#define {N}_NX {n}  /* states of the prediction model (and of the estimate) */",
             f"#define {N}_NZ {nz}  /* QP unknowns: {data['moves']} held torques, {nz - data['moves']} slack */",
             f"#define {N}_NC {nc}  /* QP constraint rows */",
             f"#define {N}_NMOVES {data['moves']}",
             f"#define {N}_RIGID {list(m.plant.state_labels).index('rigid_angle')}  /* state of the hub angle */",
             f"#define {N}_SAMPLE_TIME {_num(m.dt)}  /* s */", f"#define {N}_TORQUE_MAX {_num(m.torque_max)}  /* N m */",
             f"#define {N}_INFTY {_num(_C_INF)}  /* a bound this large is no bound */", "",
             "typedef struct {", f"    double xhat[{N}_NX];  /* estimate of the next sample's state */",
             "    double u_prev;  /* torque applied last [N m] */", f"}} {name}_state;", "",
             "/* the QP solver you supply: min 1/2 z'Pz + q'z s.t. l <= G z <= u, P and G the constant arrays of",
             f" * {name}.c ({name}_P, {name}_G); write z and return 0, or return nonzero when it failed */",
             f"typedef int (*{name}_solver)(void *ctx, const double q[{N}_NZ], const double l[{N}_NC],",
             f"                             const double u[{N}_NC], double z[{N}_NZ]);", "",
             f"extern const double {name}_P[{N}_NZ][{N}_NZ];", f"extern const double {name}_G[{N}_NC][{N}_NZ];", "",
             f"void {name}_init({name}_state *s);",
             "/* e0 = x - target e_rigid, x the estimate (or the readings, for state feedback) */",
             f"void {name}_error(const {name}_state *s, const double y[{N}_NY], double target, double e0[{N}_NX]);",
             f"void {name}_qp(const double e0[{N}_NX], double u_prev, double q[{N}_NZ], double l[{N}_NC], double u[{N}_NC]);",
             "/* the unconstrained minimiser; returns 1 when it meets every bound (it is then the QP's solution) */",
             f"int {name}_unconstrained(const double e0[{N}_NX], const double l[{N}_NC], const double u[{N}_NC], "
             f"double z[{N}_NZ]);",
             "/* the LQR clipped to the torque and rate bounds (the torque applied last when e0 is not finite) */",
             f"double {name}_fallback(const double e0[{N}_NX], double u_prev);",
             "/* after the sample: the Kalman filter fed the applied torque and the readings; u_prev = torque */",
             f"void {name}_update({name}_state *s, const double y[{N}_NY], double torque);",
             "/* one sample: the unconstrained minimiser where it meets every bound, else solver (NULL: none), else",
             " * the fallback, then clipped to the rate and torque bounds; *kind (may be NULL) = 0, 1, 2 for the",
             " * three; returns the torque to apply [N m] */",
             f"double {name}_step({name}_state *s, const double y[{N}_NY], double target, {name}_solver solver, "
             "void *ctx, int *kind);", "", f"#endif /* {N}_H_INCLUDED */", ""]
    return "\n".join(lines)


def _mpc_source(name: str, m, data: dict) -> str:
    N = name.upper()
    obs = m.observer
    out = [f"/* {name}.c: generated by flexctrl {__version__} (flexctrl.export.export_mpc_c); constants %.17g. */\n",
           f'#include "{name}.h"\n#include <math.h>\n\n']
    out += [_array(f"{name}_P", data["P"]).replace("static ", ""), _array(f"{name}_G", data["G"]).replace("static ", "")]
    for key in ("q_e", "q_0", "l_e", "l_u", "u_e", "u_u", "z_free"):
        out.append(_array(f"{name}_{key.upper()}", data[key]))
    out += [_array(f"{name}_L_0", _finite_bound(data["l_0"])), _array(f"{name}_U_0", _finite_bound(data["u_0"])),
            _array(f"{name}_K", data["K"][0])]
    if obs is not None:
        Po = obs.plant
        for key, M in (("AP", m.plant.A), ("BP", np.asarray(m.plant.B)[:, 0]), ("CO", Po.C),
                       ("DO", np.asarray(Po.D)[:, 0]), ("LO", obs.L)):
            out.append(_array(f"{name}_{key}", np.asarray(M, dtype=float)))
    rate = m.torque_rate_max * m.dt if m.torque_rate_max is not None else _C_INF
    body = f"""
void {name}_init({name}_state *s)
{{
    int i;
    for (i = 0; i < {N}_NX; ++i) s->xhat[i] = 0.0;
    s->u_prev = {_num(m.initial_torque)};
}}

void {name}_error(const {name}_state *s, const double y[{N}_NY], double target, double e0[{N}_NX])
{{
    int i;
    for (i = 0; i < {N}_NX; ++i) e0[i] = {"s->xhat[i]" if obs is not None else "y[i]"};
    {"(void)y;" if obs is not None else "(void)s;"}
    e0[{N}_RIGID] -= target;
}}

void {name}_qp(const double e0[{N}_NX], double u_prev, double q[{N}_NZ], double l[{N}_NC], double u[{N}_NC])
{{
    int i, j;
    for (i = 0; i < {N}_NZ; ++i) {{
        double a = 0.0;
        for (j = 0; j < {N}_NX; ++j) a += {name}_Q_E[i][j] * e0[j];
        q[i] = a + {name}_Q_0[i];
    }}
    for (i = 0; i < {N}_NC; ++i) {{
        double a = 0.0, b = 0.0;
        for (j = 0; j < {N}_NX; ++j) {{
            a += {name}_L_E[i][j] * e0[j];
            b += {name}_U_E[i][j] * e0[j];
        }}
        l[i] = {name}_L_0[i] + a + {name}_L_U[i] * u_prev;
        u[i] = {name}_U_0[i] + b + {name}_U_U[i] * u_prev;
    }}
}}

int {name}_unconstrained(const double e0[{N}_NX], const double l[{N}_NC], const double u[{N}_NC], double z[{N}_NZ])
{{
    int i, j;
    for (i = 0; i < {N}_NZ; ++i) {{
        double a = 0.0;
        for (j = 0; j < {N}_NX; ++j) a += {name}_Z_FREE[i][j] * e0[j];
        z[i] = a;
    }}
    for (i = 0; i < {N}_NC; ++i) {{
        double g = 0.0;
        for (j = 0; j < {N}_NZ; ++j) g += {name}_G[i][j] * z[j];
        if (!(g >= l[i] && g <= u[i])) return 0;  /* NaN fails too */
    }}
    return 1;
}}

/* t within the rate bound from u_prev, then within the torque bound */
static double {name}_clip(double t, double u_prev)
{{
    if (t < u_prev - {_num(rate)}) t = u_prev - {_num(rate)};
    if (t > u_prev + {_num(rate)}) t = u_prev + {_num(rate)};
    if (t < -{N}_TORQUE_MAX) t = -{N}_TORQUE_MAX;
    if (t > {N}_TORQUE_MAX) t = {N}_TORQUE_MAX;
    return t;
}}

double {name}_fallback(const double e0[{N}_NX], double u_prev)
{{
    double a = 0.0, t;
    int j;
    for (j = 0; j < {N}_NX; ++j) a += {name}_K[j] * e0[j];
    t = -a;
    if (!(fabs(t) <= 1e300)) return u_prev;
    return {name}_clip(t, u_prev);
}}

void {name}_update({name}_state *s, const double y[{N}_NY], double torque)
{{
{_mpc_update_body(name, obs is not None)}
    s->u_prev = torque;
}}

double {name}_step({name}_state *s, const double y[{N}_NY], double target, {name}_solver solver, void *ctx, int *kind)
{{
    double e0[{N}_NX], q[{N}_NZ], l[{N}_NC], u[{N}_NC], z[{N}_NZ], torque;
    int k;
    {name}_error(s, y, target, e0);
    {name}_qp(e0, s->u_prev, q, l, u);
    if ({name}_unconstrained(e0, l, u, z)) {{
        torque = {name}_clip(z[0], s->u_prev);
        k = 0;
    }} else if (solver != 0 && solver(ctx, q, l, u, z) == 0 && fabs(z[0]) <= 1e300) {{
        torque = {name}_clip(z[0], s->u_prev);  /* a solver meets the bounds to its tolerance */
        k = 1;
    }} else {{
        torque = {name}_fallback(e0, s->u_prev);
        k = 2;
    }}
    if (kind != 0) *kind = k;
    {name}_update(s, y, torque);
    return torque;
}}
"""
    return "".join(out) + body


def _mpc_update_body(name: str, observer: bool) -> str:
    N = name.upper()
    if not observer:
        return "    (void)y;"
    return f"""    double xn[{N}_NX];
    int i, j, r;
    for (i = 0; i < {N}_NX; ++i) {{
        double ax = 0.0, li = 0.0;
        for (j = 0; j < {N}_NX; ++j) ax += {name}_AP[i][j] * s->xhat[j];
        for (r = 0; r < {N}_NY; ++r) {{
            double cx = 0.0;
            for (j = 0; j < {N}_NX; ++j) cx += {name}_CO[r][j] * s->xhat[j];
            li += {name}_LO[i][r] * (y[r] - cx - {name}_DO[r] * torque);
        }}
        xn[i] = ax + {name}_BP[i] * torque + li;
    }}
    for (i = 0; i < {N}_NX; ++i) s->xhat[i] = xn[i];"""


def _mpc_driver(name: str) -> str:
    N = name.upper()
    return f"""/* driver.c: replays test_vectors.csv through {name}_step and prints the largest error.
 * Build:  cc -std=c99 -O2 {name}.c driver.c -lm -o driver
 * Run:    ./driver [test_vectors.csv] [--dump | --dump-qp]
 * The driver has no QP solver: where the Python MPC solved its QP (kind 1) the recorded torque stands in for
 * the solver's answer, so the replay checks everything else: the estimate, the QP data (their unconstrained
 * minimiser and the fallback must give the recorded torque where they gave it in Python), and which of the
 * three gave each torque. Exit status 0 when every torque is within 1e-12 of the largest |torque| and every
 * kind agrees. --dump: the torque and kind of each sample; --dump-qp: q, l, u of each sample, %.17g. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "{name}.h"

static char line[1 << 16];

static int recorded(void *ctx, const double q[{N}_NZ], const double l[{N}_NC], const double u[{N}_NC],
                    double z[{N}_NZ])
{{
    const double *rec = (const double *)ctx;  /* {{torque, kind}} of the recorded sample */
    (void)q; (void)l; (void)u;
    if (rec[1] != 1.0) return 1;
    z[0] = rec[0];
    return 0;
}}

int main(int argc, char **argv)
{{
    const char *path = argc > 1 ? argv[1] : "test_vectors.csv";
    int dump = argc > 2 && strcmp(argv[2], "--dump") == 0, dump_qp = argc > 2 && strcmp(argv[2], "--dump-qp") == 0;
    double y[{N}_NY], target, rec[2], torque, err, max_err = 0.0, max_torque = 0.0;
    long n = 0, wrong_kind = 0;
    int k, kind;
    {name}_state s;
{_c_open_record(name)}    while (fgets(line, sizeof line, f)) {{
{_c_parse_row(N, ["&target", "&rec[0]", "&rec[1]"])}        if (dump_qp) {{
            double e0[{N}_NX], q[{N}_NZ], l[{N}_NC], u[{N}_NC];
            {name}_error(&s, y, target, e0);
            {name}_qp(e0, s.u_prev, q, l, u);
            for (k = 0; k < {N}_NZ; ++k) printf("%.17g ", q[k]);
            for (k = 0; k < {N}_NC; ++k) printf("%.17g ", l[k]);
            for (k = 0; k < {N}_NC; ++k) printf("%.17g%s", u[k], k + 1 < {N}_NC ? " " : "\\n");
        }}
        torque = {name}_step(&s, y, target, recorded, rec, &kind);
        if (dump) printf("%.17g %d\\n", torque, kind);
        if ((double)kind != rec[1]) ++wrong_kind;
        err = fabs(torque - rec[0]);
        if (err > max_err) max_err = err;
        if (fabs(rec[0]) > max_torque) max_torque = fabs(rec[0]);
        ++n;
    }}
    fclose(f);
    printf("samples %ld max_abs_error %.3g max_abs_torque %.6g relative %.3g wrong_kind %ld\\n", n, max_err,
           max_torque, max_torque > 0.0 ? max_err / max_torque : max_err, wrong_kind);
    return max_err <= 1e-12 * max_torque && wrong_kind == 0 ? 0 : 1;
}}
"""


def _mpc_readme(name: str, m, data: dict, sensors: list[str]) -> str:
    M, nz, nc = data["moves"], data["G"].shape[1], data["G"].shape[0]
    nt = m.tip_points.size if m.tip_deflection_max is not None else 0
    rows = [f"| 0 … {M - 1} | torque of move j | `-τ_max ≤ v_j ≤ τ_max` |",
            f"| {M} … {2 * M - 1} | rate at move j's start | `-τ̇_max T ≤ v_j − v_(j−1) ≤ τ̇_max T` (`v_(−1)` = `u_prev`) |"]
    if nt:
        rows += [f"| {2 * M} … {2 * M + nt - 1} | tip deflection, upper | `δ_k − s ≤ δ_max` at the grid samples k |",
                 f"| {2 * M + nt} … {2 * M + 2 * nt - 1} | tip deflection, lower | `δ_k + s ≥ −δ_max` |",
                 f"| {2 * M + 2 * nt} | slack | `s ≥ 0` |"]
    return f"""# {name}: the MPC's QP, as exported by flexctrl {__version__}

Each sample (T = {m.dt!r} s) the MPC solves

    min ½ zᵀ P z + qᵀ z   subject to   l ≤ G z ≤ u

with `P` ({nz} × {nz}) and `G` ({nc} × {nz}) constant (`{name}_P`, `{name}_G` in `{name}.c`, row-major) and

    e0 = x̂ − target · e_rigid                  (x̂: {"the Kalman estimate, `s->xhat`" if m.observer is not None else "the readings y, the plant's states"}; e_rigid = state {list(m.plant.state_labels).index("rigid_angle")})
    q  = Q_E e0 + Q_0
    l  = L_0 + L_E e0 + L_U u_prev             (u_prev: the torque applied last, `s->u_prev`)
    u  = U_0 + U_E e0 + U_U u_prev

(`{name}_qp` computes them; a bound of magnitude {_C_INF:g} is no bound, OSQP's `OSQP_INFTY` convention).
Unknowns `z = [v_0 … v_{M - 1}{", s" if nt else ""}]`: `v_j` the torque held over move block j
(blocks of {list(m.blocks)} samples, {m.horizon} in all){", s the one slack of the soft tip bound (weight ρ = " + format(m.slack_weight, "g") + " 1/m, an exact L∞ penalty)" if nt else ""}.
The torque to apply is `z[0]`.  Rows of `G`:

| rows | what | bound |
|---|---|---|
{chr(10).join(rows)}

State order of e0 / x̂: {", ".join(m.plant.state_labels)}.  Readings y[]: {", ".join(sensors)}.

**The step** (`{name}_step`): (1) the unconstrained minimiser `z = Z_FREE e0` (slack 0); when `l ≤ G z ≤ u` it is
the QP's solution (a convex QP) and no solver is needed; (2) else your solver, a `{name}_solver` callback;
(3) if there is none or it fails, the fallback: the LQR `−K e0` clipped to the rate and torque bounds.  Then
`{name}_update`: the Kalman filter (predictor form) fed the applied torque and the readings of this sample.
This is `flexctrl.mpc.MPCController.step`, the same sums; `driver.c` replays `test_vectors.csv` (columns: the
readings, `target`, `torque`, `kind` — 0 unconstrained, 1 QP solver, 2 fallback) with the recorded torque
standing in for the solver.

**The solver**: {(MPC_OSQP_NOTE if m.qp_solver == "osqp" else MPC_SOLVER_NOTE).replace("NAME", name)}.
"""


def export_mpc_c(m, name: str, out_dir: str | Path, *, test_run: ClosedLoopResult | np.ndarray | None = None,
                 label: str = "out_dir") -> list[Path]:
    """Write an MPC's QP data, state estimate and step as C99: ``NAME.h``, ``NAME.c``, ``QP.md``, ``driver.c``,
    ``test_vectors.csv``.  ``NAME_step`` takes the QP solver as a callback: with ``qp_solver="osqp"`` OSQP's own
    generated code is written too (``osqp/``, ``NAME_osqp.c``, ``driver_osqp.c``; :data:`MPC_OSQP_NOTE`); PIQP
    generates none (:data:`MPC_SOLVER_NOTE`).

    Parameters
    ----------
    m : flexctrl.mpc.MPCController
    name : str
        C identifier.
    out_dir : str or Path
        Written whole or not at all.
    test_run : ClosedLoopResult or array_like, shape (n_y + 1, n_s), optional
        The readings of the test vectors (a closed-loop run of ``m``, or rows ``[*readings, target]``); default
        1000 seeded random readings.  Their ``torque`` and ``kind`` are :func:`mpc_replay`'s.
    label : str
        How an error names ``out_dir``.

    Returns
    -------
    list of Path
    """
    name = check_c_name(name)
    sensors = _sensors(m)
    readings, targets = _test_readings(m, test_run)
    torque, kind = mpc_replay(m, readings, targets)
    data = m.affine_qp()
    table = np.vstack([readings, targets, torque]).T
    csv = ",".join([*sensors, "target", "torque", "kind"]) + "\n" + "".join(
        ",".join(format(float(v), ".17g") for v in row) + f",{k}\n" for row, k in zip(table, kind))
    files = {f"{name}.h": _mpc_header(name, m, data, sensors), f"{name}.c": _mpc_source(name, m, data),
             "QP.md": _mpc_readme(name, m, data, sensors), "driver.c": _mpc_driver(name), "test_vectors.csv": csv}
    osqp = m.qp_solver == "osqp"
    if osqp:
        files |= {f"{name}_osqp.c": _osqp_glue(name, m), "driver_osqp.c": _osqp_driver(name)}
    with StagedOutput(out_dir, label=label) as stage:
        for fname, text in files.items():
            (stage / fname).write_text(text)
        if osqp:
            m.osqp_codegen(stage / "osqp", prefix=f"{name}_osqp_")
        stage.publish()
    return [Path(out_dir) / f for f in files] + ([Path(out_dir) / "osqp"] if osqp else [])


def _osqp_glue(name: str, m) -> str:
    N = name.upper()
    starts = np.concatenate([[0], np.cumsum(m.blocks)[:-1]])
    return f"""/* {name}_osqp.c: {name}_solver for OSQP's generated code (osqp/), warm-started as the Python MPC is:
 * the last solution shifted by one sample (each move read one sample later), the slack as it was.
 * Build: cc -std=c99 -O2 -Iosqp -Iosqp/inc/public -Iosqp/inc/private {name}.c {name}_osqp.c \
 *        osqp/{name}_osqp_workspace.c \
 *        osqp/src/[a-z]*.c driver_osqp.c -lm -o driver_osqp */
#include "{name}.h"
#include "osqp.h"
#include "{name}_osqp_workspace.h"

static const int {name}_START[{len(starts)}] = {{{", ".join(str(int(v)) for v in starts)}}};
static const int {name}_LEN[{len(starts)}] = {{{", ".join(str(int(v)) for v in m.blocks)}}};

/* ctx: a {name}_osqp_memory; returns 0 when OSQP solved (or solved inaccurately), as the Python MPC accepts */
int {name}_osqp_solve(void *ctx, const double q[{N}_NZ], const double l[{N}_NC], const double u[{N}_NC],
                      double z[{N}_NZ])
{{
    double *last = (double *)ctx;  /* [{N}_NZ] the last solution, then a flag: 1 when there is one */
    double q_half[{N}_NZ];
    int j, st;
    /* OSQP's workspace holds P/2 (the Python solver's setup: the same minimiser, the cost halved), so q/2 */
    for (j = 0; j < {N}_NZ; ++j) q_half[j] = 0.5 * q[j];
    osqp_update_data_vec(&{name}_osqp_solver, q_half, l, u);
    if (last[{N}_NZ] == 1.0) {{
        double w[{N}_NZ];
        for (j = 0; j < {N}_NMOVES; ++j) {{
            /* move j's first sample, one sample on: still in block j unless j's block is one sample long */
            int k = {name}_START[j] + 1, b = j;
            while (b + 1 < {N}_NMOVES && k >= {name}_START[b + 1]) ++b;
            if (k >= {name}_START[{N}_NMOVES - 1] + {name}_LEN[{N}_NMOVES - 1]) b = {N}_NMOVES - 1;
            w[j] = last[b];
        }}
        for (j = {N}_NMOVES; j < {N}_NZ; ++j) w[j] = last[j];
        osqp_warm_start(&{name}_osqp_solver, w, OSQP_NULL);
    }}
    osqp_solve(&{name}_osqp_solver);
    st = (int){name}_osqp_solver.info->status_val;
    if (st != OSQP_SOLVED && st != OSQP_SOLVED_INACCURATE) return 1;
    for (j = 0; j < {N}_NZ; ++j) last[j] = z[j] = {name}_osqp_solver.solution->x[j];
    last[{N}_NZ] = 1.0;
    return 0;
}}
"""


def _osqp_driver(name: str) -> str:
    N = name.upper()
    return f"""/* driver_osqp.c: the whole MPC in C, OSQP's generated solver included, on the readings of test_vectors.csv;
 * prints the largest torque difference to the Python MPC's (the solvers agree to their tolerance, 1e-6). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include "{name}.h"

int {name}_osqp_solve(void *ctx, const double q[{N}_NZ], const double l[{N}_NC], const double u[{N}_NC],
                      double z[{N}_NZ]);
static char line[1 << 16];

int main(int argc, char **argv)
{{
    const char *path = argc > 1 ? argv[1] : "test_vectors.csv";
    double y[{N}_NY], target, rec[2], torque, err, max_err = 0.0, last[{N}_NZ + 1] = {{0.0}};
    long n = 0, kinds[3] = {{0, 0, 0}};
    int k, kind;
    {name}_state s;
{_c_open_record(name)}    while (fgets(line, sizeof line, f)) {{
{_c_parse_row(N, ["&target", "&rec[0]", "&rec[1]"])}        {{  /* the Python MPC warm-starts from the unconstrained minimiser too, where it took it */
            double e0[{N}_NX], q[{N}_NZ], l[{N}_NC], u[{N}_NC], z[{N}_NZ];
            {name}_error(&s, y, target, e0);
            {name}_qp(e0, s.u_prev, q, l, u);
            if ({name}_unconstrained(e0, l, u, z)) {{
                for (k = 0; k < {N}_NZ; ++k) last[k] = z[k];
                last[{N}_NZ] = 1.0;
            }}
        }}
        torque = {name}_step(&s, y, target, {name}_osqp_solve, last, &kind);
        ++kinds[kind];
        err = fabs(torque - rec[0]);
        if (err > max_err) max_err = err;
        if (argc > 2) printf("%.17g %d\\n", torque, kind);
        ++n;
    }}
    fclose(f);
    printf("samples %ld max_abs_error %.3g unconstrained %ld qp %ld fallback %ld\\n", n, max_err, kinds[0],
           kinds[1], kinds[2]);
    return 0;
}}
"""
