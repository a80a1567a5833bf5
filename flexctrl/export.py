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
from .control_law import back_calculation, controller_matrices, saturated_step
from .errors import RequestError

__all__ = ["check_c_name", "export_c", "replay"]


_C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if inline int long "
    "register restrict return short signed sizeof static struct switch typedef union unsigned void volatile while "
    "_Bool _Complex _Imaginary main".split())

#: Readings of the test vectors when no closed-loop run is given: samples, seed.
_RANDOM_SAMPLES, _RANDOM_SEED = 1000, 20261222


def _sensors(controller: control.StateSpace) -> list[str]:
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
    FILE *f = fopen(path, "r");
    if (!f) {{
        perror(path);
        return 2;
    }}
    if (!fgets(line, sizeof line, f)) {{
        fprintf(stderr, "%s: empty\\n", path);
        return 2;
    }}
    {name}_init(&s);
    while (fgets(line, sizeof line, f)) {{
        char *p = line, *end;
        double *cols[{N}_NY + 2];
        for (k = 0; k < {N}_NY; ++k) cols[k] = &y[k];
        cols[{N}_NY] = &target;
        cols[{N}_NY + 1] = &expected;
        for (k = 0; k < {N}_NY + 2; ++k) {{
            *cols[k] = strtod(p, &end);
            if (end == p) {{
                fprintf(stderr, "%s: row %ld, column %d: not a number\\n", path, n + 1, k + 1);
                return 2;
            }}
            p = (*end == ',') ? end + 1 : end;
        }}
        torque = {name}_step(&s, y, target);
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


def _test_readings(controller: control.StateSpace, test_run) -> tuple[np.ndarray, np.ndarray]:
    """Readings (n_y, n_s) and targets (n_s,) for the test vectors."""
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
        saturation and anti-windup): what the C driver must reproduce.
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
    torque, _ = replay(controller, readings, targets, torque_max=torque_max, aw=aw)
    table = np.vstack([readings, targets, torque]).T
    csv = ",".join([*_sensors(controller), "target", "torque"]) + "\n" + "".join(
        ",".join(format(float(v), ".17g") for v in row) + "\n" for row in table)
    files = {f"{name}.h": _header(name, controller, torque_max, aw), f"{name}.c": _source(name, controller, torque_max, aw),
             "driver.c": _driver(name), "test_vectors.csv": csv}
    with StagedOutput(out_dir, label=label) as stage:
        for fname, text in files.items():
            (stage / fname).write_text(text)
        stage.publish()
    return [Path(out_dir) / f for f in files]
