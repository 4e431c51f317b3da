"""Fixtures shared by the whole test run live in tests/fixtures/*.py, one module per area.

The suite runs single-threaded math (set before numpy / torch load): on a 2-core CI machine
the tests' own worker processes (process pools, Ray, DDP ranks) already use the cores, and
oversubscribed intra-op threads made the model tests several times slower.
"""

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

pytest_plugins = [
    "tests.fixtures.synth",
    "tests.fixtures.s3",
    "tests.fixtures.cache",
    "tests.fixtures.ray",
    "tests.fixtures.faults",
]
