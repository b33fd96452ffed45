"""Where per-item work runs: this process, a local process pool, or a Dask cluster.

The work of a batch (one ingest task per series, one alignment per shape, ...) is a pure function
of its item. :func:`run_tasks` runs it where the caller chose (:class:`Execution`) and yields each
item with its result as it finishes, so the coordinating process (the only one that holds the
database lock and writes the catalogue) handles results in one place whatever ran them:

* ``Execution(jobs=1)``: in this process, one item after the other;
* ``Execution(jobs=N)``: N spawn-started local worker processes;
* ``Execution(cluster="local:N")``: a ``dask.distributed.LocalCluster`` of N single-threaded
  worker processes, started and stopped here (the distributed path on one machine);
* ``Execution(scheduler=ADDRESS)``: an existing Dask cluster, by scheduler address
  (``tcp://10.0.0.5:8786``) or scheduler file (``--scheduler-file`` of ``dask scheduler``).

Dask retries an item whose worker died (killed, out of memory) on another worker; an item that
kills :data:`ALLOWED_WORKER_DEATHS` workers is given up and yielded with :class:`WorkerDied`.
"""
from __future__ import annotations

import contextlib
import functools
import multiprocessing
import os
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

from .errors import ExecutionError, first_line

__all__ = ["Execution", "WorkerDied", "ExecutionError", "run_tasks", "map_ordered",
           "ALLOWED_WORKER_DEATHS"]

#: An item is given up after this many of its workers died while working on it.
ALLOWED_WORKER_DEATHS = 3
CONNECT_TIMEOUT_S = 5  # seconds to reach a scheduler before saying it is unreachable


class WorkerDied(RuntimeError):
    """The worker processes running an item died (killed, out of memory) as often as allowed."""


@dataclass
class Execution:
    """Where a batch runs.

    Attributes
    ----------
    jobs : int
        Local worker processes (1: this process); used when neither cluster nor scheduler is set.
    cluster : str, optional
        ``"local:N"``: a Dask LocalCluster with N worker processes for the batch.
    scheduler : str, optional
        Address (``tcp://host:port``) or scheduler-file path of a running Dask cluster.
    shared_paths : tuple of str
        Paths the workers must see (input folders, the database folder); checked on every Dask
        worker before any item runs.
    """

    jobs: int = 1
    cluster: str | None = None
    scheduler: str | None = None
    shared_paths: tuple = ()

    def __post_init__(self):
        if self.jobs < 1:
            raise ExecutionError(f"jobs must be >= 1, got {self.jobs}")
        if self.cluster is not None and self.scheduler is not None:
            raise ExecutionError("give either a Dask scheduler or a local cluster, not both")
        if self.cluster is not None:
            self.local_workers()  # checks the form early

    @property
    def distributed(self) -> bool:
        return self.cluster is not None or self.scheduler is not None

    def local_workers(self) -> int:
        """N of ``cluster="local:N"``."""
        kind, _, count = str(self.cluster).partition(":")
        if kind != "local" or not count.isdigit() or int(count) < 1:
            raise ExecutionError(f"cluster {self.cluster!r}: expected local:N with N >= 1 "
                                 "(e.g. local:2)")
        return int(count)


def run_tasks(function: Callable, items: list, execution: Execution,
              announce: Callable[[str], None] | None = None) -> Iterator[tuple[object, object]]:
    """Run ``function(item)`` for every item; yield ``(item, result)`` as each finishes.

    A result is the function's return value, or the exception that stopped it (a
    :class:`WorkerDied` when its workers died). Closing the generator early (an exception or
    Ctrl-C in the caller) cancels the items not yet run.

    Parameters
    ----------
    function : callable
        A module-level function (it is pickled to the workers).
    items : list
        Picklable work items.
    execution : Execution
    announce : callable(str), optional
        Told once where the work runs (e.g. the Dask dashboard link).

    Raises
    ------
    ExecutionError
        Before any item runs, when the execution cannot be used.
    """
    if not items:
        return
    if execution.distributed:
        yield from _run_on_dask(function, items, execution, announce)
    elif execution.jobs == 1 or len(items) == 1:
        for item in items:
            try:
                result = function(item)
            except Exception as exc:  # noqa: BLE001 - handed to the caller with its item
                result = exc
            yield item, result
    else:
        yield from _run_in_pool(function, items, execution.jobs)


def map_ordered(function: Callable, arg_tuples: list, execution: Execution | None = None,
                progress: Callable[[int, int], None] | None = None) -> list:
    """``[function(*args) for args in arg_tuples]``, run where ``execution`` says, in input order.

    For group work (one alignment or correspondence per member): the first failure is raised
    after the batch, as it would be in a loop. ``progress(done, total)`` is called as items end.
    """
    execution = execution or Execution()
    indexed = [(i, args) for i, args in enumerate(arg_tuples)]
    results: list = [None] * len(indexed)
    failure = None
    for n, ((i, _), result) in enumerate(run_tasks(functools.partial(_indexed_call, function),
                                                   indexed, execution), start=1):
        if isinstance(result, BaseException) and failure is None:
            failure = result
        results[i] = result
        if progress is not None:
            progress(n, len(indexed))
    if failure is not None:
        raise failure
    return results


def _indexed_call(function: Callable, item: tuple):
    """Module level, so that it pickles to worker processes with the function it calls."""
    return function(*item[1])


def _run_in_pool(function: Callable, items: list, jobs: int):
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(items)), mp_context=context)
    n_finished = 0
    try:
        pending = {pool.submit(function, item): item for item in items}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                item = pending.pop(future)
                try:
                    result = future.result()
                except BrokenProcessPool:
                    if n_finished == 0:  # the workers could not even start
                        raise RuntimeError(
                            "the worker processes died before finishing any item; when this is "
                            "called with jobs > 1 from a script, put the call under "
                            "`if __name__ == \"__main__\":`, or use jobs=1") from None
                    result = WorkerDied("worker process died (killed or out of memory)")
                except Exception as exc:  # noqa: BLE001 - handed to the caller with its item
                    result = exc
                n_finished += 1
                yield item, result
    except BaseException:
        # Interrupted (Ctrl-C) or broken: drop the queued items instead of waiting for them.
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


@contextlib.contextmanager
def _dask_client(execution: Execution):
    """A connected ``distributed.Client`` for the execution (and its LocalCluster, if any)."""
    import dask
    from distributed import Client, LocalCluster

    if execution.cluster is not None:
        # Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536, which hands every large
        # temporary back to the kernel to be faulted in again (segmentation ran 1.8x slower so),
        # and with one BLAS/OpenMP thread: unset, the workers allocate and thread as --jobs
        # processes do. The workers' statistical profiler (a stack sample every 10 ms) cost the
        # series 13-19 % more CPU than in a --jobs process; it is off. The event loop's health
        # tick (every 20 ms), the system monitor and the memory monitor (every 0.5 s and 0.1 s) wake
        # a thread that takes the GIL from the series' own: every 1-2 s is enough for batch work
        # (8 bone blocks: 1.19x the --jobs 2 time with them as they were, 1.06x so).
        with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_WORKER_DEATHS - 1,
                              "distributed.logging.distributed": "error",
                              "distributed.worker.profile.enabled": False,
                              "distributed.admin.tick.interval": "1s",
                              "distributed.admin.system-monitor.interval": "2s",
                              "distributed.admin.system-monitor.gil.enabled": False,
                              "distributed.worker.memory.monitor-interval": "1s",
                              "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                              "distributed.nanny.pre-spawn-environ.OMP_NUM_THREADS": None,
                              "distributed.nanny.pre-spawn-environ.MKL_NUM_THREADS": None,
                              "distributed.nanny.pre-spawn-environ.OPENBLAS_NUM_THREADS": None}):
            cluster = LocalCluster(n_workers=execution.local_workers(), threads_per_worker=1,
                                   processes=True, dashboard_address=_dashboard_address(),
                                   silence_logs=40)
            try:
                with Client(cluster) as client:
                    yield client
            finally:
                cluster.close()
        return
    target = execution.scheduler
    try:
        if "://" in target:
            client = Client(target, timeout=CONNECT_TIMEOUT_S)
        else:
            if not Path(target).is_file():
                raise ExecutionError(f"scheduler {target}: no such scheduler file (give a "
                                     "tcp://HOST:PORT address or the file of --scheduler-file)")
            client = Client(scheduler_file=target, timeout=CONNECT_TIMEOUT_S)
    except ExecutionError:
        raise
    except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, ValueError from distributed
        raise ExecutionError(f"scheduler {target}: unreachable ({first_line(exc)})") from None
    with client:
        yield client


def _dashboard_address():
    # The dashboard needs bokeh; without it, no dashboard rather than a warning per start.
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return None
    return ":0"


def _run_on_dask(function: Callable, items: list, execution: Execution, announce):
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    with _dask_client(execution) as client:
        _check_workers(client, execution)
        if announce is not None:
            link = getattr(client, "dashboard_link", None) if _dashboard_address() else None
            where = execution.scheduler or execution.cluster
            announce(f"running on Dask ({where}, {len(client.scheduler_info()['workers'])} "
                     f"workers)" + (f"; dashboard {link}" if link else ""))
        futures = {client.submit(function, item, pure=False): item for item in items}
        try:
            for future in as_completed(list(futures)):
                item = futures.pop(future)
                try:
                    result = future.result()
                except KilledWorker:
                    result = WorkerDied(f"{ALLOWED_WORKER_DEATHS} worker processes died while "
                                        "working on it (killed or out of memory)")
                except Exception as exc:  # noqa: BLE001 - handed to the caller with its item
                    result = exc
                yield item, result
        finally:
            if futures:  # stopped early (Ctrl-C, an error in the caller): cancel the rest
                client.cancel(list(futures))


def _check_workers(client, execution: Execution) -> None:
    workers = client.scheduler_info()["workers"]
    if not workers:
        raise ExecutionError(f"scheduler {execution.scheduler}: no workers connected")
    if not execution.shared_paths:
        return
    missing = client.run(_missing_paths, [str(p) for p in execution.shared_paths])
    for worker, paths in sorted(missing.items()):
        if paths:
            raise ExecutionError(f"worker {worker} cannot see {paths[0]} (workers need the input "
                                 "and database folders on shared storage, at the same paths)")


def _missing_paths(paths: Iterable[str]) -> list[str]:
    """Run on a worker: which of ``paths`` it cannot see."""
    return [p for p in paths if not os.path.exists(p)]


def in_worker_import() -> bool:
    """Whether this process is a spawn-started worker importing the caller's script (an unguarded
    batch there would start a batch of its own in every worker)."""
    main = sys.modules.get("__main__")
    return multiprocessing.parent_process() is not None and getattr(main, "__name__", "") == "__mp_main__"
