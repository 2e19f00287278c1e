"""Writing files so that a crash, a power cut or a full disk leaves the old file or the new one,
never half of either.

    atomic_write_bytes(path, data)        # raises OSError; the caller words the error
    file_sha256(path)                     # a file's digest (maps, models in recordings and caches)
    write_json_file(path, obj, what="the summary")   # raises SeeTreeError naming the file

The sequence: a temporary file beside the target (same file system, so the rename is atomic),
write, flush, fsync, rename over the target, then fsync the directory so that the rename itself
survives a power cut (not every file system allows that; it is then skipped).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

from seetree_appliance.errors import SeeTreeError

NEW_FILE_MODE = 0o644  # mkstemp makes files 0600; maps, configs and reports are shared documents


# Fault injection (the selftest's disk scenarios): errnos a read-only file system or a refused
# directory raises when the temporary file is created; any other errno (ENOSPC, EDQUOT) is
# raised at the write, as a full disk or a quota would.
_FAULTS_AT_CREATE = (errno.EROFS, errno.EACCES, errno.EPERM)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, follow_symlinks: bool = True,
                       new_file_mode: int | None = NEW_FILE_MODE, temp_suffix: str = ".tmp",
                       fault: int | None = None) -> Path:
    """Replace `path` with `data` atomically and return the path written. A symbolic link is
    followed (the file it names is replaced) unless `follow_symlinks` is False. An existing
    file keeps its mode; a new one gets `new_file_mode` (None: private, 0600). On any error the
    temporary file is removed and the OSError raised. `fault` (an errno) fails the write the way
    that disk would, for fault injection."""
    target = Path(os.path.realpath(path)) if follow_symlinks else Path(os.path.abspath(path))
    if fault in _FAULTS_AT_CREATE:
        raise OSError(fault, os.strerror(fault), str(target.parent))
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=temp_suffix, dir=target.parent)
    try:
        if fault is not None:
            os.close(fd)
            raise OSError(fault, os.strerror(fault), tmp)
        try:
            mode = stat.S_IMODE(os.stat(target).st_mode)
        except FileNotFoundError:
            mode = new_file_mode
        if mode is not None:
            os.chmod(tmp, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:  # Ctrl-C included: never leave a temporary behind
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_directory(target.parent, strict=False)
    return target


def fsync_directory(directory: str | os.PathLike, *, strict: bool = True) -> None:
    """Make a rename in `directory` durable. With strict=False a file system that refuses
    (some do not allow fsync on a directory) is ignored."""
    try:
        dfd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        if strict:
            raise


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks (maps, models). Raises OSError."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_json_file(path: str | os.PathLike, obj: Any, *, what: str = "the output") -> Path:
    """`obj` as indented JSON, atomically, creating missing parent directories. A failure is a
    SeeTreeError that names the file and the cause; an earlier file at `path` is left intact."""
    path = Path(path)
    text = json.dumps(obj, indent=2) + "\n"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write_bytes(path, text.encode("utf-8"))
    except OSError as exc:
        raise SeeTreeError(f"{path}: could not write {what}: {exc.strerror or exc}. Check that the directory is "
                           f"writable and the disk has space; nothing else was changed.") from None
