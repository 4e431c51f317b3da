"""Row segments and surface components (rvmodel.segments): where runs start, which rows join,
what a cell learns of its run and its component, and the model options that use them."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from rvmodel.config import TrainConfig
from rvmodel.data import collate
from rvmodel.model import RVFuseNet, input_channels
from rvmodel.segments import (
    component_geometry,
    row_segments,
    segment_centroids,
    segment_geometry,
    segment_mean,
    segment_median,
    surface_components,
)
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


def test_segment_median_matches_numpy_per_segment_and_axis() -> None:
    """Random samples (N = 2 images, S = 3 per cell, D = 2 axes) in random segments, some
    samples masked out: every cell gets its segment's numpy median of the kept samples."""
    g = torch.Generator().manual_seed(0)
    N, S, D, H, W = 2, 3, 2, 3, 5
    x = torch.randn(N, S, D, H, W, generator=g, dtype=torch.float64)
    weight = torch.rand(N, S, H, W, generator=g) > 0.4
    weight[1, :, 2] = False  # image 1, row 2: no sample at all
    keys = (torch.arange(N * H).reshape(N, H, 1) * W + torch.randint(0, 2, (N, H, W), generator=g))
    med = segment_median(x, weight, keys).numpy()
    xs, ws, ks = x.numpy(), weight.numpy(), keys.numpy()
    checked = 0
    for n in range(N):
        for r in range(H):
            for c in range(W):
                same = ks[n] == ks[n, r, c]  # (H, W) the cell's segment
                for d in range(D):
                    kept = xs[n, :, d][ws[n] & same[None]]
                    want = np.median(kept) if len(kept) else 0.0
                    assert med[n, d, r, c] == pytest.approx(want, abs=1e-12)
                    checked += len(kept) > 0
    assert checked > N * H * W  # most cells had samples; row 2 of image 1 had none
    assert np.all(med[1, :, 2] == 0.0)


def test_segment_centroids_are_in_the_current_frame() -> None:
    """The centroid uses range_current_m / azimuth_current_rad (channels 3, 4), not the sweep's
    own range and azimuth; the segments are cut in the sweep's own image."""
    f, v = _row([(10.0, -0.2), (10.0, 0.0), (10.0, 0.2), (30.0, 5.0)])
    moved = [(12.0, 1.0), (12.0, 1.2), (12.0, 1.4), (31.0, 6.0)]  # the points in the current frame
    for j, (x, y) in enumerate(moved):
        f[0, 3, 0, j], f[0, 4, 0, j] = math.hypot(x, y), math.atan2(y, x)
    cen = segment_centroids(f, v)[0, 0]  # (W, 2)
    for j in range(3):
        torch.testing.assert_close(cen[j], torch.tensor([12.0, 1.2], dtype=torch.float64))
    torch.testing.assert_close(cen[3], torch.tensor([31.0, 6.0], dtype=torch.float64))


OPTIONS: tuple[tuple[dict[str, object], int], ...] = (  # (ModelConfig overrides, extra input channels)
    ({}, 0), ({"segment_inputs": True}, 6), ({"segment_pool": True}, 0),
    ({"segment_inputs": True, "segment_pool": True}, 6), ({"component_inputs": True}, 8),
    ({"component_inputs": True, "segment_pool": True, "component_pool": True}, 8),
    ({"anchor": "segment"}, 0), ({"anchor": "component", "segment_pool": True}, 0),
)


def test_segment_and_component_options_change_inputs_and_keep_output_shapes() -> None:
    cfg = replace(TrainConfig.from_toml(TINY).model, segment_inputs=False, segment_pool=False)
    batch = collate([make_sample(0), make_sample(1, num_objects=3)])
    shapes = None
    for options, extra in OPTIONS:
        c = replace(cfg, **options)  # type: ignore[arg-type]
        assert input_channels(c) == input_channels(cfg) + extra
        torch.manual_seed(0)
        out = RVFuseNet(c)(batch)
        got = {k: tuple(t.shape) for k, t in out.items()}
        shapes = shapes or got
        assert got == shapes
        assert all(torch.isfinite(t).all() for t in out.values())
        sum(t.float().square().mean() for t in out.values()).backward()  # differentiable end to end


def _image(points: dict[tuple[int, int], tuple[float, float, float]], H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(row, col) -> (x, y, z) points: features (1, 6, H, W) (range, azimuth, elevation), valid."""
    f = torch.zeros(1, 6, H, W, dtype=torch.float64)
    valid = torch.zeros(1, H, W, dtype=torch.bool)
    for (h, w), (x, y, z) in points.items():
        r = math.sqrt(x * x + y * y + z * z)
        f[0, 0, h, w], f[0, 1, h, w], f[0, 5, h, w] = r, math.atan2(y, x), math.asin(z / r)
        valid[0, h, w] = True
    return f, valid


def _wall_and_ground() -> tuple[torch.Tensor, torch.Tensor]:
    # rows 0-2: the back of a vehicle at y = 10 m, x = -0.4..0.4, z = 0.2 / 0.6 / 1.0 (row 0 lowest);
    # row 3 of the image holds ground points at y = 6 m (z = -1.8), below and 4 m in front of it
    pts = {}
    for h, z in enumerate((0.2, 0.6, 1.0)):
        for w, x in enumerate((-0.4, -0.2, 0.0, 0.2, 0.4)):
            pts[(h + 1, w)] = (x, 10.0, z)
    for w, x in enumerate((-0.4, -0.2, 0.0, 0.2, 0.4)):
        pts[(0, w)] = (x, 6.0, -1.8)
    return _image(pts, 4, 6)


def test_components_join_a_steep_surface_across_rows_but_not_the_ground() -> None:
    f, v = _wall_and_ground()
    keys = surface_components(f, v, row_segments(f, v))[0]
    wall = {int(keys[h, w]) for h in (1, 2, 3) for w in range(5)}
    ground = {int(keys[0, w]) for w in range(5)}
    assert len(wall) == 1
    assert len(ground) == 1
    assert wall != ground
    # one iteration joins only neighbouring rows' runs: rows 1 and 3 still differ
    k1 = surface_components(f, v, row_segments(f, v), iterations=1)[0]
    assert int(k1[1, 0]) == int(k1[2, 0])
    assert int(k1[3, 0]) != int(k1[1, 0])


def test_component_geometry_by_hand() -> None:
    f, v = _wall_and_ground()
    g = component_geometry(f, v, surface_components(f, v, row_segments(f, v)))[0]  # (8, H, W)
    h, w = 1, 0  # the wall's lowest-left cell at (-0.4, 10, 0.2); its component's mean (0, 10)
    az = math.atan2(10.0, -0.4)
    assert abs(float(g[0, h, w]) - (math.cos(az) * 0.4)) < 1e-9  # radial offset to the mean
    assert abs(float(g[1, h, w]) - (-math.sin(az) * 0.4)) < 1e-9  # tangential
    assert abs(float(g[2, h, w]) - 0.8) < 1e-9  # visible height 1.0 - 0.2
    assert abs(float(g[3, h, w]) - 1.0) < 1e-9  # top
    assert float(g[4, h, w]) == 3.0  # rows spanned
    assert abs(float(g[5, h, w])) < 1e-9  # no radial extent: a flat back
    assert abs(float(g[6, h, w]) - 0.8) < 1e-9  # tangential extent (its bearing is +y)
    assert abs(float(g[7, h, w]) - math.log(15)) < 1e-9
    assert abs(float(g[2, 0, 0])) < 1e-9
    assert float(g[4, 0, 0]) == 1.0
    assert torch.all(g[:, :, 5] == 0)  # empty column


def test_components_match_connected_components_on_a_synthetic_sweep() -> None:
    sample = make_sample(3, num_objects=4)
    f = torch.as_tensor(sample["features"][-1:]).double()  # (1, 6, H, W) current sweep
    v = torch.as_tensor(sample["valid"][-1:])
    H, W = v.shape[1:]
    keys = surface_components(f, v, row_segments(f, v), iterations=64)[0].numpy()
    # the same links, solved exactly
    rk = row_segments(f, v)[0].numpy()
    r, el = f[0, 0].numpy(), f[0, 5].numpy()
    p = np.stack((r * np.cos(el) * np.cos(f[0, 1].numpy()), r * np.cos(el) * np.sin(f[0, 1].numpy())), -1)
    z = r * np.sin(el)
    vv = v[0].numpy()
    idx = np.arange(H * W).reshape(H, W)
    d = np.linalg.norm(p[1:] - p[:-1], axis=-1)
    ok = vv[1:] & vv[:-1] & (d <= np.minimum(np.maximum(0.6, 0.03 * r[1:]), np.maximum(0.3, 0.7 * np.abs(z[1:] - z[:-1]))))
    same_run = rk[:, 1:] == rk[:, :-1]
    a = np.concatenate((idx[1:][ok], idx[:, 1:][same_run]))
    b = np.concatenate((idx[:-1][ok], idx[:, :-1][same_run]))
    _, lab = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(H * W, H * W)), directed=False)
    lab = lab.reshape(H, W)
    pairs = {(int(x), int(y)) for x, y in zip(keys[vv], lab[vv], strict=True)}
    assert len(pairs) == len({x for x, _ in pairs}) == len({y for _, y in pairs})  # a bijection
    assert len(pairs) < vv.sum()  # some rows joined


def test_gently_sloping_rows_stay_apart_steep_ones_join() -> None:
    # two rows 0.5 m apart in the ground plane: 0.05 m of height between them is ground, 1 m a wall
    for dz, joined in ((0.05, False), (1.0, True)):
        pts = {(h, w): (x, 10.0 + 0.5 * h * (dz < 0.5), -1.8 + dz * h)
               for h in (0, 1) for w, x in enumerate((-0.2, 0.0, 0.2))}
        f, v = _image(pts, 2, 3)
        keys = surface_components(f, v, row_segments(f, v))[0]
        assert (int(keys[0, 0]) == int(keys[1, 0])) is joined
        # without the steepness test (any slope joins within the row gap limit) the ground joins too
        loose = surface_components(f, v, row_segments(f, v), min_vertical_m=0.6)[0]
        assert int(loose[0, 0]) == int(loose[1, 0])


def test_anchored_centres_start_at_the_segment_or_component_mean() -> None:
    from rvmodel.targets import cell_geometry, decode_cell_boxes

    base = TrainConfig.from_toml(TINY).model
    batch = collate([make_sample(2, num_objects=3)])
    f, v = batch["features"][:, -1], batch["valid"][:, -1]
    keys = row_segments(f, v)
    for anchor, geo in (("segment", segment_geometry(f, v, keys)),
                        ("component", component_geometry(f, v, surface_components(f, v, keys)))):
        model = RVFuseNet(replace(base, anchor=anchor))  # type: ignore[arg-type]
        torch.nn.init.zeros_(model.box_head.weight)  # the head outputs its bias: offset 0 + anchor
        with torch.no_grad():
            box = model(batch)["box"]
        assert torch.allclose(box[:, 2:4], geo[:, :2].to(box.dtype), atol=1e-5)
        # decoded: every valid cell's t = 0 centre is the mean point of its segment / component
        xy, az = cell_geometry(f)
        cell = torch.nonzero(v[0].reshape(-1)).squeeze(1)
        enc = box[0].flatten(1)[:, cell].T
        centre = decode_cell_boxes(enc, xy[0].reshape(-1, 2)[cell], az[0].reshape(-1)[cell])[:, 0, :2]
        k = (keys if anchor == "segment" else surface_components(f, v, keys))[0].reshape(-1)[cell]
        for key in k.unique()[:20]:
            pts = xy[0].reshape(-1, 2)[cell][k == key]
            assert torch.allclose(centre[k == key], pts.mean(0).expand_as(pts).to(centre.dtype), atol=1e-4)


def test_a_bad_anchor_is_a_config_error() -> None:
    from rvdata.errors import ConfigError

    with pytest.raises(ConfigError, match=r"model\.anchor"):
        replace(TrainConfig.from_toml(TINY).model, anchor="centroid")  # type: ignore[arg-type]
