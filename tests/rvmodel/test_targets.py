"""Per-cell box encoding, its inverse, along-track directions and batch targets."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rvmodel.data import collate
from rvmodel.targets import (
    along_track_angle,
    box_corners,
    build_targets,
    cell_predictions,
    decode_cell_boxes,
    encode_cell_boxes,
    encoding_channels,
    rotate,
    wrap_angle,
)
from tests.rvmodel.samples import make_sample


def _random_boxes(n: int, steps: int = 7, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    cell_xy = torch.rand(n, 2, generator=g, dtype=torch.float64) * 80 - 40
    cell_az = torch.atan2(cell_xy[:, 1], cell_xy[:, 0])
    centre = cell_xy[:, None] + torch.randn(n, steps, 2, generator=g, dtype=torch.float64) * 3
    lw = (torch.rand(n, 1, 2, generator=g, dtype=torch.float64) * 4 + 1).expand(n, steps, 2)
    yaw = torch.rand(n, steps, 1, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
    return torch.cat((centre, lw, yaw), -1), cell_xy, cell_az


def _same_yaw_mod_pi(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a - b + math.pi / 2, math.pi) - math.pi / 2


def test_decode_inverts_encode() -> None:
    boxes, xy, az = _random_boxes(500)
    enc = encode_cell_boxes(boxes, xy, az)
    assert enc.shape == (500, encoding_channels(6))
    dec = decode_cell_boxes(enc, xy, az)
    assert dec.shape == (500, 7, 5)
    torch.testing.assert_close(dec[..., :4], boxes[..., :4])
    assert _same_yaw_mod_pi(dec[..., 4], boxes[..., 4]).abs().max() < 1e-9
    assert ((dec[..., 4] >= -math.pi) & (dec[..., 4] < math.pi)).all()


def test_encoding_is_relative_to_the_cell_bearing() -> None:
    # Rotating cell and boxes together about the sensor leaves the encoding unchanged.
    boxes, xy, az = _random_boxes(50, seed=1)
    phi = torch.tensor(1.234, dtype=torch.float64)
    rot_boxes = boxes.clone()
    rot_boxes[..., :2] = rotate(boxes[..., :2], phi)
    rot_boxes[..., 4] = wrap_angle(boxes[..., 4] + phi)
    rot_xy = rotate(xy, phi)
    torch.testing.assert_close(encode_cell_boxes(rot_boxes, rot_xy, wrap_angle(az + phi)),
                               encode_cell_boxes(boxes, xy, az))


def test_zero_offset_decodes_to_the_cell_point_along_the_ray() -> None:
    xy = torch.tensor([[10.0, 0.0], [0.0, -5.0]])
    az = torch.atan2(xy[:, 1], xy[:, 0])
    enc = torch.zeros(2, encoding_channels(6))
    enc[:, 0], enc[:, 1] = math.log(4.0), math.log(2.0)
    enc[:, 4::4] = 1.0  # cos 2(yaw - theta) = 1
    dec = decode_cell_boxes(enc, xy, az)
    torch.testing.assert_close(dec[:, :, :2], xy[:, None].expand(2, 7, 2))
    torch.testing.assert_close(dec[:, :, 2:4], torch.tensor([4.0, 2.0]).expand(2, 7, 2))
    torch.testing.assert_close(dec[:, :, 4], az[:, None].expand(2, 7))


def test_future_channels_are_motion_since_t0_whatever_the_cell() -> None:
    # A car standing at (20, 5) seen by two cells: future channels are zero for both;
    # moving at 10 m/s along x, step t's channels are 5 t m rotated into the cell's frame.
    xy = torch.tensor([[19.0, 4.0], [21.0, 5.5]], dtype=torch.float64)
    az = torch.atan2(xy[:, 1], xy[:, 0])
    still = torch.tensor([20.0, 5.0, 4.5, 1.9, 0.3], dtype=torch.float64).expand(2, 7, 5).clone()
    enc = encode_cell_boxes(still, xy, az).reshape(2, -1)[:, 2:].reshape(2, 7, 4)  # (N, T+1, 4)
    assert float(enc[:, 1:, :2].abs().max()) < 1e-12
    assert float(enc[:, 0, :2].abs().min()) > 0.1  # t = 0 is relative to the cell
    moving = still.clone()
    moving[..., 0] += 5.0 * torch.arange(7, dtype=torch.float64)
    enc = encode_cell_boxes(moving, xy, az).reshape(2, -1)[:, 2:].reshape(2, 7, 4)
    for t in range(1, 7):
        torch.testing.assert_close(rotate(enc[:, t, :2], az), torch.tensor([[5.0 * t, 0.0]] * 2, dtype=torch.float64))


def test_box_corners_of_a_rotated_box() -> None:
    box = torch.tensor([1.0, 2.0, 4.0, 2.0, math.pi / 2])  # length along +y
    c = box_corners(box)
    want = torch.tensor([[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]])
    torch.testing.assert_close(c, want, atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    ("centres", "valid", "yaw", "want"),
    [
        # moving along +x while the box says heading +y: motion wins
        ([[0, 0], [2, 0], [4, 0], [6, 0], [8, 0], [10, 0], [12, 0]], [1] * 7, math.pi / 2, 0.0),
        # static: heading
        ([[5, 5]] * 7, [1] * 7, 0.3, 0.3),
        # moving along -y with the last steps invalid: one-sided differences at the end
        ([[0, 0], [0, -2], [0, -4], [0, -6], [0, 0], [0, 0], [0, 0]], [1, 1, 1, 1, 0, 0, 0],
         0.0, -math.pi / 2),
    ],
)
def test_along_track_angle(centres: list, valid: list, yaw: float, want: float) -> None:
    b = torch.zeros(1, 7, 7)
    b[0, :, :2] = torch.tensor(centres, dtype=torch.float32)
    b[0, :, 6] = yaw
    v = torch.tensor([valid], dtype=torch.bool)
    got = along_track_angle(b, v, min_motion_m=0.5)[0]
    n_valid = int(v.sum())
    torch.testing.assert_close(got[:n_valid], torch.full((n_valid,), want), atol=1e-6, rtol=0)


def test_build_targets_on_samples() -> None:
    samples = [make_sample(0, num_objects=3), make_sample(1, num_objects=1)]
    batch = collate(samples)
    tg = build_targets(batch)
    valid = batch["valid"][:, -1]
    assert ((tg.cls == -1) == ~valid).all()
    assert int((tg.cls == 1).sum()) == len(tg.fg_cell) == sum(int(s["box_num_points"].sum()) for s in samples)
    # every foreground point lies inside (the BEV footprint of) its object's t=0 box
    box0 = tg.obj_boxes[tg.fg_object, 0]  # (N, 5)
    local = rotate(tg.fg_xy - box0[:, :2], -box0[:, 4])
    assert (local.abs() <= box0[:, 2:4] / 2 + 0.06).all()
    # the second sample's cells all belong to its one object (flat index 1 * M + 0 = 3)
    HW = valid.shape[1] * valid.shape[2]
    assert set(tg.fg_object[tg.fg_cell >= HW].tolist()) == {3}
    assert set(tg.fg_object[tg.fg_cell < HW].tolist()) == {0, 1, 2}


def test_cell_predictions_shapes_and_probabilities() -> None:
    batch = collate([make_sample(2)])
    H, W = batch["valid"].shape[-2:]
    out = {
        "cls_logits": torch.randn(1, 2, H, W),
        "box": torch.randn(1, encoding_channels(6), H, W),
        "log_sigma": torch.randn(1, 14, H, W),
    }
    (p,) = cell_predictions(out, batch["features"][:, -1], batch["valid"][:, -1])
    n = int(batch["valid"][0, -1].sum())
    assert p.cell.shape == (n,)
    assert p.boxes.shape == (n, 7, 5)
    assert p.log_sigma.shape == (n, 7, 2)
    want = 1 - torch.softmax(out["cls_logits"], 1)[0, 0].reshape(-1)[p.cell]
    torch.testing.assert_close(p.fg_prob, want)
    # log_sigma channel 2t + a is step t, axis a
    r, c = divmod(int(p.cell[0]), W)
    assert float(p.log_sigma[0, 3, 1]) == pytest.approx(float(out["log_sigma"][0, 7, r, c]))
    assert np.isfinite(p.boxes.numpy()).all()
