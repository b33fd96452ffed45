"""Key custody: the 32-byte salt that keys every subject pseudonym, record id and UID hash.

Whoever holds the salt can recompute the pseudonym of a guessed identifier (HMAC-SHA256 is fast:
every 7-digit patient number is tried in seconds) and so re-identify the subjects of any copy of
the data. The salt therefore never leaves the machine by accident: releases (``dentdb share``)
never contain it, reading a database never needs it (only ingesting does), and it can be kept
outside the database folder, in a key file named by ``--key-file`` or the ``DENTDB_KEY_FILE``
environment variable. ``dentdb key export`` / ``dentdb key import`` move it between the two places
deliberately.

A database whose key is kept outside records a *check value* of the key in its ``dentdb.json``
(an HMAC of a fixed text under the key): a wrong key file is refused instead of silently giving
every subject a new pseudonym. The check value identifies the key, not any subject: testing a
guessed patient identifier still needs the key itself.
"""
from __future__ import annotations

import contextlib
import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path

from . import atomic

__all__ = ["KEY_BYTES", "KEY_ENV", "key_file_from_env", "create_key", "read_key", "write_key",
           "key_check", "KeyFileError"]

KEY_BYTES = 32
KEY_ENV = "DENTDB_KEY_FILE"
_CHECK_TEXT = b"dentdb key check value v1"


class KeyFileError(ValueError):
    """A key file that is missing, of the wrong size or not the database's key."""


def key_file_from_env() -> Path | None:
    """The key file named by the ``DENTDB_KEY_FILE`` environment variable, if set."""
    value = os.environ.get(KEY_ENV, "").strip()
    return Path(value) if value else None


def key_check(key: bytes) -> str:
    """The check value of ``key`` that a database stores to recognise its key file."""
    return hmac.new(key, _CHECK_TEXT, hashlib.sha256).hexdigest()[:32]


def read_key(path: Path) -> bytes:
    """The key stored in ``path``.

    Raises
    ------
    KeyFileError
        When the file is missing or does not hold exactly 32 bytes.
    """
    path = Path(path)
    try:
        key = path.read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f"{path}: key file not found") from None
    except IsADirectoryError:
        raise KeyFileError(f"{path}: is a folder, not a key file") from None
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{path}: a key file holds {KEY_BYTES} bytes, this one {len(key)}")
    return key


def write_key(path: Path, key: bytes) -> None:
    """Write ``key`` to a new file ``path`` readable by its owner only (0600), atomically.

    Never overwrites: ``link()`` fails on an existing name, so of two processes creating the same
    key file one wins and the other gets FileExistsError.
    """
    path = Path(path)
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{path}: a key holds {KEY_BYTES} bytes, not {len(key)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = atomic.temporary_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, stat.S_IRUSR | stat.S_IWUSR)
    try:
        os.write(fd, key)
        os.fsync(fd)
        os.close(fd)
        fd = -1
        os.link(tmp, path)
        atomic.fsync_dir(path.parent)
    finally:
        if fd >= 0:
            os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def create_key(path: Path) -> bytes:
    """The key in ``path``, made from 32 random bytes first if the file does not exist."""
    with contextlib.suppress(FileExistsError):
        write_key(path, secrets.token_bytes(KEY_BYTES))
    return read_key(path)
