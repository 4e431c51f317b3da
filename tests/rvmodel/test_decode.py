"""rvmodel.decode: mean shift, inverse-variance aggregation, NMS, and decoding of per-cell
predictions synthesised from ground truth back to that ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rvdata.errors import ConfigError
from rvmodel.decode import (
    DecodeConfig,
    Detections,
    aggregate_clusters,
    decode,
    mean_shift,
    refine_faces,
    rotated_nms,
)
from rvmodel.metrics import EvalConfig, MetricAccumulator, bev_iou
from tests.rvmodel.eval_factories import cells_from_ground_truth, make_ground_truth

RAW = DecodeConfig(refine_faces=False)  # synthesised cells have boxes but no points


def test_mean_shift_separates_blobs_and_merges_within_bandwidth() -> None:
    rng = np.random.default_rng(0)
    centers = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 4.0], [-30.0, 20.0]])
    x = np.concatenate([c + rng.normal(0, 0.25, (40, 2)) for c in centers])
    labels, modes = mean_shift(x, bandwidth_m=1.0, iterations=10)
    assert len(modes) == 4
    # Every blob is one cluster, and its mode is near the blob's true centre.
    for k, c in enumerate(centers):
        blob = labels[40 * k : 40 * (k + 1)]
        assert np.all(blob == blob[0])
        assert np.linalg.norm(modes[blob[0]] - c) < 0.2
    # The same points straddling bin borders (shifted by half a bin) give the same clustering.
    labels2, modes2 = mean_shift(x + 0.5, bandwidth_m=1.0, iterations=10)
    assert len(modes2) == 4
    assert len(set(zip(labels.tolist(), labels2.tolist(), strict=True))) == 4


def test_mean_shift_empty_and_single() -> None:
    labels, modes = mean_shift(np.zeros((0, 2)), 1.0)
    assert labels.shape == (0,)
    assert modes.shape == (0, 2)
    labels, modes = mean_shift(np.array([[3.2, -1.0]]), 1.0)
    assert labels.tolist() == [0]
    assert np.allclose(modes, [[3.2, -1.0]])


def test_aggregation_weights_by_inverse_variance() -> None:
    # Two cells of one cluster, static, along-track = yaw = 0 (x axis).
    boxes = np.zeros((2, 7, 5))
    boxes[:, :, 2:4] = (4.0, 2.0)
    boxes[0, :, 0], boxes[1, :, 0] = 0.0, 3.0
    boxes[0, :, 1], boxes[1, :, 1] = 0.0, 3.0
    ls = np.zeros((2, 7, 2))
    ls[0, :, 0] = math.log(1.0)  # along-track scale 1 m, cross-track 1 m
    ls[1, :, 0] = math.log(2.0)  # along-track scale 2 m, cross-track 1 m
    out, scale, _, score, count = aggregate_clusters(
        boxes, ls, np.array([0.8, 0.6]), np.zeros(2, np.int64), 1, DecodeConfig())
    # x (along-track): weights 1 and 1/4 -> (0 * 1 + 3 * 0.25) / 1.25 = 0.6; y: equal weights -> 1.5.
    assert out[0, 0, 0] == pytest.approx(0.6)
    assert out[0, 0, 1] == pytest.approx(1.5)
    # Fused scale: (1 + 1/4)^-1/2 along, (1 + 1)^-1/2 cross.
    assert scale[0, 0, 0] == pytest.approx(1.25 ** -0.5)
    assert scale[0, 0, 1] == pytest.approx(0.5 ** 0.5)
    # Score: mean p = 0.7 over 1 + mean(s_AT s_CT) / (1 m)^2 = 1 + (1 + 2) / 2 (score_scale_m = 1).
    assert score[0] == pytest.approx(0.7 / 2.5)
    assert count[0] == 2
    *_, score_p, _ = aggregate_clusters(
        boxes, ls, np.array([0.8, 0.6]), np.zeros(2, np.int64), 1, DecodeConfig(score_scale_m=0.0))
    assert score_p[0] == pytest.approx(0.7)  # the plain mean probability
    _, scale_mean, *_ = aggregate_clusters(
        boxes, ls, np.array([0.8, 0.6]), np.zeros(2, np.int64), 1, DecodeConfig(scale_aggregation="mean"))
    assert scale_mean[0, 0, 0] == pytest.approx(math.sqrt(2 / 1.25))  # inverse of the mean information


def test_rotated_nms_drops_overlaps_and_keeps_separate_boxes() -> None:
    boxes = np.array([[0, 0, 4, 2, 0], [0.3, 0, 4, 2, 0.05], [10, 0, 4, 2, 0], [0, 0, 4, 2, math.pi / 2]], float)
    keep = rotated_nms(boxes, [0.8, 0.9, 0.7, 0.6], 0.3)
    # box 1 (best) suppresses box 0; the crossed box 3 overlaps box 1 by 4 / 12 = 1/3 > 0.3.
    assert keep.tolist() == [1, 2]
    assert rotated_nms(boxes, [0.8, 0.9, 0.7, 0.6], 0.5).tolist() == [1, 2, 3]


@pytest.mark.parametrize("noise_m", [0.0, 0.05])
def test_decode_synthesised_predictions_returns_ground_truth(noise_m: float) -> None:
    acc = MetricAccumulator(EvalConfig())
    for seed in range(3):
        gt = make_ground_truth(9, seed=seed)
        boxes, ls, prob = cells_from_ground_truth(gt, noise_m=noise_m, seed=seed)
        det = decode(boxes, ls, prob, RAW)
        assert len(det) == 9
        assert np.all(det.label == 1)
        assert np.all(det.num_cells == 25)
        gt_bev = gt["boxes"][:, :, [0, 1, 3, 4, 6]].astype(np.float64)
        iou = bev_iou(det.boxes[:, 0], gt_bev[:, 0])
        assert np.all(iou.max(axis=1) > 0.9)
        acc.add(det_boxes=det.boxes, det_scores=det.score, det_labels=det.label, boxes=gt["boxes"],
                box_valid=gt["box_valid"], box_class=gt["box_class"],
                box_num_points=gt["box_num_points"], ego_speed_mps=5.0)
    c = acc.compute()["classes"]["1"]
    assert c["ap"]["0.7"] == pytest.approx(1.0)
    tol = 1e-6 if noise_m == 0 else 0.05
    for h in ("0", "1", "3"):
        assert c["l2_m"][h] < tol


def test_decode_threshold_min_cells_and_shapes() -> None:
    gt = make_ground_truth(4, seed=1)
    boxes, ls, prob = cells_from_ground_truth(gt, seed=1)
    assert len(decode(boxes, ls, prob, DecodeConfig(score_threshold=1.0, refine_faces=False))) == 0
    assert len(decode(boxes, ls, prob, DecodeConfig(min_cells=26, refine_faces=False))) == 0
    det = decode(boxes, ls, prob[:, 1], RAW)  # (N,) probabilities: single class
    assert len(det) == 4
    assert det.boxes.shape == (4, 7, 5)
    assert det.scale_m.shape == (4, 7, 2)
    assert len(decode(boxes, ls, prob, DecodeConfig(max_detections=2, refine_faces=False))) == 2
    empty = decode(np.zeros((0, 7, 5)), np.zeros((0, 7, 2)), np.zeros((0, 2)), points_xy=np.zeros((0, 2)))
    assert isinstance(empty, Detections)
    assert len(empty) == 0
    with pytest.raises(ValueError, match="decode"):
        decode(boxes[:, :, :4], ls, prob)
    with pytest.raises(ConfigError, match="score_threshold"):
        DecodeConfig(score_threshold=2.0)


def test_refine_faces_puts_the_visible_face_on_the_points() -> None:
    # A 7 m x 2.4 m truck ahead, heading away (yaw pi/2): the laser sees its rear face only.
    # Two laser rows hit each face, so every point has a twin (one return alone never counts).
    rear = np.tile(np.stack([np.linspace(-1.2, 1.2, 13), np.full(13, 16.5)], axis=1), (2, 1))
    got = refine_faces(np.array([0.3, 18.0, 5.0, 2.0, math.pi / 2]), rear, percentile=0.0)
    # Along: the rear face (facing the sensor) moves onto the points, the length it cannot
    # see stays; across: no face there faces the sensor, the box grows to the face's width.
    np.testing.assert_allclose(got, [0.0, 19.0, 5.0, 2.4, math.pi / 2], atol=1e-9)
    # A car beside the sensor's line of sight (yaw 0 at y = 10): its near side is seen whole.
    side = np.tile(np.stack([np.linspace(-2.25, 2.25, 19), np.full(19, 9.1)], axis=1), (2, 1))
    got = refine_faces(np.array([0.5, 10.5, 3.5, 1.8, 0.0]), side, percentile=0.0)
    np.testing.assert_allclose(got, [0.0, 10.0, 4.5, 1.8, 0.0], atol=1e-9)
    # One stray return 1.5 m in front of the near side (a ground cell taken for the car)
    # neither moves the face nor widens the box.
    stray = np.concatenate([side, [[1.0, 7.6]]])
    np.testing.assert_allclose(refine_faces(np.array([0.5, 10.5, 3.5, 1.8, 0.0]), stray, percentile=2.0),
                               [0.0, 10.0, 4.5, 1.8, 0.0], atol=1e-9)
    box = np.array([1.0, 2.0, 4.0, 2.0, 0.3])
    np.testing.assert_array_equal(refine_faces(box, side[:2], percentile=0.0), box)  # < 3 points
    with pytest.raises(ConfigError, match="refine_percentile"):
        DecodeConfig(refine_percentile=50.0)


def test_decode_refines_clusters_and_moves_their_trajectories() -> None:
    face = np.stack([np.linspace(-2.25, 2.25, 12), np.full(12, 9.1)], axis=1)
    side = np.concatenate([face, face, face[:1]])  # 25 cells' points, each seen twice or more
    box = np.zeros((25, 7, 5))
    box[:, :, 0] = 0.5 + np.arange(7) * 1.0  # moving along x, 1 m per step
    box[:, :, 1], box[:, :, 2], box[:, :, 3] = 10.5, 3.5, 1.8
    ls, prob = np.zeros((25, 7, 2)), np.full(25, 0.9)
    plain = decode(box, ls, prob, RAW)
    np.testing.assert_allclose(plain.boxes[0, 0], [0.5, 10.5, 3.5, 1.8, 0.0], atol=1e-9)
    cfg = DecodeConfig(refine_faces=True, refine_percentile=0.0)
    det = decode(box, ls, prob, cfg, points_xy=side)
    np.testing.assert_allclose(det.boxes[0, 0], [0.0, 10.0, 4.5, 1.8, 0.0], atol=1e-9)
    np.testing.assert_allclose(det.boxes[0, :, :2] - plain.boxes[0, :, :2], [[-0.5, -0.5]] * 7, atol=1e-9)
    assert np.all(det.boxes[0, :, 2] == 4.5)
    with pytest.raises(ValueError, match="points_xy"):
        decode(box, ls, prob, cfg)
    assert DecodeConfig().refine_faces  # the default decoding refines


def test_refine_faces_ignores_a_face_its_points_do_not_spread_along() -> None:
    # A far truck (yaw 0, 7.7 m x 2.4 m, the sensor ahead-right of its end): five returns
    # near one corner of the end face; the near side faces the sensor but holds none of them.
    end = np.stack([np.full(5, -44.8), np.linspace(7.16, 7.41, 5)], axis=1)
    box = np.array([-48.57, 6.41, 7.7, 2.39, 0.0])
    got = refine_faces(box, end, percentile=2.0)
    np.testing.assert_allclose(got, box, atol=1e-9)  # inside the box, no face seen: unchanged
    assert refine_faces(box, end, percentile=2.0, min_spread=0.0)[1] > 7.5  # what snapping did
