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


# The longest test files first: pytest-xdist (`make test`) hands out tests in this order, so
# that no worker is left alone with a long one at the end.
LONGEST_FIRST = (
    "tests/rvmodel/test_overfit.py",
    "tests/test_readme_tour.py",
    "tests/pipelines/test_build.py",
    "tests/rvdata/test_fuzz_cache.py",
    "tests/rvdata/test_cache_tables.py",
    "tests/rvmodel/test_train.py",
    "tests/pipelines/test_build_damaged.py",
)


def pytest_collection_modifyitems(config, items):  # type: ignore[no-untyped-def]
    rank = {path: i for i, path in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))
