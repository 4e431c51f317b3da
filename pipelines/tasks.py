"""The unit of work of a build: convert one part (one scene) in a worker.

``convert_part(task) -> PartResult`` is the one function both engines run (the local
process pool and Ray). A task carries everything a worker needs: the ScenePlan (sweep
paths, poses, tracks), the resolved BuildConfig and where to write. Workers read raw sweep
files themselves and never import the devkit; one task converts one scene, so a worker
holds one scene at a time (frame assembly keeps a bounded sliding window of sweeps).

A task never raises: bad input of its scene (``InputError``) and unexpected errors alike
become a failed ``PartResult`` whose message names the scene, file and problem, and the
staged part is aborted, so one bad scene never stops the others.

Notation: F: frames of a scene, V = 1 + augmentations: variants per frame.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import os
import resource
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from rvdata.config import BuildConfig
from rvdata.errors import InputError, RVDataError
from rvdata.plan import ScenePlan
from rvdata.samples import sample_id_for  # re-exported: the manifest's sample_id

logger = logging.getLogger(__name__)

ReadSweep = Callable[[ScenePlan, int], np.ndarray]

# Environment variables that configure object storage; captured on the driver and applied
# in each worker (a Ray worker on another node does not inherit the driver's environment).
STORAGE_ENV_PREFIXES = ("AWS_", "FSSPEC_")

# errno values of a storage that takes no more writes (pipelines.store.STORAGE_ERRNOS).
STORAGE_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG})

_SAFE_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")


def part_id_for(scene: str) -> str:
    """The part id of a scene: its name, with anything but [A-Za-z0-9-_.] replaced by '_'."""
    safe = "".join(c if c in _SAFE_CHARS else "_" for c in scene)
    if not safe or safe.startswith("."):
        safe = "p" + safe
    return safe


def storage_env(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The object-storage variables (AWS_*, FSSPEC_*) of ``environ`` (default os.environ)."""
    env = os.environ if environ is None else environ
    return {k: v for k, v in env.items() if k.startswith(STORAGE_ENV_PREFIXES)}


@dataclass(frozen=True)
class PartTask:
    """Everything one worker needs to convert one scene into one part."""

    part_id: str
    plan: ScenePlan
    config: BuildConfig
    cache_url: str
    sensor: dict[str, Any]  # the sensor spec dict written to rvcache.json
    storage_options: dict[str, Any] = field(default_factory=dict)
    env: dict[str, str] = field(default_factory=dict)  # storage_env() of the driver
    read_sweep: ReadSweep | None = None  # None: nuScenes .pcd.bin; MCAP passes its reader

    def __post_init__(self) -> None:
        if part_id_for(self.part_id) != self.part_id:
            raise ValueError(f"part_id {self.part_id!r}: only [A-Za-z0-9-_.] allowed")


@dataclass(frozen=True)
class PartResult:
    """What a worker reports back for one part (JSON-friendly, goes into the build report)."""

    part_id: str
    scene: str
    status: Literal["converted", "failed"]
    frames: int = 0
    samples: int = 0
    frame_stats: dict[str, int] = field(default_factory=dict)  # FrameStats counters
    native_stats: dict[str, float] = field(default_factory=dict)  # BuilderStats.native_counters()
    content_hash: str | None = None
    nbytes: int | None = None
    error: str | None = None  # the message, naming scene, file and problem
    error_type: str | None = None  # e.g. "InputError"; "internal" for a bug
    error_path: str | None = None
    traceback: str | None = None  # only for unexpected (non-RVDataError) failures
    peak_rss_mb: float = 0.0  # of the worker, during this task
    duration_s: float = 0.0
    worker_pid: int = 0
    devkit_imported: bool = False  # must stay False: workers never load the devkit

    @property
    def ok(self) -> bool:
        return self.status == "converted"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class DriverGoneError(RuntimeError):
    """The driver of this pool worker died: stop without committing (a rerun redoes it)."""


_DRIVER_PID: int | None = None  # set in local pool workers by init_pool_worker
_BUSY = threading.Event()  # a task is running in this process


def init_pool_worker(driver_pid: int, progress_queue: Any = None) -> None:
    """Pool initializer: remember the driver, so an orphaned worker stops instead of
    committing parts after the driver was killed (SIGKILL, OOM killer), and exits: an
    orphaned ProcessPoolExecutor worker would otherwise wait for work forever. Progress
    goes to ``progress_queue`` (a multiprocessing queue) when given."""
    global _DRIVER_PID
    _DRIVER_PID = driver_pid
    if progress_queue is not None:
        progress_queue.cancel_join_thread()  # a dying worker must not hang on its feeder
        set_progress_sink(progress_queue.put)
    threading.Thread(target=_watch_driver, args=(driver_pid,), daemon=True,
                     name="rvdata-driver-watch").start()


def _watch_driver(driver_pid: int, poll_s: float = 0.5, grace_s: float = 30.0) -> None:
    while os.getppid() == driver_pid:
        time.sleep(poll_s)
    deadline = time.monotonic() + grace_s  # let a running task abort its staged part
    while _BUSY.is_set() and time.monotonic() < deadline:
        time.sleep(0.05)
    os._exit(0)


# Live progress: the engine installs a sink in each worker (a multiprocessing queue for
# the local pool, an actor for Ray); tasks report (part_id, frames done) at most every
# PROGRESS_EVERY_S. Progress is best effort: it never fails or blocks a task.
PROGRESS_EVERY_S = 0.5
_PROGRESS_SINK: Callable[[tuple[str, int]], None] | None = None


def set_progress_sink(sink: Callable[[tuple[str, int]], None] | None) -> None:
    global _PROGRESS_SINK
    _PROGRESS_SINK = sink


class ProgressReporter:
    """Reports (part_id, frames done) to this worker's sink, at most every PROGRESS_EVERY_S."""

    def __init__(self, part_id: str) -> None:
        self.part_id = part_id
        self.last = time.monotonic()

    def __call__(self, frames: int, *, force: bool = False) -> None:
        now = time.monotonic()
        if _PROGRESS_SINK is None or (not force and now - self.last < PROGRESS_EVERY_S):
            return
        self.last = now
        try:
            _PROGRESS_SINK((self.part_id, frames))
        except Exception as e:  # progress is cosmetic: never let it fail a task
            logger.debug("progress report failed: %s", e)


def _check_driver() -> None:
    if _DRIVER_PID is not None and os.getppid() != _DRIVER_PID:
        raise DriverGoneError(f"driver process {_DRIVER_PID} is gone")


def reset_peak_rss() -> None:
    """Reset this process's peak RSS (Linux: write 5 to /proc/self/clear_refs), if allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass  # not Linux, or not permitted: the peak then covers the worker's lifetime


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MiB (resource.getrusage; Linux reports KiB)."""
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / 1024.0 if sys.platform != "darwin" else kib / 2**20


def _write_part(task: PartTask, stats: Any, counts: dict[str, int], native: dict[str, float] | None = None) -> Any:
    """Assemble frames, build V samples per frame, append them to the part; -> PartInfo.
    ``native`` receives the native-image loss counters of the part's sweeps."""
    from rvdata.cache import PartWriter
    from rvdata.frames import assemble_frames
    from rvdata.range_view import SampleBuilder
    from rvdata.samples import scene_samples

    config = task.config
    builder = SampleBuilder(config)
    writer = PartWriter(
        task.cache_url, task.part_id, sensor=task.sensor, storage_options=task.storage_options
    )
    progress = ProgressReporter(task.part_id)

    def before_frame(done: int) -> None:
        _check_driver()
        progress(done)
        counts["frames"] = done + 1

    try:
        frames = assemble_frames(task.plan, config, read_sweep=task.read_sweep, stats=stats)
        for sample, row in scene_samples(frames, config, builder=builder, before_frame=before_frame):
            writer.append(sample, row)
            counts["samples"] += 1
        _check_driver()
        if counts["samples"] == 0:  # never commit a scene empty: a rerun would skip it
            raise _no_samples_error(task.plan, stats, config)
        if native is not None:
            native.update(builder.stats.native_counters())
        return writer.commit()
    except BaseException:
        writer.abort()
        raise


def _no_samples_error(plan: ScenePlan, stats: Any, config: Any = None) -> InputError:
    """The InputError of a scene that yields no sample (nothing of it is committed): a scene
    too short for K says so (rvdata.frames.too_short)."""
    from rvdata.frames import too_short

    bad = dict(plan.bad_sweeps)
    first = f"; e.g. sweep {min(bad)}: {bad[min(bad)]}" if bad else ""
    short = too_short(plan, config) if config is not None else None
    if short is not None:
        unusable = f" ({len(bad)} of {len(plan.sweep_paths)} sweeps unusable{first})" if bad else ""
        return InputError(f"no frame of this scene could be built: {short}{unusable}; nothing was "
                          "committed", path=bad_path(plan), scene=plan.scene)
    counters = _stats_dict(stats)
    why = ", ".join(f"{k.removeprefix('skipped_')} {v}" for k, v in counters.items()
                    if k.startswith("skipped_") and v)
    return InputError(
        f"no frame of this scene could be built ({len(bad)} of {len(plan.sweep_paths)} sweeps "
        f"unusable{first}; frames skipped: {why or 'none scheduled'}); nothing was committed",
        path=bad_path(plan), scene=plan.scene)


def bad_path(plan: ScenePlan) -> str | None:
    """The file a plan's sweeps come from when they share one (an MCAP log), else None."""
    paths = set(plan.sweep_paths)
    return next(iter(paths)) if len(paths) == 1 else None


def _stats_dict(stats: Any) -> dict[str, int]:
    if stats is None:
        return {}
    if dataclasses.is_dataclass(stats):
        items = dataclasses.asdict(stats).items()  # type: ignore[arg-type]
    else:
        items = vars(stats).items()
    return {k: int(v) for k, v in items if isinstance(v, int | np.integer)}


def convert_part(task: PartTask) -> PartResult:
    """Convert one scene into one committed part. Never raises (see the module docstring)."""
    _BUSY.set()
    try:
        return _convert(task)
    finally:
        _BUSY.clear()


def _convert(task: PartTask) -> PartResult:
    start = time.perf_counter()
    os.environ.update(task.env)
    reset_peak_rss()
    counts = {"frames": 0, "samples": 0}
    native: dict[str, float] = {}
    stats: Any = None
    scene = task.plan.scene

    def result(status: Literal["converted", "failed"], **fields: Any) -> PartResult:
        return PartResult(
            part_id=task.part_id, scene=scene, status=status, frames=counts["frames"],
            samples=counts["samples"], frame_stats=_stats_dict(stats), native_stats=dict(native),
            peak_rss_mb=peak_rss_mb(), duration_s=time.perf_counter() - start,
            worker_pid=os.getpid(), devkit_imported="nuscenes" in sys.modules, **fields,
        )

    try:
        from rvdata.frames import FrameStats

        stats = FrameStats()
        info = _write_part(task, stats, counts, native)
    except RVDataError as e:
        logger.info("scene %s failed: %s", scene, e)  # the driver reports it
        return result("failed", error=_named(str(e), scene), error_type=type(e).__name__,
                      error_path=getattr(e, "path", None))
    except DriverGoneError as e:  # nobody will read this result; the staged part was aborted
        return result("failed", error=str(e), error_type="DriverGoneError")
    except OSError as e:
        if e.errno not in STORAGE_FULL_ERRNOS:
            return _unexpected(result, e, scene)
        # Disk full, quota, read-only: the driver stops the build (every scene would fail).
        where = f"{task.cache_url}/parts/{task.part_id}"
        reason = os.strerror(e.errno) if e.errno else str(e)
        return result("failed", error=f"scene {scene}: writing part {task.part_id} failed: "
                      f"{e.filename or where}: {reason}", error_type="StorageError",
                      error_path=e.filename or where)
    except Exception as e:  # a bug must not stop the other scenes; it is reported in full
        return _unexpected(result, e, scene)
    return result("converted", content_hash=info.content_hash,
                  nbytes=getattr(info, "nbytes", None))


def _unexpected(result: Callable[..., PartResult], e: Exception, scene: str) -> PartResult:
    logger.exception("scene %s failed with an unexpected error", scene)
    return result("failed", error=_named(f"unexpected {type(e).__name__}: {e}", scene),
                  error_type="internal", traceback=traceback.format_exc())


def _named(message: str, scene: str) -> str:
    """Make sure a failure message names its scene (InputError already does)."""
    return message if scene in message else f"scene {scene}: {message}"


def crashed_result(task: PartTask, message: str) -> PartResult:
    """A failed result for a task whose worker died (killed, out of memory, lost node)."""
    return PartResult(
        part_id=task.part_id, scene=task.plan.scene, status="failed",
        error=f"scene {task.plan.scene}: worker failed: {message}", error_type="WorkerError",
    )


__all__ = [
    "DriverGoneError",
    "PartResult",
    "PartTask",
    "ProgressReporter",
    "ReadSweep",
    "convert_part",
    "crashed_result",
    "init_pool_worker",
    "part_id_for",
    "peak_rss_mb",
    "reset_peak_rss",
    "sample_id_for",
    "set_progress_sink",
    "storage_env",
]
