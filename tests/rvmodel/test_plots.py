"""rvmodel.plots: BEV (Fig. 5) and speed-bin (Fig. 4) pictures are produced and not blank."""

from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np

from rvdata.render import sweep_points
from rvmodel.decode import DecodeConfig, decode
from rvmodel.metrics import EvalConfig, MetricAccumulator
from rvmodel.plots import plot_bev, plot_speed_bins
from tests.rvmodel.eval_factories import cells_from_ground_truth, make_ground_truth, make_sample


def _masks(path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    img = mpimg.imread(path)[..., :3]
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    green = (g > 0.55) & (r < 0.25) & (b < 0.25)
    red = (r > 0.7) & (g < 0.2) & (b < 0.2)
    blue = (b > 0.7) & (r < 0.75) & (g < 0.8) & (b - r > 0.2)
    colours = len(np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0))
    return green, red, blue, colours


def test_bev_picture_shows_ground_truth_predictions_and_uncertainty(tmp_path) -> None:
    sample = make_sample(4, seed=1)
    gt = {k: sample[k] for k in ("boxes", "box_valid", "box_class", "box_num_points")}
    boxes, ls, prob = cells_from_ground_truth(gt, noise_m=0.2, log_sigma=-0.5, seed=1)
    boxes[..., :2] += 0.8  # predictions offset from the ground truth so both colours show
    det = decode(boxes, ls, prob, DecodeConfig(scale_aggregation="mean", refine_faces=False))
    assert len(det) == 4
    xyz, _ = sweep_points(sample, -1)
    out = plot_bev(tmp_path / "bev.png", gt_boxes=sample["boxes"], gt_valid=sample["box_valid"],
                   detections=det, points_xy=xyz[:, :2])
    green, red, blue, colours = _masks(out)
    assert green.sum() > 200
    assert red.sum() > 200
    assert blue.sum() > 100
    assert colours > 20
    # Without predictions: green stays, red and blue disappear.
    out2 = plot_bev(tmp_path / "gt_only.png", gt_boxes=sample["boxes"], gt_valid=sample["box_valid"])
    green2, red2, blue2, _ = _masks(out2)
    assert green2.sum() > 200
    assert red2.sum() == 0
    assert blue2.sum() == 0


def _run(offset_per_speed: float) -> dict:
    acc = MetricAccumulator(EvalConfig())
    for s in range(4):
        gt = make_ground_truth(6, seed=s)
        det = gt["boxes"][:, :, [0, 1, 3, 4, 6]].astype(np.float64)
        det[:, 1:, 1] += offset_per_speed * (1 + s)  # error grows with the sample index (ego speed)
        acc.add(det_boxes=det, det_scores=np.full(len(det), 0.9), det_labels=np.ones(len(det), int),
                boxes=gt["boxes"], box_valid=gt["box_valid"], box_class=gt["box_class"],
                box_num_points=gt["box_num_points"], ego_speed_mps=3.0 * s)
    return acc.compute()


def test_speed_bin_plot_draws_bars_for_each_run(tmp_path) -> None:
    runs = {"early": _run(0.4), "late": _run(0.3), "incremental": _run(0.2)}
    out = plot_speed_bins(tmp_path / "fig4.png", runs, baseline="early")
    img = mpimg.imread(out)[..., :3]
    # Default colour cycle: C0 blue (#1f77b4) and C1 orange (#ff7f0e) bars.
    c0 = np.all(np.abs(img - np.array([0x1F, 0x77, 0xB4]) / 255) < 0.03, axis=-1)
    c1 = np.all(np.abs(img - np.array([0xFF, 0x7F, 0x0E]) / 255) < 0.03, axis=-1)
    assert c0.sum() > 500
    assert c1.sum() > 500
