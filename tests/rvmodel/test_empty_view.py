"""A sample whose evaluated view has no valid current cell (a crop that sees nothing) gives
no detections, and its ground truth counts as missed (issue 17: it used to crash in
rvmodel.targets.cell_predictions with "cannot reshape tensor of 0 elements")."""

from __future__ import annotations

import numpy as np
import torch

from rvmodel.config import ModelConfig
from rvmodel.decode import DecodeConfig
from rvmodel.evaluate import measure, predict
from rvmodel.model import RVFuseNet
from rvmodel.targets import cell_predictions
from tests.rvmodel.eval_factories import make_sample

TINY = ModelConfig(encoder_channels=8, encoder_layers=1, backbone_channels=(8, 16), blocks_per_stage=1, groups=4)


def _blind(sample: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The same sample with an empty current sweep (every cell invalid, features 0)."""
    out = {k: np.array(v, copy=True) for k, v in sample.items()}
    out["valid"][-1] = False
    out["features"][-1] = 0.0
    out["point_index"][-1] = -1
    return out


def test_cell_predictions_of_an_empty_view_are_empty() -> None:
    B, C, H, W = 2, 1, 4, 16
    outputs = {"cls_logits": torch.randn(B, C + 1, H, W), "box": torch.randn(B, 2 + 4 * 7, H, W),
               "log_sigma": torch.randn(B, 14, H, W)}
    valid = torch.zeros(B, H, W, dtype=torch.bool)
    valid[1, 2, 3] = True
    empty, one = cell_predictions(outputs, torch.zeros(B, 6, H, W), valid)
    assert empty.boxes.shape == (0, 7, 5)
    assert empty.log_sigma.shape == (0, 7, 2)
    assert empty.class_prob.shape == (0, C + 1)
    assert empty.cell.numel() == 0
    assert one.boxes.shape == (1, 7, 5)
    assert one.log_sigma.shape == (1, 7, 2)


def test_empty_view_gives_no_detections_and_its_ground_truth_is_missed() -> None:
    torch.manual_seed(0)
    model = RVFuseNet(TINY)
    seen = make_sample(3, seed=1, width=128)
    blind = _blind(seen)
    assert len(blind["boxes"]) == 3
    everything = DecodeConfig(score_threshold=0.0)  # the untrained model detects in any valid cell
    (_, _, det_blind), (_, _, det_seen) = predict(model, [blind, seen], [0, 1], decode_config=everything,
                                                  batch_size=2)
    assert len(det_blind) == 0
    assert len(det_seen) >= 1
    m = measure(model, [blind], [0], ego_speed_mps=np.array([5.0]), decode_config=everything)
    assert m["num_samples"] == 1
    (res,) = m["classes"].values()
    assert res["num_gt"] == 3
    assert res["num_det"] == 0
    assert all(v in (0.0, None) for v in res["ap"].values())
