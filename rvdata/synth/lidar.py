"""A spinning multi-beam LiDAR, ray-cast against the ground plane and oriented boxes.

Rays: H beams (the sensor spec's elevations) x F firings spread over one revolution.
Each ray takes the nearest hit among the analytic ground (z = 0) and the boxes; boxes are
culled by distance, azimuth window and elevation window before a vectorised slab test.
Returns are then degraded as a real sensor's: range noise, random and range/reflectivity
dependent dropouts, no return beyond max range. Intensity follows reflectivity, incidence
angle and range, as integers 0..255.

Like a real nuScenes LIDAR_TOP sweep (measured on v1.0-mini, see tests/rvdata/test_synth.py):
every firing is written, 32 points per firing in firing order, no-returns included (the
ray's optical centre, within 1 m of the origin, intensity 0; rays blocked by the ego's own
body are no-returns too); the number of firings varies by a few from sweep to sweep and
their azimuths jitter; within a firing the lasers fire one after another (the HDL-32E fires
its 32 lasers 1.152 us apart in a 46.08 us cycle, in laser-id order, which interleaves the
lower and the upper half of the beams), so each laser's points sit at its own azimuth offset,
and each shot's timing jitters on its own (``LaserOptics.shot_jitter_steps``), so two shots
of a laser now and then land in one azimuth column as on real sweeps; each laser's optical centre sits a few centimetres above or below
the frame origin and its true elevation is a fraction of a degree off the nominal one
(``LaserOptics``), so near points lie off their laser's nominal elevation as seen from the
origin (the parallax that makes nearest-elevation rows misplace them).

Notation: H: beams, F: firings, N: boxes, P: points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rvdata.geometry import SE3
from rvdata.sensors import SensorSpec

GROUND = -1
EGO = -2
NO_HIT = -3
STRUCTURE = -4

# Each shot's own timing jitter on the synthetic HDL-32E, in firing steps: with it the
# "neighbour" collision rule keeps ~97.5% of a sweep's points >= 1 m, as it keeps 97.8% of
# real nuScenes sweeps' (18 sweeps of v1.0-mini); without it 99.5%.
SHOT_JITTER_STEPS = 0.2


@dataclass(frozen=True)
class CastBoxes:
    """Boxes to cast against: centers_m (N, 3), half_sizes_m (N, 3) along (length, width,
    height) of a box turned by yaw_rad (N,) about z, reflectivity (N,), owner (N,):
    an actor index >= 0, or STRUCTURE, or EGO."""

    centers_m: NDArray[np.float64]
    half_sizes_m: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]
    reflectivity: NDArray[np.float64]
    owner: NDArray[np.int64]


@dataclass(frozen=True)
class LaserOptics:
    """Where the lasers really are (row order: row 0 = the highest beam): optical_z_m (H,)
    each beam's optical centre above the sensor frame's origin along its z axis;
    elevation_offset_rad (H,) each beam's true elevation minus the spec's nominal one
    (calibration); firings vary per sweep uniformly by +- firing_spread around the nominal
    count; each firing's azimuth gets normal noise of azimuth_jitter_steps firing steps;
    azimuth_offset_rad (H,) or None: each beam's azimuth offset (rad; a vendor's staggered
    beams); firing_offset_steps (H,) or None: each beam's shot time within its firing, in
    firing steps (lasers that fire one after another); each shot (beam x firing) gets normal
    noise of shot_jitter_steps firing steps on top.
    ``ideal`` is a textbook sensor."""

    optical_z_m: NDArray[np.float64]
    elevation_offset_rad: NDArray[np.float64]
    firing_spread: int = 0
    azimuth_jitter_steps: float = 0.0
    azimuth_offset_rad: NDArray[np.float64] | None = None  # (H,) each beam's azimuth minus its firing's
    firing_offset_steps: NDArray[np.float64] | None = None  # (H,) each beam's shot time in its firing, in steps
    shot_jitter_steps: float = 0.0  # std of each shot's own azimuth noise, in firing steps

    @staticmethod
    def ideal(height: int) -> LaserOptics:
        return LaserOptics(np.zeros(height), np.zeros(height))

    @staticmethod
    def spread(height: int, offset_m: float, elevation_error_deg: float, *, block_error_deg: float = 0.5,
               firing_spread: int = 1, azimuth_jitter_steps: float = 0.05,
               shot_jitter_steps: float = SHOT_JITTER_STEPS) -> LaserOptics:
        """A smooth calibration over the beams, so that neighbouring lasers shift alike (as on
        real sweeps, where nearest-elevation rows misplace many points but lose few to
        collisions): optical centres from -offset_m (highest beam) to +offset_m (lowest),
        true elevations from -elevation_error_deg to +elevation_error_deg off nominal, plus
        block_error_deg on the block of beams at rows H/2 .. H/2 + 5H/32 (rows 16-20 of 32),
        whose ground points at 6-10 m then leave their nominal row. The lasers fire in the
        HDL-32E's order (``firing_sequence_offsets``) and each shot jitters by
        shot_jitter_steps."""
        ramp = np.linspace(-1.0, 1.0, height) if height > 1 else np.zeros(1)
        block = np.zeros(height)
        lo = height // 2
        block[lo: lo + max(1, round(5 * height / 32))] = block_error_deg
        return LaserOptics(offset_m * ramp, np.deg2rad(elevation_error_deg * ramp + block),
                           firing_spread, azimuth_jitter_steps,
                           firing_offset_steps=firing_sequence_offsets(height), shot_jitter_steps=shot_jitter_steps)


def firing_sequence_offsets(height: int) -> NDArray[np.float64]:
    """(H,) per row (row 0 = highest), each laser's shot time within its firing, in firing
    steps (so its azimuth offset is this times the step 2 pi / F): the lasers
    fire one after another, laser id i at i / 40 of the cycle (the HDL-32E: 1.152 us of a
    46.08 us cycle), and laser ids interleave the halves of the beams: id 2k is the k-th beam
    from the bottom, id 2k+1 the k-th of the upper half (as the HDL-32E's calibration lists
    them)."""
    rows_from_bottom = np.arange(height)
    half = (height + 1) // 2
    laser_id = np.where(rows_from_bottom < half, 2 * rows_from_bottom, 2 * (rows_from_bottom - half) + 1)
    fraction = laser_id / (1.25 * height)  # 32 lasers in 32 / 40 of the cycle
    return fraction[::-1].astype(np.float64)  # row order: row 0 = the highest beam


@dataclass(frozen=True)
class Scan:
    """points_sensor (P, 5) float32 x, y, z, intensity, ring (ring 0 = lowest beam), one
    point per ray: P = H * F in firing order (firing f's beams at rows f*H .. f*H+H-1, the
    highest beam first); returned (P,) the ray gave a return (else the point is the ray's
    optical centre with intensity 0); owner (P,) what each point hit (NO_HIT, EGO for
    no-returns); actor_rays (A,) rays that reach actor a if nothing were in front of it;
    actor_returns (A,) rays whose nearest hit is actor a."""

    points_sensor: NDArray[np.float32]
    returned: NDArray[np.bool_]
    owner: NDArray[np.int64]
    actor_rays: NDArray[np.int64]
    actor_returns: NDArray[np.int64]


@dataclass(frozen=True)
class SelfOcclusion:
    """Rays blocked by the ego's own body, tabulated per beam over fine azimuth bins of the
    sensor frame (the body is rigid with the sensor, so one table serves every sweep).
    blocked (H, B)."""

    blocked: NDArray[np.bool_]

    @staticmethod
    def of_body(spec: SensorSpec, ego_SE3_sensor: SE3, centers_ego_m: NDArray[np.float64],
                half_sizes_ego_m: NDArray[np.float64], bins: int = 8192,
                optics: LaserOptics | None = None) -> SelfOcclusion:
        """Body parts are axis-aligned boxes of the ego frame: centers / half sizes (K, 3);
        each beam's ray starts at its optical centre (``optics``; None: the origin)."""
        az = (np.arange(bins) + 0.5) * (2.0 * np.pi / bins)
        el = spec.elevations_rad + (0.0 if optics is None else optics.elevation_offset_rad)
        d = np.empty((len(el), bins, 3))
        d[..., 0] = np.cos(el)[:, None] * np.cos(az)[None, :]
        d[..., 1] = np.cos(el)[:, None] * np.sin(az)[None, :]
        d[..., 2] = np.sin(el)[:, None]
        d = d @ ego_SE3_sensor.rotation.T  # ego frame
        z_off = np.zeros(len(el)) if optics is None else optics.optical_z_m
        o = (ego_SE3_sensor.translation[None, :] + z_off[:, None] * ego_SE3_sensor.rotation[:, 2][None, :])[:, None, :]
        blocked = np.zeros((len(el), bins), dtype=bool)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            for c, h in zip(np.asarray(centers_ego_m), np.asarray(half_sizes_ego_m), strict=True):
                t1 = (c - h - o) * inv
                t2 = (c + h - o) * inv
                t_near = np.max(np.minimum(t1, t2), axis=-1)
                t_far = np.min(np.maximum(t1, t2), axis=-1)
                blocked |= (t_near <= t_far) & (t_far > 0)
        return SelfOcclusion(blocked)

    def mask(self, az_rad: NDArray[np.float64]) -> NDArray[np.bool_]:
        """(F,) firing azimuths or (H, F) shot azimuths in the sensor frame -> (H, F) blocked rays."""
        bins = self.blocked.shape[1]
        idx = np.floor((az_rad % (2.0 * np.pi)) / (2.0 * np.pi) * bins).astype(np.int64) % bins
        if idx.ndim == 1:
            return self.blocked[:, idx]
        return np.take_along_axis(self.blocked, idx, axis=1)


def _ground_reflectivity(xy: NDArray[np.float64], block_m: float) -> NDArray[np.float64]:
    """Asphalt, lane paint, sidewalk and block interior, from position on the road grid."""
    off = (xy + 0.5 * block_m) % block_m - 0.5 * block_m  # offset from the nearest centre lines
    ax, ay = np.abs(off[..., 0]), np.abs(off[..., 1])
    horizontal = ay < ax  # nearest road runs along x
    lateral = np.where(horizontal, ay, ax)
    along = np.where(horizontal, xy[..., 0], xy[..., 1])
    refl = np.where(lateral <= 9.5, 0.10, np.where(lateral <= 13.5, 0.25, 0.18))
    in_junction = (ax <= 9.5) & (ay <= 9.5)
    paint = (lateral < 0.12) | ((np.abs(lateral - 3.5) < 0.08) & (along % 9.0 < 3.0))
    return np.where(paint & ~in_junction, 0.6, refl)


def cast(
    spec: SensorSpec,
    firings: int,
    global_SE3_sensor: SE3,
    boxes: CastBoxes,
    num_actors: int,
    rng: np.random.Generator,
    *,
    self_occlusion: SelfOcclusion | None,
    max_range_m: float,
    range_noise_m: float,
    dropout_rate: float,
    block_m: float,
    optics: LaserOptics | None = None,
) -> Scan:
    """One sweep from the sensor pose global_SE3_sensor: every firing, no-returns included."""
    optics = LaserOptics.ideal(spec.height) if optics is None else optics
    n_beams = spec.height
    n_fire = firings + (int(rng.integers(-optics.firing_spread, optics.firing_spread + 1))
                        if optics.firing_spread else 0)
    step = 2.0 * np.pi / n_fire
    az0 = float(rng.uniform(-np.pi, np.pi))
    az = az0 + step * np.arange(n_fire)  # (F,)
    if optics.azimuth_jitter_steps > 0:
        az = az + rng.normal(0.0, optics.azimuth_jitter_steps * step, size=n_fire)
    shot_az = np.broadcast_to(az[None, :], (n_beams, n_fire))  # (H, F) each shot's azimuth
    beam_offset = np.zeros(n_beams)
    if optics.azimuth_offset_rad is not None:
        beam_offset = beam_offset + np.asarray(optics.azimuth_offset_rad, np.float64)
    if optics.firing_offset_steps is not None:
        beam_offset = beam_offset + step * np.asarray(optics.firing_offset_steps, np.float64)
    if np.any(beam_offset):
        shot_az = shot_az + beam_offset[:, None]
    if optics.shot_jitter_steps > 0:
        shot_az = shot_az + rng.normal(0.0, optics.shot_jitter_steps * step, size=(n_beams, n_fire))
    el = spec.elevations_rad + optics.elevation_offset_rad  # (H,) true elevations, descending
    dirs_s = np.empty((n_beams, n_fire, 3))
    dirs_s[..., 0] = np.cos(el)[:, None] * np.cos(shot_az)
    dirs_s[..., 1] = np.cos(el)[:, None] * np.sin(shot_az)
    dirs_s[..., 2] = np.sin(el)[:, None]
    rot = global_SE3_sensor.rotation
    origin = global_SE3_sensor.translation
    dirs_g = dirs_s @ rot.T  # (H, F, 3)
    z_off = np.asarray(optics.optical_z_m, np.float64)  # (H,)
    beam_origin = origin[None, :] + z_off[:, None] * rot[:, 2][None, :]  # (H, 3) optical centres, global

    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs_g[..., 2] < -1e-9, -beam_origin[:, 2:3] / dirs_g[..., 2], np.inf)
    best_t = t_ground
    owner = np.where(np.isfinite(t_ground), GROUND, NO_HIT).astype(np.int64)
    gxy = beam_origin[:, None, :2] + np.where(np.isfinite(t_ground), t_ground, 0.0)[..., None] * dirs_g[..., :2]
    refl = _ground_reflectivity(gxy, block_m)
    cos_inc = np.abs(dirs_g[..., 2])
    if self_occlusion is not None:
        owner[self_occlusion.mask(shot_az)] = EGO

    n_rays = n_beams * n_fire
    spread_steps = (optics.azimuth_jitter_steps + optics.shot_jitter_steps
                    + float(np.max(np.abs(beam_offset), initial=0.0)) / step / 6.0)
    pairs = _ray_box_pairs(boxes, origin, rot, el, az0, step, n_fire, max_range_m,
                           float(np.max(np.abs(z_off), initial=0.0)), spread_steps)
    box_of, row, col = pairs
    ray = row * n_fire + col
    open_ray = owner.ravel()[ray] != EGO  # rays the ego body blocks need no box test
    box_of, row, col, ray = box_of[open_ray], row[open_ray], col[open_ray], ray[open_ray]
    d = dirs_g[row, col]  # (Q, 3) for Q ray-box pairs
    cy, sy = np.cos(boxes.yaw_rad[box_of]), np.sin(boxes.yaw_rad[box_of])
    oc = beam_origin[row] - boxes.centers_m[box_of]
    o_loc = np.stack([cy * oc[:, 0] + sy * oc[:, 1], -sy * oc[:, 0] + cy * oc[:, 1], oc[:, 2]], axis=-1)
    d_loc = np.stack([cy * d[:, 0] + sy * d[:, 1], -sy * d[:, 0] + cy * d[:, 1], d[:, 2]], axis=-1)
    half = boxes.half_sizes_m[box_of]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d_loc
        t1 = (-half - o_loc) * inv
        t2 = (half - o_loc) * inv
    t_lo = np.minimum(t1, t2)  # (Q, 3)
    t_near = np.max(t_lo, axis=1)
    t_far = np.min(np.maximum(t1, t2), axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    h_idx = np.flatnonzero(hit)
    h_ray, h_t, h_box = ray[h_idx], t_near[h_idx], box_of[h_idx]
    h_owner = boxes.owner[h_box]

    actor_rays = np.zeros(num_actors, dtype=np.int64)
    is_actor = h_owner >= 0
    if is_actor.any():
        key = np.unique(h_owner[is_actor] * n_rays + h_ray[is_actor])
        actor_rays = np.bincount(key // n_rays, minlength=num_actors)[:num_actors].astype(np.int64)

    # nearest box hit per ray (ties: the lower box index), then against the ground
    t_min = np.full(n_rays, np.inf)
    np.minimum.at(t_min, h_ray, h_t)
    at_min = np.flatnonzero(h_t == t_min[h_ray])
    _, first_of_ray = np.unique(h_ray[at_min], return_index=True)
    first = at_min[first_of_ray]
    w_ray, w_t = h_ray[first], h_t[first]
    closer = w_t < best_t.ravel()[w_ray]
    w = h_idx[first[closer]]  # winning pairs
    w_ray = w_ray[closer]
    best_t.ravel()[w_ray] = t_near[w]
    owner.ravel()[w_ray] = boxes.owner[box_of[w]]
    refl.ravel()[w_ray] = boxes.reflectivity[box_of[w]]
    face = np.argmax(t_lo[w], axis=1)
    cos_inc.ravel()[w_ray] = np.abs(d_loc[w, face])

    valid = (owner != NO_HIT) & (owner != EGO) & (best_t <= max_range_m) & (best_t >= spec.min_range_m)
    t = np.where(valid, best_t, 0.0)
    p_drop = dropout_rate + 0.5 * (1.0 - refl) * (t / max_range_m) ** 4 + 0.5 * (cos_inc < 0.05)
    keep = valid & (rng.random(valid.shape) >= p_drop)
    r = np.where(keep, t + rng.normal(0.0, range_noise_m, size=t.shape), 0.0)
    inten = 255.0 * refl * (0.2 + 0.8 * cos_inc) * np.exp(-t / 120.0) + rng.normal(0.0, 1.5, size=t.shape)
    inten = np.where(keep, np.clip(np.round(inten), 0.0, 255.0), 0.0)
    # sensor output order: firing by firing, beams within a firing (highest first)
    xyz = r[..., None] * dirs_s  # (H, F, 3) from each beam's optical centre
    xyz[..., 2] += z_off[:, None]
    pts = np.empty((n_fire, n_beams, 5), dtype=np.float32)
    pts[..., 0:3] = xyz.transpose(1, 0, 2)
    pts[..., 3] = inten.T
    pts[..., 4] = (n_beams - 1 - np.arange(n_beams))[None, :]
    own = np.where(keep, owner, np.where(owner == EGO, EGO, NO_HIT)).T.ravel()
    won = np.bincount(owner[valid & (owner >= 0)], minlength=num_actors)[:num_actors]
    return Scan(pts.reshape(-1, 5), keep.T.ravel(), own, actor_rays, won.astype(np.int64))


def _ray_box_pairs(
    boxes: CastBoxes,
    origin: NDArray[np.float64],
    rot: NDArray[np.float64],
    el: NDArray[np.float64],
    az0: float,
    step: float,
    n_fire: int,
    max_range_m: float,
    max_optical_z_m: float = 0.0,
    azimuth_jitter_steps: float = 0.0,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Candidate (box, row, col) triples: for every box within range, the beams of its
    elevation window times the firings of its azimuth window (both padded by a margin that
    covers the optical centres' offsets and the azimuth jitter)."""
    n_beams = len(el)
    cy, sy = np.cos(boxes.yaw_rad), np.sin(boxes.yaw_rad)
    h = boxes.half_sizes_m
    oc = origin[None, :] - boxes.centers_m
    lx = cy * oc[:, 0] + sy * oc[:, 1]
    ly = -sy * oc[:, 0] + cy * oc[:, 1]
    d_min = np.hypot(np.maximum(np.abs(lx) - h[:, 0], 0.0), np.maximum(np.abs(ly) - h[:, 1], 0.0))
    keep = d_min <= max_range_m
    inside = d_min < 0.5  # the sensor over or in the box (the ego): every ray
    signs = np.array([[sx, sy_, sz] for sx in (-1, 1) for sy_ in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    local = signs[None] * h[:, None, :]  # (N, 8, 3)
    corners = np.stack([cy[:, None] * local[..., 0] - sy[:, None] * local[..., 1],
                        sy[:, None] * local[..., 0] + cy[:, None] * local[..., 1], local[..., 2]], axis=-1)
    cs = (corners + boxes.centers_m[:, None, :] - origin) @ rot  # (N, 8, 3) in the sensor frame
    a = np.arctan2(cs[..., 1], cs[..., 0])
    mean = cs.mean(axis=1)
    ac = np.arctan2(mean[:, 1], mean[:, 0])
    rel = (a - ac[:, None] + np.pi) % (2 * np.pi) - np.pi
    margin_az = (2.0 + 6.0 * azimuth_jitter_steps) * step
    k_lo = np.ceil((ac + rel.min(axis=1) - margin_az - az0) / step).astype(np.int64)
    k_hi = np.floor((ac + rel.max(axis=1) + margin_az - az0) / step).astype(np.int64)
    n_cols = np.minimum(k_hi - k_lo + 1, n_fire)
    d_max = np.max(np.hypot(cs[..., 0], cs[..., 1]), axis=1)
    z_top = boxes.centers_m[:, 2] + h[:, 2] - origin[2]
    z_bot = boxes.centers_m[:, 2] - h[:, 2] - origin[2]
    margin_el = np.deg2rad(1.5) + np.arctan2(max_optical_z_m, np.maximum(d_min, 0.25))
    el_hi = np.arctan2(z_top, np.where(z_top > 0, d_min, d_max)) + margin_el
    el_lo = np.arctan2(z_bot, np.where(z_bot < 0, d_min, d_max)) - margin_el
    # elevations descend: rows r0 .. r1-1 have el_lo <= el <= el_hi
    r0 = np.searchsorted(-el, -el_hi, side="left")
    r1 = np.searchsorted(-el, -el_lo, side="right")
    r0 = np.where(inside, 0, r0)
    r1 = np.where(inside, n_beams, r1)
    k_lo = np.where(inside, 0, k_lo)
    n_cols = np.where(inside, n_fire, n_cols)
    n_rows = np.maximum(r1 - r0, 0)
    counts = np.where(keep, n_rows * np.maximum(n_cols, 0), 0)
    total = int(counts.sum())
    box_of = np.repeat(np.arange(len(counts)), counts)
    j = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    nc = n_cols[box_of]
    row = r0[box_of] + j // nc
    col = (k_lo[box_of] + j % nc) % n_fire
    return box_of, row, col
