"""Operating a build safely: one writer per cache (a second build, --force or --append beside
a running build exits 2 naming it; expired leases are taken over; --break-lease), the [mcap]
table is part of the cache's identity, ``rvdata gc`` removes only unreferenced attempts, and
the CLI's hygiene (exit 3 for bugs, quiet on a closed pipe, validated numeric options,
plain progress lines when stderr is not a terminal)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from pipelines.cli_rvdata import main, run
from pipelines.cli_rvmodel import main as rvmodel_main
from pipelines.lease import LEASE_NAME, Lease, LeaseInfo, _Store, read_lease
from rvdata.cache import list_committed_parts, open_cache
from rvdata.synth import SynthSummary, generate_nuscenes

REPO = Path(__file__).resolve().parents[2]
VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> SynthSummary:
    root = tmp_path_factory.mktemp("small_nuscenes")
    return generate_nuscenes(root, scenes=2, seconds=1.5, seed=1, version=VERSION)


def _argv(ds: SynthSummary, out: Path | str, *extra: str) -> list[str]:
    return ["build", "nuscenes", "--dataroot", str(ds.dataroot), "--version", VERSION,
            "--out", str(out), "--workers", "1", "--quiet", *extra]


@pytest.fixture(scope="module")
def built(small: SynthSummary, tmp_path_factory: pytest.TempPathFactory) -> str:
    out = tmp_path_factory.mktemp("safety") / "cache"
    assert main(_argv(small, out)) == 0
    return str(out)


def _cli(*args: str, **kwargs: Any) -> subprocess.Popen[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "pipelines.cli_rvdata", *args], cwd=REPO,
                            env=env, text=True, **kwargs)


def test_second_build_beside_a_running_one_exits_2_naming_it(
    small: SynthSummary, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cache"
    argv = _argv(small, out)
    argv.remove("--quiet")  # progress and summary go to a pipe: plain lines, no bar redraws
    first = _cli(*argv, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while read_lease(str(out)) is None:
        assert first.poll() is None, first.communicate()[1]
        assert time.monotonic() < deadline
        time.sleep(0.05)
    holder = read_lease(str(out))
    assert holder is not None
    assert main(_argv(small, out, "--augmentations", "1")) == 2  # another config, same --out
    err = capsys.readouterr().err
    assert f"pid {holder.pid}" in err
    assert "another build is writing this cache" in err
    _, first_err = first.communicate(timeout=120)
    assert first.returncode == 0, first_err
    # The first build's cache is whole and of one config.
    spec = json.loads((out / "rvcache.json").read_text())
    assert spec["config"]["augmentations"] == 0
    assert set(open_cache(str(out)).manifest.column("variant").to_pylist()) == {0}
    assert read_lease(str(out)) is None
    assert "\r" not in first_err
    assert "build: " in first_err
    assert "frames (100%)" in first_err
    assert "scenes 2/2" in first_err


def test_force_and_append_beside_a_live_holder_are_refused(
    built: str, small: SynthSummary, capsys: pytest.CaptureFixture[str]
) -> None:
    parts = list_committed_parts(built)
    with Lease(built, command="a running build"):
        assert main(_argv(small, built, "--force")) == 2
        assert main(_argv(small, built, "--append")) == 2
        assert main(["gc", built]) == 2
    assert capsys.readouterr().err.count("a running build") == 3
    assert list_committed_parts(built) == parts  # --force deleted nothing
    assert len(open_cache(built)) > 0


def _plant(url: str, **fields: Any) -> None:
    info = LeaseInfo(**{"holder": "x", "host": "other-host", "pid": 1, "command": "rvdata build",
                        "started_utc": "2026-01-01T00:00:00+00:00",
                        "expires_unix": time.time() + 600, **fields})
    assert _Store(url, {}).create(info.to_bytes())


def test_expired_lease_is_taken_over_and_live_one_needs_break_lease(
    built: str, small: SynthSummary, capsys: pytest.CaptureFixture[str]
) -> None:
    _plant(built, expires_unix=time.time() - 1)
    assert main(_argv(small, built)) == 0
    assert read_lease(built) is None
    _plant(built)
    assert main(_argv(small, built)) == 2
    assert "pid 1 on other-host" in capsys.readouterr().err
    assert main(_argv(small, built, "--break-lease")) == 0
    assert read_lease(built) is None


def test_force_keeps_no_old_content_but_the_lease_path(built: str, small: SynthSummary,
                                                       tmp_path: Path) -> None:
    out = tmp_path / "forced"
    shutil.copytree(built, out)
    assert main(_argv(small, out, "--force", "--augmentations", "1")) == 0
    assert set(open_cache(str(out)).manifest.column("variant").to_pylist()) == {0, 1}
    assert not (out / LEASE_NAME).exists()


def test_gc_removes_only_unreferenced_attempts(built: str, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "gc"
    shutil.copytree(built, out)
    info = next(iter(list_committed_parts(str(out)).values()))
    orphan = out / "parts" / f"{info.part_id}.0123456789ab.zarr"
    shutil.copytree(out / info.group, orphan)  # as a killed or superseded attempt leaves it
    tmp = out / ".manifest.parquet.deadbeef.tmp"
    tmp.write_bytes(b"half")
    before = open_cache(str(out)).manifest.to_pylist()
    assert main(["gc", str(out), "--dry-run"]) == 0
    listed = capsys.readouterr().out
    assert f"would remove parts/{orphan.name}" in listed
    assert f"would remove {tmp.name}" in listed
    assert orphan.exists()
    assert tmp.exists()
    assert main(["gc", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert sorted(result["removed"]) == sorted([f"parts/{orphan.name}", tmp.name])
    assert result["bytes"] > info.nbytes / 2
    assert not orphan.exists()
    assert not tmp.exists()
    cache = open_cache(str(out))
    assert cache.manifest.to_pylist() == before
    assert cache[len(cache) - 1]["features"].shape[0] == 5
    assert main(["validate", str(out), "--deep"]) == 0


def test_gc_refuses_a_folder_that_is_not_a_cache(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["gc", str(tmp_path)]) == 2
    assert (tmp_path / "notes.txt").exists()
    assert not (tmp_path / LEASE_NAME).exists()


def test_mcap_source_config_is_part_of_the_cache_identity(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    from rvdata.synth.mcap_writer import generate_mcap

    logs = generate_mcap(tmp_path / "logs", "foxglove", scenes=1, seconds=1.5, seed=2)
    out = tmp_path / "cache"
    base = ["build", "mcap", "--input", str(logs.out_dir), "--out", str(out), "--workers", "1",
            "--quiet"]
    assert main(base) == 0
    spec = json.loads((out / "rvcache.json").read_text())
    assert spec["config"]["source_config"]["lidar_topic"] == "/lidar_top"
    config = tmp_path / "other.toml"
    text = (REPO / "pipelines/configs/mcap-foxglove.toml").read_text()
    assert "max_gap_s" in text
    lines = [ln for ln in text.splitlines() if not ln.strip().startswith("max_gap_s")]
    at = next(i for i, ln in enumerate(lines) if ln.strip() == "[mcap]") + 1
    lines.insert(at, "max_gap_s = 0.3")
    config.write_text("\n".join(lines) + "\n")
    assert main([*base, "--config", str(config)]) == 2
    assert "source_config.max_gap_s" in capsys.readouterr().err
    assert main([*base, "--slice-s", "1"]) == 2
    assert "source_config.slice_s" in capsys.readouterr().err
    assert main([*base, "--config", str(config), "--force"]) == 0


def test_unexpected_error_is_exit_3_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert run("rvtest", ("boom_command",), "tests.pipelines", ["boom_command"]) == 3
    err = capsys.readouterr().err
    assert "unexpected error: ZeroDivisionError: integer division or modulo by zero" in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert run("rvtest", ("boom_command",), "tests.pipelines", ["--debug", "boom_command"]) == 3
    assert "Traceback" in capsys.readouterr().err


def test_closed_stdout_ends_quietly(built: str) -> None:
    proc = _cli("inspect", built, "--json", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None
    proc.stdout.close()  # as `| head` does before rvdata writes
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "BrokenPipe" not in err
    assert "Traceback" not in err


@pytest.mark.parametrize(("cli", "argv", "option"), [
    ("rvmodel", ["eval", "--cache", "c", "--checkpoint", "k", "--out", "o", "--batch-size", "0"],
     "--batch-size"),
    ("rvmodel", ["train", "--cache", "c", "--out", "o", "--steps", "-3"], "--steps"),
    ("rvdata", ["build", "nuscenes", "--dataroot", "d", "--out", "o", "--workers", "0"], "--workers"),
    ("rvdata", ["build", "mcap", "--input", "i", "--out", "o", "--slice-s", "-1"], "--slice-s"),
    ("rvdata", ["synth", "o", "--seconds", "nan"], "--seconds"),
    ("rvdata", ["render", "c", "--index", "-1", "--out", "x.png"], "--index"),
])
def test_numeric_options_are_validated(cli: str, argv: list[str], option: str,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        (rvmodel_main if cli == "rvmodel" else main)(argv)
    assert exc.value.code == 2
    assert option in capsys.readouterr().err


def test_render_index_out_of_range_is_one_line(built: str, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["render", built, "--index", "9999", "--out", str(tmp_path / "x.png")]) == 1
    err = capsys.readouterr().err
    assert "out of range" in err
    assert "Traceback" not in err


def test_gc_on_s3(built: str, s3_server: Any) -> None:
    import uuid

    from pipelines.gc import collect_garbage

    url = s3_server.url(uuid.uuid4().hex[:12])
    fs = s3_server.filesystem()
    root = url.removeprefix("s3://")
    fs.put(built + "/", root + "/", recursive=True)
    info = next(iter(list_committed_parts(built).values()))
    orphan = f"parts/{info.part_id}.0123456789ab.zarr"
    fs.put(f"{built}/{info.group}/", f"{root}/{orphan}/", recursive=True)
    fs.invalidate_cache()
    storage = s3_server.storage_options
    dry = collect_garbage(url, storage, dry_run=True)
    assert dry.removed == (orphan,)
    result = collect_garbage(url, storage)
    assert result.removed == (orphan,)
    fs.invalidate_cache()
    assert not fs.exists(f"{root}/{orphan}")
    assert fs.exists(f"{root}/{info.group}/zarr.json")
    assert read_lease(url, storage) is None
    assert len(open_cache(url, **storage)) == len(open_cache(built))
