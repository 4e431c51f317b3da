"""Rings checked against the points: does each recorded ring sit at its row's elevation?

A sweep that records its lasers (``ring``) gets its native rows from the profile's ring
order (``SensorSpec.ring_to_row``). That is right only if the profile is the sensor's and its
ring order the driver's. This module measures it from the points themselves, not from the
ring -> row map: per ring, the median elevation of its far points (``r >= far_m`` from the
beams' origin, where it is nearest to the beam's true elevation), seen from the beams'
origin as the profile gives it (``beam_origin_m``, ``beam_origin_z_m``), against the
elevation of the row the ring maps to. A ring with too few far points (the lowest lasers
of a car-top sensor meet the ground within a few metres) is measured on its points beyond
``NEAR_M`` instead, with ``NEAR_TOLERANCE`` times the tolerance (parallax grows near).

A ring agrees when the two lie within ``tolerance_deg(row)``: the gap to the nearer
neighbouring beam, and never less than ``MIN_TOLERANCE_DEG`` (1 deg). A full gap, not half
of one, and a floor in degrees: real lasers sit a fraction of a degree off their nominal
elevation, and seen from the frame origin their points shift further (nuScenes' HDL-32E:
up to ~0.7 deg on a block of lasers), whatever the beam gap; what the check is for (a
flipped ring order, another sensor's profile, a ring beyond H) puts rings degrees off.
``rings_close`` counts the rings within half a gap, the stricter figure the reports give.

A ring beyond the profile's H, a flipped ring order (ouster-ros counts from the top, the
velodyne driver from the bottom) or another sensor's profile fails that way: ``check_rings``
raises one InputError line naming the sensor, the ring and both elevations. Rings with
fewer than ``MIN_FAR_POINTS`` points beyond ``NEAR_M`` are not measured.

Notation: N: points of a sweep, H: beams.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rvdata.errors import InputError
from rvdata.sensors import SensorSpec

FAR_M = 5.0  # a ring is measured on its points at least this far from the beams' origin
NEAR_M = 2.5  # ... or, with too few of those, on its points at least this far
MIN_FAR_POINTS = 20  # points a ring needs to be measured
NEAR_TOLERANCE = 2.0  # a ring measured on near points may be this many gaps off
MIN_TOLERANCE_DEG = 1.0  # real lasers and their parallax: a fraction of a degree whatever the beam gap
SAMPLE_POINTS = 8192  # a sweep with more points is measured on every k-th of them


@dataclass(frozen=True)
class RingAgreement:
    """Per sweep: rings recorded, rings measured, and the worst ring (largest |measured -
    profile| relative to its tolerance; -1 when none was measured). ``bad_ring`` is the
    first disagreeing ring (-1: all agree); ``beyond`` rings recorded but beyond H."""

    sensor: str
    height: int  # the profile's H
    rings_recorded: int
    rings_measured: int
    rings_agree: int
    rings_close: int  # measured within half the gap to the nearer neighbour
    worst_ring: int
    worst_measured_deg: float
    worst_profile_deg: float
    bad_ring: int
    bad_measured_deg: float
    bad_profile_deg: float
    bad_tolerance_deg: float
    beyond: tuple[float, ...]  # recorded rings that are no ring of the profile (beyond H, negative, not whole)
    agreeing: tuple[int, ...] = ()  # the measured rings that agree

    @property
    def ok(self) -> bool:
        return self.bad_ring < 0 and not self.beyond

    @property
    def worst_error_deg(self) -> float:
        return abs(self.worst_measured_deg - self.worst_profile_deg) if self.worst_ring >= 0 else 0.0

    def describe(self) -> str:
        """One line: why the rings disagree with the profile (or that they agree)."""
        if self.beyond:
            r = self.beyond[0]
            seen = ("too few points to measure" if np.isnan(self.bad_measured_deg)
                    else f"its points' median elevation {self.bad_measured_deg:+.2f} deg")
            return (f"ring {r:g} is not a laser of sensor {self.sensor!r} (rings 0..{self.height - 1}; "
                    f"{seen}): the log's lasers are not this profile's")
        if self.bad_ring >= 0:
            return (f"ring {self.bad_ring} does not fit sensor {self.sensor!r}: its points' median "
                    f"elevation is {self.bad_measured_deg:+.2f} deg, the profile's row for it "
                    f"{self.bad_profile_deg:+.2f} deg (tolerance {self.bad_tolerance_deg:.2f} deg): a wrong "
                    "profile, or the ring order flipped (ring 0 = the lowest or the highest laser)?")
        return (f"rings agree with sensor {self.sensor!r}: {self.rings_measured} of {self.rings_recorded} measured, "
                f"{self.rings_close} within half a beam gap, worst {self.worst_error_deg:.2f} deg off (ring {self.worst_ring})")


def tolerance_deg(spec: SensorSpec) -> NDArray[np.float64]:
    """(H,) the agreement tolerance of each row: the gap to its nearer neighbour."""
    el = np.asarray(spec.elevations_deg, np.float64)
    if len(el) == 1:
        return np.full(1, 1.0)
    gaps = -np.diff(el)
    nearer = np.minimum(np.r_[gaps[0], gaps], np.r_[gaps, gaps[-1]])
    return np.maximum(nearer, MIN_TOLERANCE_DEG)


def ring_elevations(points_sensor: ArrayLike, rings: ArrayLike, spec: SensorSpec, *, far_m: float = FAR_M,
                    near_m: float = NEAR_M, min_points: int = MIN_FAR_POINTS
                    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
    """-> (R,) the rings measured, (R,) the median elevation (deg) of each one's points seen
    from the beams' origin of the ring's row, (R,) whether that median is over far points
    (>= far_m; else over the points >= near_m, for a ring with fewer than ``min_points``
    far ones). Rings with fewer than ``min_points`` points >= near_m are left out. A sweep
    of more than 2 SAMPLE_POINTS points is measured on every k-th point (k about
    N / SAMPLE_POINTS and prime to H, so a sweep stored firing by firing gives every ring
    its share)."""
    p = np.asarray(points_sensor)
    ring = np.asarray(rings, np.float64)
    stride = len(p) // SAMPLE_POINTS  # a median needs no more points
    if stride > 1:
        stride |= 1
        while math.gcd(stride, spec.height) != 1:  # a firing-ordered sweep gives every ring its share
            stride += 2
        p, ring = p[::stride], ring[::stride]
    x, y, z = (np.asarray(p[:, c], np.float64) for c in range(3))
    rows = spec.ring_to_row(ring)
    if spec.beam_origin_z_m:
        z0 = np.asarray(spec.beam_origin_z_m, np.float64)
        z = z - np.where(rows >= 0, z0[np.maximum(rows, 0)], 0.0)
    rho = np.hypot(x, y) - spec.beam_origin_m
    with np.errstate(invalid="ignore"):
        dist = np.hypot(rho, z)
        use = np.isfinite(ring) & np.isfinite(dist) & (dist >= near_m) & (rho > 0)
    empty = (np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool))
    if not use.any():
        return empty
    r, d = ring[use], dist[use]
    phi = np.degrees(np.arctan2(z[use], rho[use]))
    order = np.lexsort((phi, r))  # by ring, then elevation
    r, d, phi = r[order], d[order], phi[order]
    starts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
    ends = np.r_[starts[1:], len(r)]
    out_r, out_el, out_far = [], [], []
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        if b - a < min_points:
            continue
        far = np.flatnonzero(d[a:b] >= far_m) + a
        is_far = len(far) >= min_points
        at = far if is_far else np.arange(a, b)
        n = len(at)
        out_r.append(int(r[a]) if r[a] == np.floor(r[a]) else -1)
        out_el.append(0.5 * float(phi[at[(n - 1) // 2]] + phi[at[n // 2]]))  # the median
        out_far.append(is_far)
    if not out_r:
        return empty
    return np.asarray(out_r, np.int64), np.asarray(out_el), np.asarray(out_far, bool)


def ring_agreement(spec: SensorSpec, points_sensor: ArrayLike, rings: ArrayLike, *, far_m: float = FAR_M,
                   min_points: int = MIN_FAR_POINTS) -> RingAgreement:
    """How one sweep's recorded rings agree with the profile (module docstring).
    ``rings`` (N,): each point's ring as the driver numbers it, NaN where none."""
    ring = np.asarray(rings, np.float64)
    rows = spec.ring_to_row(ring)
    beyond = tuple(float(v) for v in np.unique(ring[(rows < 0) & ~np.isnan(ring)]))
    recorded = int(np.count_nonzero(np.bincount(rows[rows >= 0], minlength=spec.height))) + len(beyond)
    measured_r, measured_el, measured_far = ring_elevations(points_sensor, ring, spec, far_m=far_m,
                                                            min_points=min_points)
    if beyond:
        r0 = beyond[0]
        sel = (measured_r == r0) if np.isfinite(r0) and r0 == np.floor(r0) else np.zeros(len(measured_r), bool)
        el = float(measured_el[sel][0]) if sel.any() else float("nan")
        return RingAgreement(spec.name, spec.height, recorded, len(measured_r), 0, 0, -1, np.nan, np.nan,
                             -1, el, np.nan, np.nan, beyond)
    rows = spec.ring_to_row(measured_r)  # all in 0..H-1 here
    profile = np.asarray(spec.elevations_deg, np.float64)[rows] if len(rows) else np.zeros(0)
    tol = tolerance_deg(spec)[rows] * np.where(measured_far, 1.0, NEAR_TOLERANCE) if len(rows) else np.zeros(0)
    err = np.abs(measured_el - profile)
    agree = err <= tol
    worst = int(np.argmax(err / tol)) if len(err) else -1
    bad = np.flatnonzero(~agree)
    b = int(bad[np.argmax(err[bad] / tol[bad])]) if bad.size else -1
    return RingAgreement(
        spec.name, spec.height, recorded, len(measured_r), int(agree.sum()), int((err <= tol / 2).sum()),
        int(measured_r[worst]) if worst >= 0 else -1,
        float(measured_el[worst]) if worst >= 0 else np.nan,
        float(profile[worst]) if worst >= 0 else np.nan,
        int(measured_r[b]) if b >= 0 else -1,
        float(measured_el[b]) if b >= 0 else np.nan,
        float(profile[b]) if b >= 0 else np.nan,
        float(tol[b]) if b >= 0 else np.nan,
        (),
        tuple(int(v) for v in measured_r[agree]),
    )


def check_rings(spec: SensorSpec, points_sensor: ArrayLike, rings: ArrayLike, *, scene: str | None,
                source: str | None, far_m: float = FAR_M) -> RingAgreement:
    """ring_agreement, raising one InputError line (naming the scene, the source file, the
    sensor, the ring and both elevations) when a ring disagrees or lies beyond H."""
    agreement = ring_agreement(spec, points_sensor, rings, far_m=far_m)
    if not agreement.ok:
        raise InputError(agreement.describe(), path=source, scene=scene)
    return agreement
