"""The zero-motion baseline beside every L2 (rvmodel.metrics): analytic cases.

One car 20 m ahead-left moving along +x at 10 m/s: at 1 s it has moved 10 m, at 3 s 30 m,
so holding a perfect t = 0 box still costs exactly 10 m and 30 m; a perfect forecast 0.
"""

from __future__ import annotations

import numpy as np
import pytest

from rvmodel.evaluate import markdown_table, zero_motion_table
from rvmodel.metrics import EvalConfig, MetricAccumulator

T = np.arange(7) * 0.5  # s


def _car(x0: float, y0: float, speed_mps: float) -> np.ndarray:
    """(7, 7) boxes of a 4.5 x 1.9 m car moving along +x."""
    b = np.zeros((7, 7), np.float32)
    b[:, 0], b[:, 1], b[:, 2] = x0 + speed_mps * T, y0, 0.8
    b[:, 3:6] = (4.5, 1.9, 1.6)
    return b


def _run(gt_boxes: np.ndarray, det_bev: np.ndarray, *, valid: np.ndarray | None = None) -> dict:
    M = len(gt_boxes)
    acc = MetricAccumulator(EvalConfig())
    acc.add(det_boxes=det_bev, det_scores=np.linspace(0.9, 0.8, len(det_bev)), det_labels=np.ones(len(det_bev), int),
            boxes=gt_boxes, box_valid=np.ones((M, 7), bool) if valid is None else valid,
            box_class=np.ones(M, np.uint8), box_num_points=np.full(M, 20, np.int32), ego_speed_mps=3.0)
    return acc.compute()


def _bev(boxes: np.ndarray) -> np.ndarray:
    return boxes[..., [0, 1, 3, 4, 6]].astype(np.float64)


def test_perfect_forecast_of_a_car_at_10_mps() -> None:
    gt = _car(-20.0, 5.0, 10.0)[None]
    c = _run(gt, _bev(gt))["classes"]["1"]
    assert c["l2_m"] == pytest.approx({"0": 0.0, "1": 0.0, "3": 0.0}, abs=1e-6)
    assert c["l2_zero_motion_m"] == pytest.approx({"0": 0.0, "1": 10.0, "3": 30.0}, abs=1e-5)
    assert c["gt_motion_m"] == pytest.approx({"0": 0.0, "1": 10.0, "3": 30.0}, abs=1e-5)
    assert c["l2_vs_zero_motion"]["3"] == pytest.approx(0.0, abs=1e-6)
    assert c["l2_vs_zero_motion"]["0"] is None  # 0 / 0
    fast = c["actor_speed_bins"][-1]  # [10, inf)
    assert (fast["lo"], fast["hi"]) == (10.0, None)
    assert fast["l2_zero_motion_m"]["3"] == pytest.approx(30.0, abs=1e-5)
    assert fast["l2_count"]["3"] == 1
    ego = c["ego_speed_bins"][1]  # [1, 5): the sample's 3 m/s
    assert ego["l2_zero_motion_m"]["1"] == pytest.approx(10.0, abs=1e-5)


def test_a_model_that_predicts_no_motion_equals_the_baseline() -> None:
    gt = _car(-20.0, 5.0, 10.0)[None]
    det = _bev(gt)
    det[:, 1:] = det[:, :1]  # t = 0 box at every step
    c = _run(gt, det)["classes"]["1"]
    assert c["l2_m"]["3"] == pytest.approx(30.0, abs=1e-5)
    assert c["l2_vs_zero_motion"] == pytest.approx({"0": None, "1": 1.0, "3": 1.0}, abs=1e-9)


def test_baseline_holds_the_detection_t0_centre_not_the_ground_truths() -> None:
    """A detection 0.4 m to the side (still IoU >= 0.5) with a perfect trajectory shape:
    the model's error is 0.4 m at every step; holding its t = 0 centre still costs
    hypot(30, 0.4) at 3 s; the ground truth moved 30 m (a perfect detector's baseline)."""
    gt = _car(-20.0, 5.0, 10.0)[None]
    det = _bev(gt)
    det[..., 1] += 0.4
    c = _run(gt, det)["classes"]["1"]
    assert c["l2_m"] == pytest.approx({"0": 0.4, "1": 0.4, "3": 0.4}, abs=1e-5)
    assert c["l2_zero_motion_m"]["0"] == pytest.approx(0.4, abs=1e-5)
    assert c["l2_zero_motion_m"]["3"] == pytest.approx(np.hypot(30.0, 0.4), abs=1e-5)
    assert c["gt_motion_m"]["3"] == pytest.approx(30.0, abs=1e-5)
    assert c["l2_vs_zero_motion"]["0"] == pytest.approx(1.0)  # same box at t = 0
    assert c["l2_vs_zero_motion"]["3"] == pytest.approx(0.4 / np.hypot(30.0, 0.4), rel=1e-6)


def test_only_true_positives_and_valid_steps_count_with_speed_bins() -> None:
    """Two cars (10 m/s, parked) found, one car missed; the parked car's future at 3 s is
    unknown. Averages are over the same true positives and steps as the model's L2."""
    gt = np.stack([_car(-20.0, 5.0, 10.0), _car(10.0, -8.0, 0.0), _car(0.0, 20.0, 6.0)])
    valid = np.ones((3, 7), bool)
    valid[1, 6] = False
    det = _bev(gt[:2])
    det[:, 1:, 0] += 1.0  # 1 m off along x at every future step
    c = _run(gt, det, valid=valid)["classes"]["1"]
    assert c["l2_count"] == {"0": 2, "1": 2, "3": 1}
    assert c["l2_zero_motion_m"]["1"] == pytest.approx((10.0 + 0.0) / 2, abs=1e-5)
    assert c["l2_zero_motion_m"]["3"] == pytest.approx(30.0, abs=1e-5)  # the parked car is invalid at 3 s
    assert c["l2_vs_zero_motion"]["1"] == pytest.approx(1.0 / 5.0, rel=1e-6)
    parked = c["actor_speed_bins"][0]  # [0, 1)
    assert parked["l2_count"]["1"] == 1
    assert parked["l2_zero_motion_m"]["1"] == pytest.approx(0.0, abs=1e-6)
    assert parked["l2_vs_zero_motion"]["1"] is None  # the baseline is 0: no ratio


def test_tables_put_the_baseline_beside_the_model() -> None:
    gt = _car(-20.0, 5.0, 10.0)[None]
    m = _run(gt, _bev(gt))
    assert m["mean"]["l2_zero_motion_m"]["3"] == pytest.approx(30.0, abs=1e-5)
    row = markdown_table({"perfect": m}).splitlines()[2]
    assert row == "| perfect | 100.0 | 0 | 0 | 0 | 1000 | 3000 | 0.00 | 0.00 | 1 | 1 |"
    bins = zero_motion_table(m)
    assert "| 10+ | 1 | 0 | 1000 | 0.00 | 1 | 0 | 3000 | 0.00 |" in bins
    assert "| 1-5 | 1 | 0 | 1000 | 0.00 | 1 | 0 | 3000 | 0.00 |" in bins  # ego speed 3 m/s
