"""Where things live in an rvcache, and the few storage primitives every module shares.

```
CACHE/rvcache.json                     format name + version, sensor, config, array tables
CACHE/manifest.parquet                 one row per sample; written last (readers see only it)
CACHE/parts/<part>.<attempt>.zarr/     Zarr v3 group: one write attempt of one part
CACHE/parts/<part>.commit.json         commit marker of <part>, written last by its writer
```

Object stores have no atomic rename, so a part is made visible by a single small PUT (its
commit marker) after all of its data was written under a unique attempt name. Local disk
uses the same layout (a marker is written to a temporary name and renamed), so one code
path serves every fsspec URL.
"""

from __future__ import annotations

import json
import logging
import os
import random
import re
import time
import uuid
from collections.abc import Callable
from typing import Any, TypeVar

import fsspec
from fsspec.implementations.local import LocalFileSystem

from rvdata.cache.limits import GROUP_RE, MAX_JSON_BYTES
from rvdata.errors import ConfigError, SchemaError

logger = logging.getLogger(__name__)
T = TypeVar("T")

METADATA_NAME = "rvcache.json"
MANIFEST_NAME = "manifest.parquet"
PARTS_DIR = "parts"
COMMIT_SUFFIX = ".commit.json"
GROUP_SUFFIX = ".zarr"

_PART_ID = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]*$")


def check_part_id(part_id: str) -> str:
    """A part id is a file name: letters, digits, '-', '_', '.', not starting with '.'."""
    if not isinstance(part_id, str) or not _PART_ID.match(part_id) or len(part_id) > 200:
        raise ConfigError(
            f"part id {part_id!r}: expected 1-200 characters of [A-Za-z0-9_.-], not starting with '.'"
        )
    return part_id


def new_attempt() -> str:
    return uuid.uuid4().hex[:12]


def group_name(part_id: str, attempt: str) -> str:
    """Path of a part's group relative to the cache root."""
    return f"{PARTS_DIR}/{part_id}.{attempt}{GROUP_SUFFIX}"


def marker_name(part_id: str) -> str:
    return f"{PARTS_DIR}/{part_id}{COMMIT_SUFFIX}"


# Object stores fail a share of requests (503 SlowDown, resets, timeouts): S3 access retries
# with exponential backoff unless the storage options say otherwise. botocore ``retries``
# (in ``config_kwargs``): 5xx, throttling and connection errors, "standard" = exponential
# backoff with jitter. s3fs adds its own loop (S3FileSystem.retries = 5, a class attribute)
# around each call including reading the body, which covers a reply cut mid-body when the
# reader fetches byte ranges of shards.
S3_RETRY_DEFAULTS: dict[str, Any] = {"max_attempts": 10, "mode": "standard"}


def with_retry_defaults(url: str, storage_options: dict[str, Any] | None) -> dict[str, Any]:
    """``storage_options`` plus the botocore retry config for s3:// URLs (given values win)."""
    options = dict(storage_options or {})
    if url.split("://", 1)[0] not in ("s3", "s3a"):
        return options
    config = dict(options.get("config_kwargs") or {})
    config.setdefault("retries", dict(S3_RETRY_DEFAULTS))
    options["config_kwargs"] = config
    return options


# Errors a retry cannot mend: the object is not there or not ours to read.
_PERMANENT = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


def retry_reads(read: Callable[[], T], *, what: str, attempts: int = 4,
                first_wait_s: float = 0.5) -> T:
    """``read()``, again after about 0.5, 1, 2 s while it raises a transient OSError: our
    own retry around the byte-range reads of object stores, on top of botocore's and
    s3fs's (a reply cut mid-body after their retries, a dropped connection pool)."""
    for attempt in range(attempts - 1):
        try:
            return read()
        except _PERMANENT:
            raise
        except OSError as e:
            wait = first_wait_s * 2**attempt * (0.5 + random.random())
            logger.warning("%s: %s (retry %d of %d in %.1f s)", what, e, attempt + 1,
                           attempts - 1, wait)
            time.sleep(wait)
    return read()


def cache_fs(url: str, storage_options: dict[str, Any] | None = None) -> tuple[Any, str]:
    """(fsspec filesystem, root path without trailing '/') of a cache URL (S3: with retries)."""
    if not isinstance(url, str) or not url:
        raise ConfigError(f"cache url: expected a non-empty string, got {url!r}")
    fs, root = fsspec.core.url_to_fs(url, **with_retry_defaults(url, storage_options))
    return fs, root.rstrip("/") or "/"


def is_local(fs: Any) -> bool:
    return isinstance(fs, LocalFileSystem)


def join(root: str, rel: str) -> str:
    """``root/rel`` for a ``rel`` this package made; paths read from a cache go through
    ``resolve`` (containment) instead."""
    return f"{root.rstrip('/')}/{rel}"


def resolve(root: str, rel: Any, where: str) -> str:
    """``root/rel`` for a relative path read from a cache; SchemaError unless it stays inside.

    Refused: non-strings, absolute paths, URLs, backslashes, NUL, empty, '.' or '..'
    components. (Local disk: ``check_inside`` also resolves symbolic links.)
    """
    parts = rel.split("/") if isinstance(rel, str) else []
    if (not isinstance(rel, str) or not rel or rel.startswith("/") or "\\" in rel or "\x00" in rel
            or ":" in rel or any(p in ("", ".", "..") for p in parts)):
        raise SchemaError(f"{where}: path {rel!r} does not stay inside the cache root")
    return join(root, rel)


def check_group_path(group: Any, part: Any, where: str) -> str:
    """The attempt of a group path ``parts/<part>.<attempt>.zarr`` naming ``part``; SchemaError else."""
    m = GROUP_RE.match(group) if isinstance(group, str) else None
    if m is None or m.group("part") != part:
        raise SchemaError(f"{where}: part path {group!r} is not parts/<part>.<attempt>.zarr for part "
                          f"{part!r} (12 hex digits of attempt), or leaves the cache root")
    return m.group("attempt")


def check_inside(fs: Any, root: str, path: str, where: str) -> None:
    """Local disk: SchemaError if ``path`` resolves (symbolic links followed) outside ``root``."""
    if not is_local(fs):
        return
    real_root = os.path.realpath(root)
    real = os.path.realpath(path)
    if real != real_root and not real.startswith(real_root.rstrip(os.sep) + os.sep):
        raise SchemaError(f"{where}: {path} resolves to {real}, outside the cache root {real_root}")


def read_json(fs: Any, path: str, error: type[Exception] = SchemaError) -> dict[str, Any]:
    """A JSON object file of a cache (at most MAX_JSON_BYTES); ``error`` naming the file if it
    is not one. FileNotFoundError passes through."""
    size = fs.size(path)
    if size is not None and int(size) > MAX_JSON_BYTES:
        raise error(f"{path}: {size} bytes, more than the {MAX_JSON_BYTES} a metadata file may have")
    return parse_json(fs.cat_file(path), path, error)


def parse_json(raw: bytes, path: str, error: type[Exception] = SchemaError) -> dict[str, Any]:
    try:
        doc = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise error(f"{path}: not valid JSON ({type(e).__name__}: {e})") from None
    if not isinstance(doc, dict):
        raise error(f"{path}: expected a JSON object, got {type(doc).__name__}")
    return doc


def atomic_write(fs: Any, path: str, data: bytes) -> None:
    """Write ``data`` so readers see either the old content or all of the new one.

    Local disk: a temporary file in the same folder, fsync, os.replace. Object stores and
    memory: one PUT, which is atomic per object.
    """
    if is_local(fs):
        folder = os.path.dirname(path)
        os.makedirs(folder, exist_ok=True)
        tmp = os.path.join(folder, f".{os.path.basename(path)}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    else:
        fs.pipe_file(path, data)
