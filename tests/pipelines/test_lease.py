"""The cache lease (pipelines.lease) on local disk, memory:// and a real S3 server (moto):
one holder at a time, the holder named, expiry and dead holders taken over, --break-lease,
renewal, and racing acquirers with exactly one winner where the store is atomic."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

from pipelines.lease import Lease, LeaseHeldError, LeaseInfo, _Store, host_key, read_lease
from tests.fixtures.s3 import S3Server


@pytest.fixture(params=["local", "memory", "s3"])
def where(request: pytest.FixtureRequest, tmp_path: Path) -> tuple[str, dict[str, Any]]:
    if request.param == "local":
        return str(tmp_path / "cache"), {}
    if request.param == "memory":
        return f"memory://lease-{uuid.uuid4().hex[:8]}", {}
    server: S3Server = request.getfixturevalue("s3_server")
    return server.url(uuid.uuid4().hex[:12]), dict(server.storage_options)


def _plant(url: str, storage: dict[str, Any], **fields: Any) -> LeaseInfo:
    """Write a lease as another (possibly dead) process would have."""
    info = LeaseInfo(**{"holder": "other", "host": "elsewhere", "pid": 1, "command": "rvdata build",
                        "started_utc": "2026-01-01T00:00:00+00:00",
                        "expires_unix": time.time() + 600, "host_key": "", **fields})
    assert _Store(url, storage).create(info.to_bytes())
    return info


def test_second_holder_is_refused_naming_the_first(where: tuple[str, dict[str, Any]]) -> None:
    url, storage = where
    with Lease(url, storage, command="rvdata build nuscenes"):
        held = read_lease(url, storage)
        assert held is not None
        with pytest.raises(LeaseHeldError, match=rf"pid {held.pid} on {held.host} "
                                                 r"\(rvdata build nuscenes\).*--break-lease"):
            Lease(url, storage, command="second").acquire()
    assert read_lease(url, storage) is None  # released on exit
    with Lease(url, storage):  # and free again
        pass


def test_expired_lease_is_taken_over(where: tuple[str, dict[str, Any]]) -> None:
    url, storage = where
    _plant(url, storage, expires_unix=time.time() - 5)
    with Lease(url, storage, command="taker") as lease:
        now = read_lease(url, storage)
        assert now is not None
        assert now.holder == lease.token


def test_live_lease_elsewhere_is_kept_until_break_lease(where: tuple[str, dict[str, Any]]) -> None:
    url, storage = where
    _plant(url, storage)
    with pytest.raises(LeaseHeldError, match="elsewhere"):
        Lease(url, storage).acquire()
    with Lease(url, storage, break_lease=True) as lease:
        now = read_lease(url, storage)
        assert now is not None
        assert now.holder == lease.token


def test_dead_holder_on_this_machine_is_taken_over_at_once(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()  # a pid that existed and is gone
    url = str(tmp_path / "cache")
    _plant(url, {}, pid=proc.pid, host_key=host_key())
    with Lease(url, {}) as lease:
        now = read_lease(url, {})
        assert now is not None
        assert now.holder == lease.token


def test_holder_renews_and_notices_a_takeover(where: tuple[str, dict[str, Any]]) -> None:
    url, storage = where
    lease = Lease(url, storage, ttl_s=0.8).acquire()
    try:
        first = read_lease(url, storage)
        assert first is not None
        time.sleep(0.7)  # more than ttl / 4: the thread renewed
        renewed = read_lease(url, storage)
        assert renewed is not None
        assert renewed.holder == lease.token
        assert renewed.expires_unix > first.expires_unix
        with Lease(url, storage, break_lease=True):
            time.sleep(0.5)
            assert lease.lost.is_set()
            with pytest.raises(Exception, match="lost its lease"):
                lease.check()
    finally:
        lease.release()


@pytest.mark.parametrize("backend", ["local", "s3"])
def test_racing_acquirers_have_one_winner(backend: str, tmp_path: Path,
                                          request: pytest.FixtureRequest) -> None:
    if backend == "local":
        url, storage = str(tmp_path / "cache"), {}
    else:
        server: S3Server = request.getfixturevalue("s3_server")
        url, storage = server.url(uuid.uuid4().hex[:12]), dict(server.storage_options)
    start = threading.Barrier(6)
    won: list[Lease] = []
    refused: list[str] = []

    def race() -> None:
        lease = Lease(url, storage)
        start.wait()
        try:
            won.append(lease.acquire())
        except LeaseHeldError as e:
            refused.append(str(e))

    threads = [threading.Thread(target=race) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert len(won) == 1
        assert len(refused) == 5
    finally:
        for lease in won:
            lease.release()
