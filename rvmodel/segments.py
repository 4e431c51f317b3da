"""Row segments of a range image: runs of neighbouring cells of one laser row that lie on one
surface, and what a cell can know from its segment (an rvfuse addition, not in the paper).

A row of a range image scans the scene at one elevation, so an object crossed by that row is
a run of columns whose points are close to each other in the ground plane, bounded by a
jump (to the background behind it, to the ground in front of it) or by an empty cell. A
segment starts at column j when cell j or j - 1 is empty or when the BEV distance between
their points exceeds max(``min_gap_m``, ``gap_fraction`` * range). Per-cell box regression
needs the object's extent (where its ends are, how long its visible face is), which a small
convolutional network sees only within its receptive field; a segment gives every cell its
run's ends and mean at any width (docs/training.md).

Surface components join row segments across rows: two vertically adjacent
cells are linked when their points are close in the ground plane *and* the surface between
them is steep (BEV distance <= max(``min_vertical_m``, ``steepness`` * |dz|), and within the
row gap limit), so a vehicle's side or back is one component while the ground, whose rings
lie metres apart, is not joined to it. A component's visible height, row span, extent and
centre give every cell what a box needs beyond the row: a truck is taller than a car, and
its length goes with it (``component_geometry``).

Notation: N images (batch x sweeps), H rows, W columns, D feature channels.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rvmodel.targets import (
    AZIMUTH_CURRENT,
    ELEVATION,
    RANGE,
    RANGE_CURRENT,
    bev_point,
    cell_geometry,
)

GEOMETRY_CHANNELS = 6
COMPONENT_CHANNELS = 8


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


def segment_median(x: Tensor, weight: Tensor, keys: Tensor) -> Tensor:
    """Per cell, the median of the samples ``x`` (N, S, D, H, W: S samples per cell) with
    ``weight`` (N, S, H, W) true, taken over all samples of the cell's segment (``keys``
    (N, H, W), flat ids into N * H * W), each of the D channels on its own; the mean of the
    two middle samples where their number is even. (N, D, H, W); 0 where the segment has none.
    One sort per channel by segment * span + value in float64 (span > the values' range, so
    segments never interleave; values closer than float64 rounding may swap, which moves the
    median by no more than that).
    """
    N, S, D, H, W = x.shape
    k = keys[:, None].expand(N, S, H, W)[weight]  # (n,) segment of every sample
    vals = x.permute(0, 1, 3, 4, 2)[weight]  # (n, D)
    count = torch.zeros(N * H * W, dtype=torch.int64, device=x.device).index_add(
        0, k, torch.ones_like(k))  # (NHW,) samples per segment
    out = x.new_zeros(N * H * W, D)
    if len(k):
        first = torch.cumsum(count, 0) - count  # where each segment's run starts once sorted
        lo = (first + (count - 1).clamp(min=0) // 2).clamp(max=len(k) - 1)  # middle sample(s)
        hi = (first + count // 2).clamp(max=len(k) - 1)
        v64 = vals.to(torch.float64)
        low, span = v64.amin(0), (v64.amax(0) - v64.amin(0)) + 1.0  # (D,)
        for d in range(D):  # one sort by (segment, value): runs of sorted values
            order = torch.argsort(k.to(torch.float64) * span[d] + (v64[:, d] - low[d]))
            v = vals[order, d]
            out[:, d] = torch.where(count > 0, 0.5 * (v[lo] + v[hi]), 0.0)
    return out[keys.reshape(-1)].reshape(N, H, W, D).permute(0, 3, 1, 2)


def segment_centroids(features: Tensor, valid: Tensor) -> Tensor:
    """(N, H, W, 2): the BEV mean of each cell's row segment, every point taken in the current
    sensor frame (features channels range_current_m, azimuth_current_rad and elevation_rad; the
    segments are cut in the sweep's own image). features: (N, 6, H, W), valid (N, H, W)."""
    keys = row_segments(features, valid)
    p = bev_point(features[:, RANGE_CURRENT], features[:, AZIMUTH_CURRENT], features[:, ELEVATION]).reshape(-1, 2)
    mean, _ = _group_mean(p, valid.reshape(-1).to(p.dtype), keys.reshape(-1))
    return mean.reshape(*valid.shape, 2)


def _group_mean(points: Tensor, weight: Tensor, k: Tensor) -> tuple[Tensor, Tensor]:
    """Per cell, the mean of (NHW, 2) ``points`` weighted by (NHW,) 0/1 ``weight`` over its group
    (flat keys ``k``), and the groups' cell counts (NHW,) indexed by key."""
    count = weight.new_zeros(len(k)).index_add(0, k, weight)
    total = points.new_zeros(len(k), 2).index_add(0, k, points * weight[:, None])
    return (total / count.clamp(min=1)[:, None])[k], count


def _ray_frame(d: Tensor, azimuth: Tensor) -> list[Tensor]:
    """(NHW, 2) sweep-frame vectors -> [radial, tangential] in each cell's ray frame R(-az) d."""
    c, s = torch.cos(azimuth), torch.sin(azimuth)
    return [c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]


def mean_offset(features: Tensor, valid: Tensor, keys: Tensor) -> Tensor:
    """(N, 2, H, W): from each cell to the mean point of its group (row segment or surface
    component ``keys``), radial and tangential in metres; 0 on empty cells. Channels 0-1 of
    ``segment_geometry`` / ``component_geometry``."""
    N, _, H, W = features.shape
    p, az = cell_geometry(features)
    pf, vf = p.reshape(-1, 2), valid.reshape(-1).to(p.dtype)
    mean, _ = _group_mean(pf, vf, keys.reshape(-1))
    out = torch.stack(_ray_frame(mean - pf, az.reshape(-1)), dim=1) * vf[:, None]  # (NHW, 2)
    return out.reshape(N, H, W, 2).permute(0, 3, 1, 2)


def segment_geometry(features: Tensor, valid: Tensor, keys: Tensor) -> Tensor:
    """(N, 6, H, W): from each cell to its segment's mean point, first point and last point,
    in metres in the cell's ray frame (radial, tangential); 0 on empty cells."""
    N, _, H, W = features.shape
    p, az = cell_geometry(features)  # (N, H, W, 2), (N, H, W)
    k = keys.reshape(-1)
    v = valid.reshape(-1)
    pf = p.reshape(-1, 2)
    vf = v.to(p.dtype)
    mean, _ = _group_mean(pf, vf, k)
    col = torch.arange(W, device=p.device).expand(N, H, W).reshape(-1)
    first = torch.full((N * H * W,), W, dtype=torch.int64, device=p.device).scatter_reduce(
        0, k, torch.where(v, col, W), "amin")[k].clamp(max=W - 1)
    last = torch.full((N * H * W,), -1, dtype=torch.int64, device=p.device).scatter_reduce(
        0, k, torch.where(v, col, -1), "amax")[k].clamp(min=0)
    row_start = k - k % W  # flat index of the row's column 0 (keys are row_base + run, run < W)
    parts = []
    for q in (mean, pf[row_start + first], pf[row_start + last]):
        parts += _ray_frame(q - pf, az.reshape(-1))  # (NHW, 2) sweep frame -> ray frame
    out = torch.stack(parts, dim=1) * vf[:, None]  # (NHW, 6)
    return out.reshape(N, H, W, GEOMETRY_CHANNELS).permute(0, 3, 1, 2)


def surface_components(features: Tensor, valid: Tensor, row_keys: Tensor, *, iterations: int = 8,
                       min_gap_m: float = 0.6, gap_fraction: float = 0.03, min_vertical_m: float = 0.3,
                       steepness: float = 0.7) -> Tensor:
    """Component key of every cell (module doc): row segments joined across linked rows.

    features: (N, 6, H, W); valid: (N, H, W); row_keys: ``row_segments`` of the same images.
    Labels propagate ``iterations`` times (one step across rows, then to the whole row run),
    so a component spans at most that many rows' worth of zig-zag; the key of a component is
    its smallest row key (a flat id into N * H * W, as row_segments').
    """
    N, _, H, W = features.shape
    p, _ = cell_geometry(features)  # (N, H, W, 2)
    z = features[:, RANGE] * torch.sin(features[:, ELEVATION])  # (N, H, W) height in the sweep frame
    d = (p[:, 1:] - p[:, :-1]).norm(dim=-1)  # (N, H-1, W) between rows h and h+1
    dz = (z[:, 1:] - z[:, :-1]).abs()
    limit = (gap_fraction * features[:, RANGE, 1:]).clamp(min=min_gap_m)
    steep = (steepness * dz).clamp(min=min_vertical_m)
    link = valid[:, 1:] & valid[:, :-1] & (d <= torch.minimum(limit, steep))  # (N, H-1, W)
    big = torch.iinfo(torch.int64).max
    flat_keys = row_keys.reshape(-1)
    label = row_keys
    for _ in range(iterations):
        m = torch.where(link, torch.minimum(label[:, 1:], label[:, :-1]), big)  # (N, H-1, W)
        new = label.clone()
        new[:, 1:] = torch.minimum(new[:, 1:], m)
        new[:, :-1] = torch.minimum(new[:, :-1], m)
        run_min = torch.full_like(flat_keys, big).scatter_reduce(0, flat_keys, new.reshape(-1), "amin")
        label = run_min[flat_keys].reshape(N, H, W)
    return label


def component_geometry(features: Tensor, valid: Tensor, keys: Tensor) -> Tensor:
    """(N, 8, H, W) per cell, of its component (``surface_components``), 0 on empty cells:
    offset to the component's mean point in the cell's ray frame (radial, tangential, m);
    visible height z_max - z_min (m) and top z_max (sweep frame, m); rows spanned; radial
    and tangential extent in the ray frame of the component's mean point (m); log(cells)."""
    N, _, H, W = features.shape
    p, az = cell_geometry(features)  # (N, H, W, 2), (N, H, W)
    z = (features[:, RANGE] * torch.sin(features[:, ELEVATION])).reshape(-1)
    k = keys.reshape(-1)
    v = valid.reshape(-1)
    vf = v.to(p.dtype)
    pf = p.reshape(-1, 2)
    size = N * H * W
    m, count = _group_mean(pf, vf, k)  # (NHW, 2) the cell's component mean
    inf = torch.tensor(float("inf"), dtype=p.dtype, device=p.device)

    def span(x: Tensor) -> tuple[Tensor, Tensor]:  # per cell: min and max of x over its component
        lo = torch.full((size,), float("inf"), dtype=x.dtype, device=x.device).scatter_reduce(
            0, k, torch.where(v, x, inf.to(x.dtype)), "amin")[k]
        hi = torch.full((size,), float("-inf"), dtype=x.dtype, device=x.device).scatter_reduce(
            0, k, torch.where(v, x, -inf.to(x.dtype)), "amax")[k]
        return lo, hi

    z_lo, z_hi = span(z)
    rows = torch.arange(H, device=p.device, dtype=p.dtype).reshape(1, H, 1).expand(N, H, W).reshape(-1)
    r_lo, r_hi = span(rows)
    ca = torch.atan2(m[:, 1], m[:, 0])  # the component's bearing
    cc, cs = torch.cos(ca), torch.sin(ca)
    rad_lo, rad_hi = span(cc * pf[:, 0] + cs * pf[:, 1])
    tan_lo, tan_hi = span(-cs * pf[:, 0] + cc * pf[:, 1])
    parts = [*_ray_frame(m - pf, az.reshape(-1)), z_hi - z_lo, z_hi, r_hi - r_lo + 1,
             rad_hi - rad_lo, tan_hi - tan_lo, torch.log(count[k].clamp(min=1))]
    out = torch.stack(parts, dim=1)  # (NHW, 8); empty cells hold +-inf spans here
    out = torch.where(v[:, None], out, torch.zeros_like(out))
    return out.reshape(N, H, W, COMPONENT_CHANNELS).permute(0, 3, 1, 2)
