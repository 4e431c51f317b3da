"""Engines: run ``convert_part`` over many tasks, on a local process pool or a Ray cluster.

Both engines take the same picklable tasks and the same top-level task function, keep at
most ``2 * workers`` tasks in flight (so a trainval-sized plan list is not serialised at
once), and yield results as they complete. A task whose worker dies (killed, out of
memory, a lost Ray node) runs again (pool: once, alone; Ray: RAY_TASK_RETRIES times); if it
dies again it gets a failed result instead of an exception, so the build still commits
and reports everything else.

The local pool uses the ``spawn`` start method, never ``fork``: the driver may hold the
nuScenes devkit (gigabytes for trainval) in memory, and a forked worker would inherit it.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import queue
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Literal, Protocol

from pipelines.tasks import (
    PartResult,
    PartTask,
    crashed_result,
    init_pool_worker,
    set_progress_sink,
)
from rvdata.errors import ConfigError

logger = logging.getLogger(__name__)

TaskFn = Callable[[PartTask], PartResult]
OnProgress = Callable[[str, int], None]  # (part_id, frames done so far)
EngineName = Literal["local", "ray"]
POLL_S = 0.25  # how often the driver looks at progress while waiting for results
# A Ray task whose worker process dies (killed, OOM, a lost node) runs again on another
# worker, this many times (as the pool reruns a crashed task once). convert_part never
# raises, so a bad scene is never retried; each retry writes a fresh attempt folder, and
# the dead attempt's folder is left for `rvdata gc`.
RAY_TASK_RETRIES = 2


class Engine(Protocol):
    name: str
    workers: int

    def run(self, fn: TaskFn, tasks: Iterable[PartTask],
            on_progress: OnProgress | None = None) -> Iterator[PartResult]:
        """Yield one result per task, in completion order; report live progress."""
        ...

    def close(self) -> None: ...


def default_workers() -> int:
    """The usable core count (the affinity mask where the OS exposes one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


class LocalPoolEngine:
    """A spawn-context process pool of ``workers`` processes on this machine."""

    name = "local"

    def __init__(self, workers: int | None = None, *, start_method: str = "spawn") -> None:
        self.workers = default_workers() if workers is None else workers
        if self.workers < 1:
            raise ConfigError(f"workers: expected >= 1, got {self.workers}")
        if start_method == "fork":
            raise ConfigError("the local engine does not fork: the driver may hold the devkit")
        self._context = multiprocessing.get_context(start_method)
        self._pool: ProcessPoolExecutor | None = None
        self._queue: Any = None  # progress from the workers, while a run reports it

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=self._context,
                initializer=init_pool_worker, initargs=(os.getpid(), self._queue),
            )
        return self._pool

    def run(self, fn: TaskFn, tasks: Iterable[PartTask],
            on_progress: OnProgress | None = None) -> Iterator[PartResult]:
        """Yield one result per task. When a worker dies the pool breaks and every task in
        flight fails with it; those tasks are rerun one at a time on a fresh pool, so only
        the one that kills its worker again is reported as failed."""
        if on_progress is not None and self._queue is None:
            self._discard_pool()  # workers get the queue when they start
            self._queue = self._context.Queue()
        suspects: list[PartTask] = []
        yield from self._run_batch(fn, iter(tasks), 2 * self.workers, suspects, on_progress)
        for task in suspects:
            retry: list[PartTask] = []
            yield from self._run_batch(fn, iter([task]), 1, retry, on_progress)
            for t in retry:
                yield crashed_result(t, "its pool worker process died (twice)")

    def _drain(self, on_progress: OnProgress | None) -> None:
        if on_progress is None or self._queue is None:
            return
        try:
            while True:
                part_id, frames = self._queue.get_nowait()
                on_progress(part_id, frames)
        except queue.Empty:
            return
        except Exception as e:  # a worker died mid-message: stop showing live progress
            logger.debug("progress queue broken: %s", e)
            self._queue = None

    def _run_batch(self, fn: TaskFn, pending: Iterator[PartTask], max_in_flight: int,
                   suspects: list[PartTask], on_progress: OnProgress | None
                   ) -> Iterator[PartResult]:
        in_flight: dict[Future[PartResult], PartTask] = {}

        def fill() -> None:
            while len(in_flight) < max_in_flight:
                task = next(pending, None)
                if task is None:
                    return
                in_flight[self._executor().submit(fn, task)] = task

        fill()
        while in_flight:
            done, _ = wait(in_flight, timeout=POLL_S, return_when=FIRST_COMPLETED)
            self._drain(on_progress)
            broken = False
            for fut in done:
                task = in_flight.pop(fut)
                try:
                    yield fut.result()
                except BrokenProcessPool:
                    broken = True
                    suspects.append(task)
                except Exception as e:  # e.g. a result that cannot be unpickled
                    yield crashed_result(task, f"{type(e).__name__}: {e}")
            if broken:
                suspects.extend(in_flight.values())
                logger.error("a pool worker died; the %d tasks in flight with it are retried "
                             "one at a time", len(suspects))
                in_flight.clear()
                self._discard_pool()
            fill()

    def _discard_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._queue is not None:
            self._queue.close()
            self._queue = None


class RayEngine:
    """Ray tasks (one CPU each) on a local ``ray.init`` or the cluster at ``address``.

    A Ray instance this engine starts is shut down by ``close``; one that was already
    running (``ray.is_initialized()``) is reused and left running.
    """

    name = "ray"

    def __init__(self, workers: int | None = None, *, address: str | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise ConfigError("--engine ray needs ray: pip install 'rvfuse[ray]'") from None
        self._ray = ray
        self._owns = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                      "logging_level": logging.WARNING}
            if address is None:
                kwargs["num_cpus"] = default_workers() if workers is None else workers
                use_loopback(ray)
            try:
                ray.init(address=address, **kwargs)
            except (ConnectionError, ValueError, RuntimeError) as e:
                raise ConfigError(f"cannot start or reach Ray at {address or 'local'}: {e}") from None
            self._owns = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = max(1, min(cpus, workers) if workers is not None else cpus)

    def run(self, fn: TaskFn, tasks: Iterable[PartTask],
            on_progress: OnProgress | None = None) -> Iterator[PartResult]:
        ray = self._ray
        remote = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES)(_run_in_ray_worker)
        buffer = None
        if on_progress is not None:  # a tiny actor (no CPU reserved) collects progress
            buffer = ray.remote(num_cpus=0)(ProgressBuffer).remote()
        pending = iter(tasks)
        in_flight: dict[Any, PartTask] = {}

        def submit_next() -> bool:
            task = next(pending, None)
            if task is None:
                return False
            in_flight[remote.remote(fn, task, buffer)] = task
            return True

        while len(in_flight) < 2 * self.workers and submit_next():
            pass
        try:
            yield from self._collect(in_flight, submit_next, buffer, on_progress)
        finally:
            if buffer is not None:
                ray.kill(buffer)

    def _collect(self, in_flight: dict[Any, PartTask], submit_next: Callable[[], bool],
                 buffer: Any, on_progress: OnProgress | None) -> Iterator[PartResult]:
        ray = self._ray
        while in_flight:
            done, _ = ray.wait(list(in_flight), num_returns=1, timeout=POLL_S)
            if buffer is not None and on_progress is not None:
                for part_id, frames in ray.get(buffer.drain.remote()):
                    on_progress(part_id, frames)
            for ref in done:
                task = in_flight.pop(ref)
                try:
                    yield ray.get(ref)
                except ray.exceptions.RayError as e:  # worker crash, lost node, OOM kill
                    logger.error("Ray task for %s failed: %s", task.part_id, e)
                    yield crashed_result(task, f"{type(e).__name__}: {str(e)[:2000]}")
            while len(in_flight) < 2 * self.workers and submit_next():
                pass
        if buffer is not None and on_progress is not None:  # what came with the last results
            for part_id, frames in ray.get(buffer.drain.remote()):
                on_progress(part_id, frames)

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False


class ProgressBuffer:
    """Ray actor: collects (part_id, frames) progress items until the driver drains them."""

    def __init__(self) -> None:
        self.items: list[tuple[str, int]] = []

    def put(self, item: tuple[str, int]) -> None:
        self.items.append(item)

    def drain(self) -> list[tuple[str, int]]:
        items, self.items = self.items, []
        return items


def _run_in_ray_worker(fn: TaskFn, task: PartTask, buffer: Any) -> PartResult:
    """The Ray task: install the progress sink of this run, then run the task function."""
    import ray

    # Wait for each put: a fire-and-forget put can reach the actor after the task's result
    # has been collected and the driver's last drain has run, and its progress is lost.
    set_progress_sink(None if buffer is None else (lambda item: ray.get(buffer.put.remote(item))))
    try:
        return fn(task)
    finally:
        set_progress_sink(None)


def use_loopback(ray: Any) -> None:
    """Make a local Ray cluster listen on 127.0.0.1 instead of the machine's network address
    (a single-machine cluster needs no other address). Ray's own switch for this is its
    "no cluster" mode (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, read at import, hence also set
    on the imported constants); the raylet and its workers inherit the variable."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False


def make_engine(
    name: EngineName, workers: int | None = None, *, ray_address: str | None = None
) -> Engine:
    """The engine called ``name`` ("local" or "ray"); ConfigError for anything else."""
    if name == "local":
        if ray_address is not None:
            raise ConfigError("--ray-address needs --engine ray")
        return LocalPoolEngine(workers)
    if name == "ray":
        return RayEngine(workers, address=ray_address)
    raise ConfigError(f"engine: expected 'local' or 'ray', got {name!r}")
