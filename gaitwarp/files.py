"""Atomic file writes: checkpoints, reports and benchmark results are written to a hidden temporary file beside
their destination and renamed over it, so a crash or a full disk mid-write leaves the previous file intact
instead of a truncated one."""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
from typing import Any, BinaryIO, Callable

__all__ = ["save_json", "write_atomically"]


def write_atomically(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> pathlib.Path:
    """Write ``path`` with ``write``, called on a binary file, atomically.

    The data goes to a hidden temporary file beside ``path`` (same folder, hence same file system), which is
    flushed and fsynced, then renamed over ``path``; the folder is fsynced too where the OS allows, so the
    rename itself survives a power loss. On any error the temporary file is removed and the error re-raised;
    an existing ``path`` is then untouched. Missing parent folders are created. Returns the destination path.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A hidden name (leading dot) so that globbing for results never picks up a half-written file.
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            # mkstemp creates the file 0600; the result gets the mode a plain open() would give it.
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp_name, 0o666 & ~umask)
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)
    return path


def save_json(path: str | os.PathLike, report: Any, indent: int = 2) -> pathlib.Path:
    """Write ``report`` as JSON (``indent`` spaces, a final newline) to ``path`` with :func:`write_atomically`."""
    text = json.dumps(report, indent=indent) + "\n"
    return write_atomically(path, lambda f: f.write(text.encode()))


def _fsync_dir(folder: pathlib.Path) -> None:
    """Fsync a folder so a rename inside it is durable (a no-op where folders cannot be opened, e.g. Windows)."""
    try:
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
