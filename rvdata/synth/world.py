"""The synthetic world of one scene: static structures, the ego's drive, and traffic.

Everything is in a flat global frame (ground z = 0). Static structures are oriented boxes
(buildings and walls along blocks, poles on sidewalks). Vehicles and cycles are actors on
lane routes, or parked at the curb. Actors are accepted greedily so that no two footprints
(nor the ego's) ever overlap.

Notation: N: structures, A: actors, T: time steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rvdata.synth import roads
from rvdata.synth.config import SynthConfig
from rvdata.synth.motion import DriverPlan, drive
from rvdata.synth.names import MINI_SCENES, MINI_VAL_SCENES
from rvdata.synth.roads import Route

# Ego: a Renault Zoe as in nuScenes; the ego origin is the rear axle on the ground.
EGO_SIZE_LWH_M = (4.084, 1.730, 1.562)
EGO_CENTER_X_M = 1.10  # box centre ahead of the rear axle
EGO_PROFILES = ("start", "cruise", "turn", "stop_and_go")

# (category, weight, (l lo, l hi), (w lo, w hi), (h lo, h hi), (cruise lo, cruise hi) m/s)
VEHICLE_TYPES = (
    ("vehicle.car", 0.64, (4.0, 5.0), (1.75, 2.05), (1.45, 1.80), (3.0, 20.0)),
    ("vehicle.truck", 0.12, (5.5, 9.0), (2.2, 2.6), (2.4, 3.4), (3.0, 15.0)),
    ("vehicle.bus.rigid", 0.05, (10.5, 12.5), (2.6, 2.9), (3.2, 3.6), (3.0, 13.0)),
    ("vehicle.bus.bendy", 0.02, (16.5, 18.0), (2.6, 2.9), (3.2, 3.5), (3.0, 11.0)),
    ("vehicle.trailer", 0.04, (8.0, 12.5), (2.4, 2.6), (3.3, 3.9), (2.0, 12.0)),
    ("vehicle.construction", 0.04, (5.0, 7.0), (2.4, 2.6), (2.8, 3.4), (1.0, 8.0)),
    ("vehicle.emergency.police", 0.06, (4.6, 5.1), (1.85, 2.05), (1.5, 1.8), (5.0, 20.0)),
    ("vehicle.emergency.ambulance", 0.03, (5.5, 6.5), (2.1, 2.4), (2.5, 2.9), (5.0, 18.0)),
)
CYCLE_TYPES = (
    ("vehicle.bicycle", 0.5, (1.6, 1.9), (0.5, 0.7), (1.5, 1.8), (2.0, 7.0)),
    ("vehicle.motorcycle", 0.5, (1.9, 2.3), (0.7, 0.9), (1.4, 1.6), (4.0, 14.0)),
)
PEDESTRIAN = ("human.pedestrian.adult", 1.0, (0.65, 0.85), (0.55, 0.65), (1.55, 1.90), (0.8, 1.8))
SIDEWALK_WALK_OFFSET_M = 11.5  # walking line, between the poles and the buildings
MAX_CIRCLES = 6
CLEARANCE_M = 0.3


@dataclass(frozen=True)
class Structures:
    """Static oriented boxes: centers_m (N, 3), half_sizes_m (N, 3) along (length, width,
    height), yaw_rad (N,), reflectivity (N,) in [0, 1], kind (N,) 0 building, 1 wall, 2 pole."""

    centers_m: NDArray[np.float64]
    half_sizes_m: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]
    reflectivity: NDArray[np.float64]
    kind: NDArray[np.int8]

    def __len__(self) -> int:
        return len(self.yaw_rad)


@dataclass(frozen=True)
class Actor:
    """One traffic participant. size_lwh_m is its annotation box; behaviour is one of
    moving, stopping, waiting, parked (vehicles, cycles), moving, standing (pedestrians)."""

    category: str
    size_lwh_m: tuple[float, float, float]
    behaviour: str
    reflectivity: float


@dataclass(frozen=True)
class World:
    """A scene's world and motion on the time grid times_s (T,).

    ego_xy_m (T, 2) rear-axle position, ego_yaw_rad (T,), ego_speed_mps (T,);
    actor_xy_m (A, T, 2) box centres, actor_yaw_rad (A, T), actor_speed_mps (A, T)."""

    profile: str
    structures: Structures
    actors: tuple[Actor, ...]
    times_s: NDArray[np.float64]
    ego_xy_m: NDArray[np.float64]
    ego_yaw_rad: NDArray[np.float64]
    ego_speed_mps: NDArray[np.float64]
    actor_xy_m: NDArray[np.float64]
    actor_yaw_rad: NDArray[np.float64]
    actor_speed_mps: NDArray[np.float64]


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _sample_route(route: Route, s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    return route.pose_at(s)


# ----------------------------------------------------------------------------- ego


def _ego_drive(profile: str, cfg: SynthConfig, rng: np.random.Generator, origin_xy: NDArray[np.float64]) -> tuple[
        Route, DriverPlan, int, float]:
    """Route and plan of the ego for a profile. Returns (route, plan, start dir, lane offset)."""
    block = cfg.block_size_m
    dur = cfg.seconds
    k0 = int(rng.integers(4))
    d0 = roads.direction(k0)
    if profile == "cruise":
        cruise = _u(rng, (19.0, 23.0))
        plan = DriverPlan(cruise, cruise - _u(rng, (0.0, 3.0)))
        offset = roads.LANE_OFFSETS_M[int(rng.integers(2))]
        along = _u(rng, (0.0, block))
        turn, p_turn = "straight", 0.0
    elif profile == "start":
        cruise = _u(rng, (10.0, 14.0))
        plan = DriverPlan(cruise, 0.0, hold_until_s=min(_u(rng, (0.8, 2.5)), 0.3 * dur))
        turn = ("straight", "left", "right")[int(rng.integers(3))]
        offset = 5.25 if turn == "right" else 1.75
        along = -(roads.CURB_OFFSET_M + 3.0) if turn != "right" else -(offset + roads.turn_radius(offset, True) + 1.0)
        p_turn = 0.2
    elif profile == "turn":
        cruise = _u(rng, (9.0, 12.0))
        plan = DriverPlan(cruise, cruise)
        turn = ("left", "right")[int(rng.integers(2))]
        offset = 5.25 if turn == "right" else 1.75
        lead = float(np.clip(cruise * 0.3 * dur, 15.0, 0.6 * block))
        arc_start = offset + roads.turn_radius(offset, True) if turn == "right" else roads.CURB_OFFSET_M
        along = -arc_start - lead
        p_turn = 0.2
    else:  # stop_and_go
        cruise = _u(rng, (11.0, 15.0))
        t_stop = 0.3 * dur
        wait = cruise / 3.0 + _u(rng, (1.0, 3.0))  # brake to a halt (3 m/s^2), then wait
        plan = DriverPlan(cruise, cruise, stop_from_s=t_stop, stop_to_s=t_stop + wait)
        offset = roads.LANE_OFFSETS_M[int(rng.integers(2))]
        along = _u(rng, (0.0, block))
        turn, p_turn = "straight", 0.1
    # a point on the road through origin_xy (an intersection), `along` metres from it
    start = roads.lane_point(origin_xy + along * d0, k0, offset)
    length = cruise * dur + 120.0
    route = roads.build_route(start, k0, offset, length, block, rng, p_turn, p_turn, first_turn=turn)
    return route, plan, k0, offset


# ----------------------------------------------------------------------------- structures


def _block_structures(i: int, j: int, cfg: SynthConfig, seed: int, scene_index: int) -> list[tuple]:
    rng = np.random.default_rng([seed, scene_index, 7, i + 10_000, j + 10_000])
    block = cfg.block_size_m
    x0, y0 = i * block, j * block
    lo, hi = roads.BUILDING_OFFSET_M, block - roads.BUILDING_OFFSET_M
    out: list[tuple] = []  # (cx, cy, cz, hl, hw, hh, yaw, refl, kind)
    style = rng.random()
    for side in range(4):  # 0: south (along +x), 1: east, 2: north, 3: west
        cursor = lo
        while cursor < hi - 4.0:
            if style < 0.8:
                length = min(_u(rng, (8.0, 30.0)), hi - cursor)
                depth = _u(rng, (8.0, 20.0))
                height = _u(rng, (3.0, 6.0)) if rng.random() < 0.75 else _u(rng, (6.0, 25.0))
                setback = _u(rng, (0.0, 3.0))
                kind, refl = 0, _u(rng, (0.25, 0.7))
            else:
                length = min(_u(rng, (10.0, 40.0)), hi - cursor)
                depth, height, setback = 0.3, _u(rng, (1.2, 2.5)), 0.0
                kind, refl = 1, _u(rng, (0.2, 0.5))
            a = cursor + 0.5 * length  # along the side
            b = lo + setback + 0.5 * depth  # inward from the road centre line
            if side == 0:
                cx, cy, yaw = x0 + a, y0 + b, 0.0
            elif side == 1:
                cx, cy, yaw = x0 + block - b, y0 + a, 0.5 * np.pi
            elif side == 2:
                cx, cy, yaw = x0 + block - a, y0 + block - b, 0.0
            else:
                cx, cy, yaw = x0 + b, y0 + block - a, 0.5 * np.pi
            out.append((cx, cy, 0.5 * height, 0.5 * length, 0.5 * depth, 0.5 * height, yaw, refl, kind))
            cursor += length + (_u(rng, (2.0, 10.0)) if rng.random() < 0.5 else 0.0)
        # poles along the sidewalk of this side
        a = _u(rng, (roads.CURB_OFFSET_M + 3.0, 25.0))
        while a < block - roads.CURB_OFFSET_M - 3.0:
            b = roads.CURB_OFFSET_M + 0.6
            if side == 0:
                cx, cy = x0 + a, y0 + b
            elif side == 1:
                cx, cy = x0 + block - b, y0 + a
            elif side == 2:
                cx, cy = x0 + block - a, y0 + block - b
            else:
                cx, cy = x0 + b, y0 + block - a
            h = _u(rng, (5.0, 9.0))
            refl = 0.95 if rng.random() < 0.2 else 0.4
            out.append((cx, cy, 0.5 * h, 0.15, 0.15, 0.5 * h, 0.0, refl, 2))
            a += _u(rng, (18.0, 32.0))
    return out


def _structures_near(route_xy: NDArray[np.float64], cfg: SynthConfig, seed: int, scene_index: int) -> Structures:
    block = cfg.block_size_m
    cells: set[tuple[int, int]] = set()
    reach = int(np.ceil(cfg.max_range_m / block))
    for x, y in route_xy[::20]:
        ci, cj = int(np.floor(x / block)), int(np.floor(y / block))
        for di in range(-reach, reach + 1):
            for dj in range(-reach, reach + 1):
                cells.add((ci + di, cj + dj))
    rows: list[tuple] = []
    for i, j in sorted(cells):
        rows += _block_structures(i, j, cfg, seed, scene_index)
    a = np.array(rows, dtype=np.float64).reshape(-1, 9)
    return Structures(a[:, 0:3], a[:, 3:6], a[:, 6], a[:, 7], a[:, 8].astype(np.int8))


# ----------------------------------------------------------------------------- actors


def _pick_type(rng: np.random.Generator, types: tuple) -> tuple:
    w = np.array([t[1] for t in types])
    return types[int(rng.choice(len(types), p=w / w.sum()))]


def _road_point(route: Route, k0: int, offset0: float, s: float) -> tuple[NDArray[np.float64], int] | None:
    """Centre-line point and travel direction abeam the ego route at arc length s (s < 0: behind)."""
    if s < 0:
        d = roads.direction(k0)
        p = route.xy_m[0] + s * d
        return p + offset0 * roads.left_of(d), k0
    s = min(s, route.length_m)
    i = int(np.searchsorted(route.s_m, s))
    i = min(i, len(route.s_m) - 1)
    if route.curvature_per_m[max(i - 1, 0): i + 2].max() > 0:
        return None
    xy, h = route.pose_at(np.array([s]))
    k = int(np.round(h[0] / (0.5 * np.pi))) % 4
    return xy[0] + offset0 * roads.left_of(roads.direction(k)), k


def _candidate(rng: np.random.Generator, cfg: SynthConfig, ego_route: Route, k0: int, offset0: float,
               ego_end_s: float, cycle: bool) -> tuple[Actor, Route, DriverPlan] | None:
    block, dur = cfg.block_size_m, cfg.seconds
    cat, _, l_r, w_r, h_r, v_r = _pick_type(rng, CYCLE_TYPES if cycle else VEHICLE_TYPES)
    size = (_u(rng, l_r), _u(rng, w_r), _u(rng, h_r))
    refl = _u(rng, (0.15, 0.8))
    relation = rng.choice(["same", "oncoming", "crossing", "parked"], p=[0.25, 0.3, 0.15, 0.3])
    s_spawn = _u(rng, (-40.0, ego_end_s + (90.0 if relation == "oncoming" else 50.0)))
    found = _road_point(ego_route, k0, offset0, s_spawn)
    if found is None:
        return None
    q, k = found
    if relation == "parked":
        side = int(rng.integers(2))
        kk = k if side == 0 else (k + 2) % 4
        d = roads.direction(kk)
        u = float(q @ d)
        to_int = abs((u + 0.5 * block) % block - 0.5 * block)
        if to_int < roads.CURB_OFFSET_M + 0.5 * size[0] + 3.0:
            return None
        xy = roads.lane_point(q, kk, roads.CURB_OFFSET_M - 0.5 * size[1] - 0.3)
        yaw = float(np.arctan2(d[1], d[0]))
        behaviour = "parked"
        return Actor(cat, size, behaviour, refl), roads.static_route(xy, yaw), DriverPlan(0.0, 0.0)
    cruise = _u(rng, v_r)
    offset = 5.25 if cycle else roads.LANE_OFFSETS_M[int(rng.integers(2))]
    if relation == "same":
        start = roads.lane_point(q, k, offset)
    elif relation == "oncoming":
        k = (k + 2) % 4
        start = roads.lane_point(q, k, offset)
    else:  # crossing: on a perpendicular road, heading for the next intersection of the ego's road
        d = roads.direction(k)
        u = float(q @ d)
        c = np.ceil(u / block) * block
        center = q + (c - u) * d
        k = (k + (1 if rng.random() < 0.5 else 3)) % 4
        dc = roads.direction(k)
        start = roads.lane_point(center - _u(rng, (15.0, 60.0)) * dc, k, offset)
    r = rng.random()
    if r < 0.7:
        behaviour, plan = "moving", DriverPlan(cruise, cruise)
    elif r < 0.9:
        t0 = _u(rng, (0.0, dur))
        wait = cruise / 3.0 + _u(rng, (0.5, 4.0))
        behaviour, plan = "stopping", DriverPlan(cruise, cruise, stop_from_s=t0, stop_to_s=t0 + wait)
    else:
        behaviour, plan = "waiting", DriverPlan(cruise, 0.0, hold_until_s=_u(rng, (0.0, 0.5 * dur)))
    route = roads.build_route(start, k, offset, cruise * dur + 30.0, block, rng)
    return Actor(cat, size, behaviour, refl), route, plan


def _pedestrian(rng: np.random.Generator, cfg: SynthConfig, ego_route: Route, k0: int, offset0: float,
                ego_end_s: float) -> tuple[Actor, Route, DriverPlan] | None:
    """A pedestrian on a sidewalk of the ego's road, walking along it (and over crossings) or standing."""
    cat, _, l_r, w_r, h_r, v_r = PEDESTRIAN
    size = (_u(rng, l_r), _u(rng, w_r), _u(rng, h_r))
    found = _road_point(ego_route, k0, offset0, _u(rng, (-30.0, ego_end_s + 40.0)))
    if found is None:
        return None
    q, k = found
    k = k if rng.random() < 0.5 else (k + 2) % 4
    start = roads.lane_point(q, k, SIDEWALK_WALK_OFFSET_M)
    refl = _u(rng, (0.2, 0.6))
    if rng.random() < 0.25:
        d = roads.direction(k)
        return (Actor(cat, size, "standing", refl), roads.static_route(start, float(np.arctan2(d[1], d[0]))),
                DriverPlan(0.0, 0.0))
    speed = _u(rng, v_r)
    return Actor(cat, size, "moving", refl), roads.straight_route(start, k, speed * cfg.seconds + 5.0), \
        DriverPlan(speed, speed)


def _circles(xy: NDArray[np.float64], yaw: NDArray[np.float64], length: float, width: float) -> tuple[
        NDArray[np.float64], float]:
    """(T, 2), (T,) -> (T, MAX_CIRCLES, 2) circle centres covering the footprint, and the radius."""
    n = min(MAX_CIRCLES, int(np.ceil(length / width)) + 1)
    off = np.linspace(-0.5 * length + 0.5 * width, 0.5 * length - 0.5 * width, n)
    off = np.concatenate([off, np.full(MAX_CIRCLES - n, off[-1])])
    d = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)  # (T, 2)
    centres = xy[:, None, :] + off[None, :, None] * d[:, None, :]
    radius = float(np.hypot(0.5 * width, 0.5 * length / n)) + 0.5 * CLEARANCE_M
    return centres, radius


def ego_profile(scene_index: int) -> str:
    """The ego's speed profile of scene ``scene_index``, stratified over the v1.0-mini split.

    The profiles cycle over the mini_train positions of MINI_SCENES (start, cruise, turn,
    stop_and_go, ...) and, separately, over its mini_val positions from cruise on (cruise,
    turn), so every mini_val scene drives a profile that mini_train holds too once a dataset
    has 5 scenes or more: the held-out scene is a scene of the training distribution, as the
    real mini_val is. Cycling by index alone made the one mini_val scene of a 5-scene dataset
    the only 20 m/s cruise, a speed training never saw. The first two scenes (start, cruise)
    are the same under both rules. Beyond the ten mini positions the profiles cycle by index.
    """
    n = len(EGO_PROFILES)
    if scene_index >= len(MINI_SCENES):
        return EGO_PROFILES[scene_index % n]
    held_out = MINI_SCENES[scene_index] in MINI_VAL_SCENES
    earlier = sum(1 for name in MINI_SCENES[:scene_index] if (name in MINI_VAL_SCENES) == held_out)
    return EGO_PROFILES[(earlier + int(held_out)) % n]


def build_world(scene_index: int, cfg: SynthConfig, *, with_structures: bool = True) -> World:
    """Everything that moves or stands in scene `scene_index`, on a 50 ms time grid.

    with_structures=False leaves the static structures out (nothing to ray-cast them for);
    the traffic does not depend on them.
    """
    seed = cfg.seed
    rng = np.random.default_rng([seed, scene_index, 1])
    profile = ego_profile(scene_index)
    block = cfg.block_size_m
    origin = block * rng.integers(3, 15, size=2).astype(np.float64)
    ego_route, ego_plan, k0, offset0 = _ego_drive(profile, cfg, rng, origin)

    dt = 0.05
    times = np.arange(0.0, cfg.seconds + 0.5 + dt / 2, dt)
    ego_s, ego_v = drive([ego_route], [ego_plan], times)
    ego_xy, ego_yaw = ego_route.pose_at(ego_s[0])
    ego_end_s = float(ego_s[0, -1])

    # candidates: vehicles then cycles, each its own random stream so counts do not shift others
    n_vehicles = int(rng.integers(cfg.min_vehicles, cfg.max_vehicles + 1))
    n_cycles = int(rng.integers(cfg.num_cycles[0], cfg.num_cycles[1] + 1))
    n_peds = int(rng.integers(cfg.num_pedestrians[0], cfg.num_pedestrians[1] + 1))
    cands: list[tuple[Actor, Route, DriverPlan]] = []
    kinds: list[str] = []  # vehicle, cycle, pedestrian
    for j in range(3 * (n_vehicles + n_cycles)):
        crng = np.random.default_rng([seed, scene_index, 2, j])
        is_cycle = j % 3 == 0 and j // 3 < 3 * n_cycles
        c = _candidate(crng, cfg, ego_route, k0, offset0, ego_end_s, is_cycle)
        if c is not None:
            cands.append(c)
            kinds.append("cycle" if is_cycle else "vehicle")
    for j in range(3 * n_peds):
        c = _pedestrian(np.random.default_rng([seed, scene_index, 6, j]), cfg, ego_route, k0, offset0, ego_end_s)
        if c is not None:
            cands.append(c)
            kinds.append("pedestrian")
    s_all, v_all = drive([c[1] for c in cands], [c[2] for c in cands], times)
    check = slice(None, None, 2)  # every 0.1 s: crossing traffic cannot jump through a car
    ego_center = ego_xy + EGO_CENTER_X_M * np.stack([np.cos(ego_yaw), np.sin(ego_yaw)], axis=-1)
    # accepted footprints as circle sets over the check times; a cheap bounding-circle test first
    acc_c: list[NDArray[np.float64]] = []
    acc_r: list[float] = []
    acc_mid: list[NDArray[np.float64]] = []
    acc_big: list[float] = []

    def accept(xy: NDArray[np.float64], yaw: NDArray[np.float64], length: float, width: float) -> bool:
        circ, r = _circles(xy, yaw, length, width)
        big = 0.5 * float(np.hypot(length, width)) + CLEARANCE_M
        if acc_c:
            mids = np.stack(acc_mid)  # (B, Tc, 2)
            d2 = np.sum((mids - xy[None]) ** 2, axis=-1)  # (B, Tc)
            close = d2 < (np.array(acc_big)[:, None] + big) ** 2
            for b, t in zip(*np.nonzero(close), strict=True):
                diff = acc_c[b][t][:, None, :] - circ[t][None, :, :]  # (C, C, 2)
                if np.any(np.sum(diff * diff, axis=-1) < (acc_r[b] + r) ** 2):
                    return False
        acc_c.append(circ)
        acc_r.append(r)
        acc_mid.append(xy)
        acc_big.append(big)
        return True

    accept(ego_center[check], ego_yaw[check], EGO_SIZE_LWH_M[0], EGO_SIZE_LWH_M[1])
    chosen: list[int] = []
    poses = []
    quota = {"vehicle": n_vehicles, "cycle": n_cycles, "pedestrian": n_peds}
    taken = dict.fromkeys(quota, 0)
    for a, (actor, route, _plan) in enumerate(cands):
        if taken[kinds[a]] >= quota[kinds[a]]:
            continue
        xy, yaw = route.pose_at(s_all[a])
        if not accept(xy[check], yaw[check], actor.size_lwh_m[0], actor.size_lwh_m[1]):
            continue
        chosen.append(a)
        poses.append((xy, yaw))
        taken[kinds[a]] += 1
    actors = tuple(cands[a][0] for a in chosen)
    n_t = len(times)
    actor_xy = np.array([p[0] for p in poses]).reshape(len(chosen), n_t, 2)
    actor_yaw = np.array([p[1] for p in poses]).reshape(len(chosen), n_t)
    actor_v = v_all[chosen].reshape(len(chosen), n_t)
    if with_structures:
        structures = _structures_near(ego_xy, cfg, seed, scene_index)
    else:
        empty = np.zeros((0, 3))
        structures = Structures(empty, empty, np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int8))
    return World(profile, structures, actors, times, ego_xy, ego_yaw, ego_v[0], actor_xy, actor_yaw, actor_v)
