"""The build report: CACHE/build_report.json, one entry per planned scene.

Each scene is ``converted`` (committed by this run), ``skipped`` (already committed by an
earlier run, not converted again) or ``failed`` (with the error naming scene, file and
problem; nothing of it is committed). Frame counters (frames skipped for lack of history,
bad sweeps, non-finite points...) are summed over the scenes. The report also carries the
cache's content hash (over every committed part's content hash) so two builds can be
compared, and the driver's and workers' peak memory.

Exit code of a build: 0 when no scene failed, 1 when some did (usage and config errors
are 2 and never get this far).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import fsspec

from pipelines.tasks import PartResult

logger = logging.getLogger(__name__)

REPORT_NAME = "build_report.json"
REPORT_VERSION = 1
SceneStatus = Literal["converted", "skipped", "failed"]


@dataclass(frozen=True)
class SceneOutcome:
    scene: str
    part_id: str
    status: SceneStatus
    reason: str | None = None  # why skipped / the error of a failure
    error_type: str | None = None
    error_path: str | None = None
    stage: Literal["plan", "convert", "commit"] | None = None  # where a failure happened
    frames: int = 0
    samples: int = 0
    frame_stats: dict[str, int] = field(default_factory=dict)
    native_stats: dict[str, float] = field(default_factory=dict)  # native-image loss of its sweeps
    bad_sweeps: dict[str, str] = field(default_factory=dict)  # sweep index -> reason
    content_hash: str | None = None
    peak_rss_mb: float = 0.0
    duration_s: float = 0.0
    traceback: str | None = None

    def __post_init__(self) -> None:
        if self.status not in ("converted", "skipped", "failed"):
            raise ValueError(f"status: expected converted|skipped|failed, got {self.status!r}")

    @staticmethod
    def from_result(r: PartResult, bad_sweeps: Mapping[int, str]) -> SceneOutcome:
        return SceneOutcome(
            scene=r.scene, part_id=r.part_id, status=r.status, reason=r.error,
            error_type=r.error_type, error_path=r.error_path,
            stage=None if r.ok else "convert", frames=r.frames, samples=r.samples,
            frame_stats=dict(r.frame_stats), native_stats=dict(r.native_stats), bad_sweeps={str(k): v for k, v in bad_sweeps.items()},
            content_hash=r.content_hash, peak_rss_mb=round(r.peak_rss_mb, 1),
            duration_s=round(r.duration_s, 3), traceback=r.traceback,
        )


def cache_content_hash(part_hashes: Mapping[str, str]) -> str:
    """One hash over the content of every committed part: blake2b of sorted (part, hash)."""
    h = hashlib.blake2b(digest_size=16)
    for part_id in sorted(part_hashes):
        h.update(f"{part_id}\0{part_hashes[part_id]}\n".encode())
    return h.hexdigest()


@dataclass(frozen=True)
class BuildReport:
    cache_url: str
    source: str
    build_id: str
    engine: str
    workers: int
    started_utc: str
    duration_s: float
    planning_s: float
    driver_peak_rss_mb: float
    scenes: tuple[SceneOutcome, ...]
    parts_in_manifest: int
    samples_in_manifest: int
    content_hash: str  # cache_content_hash over the manifest's parts
    part_hashes: dict[str, str] = field(default_factory=dict)
    # Attempt folders of interrupted or superseded writes: invisible to readers, not
    # deleted by the build (an orphaned worker of a killed build might still own one).
    staged_leftovers: tuple[str, ...] = ()
    driver_cpu_s: float = 0.0  # CPU seconds of the driver process (planning included)

    @property
    def failed(self) -> tuple[SceneOutcome, ...]:
        return tuple(s for s in self.scenes if s.status == "failed")

    @property
    def converted(self) -> tuple[SceneOutcome, ...]:
        return tuple(s for s in self.scenes if s.status == "converted")

    @property
    def skipped(self) -> tuple[SceneOutcome, ...]:
        return tuple(s for s in self.scenes if s.status == "skipped")

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0

    @property
    def frames(self) -> int:
        return sum(s.frames for s in self.converted)

    def frame_totals(self) -> dict[str, int]:
        """FrameStats counters summed over the scenes converted by this run."""
        totals: dict[str, int] = {}
        for s in self.converted:
            for k, v in s.frame_stats.items():
                totals[k] = totals.get(k, 0) + v
        return totals

    def native_totals(self) -> dict[str, float]:
        """Native-image loss counters summed over the scenes converted by this run (the worst
        sweep's kept fraction: the minimum), with the fractions derived from them."""
        from rvdata.native_loss import summarize

        return summarize(s.native_stats for s in self.converted)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["report_version"] = REPORT_VERSION
        d["exit_code"] = self.exit_code
        workers_rss = [s.peak_rss_mb for s in self.converted + self.failed if s.peak_rss_mb]
        d["summary"] = {
            "scenes_planned": len(self.scenes),
            "scenes_converted": len(self.converted),
            "scenes_skipped": len(self.skipped),
            "scenes_failed": len(self.failed),
            "frames_converted": self.frames,
            "samples_converted": sum(s.samples for s in self.converted),
            "frame_counters": self.frame_totals(),
            # sweeps the planner found unusable (no pose, bad chunk CRC, ...) in converted
            # scenes: the frames that needed them are in frame_counters.skipped_bad_sweep
            "sweeps_unusable": _unusable(self.converted),
            "native_loss": self.native_totals(),
            "worker_peak_rss_mb_max": max(workers_rss, default=0.0),
        }
        d["failed"] = [{"scene": s.scene, "stage": s.stage, "error_type": s.error_type,
                        "path": s.error_path, "reason": s.reason} for s in self.failed]
        d["skipped"] = [{"scene": s.scene, "reason": s.reason} for s in self.skipped]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=False)

    def _unusable_text(self) -> str:
        n = _unusable(self.converted)
        return f"; {n} unusable sweeps" if n else ""

    def summary_text(self) -> str:
        """A few lines for the terminal."""
        totals = self.frame_totals()
        skipped_frames = sum(v for k, v in totals.items() if k.startswith("skipped_"))
        lines = [
            f"rvdata build: {len(self.converted)} scenes converted, {len(self.skipped)} "
            f"already committed, {len(self.failed)} failed; {self.frames} frames "
            f"({skipped_frames} skipped{self._unusable_text()}), {self.samples_in_manifest} samples in "
            f"{self.parts_in_manifest} parts; {self.duration_s:.1f} s "
            f"(planning {self.planning_s:.1f} s) -> {self.cache_url}",
        ]
        native = self.native_totals()
        if native.get("points"):
            from rvdata.native_loss import describe

            lines.append("  " + describe(native))
        lines += [f"  FAILED {s.scene}: {s.reason}" for s in self.failed]
        if self.staged_leftovers:
            lines.append(f"  {len(self.staged_leftovers)} unreferenced part attempt folders "
                         "(interrupted writes; invisible to readers) are listed in the report")
        lines.append(f"  report: {report_url(self.cache_url)}")
        return "\n".join(lines)


def _unusable(scenes: tuple[SceneOutcome, ...]) -> int:
    """Sweeps the planner found unusable in these scenes (their bad_sweeps)."""
    return sum(len(s.bad_sweeps) for s in scenes)


def report_url(cache_url: str) -> str:
    return cache_url.rstrip("/") + "/" + REPORT_NAME


def write_report(report: BuildReport, storage_options: Mapping[str, Any] | None = None) -> str:
    """Write the report into the cache atomically (readers never see half a report)."""
    from rvdata.cache.layout import atomic_write, cache_fs, join

    fs, root = cache_fs(report.cache_url, dict(storage_options or {}))
    atomic_write(fs, join(root, REPORT_NAME), report.to_json().encode())
    url = report_url(report.cache_url)
    logger.debug("wrote %s", url)
    return url


def read_report(cache_url: str, storage_options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The build report of a cache as a dict (for tests and tools)."""
    from rvdata.cache.layout import with_retry_defaults

    url = report_url(cache_url)
    with fsspec.open(url, "rb", **with_retry_defaults(url, dict(storage_options or {}))) as f:
        return json.loads(f.read())
