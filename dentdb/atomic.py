"""Crash-safe file writing: a file appears under its final name only once it is whole and on disk.

Every writer of dentdb (record files, the catalogue, group results, prior and statismo files,
FEBio decks, VTU files) goes through :func:`atomic_path`: the content is written to a temporary
name in the destination folder (``.<name>.<pid>.<token>.tmp``, which no reader lists), flushed to
disk with ``fsync``, renamed over the final name with ``os.replace`` (atomic on POSIX) and the
folder entry itself is fsync'ed. A process killed at any moment leaves either the old file, the
new file or a stray temporary file, never half a file under the final name.
"""
from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import Callable, Iterator

__all__ = ["atomic_path", "write_bytes", "write_text", "fsync_dir", "temporary_name", "is_temporary",
           "TEMP_SUFFIX"]

TEMP_SUFFIX = ".tmp"


def _fsync(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder: str | os.PathLike) -> None:
    """fsync a folder, so that a rename inside it survives a power cut."""
    _fsync(folder)


def temporary_name(final: Path) -> Path:
    """The hidden temporary sibling of ``final`` that :func:`atomic_path` writes first."""
    return final.with_name(f".{final.name}.{os.getpid()}.{secrets.token_hex(4)}{TEMP_SUFFIX}")


def is_temporary(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a temporary file left by an interrupted :func:`atomic_path`."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(TEMP_SUFFIX)


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike,
                validate: Callable[[Path], None] | None = None) -> Iterator[Path]:
    """Yield a temporary path to write; on a clean exit it becomes ``final`` atomically.

    Parameters
    ----------
    final : path
        Where the file appears when complete. Its folder is created if missing.
    validate : callable(path), optional
        Called on the complete temporary file before the rename; an exception it raises leaves
        ``final`` untouched.

    Notes
    -----
    The caller opens the yielded path itself (``h5py.File(tmp, "w")``, ``open(tmp, "w")``) and
    must close it before the block ends. On any exception the temporary file is removed and the
    previous ``final`` (if any) stays as it was.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(final)
    try:
        yield tmp
        if validate is not None:
            validate(tmp)
        _fsync(tmp)
        os.replace(tmp, final)
        fsync_dir(final.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def write_bytes(final: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``final`` atomically; returns the final path."""
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)
    return Path(final)


def write_text(final: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``final`` atomically; returns the final path."""
    with atomic_path(final) as tmp:
        tmp.write_text(text, encoding=encoding)
    return Path(final)
