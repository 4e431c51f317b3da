"""Range-view projection (Eq. 1 of the paper, made exact as DESIGN.md defines it).

For a point p = (x, y, z) in the viewpoint's frame: r = |p|, theta = atan2(y, x) in
[-pi, pi), phi = atan2(z, hypot(x, y)). col = floor((theta + pi) / (2 pi) * W) mod W;
row = the beam whose elevation is nearest to phi (row 0 = highest beam); points farther
than half a beam spacing beyond the outermost beams, closer than min_range_m, or
non-finite are dropped. Several points in one cell: the smallest r wins, exact ties go to
the lower point index.

Laser rows (native images of sweeps that record the laser, DESIGN.md "Native images"): a
caller may give each point's row (``rows``, -1 = none); such a point takes that row
whatever its elevation (so the vertical-field limit does not apply to it), the others the
nearest-elevation row.

Neighbour columns (native images with ``native_collisions = "neighbour"``): after the
winners are chosen, each point that lost its cell (in the FOV and range limits) tries the
neighbour column of its row on the side of its exact column coordinate
c = (theta + pi) / (2 pi) * W (right, col + 1, when c - floor(c) >= 0.5, else left,
col - 1, both mod W), then the other neighbour; a try succeeds only in a cell that is
still empty, and several points trying one cell go to the smallest r (ties: the lower
point index). One pass per side: all first tries, then all second tries. A moved point
keeps its own r / theta / phi: its column is then off by one from its azimuth.

Ordered columns (``native_collisions = "ordered"``): every row that has a loser (a point,
in FOV and range, that lost its cell) is laid out again, so that it keeps all its points
(at most W: beyond that its farthest losers are dropped) in distinct columns in azimuth
order, each as near its own column as that order allows. Sort the row's points by (exact
column coordinate c = (theta + pi) / (2 pi) * W, point index) and cut the circle in the
middle of the largest gap between consecutive c (unwrapping the points after it by + W):
points j = 0..n-1, targets t_j = floor(c_j) - j. y = floor(f + 1/2) of f, the
least-squares non-decreasing fit of t (isotonic regression, pool adjacent violators, in
exact integer arithmetic: ``isotonic_round``); the point's column is (clip(y_j, L, L + W -
n) + j) mod W, where L = y_0 when y_{n-1} - y_0 <= W - n (the row fits around the circle
as it is), else L = y_m - floor((W - n) / 2) with m = floor((n - 1) / 2) (the median).
Where a row's columns already differ this leaves every point in its own column; a cluster
of points in one column spreads over the free columns around it, the points between
shifting along. A moved point keeps its own r / theta / phi. ``num_moved`` counts the
kept points not in their azimuth's column.

All geometry is evaluated in float64 (the semantics above are defined in float64; float64
sqrt/atan2 are cheap here, the cost of a projection is memory traffic), with the
temporaries reused in place: a 35k-point sweep used to spend more time in page faults of
freshly allocated temporaries than in arithmetic.

Notation: N: points, H x W: range image, P = H * W cells, n: filled cells.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rvdata.sensors import SensorSpec

_NO_POINT = np.iinfo(np.int64).max


@dataclass(frozen=True)
class RangeImage:
    """A projected sweep. Arrays are (H, W); empty cells hold -1 / 0."""

    point_index: NDArray[np.int32]  # (H, W) index of the winning input point, -1 if empty
    range_m: NDArray[np.float64]  # (H, W)
    azimuth_rad: NDArray[np.float64]  # (H, W)
    elevation_rad: NDArray[np.float64]  # (H, W)
    point_cell: NDArray[np.int64]  # (N,) flat cell row*W+col of every input point, -1 if dropped

    @property
    def valid(self) -> NDArray[np.bool_]:
        return self.point_index >= 0


@dataclass(frozen=True)
class CellWinners:
    """The flat result of a projection, before it is painted into images.

    ``cells`` are the filled flat cells (row * W + col) in ascending order, ``winners`` the
    input point that won each, and r / theta / phi (float64) the winners' coordinates.
    """

    shape: tuple[int, int]  # (H, W)
    cells: NDArray[np.int64]  # (n,) ascending
    winners: NDArray[np.int64]  # (n,)
    num_kept: int  # input points inside the FOV and range limits (winners or not)
    num_nonfinite: int  # input points dropped: a non-finite coordinate
    num_too_close: int  # ... r < min_range_m
    num_out_of_fov: int  # ... beyond the vertical field (nearest-elevation rows only)
    num_moved: int  # kept points not in their azimuth's column (neighbour / ordered rules)
    point_cell: NDArray[np.int64] | None  # (N,) flat cell of every input point, -1 if dropped
    r: NDArray[np.float64]  # (n,)
    theta: NDArray[np.float64]  # (n,)
    phi: NDArray[np.float64]  # (n,)

    def paint(self, values: NDArray, dtype: type = np.float64, fill: float = 0) -> NDArray:
        """(P,) flat image of per-cell ``values`` (n,), ``fill`` where empty."""
        out: NDArray = np.full(self.shape[0] * self.shape[1], fill, dtype=dtype)
        out[self.cells] = values
        return out


@dataclass(frozen=True)
class _BeamTable:
    elevations_asc: NDArray[np.float64]  # ascending elevations
    midpoints: NDArray[np.float64]  # (H-1,) boundaries between ascending beams
    low_limit: float
    high_limit: float
    uniform_step: float  # > 0 when beams are evenly spaced
    top: float


_TABLES: dict[tuple[float, ...], _BeamTable] = {}


def _beam_table(spec: SensorSpec) -> _BeamTable:
    key = spec.elevations_deg
    table = _TABLES.get(key)
    if table is None:
        el = spec.elevations_rad  # descending
        asc = el[::-1].copy()
        if len(el) > 1:
            steps = -np.diff(el)
            top_half, bottom_half = steps[0] / 2, steps[-1] / 2
            uniform = float(steps.mean()) if np.allclose(steps, steps.mean(), atol=1e-12) else 0.0
        else:
            top_half = bottom_half = np.inf
            uniform = 0.0
        table = _BeamTable(
            elevations_asc=asc,
            midpoints=(asc[1:] + asc[:-1]) / 2,
            low_limit=float(el[-1] - bottom_half),
            high_limit=float(el[0] + top_half),
            uniform_step=uniform,
            top=float(el[0]),
        )
        _TABLES[key] = table
    return table


class _Workspace:
    """Reusable temporaries of one thread (freshly allocated large temporaries cost more in
    page faults than the arithmetic on them)."""

    def __init__(self, capacity: int, num_cells: int) -> None:
        self.capacity = capacity
        self.num_cells = num_cells
        self.f64 = [np.empty(capacity, dtype=np.float64) for _ in range(4)]
        self.i64 = [np.empty(capacity, dtype=np.int64) for _ in range(2)]
        self.arange = np.arange(capacity, dtype=np.int64)
        self.best_r = np.empty(num_cells + 1, dtype=np.float64)
        self.best_i = np.empty(num_cells + 1, dtype=np.int64)


_LOCAL = threading.local()


def _workspace(n: int, num_cells: int) -> _Workspace:
    """This thread's workspace for P = num_cells cells, grown to hold n points."""
    spaces: dict[int, _Workspace] = _LOCAL.__dict__.setdefault("workspaces", {})
    ws = spaces.get(num_cells)
    if ws is None or ws.capacity < n:
        capacity = max(1 << 15, 1 << int(np.ceil(np.log2(max(n, 1)))))
        ws = spaces[num_cells] = _Workspace(capacity, num_cells)
    return ws


def _columns_into(points_xyz: NDArray, x: NDArray, y: NDArray, z: NDArray) -> None:
    x[:] = points_xyz[:, 0]
    y[:] = points_xyz[:, 1]
    z[:] = points_xyz[:, 2]


def _spherical_xyz(
    x: NDArray[np.float64], y: NDArray[np.float64], z: NDArray[np.float64], theta: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """x, y, z (float64; x and y are overwritten, z is left free) -> r, theta in [-pi, pi), phi.

    theta is written into the given buffer; r lands in y's buffer and phi in x's.
    """
    np.arctan2(y, x, out=theta)
    np.putmask(theta, theta >= np.pi, -np.pi)  # atan2 gives (-pi, pi]; the convention is [-pi, pi)
    rxy2 = np.multiply(x, x, out=x)
    rxy2 += np.multiply(y, y, out=y)
    zz = np.multiply(z, z, out=y)  # y is free now
    r = np.add(rxy2, zz, out=zz)
    np.sqrt(r, out=r)
    rxy = np.sqrt(rxy2, out=rxy2)
    phi = np.arctan2(z, rxy, out=rxy)
    return r, theta, phi


def spherical(points_xyz: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray]:
    """(N, 3) -> r, theta in [-pi, pi), phi (float64)."""
    p = np.asarray(points_xyz)
    x, y, z, theta = (np.empty(len(p), dtype=np.float64) for _ in range(4))
    _columns_into(p, x, y, z)
    return _spherical_xyz(x, y, z, theta)


def _beam_rows_into(phi: NDArray[np.float64], spec: SensorSpec, row: NDArray[np.int64], scratch: NDArray[np.float64]) -> None:
    t = _beam_table(spec)
    h = spec.height
    with np.errstate(invalid="ignore"):
        if t.uniform_step > 0:
            np.subtract(t.top, phi, out=scratch)
            scratch /= t.uniform_step
            np.rint(scratch, out=scratch)
            np.clip(scratch, 0, h - 1, out=scratch)  # NaN stays NaN and is dropped below
            np.copyto(row, scratch, casting="unsafe")
        else:
            row[:] = (h - 1) - np.searchsorted(t.midpoints, phi, side="left")
        outside = phi < t.low_limit
        outside |= phi > t.high_limit
        outside |= ~np.isfinite(phi)
    np.putmask(row, outside, -1)


def beam_rows(phi: NDArray[np.float64], spec: SensorSpec) -> NDArray[np.int64]:
    """Nearest beam row for each elevation; -1 when beyond half a spacing past the outermost beams."""
    phi = np.asarray(phi, dtype=np.float64)
    row = np.empty(phi.shape, dtype=np.int64)
    _beam_rows_into(phi, spec, row, np.empty(phi.shape, dtype=np.float64))
    return row


def project_winners(
    points_xyz: ArrayLike,
    spec: SensorSpec,
    *,
    min_range_m: float | None = None,
    with_point_cell: bool = False,
    rows: NDArray[np.int64] | None = None,
    neighbour: bool = False,
    ordered: bool = False,
) -> CellWinners:
    """Project (N, >=3) points, given in the viewpoint's frame: the winner of every filled cell.
    ``rows`` (N,): laser rows, -1 where the point has none; ``neighbour``: losers move to a
    free neighbour column; ``ordered``: rows with losers are laid out again in azimuth order
    (all in the module docstring)."""
    p = np.asarray(points_xyz)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points must be (N, 3), got {p.shape}")
    return project_coords(p[:, 0], p[:, 1], p[:, 2], spec, min_range_m=min_range_m,
                          with_point_cell=with_point_cell, rows=rows, neighbour=neighbour, ordered=ordered)


def project_coords(
    x_m: NDArray,
    y_m: NDArray,
    z_m: NDArray,
    spec: SensorSpec,
    *,
    min_range_m: float | None = None,
    with_point_cell: bool = False,
    rows: NDArray[np.int64] | None = None,
    neighbour: bool = False,
    ordered: bool = False,
) -> CellWinners:
    """As project_winners, for points given as three (N,) coordinate arrays (any float dtype)."""
    if neighbour and ordered:
        raise ValueError("neighbour and ordered exclude each other")
    h, w = spec.shape
    P = h * w
    n = len(x_m)
    min_r = spec.min_range_m if min_range_m is None else min_range_m
    ws = _workspace(n, P)
    x, y, z, theta = (b[:n] for b in ws.f64)
    cell, tmp = (b[:n] for b in ws.i64)

    x[:] = x_m
    y[:] = y_m
    z[:] = z_m
    r, theta, phi = _spherical_xyz(x, y, z, theta)
    _beam_rows_into(phi, spec, cell, z)  # cell holds the row for now
    finite = np.isfinite(r)
    finite &= np.isfinite(theta)
    with np.errstate(invalid="ignore"):
        keep = r >= min_r  # False for NaN
    keep &= finite
    num_nonfinite = n - int(np.count_nonzero(finite))
    num_too_close = n - num_nonfinite - int(np.count_nonzero(keep))
    if rows is not None:
        laser = np.asarray(rows)
        if laser.shape != (n,):
            raise ValueError(f"rows must be ({n},), got {laser.shape}")
        if n and int(laser.max()) >= h:
            raise ValueError(f"rows must be < H = {h}, got {int(laser.max())}")
        np.copyto(cell, laser, where=laser >= 0)
    in_fov = cell >= 0
    num_out_of_fov = int(np.count_nonzero(keep)) - int(np.count_nonzero(in_fov & keep))
    keep &= in_fov
    # col = floor((theta + pi) * W / 2pi); the value is >= 0 so the cast floors.
    scaled = np.add(theta, np.pi, out=z)
    scaled *= w / (2.0 * np.pi)
    with np.errstate(invalid="ignore"):
        np.copyto(tmp, scaled, casting="unsafe")  # garbage for NaN, dropped below
    right_first = np.mod(scaled, 1.0) >= 0.5 if neighbour else None
    np.putmask(tmp, tmp >= w, 0)  # theta + pi rounds up to 2 pi only for theta just below pi
    cell *= w
    cell += tmp
    drop = ~keep
    np.putmask(cell, drop, P)  # dropped points go to a spare cell P
    np.putmask(r, drop, np.inf)  # NaN would poison the minimum

    # Winner per cell without a sort: the smallest r (float64), then the lowest index.
    best_r, best_i = ws.best_r, ws.best_i
    best_r.fill(np.inf)
    np.minimum.at(best_r, cell, r)
    at_best = np.take(best_r, cell, out=z)
    is_min = np.equal(r, at_best)
    np.copyto(tmp, cell)
    np.putmask(tmp, ~is_min, P)
    best_i.fill(_NO_POINT)
    np.minimum.at(best_i, tmp, ws.arange[:n])
    cells = np.flatnonzero(best_i[:P] != _NO_POINT)
    winners = best_i[cells]
    point_cell = None
    if with_point_cell:
        point_cell = cell.copy()
        np.putmask(point_cell, drop, -1)
    num_moved = 0
    if right_first is not None:
        moved_to = _neighbour_columns(cell, r, keep, winners, right_first, best_i, w)
        num_moved = len(moved_to)
        if num_moved:
            cells = np.flatnonzero(best_i[:P] != _NO_POINT)
            winners = best_i[cells]
            if point_cell is not None:
                point_cell[best_i[moved_to]] = moved_to
    if ordered and _ordered_columns(cell, r, theta, keep, winners, best_i, h, w):
        cells = np.flatnonzero(best_i[:P] != _NO_POINT)
        winners = best_i[cells]
        num_moved = int(np.count_nonzero(cell[winners] != cells))
        if point_cell is not None:
            point_cell[winners] = cells
    return CellWinners(
        shape=(h, w),
        cells=cells,
        winners=winners,
        num_kept=int(n - np.count_nonzero(drop)),
        num_nonfinite=num_nonfinite,
        num_too_close=num_too_close,
        num_out_of_fov=num_out_of_fov,
        num_moved=num_moved,
        point_cell=point_cell,
        r=r[winners],
        theta=theta[winners],
        phi=phi[winners],
    )


def _neighbour_columns(
    cell: NDArray[np.int64],
    r: NDArray[np.float64],
    keep: NDArray[np.bool_],
    winners: NDArray[np.int64],
    right_first: NDArray[np.bool_],
    best_i: NDArray[np.int64],
    w: int,
) -> NDArray[np.int64]:
    """The neighbour-column rule (module docstring) on the winners in best_i (updated in
    place) -> the flat cells that moved points won."""
    lost = keep.copy()
    lost[winners] = False
    losers = np.flatnonzero(lost)
    won: list[NDArray[np.int64]] = []
    if losers.size == 0:
        return np.zeros(0, np.int64)
    row, col = np.divmod(cell[losers], w)
    first = np.where(right_first[losers], 1, -1)
    for sign in (1, -1):  # the nearer side first, then the other
        target = row * w + (col + sign * first) % w
        free = best_i[target] == _NO_POINT
        cand, at = losers[free], target[free]
        if cand.size:
            order = np.lexsort((cand, r[cand], at))  # by cell, then r, then point index
            at_sorted = at[order]
            head = np.ones(len(order), bool)
            head[1:] = at_sorted[1:] != at_sorted[:-1]
            best_i[at_sorted[head]] = cand[order[head]]
            won.append(at_sorted[head])
            moved = np.zeros(len(r), bool)
            moved[cand[order[head]]] = True
            still = ~moved[losers]
            losers, row, col, first = losers[still], row[still], col[still], first[still]
            if losers.size == 0:
                break
    return np.concatenate(won) if won else np.zeros(0, np.int64)


def _ordered_columns(
    cell: NDArray[np.int64],
    r: NDArray[np.float64],
    theta: NDArray[np.float64],
    keep: NDArray[np.bool_],
    winners: NDArray[np.int64],
    best_i: NDArray[np.int64],
    h: int,
    w: int,
) -> bool:
    """The ordered-columns rule (module docstring) on the winners in best_i (updated in
    place) -> whether a row was laid out again. All rows at once: one isotonic regression
    over the rows' targets, each row offset by 4 W so that no pool crosses rows."""
    lost = keep.copy()
    lost[winners] = False
    if not lost.any():
        return False
    redo = np.zeros(h, bool)
    redo[cell[lost] // w] = True
    kept = np.flatnonzero(keep)
    kept = kept[redo[cell[kept] // w]]
    row = cell[kept] // w
    coord = (theta[kept] + np.pi) * (w / (2.0 * np.pi))
    np.putmask(coord, coord >= w, coord - w)
    order = np.argsort(row * float(w) + coord, kind="stable")  # by row, then c, then point index
    pts, row, coord = kept[order], row[order], coord[order]
    counts = np.bincount(row, minlength=h)
    if counts.max() > w:  # more points than columns: drop the row's farthest losers
        excess = np.flatnonzero(counts > w)
        drop = np.zeros(len(pts), bool)
        for rr in excess.tolist():
            at = np.flatnonzero((row == rr) & lost[pts])
            far = at[np.lexsort((-pts[at], -r[pts[at]]))][: counts[rr] - w]
            drop[far] = True
        pts, row, coord = pts[~drop], row[~drop], coord[~drop]
        counts = np.bincount(row, minlength=h)
    rows_done = np.flatnonzero(counts)
    n = counts[rows_done]
    starts = np.r_[0, np.cumsum(n)[:-1]]
    n_rep = np.repeat(n, n)
    start_rep = np.repeat(starts, n)
    local = np.arange(len(pts)) - start_rep
    # the gap after each point (the row's last point: around the circle to its first)
    nxt = np.r_[coord[1:], 0.0]
    ends = starts + n - 1
    nxt[ends] = coord[starts] + w
    gap = nxt - coord
    gmax = np.maximum.reduceat(gap, starts)
    at_max = np.flatnonzero(gap == np.repeat(gmax, n))
    cut = at_max[np.searchsorted(at_max, starts)] - starts  # the point before each row's largest gap
    cut_rep = np.repeat(cut, n)
    dest = start_rep + (local - cut_rep - 1) % n_rep  # rotate: the first point follows the gap
    unwrapped = coord + np.where(local <= cut_rep, float(w), 0.0)
    pts2 = np.empty_like(pts)
    c2 = np.empty_like(coord)
    pts2[dest] = pts
    c2[dest] = unwrapped
    band = np.repeat(np.arange(len(n), dtype=np.int64) * (4 * w), n)  # rows apart
    target = np.floor(c2).astype(np.int64) - local + band
    y = isotonic_round(target) - band  # non-decreasing in each row
    # around the circle the columns must span at most W: y_last - y_first <= W - n; a row
    # whose fit spans more is clipped into the window of that width centred on its median
    span = w - n
    first, last, median = y[starts], y[ends], y[starts + (n - 1) // 2]
    low = np.where(last - first <= span, first, median - span // 2)
    low_rep = np.repeat(low, n)
    col = (np.clip(y, low_rep, low_rep + np.repeat(span, n)) + local) % w
    occ = best_i[: h * w].reshape(h, w)  # a view: writes land in best_i
    occ[rows_done] = _NO_POINT
    occ[np.repeat(rows_done, n), col] = pts2
    return True


def _pool_python(values: list[int], weights: list[int]) -> tuple[list[int], list[int]]:
    """Pool adjacent violators over weighted runs of integers, exactly: per block its rounded
    mean floor(S / n + 1/2) = (2 S + n) // (2 n) and how many runs it pooled."""
    sums: list[int] = []
    sizes: list[int] = []
    runs: list[int] = []
    for value, weight in zip(values, weights, strict=True):
        total, size, count = value * weight, weight, 1
        while sums and sums[-1] * size > total * sizes[-1]:  # the block before has the larger mean
            total += sums.pop()
            size += sizes.pop()
            count += runs.pop()
        sums.append(total)
        sizes.append(size)
        runs.append(count)
    return [(2 * t + n) // (2 * n) for t, n in zip(sums, sizes, strict=True)], runs


def _pool_arrays(values: NDArray[np.int64], weights: NDArray[np.int64],
                 out_mean: NDArray[np.int64], out_runs: NDArray[np.int64]) -> int:
    """_pool_python on arrays, the same integer arithmetic (for numba) -> number of blocks."""
    sums = np.empty(len(values), np.int64)
    sizes = np.empty(len(values), np.int64)
    top = 0
    for i in range(len(values)):
        total = values[i] * weights[i]
        size = weights[i]
        count = 1
        while top > 0 and sums[top - 1] * size > total * sizes[top - 1]:
            top -= 1
            total += sums[top]
            size += sizes[top]
            count += out_runs[top]
        sums[top] = total
        sizes[top] = size
        out_runs[top] = count
        top += 1
    for k in range(top):
        out_mean[k] = (2 * sums[k] + sizes[k]) // (2 * sizes[k])
    return top


_POOL_COMPILED: list = []  # [the numba-compiled _pool_arrays] or [None], made on first use


def _compiled_pool() -> object | None:
    if not _POOL_COMPILED:
        fn = None
        if os.environ.get("RVDATA_NUMBA", "1") != "0":
            try:
                import numba

                caches: tuple[bool, ...] = (True, False)
            except ImportError:  # the ``fast`` extra is not installed: the Python loop
                caches = ()
            for cache in caches:
                try:  # cached beside this file; without a writable place for it, uncached
                    fn = numba.njit(cache=cache, nogil=True)(_pool_arrays)
                    break
                except RuntimeError:
                    continue
        _POOL_COMPILED.append(fn)
    return _POOL_COMPILED[0]


def isotonic_round(values: NDArray[np.int64]) -> NDArray[np.int64]:
    """(n,) integers -> (n,) floor(f + 1/2) of f, their least-squares non-decreasing fit
    (pool adjacent violators), in exact integer arithmetic: the same on any machine, with or
    without numba. Runs of equal values enter as one weighted block (the ordered rule's
    targets are constant between a row's free columns and its collisions)."""
    v = np.asarray(values, np.int64)
    if len(v) == 0:
        return v.copy()
    starts = np.flatnonzero(np.r_[True, v[1:] != v[:-1]])
    weights = np.diff(np.r_[starts, len(v)]).astype(np.int64)
    compiled = _compiled_pool()
    if compiled is not None:
        means = np.empty(len(starts), np.int64)
        runs = np.empty(len(starts), np.int64)
        top = compiled(v[starts], weights, means, runs)  # type: ignore[operator]
        means, runs = means[:top], runs[:top]
    else:
        m, r = _pool_python(v[starts].tolist(), weights.tolist())
        means, runs = np.asarray(m, np.int64), np.asarray(r, np.int64)
    return np.repeat(np.repeat(means, runs), weights)


def project(
    points_xyz: ArrayLike,
    spec: SensorSpec,
    *,
    min_range_m: float | None = None,
    rows: NDArray[np.int64] | None = None,
) -> RangeImage:
    """Project (N, 3) points, given in the viewpoint's frame, into spec's range image
    (``rows``: laser rows, -1 where none; see the module docstring)."""
    wins = project_winners(points_xyz, spec, min_range_m=min_range_m, with_point_cell=True, rows=rows)
    h, w = spec.shape
    return RangeImage(
        point_index=wins.paint(wins.winners, np.int32, -1).reshape(h, w),
        range_m=wins.paint(wins.r).reshape(h, w),
        azimuth_rad=wins.paint(wins.theta).reshape(h, w),
        elevation_rad=wins.paint(wins.phi).reshape(h, w),
        point_cell=cast(NDArray[np.int64], wins.point_cell),  # asked for above
    )
