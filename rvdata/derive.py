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


def _workspace(K: int, P: int) -> dict[str, NDArray[Any]]:
    """Per-thread scratch arrays for one (K, P), reused across calls."""
    cache = getattr(_scratch, "arrays", None)
    if cache is None or cache["key"] != (K, P):
        cache = {
            "key": (K, P),
            "xyz": np.empty((3, K, P), _F32),
            "cos_az": np.empty((K, P), _F32),
            "sin_az": np.empty((K, P), _F32),
            "neg_sin": np.empty((K, P), _F32),
            "trig": np.empty((K, P), _F32),
            "sin_el": np.empty((K, P), _F32),
            "vf": np.empty((K, P), _F32),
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


def derive_sample(stored: dict[str, Any], *, out: dict[str, NDArray[Any]] | None = None) -> dict[str, Any]:
    """Stored arrays -> the full contract dict (new dict; stored arrays are reused, not copied).

    ``stored`` holds STORED_KEYS, and optionally any of OPTIONAL_STORED_KEYS (then taken
    as given instead of computed: a cache may store them to read faster).
    ``out`` optionally holds preallocated ``features``, ``valid``, ``warp_offset`` and
    ``current_offset`` arrays (C-contiguous, contract dtypes and shapes, e.g. from
    ``allocate_derived``); they are fully overwritten. An optional stored array that is
    already the ``out`` array (or a view of it) is not copied.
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
                     current=not have_current, offsets=not have_offsets)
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
    ws: dict[str, NDArray[Any]],
    *,
    current: bool,
    offsets: bool,
) -> None:
    K, _, H, W = features.shape
    P = H * W
    valid_flat = valid.reshape(K, P)
    vf = ws["vf"]
    poses = np.asarray(stored["current_SE3_sensor"], dtype=np.float64)  # (K, 4, 4)
    r = features[:, 0].reshape(K, P)
    az = features[:, 1].reshape(K, P)
    el = features[:, 5].reshape(K, P)
    fast = USE_KERNELS and _kernels.AVAILABLE

    # Points of every cell (zeros for empty cells: their stored channels are 0).
    xyz, cos_az, sin_az, trig = ws["xyz"], ws["cos_az"], ws["sin_az"], ws["trig"]
    np.cos(az, out=cos_az)
    np.sin(az, out=sin_az)
    if fast:  # the same products, in one compiled pass
        np.cos(el, out=trig)
        np.sin(el, out=ws["sin_el"])
        _kernels.points_pass(r.reshape(-1), trig.reshape(-1), ws["sin_el"].reshape(-1), cos_az.reshape(-1),
                             sin_az.reshape(-1), valid_flat.reshape(-1), xyz[0].reshape(-1),
                             xyz[1].reshape(-1), xyz[2].reshape(-1), vf.reshape(-1))
    else:
        _numpy_points(r, el, cos_az, sin_az, valid_flat, xyz, vf, ws)
    _derive_rest(stored, features, valid, warp_offset, current_offset, ws, poses, fast,
                 current=current, offsets=offsets)


def _numpy_points(r: NDArray[np.float32], el: NDArray[np.float32], cos_az: NDArray[np.float32],
                  sin_az: NDArray[np.float32], valid_flat: NDArray[np.bool_], xyz: NDArray[np.float32],
                  vf: NDArray[np.float32], ws: dict[str, NDArray[Any]]) -> None:
    """The reference passes: points of every cell and the valid mask as 1.0 / 0.0."""
    np.copyto(vf, valid_flat)  # (K, P) 1.0 / 0.0
    np.negative(sin_az, out=ws["neg_sin"])
    trig = ws["trig"]
    np.cos(el, out=trig)
    np.multiply(r, trig, out=trig)  # rxy = r cos(el)
    np.multiply(trig, cos_az, out=xyz[0])
    np.multiply(trig, sin_az, out=xyz[1])
    np.sin(el, out=trig)
    np.multiply(r, trig, out=xyz[2])


def _derive_rest(
    stored: dict[str, Any],
    features: NDArray[np.float32],
    valid: NDArray[np.bool_],
    warp_offset: NDArray[np.float32],
    current_offset: NDArray[np.float32],
    ws: dict[str, NDArray[Any]],
    poses: NDArray[np.float64],
    fast: bool,
    *,
    current: bool,
    offsets: bool,
) -> None:
    """The current-view channels and the offsets, from the points in ``ws``."""
    K, _, H, W = features.shape
    P = H * W
    xyz, cos_az, sin_az, vf = ws["xyz"], ws["cos_az"], ws["sin_az"], ws["vf"]
    p, tmp, tmp2 = ws["p"], ws["tmp"], ws["tmp2"]
    for k in range(K if current and fast else 0):
        fk = features[k].reshape(6, P)
        _kernels.current_pass(poses[k].astype(_F32), xyz[0, k], xyz[1, k], xyz[2, k], vf[k], fk[3], p[0], p[1])
        np.arctan2(p[1], p[0], out=tmp)
        _kernels.azimuth_fix(tmp, vf[k], fk[4])
    for k in range(K if current and not fast else 0):
        _affine(poses[k].astype(_F32), xyz[0, k], xyz[1, k], xyz[2, k], p, tmp)  # (3, P) in current
        fk = features[k].reshape(6, P)
        np.multiply(p[0], p[0], out=tmp)
        np.multiply(p[1], p[1], out=tmp2)
        tmp += tmp2
        np.multiply(p[2], p[2], out=tmp2)
        tmp += tmp2
        np.sqrt(tmp, out=tmp)
        np.multiply(tmp, vf[k], out=fk[3])
        fk[3] += _ZERO
        np.arctan2(p[1], p[0], out=tmp)
        # atan2 gives (-pi, pi]; the convention is [-pi, pi): pi - 2 pi = -pi exactly in float32
        np.greater_equal(tmp, _PI, out=ws["mask"])
        np.multiply(ws["mask"], _TWO_PI, out=tmp2)
        tmp -= tmp2
        np.multiply(tmp, vf[k], out=fk[4])
        fk[4] += _ZERO

    warp_index = stored["warp_index"].reshape(K - 1, P)
    current_index = stored["current_index"].reshape(K - 1, P)
    inv = np.linalg.inv(poses)
    src_xyz, mask, mf, index_p = p, ws["mask"], ws["mf"], ws["index"]
    moved = ws["moved"]
    for k in range(K - 1 if offsets else 0):
        for index, d, dst, into_current in (
            (warp_index[k], k + 1, warp_offset[k], False),
            (current_index[k], K - 1, current_offset[k], True),
        ):
            if into_current and d == k + 1 and np.array_equal(index, warp_index[k]):
                dst[...] = warp_offset[k]  # sweep K-2: the same pair, maps and matrix as its warp
                continue
            if fast:
                _kernels.offset_pass((inv[d] @ poses[k]).astype(_F32), xyz[0, k], xyz[1, k], xyz[2, k],
                                     xyz[0, d], xyz[1, d], xyz[2, d], cos_az[d], sin_az[d], vf[d],
                                     index, dst.reshape(3, P), moved)
                continue
            np.copyto(index_p, index)  # take() converts int32 indices on every call otherwise
            for c in range(3):  # gather the source points; -1 wraps to cell P-1, masked below
                np.take(xyz[c, k], index_p, out=src_xyz[c], mode="wrap")
            _affine((inv[d] @ poses[k]).astype(_F32), src_xyz[0], src_xyz[1], src_xyz[2], moved, tmp)
            moved -= xyz[:, d]  # (3, P) p - q
            np.greater_equal(index, 0, out=mask)
            np.multiply(mask, vf[d], out=mf)
            dst_flat = dst.reshape(3, P)
            np.multiply(cos_az[d], moved[0], out=tmp)
            np.multiply(sin_az[d], moved[1], out=tmp2)
            tmp += tmp2
            np.multiply(tmp, mf, out=dst_flat[0])  # radial
            np.multiply(ws["neg_sin"][d], moved[0], out=tmp)
            np.multiply(cos_az[d], moved[1], out=tmp2)
            tmp += tmp2
            np.multiply(tmp, mf, out=dst_flat[1])  # tangential
            np.multiply(moved[2], mf, out=dst_flat[2])  # vertical
            dst_flat += _ZERO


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
