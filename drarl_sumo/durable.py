"""Durable writes: what every module that stores data uses (nothing stored is half-written)."""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path


def fsync_dir(folder: Path) -> None:
    """Make a rename or a new file in ``folder`` durable (POSIX); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):  # some filesystems cannot fsync a folder
            os.fsync(fd)
    finally:
        os.close(fd)


def write_bytes_atomic(
    path: Path,
    data: bytes,
    *,
    tmp_dir: Path | None = None,
    mode: int | None = None,
    owner: tuple[int, int] | None = None,
) -> Path:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one.

    The bytes go to a uniquely named temporary file in the same folder (which must exist; or in
    ``tmp_dir``, which must be on the same filesystem), are flushed and fsynced, and the file is
    renamed over ``path``; on any failure the temporary file is removed and an existing ``path``
    is left untouched.

    ``mode`` (e.g. ``0o640``) is set exactly, whatever the umask, and ``owner`` ``(uid, gid)`` is
    given to the temporary file before a byte is written: a secret is never readable by others,
    not even for a moment, and a rewritten file keeps the group its reader needs. Without them
    the file gets ``0o666`` minus the umask and the writer's owner.
    """
    path = Path(path)
    tmp = (path.parent if tmp_dir is None else Path(tmp_dir)) / f".{path.name}.{secrets.token_hex(6)}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 if mode is None else 0o600)
    except OSError as err:  # name the file the caller asked for, not the hidden temporary one
        raise OSError(err.errno, err.strerror, str(path)) from err
    try:
        with os.fdopen(fd, "wb") as f:
            if owner is not None:
                os.fchown(f.fileno(), *owner)
            if mode is not None:
                os.fchmod(f.fileno(), mode)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        if err.filename is not None and str(err.filename) == str(tmp):
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)
    return path


def write_text_atomic(
    path: Path, text: str, *, mode: int | None = None, owner: tuple[int, int] | None = None
) -> Path:
    """:func:`write_bytes_atomic` of UTF-8 text."""
    return write_bytes_atomic(path, text.encode("utf-8"), mode=mode, owner=owner)


def fsync_tree(folder: Path) -> None:
    """fsync every file under ``folder`` and every folder in it (a tree written by another library)."""
    folder = Path(folder)
    for path in sorted(folder.rglob("*"), reverse=True):
        if path.is_file():
            with path.open("rb") as f:
                os.fsync(f.fileno())
        elif path.is_dir():
            fsync_dir(path)
    fsync_dir(folder)
    fsync_dir(folder.parent)
