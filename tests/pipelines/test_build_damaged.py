"""A rebuild never skips a committed part whose data or marker is damaged.

A part whose group lost a file (or bytes) is reconverted when its scene is in the build,
and refused, naming it, when it is not; a commit marker with hostile rows (``build
--append`` copies marker rows into the manifest) is damage, not rows to copy.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from pipelines.build import build_nuscenes
from pipelines.tasks import part_id_for
from rvdata.cache import open_cache, validate_cache
from rvdata.errors import CorruptionError


def _build(ds: Any, out: Path, **kwargs: Any) -> Any:
    kwargs.setdefault("augmentations", 0)
    kwargs.setdefault("workers", 1)
    kwargs.setdefault("quiet", True)
    return build_nuscenes(ds.dataroot, ds.version, out=str(out), **kwargs)


def _group(out: Path, part: str) -> Path:
    marker = json.loads((out / "parts" / f"{part}.commit.json").read_text())
    return out / marker["group"]


@pytest.mark.slow  # rebuilds twice; hostile markers and lost shards are in the default suite
def test_lost_part_data_is_reconverted_or_refused(tiny_nuscenes: Any, tmp_path: Path) -> None:
    first, second = tiny_nuscenes.scene_names
    out = tmp_path / "cache"
    r1 = _build(tiny_nuscenes, out)
    p1, p2 = part_id_for(first), part_id_for(second)
    old_group = _group(out, p1)
    shutil.rmtree(old_group)  # the part folder is gone, its marker stays
    with pytest.raises(CorruptionError, match=rf"{p1}.*missing"):
        open_cache(str(out))[0]

    # a build of the other scene only cannot reconvert it: refused, naming the part
    with pytest.raises(CorruptionError, match=rf"committed part {p1} is damaged .*missing"):
        _build(tiny_nuscenes, out, scenes=[second], append=True)

    r2 = _build(tiny_nuscenes, out)  # the same build again: p1 is converted, p2 skipped
    status = {s.part_id: s.status for s in r2.scenes}
    assert status == {p1: "converted", p2: "skipped"}
    assert r2.part_hashes == r1.part_hashes  # same content as the first build
    assert _group(out, p1) != old_group
    assert validate_cache(str(out), deep=True).ok

    # one shard file cut short: nbytes no longer match the marker
    shard = next(p for p in (_group(out, p2) / "frames" / "boxes" / "c").rglob("*") if p.is_file())
    shard.write_bytes(shard.read_bytes()[:-3])
    r3 = _build(tiny_nuscenes, out)
    assert {s.part_id: s.status for s in r3.scenes} == {p1: "skipped", p2: "converted"}
    assert validate_cache(str(out), deep=True).ok


def test_marker_with_hostile_rows_is_not_copied(tiny_nuscenes: Any, tmp_path: Path) -> None:
    first, second = tiny_nuscenes.scene_names
    out = tmp_path / "cache"
    _build(tiny_nuscenes, out, scenes=[first])
    p1 = part_id_for(first)
    marker_path = out / "parts" / f"{p1}.commit.json"
    marker = json.loads(marker_path.read_text())
    marker["rows"][0]["part_path"] = "../../elsewhere/x.zarr"
    marker_path.write_text(json.dumps(marker))
    with pytest.raises(CorruptionError, match=rf"{p1} is damaged .*commit marker.*part_path"):
        _build(tiny_nuscenes, out, scenes=[second], append=True)
    _build(tiny_nuscenes, out, scenes=[first, second])  # both planned: p1 is rewritten
    cache = open_cache(str(out))
    assert {r["part_path"].split(".")[0] for r in cache.manifest.to_pylist()} == {
        f"parts/{p1}", f"parts/{part_id_for(second)}"}
    assert validate_cache(str(out), deep=True).ok
