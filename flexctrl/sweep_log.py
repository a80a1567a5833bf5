"""The resumable row log of a sweep (``sweep.csv``): one flushed CSV line per finished sample, nothing lost.

A sweep's result is a table, one row per sample of the perturbed arm: the
sample id, its status and reason, the varied values, then the measured
physics (:data:`METRICS`: the full-order loop's stability verdict and largest
eigenvalue modulus, residual tip vibration, settling time, peak torque, final
hub-angle error, peak tip deflection, energy).  :class:`RowLog` writes each
finished row at once (flushed and synced), so a run killed half-way leaves
every row it finished; a resumed run reads them back, keeps the rows that are
whole and belong to this sweep (every resumed row is validated: status and
verdict from their vocabularies, the numbers finite and of the right sign,
the varied values those of this sweep's samples) and computes only the
others.  The file is created (or, resumed, first rewritten) only when the
first new row arrives, so a run that fails before it leaves the folder as it
was; a finished run rewrites it sorted by sample id, atomically.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from ._io import atomic_write
from .errors import RequestError
from .stability import STABILITY

__all__ = ["METRICS", "STATUSES", "RowLog", "read_rows", "sweep_columns", "sweep_row_problem"]

#: Per-sample metrics, the columns of ``sweep.csv`` after the varied values.
METRICS = (
    "stability",
    "max_abs_z",
    "residual_tip_rms_m",
    "residual_tip_peak_m",
    "settling_time_s",
    "peak_torque_nm",
    "final_hub_angle_error_rad",
    "peak_tip_deflection_m",
    "energy_j",
)

#: A row's ``status``: computed, or failed with its reason.
STATUSES = ("ok", "failed")

#: The text columns of ``sweep.csv`` (the rest are numbers; the sample id a whole number).
TEXT_COLUMNS = frozenset({"status", "reason", "stability"})

# what a finished move always measures (a plan has no stability verdict, a failed sample no move)
_MOVE_METRICS = tuple(m for m in METRICS if m not in ("stability", "max_abs_z"))
# metrics that are magnitudes (>= 0); only an unsettled move's settling time may be infinite
_MAGNITUDES = frozenset(METRICS) - {"stability", "final_hub_angle_error_rad"}
_MAY_BE_INFINITE = frozenset({"settling_time_s"})


def sweep_columns(keys: Sequence[str]) -> list[str]:
    """The columns of ``sweep.csv``: ``sample, status, reason``, the varied keys, then :data:`METRICS`."""
    return ["sample", "status", "reason", *keys, *METRICS]


def sweep_row_problem(row: Mapping) -> str | None:
    """What is wrong with a parsed ``sweep.csv`` row, or ``None`` for a row :func:`evaluate_sample` could write.

    Parameters
    ----------
    row : mapping
        As :func:`read_rows` gives it (``None`` for empty cells).

    Returns
    -------
    str or None
        The first problem found: a status or verdict outside its vocabulary
        (:data:`STATUSES`, ``flexctrl.stability.STABILITY``), a NaN, an
        infinite or negative magnitude, a verdict without its ``max_abs_z`` (or
        the reverse), a ``"stable"`` verdict with ``max_abs_z >= 1``, an ``ok``
        row missing a move metric, a failed row without a reason or with one.
    """
    status, stability = row.get("status"), row.get("stability")
    if status not in STATUSES:
        return f"status = {status!r:.40}: expected one of {', '.join(STATUSES)}"
    if stability is not None and stability not in STABILITY:
        return f"stability = {stability!r:.40}: expected one of {', '.join(STABILITY)} or empty"
    for m in METRICS[1:]:
        v = row.get(m)
        if v is None:
            continue
        if math.isnan(v) or (math.isinf(v) and m not in _MAY_BE_INFINITE) or (m in _MAGNITUDES and v < 0):
            return f"{m} = {v!r}: expected a finite number{' >= 0' if m in _MAGNITUDES else ''}"
    if (stability is None) != (row.get("max_abs_z") is None):
        return "stability and max_abs_z: expected both or neither"
    if stability == "stable" and row["max_abs_z"] >= 1:
        return f"stability = 'stable' with max_abs_z = {row['max_abs_z']!r}: expected max_abs_z < 1"
    measured = [row.get(m) is not None for m in _MOVE_METRICS]
    if status == "ok" and not all(measured):
        return "status = 'ok': expected every move metric"
    if status == "failed" and (any(measured) or not row.get("reason")):
        return "status = 'failed': expected its reason and no move metrics"
    if status == "ok" and row.get("reason"):
        return "status = 'ok' with a reason: expected none"
    return None


def _cell(value) -> str:
    if value is None:
        return ""
    return repr(float(value)) if isinstance(value, (float, np.floating)) else str(value)


def _parse(row: Mapping[str, str], text_columns: frozenset) -> dict:
    out = {}
    for k, v in row.items():
        if k == "sample":
            out[k] = int(v)
        elif k in text_columns:
            out[k] = v or (None if k == "stability" else "")
        else:
            out[k] = float(v) if v != "" else None
    return out


def _lines(path: Path) -> list[str]:
    """The file's complete lines (a line cut off by a crash dropped), decoded; refused with the line that is not text."""
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise RequestError(f"{path}: row {line}: not UTF-8 text: expected a CSV file written by flexctrl "
                           "(remove it or drop --resume)") from None
    # split on newlines only (str.splitlines would also split a reason at \x0c, \x85, \u2028, ...);
    # the last piece is "" after a complete file, else a row cut off by a crash
    return [line + "\n" for line in text.split("\n")[:-1]]


def _read(path: Path, text_columns: frozenset) -> tuple[list[str], list[tuple[int, dict]], list[tuple[int, str]]]:
    """Columns, ``(line, row)`` of the rows that parse, and ``(line, reason)`` of those that do not."""
    columns: list[str] | None = None
    rows, bad = [], []
    for number, line in enumerate(_lines(path), start=1):
        try:
            cells = next(csv.reader([line]), [])
        except csv.Error as exc:  # a field beyond csv.field_size_limit(), a NUL byte, ...
            raise RequestError(f"{path}: row {number}: {exc}: expected a CSV file written by flexctrl "
                               "(remove it or drop --resume)") from None
        if columns is None:
            columns = cells
            continue
        if len(cells) != len(columns):
            bad.append((number, f"{len(cells)} cells: expected {len(columns)}"))
            continue
        try:
            rows.append((number, _parse(dict(zip(columns, cells)), text_columns)))
        except ValueError as exc:
            bad.append((number, str(exc)))
    return columns or [], rows, bad


def read_rows(path: str | Path) -> tuple[list[str], list[dict]]:
    """Read ``sweep.csv``: its columns, and its complete rows (a cut-off last line, and lines that do not parse, dropped).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    columns : list of str
    rows : list of dict
        Typed values (``None`` for empty cells), in file order.

    Raises
    ------
    RequestError
        A file that is not UTF-8 text, or a line the CSV reader refuses (a field
        beyond :func:`csv.field_size_limit`), named by its row.
    """
    columns, rows, _ = _read(Path(path), TEXT_COLUMNS)
    return columns, [row for _, row in rows]


class RowLog:
    """A CSV log of rows keyed by their ``sample`` id, one flushed line per row, resumable.

    Nothing is written until the first :meth:`append`: then the file is
    created with its header (or, resumed, first rewritten atomically with the
    rows kept), so a run that fails before its first row leaves the file and
    its folder as they were.

    Parameters
    ----------
    path : Path
        The CSV file (its folder is created on the first row).
    columns : list of str
        ``sample`` first; the other columns in file order.
    samples : sequence of mapping
        Per sample id, the values the row must repeat (the varied keys).
    resume : bool
        Keep the valid rows of an existing file (see :attr:`dropped` for the others).
    text_columns : set of str
        Columns kept as text (the others are numbers; empty cells ``None``).
    check : callable, optional
        ``check(row)`` returns what is wrong with a parsed row, or ``None``
        (e.g. :func:`sweep_row_problem`); a row it refuses is dropped and recomputed.

    Attributes
    ----------
    rows : dict of int to dict
        The rows so far, by sample id.
    dropped : list of (int, str)
        Resumed lines not kept (line number, reason): cut into pieces, unparsable or refused by ``check``.

    Raises
    ------
    RequestError
        Resumed: a file of other columns, a sample id out of range or a row
        whose varied values are not this sweep's (written by another sweep), a
        file that is not text.
    """

    def __init__(self, path: Path, columns: list[str], samples: Sequence[Mapping[str, float]], resume: bool = False,
                 *, text_columns: frozenset = TEXT_COLUMNS, check: Callable[[Mapping], str | None] | None = None) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self.rows: dict[int, dict] = {}
        self.dropped: list[tuple[int, str]] = []
        self.resumed = bool(resume and self.path.is_file())
        self.file = None
        self.writer = None
        if self.resumed:
            self._load(samples, text_columns, check)

    def _load(self, samples, text_columns, check) -> None:
        found, rows, self.dropped = _read(self.path, text_columns)
        if found and found != self.columns:
            raise RequestError(f"{self.path}: columns {', '.join(found):.200}: expected {', '.join(self.columns)} "
                               "(written by another sweep; remove it or drop --resume)")
        for line, row in rows:
            i = row["sample"]
            if not 0 <= i < len(samples):
                raise RequestError(f"{self.path}: row {line}: sample {str(i):.20}: expected ids 0..{len(samples) - 1} "
                                   "(written by another sweep; remove it or drop --resume)")
            if any(row[key] is None for key in samples[i]):
                self.dropped.append((line, f"sample {i}: a varied value is missing"))
                continue
            for key, value in samples[i].items():
                if row[key] != float(value):
                    raise RequestError(f"{self.path}: sample {i}: {key} = {row[key]!r}, this sweep has {value!r} "
                                       "(written by another sweep; remove it or drop --resume)")
            problem = check(row) if check is not None else None
            if problem is not None:
                self.dropped.append((line, f"sample {i}: {problem}"))
                continue
            self.rows.setdefault(i, row)

    def _rewrite(self) -> None:
        def write(tmp: str) -> None:
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f, lineterminator="\n")
                w.writerow(self.columns)
                for i in sorted(self.rows):
                    w.writerow([_cell(self.rows[i][c]) for c in self.columns])
        atomic_write(self.path, write)

    def _open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.resumed:
            # rewrite what was kept, dropping a line cut off by the crash and refused rows, then append
            self._rewrite()
            self.file = self.path.open("a", newline="")
        else:
            self.file = self.path.open("w", newline="")
            self.file.write(",".join(self.columns) + "\n")
        self.writer = csv.writer(self.file, lineterminator="\n")

    def append(self, rows: Sequence[dict]) -> None:
        """Write new rows (a sample id already logged keeps its first row: a retried batch)."""
        new = [row for row in rows if row["sample"] not in self.rows]
        if not new:
            return
        if self.file is None:
            self._open()
        for row in new:
            self.rows[row["sample"]] = row
            self.writer.writerow([_cell(row[c]) for c in self.columns])
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self, sort: bool) -> None:
        """Close the file; ``sort``: rewrite it sorted by sample id, atomically (a finished run)."""
        if self.file is not None:
            self.file.close()
            self.file = None
        if sort:
            self._rewrite()
