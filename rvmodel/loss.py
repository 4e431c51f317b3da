"""RV-FuseNet loss (Section III-F): focal classification + Laplace KL on box corners.

    L = L_cls + w_reg L_reg
    L_cls = 1/N_0 sum_i -(1 - p_i,c)^gamma log p_i,c          over valid current-sweep cells
    L_reg = 1/M sum_j 1/|cells(j)| sum_{i in cells(j)} l_i    over objects with >= 1 cell
    l_i   = 1/(T+1) sum_t alpha_t valid_jt sum_a beta_a 1/4 sum_n KL(Q(b_jnta, s) || Q^(b^_inta, sigma^_ita))

Every cell of object j predicts object j's whole trajectory; a cell's loss is averaged over
the cells of its object, then over objects, so large (near) objects do not outweigh small
(far) ones. That is the paper's 1/(4M) sum_j sum_n, with each object's prediction being
the mean over its cells. a in {along-track, cross-track}: both boxes' corners are rotated
by -psi_jt, psi_jt the direction of motion of object j at step t (rvmodel.targets.
along_track_angle). Q is a Laplace distribution with a small fixed scale s = gt_scale_m
around the true corner; Q^ has the predicted scale sigma^ = exp(log_sigma), shared by the
four corners. KL of two Laplace distributions (mu1, b1) || (mu2, b2):

    log(b2 / b1) + |mu1 - mu2| / b2 + (b1 / b2) exp(-|mu1 - mu2| / b1) - 1.

The predicted heading is defined up to pi (doubled-angle encoding), so corners are matched
in the better of the two orders (n, or n + 2 mod 4) per cell and step.

The paper's implementation paragraph sets alpha_0 = 1, alpha_t = 4 for all t > 0, beta_AT = 2
and beta_CT = 1 (its loss section says they were chosen by cross-validation); the defaults here
keep alpha_0 and the betas, and the configs use alpha_t = 0.3 (docs/training.md).

Departures from the paper (each measured: docs/training.md):
* Gradients, not values: with ``scale_weight_power`` p > 0 the corner means get the KL's
  gradient times sigma^p (sigma detached; p = 1 is an L1 gradient, beta-NLL of Seitzer et
  al. 2022) and sigma gets the plain KL's gradient at detached means. The loss value and the
  optimum sigma are the paper's; only the 1 / sigma shrinking of the mean's gradient is gone,
  which otherwise lets a growing sigma absorb the error (the model stalls at zero motion).
* ``disentangle_corners`` (Simonelli et al. 2019, "disentangled" box losses): the corner KL is
  the mean of three corner KLs, each of a box with one parameter group (centre, size,
  heading) predicted and the others true. Same loss at the optimum, but a wrong heading or
  size no longer cancels the centre's corner gradient (an L1 corner loss sums four signs:
  with a 0.1 rad heading error on a 12 m bus the cross-track centre gradient falls from 0.95
  to 0.025). Held-out AP_0.5 0.023 -> 0.248 (docs/training.md).
* ``regression_weight`` w (L = L_cls + w L_reg; the paper: w = 1): 0.3 in every config. At 1
  the classifier stayed under-confident (cars: 21 % of their cells at p >= 0.5 in the seed-0
  scenes, four of five trained on, after 2000 steps); at 0.3 held-out AP_0.5 rose 0.15 -> 0.30 (mini_val), 0.16 -> 0.32, 0.04 -> 0.17 on
  two other worlds, and the overfit guard reached its decode ceiling (docs/training.md).
* ``cell_weight_power`` p: object j weighs |cells(j)|^p (0 = the paper's 1/M sum_j; kept).
* ``encoding_l1`` w: each foreground cell's loss l_i gains w times the L1 distance of its
  t = 0 encoding (log l, log w, centre offset in the ray frame) to the true one. With the
  corner KL alone the box head's per-cell centre offsets stayed near their mean for the first
  ~1000 steps (docs/training.md); the L1 on the offsets gives every cell its own
  signal from the start.
* ``detach_future_origin``: a future step's box is its own motion added to a detached copy of
  the t = 0 centre and size (rvmodel.targets), so forecasting errors never move detections.
* ``future_from_true_origin`` (training only): the future centres are the predicted motion
  added to the true t = 0 centre instead, so a future step's loss is its motion error alone
  (with the predicted origin the motion head also chases each cell's t = 0 centre error).
  Off: held out it forecast worse (docs/training.md).
* The model's scale head reads detached features (rvmodel.model), and the future steps'
  motion and scales are parameterised in units of ``motion_scale_m`` per step.

The loss is returned as sums and counts (LossTerms) so that data-parallel training can
normalise by the global counts and get the single-process loss exactly.

Notation: B: batch, H x W: image, N: foreground cells, T + 1 steps, 4 corners, 2 axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from rvmodel.config import LossConfig
from rvmodel.targets import CellTargets, box_corners, decode_cell_boxes, encode_cell_boxes, rotate

MIN_LOG_SIGMA, MAX_LOG_SIGMA = -5.0, 5.0


@dataclass(frozen=True)
class LossTerms:
    """Unnormalised sums (tensors with grad) and their counts (detached tensors)."""

    cls_sum: Tensor
    n_cells: Tensor
    reg_sum: Tensor
    n_objects: Tensor

    def total(self, weight_reg: float, n_cells: Tensor | None = None,
              n_objects: Tensor | None = None) -> Tensor:
        """L_cls + weight_reg L_reg, normalised by the given (e.g. all-reduced) counts."""
        nc = (self.n_cells if n_cells is None else n_cells).clamp(min=1)
        no = (self.n_objects if n_objects is None else n_objects).clamp(min=1)
        return self.cls_sum / nc + weight_reg * self.reg_sum / no


def focal_loss_sum(logits: Tensor, cls: Tensor, gamma: float) -> tuple[Tensor, Tensor]:
    """Sum over cells with cls >= 0 of -(1 - p_c)^gamma log p_c, and their count.

    logits: (B, C+1, H, W); cls: (B, H, W) int64, -1 ignored.
    """
    keep = cls >= 0
    logp = F.log_softmax(logits.float(), dim=1)  # (B, C+1, H, W)
    logp_c = logp.gather(1, cls.clamp(min=0)[:, None]).squeeze(1)  # (B, H, W)
    w = (1 - logp_c.exp()).clamp(min=0) ** gamma
    return (-(w * logp_c) * keep).sum(), keep.sum()


def laplace_kl(mu1: Tensor, b1: float, mu2: Tensor, b2: Tensor) -> Tensor:
    """KL(Laplace(mu1, b1) || Laplace(mu2, b2)), elementwise."""
    d = (mu1 - mu2).abs()
    return torch.log(b2 / b1) + d / b2 + (b1 / b2) * torch.exp(-d / b1) - 1


class _ScaledLaplaceKL(torch.autograd.Function):
    """``laplace_kl(target, b1, mu, b)`` in one pass, with the mean's gradient times b^p.

    Forward: the KL. Backward: d/d mu = sign(mu - target) (1 - exp(-|mu - target| / b1)) b^(p-1)
    (the KL's gradient times b^p, b held fixed), d/d b = the KL's own gradient (mu held fixed),
    summed over the dimensions ``b`` was broadcast along. The target gets no gradient. The same
    values and gradients as building the two parts with detached copies (``corner_kl``'s
    definition, ``two_part_laplace_kl``) in one pass on contiguous tensors: the corner loss of
    every foreground cell x step x corner x axis x group x flip was a third of a CPU training
    step, and is half as long now (bench/bench_loss.py).
    """

    @staticmethod
    def forward(ctx, target: Tensor, mu: Tensor, b: Tensor, b1: float, power: float) -> Tensor:  # type: ignore[override]
        dtype = torch.promote_types(torch.promote_types(mu.dtype, target.dtype), b.dtype)
        d = (mu - target).to(dtype)
        a = d.abs()
        e = torch.exp(a * (-1.0 / b1))
        bf = b.to(dtype).expand_as(d).contiguous()  # elementwise work on broadcast operands is several x slower
        inv = bf.reciprocal()
        ctx.save_for_backward(d, a, e, bf, inv)
        ctx.b1, ctx.power, ctx.b_shape = b1, power, b.shape
        return torch.log(bf * (1.0 / b1)).add_((a + b1 * e).mul_(inv)).sub_(1)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[None, Tensor | None, Tensor | None, None, None]:  # type: ignore[override]
        d, a, e, bf, inv = ctx.saved_tensors
        if ctx.needs_input_grad[0]:
            raise RuntimeError("scaled_laplace_kl: the target takes no gradient")
        g_mu = g_b = None
        if ctx.needs_input_grad[1]:
            g_mu = torch.sign(d).mul_(1 - e).mul_(grad)  # the gradient at b = 1
            if ctx.power <= 0:
                g_mu.mul_(inv)
            elif ctx.power != 1:
                g_mu.mul_(bf ** (ctx.power - 1))  # b^p / b
        if ctx.needs_input_grad[2]:
            g_b = (bf - a - ctx.b1 * e).mul_(inv).mul_(inv).mul_(grad).sum_to_size(ctx.b_shape)
        return None, g_mu, g_b, None, None


def two_part_laplace_kl(target: Tensor, b1: float, mu: Tensor, b: Tensor, power: float) -> Tensor:
    """The definition ``scaled_laplace_kl`` fuses, built from detached copies: the KL's value;
    the mean's gradient times b^p at a detached b; b's gradient the plain KL's at a detached mean
    (the reference for test_loss and bench/bench_loss.py)."""
    if power <= 0:
        return laplace_kl(target, b1, mu, b)
    mean_part = laplace_kl(target, b1, mu, b.detach()) * b.detach() ** power
    return laplace_kl(target, b1, mu.detach(), b) + (mean_part - mean_part.detach())


def scaled_laplace_kl(target: Tensor, b1: float, mu: Tensor, b: Tensor, power: float) -> Tensor:
    """KL(Laplace(target, b1) || Laplace(mu, b)) whose gradient in ``mu`` is scaled by b^power
    (``power`` <= 0: the plain KL's gradient). ``b`` broadcasts to ``mu``; no gradient to ``target``."""
    return _ScaledLaplaceKL.apply(target, mu, b, b1, power)


def corner_kl(pred_boxes: Tensor, log_sigma: Tensor, gt_boxes: Tensor, along_rad: Tensor,
              cfg: LossConfig) -> Tensor:
    """Per-axis corner KL, the better of the two corner orders.

    pred_boxes, gt_boxes: (N, T+1, 5); log_sigma: (N, T+1, 2); along_rad: (N, T+1).
    Returns (N, T+1, 2): mean over the 4 corners of KL, axis 0 along-track, 1 cross-track.

    With ``cfg.scale_weight_power`` p > 0 (every step, t = 0 too): the value is the same KL,
    but the corner means get the KL's gradient times sigma^p (sigma detached: p = 1 is an L1
    gradient whatever sigma has learned, beta-NLL of Seitzer et al. 2022) and sigma gets the
    plain KL's gradient at detached means (same optimum sigma = |error| + ...). p = 0 is the
    paper's plain KL at every step.
    """
    rot = -along_rad[..., None]  # (N, T+1, 1) into (along, cross) coordinates
    pred = rotate(box_corners(pred_boxes), rot)  # (N, T+1, 4, 2)
    gt = rotate(box_corners(gt_boxes), rot)  # (N, T+1, 4, 2)
    scale = torch.exp(log_sigma.clamp(MIN_LOG_SIGMA, MAX_LOG_SIGMA))[..., None, :]  # (N, T+1, 1, 2)
    beta = pred.new_tensor([cfg.beta_along, cfg.beta_cross])
    flip = [2, 3, 0, 1]

    def kl_of(gt_c: Tensor) -> Tensor:  # (N, T+1, 4, 2) -> (N, T+1, 2) mean over corners
        return scaled_laplace_kl(gt_c, cfg.gt_scale_m, pred, scale, cfg.scale_weight_power).mean(dim=2)

    kl_same, kl_flip = kl_of(gt), kl_of(gt[..., flip, :])
    use_flip = ((kl_flip * beta).sum(-1) < (kl_same * beta).sum(-1))[..., None]  # (N, T+1, 1)
    return torch.where(use_flip, kl_flip, kl_same)


BOX_GROUPS = ((0, 2), (2, 4), (4, 5))  # centre (x, y), size (l, w), yaw: slices of a BEV box


def with_group(pred: Tensor, gt: Tensor, group: tuple[int, int]) -> Tensor:
    """The ground-truth boxes (..., 5) with one parameter group taken from ``pred``."""
    a, b = group
    return torch.cat((gt[..., :a], pred[..., a:b], gt[..., b:]), dim=-1)


def disentangled_corner_kl(pred_boxes: Tensor, log_sigma: Tensor, gt_boxes: Tensor, along_rad: Tensor,
                           cfg: LossConfig) -> Tensor:
    """The mean over BOX_GROUPS of corner_kl of the true boxes with that group predicted (N, T+1, 2)."""
    return torch.stack([corner_kl(with_group(pred_boxes, gt_boxes, g), log_sigma, gt_boxes, along_rad, cfg)
                        for g in BOX_GROUPS]).mean(0)


def regression_loss_sum(box_enc: Tensor, log_sigma: Tensor, targets: CellTargets,
                        cfg: LossConfig) -> tuple[Tensor, Tensor]:
    """Sum over objects of the per-object mean cell loss l_i times |cells(j)| ** p, and the sum
    of those weights (p = ``cfg.cell_weight_power``; p = 0: the number of objects).

    box_enc: (B, E, H, W); log_sigma: (B, 2 (T+1), H, W).
    """
    n_obj_total = targets.obj_boxes.shape[0]
    if targets.fg_cell.numel() == 0:
        zero = box_enc.sum() * 0.0 + log_sigma.sum() * 0.0  # keeps every parameter in the graph
        return zero, torch.zeros((), dtype=torch.long, device=box_enc.device)
    E, S2 = box_enc.shape[1], log_sigma.shape[1]
    enc = box_enc.float().permute(0, 2, 3, 1).reshape(-1, E)[targets.fg_cell]  # (N, E)
    ls = log_sigma.float().permute(0, 2, 3, 1).reshape(-1, S2)[targets.fg_cell]  # (N, 2(T+1))
    ls = ls.reshape(len(enc), S2 // 2, 2)  # (N, T+1, 2)
    pred = decode_cell_boxes(enc, targets.fg_xy, targets.fg_azimuth,
                             detach_future_origin=cfg.detach_future_origin)  # (N, T+1, 5)
    obj = targets.fg_object
    gt, along = targets.obj_boxes[obj], targets.obj_along_rad[obj]  # (N, T+1, 5), (N, T+1)
    if cfg.future_from_true_origin:  # future centres = true c_0 + predicted motion
        moved = pred[:, 1:, :2] + (gt[:, :1, :2] - pred[:, :1, :2]).detach()  # (N, T, 2)
        pred = torch.cat((pred[:, :1], torch.cat((moved, pred[:, 1:, 2:]), dim=-1)), dim=1)
    if cfg.disentangle_corners:  # the mean of one corner KL per parameter group
        kl = disentangled_corner_kl(pred, ls, gt, along, cfg)
    else:
        kl = corner_kl(pred, ls, gt, along, cfg)  # (N, T+1, 2)
    steps = kl.shape[1]
    alpha = kl.new_full((steps,), cfg.alpha_t)
    alpha[0] = cfg.alpha_0
    beta = kl.new_tensor([cfg.beta_along, cfg.beta_cross])
    valid = targets.obj_valid[obj].to(kl.dtype)  # (N, T+1)
    per_cell = ((kl * beta).sum(-1) * alpha * valid).sum(-1) / steps  # (N,)
    if cfg.encoding_l1 > 0:  # auxiliary L1 on the t = 0 encoding: log l, log w, dx_0, dy_0
        target_enc = encode_cell_boxes(gt[:, :1], targets.fg_xy, targets.fg_azimuth)  # (N, 6)
        per_cell = per_cell + cfg.encoding_l1 * (enc[:, :4] - target_enc[:, :4]).abs().sum(-1)
    obj_sum = kl.new_zeros(n_obj_total).index_add(0, obj, per_cell)  # (B*M,)
    obj_cells = kl.new_zeros(n_obj_total).index_add(0, obj, torch.ones_like(per_cell))
    has = obj_cells > 0
    weight = obj_cells[has] ** cfg.cell_weight_power  # (objects with cells,) 1 for the paper
    return (obj_sum[has] / obj_cells[has] * weight).sum(), weight.sum().detach()


def rv_loss(outputs: dict[str, Tensor], targets: CellTargets, cfg: LossConfig) -> LossTerms:
    """Loss terms of one batch; ``terms.total(cfg.regression_weight)`` is L."""
    cls_sum, n_cells = focal_loss_sum(outputs["cls_logits"], targets.cls, cfg.focal_gamma)
    reg_sum, n_objects = regression_loss_sum(outputs["box"], outputs["log_sigma"], targets, cfg)
    return LossTerms(cls_sum, n_cells.detach(), reg_sum, n_objects.detach())
