"""Writing output files: checks before any work, and atomic replacement.

Every writer of the toolkit (scene files, fit reports, dataset records) goes through
:func:`write_atomic`, and the command line calls :func:`check_output` for each output path
before it starts rendering or fitting, so that a bad path fails in a second with a message
that names it, not after the work and not with a traceback.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

#: How much longer than an output's name its temporary file's name may be
#: (``.NAME.<12 hex digits>.tmp``, :func:`write_atomic`; image files add 14).
TEMP_NAME_EXTRA = 18


class NameTooLongError(OSError):
    """An output name too long for its temporary file's name to fit the file system."""


def check_output(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """``path`` as a :class:`~pathlib.Path` if a file can be written there.

    Raises:
        IsADirectoryError: ``path`` is a directory (which ``overwrite`` would not replace,
            so it is not asked for).
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        FileNotFoundError: the directory that would hold ``path`` does not exist.
        NotADirectoryError: that directory, or one above it, is a file.
        NameTooLongError: the name is so long that its temporary file's would not fit
            (it had failed after the work, naming the temporary file).
        PermissionError: that directory cannot be written to (no write permission, or a
            read-only file system: it had failed after the work, naming the temporary file).
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory")
    if os.path.lexists(path) and not overwrite:
        raise FileExistsError(f"{path} already exists; pass --force (overwrite=True) to "
                              "replace it")
    parent = path.parent
    if not parent.is_dir():
        for p in (parent, *parent.parents):  # (a file there had been "does not exist")
            if p.exists() and not p.is_dir():
                raise NotADirectoryError(f"{path}: {p} is a file, not a directory")
        raise FileNotFoundError(f"{path}: directory {parent} does not exist")
    _check_writable(path, parent)
    try:
        most = os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):  # (no pathconf: Windows)
        most = 255
    size = len(os.fsencode(path.name))
    if size + TEMP_NAME_EXTRA > most:
        raise NameTooLongError(f"{path}: file name too long ({size} bytes; at most "
                               f"{most - TEMP_NAME_EXTRA} here, since a temporary file named "
                               f"after it is written first)")
    return path


def _check_writable(path: Path, directory: Path, flag: str = "") -> None:
    """A :class:`PermissionError` naming ``path`` when files cannot be made in the existing
    ``directory`` (``os.access`` also answers for a read-only file system)."""
    if not os.access(directory, os.W_OK | os.X_OK):
        where = ("" if directory == path else f"its directory {directory} "
                 if directory == path.parent else
                 f"{directory}, the nearest directory that exists, ")
        raise PermissionError(f"{flag}{path}: {where}is not writable (no permission, or a "
                              f"read-only file system)")


def check_output_dir(path: str | os.PathLike, flag: str = "--out") -> None:
    """An output directory ``path`` can be made (``os.makedirs``) or is there, and can be
    written to.

    Raises:
        NotADirectoryError: ``path`` or a parent exists and is not a directory.
        PermissionError: ``path`` (or, where it is still to be made, the nearest parent
            that exists) cannot be written to: a review, the demo and the benchmark suite
            had found that out only after all their work.
    """
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists() and not p.is_dir():
            raise NotADirectoryError(f"{flag} {path}: {p} is a file, not a directory")
    existing = next((p for p in (path, *path.parents) if p.is_dir()), None)
    if existing is not None:
        _check_writable(path, existing, f"{flag} ")


def write_atomic(path: str | os.PathLike, data: bytes, overwrite: bool = False) -> None:
    """Write ``data`` to ``path`` atomically (a temporary file next to it, then
    :func:`os.replace`): a reader never sees a partial file and a failure leaves none.

    The checks of :func:`check_output` come first; the file gets the permissions a plain
    ``open()`` would give (``0o666`` less the umask).
    """
    path = check_output(path, overwrite)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def new_directories(path: str | os.PathLike) -> list[Path]:
    """The directories that making ``path`` (``os.makedirs``) creates: ``path`` and its
    missing parents, deepest first (for removing them again, if still empty, after a
    failure)."""
    made = []
    d = Path(path).absolute()
    while not d.exists() and d != d.parent:
        made.append(d)
        d = d.parent
    return made


def remove_empty(directories) -> None:
    """Remove those of ``directories`` (deepest first, as :func:`new_directories` gives
    them) that exist and are empty."""
    for d in directories:
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()
