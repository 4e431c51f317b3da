"""`rvdata build`: plan on the driver, convert parts on an engine, commit the manifest last.

Steps of ``build_cache`` (every source: nuScenes here, MCAP through the same function):

1. Check the output: a new cache, or an existing one built with the same resolved config
   (anything else is a ConfigError, exit 2, unless ``force`` rebuilds it from scratch). A
   cache without a committed part (a build whose every scene failed) binds no config: it is
   replaced.
2. Plan on the driver (the only step that loads the devkit); per-scene planning failures
   are reported, not raised.
3. Write ``rvcache.json`` (before any part, so a rerun can check the config).
4. Skip the parts already committed (resume); convert the others, one scene per task, on
   the local process pool or Ray. A part is committed atomically by its worker.
5. Write ``manifest.parquet`` over every committed part (last: readers see only what it
   lists), then ``build_report.json``.

A build killed at any moment leaves only whole, committed parts besides staging data the
writer ignores; rerunning it converts the rest and gives the same content as an
uninterrupted build (content hashes per part are in the report). ``append`` keeps the
committed parts of scenes that are not in this plan (adding scenes to a cache); without
it such parts are an error, so a rerun cannot silently mix two scene selections.

Notation: P: planned scenes (= parts), F: frames.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import resource
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pipelines.engines import EngineName, make_engine
from pipelines.lease import Lease, command_line
from pipelines.plan_checks import check_plans
from pipelines.progress import Progress
from pipelines.report import BuildReport, SceneOutcome, cache_content_hash, write_report
from pipelines.store import (
    CacheState,
    StorageError,
    check_compatible,
    check_not_foreign,
    inspect_cache_dir,
    remove_cache,
    staged_leftovers,
    storage_errors,
)
from pipelines.tasks import PartResult, PartTask, ReadSweep, convert_part, part_id_for, storage_env
from rvdata.config import BuildConfig
from rvdata.errors import ConfigError, CorruptionError, InputError
from rvdata.plan import ScenePlan

logger = logging.getLogger(__name__)

CONFIG_DIR = Path(__file__).parent / "configs"
Planner = Callable[[list[InputError]], list[ScenePlan]]  # failures list in, plans out


@dataclass(frozen=True)
class BuildOptions:
    """How to run a build (nothing here changes the content of the cache)."""

    out: str  # local path or fsspec URL (s3://bucket/prefix)
    engine: EngineName = "local"
    workers: int | None = None  # None: the core count (local) / the cluster's CPUs (Ray)
    ray_address: str | None = None
    append: bool = False
    force: bool = False
    quiet: bool = False
    break_lease: bool = False  # take the cache's lease even from a live holder

    def __post_init__(self) -> None:
        if not self.out:
            raise ConfigError("--out: expected a path or URL")
        if self.engine not in ("local", "ray"):
            raise ConfigError(f"--engine: expected local or ray, got {self.engine!r}")
        if self.workers is not None and self.workers < 1:
            raise ConfigError(f"--workers: expected >= 1, got {self.workers}")
        if self.append and self.force:
            raise ConfigError("--append and --force exclude each other")


def resolve_config(
    config_path: str | Path | None = None,
    *,
    seed: int | None = None,
    augmentations: int | None = None,
    default_name: str = "nuscenes.toml",
) -> BuildConfig:
    """The BuildConfig of a build: the TOML file (default configs/<default_name>) + CLI flags."""
    path = Path(config_path) if config_path is not None else CONFIG_DIR / default_name
    config = BuildConfig.from_toml(path)
    changes: dict[str, Any] = {}
    if seed is not None:
        changes["seed"] = seed
    if augmentations is not None:
        changes["augmentations"] = augmentations
    return replace(config, **changes) if changes else config


def content_config(config: BuildConfig) -> dict[str, Any]:
    """The config as stored in rvcache.json: everything that defines sample content.

    Storage options are left out (they may hold credentials and change no sample).
    """
    d = config.to_dict()
    d.pop("storage", None)
    return json.loads(json.dumps(d))  # tuples -> lists, as read back from JSON


def build_id_of(config: dict[str, Any], source: str) -> str:
    """A deterministic id of (source, resolved config): same inputs, same rvcache.json."""
    blob = json.dumps({"source": source, "config": config}, sort_keys=True).encode()
    return hashlib.blake2b(blob, digest_size=8).hexdigest()


def normalize_url(out: str | os.PathLike[str]) -> str:
    s = os.fspath(out)
    return s.rstrip("/") if "://" in s else os.path.abspath(s)


def driver_peak_rss_mb() -> float:
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / 1024.0 if sys.platform != "darwin" else kib / 2**20


def driver_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def build_cache(
    planner: Planner,
    *,
    source: str,
    config: BuildConfig,
    options: BuildOptions,
    read_sweep: ReadSweep | None = None,
    source_config: Mapping[str, Any] | None = None,
) -> BuildReport:
    """Plan, convert and commit one cache (see the module docstring). -> the build report.

    ``planner(failures)`` runs on the driver, returns the ScenePlans and appends an
    InputError per scene it cannot plan. ``read_sweep`` (picklable, top-level) reads one
    sweep in the workers; None means nuScenes ``.pcd.bin`` files. ``source_config`` (the
    MCAP ``[mcap]`` table) is stored in rvcache.json as ``config.source_config`` and is
    part of the build id, so a rerun with other topics, fields or slices is refused.
    The whole build runs under the cache's lease (pipelines.lease): a second writer gets
    LeaseHeldError. Raises ConfigError for usage/config problems (exit 2), StorageError
    when the storage refuses writes (exit 1); scene failures are in the report.
    """
    url = normalize_url(options.out)
    storage = dict(config.storage)
    check_not_foreign(url, storage)  # refuse a foreign folder before writing a lease into it
    with Lease(url, storage, command=command_line(), break_lease=options.break_lease) as lease:
        return _build_leased(planner, source=source, config=config, options=options,
                             read_sweep=read_sweep, source_config=source_config, lease=lease)


def _build_leased(
    planner: Planner, *, source: str, config: BuildConfig, options: BuildOptions,
    read_sweep: ReadSweep | None, source_config: Mapping[str, Any] | None, lease: Lease,
) -> BuildReport:
    started = datetime.now(UTC).isoformat(timespec="seconds")
    t_start = time.perf_counter()
    url = normalize_url(options.out)
    storage = dict(config.storage)
    stored_config = content_config(config)
    if source_config is not None:
        stored_config["source_config"] = json.loads(json.dumps(dict(source_config)))
    build_id = build_id_of(stored_config, source)

    state = inspect_cache_dir(url, storage)  # read again, now that no one else writes
    if state.has_metadata or state.committed:
        if options.force:
            logger.warning("--force: removing the existing cache at %s", url)
            with storage_errors("(removing) the old cache", url):
                remove_cache(url, storage)
            state = CacheState(has_metadata=False, stored_config=None, committed={})
        elif not state.committed and not state.damaged:
            # A build whose every scene failed left a config and no part: it binds nothing,
            # so a rebuild (with this config or another) starts afresh.
            logger.info("%s holds no committed part: its rvcache.json is replaced", url)
            with storage_errors("(removing) the empty cache", url):
                remove_cache(url, storage)
            state = CacheState(has_metadata=False, stored_config=None, committed={})
        else:
            check_compatible(url, state, stored_config, source)

    t_plan = time.perf_counter()
    failures: list[InputError] = []
    plans = check_plans(planner(failures), failures)  # timestamps, poses, ego motion
    planning_s = time.perf_counter() - t_plan
    logger.debug("planned %d scenes in %.1f s (%d could not be planned)",
                len(plans), planning_s, len(failures))

    if not plans and not failures:
        raise ConfigError("no scenes selected: the split or scene list is empty")
    plans_by_part = _parts_of(plans)
    # A scene that failed planning now but was committed earlier stays (it needs no plan).
    unplanned = {part_id_for(e.scene or "?"): e for e in failures}
    requested = set(plans_by_part) | set(unplanned)
    extra = sorted(set(state.committed) - requested)
    if extra and not options.append:
        raise ConfigError(
            f"{url}: the cache holds {len(extra)} committed parts of scenes not in this build "
            f"({', '.join(extra[:5])}{'...' if len(extra) > 5 else ''}); pass --append to add "
            "scenes to it, or --force to rebuild it"
        )
    lost = sorted(set(state.damaged) - set(plans_by_part))  # damaged and not reconverted now
    if lost:
        raise CorruptionError(
            f"{url}: committed part {lost[0]} is damaged ({state.damaged[lost[0]][1]})"
            f"{f' (and {len(lost) - 1} more)' if len(lost) > 1 else ''} and this build cannot "
            "reconvert it (its scene is not planned); add its scene, or --force to rebuild"
        )

    from rvdata.cache import read_commit_markers, write_cache_metadata, write_manifest

    sensor = config.sensor_spec.to_dict()
    if not state.has_metadata:
        with storage_errors("rvcache.json", url):
            write_cache_metadata(url, config=stored_config, sensor=sensor, source=source,
                                 build_id=build_id, storage_options=storage)

    outcomes: dict[str, SceneOutcome] = {}
    for part_id, e in unplanned.items():
        scene, info = e.scene or "?", state.committed.get(part_id)
        outcomes[part_id] = (
            SceneOutcome(scene=scene, part_id=part_id, status="failed", reason=str(e),
                         error_type=type(e).__name__, error_path=e.path, stage="plan")
            if info is None else
            SceneOutcome(scene=scene, part_id=part_id, status="skipped",
                         reason="already committed", samples=int(info.num_samples),
                         content_hash=info.content_hash))
    tasks: list[PartTask] = []
    env = storage_env()
    for part_id, plan in plans_by_part.items():
        info = state.committed.get(part_id)
        if info is not None:
            outcomes[part_id] = SceneOutcome(
                scene=plan.scene, part_id=part_id, status="skipped",
                reason="already committed", samples=int(info.num_samples),
                content_hash=info.content_hash)
            continue
        tasks.append(PartTask(part_id=part_id, plan=plan, config=config, cache_url=url,
                              sensor=sensor, storage_options=storage, env=env,
                              read_sweep=read_sweep))

    engine_name: str = options.engine
    workers = options.workers
    if tasks:
        engine = make_engine(options.engine, options.workers, ray_address=options.ray_address)
        engine_name, workers = engine.name, engine.workers
        try:
            for r in _run_with_progress(engine, tasks, config, quiet=options.quiet, lease=lease):
                outcomes[r.part_id] = SceneOutcome.from_result(
                    r, plans_by_part[r.part_id].bad_sweeps)
        finally:
            engine.close()
    lease.check()

    committed, _ = read_commit_markers(url, storage_options=storage)
    # a damaged part whose reconversion failed still has its old marker: not listed
    stale = {p for p, (info, _) in state.damaged.items()
             if info is not None and p in committed and committed[p].attempt == info.attempt}
    kept = {p: committed[p] for p in sorted(committed)
            if (p in requested or (options.append and p in extra)) and p not in stale}
    with storage_errors("manifest.parquet", url):
        write_manifest(url, [kept[p] for p in sorted(kept)], storage_options=storage)
    part_hashes = {p: info.content_hash for p, info in kept.items()}
    order = {p: i for i, p in enumerate([*plans_by_part, *sorted(outcomes)])}
    report = BuildReport(
        cache_url=url, source=source, build_id=build_id, engine=engine_name,
        workers=int(workers or 0), started_utc=started,
        duration_s=round(time.perf_counter() - t_start, 3), planning_s=round(planning_s, 3),
        driver_peak_rss_mb=round(driver_peak_rss_mb(), 1),
        scenes=tuple(sorted(outcomes.values(), key=lambda s: order[s.part_id])),
        parts_in_manifest=len(kept),
        samples_in_manifest=sum(int(i.num_samples) for i in kept.values()),
        content_hash=cache_content_hash(part_hashes), part_hashes=part_hashes,
        staged_leftovers=staged_leftovers(url, storage, committed),
        driver_cpu_s=round(driver_cpu_s(), 3),
    )
    with storage_errors("build_report.json", url):
        write_report(report, storage)
    if not options.quiet:
        print(report.summary_text(), file=sys.stderr)
    else:  # no summary: the failures still reach the log
        for s in report.failed:
            logger.warning("scene %s failed: %s", s.scene, s.reason)
    return report


def _parts_of(plans: Sequence[ScenePlan]) -> dict[str, ScenePlan]:
    parts: dict[str, ScenePlan] = {}
    for plan in plans:
        part_id = part_id_for(plan.scene)
        if part_id in parts:
            raise ConfigError(f"scenes {parts[part_id].scene!r} and {plan.scene!r} map to "
                              f"the same part id {part_id!r}")
        parts[part_id] = plan
    return parts


def _run_with_progress(
    engine: Any, tasks: list[PartTask], config: BuildConfig, *, quiet: bool, lease: Lease
) -> list[PartResult]:
    """Run the tasks under a progress display of frames (scheduled per scene), moved by the
    workers' live progress, with scenes done and failed beside it (pipelines.progress: a bar
    on a terminal, periodic lines otherwise). Stops at the first storage error (disk full:
    every other scene would fail the same way) or when the lease is lost."""
    from rvdata.frames import frame_schedule

    scheduled = {t.part_id: len(frame_schedule(t.plan, config).sweep_indices) for t in tasks}
    shown = dict.fromkeys(scheduled, 0)  # frames of each part already on the bar
    results: list[PartResult] = []
    failed = 0
    with Progress(sum(scheduled.values()), unit="frame", desc="build",
                  enabled=not quiet) as bar:

        def advance(part_id: str, frames: int) -> None:
            frames = min(frames, scheduled.get(part_id, 0))
            if frames > shown.get(part_id, frames):
                bar.update(frames - shown[part_id])
                shown[part_id] = frames

        bar.postfix(f"scenes 0/{len(tasks)}")
        for r in engine.run(convert_part, tasks, on_progress=None if quiet else advance):
            if r.error_type == "StorageError":
                raise StorageError(f"{r.error}; the build stopped (committed parts are kept: "
                                   "rerun when the storage is writable again)")
            results.append(r)
            failed += not r.ok
            bar.postfix(f"scenes {len(results)}/{len(tasks)}"
                        + (f", {failed} failed" if failed else ""))
            advance(r.part_id, scheduled[r.part_id])  # a failed scene's frames count as done
            lease.check()
    return results


def build_nuscenes(
    dataroot: str | Path,
    version: str,
    *,
    out: str,
    split: str | None = None,
    scenes: Sequence[str] | None = None,
    config_path: str | Path | None = None,
    seed: int | None = None,
    augmentations: int | None = None,
    sensor: str | None = None,
    engine: EngineName = "local",
    workers: int | None = None,
    ray_address: str | None = None,
    append: bool = False,
    force: bool = False,
    quiet: bool = False,
    break_lease: bool = False,
) -> BuildReport:
    """Build a cache from a nuScenes-format dataset (what `rvdata build nuscenes` runs).
    ``sensor``: a profile name or file (rvdata.sensors.resolve_sensor) instead of [build] sensor."""
    options = BuildOptions(out=out, engine=engine, workers=workers, ray_address=ray_address,
                           append=append, force=force, quiet=quiet, break_lease=break_lease)
    config = resolve_config(config_path, seed=seed, augmentations=augmentations)
    if sensor is not None:
        config = config.with_sensor(sensor)
    root = Path(dataroot)
    if not (root / version).is_dir():
        raise ConfigError(f"{root}: no nuScenes tables for version {version!r} "
                          f"(expected the folder {root / version})")
    if split is not None and scenes is not None:
        raise ConfigError("--split and --scenes exclude each other")

    def planner(failures: list[InputError]) -> list[ScenePlan]:
        from rvdata.sources.nuscenes import plan_nuscenes

        return plan_nuscenes(root, version, split=split, scenes=scenes, failures=failures)

    return build_cache(planner, source="nuscenes", config=config, options=options)
