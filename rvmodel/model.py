"""RV-FuseNet: multi-sweep range-view detection and motion forecasting, in one file.

Reads top to bottom: input normalisation, the gather that moves features between
viewpoints, building blocks, the three fusion strategies (Section III-C/D of the paper),
the LaserNet-like multi-scale backbone, the heads and the full model.

Fusion (K sweeps, 0 = oldest, K-1 = current; enc is ONE encoder shared by all sweeps):
* Incremental: h_0 = enc([x_0, 0, 0, 0]); h_k = enc([x_k, gather(h_{k-1}, warp_index[k-1]),
  hit, warp_offset[k-1]]) in sweep k's own viewpoint; h_{K-1} is the fused image (with
  ``direct_offsets``: [h_{K-1}, hit_k, current_offset[k] for k < K-1], below).
* Late: e_k = enc(x_k) in each own viewpoint, then [e_{K-1}, gather(e_k,
  current_index[k]), hit, current_offset[k] for k < K-1] in the current view.
* Early: [x_{K-1}, gather(x_k, current_index[k]), hit, current_offset[k] for k < K-1], the
  raw inputs gathered into the current view, then encoded once.
x_k = normalised features of sweep k plus its valid mask; ``hit`` = 1 where the index map
found a source cell (its absence is information too).

Outputs per cell of the current image (see rvmodel.targets for the encoding):
cls_logits (B, C+1, H, W), box (B, E, H, W) with E = 2 + 4 (T+1), log_sigma (B, 2 (T+1), H, W)
with channel 2t + a for step t, axis a (0 along-track, 1 cross-track).

Heads and options (departures from the paper; the evidence for each is in docs/training.md):
* Box head: the motion channels of step t are its output times ``motion_scale_m * t``
  (metres), so a 3 s forecast of tens of metres is an output of order one that starts at zero
  motion. The scale head reads detached features and starts at a prior of
  ``t * motion_scale_m / 2`` m (1 m at t = 0), so that learning sigma never steers the backbone.
* ``input_height`` (off in every config: it lowered held-out AP) adds LaserNet's height
  channel z = r sin(phi).
* Row-segment context (rvmodel.segments; ``segment_inputs`` / ``segment_pool``, on in every
  config): each sweep's input gains six channels, the ray-frame offsets from the cell to the
  mean, first and last point of its run of the laser row, and the heads read the backbone
  features concatenated with their mean over the cell's run (one residual block), so a small
  network sees where an object's visible face ends at any width. It helps together with
  ``loss.regression_weight = 0.3``, not without it.
* Surface components (``component_inputs``, ``component_pool``, off): row segments joined
  across steep rows, eight geometry channels per sweep or the pooling group; and ``anchor``
  ("segment" / "component", default "cell"): the t = 0 centre offset as a residual from the
  run's or component's mean point. Both measured worse or inside the seed spread.
* ``heading_frame`` / ``motion_frame`` ("ray" default, or "sensor"): the box head predicts yaw
  (every step) and future motion in the current sensor's axes, turned into the ray-relative
  encoding by ``sensor_to_ray`` (the t = 0 centre offset stays ray-relative; loss and decode
  unchanged). In the ray frame a heading that is constant in the sensor's axes (traffic along
  the ego's road) is a function of the cell's column. ``heading_frame = "sensor"`` is in every
  config; ``motion_frame`` stays "ray".
* ``direct_offsets`` (Incremental Fusion only, in every config): the fused image h_{K-1} is
  concatenated with [hit, current_offset[k]] of every past sweep k (4 (K-1) channels, the
  displacements Late Fusion gathers), so the backbone sees a moving object's 0.1-0.4 s
  displacement at once, not only through the 0.1 s recurrence. ``direct_offsets = false`` is
  the paper's Incremental Fusion.
* ``motion_prior`` (with ``motion_prior_pool``, in every config): the future motion channels
  are the head's output *plus* a constant-velocity forecast, v * 0.5 t s at step t, with v the
  velocity measured from the cache. ``motion_prior_estimator`` picks how:
  "mean" (``measured_velocity``): -current_offset[k] / (t_current - t_k) over the sweeps whose
  index map hit, averaged over every hit of the cell's row segment (a sweep implying more than
  ``motion_prior_max_mps`` = 40 m/s is another surface and is ignored); "median": the same,
  the segment's median; "track" (every config, with ``motion_prior_track_agree_mps = 2``): the
  radial velocity is the segment's median, and the tangential one comes from tracking the
  segment (``tracked_velocity``): its centroid now minus the centroid of the past sweep's row
  segment that each hit pairs with, both in the current frame, over the time between, kept
  where that track's radial velocity agrees with the offsets' within 2 m/s (a centroid that
  moved because the visible part changed moves along the ray too). The offsets are in each
  cell's ray frame, as the motion channels, so radial motion is measured exactly; the index
  map pairs cells of one direction, so motion across the ray is seen only by the track.
  Options measured and left off: ``motion_prior_gate`` (a learned per-step sigmoid on the
  prior), ``motion_prior_agree_mps`` (dropping sweeps that disagree with the cell's median),
  ``motion_skip`` (a linear path from the offsets into the motion channels). A departure from
  the paper, whose head learns the whole trajectory.
Training (rvmodel.loss): L_cls + 0.3 L_reg (the paper: L_cls + L_reg), disentangled corners,
alpha_t = 0.3 (the paper: 4); ``data.crop_jitter_deg`` exists but is off. Short runs
(train-tiny) keep the learning rate constant and evaluate the Polyak average of the weights
(``train.ema_decay``) instead of the paper's decay, at batch 4.

Notation: B: batch, K: sweeps, C_in = 7 input channels (6 features + valid; 8 with
``input_height``), H x W: range image, D: encoder channels, S: scales.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from rvdata.errors import ConfigError
from rvmodel.config import PRIOR_ESTIMATORS, ModelConfig
from rvmodel.segments import (
    COMPONENT_CHANNELS,
    GEOMETRY_CHANNELS,
    component_geometry,
    mean_offset,
    row_segments,
    segment_centroids,
    segment_geometry,
    segment_mean,
    segment_median,
    surface_components,
)
from rvmodel.targets import AZIMUTH, encoding_channels, rotate


def input_channels(cfg: ModelConfig) -> int:
    """C_in: 6 feature channels + valid (+ height with ``cfg.input_height``, + 6 with
    ``cfg.segment_inputs``, + 8 with ``cfg.component_inputs``)."""
    return (7 + int(cfg.input_height) + GEOMETRY_CHANNELS * int(cfg.segment_inputs)
            + COMPONENT_CHANNELS * int(cfg.component_inputs))


# component_geometry's channels -> about unit scale: offsets, height and top z / 2 m, rows / 8,
# extents / 4 m, log(cells) / 4
_COMPONENT_SCALE = (0.5, 0.5, 0.5, 0.5, 0.125, 0.25, 0.25, 0.25)


def normalise_inputs(features: Tensor, valid: Tensor, cfg: ModelConfig) -> Tensor:
    """(B, K, 6, H, W) features + (B, K, H, W) valid -> (B, K, C_in, H, W) roughly unit scale."""
    scale = features.new_tensor([
        1 / cfg.range_scale_m, 1 / math.pi, 1 / cfg.intensity_scale,
        1 / cfg.range_scale_m, 1 / math.pi, 1 / 0.5,
    ])  # (6,) range, azimuth, intensity, range_current, azimuth_current, elevation
    x = features * scale[None, None, :, None, None]  # (B, K, 6, H, W)
    parts = [x, valid[:, :, None].to(x.dtype)]
    if cfg.input_height:  # z in the sweep's own frame; 0 on empty cells (range 0)
        z = features[:, :, 0] * torch.sin(features[:, :, 5]) / cfg.height_scale_m  # (B, K, H, W)
        parts.append(z[:, :, None])
    if cfg.segment_inputs or cfg.component_inputs:  # every sweep in its own frame (rvmodel.segments)
        B, K, C, H, W = features.shape
        f, v = features.reshape(B * K, C, H, W), valid.reshape(B * K, H, W)
        keys = row_segments(f, v)
        if cfg.segment_inputs:
            geo = segment_geometry(f, v, keys) / cfg.offset_scale_m  # (B*K, 6, H, W)
            parts.append(geo.reshape(B, K, GEOMETRY_CHANNELS, H, W).to(x.dtype))
        if cfg.component_inputs:
            comp = component_geometry(f, v, surface_components(f, v, keys))  # (B*K, 8, H, W)
            comp = comp * comp.new_tensor(_COMPONENT_SCALE)[None, :, None, None]
            parts.append(comp.reshape(B, K, COMPONENT_CHANNELS, H, W).to(x.dtype))
    return torch.cat(parts, dim=2)  # (B, K, C_in, H, W)


def offset_channels(batch: dict[str, Tensor], dtype: torch.dtype) -> Tensor:
    """Per past sweep k < K-1: its hit in the current view, then its (normalised) offset into
    current: (B, 4 (K-1), H, W), the direct offsets' and motion_skip's input."""
    K1 = batch["current_index"].shape[1]
    return torch.cat([t for k in range(K1) for t in
                      ((batch["current_index"][:, k] >= 0)[:, None].to(dtype), batch["current_offset"][:, k].to(dtype))],
                     dim=1)


def gather_cells(source: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
    """Move a feature image into another viewpoint with a flat index map.

    source: (B, D, H, W) features of the source sweep; index: (B, H, W) int flat index
    row * W + col into the source image, -1 where no source cell. Returns the gathered
    (B, D, H, W) (zero where index < 0) and hit (B, 1, H, W). Gradients flow to source.
    """
    B, D, H, W = source.shape
    hit = (index >= 0)[:, None]  # (B, 1, H, W)
    flat_idx = index.clamp(min=0).long().reshape(B, 1, H * W).expand(B, D, H * W)  # (B, D, HW)
    out = source.reshape(B, D, H * W).gather(2, flat_idx).reshape(B, D, H, W)  # (B, D, H, W)
    return out * hit.to(out.dtype), hit.to(out.dtype)


def conv_norm_act(c_in: int, c_out: int, groups: int, *, stride: tuple[int, int] = (1, 1),
                  kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.GroupNorm(groups, c_out),
        nn.ReLU(inplace=True),
    )


class ResBlock(nn.Module):
    """Two 3x3 convs with a residual connection (projected when the width changes)."""

    def __init__(self, c_in: int, c_out: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(groups, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(groups, c_out)
        self.skip = nn.Identity() if c_in == c_out else nn.Conv2d(c_in, c_out, 1, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + self.skip(x))


class SweepEncoder(nn.Module):
    """The per-sweep encoder: a few conv layers at full resolution, (B, c_in, H, W) -> (B, D, H, W)."""

    def __init__(self, c_in: int, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.encoder_channels
        layers: list[nn.Module] = [conv_norm_act(c_in, d, cfg.groups)]
        layers += [ResBlock(d, d, cfg.groups) for _ in range(cfg.encoder_layers - 1)]
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


# ---------------------------------------------------------------------------- fusion


class IncrementalFusion(nn.Module):
    """Sweep by sweep, each in its own viewpoint, through warp_index / warp_offset."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.d, self.direct = cfg.encoder_channels, cfg.direct_offsets
        self.out_channels = self.d + 4 * (cfg.num_sweeps - 1) * int(cfg.direct_offsets)
        self.encoder = SweepEncoder(input_channels(cfg) + cfg.encoder_channels + 1 + 3, cfg)

    def forward(self, x: Tensor, batch: dict[str, Tensor]) -> Tensor:
        B, K, _, H, W = x.shape  # x: (B, K, C_in, H, W)
        offset = batch["warp_offset"]  # (B, K-1, 3, H, W), already normalised
        index = batch["warp_index"]  # (B, K-1, H, W)
        h = x.new_zeros(B, self.d, H, W)  # no history before sweep 0
        hit = x.new_zeros(B, 1, H, W)
        off = x.new_zeros(B, 3, H, W)
        for k in range(K):
            if k > 0:
                h, hit = gather_cells(h, index[:, k - 1])  # (B, D, H, W) h_{k-1} in view k
                off = offset[:, k - 1]  # (B, 3, H, W)
            h = self.encoder(torch.cat((x[:, k], h, hit, off), dim=1))  # (B, D, H, W)
        if not self.direct:
            return h
        return torch.cat((h, offset_channels(batch, h.dtype)), dim=1)  # (B, D + 4 (K-1), H, W)


class LateFusion(nn.Module):
    """Each sweep encoded in its own view, then all gathered into the current view."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, K = cfg.encoder_channels, cfg.num_sweeps
        self.d = d
        self.encoder = SweepEncoder(input_channels(cfg), cfg)
        self.out_channels = K * d + (K - 1) * 4

    def forward(self, x: Tensor, batch: dict[str, Tensor]) -> Tensor:
        B, K, C, H, W = x.shape  # x: (B, K, C_in, H, W)
        e = self.encoder(x.reshape(B * K, C, H, W))  # (B*K, D, H, W) every sweep in its view
        e = e.reshape(B, K, self.d, H, W)  # (B, K, D, H, W)
        parts = [e[:, K - 1]]
        for k in range(K - 1):
            g, hit = gather_cells(e[:, k], batch["current_index"][:, k])  # (B, D, H, W)
            parts += [g, hit, batch["current_offset"][:, k]]
        return torch.cat(parts, dim=1)  # (B, K*D + 4(K-1), H, W)


class EarlyFusion(nn.Module):
    """Raw inputs gathered into the current view with current_index + offsets, then encoded."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        K = cfg.num_sweeps
        self.encoder = SweepEncoder(K * input_channels(cfg) + (K - 1) * 4, cfg)
        self.out_channels = cfg.encoder_channels

    def forward(self, x: Tensor, batch: dict[str, Tensor]) -> Tensor:
        K = x.shape[1]  # x: (B, K, C_in, H, W)
        parts = [x[:, K - 1]]
        for k in range(K - 1):
            g, hit = gather_cells(x[:, k], batch["current_index"][:, k])  # (B, C_in, H, W)
            parts += [g, hit, batch["current_offset"][:, k]]
        return self.encoder(torch.cat(parts, dim=1))  # (B, D, H, W)


# ---------------------------------------------------------------------------- backbone


class Backbone(nn.Module):
    """LaserNet-like multi-scale network: downsample along the width only (rows are few),
    residual blocks per scale, then upsample and fuse coarse into fine, back to full size.

    (B, c_in, H, W) -> (B, backbone_channels[0], H, W); W must divide by 2 ** (S - 1).
    """

    def __init__(self, c_in: int, cfg: ModelConfig) -> None:
        super().__init__()
        chans, g, n = cfg.backbone_channels, cfg.groups, cfg.blocks_per_stage
        self.stem = conv_norm_act(c_in, chans[0], g, kernel=1)
        self.down = nn.ModuleList()  # extractor of scale s (s = 0 keeps full width)
        for s, c in enumerate(chans):
            first = (conv_norm_act(chans[s - 1], c, g, stride=(1, 2)) if s > 0
                     else nn.Identity())
            self.down.append(nn.Sequential(first, *[ResBlock(c, c, g) for _ in range(n)]))
        self.up = nn.ModuleList()  # aggregator: scale s+1 upsampled, fused into scale s
        self.fuse = nn.ModuleList()
        for s in range(len(chans) - 1):
            self.up.append(nn.ConvTranspose2d(chans[s + 1], chans[s], (1, 2), stride=(1, 2)))
            self.fuse.append(ResBlock(2 * chans[s], chans[s], g))

    def forward(self, x: Tensor) -> Tensor:
        skips = []
        y = self.stem(x)  # (B, c0, H, W)
        for stage in self.down:
            y = stage(y)  # (B, c_s, H, W / 2^s)
            skips.append(y)
        y = skips[-1]
        for s in reversed(range(len(self.up))):
            y = self.up[s](y)  # (B, c_s, H, W / 2^s)
            y = self.fuse[s](torch.cat((y, skips[s]), dim=1))  # (B, c_s, H, W / 2^s)
        return y  # (B, c0, H, W)


# ---------------------------------------------------------------------------- model


def sensor_to_ray(box: Tensor, azimuth: Tensor, *, heading: bool, motion: bool) -> Tensor:
    """Box-head channels with headings and / or future motion in the sensor's axes -> the
    ray-relative encoding of rvmodel.targets (the heading's doubled angle turned by -2 theta,
    the motion by -theta; theta: the cell's azimuth).

    box: (B, E, H, W); azimuth: (B, H, W) of the current sweep's cells. Differentiable.
    """
    B, E, H, W = box.shape
    steps = (E - 2) // 4
    per = box[:, 2:].reshape(B, steps, 4, H, W)
    parts = [per[:, :, 0:2], per[:, :, 2:4]]
    if motion:  # t >= 1: (dx_t, dy_t); t = 0 is the centre offset, always ray-relative
        turned = _rotate_channels(per[:, 1:, 0:2], -azimuth)
        parts[0] = torch.cat((per[:, :1, 0:2], turned), dim=1)
    if heading:
        parts[1] = _rotate_channels(per[:, :, 2:4], -2.0 * azimuth)
    out = torch.cat((box[:, :2], torch.cat(parts, dim=2).reshape(B, 4 * steps, H, W)), dim=1)
    return out.to(box.dtype)  # a float32 azimuth would promote a bf16 (autocast) head


def measured_velocity(batch: dict[str, Tensor], keys: Tensor | None, max_mps: float,
                      agree_mps: float = 0.0, pool: bool = False, estimator: str = "mean",
                      track_agree_mps: float = 0.0) -> Tensor:
    """Each current cell's BEV velocity (m/s, ray frame: radial, tangential) measured from the
    past sweeps: -current_offset[k] / (t_current - t_k), averaged over the sweeps whose index
    map hit the cell. A cell no sweep hit takes the hit-weighted mean of its row segment
    (``keys``, rvmodel.segments; 0 without). A sweep that implies more than ``max_mps`` along
    either axis counts as no hit, and with ``agree_mps`` > 0 one that differs from the median of
    the cell's sweeps by more than that (a sweep whose point is another surface). With ``pool``
    every cell takes its segment's mean over all the segment's hits. (B, 2, H, W).

    ``estimator`` (with ``keys``; pooled by definition): "median" takes each axis's median over
    the segment's hits instead of the mean (a few cells paired with another surface no longer
    pull the segment); "track" takes the radial median of the same, and the tangential one
    from tracking the cell's row segment: (centroid of its segment now - centroid of the
    segment of sweep k its index map hit, both in the current frame) / (t_current - t_k). A
    pairing along one ray cannot see motion across it, a segment's centroid can (biased where
    the visible part of the object changes). With ``track_agree_mps`` > 0 a tracked sample
    counts only where its radial velocity is within that of the offsets' at the same cell and
    sweep: a centroid that moved because the visible part changed moves along the ray too."""
    if estimator not in PRIOR_ESTIMATORS:
        raise ConfigError(f"model.motion_prior_estimator: expected one of {PRIOR_ESTIMATORS}, got {estimator!r}")
    ts = batch["sweep_timestamps_us"]  # (B, K) microseconds
    dt = ((ts[:, -1:] - ts[:, :-1]).to(torch.float64) * 1e-6).float().clamp(min=1e-3)  # (B, K-1) s
    hit = (batch["current_index"] >= 0).float()  # (B, K-1, H, W)
    off = batch["current_offset"][:, :, :2].float()  # (B, K-1, 2, H, W) metres, ray frame
    vel = -off / dt[:, :, None, None, None]  # (B, K-1, 2, H, W)
    # a sweep whose point in the cell implies more than max_mps is another surface (the
    # background behind an object's edge), not the object's motion: as if no hit
    hit = hit * (vel.abs().amax(2) <= max_mps).float()
    if agree_mps > 0:  # and one whose velocity disagrees with the sweeps' median
        med = torch.where(hit[:, :, None] > 0, vel, torch.nan).nanmedian(dim=1).values  # (B, 2, H, W)
        hit = hit * ((vel - med[:, None]).abs().amax(2) <= agree_mps).float()
    if estimator != "mean" and keys is not None:
        current = batch["valid"][:, -1:]  # (B, 1, H, W)
        v = segment_median(vel, (hit > 0) & current, keys)  # (B, 2, H, W)
        if estimator == "track":
            tracked, tracked_hit = tracked_velocity(batch, dt, max_mps)
            if track_agree_mps > 0:
                tracked_hit = tracked_hit & (hit > 0) & ((tracked[:, :, 0] - vel[:, :, 0]).abs() <= track_agree_mps)
            tangential = segment_median(tracked[:, :, 1:], tracked_hit & current, keys)
            v = torch.cat((v[:, :1], tangential), dim=1)
        return v
    n = hit.sum(1)[:, None]  # (B, 1, H, W)
    total = (vel * hit[:, :, None]).sum(1)  # (B, 2, H, W)
    if pool and keys is not None:  # every cell: the mean over all hits of its row segment
        seg = segment_mean(torch.cat((total, n), dim=1), keys, batch["valid"][:, -1])  # (B, 3, H, W)
        return seg[:, :2] / seg[:, 2:].clamp(min=1e-6) * (seg[:, 2:] > 0)
    v = total / n.clamp(min=1)  # (B, 2, H, W)
    if keys is not None:  # cells without a hit: the mean over the segment's cells with one
        any_hit = (n > 0).float()  # (B, 1, H, W)
        valid = batch["valid"][:, -1]
        seg = segment_mean(torch.cat((v * any_hit, any_hit), dim=1), keys, valid)  # (B, 3, H, W)
        fill = seg[:, :2] / seg[:, 2:].clamp(min=1e-6)
        v = torch.where(any_hit > 0, v, fill * (seg[:, 2:] > 0))
    return v


def tracked_velocity(batch: dict[str, Tensor], dt: Tensor, max_mps: float) -> tuple[Tensor, Tensor]:
    """Velocity of every current cell's row segment against the segment of each past sweep k
    that the cell's index map hit: (centroid now - centroid then) / dt[k], both centroids in the
    current frame (rvmodel.segments.segment_centroids), in the cell's ray frame. Returns the
    velocities (B, K-1, 2, H, W) m/s and where they hold (B, K-1, H, W) bool: a hit, and no
    more than ``max_mps`` along either axis. dt: (B, K-1) seconds from sweep k to current."""
    # a measurement, like the offsets: no gradient into the features it reads
    f, valid = batch["features"].detach(), batch["valid"]  # (B, K, 6, H, W), (B, K, H, W)
    B, K, _, H, W = f.shape
    cen = segment_centroids(f.flatten(0, 1), valid.flatten(0, 1)).reshape(B, K, H * W, 2)
    j = batch["current_index"].long()  # (B, K-1, H, W) cell of sweep k, -1 none
    then = torch.gather(cen[:, :-1], 2, j.clamp(min=0).reshape(B, K - 1, H * W, 1).expand(-1, -1, -1, 2))
    d = (cen[:, -1:] - then).reshape(B, K - 1, H, W, 2) / dt[:, :, None, None, None]
    vel = rotate(d, -f[:, -1, AZIMUTH][:, None]).movedim(-1, 2)  # into the current cell's ray frame
    return vel, (j >= 0) & (vel.abs().amax(2) <= max_mps)


def _rotate_channels(v: Tensor, angle: Tensor) -> Tensor:
    """rvmodel.targets.rotate on channel pairs: v (B, S, 2, H, W), angle (B, H, W)."""
    return rotate(v.movedim(2, -1), angle[:, None]).movedim(-1, 2)


class RVFuseNet(nn.Module):
    """Fusion -> backbone -> three 1x1 heads on the current sweep's image."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        if cfg.fusion == "incremental":
            self.fusion: nn.Module = IncrementalFusion(cfg)
        elif cfg.fusion == "late":
            self.fusion = LateFusion(cfg)
        else:
            self.fusion = EarlyFusion(cfg)
        self.backbone = Backbone(self.fusion.out_channels, cfg)
        c0, steps = cfg.backbone_channels[0], cfg.future_steps + 1
        # segment_pool: [features, their mean over the cell's row segment] -> one residual block
        self.pool_block = ResBlock(2 * c0, c0, cfg.groups) if cfg.segment_pool else None
        self.cls_head = nn.Conv2d(c0, cfg.num_classes + 1, 1)
        self.box_head = nn.Conv2d(c0, encoding_channels(cfg.future_steps), 1)
        # motion_skip: hits and offsets into current (and their row-segment means) -> the future
        # motion channels (2 + 4t + {0, 1}, t >= 1) of the box head, linearly (zero at start)
        self.motion_skip = None
        if cfg.motion_skip:
            n_in = 4 * (cfg.num_sweeps - 1) * (2 if cfg.segment_pool else 1)
            self.motion_skip = nn.Conv2d(n_in, 2 * cfg.future_steps, 1, bias=False)
            nn.init.zeros_(self.motion_skip.weight)
        self.prior_gate = None
        if cfg.motion_prior and cfg.motion_prior_gate:  # starts open: sigmoid(3) = 0.95
            gate = nn.Conv2d(c0, cfg.future_steps, 1)
            nn.init.zeros_(gate.weight)
            assert gate.bias is not None
            nn.init.constant_(gate.bias, 3.0)
            self.prior_gate = gate
        motion_idx = [2 + 4 * t + a for t in range(1, steps) for a in (0, 1)]
        self.register_buffer("motion_idx", torch.tensor(motion_idx), persistent=False)
        self.sigma_head = nn.Conv2d(c0, 2 * steps, 1)
        # The box head learns motion in units of motion_scale_m per 0.5 s step: future
        # displacement channels (2 + 4t + {0, 1}, t >= 1) are the head's output times
        # motion_scale_m * t, so every channel the head sees is of order one (rvmodel.targets).
        box_scale = torch.ones(encoding_channels(cfg.future_steps))
        for t in range(1, steps):
            box_scale[2 + 4 * t: 4 + 4 * t] = cfg.motion_scale_m * t
        self.register_buffer("box_scale", box_scale[None, :, None, None], persistent=False)
        # Future scales start at a prior of t * motion_scale_m / 2 metres (1 m at t = 0), so
        # the first steps do not spend themselves growing sigma from 1 m to the errors of a
        # 3 s forecast; the head learns the log-ratio to that prior.
        log_prior = torch.zeros(2 * steps)
        for t in range(1, steps):
            log_prior[2 * t: 2 * t + 2] = math.log(cfg.motion_scale_m * t / 2)
        self.register_buffer("log_sigma_prior", log_prior[None, :, None, None], persistent=False)
        self._init_heads()

    def _init_heads(self) -> None:
        steps = self.cfg.future_steps + 1
        # Focal-loss prior (RetinaNet): start with p(background) ~ 0.99.
        cls_bias = torch.zeros(self.cfg.num_classes + 1)
        cls_bias[0] = math.log(99.0 * self.cfg.num_classes)
        # Boxes start as a 4 m x 2 m car centred on the cell, heading along the ray, standing still.
        box_bias = torch.zeros(encoding_channels(self.cfg.future_steps))
        box_bias[0], box_bias[1] = math.log(4.0), math.log(2.0)
        box_bias[4::4] = 1.0  # cos 2(yaw - theta) = 1 at every step
        if self.cfg.heading_frame == "sensor":  # yaw = pi / 2: the sensor's forward axis (+y)
            box_bias[4::4] = -1.0
        nn.init.zeros_(self.cls_head.weight)
        nn.init.normal_(self.box_head.weight, std=1e-3)
        nn.init.normal_(self.sigma_head.weight, std=1e-3)
        self.cls_head.bias = nn.Parameter(cls_bias)
        self.box_head.bias = nn.Parameter(box_bias)
        self.sigma_head.bias = nn.Parameter(torch.zeros(2 * steps))

    def _log_sigma(self, y: Tensor) -> Tensor:
        """Log Laplace scales: t = 0 from the features, t >= 1 from detached features.

        The future scales learn from features trained by the other heads but send no
        gradient into them: early in training, when a 3 s forecast is tens of metres off, the
        scale gradient would otherwise steer the backbone (rvmodel.loss, docs/training.md).
        """
        return self.sigma_head(y.detach()) + self.log_sigma_prior.to(y.dtype)

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """batch: a collated batch (rvmodel.data.collate) on the model's device."""
        cfg = self.cfg
        W = batch["features"].shape[-1]
        if W % cfg.width_multiple:
            raise ConfigError(f"model: image width {W} is not a multiple of {cfg.width_multiple} "
                              f"(2 ** (scales - 1)); crop (data.crop_width) or change the scales")
        x = normalise_inputs(batch["features"], batch["valid"], cfg)  # (B, K, C_in, H, W)
        scaled = dict(batch)
        for key in ("warp_offset", "current_offset"):
            scaled[key] = batch[key].to(x.dtype) / cfg.offset_scale_m  # (B, K-1, 3, H, W)
        fused = self.fusion(x, scaled)  # (B, C_f, H, W)
        y = self.backbone(fused)  # (B, c0, H, W)
        f, v = batch["features"][:, -1], batch["valid"][:, -1]  # current sweep
        keys = comp = None
        pooled_prior = cfg.motion_prior and (cfg.motion_prior_pool or cfg.motion_prior_estimator != "mean")
        if self.pool_block is not None or cfg.anchor != "cell" or pooled_prior:
            keys = row_segments(f, v)
            if cfg.component_pool or cfg.anchor == "component":
                comp = surface_components(f, v, keys)
        if self.pool_block is not None:
            pool_keys = comp if cfg.component_pool and comp is not None else keys
            assert pool_keys is not None
            y = self.pool_block(torch.cat((y, segment_mean(y, pool_keys, v)), dim=1))
        box = self.box_head(y)  # (B, E, H, W) in head units
        if self.motion_skip is not None:  # (B, 4 (K-1), H, W): per past sweep hit, offset
            o = offset_channels(scaled, x.dtype)
            if keys is not None and self.pool_block is not None:
                o = torch.cat((o, segment_mean(o, keys, v)), dim=1)
            box = box.index_add(1, self.motion_idx, self.motion_skip(o).to(box.dtype))
        box = box * self.box_scale.to(y.dtype)  # (B, E, H, W)
        if keys is not None and cfg.anchor != "cell":  # the head's centre offset is a residual
            group = comp if comp is not None and cfg.anchor == "component" else keys
            anchor = mean_offset(f, v, group)  # (B, 2, H, W) to the group's mean point, ray frame
            box = torch.cat((box[:, :2], box[:, 2:4] + anchor.to(box.dtype), box[:, 4:]), dim=1)
        if cfg.heading_frame == "sensor" or cfg.motion_frame == "sensor":
            box = sensor_to_ray(box, f[:, AZIMUTH], heading=cfg.heading_frame == "sensor",
                                motion=cfg.motion_frame == "sensor")
        if cfg.motion_prior:  # the head's motion is the residual of a constant-velocity forecast
            vel = measured_velocity(batch, keys, cfg.motion_prior_max_mps, cfg.motion_prior_agree_mps,
                                   pool=cfg.motion_prior_pool,
                                   estimator=cfg.motion_prior_estimator,
                                   track_agree_mps=cfg.motion_prior_track_agree_mps)  # (B, 2, H, W)
            T = cfg.future_steps
            hold = 0.5 * torch.arange(1, T + 1, device=vel.device, dtype=vel.dtype)  # (T,) s
            prior = vel[:, None] * hold[None, :, None, None, None]  # (B, T, 2, H, W) metres
            if self.prior_gate is not None:  # the network may close it where the measure is wrong
                prior = prior * torch.sigmoid(self.prior_gate(y).float())[:, :, None]
            box = box.index_add(1, self.motion_idx, prior.flatten(1, 2).to(box.dtype))
        return {
            "cls_logits": self.cls_head(y),  # (B, C+1, H, W)
            "box": box,  # (B, E, H, W)
            "log_sigma": self._log_sigma(y),  # (B, 2 (T+1), H, W)
        }
