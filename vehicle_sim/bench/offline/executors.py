"""Where a sweep's independent runs execute: one interface, local processes or a Dask cluster.

    ex = make_executor("local", workers=2)          # default: this machine's cores
    ex = make_executor("dask", address="tcp://scheduler:8786")  # an existing Dask cluster
    for result in ex.map_unordered(run_job, jobs): ...

``map_unordered`` yields each result as soon as it is done (for the progress
bar), in no particular order; callers key results by their job. A function
given to an executor must be importable by its workers (a module-level
function) and its arguments picklable. With ``dask`` and no address a
LocalCluster of ``workers`` single-threaded processes is started for the run
and closed after it: the same code path as a remote cluster, on one machine.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from dbc.common.errors import OpenerError

KINDS = ("local", "dask")


class ExecutorError(OpenerError, RuntimeError):
    """The executor cannot run (missing package, unreachable scheduler); one line."""


def _worker_ignores_sigint(parent: int | None = None) -> None:
    # Ctrl-C reaches the whole process group: the parent handles it (and ends the
    # workers); a worker would only print a KeyboardInterrupt traceback of its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent is not None and sys.platform.startswith("linux"):
        # Dead with the command (PR_SET_PDEATHSIG): one killed with SIGKILL would leave its
        # workers computing a study for nobody; gone at once if it died before this line.
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:
            os._exit(0)


def _say(line: str) -> None:
    print(f"opener: {line}", file=sys.stderr, flush=True)


class LocalExecutor:
    def __init__(self, workers: int | None = None, say: Callable[[str], None] = _say) -> None:
        """``say``: where the one line goes when the runs cannot have processes of their own."""
        self.workers = workers or os.cpu_count() or 1
        self.say = say

    def map_unordered(self, fn: Callable, items: Iterable[Any]) -> Iterator[Any]:
        items = list(items)
        if self.workers <= 1 or len(items) <= 1:
            yield from map(fn, items)
            return
        try:
            ex = ProcessPoolExecutor(min(self.workers, len(items)), initializer=_worker_ignores_sigint,
                                     initargs=(os.getpid(),))
        except OSError as exc:
            # The pool's queues are POSIX semaphores: without /dev/shm (a minimal container) they
            # cannot be made. The same runs one after another in this process give the same
            # numbers, only later.
            self.say(f"no process pool ({exc.strerror or exc}: POSIX shared memory, /dev/shm, is needed for one): "
                     f"the {len(items)} runs go one after another in this process")
            yield from map(fn, items)
            return
        try:
            for fut in as_completed([ex.submit(fn, it) for it in items]):
                yield fut.result()
        except BaseException:
            # Ctrl-C, a failed run, or a consumer that stopped: the pool's own exit would
            # wait for every queued run (a study's 100, an hour); no queued run starts and
            # the running ones are ended. The pool has no public way to end its workers.
            for proc in list((getattr(ex, "_processes", None) or {}).values()):
                proc.terminate()
            ex.shutdown(wait=False, cancel_futures=True)
            raise
        ex.shutdown(wait=True)

    def describe(self) -> str:
        return f"{self.workers} local worker process{'es' if self.workers != 1 else ''}"


class DaskExecutor:
    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise ExecutorError("the dask executor needs dask.distributed: pip install 'opener-hil[dask]'") from None
        self.workers = workers or os.cpu_count() or 1
        self.address = address

    def check(self) -> None:
        """Reach the scheduler now (before any work is planned): ExecutorError if it cannot be."""
        if not self.address:
            return
        from distributed import Client  # deferred: optional extra

        try:
            Client(self.address, timeout="5s").close()
        except OSError as exc:
            raise ExecutorError(f"cannot reach the Dask scheduler {self.address}: {exc}") from None

    def map_unordered(self, fn: Callable, items: Iterable[Any]) -> Iterator[Any]:
        from distributed import Client, LocalCluster  # deferred: optional extra
        from distributed import as_completed as dask_completed

        items = list(items)
        cluster = None
        try:
            if self.address:
                client = Client(self.address, timeout="5s")
            else:
                cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                       dashboard_address=None, host="127.0.0.1")
                client = Client(cluster)
        except OSError as exc:
            raise ExecutorError(f"cannot reach the Dask scheduler {self.address or '(local)'}: {exc}") from None
        try:
            futures = client.map(fn, items, pure=False)
            for fut in dask_completed(futures):
                yield fut.result()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

    def describe(self) -> str:
        return f"Dask cluster at {self.address}" if self.address else f"Dask LocalCluster of {self.workers} workers"


def make_executor(kind: str = "local", workers: int | None = None, address: str | None = None):
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "dask":
        ex = DaskExecutor(workers, address)
        ex.check()
        return ex
    raise ExecutorError(f"unknown executor '{kind}' (choose from {', '.join(KINDS)})")
