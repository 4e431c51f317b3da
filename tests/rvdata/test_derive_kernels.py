"""rvdata/derive_kernels.py (compiled loops) against derive.py's numpy passes, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from rvdata import derive, derive_kernels
from rvdata.derive import STORED_KEYS, derive_sample, split_sample
from tests.rvdata.cache_factories import make_sample

pytestmark = pytest.mark.skipif(not derive_kernels.AVAILABLE, reason="numba not installed")


def _both(stored, monkeypatch):
    monkeypatch.setattr(derive, "USE_KERNELS", True)
    fast = {k: np.array(v, copy=True) for k, v in derive_sample(stored).items()}
    monkeypatch.setattr(derive, "USE_KERNELS", False)
    ref = derive_sample(stored)
    return fast, ref


def _assert_bits(fast, ref):
    for k, want in ref.items():
        got = fast[k]
        assert got.dtype == want.dtype, k
        assert got.shape == want.shape, k
        if want.dtype != object:
            assert got.tobytes() == want.tobytes(), f"{k}: {np.count_nonzero(got != want)} values differ"


def test_kernels_give_the_numpy_bits_on_real_samples(tiny_samples, monkeypatch):
    n = 0
    for items in tiny_samples.values():
        for sample, _ in items:
            stored = {k: np.ascontiguousarray(v) for k, v in split_sample(sample).items()}
            fast, ref = _both(stored, monkeypatch)
            _assert_bits(fast, ref)
            _assert_bits(fast, {k: sample[k] for k in ref})  # and the builder's own bits
            n += 1
    assert n >= 3


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_kernels_give_the_numpy_bits_on_edge_values(seed, monkeypatch):
    """Negative zeros, NaN/inf ranges, index -1 and out-of-range indices (numpy take wraps)."""
    sample = make_sample(seed, num_objects=1, H=4, W=16)
    stored = {k: np.array(v, copy=True) for k, v in split_sample(sample).items()}
    rng = np.random.default_rng(seed)
    r = stored["range_m"]
    r[0, 0, :3] = (-0.0, np.inf, np.nan) if seed % 2 else (0.0, 1e-40, -5.0)
    stored["azimuth_rad"][1, 1, :2] = (np.float32(np.pi), -0.0)
    stored["elevation_rad"][2, 2, :2] = (-0.0, np.float32(1e-30))
    wi = stored["warp_index"]
    wi[0, 0, :4] = (-1, -64, 63, 0)
    if seed >= 2:  # values a reader refuses; derive_sample alone still matches numpy's wrap
        wi[1, 0, :2] = (-65, 200)
    stored["current_SE3_sensor"] = stored["current_SE3_sensor"] @ np.diag([1, 1, 1, 1.0])
    stored["current_SE3_sensor"][0, :3, 3] += rng.normal(0, 3, 3)
    fast, ref = _both(stored, monkeypatch)
    _assert_bits(fast, ref)


def test_kernels_are_used_and_can_be_switched_off(monkeypatch):
    """USE_KERNELS False runs numpy only (the flag is what the test above compares)."""
    assert derive.USE_KERNELS
    calls = []
    monkeypatch.setattr(derive_kernels, "offset_pass", lambda *a: calls.append(1) or None)
    monkeypatch.setattr(derive, "USE_KERNELS", False)
    derive_sample(split_sample(make_sample(5)))
    assert calls == []
    assert set(STORED_KEYS) <= set(split_sample(make_sample(5)))


def test_without_numba_derive_runs_its_numpy_passes():
    """RVDATA_NUMBA=0 (or numba missing): AVAILABLE False and the same bits from numpy."""
    import os
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from rvdata import derive, derive_kernels\n"
        "from rvdata.derive import derive_sample, split_sample\n"
        "from tests.rvdata.cache_factories import make_sample\n"
        "assert not derive_kernels.AVAILABLE and not derive.USE_KERNELS\n"
        "s = make_sample(7)\n"
        "got = derive_sample(split_sample(s))\n"
        "assert all(got[k].tobytes() == s[k].tobytes() for k in s if s[k].dtype != object)\n"
    )
    env = {**os.environ, "RVDATA_NUMBA": "0"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
