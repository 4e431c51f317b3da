"""Frame assembly and raw sweep reading.

Part 1: hand-made ScenePlans (exact timing cases). Part 2: the synthetic nuScenes dataset
read through the real nuscenes-devkit (labels against ``get_boxes``, real .pcd.bin files).
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from rvdata.config import BuildConfig
from rvdata.errors import InputError
from rvdata.frames import FrameStats, assemble_frames, frame_schedule, too_short
from rvdata.geometry import SE3, quat_from_yaw
from rvdata.plan import ScenePlan, Track
from rvdata.sweeps import count_nonfinite, read_pcd_bin

MS = 1000
T0 = 1_533_000_000_000_000


def make_plan(
    seconds: float = 3.0,
    *,
    drop: tuple[int, ...] = (),
    jitter_us: int = 3000,
    keyframes: bool = True,
    speed_mps: float = 10.0,
    tracks: tuple[Track, ...] = (),
    bad: dict[int, str] | None = None,
) -> ScenePlan:
    """20 Hz sweeps with jitter, keyframes every 10th, ego driving along x at speed_mps."""
    rng = np.random.default_rng(0)
    n = int(seconds * 20) + 1
    ts = T0 + np.arange(n) * 50 * MS + rng.integers(-jitter_us, jitter_us + 1, n)
    ts[::10] = T0 + np.arange(0, n, 10) * 50 * MS  # keyframes on the grid
    keep = np.setdiff1d(np.arange(n), drop)
    poses = np.stack([
        SE3.from_quaternion(quat_from_yaw(0.1), [speed_mps * (t - T0) * 1e-6, 0.0, 1.8]).to_matrix()
        for t in ts
    ])
    kf = np.arange(n) % 10 == 0 if keyframes else np.zeros(n, bool)
    return ScenePlan(
        scene="scene-test", log="log-test", split="mini_train", source="nuscenes",
        sweep_paths=tuple(f"/nonexistent/sweep_{i}.pcd.bin" for i in keep),
        sweep_tokens=tuple(f"tok{i}" for i in keep),
        timestamps_us=ts[keep], global_SE3_sensor=poses[keep], is_keyframe=kf[keep],
        tracks=tracks, bad_sweeps=dict(bad or {}),
    )


class CountingReader:
    """A real in-memory sweep source that records how often each sweep is read."""

    def __init__(self, points: int = 100, nonfinite: dict[int, int] | None = None) -> None:
        self.calls: Counter[int] = Counter()
        self.points = points
        self.nonfinite = nonfinite or {}

    def __call__(self, plan: ScenePlan, i: int) -> np.ndarray:
        self.calls[i] += 1
        pts = np.full((self.points, 5), float(i), np.float32)
        pts[: self.nonfinite.get(i, 0), 0] = np.nan
        return pts


def test_frames_are_10hz_with_five_sweeps_0p1s_apart_and_keyframes_always_frames():
    plan = make_plan(3.0)
    stats = FrameStats()
    frames = list(assemble_frames(plan, BuildConfig(), read_sweep=CountingReader(), stats=stats))
    t = np.array([f.timestamp_us for f in frames])
    assert np.all(np.abs(np.diff(t) - 100 * MS) <= 2 * 3 * MS + 1)  # 10 Hz, jitter only
    for f in frames:
        assert len(f.sweep_indices) == 5
        assert f.sweep_indices[-1] == plan.timestamps_us.tolist().index(f.timestamp_us)
        assert np.all(np.abs(np.diff(f.sweep_timestamps_us) - 100 * MS) <= 25 * MS + 3 * MS)
        assert np.all(np.abs(f.sweep_timestamps_us - (f.timestamp_us - 100 * MS * np.arange(4, -1, -1))) <= 25 * MS)
    # Frames need 0.4 s of history: the grid starts at t=0, so t = 0 .. 0.3 s are skipped.
    kf_times = plan.timestamps_us[plan.is_keyframe]
    framed_kf = {f.timestamp_us for f in frames if f.is_keyframe}
    assert framed_kf == set(kf_times[kf_times >= T0 + 400 * MS].tolist())
    assert stats.skipped_no_history == 4
    assert stats.frames == len(frames) == 30 - 4 + 1  # grid 0..2.9 s plus the last keyframe
    assert stats.keyframes == len(framed_kf)


def test_each_sweep_is_read_once_and_shared_between_frames():
    plan = make_plan(5.0)
    reader = CountingReader()
    stats = FrameStats()
    frames = list(assemble_frames(plan, BuildConfig(), read_sweep=reader, stats=stats))
    assert max(reader.calls.values()) == 1
    used = {i for f in frames for i in f.sweep_indices}
    assert set(reader.calls) == used
    assert stats.sweeps_read == len(used)
    a, b = frames[10], frames[11]
    assert a.points_sensor[-1] is b.points_sensor[-2]  # the same array, not a re-read
    assert not a.points_sensor[0].flags.writeable


def test_poses_speed_and_identifiers():
    plan = make_plan(2.0, speed_mps=12.5)
    f = next(iter(assemble_frames(plan, BuildConfig(), read_sweep=CountingReader())))
    c = f.sweep_indices[-1]
    g = plan.global_SE3_sensor
    for k, i in enumerate(f.sweep_indices):
        np.testing.assert_allclose(f.current_SE3_sensor[k], np.linalg.inv(g[c]) @ g[i], atol=1e-9)
    np.testing.assert_array_equal(f.current_SE3_sensor[-1], np.eye(4))
    assert f.ego_speed_mps == pytest.approx(12.5, rel=1e-6)
    assert f.source_frame_id == plan.sweep_tokens[c]
    assert (f.scene, f.log, f.split, f.source, f.variant) == (
        "scene-test", "log-test", "mini_train", "nuscenes", 0)
    np.testing.assert_array_equal(f.augmentation, np.zeros(4))


def test_dropped_sweeps_skip_only_the_frames_that_need_them():
    full = frame_schedule(make_plan(3.0), BuildConfig())
    dropped = frame_schedule(make_plan(3.0, drop=(22,)), BuildConfig())  # t = 1.1 s
    # Grid point 1.1 s has no sweep; frames at 1.2 .. 1.5 s lose a history sweep.
    assert dropped.grid_points_without_sweep == 1
    assert dropped.skipped_no_history == full.skipped_no_history + 4
    assert len(dropped.sweep_indices) == len(full.sweep_indices) - 5


def test_bad_sweeps_from_the_planner_are_never_used_and_counted():
    plan = make_plan(3.0, bad={30: "ego pose missing"})  # t = 1.5 s, a keyframe
    stats = FrameStats()
    frames = list(assemble_frames(plan, BuildConfig(), read_sweep=CountingReader(), stats=stats))
    assert all(30 not in f.sweep_indices for f in frames)
    assert stats.skipped_bad_sweep == 4  # frames 1.6 .. 1.9 s
    assert stats.grid_points_without_sweep == 1  # the keyframe itself
    assert stats.bad_sweep_reasons == {30: "ego pose missing"}


def test_plan_without_keyframes_is_anchored_at_its_first_sweep():
    plan = make_plan(2.0, keyframes=False)
    sched = frame_schedule(plan, BuildConfig())
    first = plan.timestamps_us[sched.sweep_indices[:, -1]]
    assert first[0] == plan.timestamps_us[8]  # 0.4 s after the first sweep
    assert sched.sweep_indices[-1, -1] == plan.num_sweeps - 1  # runs to the last sweep


def test_nonfinite_points_are_kept_and_counted_and_mostly_nonfinite_is_an_error():
    plan = make_plan(1.0)
    stats = FrameStats()
    reader = CountingReader(points=100, nonfinite={16: 7})
    frames = list(assemble_frames(plan, BuildConfig(), read_sweep=reader, stats=stats))
    assert stats.nonfinite_points_dropped == 7
    f = next(f for f in frames if 16 in f.sweep_indices)
    assert f.points_sensor[f.sweep_indices.index(16)].shape == (100, 5)  # raw rows kept
    reader = CountingReader(points=100, nonfinite={16: 60})
    with pytest.raises(InputError, match=r"scene scene-test: .*sweep_16.*60 of 100 .*non-finite"):
        list(assemble_frames(plan, BuildConfig(), read_sweep=reader))


def test_count_nonfinite_threshold_and_empty():
    pts = np.zeros((10, 5), np.float32)
    pts[:5, 2] = np.inf
    assert count_nonfinite(pts, max_fraction=0.5, path="p", scene="s") == 5
    pts[5, 1] = np.nan
    with pytest.raises(InputError, match="6 of 10"):
        count_nonfinite(pts, max_fraction=0.5, path="p", scene="s")
    with pytest.raises(InputError, match="no points"):
        count_nonfinite(np.zeros((0, 5), np.float32), max_fraction=0.5, path="p", scene="s")


# --- raw .pcd.bin files ------------------------------------------------------------------


def test_read_pcd_bin_round_trip(tmp_path):
    pts = np.arange(35, dtype=np.float32).reshape(7, 5)
    p = tmp_path / "a.pcd.bin"
    pts.tofile(p)
    got = read_pcd_bin(str(p), scene="scene-x")
    assert got.dtype == np.float32
    assert got.shape == (7, 5)
    np.testing.assert_array_equal(got, pts)


def test_read_pcd_bin_from_an_fsspec_url():
    import fsspec

    pts = np.arange(20, dtype=np.float32).reshape(4, 5)
    with fsspec.open("memory://ingest-test/a.pcd.bin", "wb") as f:
        f.write(pts.tobytes())
    np.testing.assert_array_equal(read_pcd_bin("memory://ingest-test/a.pcd.bin", scene="s"), pts)
    with fsspec.open("memory://ingest-test/odd.pcd.bin", "wb") as f:
        f.write(b"\0" * 30)
    with pytest.raises(InputError, match=r"scene s: memory://ingest-test/odd.pcd.bin: .*30 bytes"):
        read_pcd_bin("memory://ingest-test/odd.pcd.bin", scene="s")
    with pytest.raises(InputError, match="sweep file not found"):
        read_pcd_bin("memory://ingest-test/missing.pcd.bin", scene="s")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "sweep file not found"),
        (b"", "empty"),
        (b"\0" * 21, "file has 21 bytes (not a multiple of 20)"),
        (b"\0" * 39, "file has 39 bytes"),
    ],
)
def test_bad_pcd_bin_files_name_file_and_scene(tmp_path, content, message):
    p = tmp_path / "bad.pcd.bin"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(InputError, match=re.escape(message)) as e:
        read_pcd_bin(str(p), scene="scene-0061")
    assert str(p) in str(e.value)
    assert "scene-0061" in str(e.value)
    assert e.value.path == str(p)
    assert e.value.scene == "scene-0061"


# --- the synthetic nuScenes dataset through the real devkit ------------------------------


@pytest.fixture(scope="module")
def nusc(tiny_nuscenes_devkit):
    return tiny_nuscenes_devkit  # shared, read-only use


@pytest.fixture(scope="module")
def scene_frames(tiny_nuscenes):
    from rvdata.sources.nuscenes import plan_nuscenes

    out = []
    for plan in plan_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version):
        stats = FrameStats()
        out.append((plan, list(assemble_frames(plan, BuildConfig(), stats=stats)), stats))
    return out


def devkit_boxes_in_sensor(nusc, sd_token: str) -> dict[str, object]:
    """get_boxes(sd) moved into that sweep's sensor frame (as get_sample_data does), by instance."""
    from pyquaternion import Quaternion

    sd = nusc.get("sample_data", sd_token)
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    out = {}
    for box in nusc.get_boxes(sd_token):
        box.translate(-np.array(ep["translation"]))
        box.rotate(Quaternion(ep["rotation"]).inverse)
        box.translate(-np.array(cs["translation"]))
        box.rotate(Quaternion(cs["rotation"]).inverse)
        out[nusc.get("sample_annotation", box.token)["instance_token"]] = box
    return out


def annotated_instances(nusc, sample_token: str) -> set[str]:
    return {nusc.get("sample_annotation", a)["instance_token"] for a in nusc.get("sample", sample_token)["anns"]}


def in_roi_and_class(box, config: BuildConfig) -> bool:
    return (config.class_map.class_of(box.name) > 0
            and abs(box.center[0]) <= config.roi_half_size_m
            and abs(box.center[1]) <= config.roi_half_size_m)


def test_t0_boxes_equal_devkit_get_boxes_at_keyframes_and_between(nusc, scene_frames):
    config = BuildConfig()
    compared = {"key": 0, "between": 0}
    for _plan, frames, _ in scene_frames:
        for f in frames:
            sd = nusc.get("sample_data", f.source_frame_id)
            sample = nusc.get("sample", sd["sample_token"])
            if sd["is_key_frame"]:
                eligible = annotated_instances(nusc, sample["token"])
            elif sample["prev"]:
                eligible = annotated_instances(nusc, sample["token"]) & annotated_instances(nusc, sample["prev"])
            else:
                continue
            dev = {i: b for i, b in devkit_boxes_in_sensor(nusc, f.source_frame_id).items()
                   if i in eligible and in_roi_and_class(b, config)}
            ours = {i: (b, c) for i, b, c in zip(f.labels.box_id, f.labels.boxes[:, 0], f.labels.box_class, strict=True)}
            if sd["is_key_frame"]:
                assert set(ours) == set(dev), f.source_frame_id
            else:
                assert set(dev) <= set(ours), f.source_frame_id
            for inst, box in dev.items():
                b, cls = ours[inst]
                np.testing.assert_allclose(b[:3], box.center, atol=0.01)
                w, length, h = box.wlh
                np.testing.assert_allclose(b[3:6], [length, w, h], rtol=1e-6)
                dyaw = (b[6] - box.orientation.yaw_pitch_roll[0] + np.pi) % (2 * np.pi) - np.pi
                assert abs(dyaw) < 0.01
                assert cls == 1
                compared["key" if sd["is_key_frame"] else "between"] += 1
    assert compared["key"] > 10
    assert compared["between"] > 10


def test_future_boxes_at_keyframes_equal_later_annotations(nusc, scene_frames):
    from pyquaternion import Quaternion

    n = 0
    for _plan, frames, _ in scene_frames:
        for f in (f for f in frames if f.is_keyframe):
            current_SE3_global = np.linalg.inv(_plan.global_SE3_sensor[f.sweep_indices[-1]])
            sample = nusc.get("sample", nusc.get("sample_data", f.source_frame_id)["sample_token"])
            later, s = {}, sample
            while s["next"]:
                s = nusc.get("sample", s["next"])
                later[s["timestamp"]] = {nusc.get("sample_annotation", a)["instance_token"]:
                                         nusc.get("sample_annotation", a) for a in s["anns"]}
            for m, inst in enumerate(f.labels.box_id):
                for j in range(1, 7):
                    anns = later.get(f.timestamp_us + 500_000 * j)
                    if anns is None:
                        continue
                    if inst not in anns:
                        assert not f.labels.box_valid[m, j]  # the instance has left
                        continue
                    a = anns[inst]
                    assert f.labels.box_valid[m, j]
                    want = current_SE3_global @ np.append(a["translation"], 1.0)
                    np.testing.assert_allclose(f.labels.boxes[m, j, :3], want[:3], atol=1e-3)
                    rot = current_SE3_global[:3, :3] @ Quaternion(a["rotation"]).rotation_matrix
                    dyaw = (f.labels.boxes[m, j, 6] - np.arctan2(rot[1, 0], rot[0, 0]) + np.pi) % (2 * np.pi) - np.pi
                    assert abs(dyaw) < 1e-4
                    n += 1
    assert n > 20


def test_instances_entering_and_leaving(nusc, scene_frames):
    entering = leaving = 0
    for plan, frames, _ in scene_frames:
        spans = {t.track_id: (int(t.times_us[0]), int(t.times_us[-1])) for t in plan.tracks}
        for f in frames:
            for m, inst in enumerate(f.labels.box_id):
                first, last = spans[inst]
                assert first <= f.timestamp_us <= last  # no extrapolation at t0
                times = f.timestamp_us + 500_000 * np.arange(7)
                np.testing.assert_array_equal(f.labels.box_valid[m], (times >= first) & (times <= last))
                leaving += int(not f.labels.box_valid[m, -1])
            # devkit get_boxes keeps an instance first annotated at the next keyframe; we do not.
            sd = nusc.get("sample_data", f.source_frame_id)
            if not sd["is_key_frame"]:
                for inst in devkit_boxes_in_sensor(nusc, f.source_frame_id):
                    if spans[inst][0] > f.timestamp_us:
                        assert inst not in set(f.labels.box_id)
                        entering += 1
    assert entering > 0
    assert leaving > 0


def test_synthetic_frames_are_10hz_and_points_match_the_devkit_reader(scene_frames):
    from nuscenes.utils.data_classes import LidarPointCloud

    for plan, frames, stats in scene_frames:
        assert stats.frames == len(frames) > 0
        assert stats.sweeps_read == len({i for f in frames for i in f.sweep_indices})
        for f in frames:
            gaps = np.diff(f.sweep_timestamps_us)
            assert np.all(np.abs(gaps - 100_000) <= 2 * 25_000)
            assert np.all(np.abs(f.sweep_timestamps_us - (f.timestamp_us - 100_000 * np.arange(4, -1, -1))) <= 25_000)
        f = frames[len(frames) // 2]
        dev = LidarPointCloud.from_file(plan.sweep_paths[f.sweep_indices[-1]]).points.T  # (N, 4)
        np.testing.assert_array_equal(f.points_sensor[-1][:, :4], dev)
        # Keyframes are frames whenever their 0.4 s of history exists.
        currents = {f.sweep_indices[-1] for f in frames}
        ts = plan.timestamps_us
        for c in np.flatnonzero(plan.is_keyframe):
            targets = ts[c] - 100_000 * np.arange(1, 5)
            has_history = all(np.min(np.abs(ts - t)) <= 25_000 for t in targets)
            assert (c in currents) == has_history, (plan.scene, c)


def test_bad_sweep_file_in_a_scene_is_an_input_error_naming_file_and_scene(scene_frames, tmp_path):
    import dataclasses

    plan, frames, _ = scene_frames[0]
    i = frames[0].sweep_indices[2]
    bad = tmp_path / "truncated.pcd.bin"
    bad.write_bytes(Path(plan.sweep_paths[i]).read_bytes()[:-7])
    paths = list(plan.sweep_paths)
    paths[i] = str(bad)
    broken = dataclasses.replace(plan, sweep_paths=tuple(paths))
    with pytest.raises(InputError, match=rf"scene {plan.scene}: .*truncated.pcd.bin: .*not a multiple of 20"):
        list(assemble_frames(broken, BuildConfig()))
    paths[i] = str(tmp_path / "missing.pcd.bin")
    with pytest.raises(InputError, match=rf"scene {plan.scene}: .*missing.pcd.bin: sweep file not found"):
        list(assemble_frames(dataclasses.replace(plan, sweep_paths=tuple(paths)), BuildConfig()))


def test_synthetic_dropped_sweeps_match_a_brute_force_schedule(tiny_nuscenes, scene_frames):
    assert tiny_nuscenes.num_dropped_sweeps > 0  # the synthetic logs do drop sweeps
    gaps = 0
    for plan, frames, stats in scene_frames:
        ts = plan.timestamps_us.astype(np.int64)
        gaps += int(np.count_nonzero(np.diff(ts) > 75_000))
        kf = ts[plan.is_keyframe]
        expected, without_sweep = [], 0
        for a, b in zip(kf, [*kf[1:], kf[-1] + 1], strict=True):
            for g in range(int(a), int(b) - 50_000 if b != kf[-1] + 1 else int(a) + 1, 100_000):
                c = int(np.argmin(np.abs(ts - g)))
                if abs(ts[c] - g) > 25_000:
                    without_sweep += 1
                    continue
                if all(np.min(np.abs(ts - (ts[c] - 100_000 * k))) <= 25_000 for k in range(1, 5)):
                    expected.append(c)
        assert [f.sweep_indices[-1] for f in frames] == expected
        assert stats.grid_points_without_sweep == without_sweep
    assert gaps > 0


def test_a_last_sweep_just_before_its_grid_time_makes_its_frame():
    """Five 10 Hz sweeps, the last 330 us early: K = 5 still gives one frame (the grid of an
    unanchored plan runs to the last sweep plus the tolerance)."""
    plan = make_plan(0.4, jitter_us=0, keyframes=False)
    plan = plan_with_times(plan, plan.timestamps_us[::2], last_shift_us=-330)
    sched = frame_schedule(plan, BuildConfig(num_sweeps=5))
    assert sched.sweep_indices.tolist() == [[0, 1, 2, 3, 4]]
    assert sched.grid_points_without_sweep == 0


def test_a_log_too_short_for_k_says_so():
    plan = make_plan(0.4, jitter_us=0, keyframes=False)
    plan = plan_with_times(plan, plan.timestamps_us[:6:2])  # 3 sweeps, 0.2 s
    assert not list(assemble_frames(plan, BuildConfig(num_sweeps=5), read_sweep=CountingReader()))
    why = too_short(plan, BuildConfig(num_sweeps=5))
    assert why is not None
    assert re.search(r"needs 5 sweeps over 0\.4 s, has 3 usable sweeps", why)
    assert too_short(plan, BuildConfig(num_sweeps=3)) is None
    assert len(list(assemble_frames(plan, BuildConfig(num_sweeps=3),
                                    read_sweep=CountingReader()))) == 1


def plan_with_times(plan: ScenePlan, times_us: np.ndarray, last_shift_us: int = 0) -> ScenePlan:
    """The first len(times_us) sweeps of ``plan`` at these times (the last one shifted)."""
    import dataclasses

    n = len(times_us)
    ts = np.asarray(times_us, np.int64).copy()
    ts[-1] += last_shift_us
    return dataclasses.replace(
        plan, sweep_paths=plan.sweep_paths[:n], sweep_tokens=plan.sweep_tokens[:n],
        timestamps_us=ts, global_SE3_sensor=plan.global_SE3_sensor[:n],
        is_keyframe=np.zeros(n, bool))
