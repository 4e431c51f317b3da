"""Per-cell targets and the per-cell box encoding (LaserNet, extended over time by RV-FuseNet).

Every valid cell i of the current sweep's range image predicts the BEV trajectory of the
object it lies on. The encoding is relative to the cell's own point p_i = (x_i, y_i) and
its azimuth theta_i (both in ``current``, from the current sweep's features), so the same
object looks the same to every cell whatever its bearing:

    channel 0, 1             log l, log w                          (once, size is constant)
    channel 2, 3             (dx_0, dy_0) = R(-theta_i) (c_0 - p_i)  centre offset, metres
    channel 2 + 4t + 0, 1    (dx_t, dy_t) = R(-theta_i) (c_t - c_0)  motion since t0, metres (t >= 1)
    channel 2 + 4t + 2, 3    cos 2(yaw_t - theta_i), sin 2(yaw_t - theta_i)

for t = 0..T (t0 + 0.5 t s). Decoding inverts it: c_0 = p_i + R(theta_i) (dx_0, dy_0),
c_t = c_0 + R(theta_i) (dx_t, dy_t), yaw_t = theta_i + atan2(sin, cos) / 2, (l, w) = exp(.).
Future centres are displacements from the object's own t = 0 centre, not offsets from the
cell: a future channel is zero for a standing object whatever the cell, and an error of the
t = 0 centre is not counted again at every future step (a departure from a per-step
cell-relative encoding, measured: docs/training.md). The doubled angle (paper, Sec.
III-E) makes the heading ambiguous by pi, which a box does not see (the loss matches
corners up to that flip). Predicted ``log_sigma[..., t, a]`` is the log of the Laplace
scale b (mean absolute deviation, metres) of every corner along-track (a = 0) and
cross-track (a = 1) at step t; the standard deviation is sqrt(2) b.

``decode_cell_boxes`` and ``cell_predictions`` are the stable interface of rvmodel.decode
(mean-shift + NMS): keep their signatures.

Notation: B: batch, K: sweeps, H x W: range image, M: objects (padded), T + 1 = 7 steps,
N: selected cells, E = 2 + 4 (T + 1) encoding channels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

RANGE, AZIMUTH, ELEVATION = 0, 1, 5  # feature channels used (rvdata.contract.FEATURE_CHANNELS)
RANGE_CURRENT, AZIMUTH_CURRENT = 3, 4  # ... range_current_m, azimuth_current_rad


def encoding_channels(future_steps: int) -> int:
    return 2 + 4 * (future_steps + 1)


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def rotate(xy: Tensor, angle: Tensor) -> Tensor:
    """R(angle) xy for xy (..., 2) and angle broadcastable to (...)."""
    c, s = torch.cos(angle), torch.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack((c * x - s * y, s * x + c * y), dim=-1)


def cell_geometry(features_current: Tensor) -> tuple[Tensor, Tensor]:
    """BEV point and azimuth of every cell of the current sweep.

    features_current: (B, 6, H, W). Returns xy (B, H, W, 2) in metres and azimuth (B, H, W).
    """
    az = features_current[:, AZIMUTH]
    return bev_point(features_current[:, RANGE], az, features_current[:, ELEVATION]), az


def bev_point(range_m: Tensor, azimuth: Tensor, elevation: Tensor) -> Tensor:
    """(..., 2) ground-plane point of spherical coordinates (range, azimuth, elevation) (...)."""
    horiz = range_m * torch.cos(elevation)  # distance in the xy plane
    return torch.stack((horiz * torch.cos(azimuth), horiz * torch.sin(azimuth)), dim=-1)


def encode_cell_boxes(boxes: Tensor, cell_xy: Tensor, cell_azimuth: Tensor) -> Tensor:
    """Boxes (N, T+1, 5) (x, y, l, w, yaw) in current -> encodings (N, E) relative to the cells."""
    n, steps, _ = boxes.shape
    theta = cell_azimuth[:, None]  # (N, 1)
    origin = torch.cat((cell_xy[:, None, :], boxes[:, :1, :2].expand(n, steps - 1, 2)), dim=1)
    d = rotate(boxes[..., :2] - origin, -theta)  # (N, T+1, 2) t=0: from the cell, t>0: from c_0
    rel = 2 * (boxes[..., 4] - theta)  # (N, T+1)
    per_step = torch.cat((d, torch.cos(rel)[..., None], torch.sin(rel)[..., None]), dim=-1)
    log_lw = torch.log(boxes[:, 0, 2:4].clamp(min=1e-3))  # (N, 2)
    return torch.cat((log_lw, per_step.reshape(n, steps * 4)), dim=1)  # (N, E)


def decode_cell_boxes(box_enc: Tensor, cell_xy: Tensor, cell_azimuth: Tensor, *,
                      detach_future_origin: bool = False) -> Tensor:
    """Per-cell encodings -> boxes in ``current``.

    box_enc: (N, E) with E = 2 + 4 (T+1) (layout in the module docstring); cell_xy: (N, 2)
    metres; cell_azimuth: (N,) radians. Returns (N, T+1, 5): x_m, y_m, length_m, width_m,
    yaw_rad (yaw wrapped to [-pi, pi), defined up to pi). Differentiable.

    ``detach_future_origin`` (training only): the future boxes (t >= 1) use a detached copy
    of the t = 0 centre and of the size, so that the loss of a future step trains only that
    step's motion and heading and never moves the detection (rvmodel.loss).
    """
    n, e = box_enc.shape
    steps = (e - 2) // 4
    per_step = box_enc[:, 2:].reshape(n, steps, 4)  # (N, T+1, 4)
    theta = cell_azimuth[:, None]  # (N, 1)
    step_xy = rotate(per_step[..., :2], theta)  # (N, T+1, 2)
    c0 = cell_xy + step_xy[:, 0]  # (N, 2) the t = 0 centre
    c0_future = c0.detach() if detach_future_origin else c0
    centre = torch.cat((c0[:, None], c0_future[:, None] + step_xy[:, 1:]), dim=1)  # (N, T+1, 2)
    yaw = wrap_angle(theta + 0.5 * torch.atan2(per_step[..., 3], per_step[..., 2]))  # (N, T+1)
    lw0 = torch.exp(box_enc[:, :2].clamp(-6.0, 6.0))  # (N, 2)
    lw_future = lw0.detach() if detach_future_origin else lw0
    lw = torch.cat((lw0[:, None], lw_future[:, None].expand(n, steps - 1, 2)), dim=1)  # (N, T+1, 2)
    return torch.cat((centre, lw, yaw[..., None]), dim=-1)


def box_corners(boxes: Tensor) -> Tensor:
    """BEV corners (..., 4, 2), counter-clockwise from front-left, of boxes (..., 5)."""
    half = boxes[..., 2:4] / 2  # (..., 2)
    signs = boxes.new_tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2)
    local = half[..., None, :] * signs  # (..., 4, 2)
    return boxes[..., None, :2] + rotate(local, boxes[..., None, 4])


def along_track_angle(boxes: Tensor, valid: Tensor, min_motion_m: float) -> Tensor:
    """Direction of motion of every object at every step.

    boxes: (M, T+1, 7) in current; valid: (M, T+1). At step t the direction is that of
    c_{t+1} - c_{t-1} (one-sided at the ends, only valid neighbours); when the object
    moves less than ``min_motion_m`` over that span it falls back to the box yaw.
    Returns (M, T+1) radians. The sign is irrelevant to the loss (it flips both boxes).
    """
    c = boxes[..., :2]  # (M, T+1, 2)
    steps = c.shape[1]
    idx = torch.arange(steps, device=c.device)
    nxt, prv = (idx + 1).clamp(max=steps - 1), (idx - 1).clamp(min=0)
    ok_n, ok_p = valid[:, nxt], valid[:, prv]  # (M, T+1)
    fwd = torch.where(ok_n[..., None], c[:, nxt], c)
    bwd = torch.where(ok_p[..., None], c[:, prv], c)
    d = fwd - bwd  # (M, T+1, 2)
    moving = d.norm(dim=-1) >= min_motion_m
    return torch.where(moving, torch.atan2(d[..., 1], d[..., 0]), boxes[..., 6])


@dataclass(frozen=True)
class CellTargets:
    """Targets of one batch.

    cls: (B, H, W) int64 class per cell, -1 where the current sweep has no point (ignored).
    fg_*: the N foreground cells (cells on an object): flat index into B*H*W, object index
    into the B*M flattened objects, point xy (N, 2) and azimuth (N,).
    obj_*: the B*M objects: boxes (B*M, T+1, 5), valid (B*M, T+1), along-track (B*M, T+1).
    """

    cls: Tensor
    fg_cell: Tensor
    fg_object: Tensor
    fg_xy: Tensor
    fg_azimuth: Tensor
    obj_boxes: Tensor
    obj_valid: Tensor
    obj_along_rad: Tensor


def build_targets(batch: dict[str, Tensor], *, min_motion_m: float = 0.5) -> CellTargets:
    """Targets from a collated batch (rvmodel.data.collate) on any device."""
    features = batch["features"]  # (B, K, 6, H, W)
    valid = batch["valid"][:, -1]  # (B, H, W) current sweep
    B, _, _, H, W = features.shape
    cls = torch.where(valid, batch["cell_class"].long(), -1)  # (B, H, W)
    inst = batch["cell_instance"].long()  # (B, H, W)
    M = batch["boxes"].shape[1]
    fg = valid & (inst >= 0)
    fg_cell = torch.nonzero(fg.reshape(-1), as_tuple=False).squeeze(1)  # (N,)
    b_of = fg_cell // (H * W)
    fg_object = b_of * M + inst.reshape(-1)[fg_cell]  # (N,)
    xy, az = cell_geometry(features[:, -1])  # (B, H, W, 2), (B, H, W)
    boxes = batch["boxes"].reshape(B * M, -1, 7)  # (B*M, T+1, 7)
    box_valid = batch["box_valid"].reshape(B * M, -1)  # (B*M, T+1)
    bev = boxes[..., [0, 1, 3, 4, 6]]  # (B*M, T+1, 5) x, y, l, w, yaw
    return CellTargets(
        cls=cls,
        fg_cell=fg_cell,
        fg_object=fg_object,
        fg_xy=xy.reshape(-1, 2)[fg_cell],
        fg_azimuth=az.reshape(-1)[fg_cell],
        obj_boxes=bev,
        obj_valid=box_valid,
        obj_along_rad=along_track_angle(boxes, box_valid, min_motion_m),
    )


@dataclass(frozen=True)
class CellPredictions:
    """Decoded per-cell predictions of one sample, for rvmodel.decode.

    cell: (N,) flat index row*W+col of each valid current-sweep cell; xy: (N, 2) its point;
    class_prob: (N, C+1); fg_prob: (N,) = 1 - p(background); boxes: (N, T+1, 5)
    (x, y, l, w, yaw in current); log_sigma: (N, T+1, 2) log Laplace scale in metres,
    (along-track, cross-track).
    """

    cell: Tensor
    xy: Tensor
    class_prob: Tensor
    fg_prob: Tensor
    boxes: Tensor
    log_sigma: Tensor


def cell_predictions(outputs: dict[str, Tensor], features_current: Tensor,
                     valid_current: Tensor) -> list[CellPredictions]:
    """Model outputs (RVFuseNet.forward) -> one CellPredictions per sample.

    outputs: cls_logits (B, C+1, H, W), box (B, E, H, W), log_sigma (B, 2 (T+1), H, W);
    features_current: (B, 6, H, W); valid_current: (B, H, W).
    """
    xy, az = cell_geometry(features_current.float())  # (B, H, W, 2), (B, H, W)
    prob = torch.softmax(outputs["cls_logits"].float(), dim=1)  # (B, C+1, H, W)
    result = []
    for b in range(prob.shape[0]):
        cell = torch.nonzero(valid_current[b].reshape(-1), as_tuple=False).squeeze(1)  # (N,)
        p = prob[b].flatten(1)[:, cell].T  # (N, C+1)
        enc = outputs["box"][b].float().flatten(1)[:, cell].T  # (N, E)
        ls = outputs["log_sigma"][b].float().flatten(1)[:, cell].T  # (N, 2 (T+1))
        cxy, caz = xy[b].reshape(-1, 2)[cell], az[b].reshape(-1)[cell]
        result.append(CellPredictions(
            cell=cell, xy=cxy, class_prob=p, fg_prob=1 - p[:, 0],
            boxes=decode_cell_boxes(enc, cxy, caz),
            log_sigma=ls.reshape(len(cell), ls.shape[1] // 2, 2),  # (N, T+1, 2); N may be 0
        ))
    return result
