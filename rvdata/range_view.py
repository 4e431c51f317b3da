"""Frames -> samples of the cache contract: multi-sweep range images, warps, cell labels.

Per sweep k the native range image (its own viewpoint) gives the stored float32 arrays
range_m, azimuth_rad, elevation_rad and intensity and point_index. Its rows follow the
spec's ``native_rows`` rule: with "laser", a point whose sweep records its laser (a finite
ring, column 4) takes row H-1-ring, a point without one (ring NaN) the nearest-elevation
row; augmented sweeps are moved points and always take nearest-elevation rows. The point of a cell is
the *canonical* point ``spherical_to_xyz`` of those float32 values (rvdata/derive.py), so
that everything in a sample is a function of what the cache stores:

* warp_index[k] (k = 0..K-2): the canonical points of sweep k, moved into sweep k+1's frame
  by the float32 cast of inv(current_SE3_sensor[k+1]) @ current_SE3_sensor[k] exactly as
  derive moves them, projected into sweep k+1's image; each cell i gets the flat cell j of
  the winner (smallest range, ties to the lower j), -1 where none.
* current_index[k]: the same into current (sweep K-1) with inv(P[K-1]) @ P[k].
* cell_class / cell_instance: the first object (index into boxes) whose t=0 box contains
  the canonical point of a cell of the current image; 0 / -1 elsewhere.
* box_num_points: finite raw points of the current sweep inside each t=0 box (each box
  counted on its own).
The derived keys (features' ``_current`` channels, valid, offsets) come from
``derive_sample``, the same function the cache reader calls.

Work shared between frames: a sweep's native image and the k -> k+1 warp do not depend on
which frame uses them (up to float rounding of the relative pose, which is checked), so a
``SampleBuilder`` keeps them for the frames still to come, keyed by (scene, sweep index).
Augmented frames (non-zero ``augmentation``) move the points, so they bypass the cache.

Notation: K: sweeps, H x W: range image, P = H * W, n: filled cells, M: objects.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rvdata.config import BuildConfig
from rvdata.contract import as_array
from rvdata.derive import SPHERICAL_KEYS, STORED_KEYS, derive_sample, spherical_to_xyz
from rvdata.errors import InputError
from rvdata.frames import Frame
from rvdata.geometry.boxes import boxes_bev_polygons
from rvdata.native_loss import NativeLoss
from rvdata.projection import CellWinners, project_coords, project_winners
from rvdata.rings import ring_agreement
from rvdata.sensors import SensorSpec

logger = logging.getLogger(__name__)

# A sweep with fewer returns (points >= min range) is too small to judge a profile by: the
# native_min_kept_fraction floor applies to sweeps with at least this many.
FLOOR_MIN_RETURNS = 1000


@dataclass(frozen=True)
class SweepImage:
    """The native range image of one sweep, flat, with the canonical points of its cells."""

    point_index: NDArray[np.int32]  # (P,) raw row of the winner, -1 empty
    range_m: NDArray[np.float32]  # (P,)
    azimuth_rad: NDArray[np.float32]  # (P,)
    elevation_rad: NDArray[np.float32]  # (P,)
    intensity: NDArray[np.float32]  # (P,)
    cells: NDArray[np.int64]  # (n,) filled cells, ascending
    xyz: NDArray[np.float32]  # (n, 3) canonical points of the filled cells
    num_points: int  # rows of the raw sweep
    loss: NativeLoss  # where the sweep's points went


def laser_rows(points_sensor: NDArray[np.float32], spec: SensorSpec) -> NDArray[np.int64]:
    """(N,) native row of each point from its ring (column 4) by the profile's ring order
    (``SensorSpec.ring_to_row``), -1 where the ring is NaN (not recorded). Raises ValueError
    for a finite ring that is not a whole number in [0, H)."""
    ring = np.asarray(points_sensor[:, 4], np.float64)
    rows = spec.ring_to_row(ring)
    bad = (rows < 0) & ~np.isnan(ring)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        h = spec.height
        raise ValueError(f"point {i} has ring {ring[i]!r}: expected a whole number in 0..{h - 1} "
                         f"(sensor {spec.name!r} has {h} lasers) or NaN for none")
    return rows


def native_image(points_sensor: NDArray[np.float32], spec: SensorSpec, *, moved: bool = False) -> SweepImage:
    """(N, 5) raw rows of a sweep in its own frame -> its native range image (rows by the
    spec's native_rows rule; ``moved`` points, as an augmented sweep's, by nearest elevation;
    cell losers by the spec's native_collisions rule, augmented sweeps included, except that
    moved points take "neighbour" for "ordered"). A sweep
    whose laser rows are used has its rings checked against its points first
    (rvdata.rings): ValueError naming the ring and both elevations when one disagrees."""
    use_laser = spec.native_rows == "laser" and not moved
    agreement = None
    if use_laser and not np.isnan(points_sensor[:, 4]).all():
        agreement = ring_agreement(spec, points_sensor, points_sensor[:, 4])
        if not agreement.ok:
            raise ValueError(agreement.describe())
    rows = laser_rows(points_sensor, spec) if use_laser else None
    # "ordered" lays a sweep's own rows out again; moved points (no laser, rows by elevation)
    # take the neighbour rule, whose moves stay local, so an online augmentation of the
    # stored points reproduces the built variant's cells (rvdata.augment_online)
    rule = "neighbour" if moved and spec.native_collisions == "ordered" else spec.native_collisions
    wins = project_winners(points_sensor, spec, rows=rows, neighbour=rule == "neighbour", ordered=rule == "ordered")
    r32 = wins.r.astype(np.float32)
    th32 = wins.theta.astype(np.float32)
    ph32 = wins.phi.astype(np.float32)
    laser_won = 0 if rows is None else int(np.count_nonzero(rows[wins.winners] >= 0))
    verified = 0
    if agreement is not None and agreement.agreeing:
        won_rings = points_sensor[wins.winners, 4]
        verified = int(np.count_nonzero(np.isin(won_rings, np.asarray(agreement.agreeing, np.float32))))
    return SweepImage(
        point_index=wins.paint(wins.winners, np.int32, -1),
        range_m=wins.paint(r32, np.float32),
        azimuth_rad=wins.paint(th32, np.float32),
        elevation_rad=wins.paint(ph32, np.float32),
        intensity=wins.paint(points_sensor[wins.winners, 3], np.float32),
        cells=wins.cells,
        # float32 ufuncs are elementwise-exact, so the filled cells alone give derive's points
        xyz=spherical_to_xyz(r32, th32, ph32),
        num_points=len(points_sensor),
        loss=NativeLoss(
            points=len(points_sensor),
            kept=len(wins.cells),
            laser_rows=laser_won,
            dropped_nonfinite=wins.num_nonfinite,
            dropped_too_close=wins.num_too_close,
            dropped_out_of_fov=wins.num_out_of_fov,
            dropped_collision=wins.num_kept - len(wins.cells),
            moved_to_neighbour=wins.num_moved,
            laser_rows_verified=verified,
            rings_recorded=0 if agreement is None else agreement.rings_recorded,
            rings_measured=0 if agreement is None else agreement.rings_measured,
            rings_agree=0 if agreement is None else agreement.rings_agree,
            rings_close=0 if agreement is None else agreement.rings_close,
            ring_worst_error_deg=0.0 if agreement is None else agreement.worst_error_deg,
        ),
    )


def move_points(dst_SE3_src: NDArray[np.float64], xyz: NDArray[np.float32]) -> NDArray[np.float32]:
    """(4, 4) float64, (n, 3) float32 -> (3, n) float32 moved points, in derive's canonical
    float32 order: row c = m[c,0]*x + m[c,1]*y + m[c,2]*z + m[c,3] left to right."""
    m = np.asarray(dst_SE3_src, np.float64).astype(np.float32)
    x, y, z = (np.ascontiguousarray(xyz[:, c]) for c in range(3))
    out = np.empty((3, len(xyz)), np.float32)
    tmp = np.empty(len(xyz), np.float32)
    for c in range(3):
        o = out[c]
        np.multiply(x, m[c, 0], out=o)
        o += np.multiply(y, m[c, 1], out=tmp)
        o += np.multiply(z, m[c, 2], out=tmp)
        o += m[c, 3]
    return out


def moved_winners(src: SweepImage, dst_SE3_src: NDArray[np.float64], spec: SensorSpec) -> CellWinners:
    """Project src's canonical points, moved by dst_SE3_src as derive moves them, into dst's
    image; the winners index src.cells."""
    moved = move_points(dst_SE3_src, src.xyz)
    return project_coords(moved[0], moved[1], moved[2], spec)


def moved_index(src: SweepImage, dst_SE3_src: NDArray[np.float64], spec: SensorSpec) -> NDArray[np.int32]:
    """(P,) for each cell of dst's image: the flat src cell whose moved point wins it, -1 none."""
    wins = moved_winners(src, dst_SE3_src, spec)
    return wins.paint(src.cells[wins.winners], np.int32, -1)


def pair_transforms(poses: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(K, 4, 4) current_SE3_sensor -> (K-1, 4, 4) sensor_{k+1}_SE3_sensor_k and
    (K-1, 4, 4) current_SE3_sensor_k, computed exactly as derive_sample computes them."""
    inv = np.linalg.inv(poses)
    k = len(poses)
    warp = np.stack([inv[i + 1] @ poses[i] for i in range(k - 1)])
    cur = np.stack([inv[k - 1] @ poses[i] for i in range(k - 1)])
    return warp, cur


GRID_CELL_M = 1.0  # bird's-eye buckets for the point-in-box tests
GRID_HALF_M = 64.0  # the grid covers |x|, |y| < 64 m (boxes are ROI objects); beyond: one bucket
_GRID_N = int(2 * GRID_HALF_M / GRID_CELL_M)  # buckets per axis (128 -> 16384 + 1 fit int16)
_GRID_EPS_M = 1e-3  # box extents grow by this before bucketing: float32 bucket keys may round


def _grid_buckets(x: NDArray, y: NDArray) -> NDArray[np.int16]:
    """(N,) coordinates -> bucket ix * G + iy of the BEV grid; G * G for points off the grid
    or non-finite."""
    with np.errstate(invalid="ignore"):
        ix = np.floor((np.asarray(x, np.float32) + np.float32(GRID_HALF_M)) * np.float32(1 / GRID_CELL_M))
        iy = np.floor((np.asarray(y, np.float32) + np.float32(GRID_HALF_M)) * np.float32(1 / GRID_CELL_M))
        off = ~((ix >= 0) & (ix < _GRID_N) & (iy >= 0) & (iy < _GRID_N))  # True for NaN
        key = ix * _GRID_N + iy
    np.putmask(key, off, _GRID_N * _GRID_N)
    return key.astype(np.int16)


def _box_candidates(bucket: NDArray[np.int16], boxes: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(N,) grid bucket of each point -> (Q,) point, (Q,) box pairs: the points in the buckets
    under each box's axis-aligned BEV extent (every bucket for a box that reaches off the
    grid), each point at most once per box."""
    g = _GRID_N
    order = np.argsort(bucket, kind="stable")  # radix sort of int16
    starts = np.zeros(g * g + 2, np.int64)
    np.cumsum(np.bincount(bucket, minlength=g * g + 1), out=starts[1:])
    corners = boxes_bev_polygons(boxes)  # (M, 4, 2)
    lo = np.floor((corners.min(axis=1) - _GRID_EPS_M + GRID_HALF_M) / GRID_CELL_M).astype(np.int64)  # (M, 2)
    hi = np.floor((corners.max(axis=1) + _GRID_EPS_M + GRID_HALF_M) / GRID_CELL_M).astype(np.int64)
    off = (lo.min(axis=1) < 0) | (hi.max(axis=1) >= g)  # off the grid: one range of all points
    lo[off], hi[off] = 0, 0
    rows = hi[:, 0] - lo[:, 0] + 1  # one contiguous run of y buckets per x row of the extent
    box = np.repeat(np.arange(len(boxes)), rows)
    ix = lo[box, 0] + np.arange(len(box)) - np.repeat(np.cumsum(rows) - rows, rows)
    a = ix * g + lo[box, 1]
    b = ix * g + hi[box, 1] + 1
    a[off[box]], b[off[box]] = 0, g * g + 1
    begin, length = starts[a], starts[b] - starts[a]
    total = int(length.sum())
    offsets = np.cumsum(length) - length
    pos = np.arange(total, dtype=np.int64) + np.repeat(begin - offsets, length)
    return order[pos], np.repeat(box, length)


def _inside(points_xyz: NDArray, point: NDArray[np.int64], box: NDArray[np.int64], boxes: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(Q,) pairs -> point inside box, boundaries included (points_in_boxes_mask's arithmetic)."""
    p = np.asarray(points_xyz[point, :3], np.float64)
    b = boxes[box]
    d = p - b[:, :3]
    c, s = np.cos(boxes[:, 6])[box], np.sin(boxes[:, 6])[box]
    with np.errstate(invalid="ignore"):  # non-finite points are never inside
        lx = c * d[:, 0] + s * d[:, 1]
        ly = -s * d[:, 0] + c * d[:, 1]
        return (np.abs(lx) <= b[:, 3] / 2) & (np.abs(ly) <= b[:, 4] / 2) & (np.abs(d[:, 2]) <= b[:, 5] / 2)


def count_points_in_boxes(points_xyz: NDArray, boxes: NDArray[np.float64]) -> NDArray[np.int32]:
    """(N, >=3) points, (M, 7) boxes -> (M,) finite points inside each box (boundaries
    included; each box counted on its own). Points are bucketed on a BEV grid first."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    if len(boxes) == 0 or len(points_xyz) == 0:
        return np.zeros(len(boxes), np.int32)
    point, box = _box_candidates(_grid_buckets(points_xyz[:, 0], points_xyz[:, 1]), boxes)
    inside = _inside(points_xyz, point, box, boxes)
    return np.bincount(box[inside], minlength=len(boxes)).astype(np.int32)


def label_cells(image: SweepImage, boxes: NDArray[np.float64]) -> NDArray[np.int64]:
    """(M, 7) boxes -> (n,) for each filled cell of image: the first box containing its
    canonical point, -1 none."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    m = len(boxes)
    if m == 0 or len(image.cells) == 0:
        return np.full(len(image.cells), -1, np.int64)
    pos, box = _box_candidates(_grid_buckets(image.xyz[:, 0], image.xyz[:, 1]), boxes)
    inside = _inside(image.xyz, pos, box, boxes)
    best = np.full(len(image.cells), m, np.int64)
    np.minimum.at(best, pos[inside], box[inside])  # the lowest box index wins
    best[best == m] = -1
    return best


@dataclass
class BuilderStats:
    """Counters of the work a SampleBuilder did and reused (mutable on purpose)."""

    samples: int = 0
    native_computed: int = 0
    native_reused: int = 0
    warp_computed: int = 0
    warp_reused: int = 0
    warp_pose_mismatch: int = 0  # cached warp recomputed: the moved points differed
    # native loss over the distinct un-augmented sweeps built (each sweep counted once)
    native_sweeps: int = 0
    native_points: int = 0
    native_kept: int = 0
    native_laser_rows: int = 0
    native_dropped_nonfinite: int = 0
    native_dropped_too_close: int = 0
    native_dropped_out_of_fov: int = 0
    native_dropped_collision: int = 0
    native_moved_to_neighbour: int = 0
    native_laser_rows_verified: int = 0
    native_rings_measured: int = 0  # summed over sweeps
    native_rings_agree: int = 0
    native_rings_close: int = 0
    native_ring_worst_error_deg: float = 0.0  # the worst measured ring of any sweep
    native_worst_kept_fraction: float = 1.0  # lowest kept / points >= min_range_m of a sweep

    def count_native(self, loss: NativeLoss) -> None:
        self.native_sweeps += 1
        self.native_points += loss.points
        self.native_kept += loss.kept
        self.native_laser_rows += loss.laser_rows
        self.native_dropped_nonfinite += loss.dropped_nonfinite
        self.native_dropped_too_close += loss.dropped_too_close
        self.native_dropped_out_of_fov += loss.dropped_out_of_fov
        self.native_dropped_collision += loss.dropped_collision
        self.native_moved_to_neighbour += loss.moved_to_neighbour
        self.native_laser_rows_verified += loss.laser_rows_verified
        self.native_rings_measured += loss.rings_measured
        self.native_rings_agree += loss.rings_agree
        self.native_rings_close += loss.rings_close
        self.native_ring_worst_error_deg = max(self.native_ring_worst_error_deg, loss.ring_worst_error_deg)
        self.native_worst_kept_fraction = min(self.native_worst_kept_fraction, loss.kept_fraction_of_returns)

    def native_counters(self) -> dict[str, float]:
        """The native-loss counters (for the build report)."""
        return {k.removeprefix("native_"): v for k, v in dataclasses.asdict(self).items()
                if k.startswith("native_") and k not in ("native_computed", "native_reused")}


@dataclass
class _SharedWork:
    """Native images and k -> k+1 warps of the sweeps the next frames still need."""

    capacity: int
    images: OrderedDict[tuple[str, int], SweepImage] = field(default_factory=OrderedDict)
    # (scene, sweep k, sweep k+1) -> (float32 matrix bytes, (3, n) moved points, warp_index)
    warps: OrderedDict[tuple[str, int, int], tuple[bytes, NDArray[np.float32], NDArray[np.int32]]] = field(
        default_factory=OrderedDict
    )

    def evict(self, scene: str, oldest_sweep: int) -> None:
        """Frames come in time order: drop other scenes and sweeps older than this frame's."""
        caches: tuple[OrderedDict[Any, Any], ...] = (self.images, self.warps)
        for cache in caches:
            for key in [key for key in cache if key[0] != scene or key[1] < oldest_sweep]:
                del cache[key]
            while len(cache) > self.capacity:
                cache.popitem(last=False)


class SampleBuilder:
    """``SampleBuilder(config).build(frame)`` -> a dict with exactly the contract's keys.

    Keeps the native images and warps of the last frame's sweeps for the next frames
    (bounded: at most 2 K of each); ``stats`` counts computed vs reused work. Feed the
    frames of a scene in time order (as assemble_frames yields them) for the sharing to
    work; any order gives the same samples. One builder per worker thread (not thread-safe).
    """

    def __init__(self, config: BuildConfig, *, share_work: bool = True, spec: SensorSpec | None = None) -> None:
        """``spec`` overrides the config's sensor profile (benchmarks and tests of other rules)."""
        self.config = config
        self.spec = config.sensor_spec if spec is None else spec
        self.num_sweeps = config.num_sweeps
        self.share_work = share_work
        self.stats = BuilderStats()
        self._shared = _SharedWork(capacity=2 * config.num_sweeps)
        self._counted: set[tuple[str, int]] = set()  # sweeps whose native loss is counted
        self._counted_scene = ""

    # -- shared work ------------------------------------------------------------------
    def _image(self, frame: Frame, k: int, shared: bool, moved: bool) -> SweepImage:
        pts = frame.points_sensor[k]
        key = (frame.scene, frame.sweep_indices[k])
        if shared:
            img = self._shared.images.get(key)
            if img is not None and img.num_points == len(pts):
                self.stats.native_reused += 1
                return img
        try:
            img = native_image(pts, self.spec, moved=moved)
        except ValueError as e:
            raise InputError(f"frame {frame.source_frame_id}, sweep {frame.sweep_indices[k]} "
                             f"(t = {int(frame.sweep_timestamps_us[k])} us): {e}", scene=frame.scene) from None
        self.stats.native_computed += 1
        if not moved:
            floor = self.config.native_min_kept_fraction
            returns = img.loss.points - img.loss.dropped_nonfinite - img.loss.dropped_too_close
            if returns >= FLOOR_MIN_RETURNS and img.loss.kept_fraction_of_returns < floor:
                spec = self.spec
                raise InputError(
                    f"frame {frame.source_frame_id}, sweep {frame.sweep_indices[k]}: the native image keeps "
                    f"{img.loss.kept_fraction_of_returns:.2%} of the points >= {spec.min_range_m:g} m, below "
                    f"the floor {floor:.0%} (sensor {spec.name!r}, {spec.height} x {spec.width}, "
                    f"native_collisions {spec.native_collisions!r}): the profile does not fit this sensor's sweeps",
                    scene=frame.scene)
            if frame.scene != self._counted_scene:  # scenes come one after another
                self._counted.clear()
                self._counted_scene = frame.scene
            if key not in self._counted:
                self._counted.add(key)
                self.stats.count_native(img.loss)
        if shared:
            self._shared.images[key] = img
        return img

    def _warp(self, frame: Frame, k: int, images: list[SweepImage], m: NDArray[np.float64], shared: bool) -> NDArray[np.int32]:
        """warp_index[k]. The relative pose of two sweeps is the same in every frame up to
        float64 rounding, which can flip a float32 bit of the cast matrix (tiny elements of a
        near-identity rotation); then the moved points decide: equal moved points give an
        equal projection."""
        key = (frame.scene, frame.sweep_indices[k], frame.sweep_indices[k + 1])
        m32 = m.astype(np.float32).tobytes()
        hit = self._shared.warps.get(key) if shared else None
        if hit is not None and hit[0] == m32:
            self.stats.warp_reused += 1
            return hit[2]
        moved = move_points(m, images[k].xyz)
        if hit is not None:
            if np.array_equal(hit[1], moved):
                self.stats.warp_reused += 1
                return hit[2]
            self.stats.warp_pose_mismatch += 1
        wins = project_coords(moved[0], moved[1], moved[2], self.spec)
        index = wins.paint(images[k].cells[wins.winners], np.int32, -1)
        self.stats.warp_computed += 1
        if shared:
            self._shared.warps[key] = (m32, moved, index)
        return index

    # -- build ------------------------------------------------------------------------
    def _check(self, frame: Frame) -> None:
        k = self.num_sweeps
        where = f"frame {frame.source_frame_id}"
        if len(frame.points_sensor) != k or len(frame.sweep_indices) != k:
            raise InputError(f"{where}: expected {k} sweeps, got {len(frame.points_sensor)}", scene=frame.scene)
        for i, p in enumerate(frame.points_sensor):
            if p.ndim != 2 or p.shape[1] != 5 or p.dtype != np.float32:
                raise InputError(f"{where}: sweep {i} must be (N, 5) float32, got {p.shape} {p.dtype}",
                                 scene=frame.scene)
        poses = np.asarray(frame.current_SE3_sensor)
        if poses.shape != (k, 4, 4) or not np.all(np.isfinite(poses)):
            raise InputError(f"{where}: current_SE3_sensor must be finite ({k}, 4, 4), got {poses.shape}",
                             scene=frame.scene)
        rot = poses[:, :3, :3]
        ortho = np.abs(rot.transpose(0, 2, 1) @ rot - np.eye(3)).max(axis=(1, 2))
        bottom = np.abs(poses[:, 3] - [0, 0, 0, 1]).max(axis=1)
        bad = np.flatnonzero((ortho > 1e-6) | (bottom > 0))
        if bad.size:
            raise InputError(f"{where}: current_SE3_sensor[{int(bad[0])}] is not a rigid transform",
                             scene=frame.scene)

    def build(self, frame: Frame) -> dict[str, Any]:
        """One sample (the cache contract's dict) from a frame (augmented or not)."""
        self._check(frame)
        K, spec = self.num_sweeps, self.spec
        H, W = spec.shape
        P = H * W
        aug = np.asarray(frame.augmentation, np.float64)
        moved = bool(np.any(aug))
        shared = self.share_work and not moved
        images = [self._image(frame, k, shared, moved) for k in range(K)]
        poses = np.asarray(frame.current_SE3_sensor, np.float64)
        warp_m, cur_m = pair_transforms(poses)

        warp_index = np.empty((K - 1, P), np.int32)
        current_index = np.empty((K - 1, P), np.int32)
        for k in range(K - 1):
            warp_index[k] = self._warp(frame, k, images, warp_m[k], shared)
        for k in range(K - 1):
            if k == K - 2 and np.array_equal(cur_m[k].astype(np.float32), warp_m[k].astype(np.float32)):
                current_index[k] = warp_index[k]  # the last warp is the move into current
            else:
                current_index[k] = moved_index(images[k], cur_m[k], spec)
        cell_class, cell_instance, box_num_points = self._cell_labels(frame, images[K - 1])
        if shared:
            self._shared.evict(frame.scene, min(frame.sweep_indices))

        values = {
            **{name: np.stack([getattr(im, name) for im in images]).reshape(K, H, W)
               for name in (*SPHERICAL_KEYS, "point_index")},
            "warp_index": warp_index.reshape(K - 1, H, W),
            "current_index": current_index.reshape(K - 1, H, W),
            "cell_class": cell_class.reshape(H, W),
            "cell_instance": cell_instance.reshape(H, W),
            "boxes": frame.labels.boxes,
            "box_valid": frame.labels.box_valid,
            "box_class": frame.labels.box_class,
            "box_id": frame.labels.box_id,
            "box_num_points": box_num_points,
            "current_SE3_sensor": poses,
            "sweep_timestamps_us": frame.sweep_timestamps_us,
            "augmentation": aug,
        }
        self.stats.samples += 1  # dtypes from the catalog (rvdata/contract.py)
        return derive_sample({name: as_array(name, values[name]) for name in STORED_KEYS})

    def _cell_labels(self, frame: Frame, current: SweepImage) -> tuple[NDArray, NDArray, NDArray]:
        """(P,) cell_class uint8, (P,) cell_instance int32, (M,) box_num_points int32."""
        P = len(current.point_index)
        labels = frame.labels
        m = len(labels.box_class)
        cell_instance = np.full(P, -1, np.int32)
        cell_class = np.zeros(P, np.uint8)
        num_points = np.zeros(m, np.int32)
        live = np.flatnonzero(np.asarray(labels.box_valid)[:, 0]) if m else np.zeros(0, np.int64)
        if live.size == 0:
            return cell_class, cell_instance, num_points
        boxes0 = np.asarray(labels.boxes, np.float64)[live, 0]  # (m', 7) t=0 boxes
        inside = label_cells(current, boxes0)  # (n,) index into live, -1 none
        hit = inside >= 0
        obj = live[inside[hit]]
        cell_instance[current.cells[hit]] = obj
        cell_class[current.cells[hit]] = np.asarray(labels.box_class, np.uint8)[obj]
        num_points[live] = count_points_in_boxes(frame.points_sensor[-1], boxes0)
        return cell_class, cell_instance, num_points
