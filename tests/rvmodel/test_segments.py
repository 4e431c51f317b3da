"""Row segments (rvmodel.segments): where runs start, what a cell learns of its run, and the
model options that use them."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import torch

from rvmodel.config import TrainConfig
from rvmodel.data import collate
from rvmodel.model import RVFuseNet, input_channels
from rvmodel.segments import row_segments, segment_geometry, segment_mean
from tests.rvmodel.samples import make_sample

TINY = Path(__file__).resolve().parents[2] / "pipelines" / "configs" / "train-tiny.toml"


def _row(points_xy: list[tuple[float, float] | None]) -> tuple[torch.Tensor, torch.Tensor]:
    """One image of one row from BEV points (None = empty cell): features (1, 6, 1, W), valid."""
    W = len(points_xy)
    f = torch.zeros(1, 6, 1, W, dtype=torch.float64)
    valid = torch.zeros(1, 1, W, dtype=torch.bool)
    for j, p in enumerate(points_xy):
        if p is None:
            continue
        f[0, 0, 0, j] = math.hypot(*p)  # range (elevation 0: horizontal)
        f[0, 1, 0, j] = math.atan2(p[1], p[0])
        valid[0, 0, j] = True
    return f, valid


def test_runs_break_at_jumps_and_empty_cells() -> None:
    # a wall at y = 10 (points 0.2 m apart), a jump to y = 20, an empty cell, one more point
    pts: list[tuple[float, float] | None] = [(-0.4, 10.0), (-0.2, 10.0), (0.0, 10.0), (0.2, 10.0),
                                             (0.4, 20.0), (0.6, 20.0), None, (0.8, 20.0)]
    f, v = _row(pts)
    keys = row_segments(f, v)[0, 0].tolist()
    assert keys[:4] == [keys[0]] * 4
    assert keys[4] == keys[5] != keys[3]
    assert len({keys[5], keys[6], keys[7]}) == 3  # the empty cell splits the far wall


def test_geometry_points_to_the_run_mean_and_ends_in_the_ray_frame() -> None:
    pts: list[tuple[float, float] | None] = [(-0.4, 10.0), (-0.2, 10.0), (0.0, 10.0), (0.2, 10.0), (0.4, 10.0)]
    f, v = _row(pts)
    g = segment_geometry(f, v, row_segments(f, v))[0, :, 0]  # (6, W)
    j = 0  # the cell at (-0.4, 10): mean (0, 10), first itself, last (0.4, 10)
    az = math.atan2(10.0, -0.4)
    for (dx, dy), ch in (((0.4, 0.0), 0), ((0.0, 0.0), 2), ((0.8, 0.0), 4)):
        radial = math.cos(az) * dx + math.sin(az) * dy
        tangential = -math.sin(az) * dx + math.cos(az) * dy
        assert abs(float(g[ch, j]) - radial) < 1e-9
        assert abs(float(g[ch + 1, j]) - tangential) < 1e-9
    assert abs(float(g[0, 2])) < 1e-9  # the middle cell is the mean
    assert abs(float(g[1, 2])) < 1e-9


def test_segment_mean_stays_inside_a_run_and_ignores_empty_cells() -> None:
    pts: list[tuple[float, float] | None] = [(0.0, 10.0), (0.2, 10.0), (0.4, 30.0), None]
    f, v = _row(pts)
    x = torch.tensor([[[[1.0, 3.0, 7.0, 100.0]]]], dtype=torch.float64)  # (1, 1, 1, W)
    m = segment_mean(x, row_segments(f, v), v)[0, 0, 0].tolist()
    assert m == [2.0, 2.0, 7.0, 0.0]


def test_segment_options_change_inputs_and_keep_output_shapes() -> None:
    cfg = replace(TrainConfig.from_toml(TINY).model, segment_inputs=False, segment_pool=False)
    batch = collate([make_sample(0), make_sample(1, num_objects=3)])
    shapes = None
    for si, sp in ((False, False), (True, False), (False, True), (True, True)):
        c = replace(cfg, segment_inputs=si, segment_pool=sp)
        assert input_channels(c) == input_channels(cfg) + 6 * si
        torch.manual_seed(0)
        out = RVFuseNet(c)(batch)
        got = {k: tuple(t.shape) for k, t in out.items()}
        shapes = shapes or got
        assert got == shapes
        loss = sum(t.float().square().mean() for t in out.values())
        loss.backward()  # every option is differentiable end to end
