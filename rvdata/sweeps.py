"""Raw LiDAR sweep files: nuScenes ``.pcd.bin`` reading and the non-finite point check.

A nuScenes ``.pcd.bin`` is a headerless little-endian float32 array of N rows of
(x, y, z, intensity, ring) in the sensor frame: ring is the laser that fired the point
(a whole number, 0 = the lowest laser: the hdl32 profile's ring order puts it in row
H-1-ring), and every firing is written, no-returns as points within 1 m of the origin. Rows
are returned exactly as stored: ``point_index`` in the cache indexes them, so nothing is
dropped here (the rings are checked against the profile where it is known: rvdata.rings,
rvdata.range_view.native_image).

Notation: N: points of one sweep.
"""

from __future__ import annotations

import logging
import os

import numpy as np
from numpy.typing import NDArray

from rvdata.errors import InputError

logger = logging.getLogger(__name__)

POINT_FIELDS = ("x_m", "y_m", "z_m", "intensity", "ring")
_ROW_BYTES = 4 * len(POINT_FIELDS)


def _check_size(size: int, path: str, scene: str | None) -> None:
    if size == 0:
        raise InputError("sweep file is empty (0 bytes, expected float32 (N, 5) points)",
                         path=path, scene=scene)
    if size % _ROW_BYTES:
        raise InputError(
            f"expected float32 (N, 5) points, file has {size} bytes "
            f"(not a multiple of {_ROW_BYTES})",
            path=path, scene=scene,
        )


def read_pcd_bin(path: str, *, scene: str | None = None) -> NDArray[np.float32]:
    """Read a ``.pcd.bin`` sweep -> (N, 5) float32 (x, y, z, intensity, ring), raw rows.

    ``path`` is a local path or any fsspec URL (``s3://...``). Raises InputError naming
    the file and the scene for a missing file, an empty file, or a size that is not a
    whole number of 20-byte rows.
    """
    if "://" in path:
        return _read_url(path, scene)
    try:
        size = os.stat(path).st_size
    except FileNotFoundError:
        raise InputError("sweep file not found", path=path, scene=scene) from None
    except OSError as e:
        raise InputError(f"cannot read sweep file: {e.strerror}", path=path, scene=scene) from None
    _check_size(size, path, scene)
    try:
        data = np.fromfile(path, dtype="<f4")
    except OSError as e:
        raise InputError(f"cannot read sweep file: {e}", path=path, scene=scene) from None
    if data.size * 4 != size:  # the file changed under us
        raise InputError(f"short read: {data.size * 4} of {size} bytes", path=path, scene=scene)
    return data.reshape(-1, len(POINT_FIELDS)).astype(np.float32, copy=False)


def _read_url(url: str, scene: str | None) -> NDArray[np.float32]:
    import fsspec

    try:
        with fsspec.open(url, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise InputError("sweep file not found", path=url, scene=scene) from None
    except OSError as e:
        raise InputError(f"cannot read sweep file: {e}", path=url, scene=scene) from None
    _check_size(len(raw), url, scene)
    return np.frombuffer(raw, dtype="<f4").reshape(-1, len(POINT_FIELDS)).astype(np.float32)


def count_nonfinite(
    points: NDArray[np.float32],
    *,
    max_fraction: float,
    path: str,
    scene: str | None = None,
) -> int:
    """Number of rows whose x, y or z is not finite (the projection drops those rows).

    points: (N, >=3). Raises InputError when the sweep has no points or when more than
    ``max_fraction`` of its rows are non-finite (a broken sweep, not a few bad returns).
    """
    if points.ndim != 2 or points.shape[1] < 3:
        raise InputError(f"expected (N, 5) points, got shape {points.shape}", path=path, scene=scene)
    n = len(points)
    if n == 0:
        raise InputError("sweep has no points", path=path, scene=scene)
    bad = int(n - np.count_nonzero(np.isfinite(points[:, :3]).all(axis=1)))
    if bad > max_fraction * n:
        raise InputError(
            f"{bad} of {n} points are non-finite (more than max_nonfinite_fraction = {max_fraction})",
            path=path, scene=scene,
        )
    if bad:
        logger.debug("%s: %d of %d points non-finite", path, bad, n)
    return bad
