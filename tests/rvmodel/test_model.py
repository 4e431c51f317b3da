"""RV-FuseNet: shapes per fusion, gathers (values and gradients), overfitting a few samples."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from rvdata.errors import ConfigError
from rvmodel.config import FUSIONS, TrainConfig
from rvmodel.data import collate
from rvmodel.loss import rv_loss
from rvmodel.model import RVFuseNet, gather_cells, measured_velocity, sensor_to_ray
from rvmodel.segments import row_segments
from rvmodel.targets import build_targets, decode_cell_boxes
from tests.rvmodel.samples import make_sample

TINY = Path(__file__).resolve().parents[2] / "pipelines" / "configs" / "train-tiny.toml"


@pytest.fixture(scope="module")
def tiny() -> TrainConfig:
    return TrainConfig.from_toml(TINY)


@pytest.fixture(scope="module")
def batch() -> dict:
    return collate([make_sample(0), make_sample(1, num_objects=3)])


def _model(cfg: TrainConfig, fusion: str) -> RVFuseNet:
    torch.manual_seed(0)
    return RVFuseNet(cfg.with_overrides(fusion=fusion).model)


def test_gather_cells_moves_values_and_marks_misses() -> None:
    src = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(1, 2, 3, 4)  # (B, D, H, W)
    index = torch.full((1, 3, 4), -1, dtype=torch.int32)
    index[0, 0, 0] = 11  # cell (0, 0) <- source cell (2, 3)
    index[0, 1, 2] = 0
    out, hit = gather_cells(src, index)
    assert out[0, :, 0, 0].tolist() == [11.0, 23.0]
    assert out[0, :, 1, 2].tolist() == [0.0, 12.0]
    assert hit.sum() == 2
    assert out.abs().sum() == 11 + 23 + 12


@pytest.mark.parametrize("fusion", FUSIONS)
def test_output_shapes(tiny: TrainConfig, batch: dict, fusion: str) -> None:
    out = _model(tiny, fusion)(batch)
    B, H, W = 2, *batch["valid"].shape[-2:]
    assert out["cls_logits"].shape == (B, 2, H, W)
    assert out["box"].shape == (B, 2 + 4 * 7, H, W)
    assert out["log_sigma"].shape == (B, 14, H, W)
    assert all(torch.isfinite(v).all() for v in out.values())


@pytest.mark.parametrize("fusion", FUSIONS)
def test_oldest_sweep_reaches_the_output_only_through_the_gathers(
        tiny: TrainConfig, batch: dict, fusion: str) -> None:
    model = _model(tiny, fusion)
    index_key = "warp_index" if fusion == "incremental" else "current_index"

    def grad_of_oldest(cut: bool) -> torch.Tensor:
        b = dict(batch)
        b["features"] = batch["features"].clone().requires_grad_(True)
        if cut:
            b[index_key] = torch.full_like(batch[index_key], -1)
        out = model(b)
        sum(v.sum() for v in out.values()).backward()  # cls head starts at zero
        return b["features"].grad[:, 0]

    assert grad_of_oldest(cut=False).abs().sum() > 0
    assert grad_of_oldest(cut=True).abs().sum() == 0


@pytest.mark.parametrize("fusion", FUSIONS)
def test_each_fusion_reads_only_its_own_index_maps(tiny: TrainConfig, batch: dict, fusion: str) -> None:
    # the paper's fusions: without direct_offsets and the motion prior (which read the current maps)
    model = _model(replace(tiny, model=replace(tiny.model, direct_offsets=False, motion_prior=False)), fusion).eval()
    unused = "current_index" if fusion == "incremental" else "warp_index"
    used = "warp_index" if fusion == "incremental" else "current_index"
    ref = model(batch)["box"]
    torch.testing.assert_close(model({**batch, unused: torch.full_like(batch[unused], -1)})["box"], ref)
    assert not torch.allclose(model({**batch, used: torch.full_like(batch[used], -1)})["box"], ref)


def test_direct_offsets_give_incremental_fusion_the_current_offsets(tiny: TrainConfig, batch: dict) -> None:
    cfg = replace(tiny.model, direct_offsets=True)
    torch.manual_seed(0)
    model = RVFuseNet(cfg).eval()
    K = cfg.num_sweeps
    assert model.fusion.out_channels == cfg.encoder_channels + 4 * (K - 1)
    ref = model(batch)["box"]
    moved = {**batch, "current_offset": batch["current_offset"] + 1.0}
    assert not torch.allclose(model(moved)["box"], ref)  # read now (without: test above)
    plain = {**batch, "current_index": torch.full_like(batch["current_index"], -1)}
    assert not torch.allclose(model(plain)["box"], ref)  # the hit channels too


@pytest.mark.parametrize("fusion", FUSIONS)
def test_motion_skip_adds_a_forecast_linear_in_the_offsets(tiny: TrainConfig, batch: dict, fusion: str) -> None:
    cfg = replace(tiny.model, motion_skip=True, heading_frame="ray", motion_frame="ray")
    torch.manual_seed(0)
    with_skip = RVFuseNet(cfg).eval()
    torch.manual_seed(0)
    without = RVFuseNet(replace(cfg, motion_skip=False)).eval()
    without.load_state_dict(with_skip.state_dict(), strict=False)
    with torch.no_grad():  # zero at start: the model without the path
        torch.testing.assert_close(with_skip(batch)["box"], without(batch)["box"])
        w = with_skip.motion_skip.weight  # (2T, 4 (K-1) x 2, 1, 1)
        w.normal_()
    assert w.shape[:2] == (2 * cfg.future_steps, 4 * (cfg.num_sweeps - 1) * 2)
    moved = {**batch, "current_offset": batch["current_offset"] * 3.0}
    with torch.no_grad():
        outs = [with_skip(b)["box"] - without(b)["box"] for b in (batch, moved)]
    motion = [2 + 4 * t + a for t in range(1, cfg.future_steps + 1) for a in (0, 1)]
    rest = [c for c in range(outs[0].shape[1]) if c not in motion]
    assert float(outs[0][:, rest].abs().max()) == 0.0  # only the future motion channels
    # the hit part is unchanged: the difference of the two is linear in the offsets (x 3 - x 1)
    hit_only = {**batch, "current_offset": torch.zeros_like(batch["current_offset"])}
    with torch.no_grad():
        base = with_skip(hit_only)["box"] - without(hit_only)["box"]
    torch.testing.assert_close((outs[1] - base)[:, motion], 3.0 * (outs[0] - base)[:, motion], rtol=1e-4, atol=1e-4)
    assert float((outs[0] - base)[:, motion].abs().max()) > 0  # the offsets are read


def test_measured_velocity_from_the_offsets_into_current() -> None:
    """One row of 4 cells, K = 4 sweeps 0.3, 0.2 and 0.1 s before the current one: cells 0-2
    form one segment, cell 3 another; cell 1 has no hit, cell 2 an implausible sweep, cell 0 a
    sweep that disagrees with the other two."""
    v_true = torch.tensor([3.0, -1.5])  # m/s, ray frame (radial, tangential)
    dt = torch.tensor([0.3, 0.2, 0.1])
    ts = torch.tensor([[0, 100_000, 200_000, 300_000]], dtype=torch.int64)
    off = torch.zeros(1, 3, 3, 1, 4)
    off[0, :, :2] = (-v_true[None, :] * dt[:, None])[..., None, None]  # every sweep, every cell
    index = torch.zeros(1, 3, 1, 4, dtype=torch.int64)
    index[0, :, 0, 1] = -1  # cell 1: no sweep hit
    off[0, 0, 0, 0, 2] = 30.0  # cell 2, oldest sweep: 100 m/s implied (a background point)
    index[0, :, 0, 3] = -1  # cell 3: alone in its segment, no hit
    batch = {"sweep_timestamps_us": ts, "current_index": index, "current_offset": off,
             "valid": torch.ones(1, 4, 1, 4, dtype=torch.bool)}
    keys = torch.tensor([[[0, 0, 0, 3]]])
    v = measured_velocity(batch, keys, max_mps=40.0)  # (1, 2, 1, 4)
    for cell in (0, 1, 2):  # measured; cell 1 from its segment; cell 2 from its plausible sweeps
        torch.testing.assert_close(v[0, :, 0, cell], v_true)
    assert v[0, :, 0, 3].abs().max() == 0.0  # nothing measured, nothing in its segment
    plain = measured_velocity(batch, None, max_mps=40.0)
    assert plain[0, :, 0, 1].abs().max() == 0.0  # without segments a cell without hits stands still
    torch.testing.assert_close(plain[0, :, 0, 0], v_true)
    off[0, 1, 0, 0, 0] -= 2.0  # cell 0, middle sweep: 10 m/s more, under the 40 m/s limit
    mean_of_all = v_true + torch.tensor([10.0 / 3, 0.0])
    torch.testing.assert_close(measured_velocity(batch, None, max_mps=40.0)[0, :, 0, 0], mean_of_all)
    torch.testing.assert_close(measured_velocity(batch, None, max_mps=40.0, agree_mps=4.0)[0, :, 0, 0], v_true)


def _crossing_batch(vy: float, dt: float = 0.1) -> tuple[dict, torch.Tensor]:
    """K = 2 sweeps of one row: a wall of 4 points at x = 10 m, y = -0.3..0.3 now, moving along
    +y (across the rays) at vy m/s; sweep 0 is dt s earlier. Current cells 0-2 hit the past
    points that lie on their rays (the same surface, so the offsets are 0); cell 3 no hit."""
    W = 4
    f = torch.zeros(1, 2, 6, 1, W)
    now = [(10.0, -0.3 + 0.2 * j) for j in range(W)]
    then = [(x, y - vy * dt) for x, y in now]
    for k, pts in ((0, then), (1, now)):
        for j, (x, y) in enumerate(pts):
            r, az = math.hypot(x, y), math.atan2(y, x)
            f[0, k, 0, 0, j], f[0, k, 1, 0, j] = r, az  # own frame (ego at rest: the same)
            f[0, k, 3, 0, j], f[0, k, 4, 0, j] = r, az  # current frame
    shift = round(vy * dt / 0.2)  # the past cell on the same ray
    index = torch.full((1, 1, 1, W), -1, dtype=torch.int64)
    for j in range(W):
        if 0 <= j + shift < W:
            index[0, 0, 0, j] = j + shift
    batch = {"features": f, "valid": torch.ones(1, 2, 1, W, dtype=torch.bool),
             "sweep_timestamps_us": torch.tensor([[0, int(dt * 1e6)]]), "current_index": index,
             "current_offset": torch.zeros(1, 1, 3, 1, W)}
    return batch, row_segments(f[:, -1], batch["valid"][:, -1])


def test_tracked_prior_sees_motion_across_the_rays() -> None:
    """The offsets of a surface moving along itself are 0 (one ray pairs two points of the
    same wall): mean and median measure nothing; tracking the segment's centroid does."""
    batch, keys = _crossing_batch(vy=2.0)
    for estimator in ("mean", "median"):
        v = measured_velocity(batch, keys, 40.0, pool=True, estimator=estimator)
        assert float(v.abs().max()) == 0.0
    v = measured_velocity(batch, keys, 40.0, pool=True, estimator="track")  # (1, 2, 1, 4)
    az = batch["features"][0, -1, 1, 0]
    torch.testing.assert_close(v[0, 0, 0], torch.zeros(4))  # radial: the offsets' median
    # +y in the ray frame of each hit cell (0-2), the segment's median of those for every cell
    torch.testing.assert_close(v[0, 1, 0], (2.0 * torch.cos(az[:3])).median().expand(4))
    torch.testing.assert_close(measured_velocity(batch, keys, 40.0, pool=True, estimator="track",
                                                 track_agree_mps=2.0), v)  # radially they agree
    # the offsets say the wall recedes at 10 m/s, its centroid did not: with track_agree_mps
    # the tracked samples disagree along the ray (10 > 2 m/s) and are dropped
    batch["current_offset"][0, 0, 0] = -1.0
    torch.testing.assert_close(measured_velocity(batch, keys, 40.0, pool=True, estimator="track")[0, 1, 0],
                               v[0, 1, 0])  # without the check: the same tangential
    checked = measured_velocity(batch, keys, 40.0, pool=True, estimator="track", track_agree_mps=2.0)
    torch.testing.assert_close(checked[0, 0, 0], torch.full((4,), 10.0))
    assert float(checked[0, 1].abs().max()) == 0.0
    fast, fast_keys = _crossing_batch(vy=60.0, dt=0.01)  # 60 m/s: above the limit, ignored
    assert float(measured_velocity(fast, fast_keys, 40.0, pool=True, estimator="track").abs().max()) == 0.0
    with pytest.raises(ConfigError, match="motion_prior_estimator"):
        measured_velocity(batch, keys, 40.0, estimator="mode")


@pytest.mark.parametrize(("gate", "segment_pool"), [(False, True), (True, True), (False, False)])
def test_motion_prior_starts_the_forecast_at_constant_velocity(tiny: TrainConfig, batch: dict, gate: bool,
                                                              segment_pool: bool) -> None:
    """Without segment_pool the model still cuts the row segments the pooled prior needs."""
    cfg = replace(tiny.model, motion_prior=True, motion_prior_gate=gate, segment_pool=segment_pool)
    torch.manual_seed(0)
    model = RVFuseNet(cfg).eval()
    torch.manual_seed(0)
    plain = RVFuseNet(replace(cfg, motion_prior=False)).eval()
    plain.load_state_dict(model.state_dict(), strict=False)  # all but the gate
    with torch.no_grad():
        diff = model(batch)["box"] - plain(batch)["box"]
    keys = row_segments(batch["features"][:, -1], batch["valid"][:, -1])
    vel = measured_velocity(batch, keys, cfg.motion_prior_max_mps, cfg.motion_prior_agree_mps, pool=cfg.motion_prior_pool,
                            estimator=cfg.motion_prior_estimator, track_agree_mps=cfg.motion_prior_track_agree_mps)
    assert cfg.motion_prior_estimator == "track"  # the recipe's
    opening = torch.sigmoid(torch.tensor(3.0)) if gate else torch.tensor(1.0)  # the gate starts open
    for t in range(1, cfg.future_steps + 1):  # c_t - c_0 gains v * 0.5 t s, ray frame
        torch.testing.assert_close(diff[:, 2 + 4 * t: 4 + 4 * t], vel * 0.5 * t * opening, rtol=1e-5, atol=1e-5)
    motion = {2 + 4 * t + a for t in range(1, cfg.future_steps + 1) for a in (0, 1)}
    others = [c for c in range(diff.shape[1]) if c not in motion]
    assert float(diff[:, others].abs().max()) == 0.0
    assert float(vel.abs().max()) > 0.0


def test_width_must_fit_the_scales(tiny: TrainConfig, batch: dict) -> None:
    bad = {k: v[..., :126] if k in ("features", "valid") else v for k, v in batch.items()}
    with pytest.raises(ConfigError, match="not a multiple of 4"):
        _model(tiny, "early")(bad)


@pytest.mark.parametrize("fusion", FUSIONS)
def test_bf16_autocast_forward_and_backward(tiny: TrainConfig, batch: dict, fusion: str) -> None:
    """The mixed-precision path of training (bf16 on CUDA), exercised with CPU autocast."""
    model = _model(tiny, fusion)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch)
    assert out["box"].dtype == torch.bfloat16
    loss = rv_loss(out, build_targets(batch), tiny.loss).total(1.0)
    assert loss.dtype == torch.float32
    assert torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_sensor_frame_head_decodes_to_its_own_angles_and_motion() -> None:
    """sensor_to_ray: what the head says in the sensor's axes is what the decode returns."""
    torch.manual_seed(0)
    B, H, W = 2, 3, 4
    box = torch.randn(B, 2 + 4 * 7, H, W)
    azimuth = torch.rand(B, H, W) * 6.0 - 3.0
    out = sensor_to_ray(box, azimuth, heading=True, motion=True)
    enc, raw = (t.permute(0, 2, 3, 1).reshape(B * H * W, -1) for t in (out, box))
    dec = decode_cell_boxes(enc, torch.zeros(len(enc), 2), azimuth.reshape(-1))
    head_yaw = 0.5 * torch.atan2(raw[:, 5::4], raw[:, 4::4])  # (N, 7) sensor frame
    dyaw = torch.remainder(dec[..., 4] - head_yaw + math.pi / 2, math.pi) - math.pi / 2
    assert dyaw.abs().max() < 1e-5
    head_motion = raw[:, 2:].reshape(-1, 7, 4)[:, 1:, :2]
    assert torch.allclose(dec[:, 1:, :2] - dec[:, :1, :2], head_motion, atol=1e-5)
    assert torch.equal(out[:, :4], box[:, :4])  # size and the t = 0 centre offset untouched
    only_heading = sensor_to_ray(box, azimuth, heading=True, motion=False)
    assert torch.equal(only_heading[:, 6:8], box[:, 6:8])  # t = 1 motion left ray-relative
    assert not torch.allclose(only_heading[:, 4:6], box[:, 4:6])


def test_sensor_heading_starts_along_the_sensor_forward_axis(tiny: TrainConfig, batch: dict) -> None:
    from rvmodel.targets import cell_predictions

    torch.manual_seed(0)
    model = RVFuseNet(replace(tiny.model, heading_frame="sensor")).eval()
    with torch.no_grad():
        pred = cell_predictions(model(batch), batch["features"][:, -1], batch["valid"][:, -1])[0]
    yaw = pred.boxes[:, :, 4]
    assert torch.allclose(torch.remainder(yaw, math.pi), torch.full_like(yaw, math.pi / 2), atol=0.02)
    with pytest.raises(ConfigError, match="heading_frame"):
        replace(tiny.model, heading_frame="world")
