"""rvdata.projection: hand-computed cases, tie and seam rules, degenerate inputs, and
bit-for-bit agreement with a straightforward reference implementation of DESIGN.md."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rvdata.projection import beam_rows, project, project_coords, project_winners, spherical
from rvdata.sensors import HDL32E as HDL32E_PROFILE
from rvdata.sensors import LIDAR64, SensorSpec

HDL32E = dataclasses.replace(HDL32E_PROFILE, width=1024)  # the hand-computed cells are for W = 1024
W = HDL32E.width


def _reference_project(points, spec, min_range_m=None):
    """DESIGN.md's rule written the obvious way (float64, a lexsort): the spec of the fast path."""
    p = np.asarray(points, np.float64)[:, :3]
    h, w = spec.shape
    min_r = spec.min_range_m if min_range_m is None else min_range_m
    with np.errstate(invalid="ignore"):
        x, y, z = p.T
        r = np.sqrt(x * x + y * y + z * z)
        theta = np.arctan2(y, x)
        theta[theta >= np.pi] = -np.pi
        phi = np.arctan2(z, np.sqrt(x * x + y * y))
        col = ((theta + np.pi) * (w / (2.0 * np.pi))).astype(np.int64)
        col[col >= w] = 0
        el = spec.elevations_rad
        step = -np.diff(el).mean()
        row = np.clip(np.rint((el[0] - phi) / step), 0, h - 1).astype(np.int64)
        inside = (phi >= el[-1] - step / 2) & (phi <= el[0] + step / 2)
        keep = inside & (r >= min_r) & np.isfinite(r) & np.isfinite(theta) & np.isfinite(phi)
    cell = np.where(keep, row * w + col, -1)
    order = np.lexsort((np.arange(len(p)), r, cell))  # by cell, then r, then index
    order = order[cell[order] >= 0]
    first = np.ones(len(order), bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    win = order[first]
    point_index = np.full(h * w, -1, np.int32)
    point_index[cell[win]] = win
    rng = np.zeros(h * w)
    rng[cell[win]] = r[win]
    return point_index.reshape(h, w), rng.reshape(h, w), cell


def _cell_center_point(row: int, col: int, r: float, spec=HDL32E) -> np.ndarray:
    theta = (col + 0.5) * 2 * np.pi / spec.width - np.pi
    phi = spec.elevations_rad[row]
    return r * np.array([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)])


@pytest.mark.parametrize(
    ("point", "row", "col"),
    [
        ((10.0, 0.0, 0.0), 8, 512),  # theta 0 -> column W/2; beam 8 (+0.0033 deg) is nearest to 0
        ((0.0, -10.0, 0.0), 8, 256),  # theta -pi/2 -> W/4 exactly
        ((0.0, 10.0, 0.0), 8, 768),
        ((-10.0, -0.0, 0.0), 8, 0),  # theta = -pi: the first column
        ((-10.0, 0.0, 0.0), 8, 0),  # atan2 gives +pi: the convention folds it onto -pi
        ((-10.0, 4.4e-15, 0.0), 8, 0),  # one ulp below +pi: theta + pi rounds up to 2 pi, mod W
        ((-10.0, 1e-13, 0.0), 8, 1023),  # further below +pi: the last column
        ((-10.0, -1e-6, 0.0), 8, 0),
        ((-10.0, 1e-4, 0.0), 8, 1023),
    ],
)
def test_hand_computed_cells(point, row, col):
    img = project(np.array([point]), HDL32E)
    assert img.point_cell[0] == row * W + col
    assert img.point_index[row, col] == 0
    assert img.range_m[row, col] == pytest.approx(np.linalg.norm(point))
    assert -np.pi <= img.azimuth_rad[row, col] < np.pi
    assert img.valid.sum() == 1


def test_rows_follow_elevation_not_ring():
    for row in (0, 5, 17, 31):
        p = _cell_center_point(row, 100, 20.0)
        img = project(p[None], HDL32E)
        assert img.point_cell[0] == row * W + 100
        assert img.elevation_rad[row, 100] == pytest.approx(HDL32E.elevations_rad[row])


def test_smallest_range_wins_then_lower_index():
    near = _cell_center_point(3, 40, 5.0)
    far = _cell_center_point(3, 40, 9.0)
    pts = np.stack([far, near, near, far])
    img = project(pts, HDL32E)
    assert img.point_index[3, 40] == 1  # 1 and 2 tie exactly: the lower index
    assert img.valid.sum() == 1
    assert np.all(img.point_cell == 3 * W + 40)  # every point maps to the cell, one wins
    img2 = project(pts[::-1], HDL32E)
    assert img2.point_index[3, 40] == 1  # reversed: near points are at 1 and 2 again


def test_empty_input():
    img = project(np.zeros((0, 3)), HDL32E)
    assert img.point_index.shape == HDL32E.shape
    assert not img.valid.any()
    assert img.point_cell.shape == (0,)
    assert np.all(img.range_m == 0)


def test_out_of_fov_and_too_close_points_are_dropped():
    el = HDL32E.elevations_rad
    half = (el[0] - el[1]) / 2
    def at(phi, r=20.0):
        return [r * np.cos(phi), 0.0, r * np.sin(phi)]
    pts = np.array([
        at(el[0] + half * 0.99),  # 0: just inside the top: row 0
        at(el[0] + half * 1.01),  # 1: beyond half a spacing above the top beam: dropped
        at(el[-1] - half * 0.99),  # 2: just inside the bottom: last row
        at(el[-1] - half * 1.01),  # 3: dropped
        at(0.0, r=0.99),  # 4: closer than min_range_m = 1.0: dropped
        at(0.0, r=1.0),  # 5: exactly min_range_m: kept
        [np.nan, 1.0, 1.0],  # 6: non-finite: dropped
        [np.inf, 0.0, 0.0],  # 7
        [5.0, -np.inf, 0.0],  # 8
    ])
    img = project(pts, HDL32E)
    kept = img.point_cell >= 0
    assert kept.tolist() == [True, False, True, False, False, True, False, False, False]
    assert img.point_cell[0] // W == 0
    assert img.point_cell[2] // W == 31
    assert set(img.point_index[img.valid].tolist()) == {0, 2, 5}
    # a custom min range keeps the close point
    assert project(pts, HDL32E, min_range_m=0.5).point_cell[4] >= 0


def test_64_beam_profile():
    assert LIDAR64.shape == (64, 2048)
    pts = np.stack([_cell_center_point(r, c, 30.0, LIDAR64) for r, c in [(0, 0), (63, 2047), (31, 1024)]])
    img = project(pts, LIDAR64)
    assert img.point_index.shape == (64, 2048)
    assert img.point_cell.tolist() == [0, 63 * 2048 + 2047, 31 * 2048 + 1024]


def test_irregular_beams_take_the_nearest_elevation():
    spec = SensorSpec(name="irregular", elevations_deg=(5.0, 2.0, -1.0, -10.0), width=16)
    phis = np.deg2rad([6.4, 3.6, 3.4, 0.6, 0.4, -5.4, -5.6, -14.4, -14.6])
    assert beam_rows(phis, spec).tolist() == [0, 0, 1, 1, 2, 2, 3, 3, -1]
    assert beam_rows(np.deg2rad([6.6]), spec).tolist() == [-1]  # more than 1.5 deg above the top


def test_non_finite_points_never_win():
    rng = np.random.default_rng(3)
    pts = rng.normal(0, 20, (5000, 3))
    pts[::7, rng.integers(0, 3)] = np.nan
    pts[1::11, 0] = np.inf
    img = project(pts, HDL32E)
    winners = img.point_index[img.valid]
    assert np.all(np.isfinite(pts[winners]))
    assert np.all(img.point_cell[~np.isfinite(pts).all(axis=1)] == -1)


def _random_points(n: int, seed: int, spec: SensorSpec) -> np.ndarray:
    """Points with many collisions, exact ties, seam points and junk rows."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.deg2rad(rng.uniform(min(spec.elevations_deg) - 3, max(spec.elevations_deg) + 3, n))
    r = rng.uniform(0.5, 90.0, n)
    p = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    p = p.astype(np.float32)
    p[3::50] = p[4::50]  # exact duplicates: ties
    p[5::40, 1] = 0.0  # on the seam
    p[5::40, 0] = -np.abs(p[5::40, 0])
    p[7::97] = np.nan
    p[8::101, 2] = np.inf
    return p


@pytest.mark.parametrize("spec", [HDL32E, LIDAR64], ids=["hdl32", "lidar64"])
def test_agrees_bit_for_bit_with_reference(spec):
    for seed in range(3):
        pts = _random_points(40_000, seed, spec)
        point_index, rng, cell = _reference_project(pts, spec)
        img = project(pts, spec)
        np.testing.assert_array_equal(img.point_index, point_index)
        np.testing.assert_array_equal(img.range_m, rng)
        np.testing.assert_array_equal(img.point_cell, cell)
        _, theta, phi = spherical(pts.astype(np.float64))
        win = img.point_index[img.valid]
        np.testing.assert_array_equal(img.azimuth_rad[img.valid], theta[win])
        np.testing.assert_array_equal(img.elevation_rad[img.valid], phi[win])
        assert np.all(theta[np.isfinite(theta)] < np.pi)


def test_winners_and_coords_agree_with_images():
    pts = _random_points(20_000, 9, HDL32E)
    img = project(pts, HDL32E)
    wins = project_winners(pts, HDL32E)
    coords = project_coords(pts[:, 0], pts[:, 1], pts[:, 2], HDL32E)
    for w in (wins, coords):
        np.testing.assert_array_equal(w.cells, np.flatnonzero(img.valid))
        np.testing.assert_array_equal(w.winners, img.point_index.ravel()[w.cells])
        np.testing.assert_array_equal(w.r, img.range_m.ravel()[w.cells])
        assert w.num_kept == int((img.point_cell >= 0).sum())
    # a second, smaller call on the same thread reuses buffers without leaking old values
    small = project(pts[:10], HDL32E)
    np.testing.assert_array_equal(small.point_index, _reference_project(pts[:10], HDL32E)[0])


def test_bad_shape_is_rejected():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        project(np.zeros((4, 2)), HDL32E)


# ---------------------------------------------------------------- laser rows, neighbour columns


def _at(row: int, col_coord: float, r: float, spec: SensorSpec = HDL32E, phi_deg: float | None = None) -> np.ndarray:
    """A point at column coordinate col_coord (fractional), beam row's elevation (or phi_deg)."""
    theta = col_coord * 2 * np.pi / spec.width - np.pi
    phi = spec.elevations_rad[row] if phi_deg is None else np.deg2rad(phi_deg)
    return r * np.array([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)])


def test_laser_rows_override_elevation_and_the_vertical_field():
    pts = np.stack([
        _at(5, 100.5, 4.0, phi_deg=float(HDL32E.elevations_deg[4])),  # parallax: looks like row 4
        _at(31, 200.5, 3.0, phi_deg=-32.5),  # below the field, but its laser is known
        _at(31, 300.5, 3.0, phi_deg=-32.5),  # ... unknown laser: out of the field, dropped
        _at(7, 400.5, 0.5),  # too close
        np.array([np.nan, 1.0, 1.0]),
    ])
    rows = np.array([5, 31, -1, 7, 7])
    wins = project_winners(pts, HDL32E, rows=rows, with_point_cell=True)
    assert wins.point_cell.tolist() == [5 * W + 100, 31 * W + 200, -1, -1, -1]
    assert (wins.num_kept, wins.num_out_of_fov, wins.num_too_close, wins.num_nonfinite) == (2, 1, 1, 1)
    plain = project_winners(pts, HDL32E, with_point_cell=True)  # nearest elevation
    assert plain.point_cell[:2].tolist() == [4 * W + 100, -1]
    with pytest.raises(ValueError, match="< H = 32"):
        project_winners(pts, HDL32E, rows=np.array([5, 32, -1, 7, 7]))


def test_neighbour_rule_moves_losers_to_the_nearer_free_column():
    """Four points in cell (3, 40), exact column 40.3 (left half): the nearest keeps it, the
    next moves left (39), the third right (41), the fourth is dropped; a point whose own
    column coordinate is 50.7 (right half) moves right first."""
    pts = np.stack([_at(3, 40.3, r) for r in (7.0, 5.0, 6.0, 8.0)] + [_at(3, 50.7, 4.0), _at(3, 50.2, 3.0)])
    wins = project_winners(pts, HDL32E, neighbour=True, with_point_cell=True)
    got = dict(zip((wins.cells % W).tolist(), wins.winners.tolist(), strict=True))
    assert got == {39: 2, 40: 1, 41: 0, 50: 5, 51: 4}
    assert wins.num_moved == 3
    assert wins.num_kept - len(wins.cells) == 1  # the farthest of cell 40 found no free neighbour
    assert wins.point_cell.tolist() == [3 * W + 41, 3 * W + 40, 3 * W + 39, 3 * W + 40, 3 * W + 51, 3 * W + 50]
    np.testing.assert_array_equal(wins.r, np.linalg.norm(pts[wins.winners], axis=1))  # its own r
    dropped = project_winners(pts, HDL32E)
    assert len(dropped.cells) == 2
    assert dropped.num_moved == 0


def test_neighbour_rule_wraps_the_seam_and_respects_occupied_cells():
    # column 0 (left half): the loser tries W-1 first; W-1 is taken by its own point -> column 1
    pts = np.stack([_at(9, 0.2, 5.0), _at(9, 0.3, 6.0), _at(9, W - 0.5, 9.0), _at(9, 0.4, 7.0)])
    wins = project_winners(pts, HDL32E, neighbour=True)
    got = dict(zip((wins.cells % W).tolist(), wins.winners.tolist(), strict=True))
    assert got == {0: 0, 1: 1, W - 1: 2}
    assert wins.num_moved == 1
    # two losers of different cells claiming one free cell (11): the smaller range wins it, the
    # other tries its second side; exact ties go to the lower point index
    pts = np.stack([_at(2, 10.2, 5.0), _at(2, 10.6, 6.0), _at(2, 12.2, 5.0), _at(2, 12.3, 5.5)])
    wins = project_winners(pts, HDL32E, neighbour=True)
    got = dict(zip((wins.cells % W).tolist(), wins.winners.tolist(), strict=True))
    assert got == {9: 1, 10: 0, 11: 3, 12: 2}
    pts[3] = _at(2, 12.3, 6.0)
    wins = project_winners(pts, HDL32E, neighbour=True)
    got = dict(zip((wins.cells % W).tolist(), wins.winners.tolist(), strict=True))
    assert got == {10: 0, 11: 1, 12: 2, 13: 3}


def _reference_neighbour(points: np.ndarray, spec: SensorSpec, rows: np.ndarray) -> dict[int, int]:
    """The neighbour rule as the module docstring states it, with plain Python loops."""
    p = np.asarray(points, np.float64)
    w = spec.width
    r = np.linalg.norm(p, axis=1)
    theta = np.arctan2(p[:, 1], p[:, 0])
    theta[theta >= np.pi] = -np.pi
    c = (theta + np.pi) * (w / (2.0 * np.pi))
    col = c.astype(np.int64) % w
    owner: dict[int, int] = {}
    for i in sorted(range(len(p)), key=lambda i: (rows[i] * w + col[i], r[i], i)):
        owner.setdefault(int(rows[i] * w + col[i]), i)
    won = set(owner.values())
    losers = [i for i in range(len(p)) if i not in won]
    for second in (False, True):
        claims: dict[int, list[int]] = {}
        for i in losers:
            right = (c[i] - np.floor(c[i]) >= 0.5) != second
            cell = int(rows[i] * w + (col[i] + (1 if right else -1)) % w)
            if cell not in owner:
                claims.setdefault(cell, []).append(i)
        for cell, who in claims.items():
            owner[cell] = min(who, key=lambda i: (r[i], i))
        won = set(owner.values())
        losers = [i for i in losers if i not in won]
    return owner


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_neighbour_rule_agrees_with_a_loop_reference(seed):
    """Dense random points with laser rows (many collisions, ties and free neighbours)."""
    rng = np.random.default_rng(seed)
    n = (300, 600, 3000)[seed]  # sparse: many free neighbours; dense: many losers
    rows = rng.integers(0, 4, n)
    col_coord = rng.uniform(0, 40, n) if seed else np.round(rng.uniform(0, 40, n), 1)  # seed 0: ties
    r = np.round(rng.uniform(2.0, 6.0, n), 1 if seed == 0 else 6)
    pts = np.stack([_at(int(rows[i]), float(col_coord[i]), float(r[i])) for i in range(n)])
    wins = project_winners(pts, HDL32E, rows=rows, neighbour=True)
    assert dict(zip(wins.cells.tolist(), wins.winners.tolist(), strict=True)) == _reference_neighbour(pts, HDL32E, rows)


def test_ordered_rule_spreads_a_cluster_over_the_free_columns_in_azimuth_order():
    """Row 3 holds points at exact columns 1.5, 2.2, 2.6 (a loser: farther than 2.2), 3.5,
    4.5; columns 0 and 5.. are free. Both neighbours of column 2 are taken, so the neighbour
    rule drops the loser; the nearest rule shifts toward column 0 (2 away, against 3 to the
    right): 1.5 moves to 0, of 2.2 and 2.6 the one nearer column 0 (2.2) moves to 1, and the
    row keeps its points in azimuth order."""
    pts = np.stack([_at(3, c, r) for c, r in ((1.5, 9.0), (2.2, 5.0), (2.6, 6.0), (3.5, 9.0), (4.5, 9.0))])
    dropped = project_winners(pts, HDL32E, neighbour=True)
    assert dropped.num_kept - len(dropped.cells) == 1
    wins = project_winners(pts, HDL32E, ordered=True, with_point_cell=True)
    got = dict(zip((wins.cells % W).tolist(), wins.winners.tolist(), strict=True))
    assert got == {0: 0, 1: 1, 2: 2, 3: 3, 4: 4}
    assert wins.num_moved == 2  # points 0 and 1 left their azimuth's column
    assert wins.point_cell.tolist() == [3 * W + c for c in range(5)]
    np.testing.assert_array_equal(wins.r, np.linalg.norm(pts[wins.winners], axis=1))  # their own r, theta
    # across the seam: the free column nearest to column 0 is W-1 (left), so 0's points shift into it
    pts = np.stack([_at(4, c, r) for c, r in ((0.4, 5.0), (0.6, 6.0), (1.5, 9.0), (2.5, 9.0))])
    wins = project_winners(pts, HDL32E, ordered=True)
    got = dict(zip((wins.cells % W).tolist(), wins.winners.tolist(), strict=True))
    assert got == {W - 1: 0, 0: 1, 1: 2, 2: 3}
    with pytest.raises(ValueError, match="exclude"):
        project_winners(pts, HDL32E, ordered=True, neighbour=True)


def test_ordered_rule_keeps_every_point_of_overfull_stretches():
    """A turn of 1,063 firings in 1,088 columns whose sweep runs 24 firings past the seam and
    jitters (what real sweeps show: losers whose neighbours are taken): the neighbour rule
    drops some 2 % of the points, the nearest rule none, and no point leaves its azimuth's
    column by more than a few columns."""
    rng = np.random.default_rng(5)
    spec = dataclasses.replace(HDL32E_PROFILE, width=1088)
    firings, turn = 1087, 1063
    step = 2 * np.pi / turn
    az = rng.uniform(-np.pi, np.pi) + step * np.arange(firings)
    shot = az[None, :] + rng.normal(0.0, 0.1 * step, size=(32, firings))  # (H, F)
    el = spec.elevations_rad[:, None]
    d = np.stack([np.cos(el) * np.cos(shot), np.cos(el) * np.sin(shot), np.sin(el) * np.ones_like(shot)], -1)
    pts = (12.0 * d).reshape(-1, 3)
    rows = np.repeat(np.arange(32), firings)
    neighbour = project_winners(pts, spec, rows=rows, neighbour=True)
    ordered = project_winners(pts, spec, rows=rows, ordered=True, with_point_cell=True)
    assert len(neighbour.cells) / neighbour.num_kept < 0.985
    assert len(ordered.cells) == ordered.num_kept == len(pts)
    col = np.floor((np.arctan2(pts[:, 1], pts[:, 0]) + np.pi) / (2 * np.pi) * spec.width).astype(int) % spec.width
    off = (ordered.point_cell % spec.width - col + spec.width // 2) % spec.width - spec.width // 2
    assert np.abs(off).max() <= 16


def test_isotonic_round_is_exact_with_or_without_numba(monkeypatch):
    """The ordered rule's fit: floor(f + 1/2) of the least-squares non-decreasing fit, in
    integers (so every machine lays rows out alike); checked against the fit's definition
    on small cases (every non-decreasing sequence of blocks' means) and the Python loop
    against the compiled one."""
    import rvdata.projection as projection

    for t, expect in (([0, 0, -1, 0, 0], [0, 0, 0, 0, 0]), ([3, 1], [2, 2]), ([2, 1], [2, 2]),
                      ([1, 0, 0, 0], [0, 0, 0, 0]), ([5, 4, 3, 10], [4, 4, 4, 10]), ([], [])):
        assert projection.isotonic_round(np.asarray(t, np.int64)).tolist() == expect
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.integers(-2, 3, 4000)).astype(np.int64)
    compiled = projection.isotonic_round(x)
    monkeypatch.setattr(projection, "_POOL_COMPILED", [None])
    np.testing.assert_array_equal(projection.isotonic_round(x), compiled)
    assert np.all(np.diff(compiled) >= 0)
