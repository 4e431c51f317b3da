"""A script that opens a cache and exits ends with exit status 0, every time.

pyarrow reading Parquet from a Python file object could abort the interpreter at exit
("terminate called without an active exception", SIGABRT, exit 134) in 1-40% of runs
(apache/arrow#34314, #39162); rvdata reads the manifest's bytes itself and hands pyarrow a
buffer. Measured before the fix on the project machine: 1 abort in 30 runs, 3 at a time.
The loop runs fresh interpreters, BATCH at a time (load makes the abort likelier): 8 in the
default suite and 24 more in the slow one (`make test-all`): 32 runs catch a 1-in-30 abort
with probability 0.66.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.rvdata.test_cache import _parts, _write

REPO = Path(__file__).resolve().parents[2]
BATCH = 4

_SCRIPT = """
import sys
import rvdata
cache = rvdata.open_cache(sys.argv[1])
assert len(cache) == 5 and cache.manifest.num_rows == 5
sample = cache[len(cache) - 1]
assert sample["features"].shape[0] == 3
"""


@pytest.mark.parametrize("runs", [8, pytest.param(24, marks=pytest.mark.slow)])
def test_open_and_exit_never_aborts(tmp_path, runs):
    url = str(tmp_path / "cache")
    _write(url, _parts())
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    codes: list[tuple[int, str]] = []
    t0 = time.perf_counter()
    for start in range(0, runs, BATCH):
        procs = [subprocess.Popen([sys.executable, "-c", _SCRIPT, url], cwd=str(REPO), env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                 for _ in range(min(BATCH, runs - start))]
        for p in procs:
            _, err = p.communicate(timeout=120)
            codes.append((p.returncode, err.decode(errors="replace")[-500:]))
    bad = [(rc, err) for rc, err in codes if rc != 0]
    assert len(codes) == runs
    assert not bad, f"{len(bad)} of {runs} runs failed (in {time.perf_counter() - t0:.0f} s): {bad[:3]}"
