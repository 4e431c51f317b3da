"""rvmodel.export_mcap: a real MCAP file read back with the mcap reader and decoded."""

from __future__ import annotations

import numpy as np
import pytest

from rvmodel.decode import DecodeConfig, decode
from rvmodel.export_mcap import (
    GT_TOPIC,
    POINTS_TOPIC,
    PRED_TOPIC,
    read_mcap_messages,
    write_mcap,
)
from tests.rvmodel.eval_factories import cells_from_ground_truth, make_sample


def _items(num: int, with_det: bool, same_time: bool = False):
    for s in range(num):
        sample = make_sample(3, seed=s, width=128)
        det = None
        if with_det:
            gt = {k: sample[k] for k in ("boxes", "box_valid", "box_class", "box_num_points")}
            det = decode(*cells_from_ground_truth(gt, seed=s), DecodeConfig(refine_faces=False))
        t_us = 1_000_000 if same_time else 1_000_000 + 100_000 * s
        yield sample, t_us, det


def test_mcap_round_trip_points_ground_truth_and_predictions(tmp_path) -> None:
    samples = [s for s, _, _ in _items(3, False)]
    out = tmp_path / "run.mcap"
    summary = write_mcap(out, _items(3, True), with_predictions=True, metadata={"cache": "synthetic"})
    assert summary.num_samples == 3
    assert not list(tmp_path.glob(".*tmp*"))
    msgs = read_mcap_messages(out)
    by_topic: dict[str, list] = {}
    for topic, t, m in msgs:
        by_topic.setdefault(topic, []).append((t, m))
    assert sorted(by_topic) == sorted([POINTS_TOPIC, GT_TOPIC, PRED_TOPIC])
    assert all(len(v) == 3 for v in by_topic.values())
    assert [t for t, _ in by_topic[POINTS_TOPIC]] == [1_000_000_000, 1_100_000_000, 1_200_000_000]
    for (t, cloud), sample in zip(by_topic[POINTS_TOPIC], samples, strict=True):
        assert cloud.frame_id == "current"
        assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity", "sweep"]
        pts = np.frombuffer(cloud.data, dtype=np.float32).reshape(-1, 5)
        assert len(pts) == sample["valid"].sum()  # every cell of every sweep
        cur = pts[pts[:, 4] == 4]
        # The current sweep's frame is ``current``: its ranges are those of the range image.
        np.testing.assert_allclose(np.sort(np.linalg.norm(cur[:, :3], axis=1)),
                                   np.sort(sample["features"][4, 0][sample["valid"][4]]), rtol=1e-5)
        assert cloud.timestamp.seconds * 10**9 + cloud.timestamp.nanos == t
    for (_, upd), sample in zip(by_topic[GT_TOPIC], samples, strict=True):
        assert len(upd.deletions) == 1
        assert [e.id for e in upd.entities] == list(sample["box_id"][sample["box_valid"][:, 0]])
        cube = upd.entities[0].cubes[0]
        assert cube.size.x == pytest.approx(float(sample["boxes"][0, 0, 3]), rel=1e-6)
        assert cube.color.g > 0.5
        assert cube.color.r == 0
        assert len(upd.entities[0].lines[0].points) == int(sample["box_valid"][0].sum())
    for (_, upd), sample in zip(by_topic[PRED_TOPIC], samples, strict=True):
        assert len(upd.entities) == 3
        e = upd.entities[0]
        # BEV predictions stand on the lowest point under them: the cars' ground-truth height.
        gt_z = np.sort(sample["boxes"][:, 0, 2])
        pred_z = np.sort([x.cubes[0].pose.position.z for x in upd.entities])
        np.testing.assert_allclose(pred_z, gt_z, atol=0.25)
        assert e.cubes[0].color.r > 0.5
        assert len(e.lines[0].points) == 7
        assert len(e.spheres) == 6
        assert all(s.size.x > 0 for s in e.spheres)


def test_mcap_without_predictions_and_overlapping_scenes(tmp_path) -> None:
    out = tmp_path / "gt.mcap"
    write_mcap(out, _items(2, False, same_time=True), with_predictions=False)
    msgs = read_mcap_messages(out)
    assert {t for t, _, _ in msgs} == {POINTS_TOPIC, GT_TOPIC}
    times = sorted({lt for _, lt, _ in msgs})
    assert times == [1_000_000_000, 2_000_000_000]  # the second "scene" moved 1 s later
    # ... but the message timestamps keep the true time.
    assert all(m.timestamp.seconds == 1 for t, _, m in msgs if t == POINTS_TOPIC)
