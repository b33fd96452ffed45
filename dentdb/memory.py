"""This process's resident memory: its high-water mark, and handing freed memory back.

A stage measured with these (:class:`dentdb.pipeline` records each stage's peak) sees the memory the
operating system counts against the process, which is what runs out on a user's machine.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import resource
import sys
import time

__all__ = ["freeze_long_lived_objects", "measured", "release_freed_memory", "reset_peak_memory", "status_mb",
           "peak_memory_mb"]


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none (musl, macOS, Windows)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None


def release_freed_memory() -> None:
    """Hand memory that the C heap holds freed back to the operating system (glibc only).

    numpy's arrays below glibc's mmap threshold, which grows up to 32 MB after a larger block is
    freed (the crops of a jaw are below it), and ITK's many small queue blocks come from the heap,
    and glibc keeps freed heap pages resident: after a volume-wide step, tens to hundreds of MB
    of freed temporaries stay counted against the process until the next step happens to reuse
    them, and add to that step's own peak.
    """
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@functools.lru_cache(maxsize=1)
def freeze_long_lived_objects() -> None:
    """Keep the objects alive now out of every later full garbage collection (once per process).

    The imports of the analysis (SciPy, scikit-image, SimpleITK, trimesh, open3d) leave ~150,000
    objects that each full collection traverses for 0.11 s, whether or not it frees anything:
    the collections meshing asks for and those Python starts itself cost 4 % of a bone block's
    ingest. Collected first, so no garbage is kept; frozen objects are still freed when their
    last reference goes.
    """
    gc.collect()
    gc.freeze()


def reset_peak_memory() -> None:
    """Reset the high-water mark VmHWM (Linux >= 4.0); elsewhere nothing."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def status_mb(field: str) -> float | None:
    """A memory field of /proc/self/status (Linux) in MB, or None where there is none."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        pass
    return None


def peak_memory_mb() -> float:
    """Peak resident memory (MB) since the last :func:`reset_peak_memory` (Linux), or since the
    process started."""
    peak = status_mb("VmHWM")
    if peak is not None:
        return peak
    # elsewhere: the peak since the process started (kB on Linux, bytes on macOS)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(peak / (1024.0 ** 2 if sys.platform == "darwin" else 1024.0), 1)


class measured:
    """``with measured(costs, "segment"):`` adds the block's wall time, CPU time and peak resident
    memory (MB; the process's high-water mark, reset at the start where Linux allows it) to
    ``costs["segment"]``, with the resident memory at its start (``start_memory_mb``, where Linux
    tells it): the difference is what the stage itself added."""

    def __init__(self, costs: dict, name: str):
        self.costs, self.name = costs, name

    def __enter__(self):
        # what earlier stages freed is handed back first: it would count as this stage's
        release_freed_memory()
        reset_peak_memory()
        self.start_mb = status_mb("VmRSS")
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, kind, exc, tb):
        self.costs[self.name] = {"wall_s": round(time.perf_counter() - self.wall, 3),
                                 "cpu_s": round(time.process_time() - self.cpu, 3),
                                 "peak_memory_mb": peak_memory_mb()}
        if self.start_mb is not None:
            # Linux sums per-thread RSS counters lazily: a stage that frees memory can read a
            # high-water mark a few pages below the resident memory its start read.
            self.costs[self.name]["peak_memory_mb"] = max(self.costs[self.name]["peak_memory_mb"],
                                                          self.start_mb)
            self.costs[self.name]["start_memory_mb"] = self.start_mb
        return False
