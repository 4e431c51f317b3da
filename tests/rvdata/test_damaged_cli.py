"""Damaged metadata gives every command a one-line error naming the file (issue 17 probes):
a truncated manifest.parquet, rvcache.json without ``shape``, a deleted part folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from pipelines.cli_rvdata import main as rvdata_main
from pipelines.cli_rvmodel import main as rvmodel_main

REPO = Path(__file__).resolve().parents[2]


def _truncate_manifest(root: Path) -> None:
    data = (root / "manifest.parquet").read_bytes()
    (root / "manifest.parquet").write_bytes(data[: len(data) // 2])


def _drop_shape(root: Path) -> None:
    doc = json.loads((root / "rvcache.json").read_text())
    del doc["shape"]
    (root / "rvcache.json").write_text(json.dumps(doc))


def _delete_parts(root: Path) -> None:
    for group in (root / "parts").glob("*.zarr"):
        shutil.rmtree(group)


DAMAGE = {
    "manifest_truncated": (_truncate_manifest, r"manifest\.parquet: not a readable Parquet manifest"),
    "spec_without_shape": (_drop_shape, r"rvcache\.json: 'shape' is missing"),
    "parts_deleted": (_delete_parts, r"group parts/.*\.zarr.* missing"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_every_command_fails_in_one_line(damage, tiny_cache, tmp_path, capsys):
    root = tmp_path / "cache"
    shutil.copytree(tiny_cache.url, root)
    mutate, pattern = DAMAGE[damage]
    mutate(root)
    commands = {
        "inspect": lambda: rvdata_main(["inspect", str(root)]),
        "render": lambda: rvdata_main(["render", str(root), "--index", "0", "--out", str(tmp_path / "x.png")]),
        "train": lambda: rvmodel_main(["train", "--cache", str(root), "--out", str(tmp_path / "run"),
                                       "--steps", "1", "--no-progress"]),
    }
    capsys.readouterr()
    import re

    for name, run in commands.items():
        code = run()
        err = capsys.readouterr().err.strip()
        assert code == 1, (name, code, err)
        lines = [ln for ln in err.splitlines() if not ln.startswith(("INFO", "WARNING", "DEBUG"))]
        assert len(lines) == 1, (name, err)
        assert re.search(pattern, lines[0]), (name, err)
    # validate reports it (exit 1) instead of a traceback
    assert rvdata_main(["validate", str(root)]) == 1
    report = capsys.readouterr().err
    assert "problem" in report
    assert re.search(pattern, report), report
