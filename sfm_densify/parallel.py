"""Running the per-view work in worker processes, in order, with retries.

The depth stage hands :func:`run_ordered` a stream of jobs and consumes the results in
the order of the stream, whatever order the workers finish in, so that every output
(depth files, ``views.jsonl``, the fused cloud) is the same for any worker count.

Threads: ``workers x threads per worker = cores``. :func:`thread_plan` gives the split
and :func:`limit_threads` applies it to numba, OpenCV, onnxruntime and BLAS in a process
(onnxruntime and BLAS read their variables when they start, so workers get them in
their environment before they import anything).

Failures: a job whose worker process dies (killed, out of memory, a crash in native
code) is run again alone in a fresh worker; if that worker dies too, the job's result is
a :class:`JobFailed` with the reason. A Python exception raised by a job reaches the
caller as it would with one process (the job function turns expected problems, such as
an unreadable image, into results itself). Nothing a dead worker was computing is
written: results travel back in memory and the coordinator writes them.
"""

from __future__ import annotations

import atexit
import logging
import os
import threading
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator, Optional

logger = logging.getLogger(__name__)

#: environment variables that set the thread count of the native libraries
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
              "SFM_DENSIFY_ORT_THREADS")
#: with ``workers=0`` (auto), fewer views than this run in the calling process (starting
#: workers costs about a second each)
AUTO_MIN_VIEWS = 16


def cpu_count() -> int:
    """Cores this process may use (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


def thread_plan(workers: int, n_jobs: int, cores: Optional[int] = None,
                auto_min_jobs: int = AUTO_MIN_VIEWS) -> tuple[int, int]:
    """(worker processes, threads per worker) for ``n_jobs`` jobs.

    ``workers`` 0 means one per core, in the calling process when fewer than
    ``auto_min_jobs`` jobs need computing; never more workers than jobs. Threads
    per worker are ``max(1, cores // workers)``, so that workers x threads <= cores.
    1 worker means the calling process itself.
    """
    cores = cores or cpu_count()
    if workers == 0:
        workers = cores if n_jobs >= auto_min_jobs else 1
    workers = max(1, min(workers, n_jobs))
    return workers, max(1, cores // workers)


def limit_threads(threads: int) -> None:
    """Set numba's and OpenCV's thread counts in this process (and the variables that
    onnxruntime sessions opened later read)."""
    import cv2
    import numba

    os.environ["SFM_DENSIFY_ORT_THREADS"] = str(threads)
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    cv2.setNumThreads(threads)


@dataclass
class JobFailed:
    """The result of a job that failed twice: ``reason`` says how (exception or dead worker)."""

    reason: str


_WORKER_STATE: dict = {}


def _exit_with_parent(parent: int) -> None:
    # a worker whose coordinator was killed (kill -9) would wait on its job queue for ever,
    # holding its memory: it exits once it has been handed to another parent
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(1)


def _init_worker(setup: Callable[[], Any], threads: int) -> None:
    # the context (a tile's TSDF grid, say) is released before the interpreter ends:
    # Open3D reports memory still held at exit as leaks on stderr
    atexit.register(_WORKER_STATE.clear)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True,
                     name="exit-with-parent").start()
    limit_threads(threads)
    try:
        _WORKER_STATE["context"] = setup()
    except Exception as exc:  # noqa: BLE001 - raised from the first job, as with one process
        _WORKER_STATE["setup_error"] = exc


def _run_in_worker(fn: Callable, job: Any) -> Any:
    if "setup_error" in _WORKER_STATE:
        raise _WORKER_STATE["setup_error"]
    return fn(_WORKER_STATE["context"], job)


def _hide_main() -> dict:
    """Keep spawned workers from running the caller's script again.

    A spawned child imports the parent's ``__main__`` (by its spec or file) before it
    runs anything; a user's script without an ``if __name__ == "__main__"`` guard would
    then densify again in every worker. Every job and setup here lives in this package,
    so the workers need nothing from ``__main__``: while the pool lives, its spec and
    file are hidden from multiprocessing (and put back afterwards).
    """
    import sys

    main = sys.modules.get("__main__")
    saved = {}
    for attr in ("__spec__", "__file__"):
        if main is not None and getattr(main, attr, None) is not None:
            saved[attr] = getattr(main, attr)
            setattr(main, attr, None)
    return saved


def _restore_main(saved: dict) -> None:
    import sys

    main = sys.modules.get("__main__")
    for attr, value in saved.items():
        setattr(main, attr, value)


def _mp_context():
    import multiprocessing as mp

    # spawn: numba's and Open3D's thread pools do not survive fork
    return mp.get_context("spawn")


class _Pool:
    """Worker processes; while it lives, the thread variables are set to the workers'
    share in this process's environment, which workers started on demand inherit."""

    def __init__(self, setup, workers: int, threads: int):
        self.args = (setup, workers, threads)
        self._saved = {k: os.environ.get(k) for k in THREAD_ENV}
        os.environ.update({k: str(threads) for k in THREAD_ENV})
        self._main = _hide_main()
        try:
            self.executor = self._start()
        except BaseException:
            self._restore()
            raise

    def _start(self, workers: Optional[int] = None) -> ProcessPoolExecutor:
        setup, n, threads = self.args
        return ProcessPoolExecutor(max_workers=workers or n, mp_context=_mp_context(),
                                   initializer=_init_worker, initargs=(setup, threads))

    def close(self) -> None:
        try:
            self.executor.shutdown(wait=True, cancel_futures=True)
        finally:
            self._restore()

    def _restore(self) -> None:
        _restore_main(self._main)
        for k, v in self._saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

    def restart(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
        self.executor = self._start()

    def alone(self, fn, job) -> Any:
        """Run one job (a retry) in a fresh single worker: its result, or JobFailed when its
        worker dies again."""
        ex = self._start(1)
        try:
            return ex.submit(_run_in_worker, fn, job).result()
        except BrokenProcessPool:
            return JobFailed("its worker process died twice (killed, out of memory, or a crash in native code)")
        finally:
            ex.shutdown(wait=True, cancel_futures=True)


class _Window:
    """The stream of items with at most ``size`` submitted jobs in flight, in order:
    ``pending`` holds ``[payload, future or None]`` (None for a pass-through item)."""

    def __init__(self, items: Iterable[tuple[bool, Any]], submit: Callable[[Any], Any], size: int):
        self.it, self.submit, self.size = iter(items), submit, size
        self.pending: deque = deque()
        self.exhausted = False

    def next(self) -> Optional[list]:
        """The oldest entry after topping up the jobs in flight; None at the end."""
        while not self.exhausted and sum(1 for _, f in self.pending if f is not None) < self.size:
            try:
                is_job, payload = next(self.it)
            except StopIteration:
                self.exhausted = True
                break
            self.pending.append([payload, self.submit(payload) if is_job else None])
        return self.pending.popleft() if self.pending else None

    def results(self, resolve: Callable[[Any, Any], Any]) -> Iterator[tuple[Any, Any]]:
        """``(payload, resolve(payload, future))`` per job, ``(payload, None)`` per
        pass-through item, in the order of the items."""
        while (entry := self.next()) is not None:
            payload, fut = entry
            yield payload, (None if fut is None else resolve(payload, fut))


_DASK_CONTEXTS: dict = {}
_DASK_LOCK = threading.Lock()


def _run_on_dask(setup: Callable[[], Any], token: str, fn: Callable, job: Any) -> Any:
    """A Dask task: the job, with its worker process's context built once per run.

    Tasks of one worker process run one at a time (the stages' caches and numba's
    threading layer are not thread-safe): start workers with ``--nthreads 1`` and as
    many ``--nworkers`` as cores.
    """
    with _DASK_LOCK:
        ctx = _DASK_CONTEXTS.get(token)
        if ctx is None:
            _DASK_CONTEXTS.clear()  # one run's stages at a time
            limit_threads(1)
            ctx = _DASK_CONTEXTS[token] = setup()
        return fn(ctx, job)


def dask_client(scheduler: str):
    """A ``distributed.Client`` of the scheduler at ``scheduler`` ("tcp://host:8786"), with a
    clear error when the ``[cluster]`` extra is missing or the scheduler does not answer."""
    from .errors import ConfigError

    try:
        from distributed import Client
    except ImportError as exc:
        raise ConfigError("option scheduler (--scheduler) needs Dask: pip install 'sfm-densify[cluster]'") from exc
    try:
        return Client(scheduler, timeout="20s")
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"option scheduler (--scheduler): no Dask scheduler answers at {scheduler} ({exc})") from exc


def _run_ordered_dask(client, fn, items, setup, window):
    import uuid

    from distributed import KilledWorker

    token = uuid.uuid4().hex
    setup_future = client.scatter(setup, broadcast=True)
    slots = sum(client.nthreads().values()) or 1
    stream = _Window(items, lambda job: client.submit(_run_on_dask, setup_future, token, fn, job, pure=False),
                     window or 2 * slots)

    def resolve(payload, fut):
        try:
            return fut.result()
        except KilledWorker as exc:
            # the scheduler already retried it on other workers (distributed.scheduler.allowed-failures)
            return JobFailed(f"its Dask workers died running it ({exc})")

    try:
        yield from stream.results(resolve)
    finally:
        for _, f in stream.pending:
            if f is not None:
                f.cancel()


def run_ordered(fn: Callable[[Any, Any], Any], items: Iterable[tuple[bool, Any]], *, setup: Callable[[], Any],
                workers: int = 1, threads: Optional[int] = None, window: Optional[int] = None,
                client=None) -> Iterator[tuple[Any, Any]]:
    """Yield ``(item, result)`` for every item of ``items``, in their order.

    Parameters
    ----------
    fn : ``fn(context, job) -> result``; picklable (a module-level function) for workers.
    items : ``(is_job, payload)`` pairs: jobs are computed, other payloads pass through
        (their result is None) in their place in the order.
    setup : ``setup() -> context``, called once per worker process (and once here for
        ``workers=1``); picklable.
    workers : processes; 1 runs every job in the calling process.
    threads : threads per worker (default ``cores // workers``), applied in each worker.
    window : jobs in flight at most (default ``2 * workers``); bounds the memory held by
        finished results that wait for an earlier, slower one.
    client : a ``distributed.Client``: the jobs run as Dask tasks on its workers instead
        (``workers`` and ``threads`` are the cluster's own); ``setup`` is scattered once.

    A job whose worker dies is retried once, alone; if it dies again its result is
    :class:`JobFailed`. Exceptions propagate.
    """
    if client is not None:
        yield from _run_ordered_dask(client, fn, items, setup, window)
        return
    if workers <= 1:
        context = setup()
        for is_job, payload in items:
            if not is_job:
                yield payload, None
                continue
            yield payload, fn(context, payload)
        return

    threads = threads or max(1, cpu_count() // workers)
    pool = _Pool(setup, workers, threads)
    stream = _Window(items, lambda job: pool.executor.submit(_run_in_worker, fn, job), window or 2 * workers)

    def resolve(payload, fut):
        try:
            return fut.result()
        except BrokenProcessPool:
            # which job killed the pool is unknown: every unfinished one runs again alone
            logger.warning("a worker process died; rerunning the views it may have held one by one")
            pending = stream.pending
            redo = [payload] + [p for p, f in pending if f is not None and not _finished_ok(f)]
            results = {id(p): f.result() for p, f in pending if f is not None and _finished_ok(f)}
            results.update({id(p): pool.alone(fn, p) for p in redo})
            pool.restart()
            for entry in pending:
                if entry[1] is not None:
                    entry[1] = _Done(results[id(entry[0])])
            return results[id(payload)]

    try:
        yield from stream.results(resolve)
    finally:
        pool.close()


def _finished_ok(fut) -> bool:
    return fut.done() and not fut.cancelled() and fut.exception() is None


class _Done:
    """A finished result in place of a future (after a pool restart)."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value

    def done(self) -> bool:
        return True

    def cancelled(self) -> bool:
        return False

    def exception(self):
        return None
