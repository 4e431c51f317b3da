"""Compiled float32 loops for rvdata/derive.py: the same operations, in the same order.

Each loop fuses what derive.py's numpy reference does in 10-30 whole-array passes into one
pass over the cells, with exactly the float32 operations of schemas/SPEC.md section 5 in
the same order (IEEE multiply, add, subtract and sqrt are correctly rounded, so the bits
are those of the numpy passes; numba emits no fused multiply-add and no reassociation
without ``fastmath``, which is never set). The transcendental functions (cos, sin, atan2)
stay numpy ufuncs, called by derive.py: their float32 implementations are numpy's own.
tests/rvdata/test_derive_kernels.py compares both paths bit for bit on real samples.

Without numba (or with ``RVDATA_NUMBA=0``) ``AVAILABLE`` is False and derive.py runs its
numpy passes. Compiled code is cached beside this file (numba ``cache=True``).

Notation: P = H * W cells of one sweep.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

_ZERO = np.float32(0.0)
_ONE = np.float32(1.0)
_PI = np.float32(np.pi)
_TWO_PI = np.float32(2.0) * _PI

points_pass: Any = None
current_pass: Any = None
azimuth_fix: Any = None
offset_pass: Any = None


def _points_pass(r: Any, cos_el: Any, sin_el: Any, cos_az: Any, sin_az: Any, valid: Any,
                 x: Any, y: Any, z: Any, vf: Any) -> None:
    """rxy = r cos(el); (x, y, z) = (rxy cos(az), rxy sin(az), r sin(el)); vf = valid."""
    for i in range(r.shape[0]):
        rxy = r[i] * cos_el[i]
        x[i] = rxy * cos_az[i]
        y[i] = rxy * sin_az[i]
        z[i] = r[i] * sin_el[i]
        vf[i] = _ONE if valid[i] else _ZERO


def _current_pass(m: Any, x: Any, y: Any, z: Any, vf: Any, out_range: Any, qx: Any, qy: Any) -> None:
    """q = m @ (x, y, z, 1) (left to right); out_range = sqrt(q.q) * vf + 0; keeps
    qx, qy for numpy's atan2."""
    m00, m01, m02, m03 = m[0, 0], m[0, 1], m[0, 2], m[0, 3]
    m10, m11, m12, m13 = m[1, 0], m[1, 1], m[1, 2], m[1, 3]
    m20, m21, m22, m23 = m[2, 0], m[2, 1], m[2, 2], m[2, 3]
    for i in range(x.shape[0]):
        a, b, c = x[i], y[i], z[i]
        px = a * m00 + b * m01 + c * m02 + m03
        py = a * m10 + b * m11 + c * m12 + m13
        pz = a * m20 + b * m21 + c * m22 + m23
        s = px * px + py * py + pz * pz
        out_range[i] = np.sqrt(s) * vf[i] + _ZERO
        qx[i] = px
        qy[i] = py


def _azimuth_fix(a: Any, vf: Any, out: Any) -> None:
    """atan2's (-pi, pi] -> [-pi, pi) (pi - 2 pi = -pi exactly), then * vf + 0."""
    for i in range(a.shape[0]):
        t = a[i]
        t = t - _TWO_PI if t >= _PI else t - _ZERO
        out[i] = t * vf[i] + _ZERO


def _offset_pass(m: Any, sx: Any, sy: Any, sz: Any, qx: Any, qy: Any, qz: Any, cos_d: Any,
                 sin_d: Any, vf_d: Any, index: Any, out: Any, gathered: Any) -> None:
    """out[:, i] = R_z(-theta_i) (m @ s[index[i]] - q_i) * mask + 0, mask = vf_d[i]
    where index[i] >= 0 else 0; a negative index wraps (numpy take, mode="wrap").
    ``gathered``: (3, P) scratch."""
    m00, m01, m02, m03 = m[0, 0], m[0, 1], m[0, 2], m[0, 3]
    m10, m11, m12, m13 = m[1, 0], m[1, 1], m[1, 2], m[1, 3]
    m20, m21, m22, m23 = m[2, 0], m[2, 1], m[2, 2], m[2, 3]
    n = sx.shape[0]
    o0, o1, o2 = out[0], out[1], out[2]
    g0, g1, g2 = gathered[0], gathered[1], gathered[2]
    for i in range(n):  # the gather first, then a loop that vectorizes
        j = index[i]
        jj = j + n if j < 0 else j
        if jj < 0 or jj >= n:
            jj = j % n
        g0[i], g1[i], g2[i] = sx[jj], sy[jj], sz[jj]
    for i in range(n):
        a, b, c = g0[i], g1[i], g2[i]
        dx = (a * m00 + b * m01 + c * m02 + m03) - qx[i]
        dy = (a * m10 + b * m11 + c * m12 + m13) - qy[i]
        dz = (a * m20 + b * m21 + c * m22 + m23) - qz[i]
        mf = vf_d[i] if index[i] >= 0 else _ZERO
        co, si = cos_d[i], sin_d[i]
        o0[i] = (co * dx + si * dy) * mf + _ZERO
        o1[i] = ((-si) * dx + co * dy) * mf + _ZERO
        o2[i] = dz * mf + _ZERO


def _compile() -> bool:
    """Compile the loops (numba, cached beside this file; without a writable place for the
    cache, uncached); False without numba."""
    global points_pass, current_pass, azimuth_fix, offset_pass
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency; numpy fallback
        return False
    fns = (_points_pass, _current_pass, _azimuth_fix, _offset_pass)
    for cache in (True, False):
        try:
            jit = numba.njit(cache=cache, nogil=True, boundscheck=False, error_model="numpy")
            points_pass, current_pass, azimuth_fix, offset_pass = (jit(f) for f in fns)
            return True
        except RuntimeError:  # "cannot cache function ...: no locator available"
            continue
    return False  # pragma: no cover


AVAILABLE = os.environ.get("RVDATA_NUMBA", "1") != "0" and _compile()
