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
    rotated_nms,
)
from rvmodel.metrics import EvalConfig, MetricAccumulator, bev_iou
from tests.rvmodel.eval_factories import cells_from_ground_truth, make_ground_truth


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
        det = decode(boxes, ls, prob, DecodeConfig())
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
    assert len(decode(boxes, ls, prob, DecodeConfig(score_threshold=1.0))) == 0
    assert len(decode(boxes, ls, prob, DecodeConfig(min_cells=26))) == 0
    det = decode(boxes, ls, prob[:, 1])  # (N,) probabilities: single class
    assert len(det) == 4
    assert det.boxes.shape == (4, 7, 5)
    assert det.scale_m.shape == (4, 7, 2)
    assert len(decode(boxes, ls, prob, DecodeConfig(max_detections=2))) == 2
    empty = decode(np.zeros((0, 7, 5)), np.zeros((0, 7, 2)), np.zeros((0, 2)))
    assert isinstance(empty, Detections)
    assert len(empty) == 0
    with pytest.raises(ValueError, match="decode"):
        decode(boxes[:, :, :4], ls, prob)
    with pytest.raises(ConfigError, match="score_threshold"):
        DecodeConfig(score_threshold=2.0)
