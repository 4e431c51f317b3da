"""Row segments of a range image: runs of neighbouring cells of one laser row that lie on one
surface, and what a cell can know from its segment (an rvfuse addition, not in the paper).

A row of a range image scans the scene at one elevation, so an object crossed by that row is
a run of columns whose points are close to each other in the ground plane, bounded by a
jump (to the background behind it, to the ground in front of it) or by an empty cell. A
segment starts at column j when cell j or j - 1 is empty or when the BEV distance between
their points exceeds max(``min_gap_m``, ``gap_fraction`` * range). Per-cell box regression
needs the object's extent (where its ends are, how long its visible face is), which a small
convolutional network sees only within its receptive field; a segment gives every cell its
run's ends and mean at any width (README "Training recipe", session 5).

Notation: N images (batch x sweeps), H rows, W columns, D feature channels.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rvmodel.targets import RANGE, cell_geometry

GEOMETRY_CHANNELS = 6


def row_segments(features: Tensor, valid: Tensor, *, min_gap_m: float = 0.6,
                 gap_fraction: float = 0.03) -> Tensor:
    """Segment key of every cell: a flat id into N * H * W (unique per image, row and run).

    features: (N, 6, H, W); valid: (N, H, W) bool. Empty cells get keys too (their runs of one
    cell); callers mask them.
    """
    N, _, H, W = features.shape
    p, _ = cell_geometry(features)  # (N, H, W, 2) BEV points in the sweep's own frame
    gap = (p[:, :, 1:] - p[:, :, :-1]).norm(dim=-1)  # (N, H, W-1)
    limit = (gap_fraction * features[:, RANGE, :, 1:]).clamp(min=min_gap_m)
    cut = (gap > limit) | ~valid[:, :, 1:] | ~valid[:, :, :-1]  # (N, H, W-1)
    start = torch.cat((torch.ones_like(cut[:, :, :1]), cut), dim=-1)  # (N, H, W)
    run = torch.cumsum(start.to(torch.int64), dim=-1) - 1  # (N, H, W) run number within the row
    row_base = torch.arange(N * H, device=features.device).reshape(N, H, 1) * W
    return row_base + run  # (N, H, W)


def segment_mean(x: Tensor, keys: Tensor, valid: Tensor) -> Tensor:
    """Mean of (N, D, H, W) features over each cell's segment (valid cells only); 0 on empty cells."""
    N, D, H, W = x.shape
    k = keys.reshape(-1)  # (NHW,)
    v = valid.reshape(-1).to(x.dtype)  # (NHW,)
    flat = x.permute(0, 2, 3, 1).reshape(-1, D) * v[:, None]  # (NHW, D)
    total = flat.new_zeros(N * H * W, D).index_add(0, k, flat)
    count = v.new_zeros(N * H * W).index_add(0, k, v)
    mean = (total / count.clamp(min=1)[:, None])[k] * v[:, None]  # (NHW, D)
    return mean.reshape(N, H, W, D).permute(0, 3, 1, 2)


def segment_geometry(features: Tensor, valid: Tensor, keys: Tensor) -> Tensor:
    """(N, 6, H, W): from each cell to its segment's mean point, first point and last point,
    in metres in the cell's ray frame (radial, tangential); 0 on empty cells."""
    N, _, H, W = features.shape
    p, az = cell_geometry(features)  # (N, H, W, 2), (N, H, W)
    k = keys.reshape(-1)
    v = valid.reshape(-1)
    pf = p.reshape(-1, 2)
    vf = v.to(p.dtype)
    count = vf.new_zeros(N * H * W).index_add(0, k, vf)
    mean = (pf.new_zeros(N * H * W, 2).index_add(0, k, pf * vf[:, None]) / count.clamp(min=1)[:, None])[k]
    col = torch.arange(W, device=p.device).expand(N, H, W).reshape(-1)
    first = torch.full((N * H * W,), W, dtype=torch.int64, device=p.device).scatter_reduce(
        0, k, torch.where(v, col, W), "amin")[k].clamp(max=W - 1)
    last = torch.full((N * H * W,), -1, dtype=torch.int64, device=p.device).scatter_reduce(
        0, k, torch.where(v, col, -1), "amax")[k].clamp(min=0)
    row_start = k - k % W  # flat index of the row's column 0 (keys are row_base + run, run < W)
    c, s = torch.cos(az).reshape(-1), torch.sin(az).reshape(-1)
    parts = []
    for q in (mean, pf[row_start + first], pf[row_start + last]):
        d = q - pf  # (NHW, 2) in the sweep frame -> ray frame R(-az) d
        parts += [c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]
    out = torch.stack(parts, dim=1) * vf[:, None]  # (NHW, 6)
    return out.reshape(N, H, W, GEOMETRY_CHANNELS).permute(0, 3, 1, 2)
