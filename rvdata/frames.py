"""Frames: K sweeps at 10 Hz with their poses and labels, assembled from a ScenePlan.

Which frames (DESIGN.md, "Sweeps of a frame"):
* Anchors: the keyframes of the plan; a plan without keyframes (MCAP) anchors at its
  annotation times when it has tracks, else at its first usable sweep.
* From each anchor a grid of spacing dt = 1 / frame_rate_hz runs up to half a step before
  the next anchor; after the last anchor only the anchor itself, except for a plan anchored
  at its first sweep, whose grid runs to its last sweep plus the tolerance (a last sweep
  within the tolerance of its grid time makes its frame, even when it came a little early).
  So frames cover the annotated span (no frame has labels it cannot know) and keyframes are
  always frames.
* Each grid point takes the nearest usable sweep within ±sweep_tolerance_s; that sweep is
  ``current`` and t0 is its timestamp. History target k (k = 0..K-1, K-1 = current) is
  t0 - dt * (K-1-k) and takes the nearest usable sweep within the tolerance. A frame
  without a full history is skipped and counted.
* Usable sweep: not in ``plan.bad_sweeps`` and with a finite pose.
* ``too_short`` says why a scene whose usable sweeps cannot give one frame (fewer than K,
  or spanning less than (K-1) / frame_rate_hz) has none: "needs K sweeps ..., has N".

Per frame: ``current_SE3_sensor[k] = inverse(global_SE3_sensor[current]) ∘
global_SE3_sensor[k]`` ([K-1] exactly identity); ``ego_speed_mps`` = sensor displacement
between sweeps K-2 and K-1 over their time difference; labels from rvdata.labels at t0;
``source_frame_id`` = the current sweep's token; augmentation zeros, variant 0.

Sweeps are read once per scene: frames come in time order and share a sliding-window
cache of decoded sweeps, evicted once no later frame needs them.

Notation: S: sweeps of the scene, K: sweeps of a frame, F: frames, N_k: points of sweep k.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import NDArray

from rvdata.config import BuildConfig
from rvdata.errors import InputError
from rvdata.geometry import SE3
from rvdata.labels import Labels, TrackTable, labels_at
from rvdata.plan import ScenePlan
from rvdata.sweeps import count_nonfinite, read_pcd_bin

__all__ = [
    "Frame",
    "FrameSchedule",
    "FrameStats",
    "Labels",
    "SweepReader",
    "assemble_frames",
    "frame_schedule",
    "read_plan_sweep",
    "too_short",
]

logger = logging.getLogger(__name__)

SweepReader = Callable[[ScenePlan, int], NDArray[np.float32]]


@dataclass(frozen=True)
class Frame:
    """K sweeps, oldest first; sweep K-1 is ``current``.

    points_sensor[k] is sweep k's (N_k, 5) float32 (x, y, z, intensity, ring) in its own
    sensor frame, exactly as read from the raw file minus nothing: ``point_index`` refers
    to rows of this array (non-finite rows are kept here and never win a cell). The arrays
    are read-only: frames that share a sweep share its array.
    """

    scene: str
    log: str
    split: str
    source: str
    source_frame_id: str  # nuScenes LIDAR_TOP sample_data token of current / MCAP log time
    timestamp_us: int  # of the current sweep
    is_keyframe: bool
    sweep_indices: tuple[int, ...]  # (K,) indices into the ScenePlan's sweeps
    points_sensor: tuple[NDArray[np.float32], ...]  # K x (N_k, 5)
    sweep_timestamps_us: NDArray[np.int64]  # (K,)
    current_SE3_sensor: NDArray[np.float64]  # (K, 4, 4); [K-1] is identity
    labels: Labels
    ego_speed_mps: float
    augmentation: NDArray[np.float64]  # (4,) dx, dy, dz, yaw; zeros for variant 0
    variant: int = 0


@dataclass
class FrameStats:
    """Counters of frame assembly; pass one in and read it after the iterator is done.

    Mutable on purpose: it accumulates over a scene (and over scenes with ``merge``).
    """

    frames: int = 0
    keyframes: int = 0
    objects: int = 0
    skipped_no_history: int = 0  # a history target had no sweep within tolerance
    skipped_bad_sweep: int = 0  # ... because the sweep there is in plan.bad_sweeps
    grid_points_without_sweep: int = 0  # 10 Hz grid points with no usable sweep (dropped)
    sweeps_read: int = 0
    points_read: int = 0
    nonfinite_points_dropped: int = 0  # non-finite rows of the sweeps read (kept raw)
    bad_sweep_reasons: dict[int, str] = field(default_factory=dict)

    def merge(self, other: FrameStats) -> None:
        for name, value in asdict(other).items():
            if name != "bad_sweep_reasons":
                setattr(self, name, getattr(self, name) + value)

    def to_dict(self) -> dict[str, int]:
        d = asdict(self)
        d.pop("bad_sweep_reasons")
        return d


@dataclass(frozen=True)
class FrameSchedule:
    """Which sweeps make which frames, in time order."""

    sweep_indices: NDArray[np.int64]  # (F, K) oldest first; [:, K-1] is current
    skipped_no_history: int
    skipped_bad_sweep: int
    grid_points_without_sweep: int


def read_plan_sweep(plan: ScenePlan, sweep_index: int) -> NDArray[np.float32]:
    """The default reader: the sweep's ``.pcd.bin`` file."""
    return read_pcd_bin(plan.sweep_paths[sweep_index], scene=plan.scene)


def _nearest(
    sorted_us: NDArray[np.int64], targets_us: NDArray[np.int64], tol_us: int
) -> NDArray[np.int64]:
    """Index into sorted_us of the nearest value within tol (ties: the earlier), else -1."""
    if len(sorted_us) == 0:
        return np.full(targets_us.shape, -1, np.int64)
    hi = np.clip(np.searchsorted(sorted_us, targets_us), 1, len(sorted_us) - 1)
    lo = hi - 1
    if len(sorted_us) == 1:
        hi = lo = np.zeros_like(hi)
    d_lo = np.abs(sorted_us[lo] - targets_us)
    d_hi = np.abs(sorted_us[hi] - targets_us)
    best = np.where(d_hi < d_lo, hi, lo)
    return np.where(np.minimum(d_lo, d_hi) <= tol_us, best, -1)


def _grid_times_us(plan: ScenePlan, usable: NDArray[np.bool_], dt_us: int,
                   tol_us: int = 0) -> NDArray[np.int64]:
    ts = plan.timestamps_us
    if plan.is_keyframe.any():
        anchors, end = np.unique(ts[plan.is_keyframe]), None
    elif plan.tracks:
        anchors, end = np.unique(np.concatenate([t.times_us for t in plan.tracks])), None
    elif usable.any():
        anchors, end = ts[usable][:1], int(ts[usable].max()) + tol_us
    else:
        return np.zeros(0, np.int64)
    grid: list[NDArray[np.int64]] = []
    for i, a in enumerate(anchors):
        if i + 1 < len(anchors):
            stop = int(anchors[i + 1]) - dt_us // 2  # exclusive
        else:
            stop = (end if end is not None else int(a)) + 1
        grid.append(np.arange(int(a), max(stop, int(a) + 1), dt_us, dtype=np.int64))
    return np.concatenate(grid)


def _usable(plan: ScenePlan) -> NDArray[np.bool_]:
    """(S,) sweeps not in plan.bad_sweeps and with a finite pose."""
    n = len(plan.timestamps_us)
    usable = np.isfinite(plan.global_SE3_sensor).all(axis=(1, 2)) if n else np.zeros(0, bool)
    for i in plan.bad_sweeps:
        if 0 <= i < n:
            usable[i] = False
    return usable


def too_short(plan: ScenePlan, config: BuildConfig) -> str | None:
    """Why no frame can be built from the plan's usable sweeps (fewer than K, or spanning
    less than (K-1) frame steps minus the tolerances), else None."""
    k = config.num_sweeps
    dt_s = 1.0 / config.frame_rate_hz
    ts = np.asarray(plan.timestamps_us, np.int64)[_usable(plan)]
    n = len(ts)
    span_s = float(ts.max() - ts.min()) * 1e-6 if n else 0.0
    need_s = (k - 1) * dt_s - 2 * config.sweep_tolerance_s
    if n >= k and span_s >= need_s:
        return None
    total = len(plan.timestamps_us)
    of = f" (of {total} in the log)" if total != n else ""
    return (f"too short for num_sweeps = {k}: needs {k} sweeps over {(k - 1) * dt_s:.3g} s, "
            f"has {n} usable sweeps{of} over {span_s:.3f} s; pass a smaller --num-sweeps")


def frame_schedule(plan: ScenePlan, config: BuildConfig) -> FrameSchedule:
    """The frames of a plan: see the module docstring for the rules."""
    k = config.num_sweeps
    dt_us = round(1e6 / config.frame_rate_hz)
    tol_us = round(config.sweep_tolerance_s * 1e6)
    ts = np.asarray(plan.timestamps_us, np.int64)
    usable = _usable(plan)
    order = np.argsort(ts, kind="stable")
    good = order[usable[order]]  # usable sweep indices sorted by time
    bad = order[~usable[order]]
    good_ts, bad_ts = ts[good], ts[bad]

    grid = _grid_times_us(plan, usable, dt_us, tol_us)
    hit = _nearest(good_ts, grid, tol_us)
    grid_points_without_sweep = int(np.count_nonzero(hit < 0))
    current = np.unique(good[hit[hit >= 0]])  # dedupe; np.unique sorts by index...
    current = current[np.argsort(ts[current], kind="stable")]  # ... so re-sort by time

    offsets = dt_us * np.arange(k - 1, -1, -1, dtype=np.int64)  # (K,) oldest first
    targets = ts[current][:, None] - offsets[None, :]  # (F, K)
    pos = _nearest(good_ts, targets, tol_us)  # (F, K) into good
    pos_in_good = np.full(len(ts), -1, np.int64)
    pos_in_good[good] = np.arange(len(good))
    pos[:, k - 1] = pos_in_good[current]  # current is itself, even on timestamp ties
    full = (pos >= 0).all(axis=1)
    missing_bad = (_nearest(bad_ts, targets, tol_us) >= 0) & (pos < 0)
    skipped_bad = ~full & missing_bad.any(axis=1)
    indices = good[pos[full]] if full.any() else np.zeros((0, k), np.int64)
    return FrameSchedule(
        sweep_indices=indices.reshape(-1, k).astype(np.int64),
        skipped_no_history=int(np.count_nonzero(~full & ~skipped_bad)),
        skipped_bad_sweep=int(np.count_nonzero(skipped_bad)),
        grid_points_without_sweep=grid_points_without_sweep,
    )


def _checked_points(
    plan: ScenePlan, i: int, reader: SweepReader, config: BuildConfig, stats: FrameStats
) -> NDArray[np.float32]:
    pts = np.asarray(reader(plan, i))
    path = plan.sweep_paths[i] if i < len(plan.sweep_paths) else f"sweep {i}"
    if pts.ndim != 2 or pts.shape[1] != 5:
        raise InputError(f"sweep {i}: expected (N, 5) points, reader gave {pts.shape}",
                         path=path, scene=plan.scene)
    pts = pts.astype(np.float32, copy=False)
    stats.nonfinite_points_dropped += count_nonfinite(
        pts, max_fraction=config.max_nonfinite_fraction, path=path, scene=plan.scene
    )
    stats.sweeps_read += 1
    stats.points_read += len(pts)
    pts = pts.view()  # read-only view: frames share it, the reader's array is untouched
    pts.setflags(write=False)
    return pts


def assemble_frames(
    plan: ScenePlan,
    config: BuildConfig,
    *,
    read_sweep: SweepReader | None = None,
    stats: FrameStats | None = None,
) -> Iterator[Frame]:
    """Yield the frames of one scene in time order (augmentation zeros, variant 0).

    read_sweep(plan, sweep_index) -> (N, 5) float32 defaults to the ``.pcd.bin`` reader.
    Each sweep is read once. Raises InputError (naming file and scene) for a bad sweep
    file or a sweep with more than ``config.max_nonfinite_fraction`` non-finite points;
    the build treats that as a failure of this scene only.
    """
    reader = read_sweep if read_sweep is not None else read_plan_sweep
    stats = stats if stats is not None else FrameStats()
    schedule = frame_schedule(plan, config)
    stats.skipped_no_history += schedule.skipped_no_history
    stats.skipped_bad_sweep += schedule.skipped_bad_sweep
    stats.grid_points_without_sweep += schedule.grid_points_without_sweep
    stats.bad_sweep_reasons.update(plan.bad_sweeps)
    table = TrackTable.from_tracks(plan.tracks, config.class_map)
    idx_all = schedule.sweep_indices
    if len(idx_all) == 0:
        return
    # Sweeps with an index below keep_from[j] are not needed by frame j or any later one.
    keep_from = np.minimum.accumulate(idx_all.min(axis=1)[::-1])[::-1]
    poses = np.asarray(plan.global_SE3_sensor, np.float64)
    k = config.num_sweeps
    cache: dict[int, NDArray[np.float32]] = {}
    for j, idx in enumerate(idx_all):
        for old in [i for i in cache if i < keep_from[j]]:
            del cache[old]
        for i in idx:
            if int(i) not in cache:
                cache[int(i)] = _checked_points(plan, int(i), reader, config, stats)
        c = int(idx[-1])
        current_SE3_global = SE3.from_matrix(poses[c]).inverse()
        current_SE3_sensor = current_SE3_global.to_matrix()[None] @ poses[idx]  # (K, 4, 4)
        current_SE3_sensor[k - 1] = np.eye(4)
        t0 = int(plan.timestamps_us[c])
        prev = int(idx[-2])
        dt_s = (t0 - int(plan.timestamps_us[prev])) * 1e-6
        speed = float(np.linalg.norm(poses[c, :3, 3] - poses[prev, :3, 3]) / dt_s) if dt_s > 0 else 0.0
        labels = labels_at(table, t0, current_SE3_global, config)
        is_kf = bool(plan.is_keyframe[c])
        stats.frames += 1
        stats.keyframes += int(is_kf)
        stats.objects += labels.num_objects
        yield Frame(
            scene=plan.scene,
            log=plan.log,
            split=plan.split,
            source=plan.source,
            source_frame_id=plan.sweep_tokens[c],
            timestamp_us=t0,
            is_keyframe=is_kf,
            sweep_indices=tuple(int(i) for i in idx),
            points_sensor=tuple(cache[int(i)] for i in idx),
            sweep_timestamps_us=np.asarray(plan.timestamps_us, np.int64)[idx].copy(),
            current_SE3_sensor=current_SE3_sensor,
            labels=labels,
            ego_speed_mps=speed,
            augmentation=np.zeros(4),
            variant=0,
        )
