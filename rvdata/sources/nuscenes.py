"""nuScenes planner: with nuscenes_tables (loading and diagnosing the tables), the only
module that imports nuscenes-devkit.

``plan_nuscenes`` loads ``NuScenes(version, dataroot)`` once (on the driver) and makes one
small, picklable ScenePlan per scene from the loaded tables (``plans_from_devkit`` does the
same on a NuScenes object you already have). It reads each table column once with
map/itemgetter/fromiter and the devkit's own token indexes, then slices per scene:

* LIDAR_TOP sweeps sorted by time: absolute ``.pcd.bin`` paths, sample_data tokens,
  timestamps, keyframe flags and ``global_SE3_sensor = global_SE3_ego ∘ ego_SE3_sensor``.
* One Track per instance: annotation times (the sample timestamps), global centers,
  rotations (w, x, y, z), sizes converted from nuScenes (w, l, h) to (l, w, h) HERE and
  nowhere else, category name, instance token, num_lidar_pts.

Failures are isolated per scene:

* Sweep-level problems (a sample_data whose ego pose is missing) do not fail the scene:
  the sweep goes to ``ScenePlan.bad_sweeps`` (index -> reason) with a NaN pose, and
  frame assembly skips and counts the frames that would need it.
* Scene-level problems (no LIDAR_TOP sweeps, a broken annotation chain: prev/next that
  point to a missing annotation or disagree with the time order, non-finite or
  non-positive annotation values, two annotations of one instance at one time, an
  annotation of an instance that ``instance.json`` lacks, a calibration whose rotation is
  not a unit quaternion, LIDAR_TOP timestamps that do not increase along the sample_data
  prev/next chain, no sweep with a usable ego pose, ego motion faster than
  MAX_EGO_SPEED_MPS between two sweeps) make an InputError naming the scene, the table
  file and the record. Other scenes are still planned. A table that is not valid JSON
  fails the whole dataset with an InputError naming that file. Pass a
  list as ``failures`` to collect these errors and get the good plans; without it,
  ``plan_nuscenes`` raises one InputError listing every failed scene after planning all.

Plan arrays are read-only views (a view pickles only its own rows). Splits: the devkit's
predefined splits (``mini_train``, ``mini_val``, ``train``, ``val``,
``test``, ``train_detect``, ``train_track``), a custom split from the dataset's
``splits.json`` (devkit convention), or an explicit scene list.

Notation: S: sweeps of a scene, n: annotations of one instance.
"""

from __future__ import annotations

import gc
import json
import logging
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import chain, count, repeat
from operator import eq, itemgetter
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rvdata.errors import ConfigError, InputError
from rvdata.geometry import quat_to_matrix
from rvdata.plan import ScenePlan, Track
from rvdata.sources.nuscenes_tables import MAX_EGO_SPEED_MPS as MAX_EGO_SPEED_MPS
from rvdata.sources.nuscenes_tables import UNIT_QUATERNION_TOL
from rvdata.sources.nuscenes_tables import SceneError as _SceneError
from rvdata.sources.nuscenes_tables import check_sweeps as _check_sweeps
from rvdata.sources.nuscenes_tables import load_devkit as _load_devkit
from rvdata.sources.nuscenes_tables import usable_poses as _usable_poses

logger = logging.getLogger(__name__)

LIDAR_CHANNEL = "LIDAR_TOP"


def _split_scenes(nusc: Any, split: str) -> list[str]:
    from nuscenes.utils.splits import create_splits_scenes

    predefined = create_splits_scenes()
    if split in predefined:
        return list(predefined[split])
    custom_path = os.path.join(nusc.dataroot, nusc.version, "splits.json")
    custom: dict[str, Any] = {}
    if os.path.isfile(custom_path):
        try:
            with open(custom_path) as f:
                custom = json.load(f)
        except (OSError, ValueError) as e:
            raise InputError(f"cannot read custom splits: {e}", path=custom_path) from None
        if split in custom:
            if not isinstance(custom[split], list):
                raise InputError(f"split {split!r} must be a list of scene names", path=custom_path)
            return [str(s) for s in custom[split]]
    known = sorted(predefined) + sorted(custom)
    raise ConfigError(f"unknown nuScenes split {split!r}; known splits: {known}")


def _default_split_of(version: str) -> dict[str, str]:
    from nuscenes.utils.splits import create_splits_scenes

    predefined = create_splits_scenes()
    names = ("mini_train", "mini_val") if "mini" in version else ("train", "val", "test")
    return {scene: name for name in names for scene in predefined[name]}


def _select_scenes(
    nusc: Any, split: str | None, scenes: Sequence[str] | None
) -> list[tuple[str, str]]:
    """[(scene name, split label)] in dataset order; ConfigError for unknown names."""
    available = [s["name"] for s in nusc.scene]
    available_set = set(available)
    if scenes is not None:
        if isinstance(scenes, str):
            raise ConfigError(f"scenes: expected a list of scene names, got the string {scenes!r}")
        unknown = sorted(set(scenes) - available_set)
        if unknown:
            raise ConfigError(
                f"scenes not in {nusc.version} at {nusc.dataroot}: {unknown}"
            )
    if split is not None:
        in_split = _split_scenes(nusc, split)
        present = [s for s in in_split if s in available_set]
        if not present:
            raise ConfigError(
                f"split {split!r} has no scene in {nusc.version} at {nusc.dataroot} "
                f"(it names {len(in_split)} scenes, e.g. {in_split[:3]})"
            )
        if len(present) < len(in_split):
            logger.warning("split %r: %d of its %d scenes are not in %s; planning the %d present",
                           split, len(in_split) - len(present), len(in_split), nusc.version,
                           len(present))
        if scenes is not None:
            outside = sorted(set(scenes) - set(in_split))
            if outside:
                raise ConfigError(f"scenes not in split {split!r}: {outside}")
        wanted = set(scenes) if scenes is not None else set(present)
        return [(s, split) for s in available if s in wanted]
    default = _default_split_of(nusc.version)
    wanted = set(scenes) if scenes is not None else available_set
    return [(s, default.get(s, "custom")) for s in available if s in wanted]


def _poses(
    translations: NDArray[np.float64], rotations_wxyz: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(S, 3), (S, 4) -> (S, 4, 4) rigid transforms (rows with NaN stay NaN)."""
    m = np.zeros((len(translations), 4, 4))
    with np.errstate(invalid="ignore"):
        m[:, :3, :3] = quat_to_matrix(rotations_wxyz)
    m[:, :3, 3] = translations
    m[:, 3, 3] = 1.0
    return m


def _floats(values: Any, width: int, n: int, what: str, path: str) -> NDArray[np.float64]:
    """Flatten n records of `width` numbers each into (n, width) float64, read-only."""
    try:
        flat = np.fromiter(chain.from_iterable(values), np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"malformed {what}: {e}", path=path) from None
    if flat.size != n * width:
        raise InputError(f"malformed {what}: expected {width} numbers per record", path=path)
    out = flat.reshape(n, width)
    out.setflags(write=False)
    return out


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.setflags(write=False)
    return a


@dataclass
class _Sweeps:
    """LIDAR_TOP sample_data of the selected scenes as columns, sorted by (scene, time)."""

    bounds: NDArray[np.int64]  # (scenes + 1,) scene c owns rows bounds[c]:bounds[c+1]
    timestamps_us: NDArray[np.int64]
    is_keyframe: NDArray[np.bool_]
    tokens: list[str]
    paths: list[str]
    ego_pose_tokens: list[str]
    missing_pose: NDArray[np.bool_]
    global_SE3_sensor: NDArray[np.float64]  # (S, 4, 4)
    prevs: list[str]  # sample_data prev / next tokens (the LIDAR_TOP chain)
    nexts: list[str]
    ego_translation_m: NDArray[np.float64]  # (S, 3) NaN where the pose is missing
    bad_ego_rotation: NDArray[np.bool_]  # ego pose rotation not a unit quaternion
    bad_calibration: NDArray[np.bool_]  # its calibrated_sensor rotation is not a unit quaternion
    calibration_tokens: list[str]
    calibration_norms: NDArray[np.float64]


def _column(recs: list[dict[str, Any]], key: str, order: list[int]) -> list[Any]:
    """recs[i][key] for i in order (read in record order, permuted as a list)."""
    values = list(map(itemgetter(key), recs))
    return list(map(values.__getitem__, order))


def _sweep_columns(nusc: Any, sample_code: dict[str, int], n_scenes: int, root: str) -> _Sweeps:
    """One C-speed pass (map / itemgetter / fromiter) over sample_data.

    Columns are read in table order (memory order of the records) and then permuted.
    """
    table_root = os.path.join(root, nusc.version)
    table = nusc.sample_data
    n_all = len(table)
    is_lidar = np.fromiter(map(LIDAR_CHANNEL.__eq__, map(itemgetter("channel"), table)), bool, n_all)
    codes_all = np.fromiter(map(sample_code.get, map(itemgetter("sample_token"), table), repeat(-1)),
                            np.int64, n_all)
    sel = np.flatnonzero(is_lidar & (codes_all >= 0))
    recs = list(map(table.__getitem__, sel.tolist()))
    n = len(recs)
    ts = np.fromiter(map(itemgetter("timestamp"), recs), np.int64, n)
    order = np.lexsort((ts, codes_all[sel]))
    order_list = order.tolist()
    ego_tokens = list(map(itemgetter("ego_pose_token"), recs))
    ego_index = nusc._token2ind["ego_pose"]  # the devkit's own token -> row index
    rows = np.fromiter(map(ego_index.get, ego_tokens, repeat(-1)), np.int64, n)
    missing = rows < 0
    ego_recs = list(map(nusc.ego_pose.__getitem__, rows[~missing].tolist()))
    ego = np.full((n, 7), np.nan)  # translation (3), rotation (4)
    ego[~missing] = _floats(map(chain.from_iterable, map(itemgetter("translation", "rotation"), ego_recs)),
                            7, len(ego_recs), "ego_pose translation / rotation",
                            os.path.join(table_root, "ego_pose.json"))
    cs_of: dict[str, int] = {}
    cs_first = np.fromiter(map(cs_of.setdefault, map(itemgetter("calibrated_sensor_token"), recs),
                               count()), np.int64, n)
    _, cs_idx = np.unique(cs_first, return_inverse=True)  # dense codes, in cs_of order
    cs_recs = [nusc.get("calibrated_sensor", t) for t in cs_of]
    cs = _floats(map(chain.from_iterable, map(itemgetter("translation", "rotation"), cs_recs)),
                 7, len(cs_recs), "calibrated_sensor translation / rotation",
                 os.path.join(table_root, "calibrated_sensor.json"))
    cs_norm = np.linalg.norm(cs[:, 3:], axis=1)
    cs_bad = ~(np.abs(cs_norm - 1.0) <= UNIT_QUATERNION_TOL)  # NaN counts as bad
    ego_norm = np.linalg.norm(ego[:, 3:], axis=1)
    ego_bad = ~missing & ~(np.abs(ego_norm - 1.0) <= UNIT_QUATERNION_TOL)
    ego_SE3_sensor = _poses(cs[:, :3], cs[:, 3:])
    global_SE3_sensor = (_poses(ego[:, :3], ego[:, 3:]) @ ego_SE3_sensor[cs_idx.reshape(-1)])[order]
    cs_tokens = list(cs_of)
    cs_row = cs_idx.reshape(-1)[order]
    prefix = root.rstrip(os.sep) + os.sep
    return _Sweeps(
        bounds=np.searchsorted(codes_all[sel][order], np.arange(n_scenes + 1)),
        timestamps_us=_readonly(ts[order]),
        is_keyframe=_readonly(np.fromiter(map(itemgetter("is_key_frame"), recs), bool, n)[order]),
        tokens=_column(recs, "token", order_list),
        paths=list(map(prefix.__add__, _column(recs, "filename", order_list))),
        ego_pose_tokens=list(map(ego_tokens.__getitem__, order_list)),
        missing_pose=missing[order],
        global_SE3_sensor=global_SE3_sensor,
        prevs=_column(recs, "prev", order_list),
        nexts=_column(recs, "next", order_list),
        ego_translation_m=ego[order, :3],
        bad_ego_rotation=ego_bad[order],
        bad_calibration=cs_bad[cs_row],
        calibration_tokens=[cs_tokens[c] for c in cs_row.tolist()],
        calibration_norms=cs_norm[cs_row],
    )


@dataclass
class _Annotations:
    """sample_annotation of the selected scenes, sorted by (scene, instance, time)."""

    bounds: NDArray[np.int64]  # (scenes + 1,)
    recs: list[dict[str, Any]]  # in table order; row p is recs[order[p]]
    order: list[int]
    instance: NDArray[np.int64]  # instance code per row
    times_us: NDArray[np.int64]
    centers_global_m: NDArray[np.float64]  # (n, 3)
    rotations_global_wxyz: NDArray[np.float64]  # (n, 4)
    sizes_lwh_m: NDArray[np.float64]  # (n, 3)
    num_lidar_pts: NDArray[np.int32]
    failures: dict[int, str]  # scene code -> first problem found


def _annotation_columns(
    nusc: Any, sample_code: dict[str, int], n_scenes: int, sample_ts: dict[str, int]
) -> _Annotations:
    """One C-speed pass over sample_annotation, then chain and value checks per row."""
    table = nusc.sample_annotation
    path = os.path.join(nusc.dataroot, nusc.version, "sample_annotation.json")
    samples = list(map(itemgetter("sample_token"), table))
    codes_all = np.fromiter(map(sample_code.get, samples, repeat(-1)), np.int64, len(table))
    sel = np.flatnonzero(codes_all >= 0).tolist()
    recs = list(map(table.__getitem__, sel))
    n = len(recs)
    times = np.fromiter(map(sample_ts.__getitem__, map(samples.__getitem__, sel)), np.int64, n)
    inst_code: dict[str, int] = {}
    inst = np.fromiter(map(inst_code.setdefault, map(itemgetter("instance_token"), recs), count()),
                       np.int64, n)
    codes = codes_all[sel]
    order = np.lexsort((times, inst, codes))
    order_list = order.tolist()
    codes, times, inst = codes[order], times[order], inst[order]
    failures: dict[int, str] = {}

    def fail(pos: int, message: str) -> None:
        failures.setdefault(int(codes[pos]), message)

    # Columns are read in table order (memory order of the records), then permuted.
    tokens = _column(recs, "token", order_list)
    nexts = _column(recs, "next", order_list)
    prevs = _column(recs, "prev", order_list)
    def instance_at(pos: int) -> str:
        return str(recs[order_list[pos]]["instance_token"])

    same = (inst[1:] == inst[:-1]) & (codes[1:] == codes[:-1])  # consecutive rows of one instance
    for p in np.flatnonzero(same & (times[1:] == times[:-1])):
        fail(p, f"instance {instance_at(p)}: two annotations at one sample time")
    next_ok = np.fromiter(map(eq, nexts[:-1], tokens[1:]), bool, max(n - 1, 0))
    prev_ok = np.fromiter(map(eq, prevs[1:], tokens[:-1]), bool, max(n - 1, 0))
    for p in np.flatnonzero(same & ~(next_ok & prev_ok)):
        fail(p, f"broken annotation chain of instance {instance_at(p)}: annotation "
                f"{tokens[p]} has next={nexts[p]!r}, annotation {tokens[p + 1]} has "
                f"prev={prevs[p + 1]!r}, but they are consecutive in time")
    ann_tokens = nusc._token2ind["sample_annotation"]
    firsts = np.flatnonzero(np.r_[True, ~same]) if n else np.zeros(0, np.int64)
    lasts = np.r_[firsts[1:] - 1, n - 1] if n else firsts
    for key, links, ends in (("prev", prevs, firsts), ("next", nexts, lasts)):
        for p in ends.tolist():
            if links[p] and links[p] not in ann_tokens:
                fail(p, f"broken annotation chain of instance {instance_at(p)}: annotation "
                        f"{tokens[p]} has {key}={links[p]!r}, which is not an annotation")

    values = _floats(map(chain.from_iterable, map(itemgetter("translation", "rotation", "size"), recs)),
                     10, n, "annotation translation / rotation / size", path)[order]
    centers = _readonly(values[:, 0:3])
    rotations = _readonly(values[:, 3:7])
    sizes_lwh = _readonly(values[:, [8, 7, 9]])  # nuScenes (w, l, h) -> (l, w, h)
    ok = (np.isfinite(values).all(1) & (sizes_lwh > 0).all(1)
          & (np.linalg.norm(rotations, axis=1) > 1e-9))
    for p in np.flatnonzero(~ok):
        fail(p, f"annotation {tokens[p]} of instance {instance_at(p)}: non-finite values, "
                "non-positive size or zero rotation")
    try:
        num_pts = np.fromiter(map(dict.get, recs, repeat("num_lidar_pts"), repeat(-1)),
                              np.int32, n)[order]
    except (TypeError, ValueError) as e:
        raise InputError(f"malformed num_lidar_pts: {e}", path=path) from None
    return _Annotations(
        bounds=np.searchsorted(codes, np.arange(n_scenes + 1)),
        recs=recs, order=order_list,
        instance=inst, times_us=_readonly(times), centers_global_m=centers,
        rotations_global_wxyz=rotations, sizes_lwh_m=sizes_lwh,
        num_lidar_pts=_readonly(num_pts), failures=failures,
    )


def _tracks_of(anns: _Annotations, lo: int, hi: int) -> tuple[Track, ...]:
    """One Track per instance of the scene owning rows lo:hi (read-only views)."""
    if lo == hi:
        return ()
    inst = anns.instance[lo:hi]
    starts = (lo + np.flatnonzero(np.r_[True, inst[1:] != inst[:-1]])).tolist()
    ends = [*starts[1:], hi]
    tracks = [
        Track(
            track_id=anns.recs[anns.order[a]]["instance_token"],
            category=anns.recs[anns.order[a]]["category_name"],
            times_us=anns.times_us[a:b],
            centers_global_m=anns.centers_global_m[a:b],
            rotations_global_wxyz=anns.rotations_global_wxyz[a:b],
            sizes_lwh_m=anns.sizes_lwh_m[a:b],
            num_lidar_pts=anns.num_lidar_pts[a:b],
        )
        for a, b in zip(starts, ends, strict=True)
    ]
    tracks.sort(key=lambda t: (int(t.times_us[0]), t.track_id))
    return tuple(tracks)


def plan_nuscenes(
    dataroot: str | Path,
    version: str,
    *,
    split: str | None = None,
    scenes: Sequence[str] | None = None,
    failures: list[InputError] | None = None,
) -> list[ScenePlan]:
    """Plan the scenes of a nuScenes-format dataset (all, a split, or a list).

    Returns the plans in the dataset's scene order. ConfigError for an unknown split or
    scene name; InputError for tables the devkit cannot load. Scene-level failures: see
    the module docstring (collected in ``failures`` when given, else raised together).

    The cyclic garbage collector is paused while the tables load and the plans are made
    (millions of acyclic records: collections would only re-scan them), and the devkit
    object is released on return (its explorer back-reference is a cycle that would
    otherwise keep the tables, GBs for trainval, alive until the next full collection).
    """
    nusc = None
    with _gc_paused():
        try:
            nusc, load_errors = _load_devkit(os.path.abspath(os.fspath(dataroot)), version)
            return _plans(nusc, split, scenes, failures, load_errors)
        finally:
            if nusc is not None:
                nusc.explorer = None  # break NuScenes <-> NuScenesExplorer: freed by refcount
            del nusc


@contextmanager
def _gc_paused() -> Iterator[None]:
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def plans_from_devkit(
    nusc: Any,
    *,
    split: str | None = None,
    scenes: Sequence[str] | None = None,
    failures: list[InputError] | None = None,
) -> list[ScenePlan]:
    """plan_nuscenes on an already loaded ``NuScenes`` object (same rules and errors).

    One pass over sample_data and one over sample_annotation for all selected scenes,
    then numpy per column; per-scene work is slicing. The cyclic GC is paused meanwhile.
    """
    with _gc_paused():
        return _plans(nusc, split, scenes, failures)


def _plans(
    nusc: Any, split: str | None, scenes: Sequence[str] | None, failures: list[InputError] | None,
    load_errors: dict[str, InputError] | None = None,
) -> list[ScenePlan]:
    root = os.path.abspath(nusc.dataroot)
    table_root = os.path.join(root, nusc.version)
    selected = _select_scenes(nusc, split, scenes)
    scene_recs = {s["name"]: s for s in nusc.scene}
    scene_code = {scene_recs[name]["token"]: c for c, (name, _) in enumerate(selected)}
    sample_code = {s["token"]: scene_code.get(s["scene_token"], -1) for s in nusc.sample}
    sample_ts = {s["token"]: int(s["timestamp"]) for s in nusc.sample}
    log_names = {rec["token"]: rec.get("logfile", rec["token"]) for rec in nusc.log}
    sweeps = _sweep_columns(nusc, sample_code, len(selected), root)
    anns = _annotation_columns(nusc, sample_code, len(selected), sample_ts)
    if selected and not nusc.sample_annotation:
        logger.warning("%s: the table holds no annotation: the cache will have no objects",
                       os.path.join(table_root, "sample_annotation.json"))

    plans: list[ScenePlan] = []
    errors: list[InputError] = []
    for code, (name, split_label) in enumerate(selected):
        lo, hi = int(sweeps.bounds[code]), int(sweeps.bounds[code + 1])
        if load_errors and name in load_errors:
            logger.warning("%s", load_errors[name])
            errors.append(load_errors[name])
            continue
        try:
            if code in anns.failures:
                raise _SceneError(anns.failures[code], "sample_annotation")
            if lo == hi:
                raise _SceneError(f"no {LIDAR_CHANNEL} sample_data", "sample_data")
            _check_sweeps(sweeps, lo, hi)
            tracks = _tracks_of(anns, int(anns.bounds[code]), int(anns.bounds[code + 1]))
            poses, bad = _usable_poses(sweeps, lo, hi)
        except _SceneError as e:
            err = InputError(str(e), path=os.path.join(table_root, f"{e.table}.json"), scene=name)
            logger.warning("%s", err)
            errors.append(err)
            continue
        if bad:
            logger.warning("scene %s: %d of %d sweeps have no usable pose", name, len(bad), hi - lo)
        scene_rec = scene_recs[name]
        plans.append(ScenePlan(
            scene=name,
            log=log_names.get(scene_rec["log_token"], scene_rec["log_token"]),
            split=split_label,
            source="nuscenes",
            sweep_paths=tuple(sweeps.paths[lo:hi]),
            sweep_tokens=tuple(sweeps.tokens[lo:hi]),
            timestamps_us=sweeps.timestamps_us[lo:hi],
            global_SE3_sensor=_readonly(poses),
            is_keyframe=sweeps.is_keyframe[lo:hi],
            tracks=tracks,
            bad_sweeps=bad,
        ))
    if failures is not None:
        failures.extend(errors)
    elif errors:
        raise InputError(
            f"{len(errors)} of {len(selected)} scenes cannot be planned (pass failures=[] to "
            "plan the others):\n" + "\n".join(str(e) for e in errors),
            path=table_root,
        )
    return plans
