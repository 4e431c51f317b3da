"""Focal loss, Laplace KL on along/cross-track corners, per-object averaging."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from rvmodel.config import LossConfig
from rvmodel.loss import (
    corner_kl,
    focal_loss_sum,
    laplace_kl,
    regression_loss_sum,
    rv_loss,
    scaled_laplace_kl,
    two_part_laplace_kl,
)
from rvmodel.targets import CellTargets, encode_cell_boxes


def test_laplace_kl_matches_numerical_integral() -> None:
    mu1, b1, mu2, b2 = 0.3, 0.1, -0.5, 0.7
    x = np.linspace(-20, 20, 400_001)
    p = np.exp(-np.abs(x - mu1) / b1) / (2 * b1)
    q = np.exp(-np.abs(x - mu2) / b2) / (2 * b2)
    numeric = np.trapz(p * np.log(p / q), x)
    got = float(laplace_kl(torch.tensor(mu1), b1, torch.tensor(mu2), torch.tensor(b2)))
    assert got == pytest.approx(numeric, rel=1e-4)
    assert float(laplace_kl(torch.tensor(1.0), 0.2, torch.tensor(1.0), torch.tensor(0.2))) == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("power", [0.0, 0.5, 1.0])
def test_scaled_laplace_kl_is_the_two_part_definition(power: float) -> None:
    g = torch.Generator().manual_seed(1)
    target = torch.randn(50, 7, 4, 2, generator=g, dtype=torch.float64) * 3
    mu0 = target + torch.randn(50, 7, 4, 2, generator=g, dtype=torch.float64) * 3
    mu0[0, 0, 0, 0] = target[0, 0, 0, 0]  # exactly on the target: both give a zero gradient there
    b0 = torch.exp(torch.randn(50, 7, 1, 2, generator=g, dtype=torch.float64))  # shared by the 4 corners
    w = torch.randn(50, 7, 4, 2, generator=g, dtype=torch.float64)  # an arbitrary upstream gradient
    grads = []
    for fn in (scaled_laplace_kl, two_part_laplace_kl):
        mu, b = mu0.clone().requires_grad_(), b0.clone().requires_grad_()
        value = fn(target, 0.1, mu, b, power)
        (value * w).sum().backward()
        grads.append((value.detach(), mu.grad, b.grad))
    for got, want in zip(grads[0], grads[1], strict=True):
        torch.testing.assert_close(got, want)
    assert float(grads[0][1][0, 0, 0, 0]) == 0.0
    if power == 0.0:  # the plain KL: its true gradient
        assert torch.autograd.gradcheck(lambda m, s: scaled_laplace_kl(target[:3], 0.1, m, s, 0.0),
                                        (mu0[:3].clone().requires_grad_(), b0[:3].clone().requires_grad_()))
    with pytest.raises(RuntimeError, match="target takes no gradient"):
        scaled_laplace_kl(target.clone().requires_grad_(), 0.1, mu0, b0, power).sum().backward()


def test_focal_loss_reduces_to_cross_entropy_and_ignores_empty_cells() -> None:
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 3, 4, 5, generator=g)
    cls = torch.randint(0, 3, (2, 4, 5), generator=g)
    cls[0, 0] = -1
    s, n = focal_loss_sum(logits, cls, gamma=0.0)
    want = F.cross_entropy(logits, cls, ignore_index=-1, reduction="sum")
    torch.testing.assert_close(s, want)
    assert int(n) == 2 * 4 * 5 - 5
    s2, _ = focal_loss_sum(logits, cls, gamma=2.0)
    assert float(s2) < float(s)  # easy cells are down-weighted


def _box(x: float, y: float, yaw: float, steps: int = 7) -> torch.Tensor:
    return torch.tensor([[x, y, 4.0, 2.0, yaw]] * steps, dtype=torch.float64)[None]  # (1, T+1, 5)


def test_corner_kl_is_along_motion_not_heading_and_flip_invariant() -> None:
    cfg = LossConfig()
    gt = _box(0.0, 0.0, 0.0)
    ls = torch.zeros(1, 7, 2, dtype=torch.float64)
    along_y = torch.full((1, 7), math.pi / 2, dtype=torch.float64)  # moving sideways (+y)
    shift_y = corner_kl(_box(0.0, 1.0, 0.0), ls, gt, along_y, cfg)  # error along the motion
    shift_x = corner_kl(_box(1.0, 0.0, 0.0), ls, gt, along_y, cfg)  # error across it
    assert float(shift_y[0, 0, 1]) == pytest.approx(float(laplace_kl(torch.tensor(0.0), 0.1, torch.tensor(0.0), torch.tensor(1.0))))
    assert float(shift_y[0, 0, 0]) > float(shift_y[0, 0, 1])
    torch.testing.assert_close(shift_y.flip(-1), shift_x)
    flipped = corner_kl(_box(0.0, 1.0, math.pi), ls, gt, along_y, cfg)
    torch.testing.assert_close(flipped, shift_y)


def _targets(cells_per_object: list[int], offsets_m: list[float]) -> tuple[CellTargets, torch.Tensor]:
    """Objects at (10 j, 20) with ``cells_per_object`` cells each at the box centre; each
    object's cells predict its box shifted by offsets_m[j] along x. Image 1 x 1 x N."""
    xy, az, obj, gt, pred = [], [], [], [], []
    for j, n in enumerate(cells_per_object):
        box = _box(10.0 * j, 20.0, 0.0)[0]
        for _ in range(n):
            p = torch.tensor([10.0 * j, 20.0], dtype=torch.float64)
            xy.append(p)
            az.append(torch.atan2(p[1], p[0]))
            obj.append(j)
            shifted = box.clone()
            shifted[:, 0] += offsets_m[j]
            pred.append(shifted)
        gt.append(box)
    N = len(obj)
    tg = CellTargets(
        cls=torch.ones(1, 1, N, dtype=torch.long), fg_cell=torch.arange(N),
        fg_object=torch.tensor(obj), fg_xy=torch.stack(xy), fg_azimuth=torch.stack(az),
        obj_boxes=torch.stack(gt), obj_valid=torch.ones(len(gt), 7, dtype=torch.bool),
        obj_along_rad=torch.zeros(len(gt), 7, dtype=torch.float64),
    )
    enc = encode_cell_boxes(torch.stack(pred), tg.fg_xy, tg.fg_azimuth)  # (N, E)
    return tg, enc.T.reshape(1, -1, 1, N).float()


def test_every_object_counts_once_whatever_its_number_of_cells() -> None:
    cfg = LossConfig()
    ls = torch.zeros(1, 14, 1, 3)
    tg_a, enc_a = _targets([1, 1], [0.5, 1.5])
    tg_b, enc_b = _targets([1, 2], [0.5, 1.5])  # the second object seen by two cells
    sa, na = regression_loss_sum(enc_a, ls[..., :2], tg_a, cfg)
    sb, nb = regression_loss_sum(enc_b, ls, tg_b, cfg)
    assert int(na) == int(nb) == 2
    torch.testing.assert_close(sa, sb, rtol=1e-5, atol=1e-5)
    assert float(sa) > 0


def test_along_track_weighted_twice_and_future_steps_by_alpha_t() -> None:
    cfg = LossConfig()
    tg, enc = _targets([1], [1.0])  # error purely along-track (x = direction of motion)
    ls = torch.zeros(1, 14, 1, 1)
    s_at, _ = regression_loss_sum(enc, ls, tg, cfg)
    tg_ct = CellTargets(**{**tg.__dict__, "obj_along_rad": torch.full((1, 7), math.pi / 2, dtype=torch.float64)})
    s_ct, _ = regression_loss_sum(enc, ls, tg_ct, cfg)
    kl = float(laplace_kl(torch.tensor(1.0), 0.1, torch.tensor(0.0), torch.tensor(1.0)))
    kl0 = float(laplace_kl(torch.tensor(0.0), 0.1, torch.tensor(0.0), torch.tensor(1.0)))
    weights = (cfg.alpha_0 + 6 * cfg.alpha_t) / 7
    assert float(s_at) == pytest.approx(weights * (2 * kl + 1 * kl0), rel=1e-4)
    assert float(s_ct) == pytest.approx(weights * (2 * kl0 + 1 * kl), rel=1e-4)


def test_rv_loss_without_objects_is_classification_only_and_differentiable() -> None:
    logits = torch.randn(1, 2, 3, 4, requires_grad=True)
    box = torch.randn(1, 30, 3, 4, requires_grad=True)
    ls = torch.randn(1, 14, 3, 4, requires_grad=True)
    tg = CellTargets(
        cls=torch.zeros(1, 3, 4, dtype=torch.long), fg_cell=torch.zeros(0, dtype=torch.long),
        fg_object=torch.zeros(0, dtype=torch.long), fg_xy=torch.zeros(0, 2), fg_azimuth=torch.zeros(0),
        obj_boxes=torch.zeros(0, 7, 5), obj_valid=torch.zeros(0, 7, dtype=torch.bool),
        obj_along_rad=torch.zeros(0, 7),
    )
    terms = rv_loss({"cls_logits": logits, "box": box, "log_sigma": ls}, tg, LossConfig())
    assert int(terms.n_objects) == 0
    assert int(terms.n_cells) == 12
    loss = terms.total(1.0)
    loss.backward()
    assert box.grad is not None
    assert float(box.grad.abs().sum()) == 0.0
    assert float(logits.grad.abs().sum()) > 0


def _future_error_grads(log_sigma: float, cfg: LossConfig) -> torch.Tensor:
    """Gradient of the regression loss w.r.t. the encoding when only step 3's centre is 2 m off."""
    tg, enc = _targets([1], [0.0])
    enc = enc.clone()
    enc[0, 2 + 4 * 3] += 2.0  # step 3 displaced 2 m along the cell's ray
    enc.requires_grad_(True)
    ls = torch.full((1, 14, 1, 1), log_sigma)
    s, _ = regression_loss_sum(enc, ls, tg, cfg)
    s.backward()
    assert enc.grad is not None
    return enc.grad[0, :, 0, 0]


def test_future_means_get_an_l1_gradient_whatever_sigma_has_learned() -> None:
    # beta-NLL (scale_weight_power = 1): the mean's gradient does not shrink as sigma grows.
    cfg = LossConfig(scale_weight_power=1.0)
    g_small, g_large = _future_error_grads(0.0, cfg), _future_error_grads(math.log(20.0), cfg)
    torch.testing.assert_close(g_small[2 + 4 * 3], g_large[2 + 4 * 3], rtol=1e-4, atol=1e-6)
    # The paper's plain KL: 20x the scale, 1/20 of the gradient.
    plain = LossConfig(scale_weight_power=0.0)
    p_small, p_large = _future_error_grads(0.0, plain), _future_error_grads(math.log(20.0), plain)
    assert float(p_large[2 + 4 * 3]) == pytest.approx(float(p_small[2 + 4 * 3]) / 20, rel=1e-3)


def test_a_future_error_never_moves_the_detection() -> None:
    grads = _future_error_grads(0.0, LossConfig(detach_future_origin=True))
    # size and t = 0 centre / heading: only the (exact, zero-error) t = 0 term, ~0 at its kink
    assert float(grads[:6].abs().max()) < 1e-5
    assert float(grads[2 + 4 * 3].abs()) > 0.01
    coupled = _future_error_grads(0.0, LossConfig(detach_future_origin=False))
    assert float(coupled[2:4].abs().max()) > 0.01  # without the detach the t = 0 centre is pulled


def test_future_steps_from_the_true_origin_judge_the_motion_alone() -> None:
    # The t = 0 centre 1.5 m off along the ray, the motion exact: with the predicted origin
    # every future step is 1.5 m off and its loss pulls the motion head to cancel that error;
    # from the true origin the future steps are exact (only the t = 0 term is left).
    tg, enc = _targets([1], [0.0])
    ls = torch.zeros((1, 14, 1, 1))

    def future_grad(cfg: LossConfig, motion_error_m: float = 0.0) -> tuple[float, torch.Tensor]:
        e = enc.clone()
        e[0, 2] += 1.5
        e[0, 2 + 4 * 3 + 1] += motion_error_m  # step 3's motion off across the ray
        e.requires_grad_(True)
        s, _ = regression_loss_sum(e, ls, tg, cfg)
        s.backward()
        assert e.grad is not None
        return float(s.detach()), e.grad[0, :, 0, 0]

    v_pred, g_pred = future_grad(LossConfig(future_from_true_origin=False))
    v_true, g_true = future_grad(LossConfig(future_from_true_origin=True))
    motion = [2 + 4 * t + a for t in range(1, 7) for a in (0, 1)]
    assert float(g_pred[motion].abs().max()) > 0.01
    assert float(g_true[motion].abs().max()) < 1e-5
    assert v_true < v_pred
    torch.testing.assert_close(g_true[2:4], g_pred[2:4])  # t = 0 learns the same either way
    # A motion error trains the motion alone: the t = 0 centre's gradient is its own term's.
    _, g_err = future_grad(LossConfig(future_from_true_origin=True), motion_error_m=3.0)
    assert float(g_err[2 + 4 * 3 + 1].abs()) > 0.01
    torch.testing.assert_close(g_err[2:4], g_true[2:4])


def test_beta_nll_leaves_the_loss_value_and_the_scale_gradient_of_the_plain_kl() -> None:
    def run(power: float) -> tuple[float, torch.Tensor]:
        tg, enc = _targets([1], [0.0])
        enc = enc.clone()
        enc[0, 2 + 4 * 3] += 2.0
        ls = torch.full((1, 14, 1, 1), math.log(3.0), requires_grad=True)
        s, _ = regression_loss_sum(enc, ls, tg, LossConfig(scale_weight_power=power))
        s.backward()
        assert ls.grad is not None
        return float(s.detach()), ls.grad[0, :, 0, 0]

    v1, g1 = run(1.0)
    v0, g0 = run(0.0)
    assert v1 == pytest.approx(v0, rel=1e-6)
    torch.testing.assert_close(g1, g0)


def _centre_grad(yaw_error_rad: float, disentangle: bool) -> torch.Tensor:
    """d loss / d (x, y) of a 12 m bus predicted 0.8 m behind and 0.3 m beside its true centre."""
    from rvmodel.loss import disentangled_corner_kl

    gt = torch.tensor([[[0.0, 0.0, 12.0, 2.6, 0.0]]], dtype=torch.float64)  # (1, 1, 5)
    pred = torch.tensor([[[0.8, 0.3, 12.0, 2.6, yaw_error_rad]]], dtype=torch.float64, requires_grad=True)
    ls, along = torch.zeros(1, 1, 2, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64)
    cfg = LossConfig()
    if disentangle:
        kl = disentangled_corner_kl(pred, ls, gt, along, cfg)
    else:
        kl = corner_kl(pred, ls, gt, along, cfg)
    kl.sum().backward()
    assert pred.grad is not None
    return pred.grad[0, 0, :2]


def test_disentangled_corners_keep_the_centre_gradient_when_the_heading_is_wrong() -> None:
    # Entangled, a 0.1 rad heading error moves the bus's corners by 0.6 m across track in
    # opposite directions, which cancels the L1 corner gradient of the 0.3 m cross-track
    # centre error; disentangled, the centre is judged with the true size and heading.
    right = _centre_grad(0.0, disentangle=False)
    wrong = _centre_grad(0.1, disentangle=False)
    assert float(right[1]) > 0.4
    assert float(wrong[1]) < 0.1 * float(right[1])
    for yaw_error in (0.0, 0.1, 0.3):
        g = _centre_grad(yaw_error, disentangle=True)
        torch.testing.assert_close(g, _centre_grad(0.0, disentangle=True))
        assert float(g[0]) > 0
        assert float(g[1]) > 0


def test_disentangled_corners_are_the_plain_loss_when_only_one_group_is_wrong() -> None:
    # The disentangled value of a box wrong only in its centre: one group carries the whole
    # centre error, the other two are exact (their KL is the floor of a perfect box).
    from rvmodel.loss import disentangled_corner_kl

    cfg = LossConfig()
    gt = _box(0.0, 0.0, 0.3)
    pred = _box(0.7, -0.2, 0.3)
    ls, along = torch.zeros(1, 7, 2, dtype=torch.float64), torch.zeros(1, 7, dtype=torch.float64)
    dis = disentangled_corner_kl(pred, ls, gt, along, cfg)
    plain, floor = corner_kl(pred, ls, gt, along, cfg), corner_kl(gt, ls, gt, along, cfg)
    torch.testing.assert_close(dis, (plain + 2 * floor) / 3)


def test_encoding_l1_adds_the_l1_of_the_t0_encoding_per_object() -> None:
    # Two objects, one cell each, predicted 0.5 m and 1.5 m off along x; cell azimuths are
    # atan2(20, 10 j), so the x error splits into the ray frame's radial / tangential parts.
    ls = torch.zeros(1, 14, 1, 2)
    tg, enc = _targets([1, 1], [0.5, 1.5])
    plain, n = regression_loss_sum(enc, ls, tg, LossConfig())
    with_l1, n2 = regression_loss_sum(enc, ls, tg, LossConfig(encoding_l1=0.5))
    assert int(n) == int(n2) == 2
    az = tg.fg_azimuth
    l1 = (torch.tensor([0.5, 1.5], dtype=torch.float64) * (az.cos().abs() + az.sin().abs())).sum()  # |R(-az) (e, 0)|_1
    torch.testing.assert_close(with_l1 - plain, 0.5 * l1, rtol=1e-4, atol=1e-5)
    exact, true_enc = _targets([1, 1], [0.0, 0.0])  # true encodings: the term vanishes
    s0, _ = regression_loss_sum(true_enc, ls, exact, LossConfig())
    s1, _ = regression_loss_sum(true_enc, ls, exact, LossConfig(encoding_l1=2.0))
    torch.testing.assert_close(s0, s1, rtol=1e-5, atol=1e-5)
