"""Stored arrays <-> the contract dict: what the cache keeps and what is derived at read time.

A sample is fully determined by its *stored* arrays; every other key of the contract
(rvdata/contract.py) is a pure function of them, computed here and nowhere else. The
sample builder produces samples through ``derive_sample`` too, so a reader that stores
only ``STORED_KEYS`` and calls ``derive_sample`` returns exactly what the builder made.

Canonical definitions (part of the rvcache format, schemas/SPEC.md section 5):
* the point of cell (k, row, col) is ``spherical_to_xyz`` of its stored float32 range,
  azimuth and elevation, evaluated in float32 (numpy's float32 ufuncs: 10-20x faster
  than float64 here, and exact to a few micrometres at 100 m);
* valid = point_index >= 0;
* range_current_m / azimuth_current_rad: r and theta of that point moved into current
  with current_SE3_sensor[k] cast to float32, 0 where not valid;
* warp_offset[k] at cell i of sweep k+1 = R_z(-theta_i) (p - q) with p the point of cell
  warp_index[k][i] of sweep k moved into sweep k+1's frame by
  inv(current_SE3_sensor[k+1]) @ current_SE3_sensor[k], q the point of cell i of sweep k+1
  and theta_i its stored azimuth; 0 where either is missing. current_offset the same into
  sweep K-1.

Exact float32 evaluation order (so that any reader reproduces the same bits on the same
platform): a 4x4 transform m (float64, cast to float32) maps (x, y, z) to
``m[c,0]*x + m[c,1]*y + m[c,2]*z + m[c,3]`` evaluated left to right; offsets are
``(c*dx + s*dy, (-s)*dx + c*dy, dz)`` with c, s = cos, sin of theta_i; masked values are
``value * mask + 0`` (mask 1.0 or 0.0), so every derived zero is +0.0.

Speed: everything is dense float32 over all H*W cells (no fancy indexing but one
``take`` per gathered coordinate), scratch arrays are reused per thread, and the outputs
can be written into caller-provided arrays (the cache reader carves them out of one
allocation per sample; many separate fresh allocations cost more in page faults than the
arithmetic).

Notation: K: sweeps, H x W: range image, P = H * W.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rvdata import derive_kernels as _kernels
from rvdata.contract import BY_NAME, CHANNEL_ARRAYS, SAMPLE_KEY_NAMES, SAMPLE_KEYS

# Every list below is read off the catalog (rvdata/contract.py).
SPHERICAL_KEYS = tuple(a.name for a in CHANNEL_ARRAYS if a.stored_v2 == "always")  # each (K, H, W) float32
STORED_KEYS = (*SPHERICAL_KEYS, *(k.name for k in SAMPLE_KEYS if k.stored_v2 == "always"))
DERIVED_KEYS = tuple(k for k in SAMPLE_KEY_NAMES if k not in STORED_KEYS)  # features, valid, offsets
FEATURE_SLOTS = {name: BY_NAME[name].channel for name in SPHERICAL_KEYS}

_F32 = np.float32
_ZERO = np.float32(0.0)
_PI = np.float32(np.pi)
_TWO_PI = np.float32(2.0) * _PI
_scratch = threading.local()
# The compiled loops of rvdata/derive_kernels.py (same operations, same order, same bits);
# False: the numpy passes below (the reference; tests compare both).
USE_KERNELS = _kernels.AVAILABLE


def spherical_to_xyz(
    range_m: NDArray[np.floating], azimuth_rad: NDArray[np.floating], elevation_rad: NDArray[np.floating]
) -> NDArray[np.float32]:
    """(...) x 3 spherical arrays -> (..., 3) float32 points (float32 arithmetic)."""
    r = np.asarray(range_m, dtype=np.float32)
    th = np.asarray(azimuth_rad, dtype=np.float32)
    ph = np.asarray(elevation_rad, dtype=np.float32)
    rxy = r * np.cos(ph)
    return np.stack([rxy * np.cos(th), rxy * np.sin(th), r * np.sin(ph)], axis=-1)


def _workspace(K: int, P: int) -> dict[str, Any]:
    """Per-thread scratch arrays for one (K, P), reused across calls."""
    cache = getattr(_scratch, "arrays", None)
    if cache is None or cache["key"] != (K, P):
        cache = {
            "key": (K, P),
            "points": [new_points(P) for _ in range(K)],
            "trig": np.empty(P, _F32),
            "sin_el": np.empty(P, _F32),
            "p": np.empty((3, P), _F32),
            "moved": np.empty((3, P), _F32),
            "tmp": np.empty(P, _F32),
            "tmp2": np.empty(P, _F32),
            "mask": np.empty(P, np.bool_),
            "index": np.empty(P, np.intp),
            "mf": np.empty(P, _F32),
        }
        _scratch.arrays = cache
    return cache


def new_points(P: int) -> dict[str, NDArray[np.float32]]:
    """Arrays for one sweep's points (see ``sweep_points``)."""
    return {"xyz": np.empty((3, P), _F32), **{n: np.empty(P, _F32) for n in ("cos_az", "sin_az", "neg_sin", "vf")}}


@dataclass
class SweepMemo:
    """What derivation computes from one sweep alone, kept by a caller that serves the same
    sweep to several samples (the cache reader's sweep cache, rvdata/cache/sweep_cache.py).

    ``points``: ``sweep_points`` of the sweep (None until computed); ``warps``: the
    warp_offset into this sweep from its previous sweep, by the float32 bytes of the
    transform (each frame computes that transform from its own poses: equal bytes, equal
    offsets). Both are elementwise functions of the sweep's stored arrays (and of that
    transform), so a reused value is bit for bit the value derivation would compute.
    """

    points: dict[str, NDArray[np.float32]] | None = None
    warps: dict[bytes, NDArray[np.float32]] = field(default_factory=dict)


def sweep_points(r: NDArray[np.float32], az: NDArray[np.float32], el: NDArray[np.float32],
                 valid: NDArray[np.bool_], pts: dict[str, NDArray[np.float32]],
                 ws: dict[str, Any]) -> dict[str, NDArray[np.float32]]:
    """One sweep's cell points (zeros for empty cells: their stored channels are 0), cos and
    sin of the stored azimuths, -sin, and the valid mask as 1.0 / 0.0, into ``pts``. (P,) in."""
    xyz, cos_az, sin_az = pts["xyz"], pts["cos_az"], pts["sin_az"]
    trig = ws["trig"]
    np.cos(az, out=cos_az)
    np.sin(az, out=sin_az)
    np.cos(el, out=trig)
    if USE_KERNELS and _kernels.AVAILABLE:  # the same products, in one compiled pass (no -sin)
        np.sin(el, out=ws["sin_el"])
        _kernels.points_pass(r, trig, ws["sin_el"], cos_az, sin_az, valid, xyz[0], xyz[1], xyz[2], pts["vf"])
        return pts
    np.negative(sin_az, out=pts["neg_sin"])
    np.copyto(pts["vf"], valid)  # 1.0 / 0.0
    np.multiply(r, trig, out=trig)  # rxy = r cos(el)
    np.multiply(trig, cos_az, out=xyz[0])
    np.multiply(trig, sin_az, out=xyz[1])
    np.sin(el, out=trig)
    np.multiply(r, trig, out=xyz[2])
    return pts


def _affine(
    m: NDArray[np.float32], x: NDArray[np.float32], y: NDArray[np.float32], z: NDArray[np.float32],
    out: NDArray[np.float32], tmp: NDArray[np.float32],
) -> None:
    """out[c] = m[c,0]*x + m[c,1]*y + m[c,2]*z + m[c,3], left to right, float32. out: (3, P)."""
    for c in range(3):
        o = out[c]
        np.multiply(x, m[c, 0], out=o)
        np.multiply(y, m[c, 1], out=tmp)
        o += tmp
        np.multiply(z, m[c, 2], out=tmp)
        o += tmp
        o += m[c, 3]


def allocate_derived(K: int, H: int, W: int) -> dict[str, NDArray[Any]]:
    """Output arrays of the derived keys, carved out of one allocation (see module doc)."""
    P = H * W
    n_feat, n_off = K * 6 * P, (K - 1) * 3 * P
    buf = np.empty(4 * (n_feat + 2 * n_off) + K * P, dtype=np.uint8)
    f = buf[: 4 * (n_feat + 2 * n_off)].view(_F32)
    return {
        "features": f[:n_feat].reshape(K, 6, H, W),
        "warp_offset": f[n_feat : n_feat + n_off].reshape(K - 1, 3, H, W),
        "current_offset": f[n_feat + n_off :].reshape(K - 1, 3, H, W),
        "valid": buf[4 * (n_feat + 2 * n_off) :].view(np.bool_).reshape(K, H, W),
    }


CURRENT_KEYS = tuple(a.name for a in CHANNEL_ARRAYS if a.stored_v2 == "optional")  # slots 3, 4
OFFSET_KEYS = tuple(k.name for k in SAMPLE_KEYS if k.stored_v2 == "optional" and k.name != "features")
# Derived arrays a cache may also store (trading bytes for read speed, schemas/SPEC.md).
OPTIONAL_STORED_KEYS = (*CURRENT_KEYS, *OFFSET_KEYS)
FEATURE_SLOTS_ALL = {a.name: a.channel for a in CHANNEL_ARRAYS}


def derive_sample(stored: dict[str, Any], *, out: dict[str, NDArray[Any]] | None = None,
                  memos: list[SweepMemo | None] | None = None) -> dict[str, Any]:
    """Stored arrays -> the full contract dict (new dict; stored arrays are reused, not copied).

    ``stored`` holds STORED_KEYS, and optionally any of OPTIONAL_STORED_KEYS (then taken
    as given instead of computed: a cache may store them to read faster).
    ``out`` optionally holds preallocated ``features``, ``valid``, ``warp_offset`` and
    ``current_offset`` arrays (C-contiguous, contract dtypes and shapes, e.g. from
    ``allocate_derived``); they are fully overwritten. An optional stored array that is
    already the ``out`` array (or a view of it) is not copied.
    ``memos`` optionally holds one SweepMemo (or None) per sweep k: per-sweep values
    computed for an earlier sample that used the same sweep (and are filled for later ones).
    """
    rng = stored["range_m"]
    K, H, W = rng.shape
    P = H * W
    ws = _workspace(K, P)
    o = out if out is not None else allocate_derived(K, H, W)
    features, valid = o["features"], o["valid"]

    np.greater_equal(stored["point_index"], 0, out=valid)  # (K, H, W)
    for name, slot in FEATURE_SLOTS_ALL.items():
        if name in stored:
            _put(stored[name], features[:, slot])
    have_current = all(k in stored for k in CURRENT_KEYS)
    have_offsets = all(k in stored for k in OFFSET_KEYS)
    if have_offsets:
        for name in OFFSET_KEYS:
            _put(stored[name], o[name])
    if not (have_current and have_offsets):
        _derive_into(stored, features, valid, o["warp_offset"], o["current_offset"], ws,
                     current=not have_current, offsets=not have_offsets, memos=memos)
    result = {name: stored[name] for name in STORED_KEYS if name not in SPHERICAL_KEYS}
    result.update(
        features=features, valid=valid, warp_offset=o["warp_offset"],
        current_offset=o["current_offset"],
    )
    return {name: result[name] for name in SAMPLE_KEY_NAMES}


def _put(src: Any, dst: NDArray[Any]) -> None:
    if not (isinstance(src, np.ndarray) and np.may_share_memory(src, dst)):
        dst[...] = src


def _derive_into(
    stored: dict[str, Any],
    features: NDArray[np.float32],  # (K, 6, H, W), spherical slots filled
    valid: NDArray[np.bool_],  # (K, H, W), filled
    warp_offset: NDArray[np.float32],  # (K-1, 3, H, W)
    current_offset: NDArray[np.float32],  # (K-1, 3, H, W)
    ws: dict[str, Any],
    *,
    current: bool,
    offsets: bool,
    memos: list[SweepMemo | None] | None = None,
) -> None:
    K, _, H, W = features.shape
    P = H * W
    valid_flat = valid.reshape(K, P)
    poses = np.asarray(stored["current_SE3_sensor"], dtype=np.float64)  # (K, 4, 4)
    r = features[:, 0].reshape(K, P)
    az = features[:, 1].reshape(K, P)
    el = features[:, 5].reshape(K, P)
    pts = []
    for k in range(K):
        memo = memos[k] if memos is not None else None
        if memo is not None and memo.points is not None:
            pts.append(memo.points)
            continue
        pk = sweep_points(r[k], az[k], el[k], valid_flat[k], new_points(P) if memo else ws["points"][k], ws)
        if memo is not None:
            memo.points = pk
        pts.append(pk)
    fast = USE_KERNELS and _kernels.AVAILABLE
    p, tmp = ws["p"], ws["tmp"]
    for k in range(K if current else 0):
        fk = features[k].reshape(6, P)
        xyz, vf = pts[k]["xyz"], pts[k]["vf"]
        if fast:
            _kernels.current_pass(poses[k].astype(_F32), xyz[0], xyz[1], xyz[2], vf, fk[3], p[0], p[1])
            np.arctan2(p[1], p[0], out=tmp)
            _kernels.azimuth_fix(tmp, vf, fk[4])
        else:
            _numpy_current(poses[k].astype(_F32), xyz, vf, fk[3], fk[4], ws)
    if not offsets:
        return
    warp_index = stored["warp_index"].reshape(K - 1, P)
    current_index = stored["current_index"].reshape(K - 1, P)
    inv = np.linalg.inv(poses)
    for k in range(K - 1):
        m = (inv[k + 1] @ poses[k]).astype(_F32)
        memo = memos[k + 1] if memos is not None else None
        key = m.tobytes()
        dst = warp_offset[k]
        if memo is not None and key in memo.warps:
            dst[...] = memo.warps[key]
        else:
            _offset(pts[k], pts[k + 1], m, warp_index[k], dst.reshape(3, P), ws, fast)
            if memo is not None:
                memo.warps[key] = dst.copy()
    for k in range(K - 1):
        if k == K - 2 and np.array_equal(current_index[k], warp_index[k]):
            current_offset[k] = warp_offset[k]  # sweep K-2: the same pair, maps and matrix as its warp
            continue
        _offset(pts[k], pts[K - 1], (inv[K - 1] @ poses[k]).astype(_F32), current_index[k],
                current_offset[k].reshape(3, P), ws, fast)


def _numpy_current(m: NDArray[np.float32], xyz: NDArray[np.float32], vf: NDArray[np.float32],
                   out_range: NDArray[np.float32], out_az: NDArray[np.float32], ws: dict[str, Any]) -> None:
    """The reference passes of range_current_m / azimuth_current_rad of one sweep."""
    p, tmp, tmp2 = ws["p"], ws["tmp"], ws["tmp2"]
    _affine(m, xyz[0], xyz[1], xyz[2], p, tmp)  # (3, P) in current
    np.multiply(p[0], p[0], out=tmp)
    np.multiply(p[1], p[1], out=tmp2)
    tmp += tmp2
    np.multiply(p[2], p[2], out=tmp2)
    tmp += tmp2
    np.sqrt(tmp, out=tmp)
    np.multiply(tmp, vf, out=out_range)
    out_range += _ZERO
    np.arctan2(p[1], p[0], out=tmp)
    # atan2 gives (-pi, pi]; the convention is [-pi, pi): pi - 2 pi = -pi exactly in float32
    np.greater_equal(tmp, _PI, out=ws["mask"])
    np.multiply(ws["mask"], _TWO_PI, out=tmp2)
    tmp -= tmp2
    np.multiply(tmp, vf, out=out_az)
    out_az += _ZERO


def _offset(src: dict[str, NDArray[np.float32]], dst_pts: dict[str, NDArray[np.float32]],
            m: NDArray[np.float32], index: NDArray[np.int32], dst: NDArray[np.float32],
            ws: dict[str, Any], fast: bool) -> None:
    """dst (3, P) = R_z(-theta_i) (m @ src[index[i]] - dst_pts[i]) * mask + 0 (SPEC.md section 5)."""
    xyz_s, xyz_d = src["xyz"], dst_pts["xyz"]
    cos_d, sin_d, vf_d = dst_pts["cos_az"], dst_pts["sin_az"], dst_pts["vf"]
    moved = ws["moved"]
    if fast:
        _kernels.offset_pass(m, xyz_s[0], xyz_s[1], xyz_s[2], xyz_d[0], xyz_d[1], xyz_d[2],
                             cos_d, sin_d, vf_d, index, dst, moved)
        return
    src_xyz, mask, mf, index_p, tmp, tmp2 = ws["p"], ws["mask"], ws["mf"], ws["index"], ws["tmp"], ws["tmp2"]
    np.copyto(index_p, index)  # take() converts int32 indices on every call otherwise
    for c in range(3):  # gather the source points; -1 wraps to cell P-1, masked below
        np.take(xyz_s[c], index_p, out=src_xyz[c], mode="wrap")
    _affine(m, src_xyz[0], src_xyz[1], src_xyz[2], moved, tmp)
    moved -= xyz_d  # (3, P) p - q
    np.greater_equal(index, 0, out=mask)
    np.multiply(mask, vf_d, out=mf)
    np.multiply(cos_d, moved[0], out=tmp)
    np.multiply(sin_d, moved[1], out=tmp2)
    tmp += tmp2
    np.multiply(tmp, mf, out=dst[0])  # radial
    np.multiply(dst_pts["neg_sin"], moved[0], out=tmp)
    np.multiply(cos_d, moved[1], out=tmp2)
    tmp += tmp2
    np.multiply(tmp, mf, out=dst[1])  # tangential
    np.multiply(moved[2], mf, out=dst[2])  # vertical
    dst += _ZERO


def split_sample(sample: dict[str, Any], optional: tuple[str, ...] = ()) -> dict[str, Any]:
    """The contract dict -> its stored arrays (views, not copies).

    ``optional``: OPTIONAL_STORED_KEYS to include as well.
    """
    unknown = set(optional) - set(OPTIONAL_STORED_KEYS)
    if unknown:
        raise ValueError(f"not optional stored keys: {sorted(unknown)}")
    f = sample["features"]
    stored = {name: f[:, slot] for name, slot in FEATURE_SLOTS_ALL.items()
              if name in FEATURE_SLOTS or name in optional}
    stored.update({k: sample[k] for k in STORED_KEYS if k not in SPHERICAL_KEYS})
    stored.update({k: sample[k] for k in OFFSET_KEYS if k in optional})
    return stored
