"""Errors that cross module boundaries, in a module that imports nothing heavy, so the command
line can map them to exit statuses without loading the store or the query engine."""
from __future__ import annotations

__all__ = ["DatabaseBusy", "ReadOnlyError", "FilterError", "ExecutionError", "first_line"]


class DatabaseBusy(RuntimeError):
    """Another process holds the database's write lock."""


class ReadOnlyError(PermissionError):
    """A write asked of something that is only read (a release)."""


class FilterError(ValueError):
    """A filter that cannot be compiled or applied; ``position`` is the 0-based character offset."""

    def __init__(self, message: str, position: int | None = None):
        super().__init__(message)
        self.position = position


class ExecutionError(ValueError):
    """The chosen execution cannot be used (unreachable scheduler, missing scheduler file, workers
    that cannot see the data, a malformed ``--cluster``): raised before any item runs."""


def first_line(exc: BaseException) -> str:
    """An exception as the one line a rejection or an error message shows (its type if silent)."""
    text = str(exc)
    return text.splitlines()[0] if text else type(exc).__name__
