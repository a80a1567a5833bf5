"""Atomic file output and strict JSON: a failed run leaves no half-written result, no NaN leaves as JSON."""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["StagedOutput", "atomic_write", "json_dumps", "strict_json", "write_csv", "write_text"]


def atomic_write(path: str | Path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` then rename the finished file onto ``path``.

    Parameters
    ----------
    path : str or Path
        Destination; its folder is created if missing.
    write : callable
        Writes the complete file to the temporary path it is given.

    Returns
    -------
    Path
        The destination.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text(path: str | Path, text: str) -> Path:
    """Write a text file atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def write_csv(path: str | Path, columns: dict) -> Path:
    """Write named columns as a CSV file (header row, full precision), atomically.

    Parameters
    ----------
    path : str or Path
    columns : dict of str to array_like, each shape (n,)

    Returns
    -------
    Path
    """
    data = np.column_stack([np.asarray(c, dtype=float) for c in columns.values()])
    header = ",".join(columns)
    return atomic_write(path, lambda tmp: np.savetxt(tmp, data, delimiter=",", header=header, comments="", fmt="%.12g"))


def strict_json(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, ±inf) replaced by ``None``, recursively.

    Strict JSON has no NaN: a quantity that does not exist is ``null``.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return strict_json(obj.item())
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    return obj


def json_dumps(obj: Any, **kwargs: Any) -> str:
    """Strict JSON text of ``obj`` (non-finite floats become ``null``; never a bare ``NaN``)."""
    return json.dumps(strict_json(obj), allow_nan=False, **kwargs)


_STAGE_TAG = ".flexctrl-stage-"


def _stage_prefix(out: Path) -> str:
    return f".{out.name}{_STAGE_TAG}"


def _remove_stale_stages(out: Path) -> None:
    """Remove staging folders of earlier runs into ``out`` whose process no longer exists."""
    try:
        candidates = list(out.parent.glob(_stage_prefix(out) + "*"))
    except OSError:
        return
    for stage in candidates:
        owner = stage / ".pid"
        try:
            pid = int(owner.read_text())
        except (OSError, ValueError):
            pid = None
        if pid is not None and pid != os.getpid() and _alive(pid):
            continue  # a run in progress
        shutil.rmtree(stage, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class _OutputError(OSError):
    """An output-folder error already phrased for the user (not to be wrapped again)."""


class StagedOutput:
    """A folder of results published whole or not at all.

    Files are written into a hidden staging folder beside ``out``;
    :meth:`publish` then renames it onto ``out`` in one step (or, when
    ``out`` already exists, moves the files in after checking that every
    destination can take them).  Use as a context manager
    (``with StagedOutput(out) as stage: write(stage / "a.csv"); stage.publish()``):
    leaving it without publishing, by an error, Ctrl-C or SIGTERM, removes the
    staging folder.  A staging folder left by a killed run is removed by the
    next run into the same ``out``.  Errors name ``out``, never the staging path.

    Parameters
    ----------
    out : str or Path
        Destination folder (created with its parents on publishing).
    label : str
        How errors name the destination (the option or parameter it came from).
    """

    def __init__(self, out: str | Path, label: str = "output folder") -> None:
        self.out = Path(out)
        self.label = label
        self._target = Path(os.path.abspath(out))
        self.stage: Path | None = None
        self._created: list[Path] = []

    def _error(self, reason: str) -> OSError:
        return _OutputError(f"{self.label} {self.out}: {reason}")

    def __enter__(self) -> StagedOutput:
        target = self._target
        if target.exists() and not target.is_dir():
            raise self._error("exists and is not a folder")
        try:
            missing = [p for p in [target.parent, *target.parent.parents] if not p.exists()]
            target.parent.mkdir(parents=True, exist_ok=True)
            self._created = sorted(missing, key=lambda p: len(p.parts), reverse=True)
            _remove_stale_stages(target)
            self.stage = Path(tempfile.mkdtemp(prefix=_stage_prefix(target), dir=target.parent))
            (self.stage / ".pid").write_text(str(os.getpid()))
        except OSError as exc:
            self._discard()
            raise self._error(f"cannot write there: {exc.strerror or exc}") from None
        return self

    @property
    def path(self) -> Path:
        """The staging folder (write everything here)."""
        if self.stage is None:
            raise RuntimeError("StagedOutput.path outside its with block")
        return self.stage

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def publish(self) -> None:
        """Make the staged files the content of ``out``."""
        target, stage = self._target, self.path
        try:
            (stage / ".pid").unlink()
            if not target.exists():
                os.rename(stage, target)
            else:
                files = sorted(stage.iterdir())
                for f in files:  # every destination checked before anything moves
                    dest = target / f.name
                    if dest.is_dir() and not dest.is_symlink():
                        raise self._error(f"{f.name} is a folder there: cannot replace it with a file")
                if not os.access(target, os.W_OK | os.X_OK):
                    raise self._error("cannot write there: permission denied")
                for f in files:
                    os.replace(f, target / f.name)
        except _OutputError:
            raise
        except OSError as exc:
            raise self._error(f"cannot write there: {exc.strerror or exc}") from None
        shutil.rmtree(stage, ignore_errors=True)  # emptied, or already renamed away
        self.stage = None
        self._created = []

    def final(self, staged: Path) -> Path:
        """Where a file written into the staging folder ends up."""
        return self.out / Path(staged).name

    def _discard(self) -> None:
        if self.stage is not None:
            shutil.rmtree(self.stage, ignore_errors=True)
            self.stage = None
        for folder in self._created:  # parents this run created, if still empty
            try:
                folder.rmdir()
            except OSError:
                break
        self._created = []

    def __exit__(self, exc_type, exc, tb) -> bool:
        stage = self.stage
        self._discard()
        if isinstance(exc, OSError) and stage is not None and str(stage) in str(exc):
            # the staging folder is an internal detail: name the folder the user asked for
            raise self._error(f"cannot write there: {exc.strerror or 'write failed'}") from None
        return False
