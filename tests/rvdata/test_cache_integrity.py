"""Damage is caught: corrupted bytes, an unknown major version, a writer killed mid-part."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rvdata import open_cache
from rvdata.cache import list_committed_parts, validate_cache
from rvdata.contract import FORMAT_VERSION
from rvdata.errors import CorruptionError, SchemaError
from tests.rvdata.cache_factories import assert_same_sample
from tests.rvdata.test_cache import _parts, _write

REPO = Path(__file__).resolve().parents[2]


def _group(root: Path) -> Path:
    return next(root.glob("parts/scene-a.*.zarr"))


def _chunk_span(shard: Path, j: int, S: int = 2) -> tuple[int, int]:
    index = np.frombuffer(shard.read_bytes()[: 16 * S], dtype="<u8").reshape(S, 2)
    return int(index[j, 0]), int(index[j, 1])


def test_flipped_byte_in_a_chunk_names_part_and_sample(tmp_path):
    url = tmp_path / "c"
    _write(str(url), _parts())
    shard = _group(url) / "frames" / "cell_instance" / "c" / "0" / "0" / "0"
    off, nbytes = _chunk_span(shard, 1)  # sample row 1 of part scene-a
    data = bytearray(shard.read_bytes())
    data[off + nbytes // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    cache = open_cache(str(url))
    assert_same_sample(cache[0], _parts()["scene-a"][0][0])  # the neighbour chunk is intact
    with pytest.raises(CorruptionError, match=r"part scene-a .*sample 'scene-a/1/0' \(row 1\).*cell_instance.*crc32c"):
        cache[1]
    assert validate_cache(str(url)).ok  # the shallow check reads indexes only
    deep = validate_cache(str(url), deep=True)
    assert not deep.ok
    assert any("cell_instance" in p and "scene-a/1/0" in p and "crc32c" in p for p in deep.problems)


def test_corrupted_shard_index_is_caught(tmp_path):
    url = tmp_path / "c"
    _write(str(url), _parts())
    shard = _group(url) / "frames" / "cell_class" / "c" / "1" / "0" / "0"
    data = bytearray(shard.read_bytes())
    data[3] ^= 0x01
    shard.write_bytes(bytes(data))
    with pytest.raises(CorruptionError, match=r"scene-a/2/0.*shard index of array 'frames/cell_class'"):
        open_cache(str(url))[2]
    rep = validate_cache(str(url))
    assert any("cell_class" in p and "shard index" in p for p in rep.problems)


def test_missing_shard_file_is_reported(tmp_path):
    url = tmp_path / "c"
    _write(str(url), _parts())
    (_group(url) / "frames" / "boxes" / "c" / "1" / "0" / "0" / "0").unlink()
    with pytest.raises(CorruptionError, match=r"scene-a/2/0.*missing"):
        open_cache(str(url))[2]
    assert any("boxes" in p and "missing" in p for p in validate_cache(str(url)).problems)


def test_unknown_major_version_is_refused_naming_both(tmp_path):
    url = tmp_path / "c"
    _write(str(url), _parts(1, 1))
    meta = url / "rvcache.json"
    doc = json.loads(meta.read_text())
    doc["format_version"] = "4.0.0"
    meta.write_text(json.dumps(doc))
    with pytest.raises(SchemaError, match=rf"4\.0\.0.*{re.escape(FORMAT_VERSION)}"):
        open_cache(str(url))
    rep = validate_cache(str(url))
    assert not rep.ok
    assert "4.0.0" in rep.problems[0]
    doc["format_version"] = "3.7.0"  # a newer minor version stays readable
    meta.write_text(json.dumps(doc))
    assert len(open_cache(str(url))) == 2


_KILLED_WRITER = """
import sys, time
sys.path.insert(0, {repo!r})
from rvdata.cache import PartWriter
from tests.rvdata.cache_factories import TINY_SENSOR, make_row, make_sample
w = PartWriter({url!r}, "scene-killed", sensor=TINY_SENSOR, samples_per_shard=1)
i = 0
while True:  # never commits: the parent kills it once shards are on disk
    w.append(make_sample(i), make_row(i, "scene-killed"))
    i += 1
    if i == 3:
        open({flag!r}, "w").close()
    time.sleep(0.01)
"""


def test_writer_killed_mid_part_leaves_nothing_visible(tmp_path):
    url = tmp_path / "c"
    _write(str(url), _parts())
    flag = tmp_path / "written"
    code = _KILLED_WRITER.format(repo=str(REPO), url=str(url), flag=str(flag))
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=str(REPO))
    try:
        deadline = time.monotonic() + 120
        while not flag.exists():
            assert proc.poll() is None, "writer exited early"
            assert time.monotonic() < deadline, "writer never wrote its shards"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    staged = list(url.glob("parts/scene-killed.*.zarr"))
    assert staged, "the killed writer had staged its group"
    assert list(staged[0].rglob("c/*")), "the killed writer had written shards"
    assert sorted(list_committed_parts(str(url))) == ["scene-a", "scene-b"]
    cache = open_cache(str(url))
    assert set(cache.manifest["part"].to_pylist()) == {"scene-a", "scene-b"}
    assert validate_cache(str(url), deep=True).ok


def test_validate_cli_exit_codes(tmp_path, capsys):
    from pipelines.cli_rvdata import main

    url = tmp_path / "c"
    _write(str(url), _parts(2, 1))
    assert main(["validate", str(url), "--deep"]) == 0
    assert main(["inspect", str(url)]) == 0
    out = capsys.readouterr().out
    assert "samples 3 in 2 parts" in out
    assert "point_index" in out
    (url / "parts" / "scene-b.commit.json").unlink()
    assert main(["validate", str(url)]) == 1
    assert "scene-b" in capsys.readouterr().err
