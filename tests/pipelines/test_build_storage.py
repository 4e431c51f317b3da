"""A full disk stops the build with one line naming the path (exit 1), leaves the cache as it
was (no manifest over half a build, no staged data), and a rerun once there is space equals
a clean build. Runs on a real, small tmpfs (needs permission to mount one: root in CI)."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipelines.cli_rvdata import main
from pipelines.report import read_report
from rvdata.synth import SynthSummary, generate_nuscenes

VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> SynthSummary:
    root = tmp_path_factory.mktemp("enospc_nuscenes")
    return generate_nuscenes(root, scenes=2, seconds=1.5, seed=4, version=VERSION)


@pytest.fixture
def disk(tmp_path: Path) -> Iterator[Path]:
    """A 2 MB tmpfs (one scene's part is bigger: 3.5 MB in rvcache 3): resize with _resize."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _resize(mnt: Path, size: str) -> None:
    subprocess.run(["mount", "-o", f"remount,size={size}", str(mnt)], check=True)


def _argv(ds: SynthSummary, out: Path) -> list[str]:
    return ["build", "nuscenes", "--dataroot", str(ds.dataroot), "--version", VERSION,
            "--out", str(out), "--workers", "1", "--quiet"]


@pytest.mark.slow  # a whole build and rerun; the manifest's disk-full case is in the default suite
def test_disk_full_stops_the_build_in_one_line_and_rerun_equals_clean(
    small: SynthSummary, disk: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = disk / "cache"
    assert main(_argv(small, out)) == 1
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("rvdata:")]
    assert len(lines) == 1, err
    assert "No space left on device" in lines[0]
    assert str(out) in lines[0]
    assert "Traceback" not in err
    assert "unexpected" not in err
    assert not (out / "manifest.parquet").exists()  # nothing half-visible
    assert not list((out / "parts").glob("*.zarr")) if (out / "parts").exists() else True

    _resize(disk, "200m")
    assert main(_argv(small, out)) == 0
    clean = tmp_path / "clean"
    assert main(_argv(small, clean)) == 0
    assert read_report(str(out))["content_hash"] == read_report(str(clean))["content_hash"]


def test_disk_full_while_writing_the_manifest_is_one_line(
    small: SynthSummary, disk: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _resize(disk, "200m")
    out = disk / "cache"
    assert main(_argv(small, out)) == 0
    manifest = (out / "manifest.parquet").read_bytes()
    (out / "manifest.parquet").unlink()
    st = os.statvfs(disk)
    filler = disk / "filler"
    # Room for the lease (one page) but not for the manifest (two pages).
    with open(filler, "wb") as f:
        f.truncate(0)
        f.write(b"\0" * (st.f_bavail * st.f_frsize - 2 * 4096))
    capsys.readouterr()
    assert main(_argv(small, out)) == 1
    err = capsys.readouterr().err
    assert "writing manifest.parquet failed" in err
    assert "No space left on device" in err
    assert "Traceback" not in err
    assert not (out / "manifest.parquet").exists()
    filler.unlink()
    assert main(_argv(small, out)) == 0
    assert (out / "manifest.parquet").read_bytes() == manifest
