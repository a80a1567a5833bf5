"""Files in and out: bounded reads of what a model names, atomic output, strict JSON.

Input: a model file and the data files it names are read only if they are
regular files of bounded size, opened without blocking (a FIFO or a device is
refused before it is opened), and a data file only from inside the model's own
folder (no absolute path, no ``..`` or symbolic link leading out of it).
Output: a failed run leaves no half-written result, and no NaN leaves as JSON.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import RequestError

__all__ = ["RefusedFile", "StagedOutput", "atomic_write", "json_dumps", "read_confined_file", "read_regular_file",
           "strict_json", "write_csv", "write_text"]

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_NONBLOCK = getattr(os, "O_NONBLOCK", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_DIRECTORY = getattr(os, "O_DIRECTORY", 0)
_BY_FOLDER = _NOFOLLOW != 0 and os.open in os.supports_dir_fd and os.stat in os.supports_dir_fd


class RefusedFile(RequestError):
    """A file that is not read: not a regular file, too large, or outside the folder it must be in (the reason).

    ``too_large`` is true when the file was refused for its size alone.
    """

    def __init__(self, reason: str, *, too_large: bool = False) -> None:
        super().__init__(reason)
        self.too_large = too_large


def _bytes(n: int) -> str:
    """``3999 bytes (3.91 KiB)``: exact, and readable."""
    for unit, size in (("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n} bytes ({n / size:.3g} {unit})"
    return f"{n} bytes"


def _check_regular(info: os.stat_result, limit: int) -> None:
    mode = info.st_mode
    if not stat.S_ISREG(mode):
        kinds = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                 (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link"))
        kind = next((name for test, name in kinds if test(mode)), "a special file")
        raise RefusedFile(f"is {kind}: expected a regular file")
    if info.st_size > limit:
        raise RefusedFile(f"is {info.st_size} bytes: expected at most {_bytes(limit)}", too_large=True)


def read_regular_file(path: str | os.PathLike, limit: int, *, dir_fd: int | None = None,
                      follow: bool = True) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes; anything else is refused before it is read.

    The file is ``stat``-ed before it is opened, so a FIFO is never opened (opening one blocks until a
    writer comes) and a device never streams; it is opened non-blocking and checked again on the open
    descriptor (the same file, still regular), and at most ``limit + 1`` bytes are read.

    Parameters
    ----------
    path : str or path-like
        The file (relative to ``dir_fd`` if given).
    limit : int
        Largest size [bytes].
    dir_fd : int, optional
        An open folder ``path`` is relative to.
    follow : bool
        Follow a symbolic link as the last component (False: refuse it).

    Returns
    -------
    bytes

    Raises
    ------
    RefusedFile
        Not a regular file, or larger than ``limit``.
    OSError
        Missing, unreadable.
    """
    before = os.stat(path, dir_fd=dir_fd, follow_symlinks=follow)
    _check_regular(before, limit)
    fd = os.open(path, os.O_RDONLY | _NONBLOCK | _CLOEXEC | (0 if follow else _NOFOLLOW), dir_fd=dir_fd)
    try:
        opened = os.fstat(fd)
        _check_regular(opened, limit)
        if (opened.st_dev, opened.st_ino) != (before.st_dev, before.st_ino):
            raise RefusedFile("was replaced while it was opened")
        chunks, size = [], 0
        while chunk := os.read(fd, min(2**20, limit + 1 - size)):
            chunks.append(chunk)
            size += len(chunk)
            if size > limit:
                raise RefusedFile(f"grew beyond {_bytes(limit)} while it was read", too_large=True)
    finally:
        os.close(fd)
    return b"".join(chunks)


def read_confined_file(folder: str | os.PathLike, name: str, limit: int) -> tuple[Path, bytes]:
    """Read the regular file ``name`` names inside ``folder``, and nothing outside it.

    ``name`` must be relative; it is resolved (``..`` and symbolic links) and must stay inside the
    resolved ``folder``.  The file is then opened one folder at a time from ``folder`` without following
    any link (``O_NOFOLLOW`` with ``dir_fd``), so a link swapped in after the check cannot lead out.

    Parameters
    ----------
    folder : str or path-like
        The folder the file must be in (a model file's folder).
    name : str
        Path relative to ``folder``.
    limit : int
        Largest size [bytes].

    Returns
    -------
    path : Path
        The resolved file.
    data : bytes

    Raises
    ------
    RefusedFile
        An absolute path, a path leading outside ``folder``, not a regular file, or too large.
    OSError
        Missing, unreadable.
    """
    if not name or "\x00" in name:
        raise RefusedFile("expected a file name")
    if os.path.isabs(name) or Path(name).drive:
        raise RefusedFile("is an absolute path: expected a file in the model's folder, named relative to it")
    root = Path(os.path.realpath(folder))
    target = Path(os.path.realpath(root / name))
    try:
        parts = target.relative_to(root).parts
    except ValueError:
        raise RefusedFile(f"leads outside the model's folder {root}: expected a file inside it") from None
    if not parts:
        raise RefusedFile("is a folder: expected a regular file")
    if not _BY_FOLDER:
        return target, read_regular_file(target, limit)
    here = os.open(root, os.O_RDONLY | _DIRECTORY | _CLOEXEC)
    try:
        for part in parts[:-1]:
            inner = os.open(part, os.O_RDONLY | _DIRECTORY | _NOFOLLOW | _CLOEXEC, dir_fd=here)
            os.close(here)
            here = inner
        return target, read_regular_file(parts[-1], limit, dir_fd=here, follow=False)
    finally:
        os.close(here)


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
        Numbers (written to 12 significant digits), or, in a column that is not all numbers, text
        (``None`` as an empty cell).

    Returns
    -------
    Path
    """
    try:
        data = np.column_stack([np.asarray(c, dtype=float) for c in columns.values()])
    except (TypeError, ValueError):  # a column of words (a verdict): cell by cell
        return atomic_write(path, lambda tmp: _write_cells(tmp, columns))
    header = ",".join(columns)
    return atomic_write(path, lambda tmp: np.savetxt(tmp, data, delimiter=",", header=header, comments="", fmt="%.12g"))


def _write_cells(path: Path, columns: dict) -> None:
    def cell(v) -> str:
        if v is None:
            return ""
        if isinstance(v, (float, np.floating)) or (isinstance(v, (int, np.integer)) and not isinstance(v, bool)):
            return f"{float(v):.12g}"
        return str(v)

    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        writer.writerows([cell(v) for v in row] for row in zip(*columns.values()))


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


def _umask() -> int:
    """The process's file-mode creation mask (read by setting it, so set back at once)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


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
                # mkdtemp makes the stage private (0700); the published folder gets what mkdir would give it
                os.chmod(stage, 0o777 & ~_umask())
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
