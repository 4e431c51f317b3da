"""Loading nuScenes tables through the devkit, and naming what is wrong when it cannot.

``load_devkit`` returns the ``NuScenes`` object plus an InputError per scene whose records
had to be left out: the devkit's own loader raises a bare ``KeyError`` for one annotation
of an instance that ``instance.json`` lacks, naming neither table nor scene, and a bare
``JSONDecodeError`` for a damaged table, naming no file. On such a failure this module
reads the tables itself to find the file or the records, and loads the devkit again
without those records, so that only their scenes fail. ``check_sweeps`` and
``usable_poses`` are the planner's per-scene checks of calibrations, the sample_data chain
and the ego poses.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rvdata.errors import InputError

LIDAR_CHANNEL = "LIDAR_TOP"
# Faster than any road vehicle (270 km/h): two sweeps whose ego positions imply more are a
# bad pose or timestamp, not motion. Checked between consecutive sweeps with usable poses.
MAX_EGO_SPEED_MPS = 75.0
UNIT_QUATERNION_TOL = 1e-2  # |‖q‖ - 1| allowed for calibration and ego pose rotations


class SceneError(Exception):
    """Internal: a scene-level problem, turned into an InputError for that scene."""

    def __init__(self, message: str, table: str) -> None:
        super().__init__(message)
        self.table = table


def load_devkit(dataroot: str, version: str) -> tuple[Any, dict[str, InputError]]:
    """(NuScenes, scene name -> InputError of the scenes whose records the devkit could not
    load). When the devkit fails on annotations of instances that instance.json lacks, those
    records are left out of a second load and their scenes fail alone; a table that is not
    valid JSON fails the whole dataset, naming the file."""
    from nuscenes.nuscenes import NuScenes

    table_root = os.path.join(dataroot, version)
    if not os.path.isdir(table_root):
        raise InputError(f"no nuScenes tables for version {version!r}", path=table_root)
    try:
        return NuScenes(version=version, dataroot=dataroot, verbose=False), {}
    except (KeyError, IndexError, ValueError, AssertionError, OSError) as e:
        first = e
    bad_json = _unreadable_table(table_root)
    if bad_json is not None:
        raise bad_json
    dropped, scene_errors = _dangling_annotations(table_root)
    if dropped:
        try:
            return _FilteredNuScenes.load(version, dataroot, dropped), scene_errors
        except (KeyError, IndexError, ValueError, AssertionError, OSError) as e:
            first = e
    # ValueError covers json.JSONDecodeError; KeyError a dangling token in the tables.
    raise InputError(f"nuscenes-devkit cannot load the tables: {type(first).__name__}: {first}",
                     path=table_root) from None


_TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
           "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")


def _read_table(table_root: str, name: str) -> list[dict[str, Any]]:
    path = os.path.join(table_root, f"{name}.json")
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise InputError(f"cannot read the table: {e.strerror or e}", path=path) from None
    try:
        table = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as e:
        what = "is empty" if not raw.strip() else f"is not valid JSON ({e})"
        raise InputError(f"table {what}", path=path) from None
    if not isinstance(table, list):
        raise InputError(f"table is a JSON {type(table).__name__}, expected a list of records",
                         path=path)
    return table


def _unreadable_table(table_root: str) -> InputError | None:
    """The first table file that cannot be read as a JSON list, as an InputError naming it."""
    for name in _TABLES:
        if not os.path.exists(os.path.join(table_root, f"{name}.json")):
            continue
        try:
            _read_table(table_root, name)
        except InputError as e:
            return e
    return None


def _dangling_annotations(table_root: str) -> tuple[set[str], dict[str, InputError]]:
    """Annotation tokens whose instance is not in instance.json, and an InputError per scene."""
    instances = {r.get("token") for r in _read_table(table_root, "instance")}
    anns = _read_table(table_root, "sample_annotation")
    scene_of_sample = {r.get("token"): r.get("scene_token") for r in _read_table(table_root, "sample")}
    scene_name = {r.get("token"): r.get("name") for r in _read_table(table_root, "scene")}
    path = os.path.join(table_root, "sample_annotation.json")
    dropped: set[str] = set()
    errors: dict[str, InputError] = {}
    for r in anns:
        if r.get("instance_token") in instances:
            continue
        dropped.add(str(r.get("token")))
        name = scene_name.get(scene_of_sample.get(r.get("sample_token")))
        if name is not None and name not in errors:
            errors[name] = InputError(
                f"annotation {r.get('token')} names instance {r.get('instance_token')!r}, "
                "which is not in instance.json", path=path, scene=name)
    return dropped, errors


class _FilteredNuScenes:
    """Loads the devkit with some sample_annotation records left out (their scenes fail)."""

    @staticmethod
    def load(version: str, dataroot: str, dropped_annotations: set[str]) -> Any:
        from nuscenes.nuscenes import NuScenes

        class Filtered(NuScenes):  # type: ignore[misc]
            def __load_table__(self, table_name: str) -> Any:  # the devkit's loader (a dunder: not mangled)
                with open(os.path.join(self.table_root, f"{table_name}.json")) as f:
                    table = json.load(f)
                if table_name == "sample_annotation":
                    table = [r for r in table if r.get("token") not in dropped_annotations]
                return table

        return Filtered(version=version, dataroot=dataroot, verbose=False)


def check_sweeps(sweeps: Any, lo: int, hi: int) -> None:
    """SceneError for a bad calibration or LIDAR_TOP timestamps out of chain order."""
    bad_cs = np.flatnonzero(sweeps.bad_calibration[lo:hi])
    if bad_cs.size:
        i = lo + int(bad_cs[0])
        raise SceneError(f"calibrated_sensor {sweeps.calibration_tokens[i]} (of sample_data "
                          f"{sweeps.tokens[i]}): rotation is not a unit quaternion "
                          f"(norm {sweeps.calibration_norms[i]:.3g})", "calibrated_sensor")
    ts = sweeps.timestamps_us[lo:hi]
    for j in range(hi - lo - 1):  # the chain must follow the time order (nuScenes: prev/next)
        a, b = lo + j, lo + j + 1
        if ts[j + 1] <= ts[j] or sweeps.nexts[a] != sweeps.tokens[b] or sweeps.prevs[b] != sweeps.tokens[a]:
            raise SceneError(
                f"sample_data {sweeps.tokens[a]} (timestamp {int(ts[j])}) and "
                f"{sweeps.tokens[b]} (timestamp {int(ts[j + 1])}): timestamps do not increase "
                f"along the {LIDAR_CHANNEL} prev/next chain", "sample_data")


def usable_poses(sweeps: Any, lo: int, hi: int) -> tuple[NDArray[np.float64], dict[int, str]]:
    """(the scene's poses with NaN rows for unusable sweeps, index -> reason); SceneError
    when no sweep has a usable pose or the ego moves implausibly fast between two sweeps."""
    poses = sweeps.global_SE3_sensor[lo:hi].copy()  # own, writable: NaN rows below
    bad = {int(i): f"ego pose {sweeps.ego_pose_tokens[lo + i]} missing from ego_pose.json"
           for i in np.flatnonzero(sweeps.missing_pose[lo:hi])}
    for i in np.flatnonzero(sweeps.bad_ego_rotation[lo:hi]):
        bad.setdefault(int(i), f"ego pose {sweeps.ego_pose_tokens[lo + i]}: rotation is not a "
                               "unit quaternion")
    for i in np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2))):
        bad.setdefault(int(i), "non-finite ego pose or calibration")
    for i in bad:
        poses[i] = np.nan
    good = np.flatnonzero(~np.isnan(poses[:, 0, 0]))
    if good.size == 0:
        raise SceneError(f"none of the {hi - lo} {LIDAR_CHANNEL} sweeps has a usable ego pose "
                          f"(e.g. {bad[min(bad)]})", "ego_pose")
    if good.size > 1:
        xyz = sweeps.ego_translation_m[lo + good]
        dt_s = np.diff(sweeps.timestamps_us[lo + good]) * 1e-6
        speed = np.linalg.norm(np.diff(xyz, axis=0), axis=1) / dt_s
        fast = np.flatnonzero(speed > MAX_EGO_SPEED_MPS)
        if fast.size:
            a, b = lo + int(good[fast[0]]), lo + int(good[fast[0] + 1])
            raise SceneError(
                f"ego poses {sweeps.ego_pose_tokens[a]} and {sweeps.ego_pose_tokens[b]} (sample_data "
                f"{sweeps.tokens[a]}, {sweeps.tokens[b]}) imply {float(speed[fast[0]]):.0f} m/s, more "
                f"than the {MAX_EGO_SPEED_MPS:.0f} m/s any vehicle reaches: a bad pose or timestamp",
                "ego_pose")
    return poses, bad
