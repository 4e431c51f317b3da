"""One writer per cache: a lease object ``CACHE/.rvcache.lease`` held while a build (or gc) runs.

The lease is a small JSON document (holder token, host, pid, command, start time, expiry)
created with an atomic create-if-absent:

* local disk: written to a temporary file, then ``os.link``-ed to the lease name (fails
  with EEXIST when a lease exists; readers never see half a lease);
* S3 (s3fs): ``PUT`` with ``If-None-Match: *`` (AWS S3 and moto honour it); renewals and
  takeovers are ``PUT`` with ``If-Match: <ETag>`` of the version read, so two processes
  never both win;
* other fsspec stores (memory://, ...): check-then-write, which is not atomic: two
  builds started within the same instant may both get the lease there (documented).

A thread renews the lease every ``ttl_s / 4`` seconds. A second writer finds the lease and
fails with ``LeaseHeldError`` (exit 2) naming the holder. A lease is taken over when it
has expired (its holder stopped renewing: killed, lost its machine), when its holder is a
process of this machine that no longer exists, or with ``break_lease`` (``--break-lease``).
Expiry compares wall clocks: hosts sharing a cache need clocks within ``ttl_s`` of each other.

If renewing fails until the lease expires, or another process took it over, the lease is
``lost``: the build stops before writing its manifest (``LeaseLostError``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import sys
import threading
import time
import uuid
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

from pipelines.store import LEASE_NAME
from rvdata.cache.layout import cache_fs, is_local, join
from rvdata.errors import ConfigError, RVDataError

logger = logging.getLogger(__name__)

DEFAULT_TTL_S = 60.0
TTL_ENV = "RVDATA_LEASE_TTL_S"  # overrides the default ttl (tests, slow storage)


class LeaseHeldError(ConfigError):
    """Another live writer holds the cache's lease (a usage error: exit 2)."""


class LeaseLostError(RVDataError):
    """This process lost its lease while working (another process took it over)."""


def default_ttl_s() -> float:
    text = os.environ.get(TTL_ENV)
    if not text:
        return DEFAULT_TTL_S
    try:
        ttl = float(text)
    except ValueError:
        raise ConfigError(f"{TTL_ENV}: expected seconds, got {text!r}") from None
    if not ttl > 0:
        raise ConfigError(f"{TTL_ENV}: expected > 0, got {text!r}")
    return ttl


def host_key() -> str:
    """Identifies this machine and PID namespace: a pid is only checked where it means the
    same process (containers on one host share a boot id but not PID namespaces)."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            boot = f.read().strip()
        ns = os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        boot, ns = "", 0
    return f"{socket.gethostname()}/{boot}/{ns}"


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass(frozen=True)
class LeaseInfo:
    holder: str  # a random token of this lease
    host: str
    pid: int
    command: str
    started_utc: str
    expires_unix: float
    host_key: str = ""

    def to_bytes(self) -> bytes:
        return json.dumps(asdict(self), sort_keys=True).encode()

    @staticmethod
    def from_bytes(raw: bytes) -> LeaseInfo | None:
        try:
            d = json.loads(raw)
            return LeaseInfo(holder=str(d["holder"]), host=str(d["host"]), pid=int(d["pid"]),
                             command=str(d.get("command", "")),
                             started_utc=str(d["started_utc"]),
                             expires_unix=float(d["expires_unix"]),
                             host_key=str(d.get("host_key", "")))
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            return None  # a damaged lease: treated as expired

    def describe(self) -> str:
        left = self.expires_unix - time.time()
        state = f"expires in {left:.0f} s" if left > 0 else f"expired {-left:.0f} s ago"
        return (f"pid {self.pid} on {self.host} ({self.command or 'rvdata'}), "
                f"since {self.started_utc}, {state}")

    def stale_reason(self, now: float) -> str | None:
        """Why this lease may be taken over, or None while its holder is alive."""
        if now > self.expires_unix:
            return f"expired {now - self.expires_unix:.0f} s ago"
        if self.host_key and self.host_key == host_key() and not pid_alive(self.pid):
            return f"its holder pid {self.pid} on this machine is gone"
        return None


class _Store:
    """The three primitives, per backend: read, create if absent, replace if unchanged."""

    def __init__(self, url: str, storage: Mapping[str, Any]) -> None:
        self.fs, root = cache_fs(url, dict(storage))
        self.path = join(root, LEASE_NAME)
        self.local = is_local(self.fs)
        self.s3 = "s3" in (self.fs.protocol if isinstance(self.fs.protocol, tuple)
                           else (self.fs.protocol,))
        self.root = root

    def read(self) -> tuple[bytes, Any] | None:
        """(content, version) or None when there is no lease."""
        try:
            if self.local:
                with open(self.path, "rb") as f:
                    return f.read(), os.fstat(f.fileno()).st_ino
            self.fs.invalidate_cache(self.path)
            if self.s3:  # the ETag of exactly the bytes read (s3fs reads with If-Match)
                with self.fs.open(self.path, "rb") as f:
                    return f.read(), f.details.get("ETag")
            return self.fs.cat_file(self.path), None
        except FileNotFoundError:
            return None

    def create(self, data: bytes) -> bool:
        """Write the lease if there is none; False if one exists."""
        if self.local:
            os.makedirs(os.path.dirname(self.path), exist_ok=True)
            tmp = f"{self.path}.{uuid.uuid4().hex[:8]}.tmp"
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, self.path)
                return True
            except FileExistsError:
                return False
            finally:
                os.remove(tmp)
        if self.s3:
            try:
                self.fs.pipe_file(self.path, data, mode="create")
                return True
            except FileExistsError:
                return False
        if self.fs.exists(self.path):  # not atomic (see the module docstring)
            return False
        self.fs.pipe_file(self.path, data)
        return True

    def replace(self, version: Any, expected: bytes, data: bytes) -> bool:
        """Overwrite the lease if it is still ``expected`` (read with ``version``)."""
        if self.local:
            stale = f"{self.path}.{uuid.uuid4().hex[:8]}.old"
            try:
                os.rename(self.path, stale)  # atomic: one of several takers moves it
            except FileNotFoundError:
                return self.create(data)
            try:
                with open(stale, "rb") as f:
                    moved = f.read()
                if moved != expected:  # renewed or replaced meanwhile: put it back
                    with contextlib.suppress(FileExistsError):
                        os.link(stale, self.path)
                    return False
                return self.create(data)
            finally:
                os.remove(stale)
        if self.s3 and version is not None:
            bucket, key, _ = self.fs.split_path(self.path)
            try:
                self.fs.call_s3("put_object", Bucket=bucket, Key=key, Body=data, IfMatch=version)
                self.fs.invalidate_cache(self.path)
                return True
            except OSError:  # 412 Precondition Failed (or a retry of our own success)
                current = self.read()
                return current is not None and current[0] == data
        current = self.read()
        if current is None or current[0] != expected:
            return False
        self.fs.pipe_file(self.path, data)
        return True

    def remove_if(self, expected_holder: str) -> None:
        current = self.read()
        if current is None:
            return
        info = LeaseInfo.from_bytes(current[0])
        if info is not None and info.holder == expected_holder:
            with contextlib.suppress(FileNotFoundError):
                self.fs.rm_file(self.path) if not self.local else os.remove(self.path)


class Lease:
    """``with Lease(url, storage, command="build"):`` holds the cache's lease (see the module)."""

    def __init__(self, url: str, storage: Mapping[str, Any] | None = None, *,
                 command: str = "rvdata", ttl_s: float | None = None,
                 break_lease: bool = False) -> None:
        self.url = url
        self.store = _Store(url, dict(storage or {}))
        self.ttl_s = default_ttl_s() if ttl_s is None else float(ttl_s)
        if not self.ttl_s > 0:
            raise ConfigError(f"lease ttl: expected > 0 s, got {self.ttl_s}")
        self.command = command
        self.break_lease = break_lease
        self.token = uuid.uuid4().hex
        self.started = datetime.now(UTC).isoformat(timespec="seconds")
        self.lost = threading.Event()
        self.lost_reason = ""
        self._bytes = b""
        self._version: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.held = False

    def _info(self) -> LeaseInfo:
        return LeaseInfo(holder=self.token, host=socket.gethostname(), pid=os.getpid(),
                         command=self.command, started_utc=self.started,
                         expires_unix=time.time() + self.ttl_s, host_key=host_key())

    def acquire(self) -> Lease:
        """Take the lease; LeaseHeldError naming the holder when a live writer has it."""
        for _ in range(5):  # a few rounds: a holder may release or renew between our steps
            data = self._info().to_bytes()
            if self.store.create(data):
                return self._acquired(data)
            current = self.store.read()
            if current is None:
                continue  # released meanwhile
            raw, version = current
            info = LeaseInfo.from_bytes(raw)
            if info is not None and info.holder == self.token:  # our own create, retried
                return self._acquired(raw)
            reason = "damaged" if info is None else info.stale_reason(time.time())
            if info is not None and reason is None and not self.break_lease:
                raise LeaseHeldError(
                    f"{self.url}: another build is writing this cache: {info.describe()}; "
                    "wait for it, or pass --break-lease if that process is gone")
            why = "--break-lease" if reason is None else reason
            logger.warning("%s: taking over the lease (%s) of %s", self.url, why,
                           "an unreadable lease" if info is None else info.describe())
            data = self._info().to_bytes()
            if self.store.replace(version, raw, data):
                return self._acquired(data)
        raise LeaseHeldError(f"{self.url}: could not take the lease (it keeps changing)")

    def _acquired(self, data: bytes) -> Lease:
        self._bytes = data
        current = self.store.read()
        self._version = None if current is None else current[1]
        self.held = True
        self._thread = threading.Thread(target=self._renew_loop, daemon=True,
                                        name="rvdata-lease-renew")
        self._thread.start()
        logger.debug("%s: lease taken (%s)", self.url, self.token)
        return self

    def renew(self) -> None:
        """Push the expiry forward; sets ``lost`` when the lease is no longer ours."""
        data = self._info().to_bytes()
        if self.store.replace(self._version, self._bytes, data):
            self._bytes = data
            current = self.store.read()
            self._version = None if current is None else current[1]
            return
        current = self.store.read()
        holder = None if current is None else LeaseInfo.from_bytes(current[0])
        self.lost_reason = ("the lease was removed" if holder is None else
                            f"the lease was taken over by {holder.describe()}")
        self.lost.set()

    def _renew_loop(self) -> None:
        every = self.ttl_s / 4
        last_ok = time.time()
        while not self._stop.wait(every):
            try:
                self.renew()
                last_ok = time.time()
            except Exception as e:  # storage hiccup: try again until the lease would expire
                logger.warning("%s: could not renew the lease: %s", self.url, e)
                if time.time() - last_ok > self.ttl_s:
                    self.lost_reason = f"could not renew it for {self.ttl_s:.0f} s ({e})"
                    self.lost.set()
            if self.lost.is_set():
                logger.error("%s: lease lost: %s", self.url, self.lost_reason)
                return

    def check(self) -> None:
        """LeaseLostError when another process took the lease over."""
        if self.lost.is_set():
            raise LeaseLostError(f"{self.url}: this build lost its lease ({self.lost_reason}); "
                                 "it stops without writing the manifest")

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.held and not self.lost.is_set():
            try:
                self.store.remove_if(self.token)
            except OSError as e:
                logger.warning("%s: could not remove the lease (%s); it expires by itself",
                               self.url, e)
        self.held = False

    def __enter__(self) -> Lease:
        return self.acquire()

    def __exit__(self, *_: Any) -> None:
        self.release()


def read_lease(url: str, storage: Mapping[str, Any] | None = None) -> LeaseInfo | None:
    """The lease of a cache, if any (for tools and tests)."""
    current = _Store(url, dict(storage or {})).read()
    return None if current is None else LeaseInfo.from_bytes(current[0])


def command_line() -> str:
    return " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv[:6]))


__all__ = ["DEFAULT_TTL_S", "LEASE_NAME", "Lease", "LeaseHeldError", "LeaseInfo",
           "LeaseLostError", "read_lease"]
