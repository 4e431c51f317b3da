"""rvdata: LiDAR logs to a range-view training cache. numpy only; never imports torch."""

from rvdata.errors import ConfigError, CorruptionError, InputError, RVDataError, SchemaError

__version__ = "0.2.0"  # pyproject.toml and docs/CHANGELOG.md (tests/test_packaging.py)

__all__ = [
    "ConfigError",
    "CorruptionError",
    "InputError",
    "RVDataError",
    "SchemaError",
    "open_cache",
]


def open_cache(url: str, **storage_options: object):  # type: ignore[no-untyped-def]
    """Open an rvcache at any fsspec URL (see rvdata.cache.open_cache)."""
    from rvdata.cache import open_cache as _open

    return _open(url, **storage_options)
