"""The package as others install it: the read path imports no extra, the metadata lists the
extras, the version follows docs/CHANGELOG.md, the wheel's schemas are schemas/*.json, and a
command whose extra is missing names it in one line. (.ci/reader_check.sh installs the wheel
alone in a fresh venv on numpy 2 and reads a cache there.)"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import rvdata
from pipelines import cli_rvdata, cli_rvmodel
from rvdata import extras
from rvdata.cache import validate

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
# What the core install must not import: every extra's modules (numba: the numpy fallback).
EXTRA_MODULES = ("torch", "nuscenes", "mcap", "mcap_ros2", "foxglove", "matplotlib", "shapely",
                 "s3fs", "ray", "scipy", "numba", "tqdm", "google.protobuf", "pyquaternion")

READ_PATH = """
import contextlib, io, json, sys
import rvdata
cache = rvdata.open_cache(sys.argv[1])
sample = cache[0]
from pipelines.cli_rvdata import main
codes = []
for argv in (["validate", "--deep", sys.argv[1]], ["inspect", sys.argv[1]], ["--help"]):
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            codes.append(main(argv))
        except SystemExit as e:  # --help
            codes.append(e.code)
print(json.dumps({"codes": codes, "keys": len(sample),
                  "loaded": sorted(m for m in json.loads(sys.argv[2]) if m in sys.modules)}))
"""


def test_read_path_imports_no_extra(tiny_cache):
    """open_cache + a sample, `rvdata validate --deep`, `rvdata inspect`, `rvdata --help`, in a
    fresh interpreter of this venv (which has every extra installed) without numba's loops."""
    env = {**os.environ, "RVDATA_NUMBA": "0"}
    out = subprocess.run([sys.executable, "-c", READ_PATH, tiny_cache.url, json.dumps(EXTRA_MODULES)],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["codes"] == [0, 0, 0]
    assert result["keys"] > 0
    assert result["loaded"] == []


def test_cli_help_imports_no_extra():
    env = {**os.environ, "RVDATA_NUMBA": "0"}
    code = ("import runpy, sys\nsys.argv = ['rvdata', '--help']\n"
            "try:\n    runpy.run_module('pipelines.cli_rvdata', run_name='__main__')\n"
            "except SystemExit:\n    pass\n"
            f"print(sorted(m for m in {EXTRA_MODULES!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "usage: rvdata" in out.stdout
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_core_dependencies_are_the_reader():
    names = {re.split(r"[<>=!~; \[]", d, maxsplit=1)[0].lower() for d in PYPROJECT["project"]["dependencies"]}
    assert names == {"numpy", "zarr", "numcodecs", "crc32c", "pyarrow", "zstandard", "fsspec", "jsonschema"}
    core = {d.split(">=")[0]: d for d in PYPROJECT["project"]["dependencies"]}
    assert "<" not in core["numpy"]  # numpy 2 is allowed
    assert "<" not in core["pyarrow"]


def test_metadata_lists_the_extras():
    """The installed metadata is this pyproject's (a stale install fails here), and names every
    extra rvdata/extras.py tells users to install."""
    meta = importlib.metadata.metadata("rvfuse")
    provided = set(meta.get_all("Provides-Extra") or [])
    declared = set(PYPROJECT["project"]["optional-dependencies"])
    assert provided == declared
    assert {"nuscenes", "mcap", "train", "ray", "s3", "dev", "all"} <= provided
    assert set(extras.EXTRA_MODULES) <= provided
    assert {e for es in extras.COMMAND_EXTRAS.values() for e in es} <= provided
    (all_extras,) = PYPROJECT["project"]["optional-dependencies"]["all"]  # every extra but dev
    assert set(re.fullmatch(r"rvfuse\[(.*)\]", all_extras).group(1).split(",")) == declared - {"all", "dev"}
    requires = meta.get_all("Requires-Dist") or []
    core = [r for r in requires if "extra ==" not in r]
    assert not [r for r in core if r.split(">")[0].split("<")[0].split("=")[0] in {"torch", "nuscenes-devkit", "numba", "scipy"}]
    urls = dict(u.split(", ", 1) for u in meta.get_all("Project-URL") or [])
    assert {"Homepage", "Documentation", "Changelog"} <= set(urls)
    assert urls["Changelog"].endswith("docs/CHANGELOG.md")


def test_nuscenes_extra_keeps_numpy_1_and_its_pyarrow():
    """nuscenes-devkit 1.2.0 pins numpy < 2 and pyarrow 26 needs numpy 2: the extra says both."""
    nuscenes = PYPROJECT["project"]["optional-dependencies"]["nuscenes"]
    assert "nuscenes-devkit==1.2.0" in nuscenes
    assert any(d.startswith("numpy") and "<2" in d for d in nuscenes)
    assert any(d.startswith("pyarrow") and "<26" in d for d in nuscenes)


def test_version_follows_the_changelog():
    entries = re.findall(r"^## (\d+\.\d+\.\d+)\s*$", (REPO / "docs" / "CHANGELOG.md").read_text(), re.M)
    assert entries, "docs/CHANGELOG.md has no '## MAJOR.MINOR.PATCH' entry"
    assert entries == sorted(entries, key=lambda v: tuple(map(int, v.split("."))), reverse=True)
    version = PYPROJECT["project"]["version"]
    assert version == entries[0]
    assert rvdata.__version__ == version
    assert importlib.metadata.version("rvfuse") == version


def test_the_wheel_schemas_are_schemas_dir():
    """validate reads rvdata/_schemas (the wheel's copy), which in the repository is schemas/
    itself; the package data ships every JSON Schema there."""
    assert validate.SCHEMA_PATH.is_file()
    assert validate.SCHEMA_PATH.resolve() == (REPO / "schemas" / "rvcache.schema.json").resolve()
    shipped = PYPROJECT["tool"]["setuptools"]["package-data"]["rvdata"]
    assert "_schemas/*.json" in shipped
    assert sorted(p.name for p in (REPO / "rvdata" / "_schemas").glob("*.json")) == \
        sorted(p.name for p in (REPO / "schemas").glob("*.json"))


def test_validate_without_its_schema_stops(tiny_cache, tmp_path, monkeypatch):
    monkeypatch.setattr(validate, "SCHEMA_PATH", tmp_path / "rvcache.schema.json")
    with pytest.raises(FileNotFoundError, match=r"rvcache.schema.json: the JSON Schema .* missing"):
        validate.validate_cache(tiny_cache.url)


@pytest.mark.parametrize(("module", "extra"), [
    ("nuscenes.nuscenes", "nuscenes"), ("mcap_ros2.writer", "mcap"), ("google.protobuf", "mcap"),
    ("torch", "train"), ("matplotlib.figure", "plot"), ("s3fs", "s3"), ("numba", "fast"),
    ("ray", "ray"), ("numpy", None), ("torchvision", None), (None, None),
])
def test_extra_for(module, extra):
    assert extras.extra_for(module) == extra


def test_require():
    assert extras.require("fast", "json", what="x") is json
    with pytest.raises(extras.MissingExtraError) as info:
        extras.require("mcap", "rvfuse_no_such_module", what="rvdata build mcap")
    assert str(info.value) == "rvdata build mcap needs the mcap extra: pip install 'rvfuse[mcap]'"
    with pytest.raises(ValueError, match="unknown extra"):
        extras.require("gpu", "json", what="x")


@pytest.mark.parametrize(("command", "options", "want"), [
    ("rvdata build nuscenes", {"engine": "local", "out": "cache"}, ["nuscenes"]),
    ("rvdata build mcap", {"engine": "ray", "out": "s3://b/c"}, ["mcap", "ray", "s3"]),
    ("rvdata validate", {"cache": "s3://b/c"}, ["s3"]),
    ("rvdata build mcap", {"input": ["a.mcap", "s3://b/x.mcap"]}, ["mcap", "s3"]),
    ("rvdata inspect", {"cache": "cache"}, []),
    ("rvmodel export-mcap", {}, ["train", "mcap"]),
    ("rvdata synth", {"fmt": "mcap-ros2", "out": "d"}, ["mcap", "nuscenes"]),
    ("rvdata synth", {"fmt": "nuscenes", "out": "d"}, []),
    ("rvdata build nuscenes", {"engine": "ray"}, ["nuscenes", "ray"]),
])
def test_needed_extras(command, options, want):
    assert extras.needed_extras(command, options) == want


def _hide(monkeypatch, *modules):
    real = extras.installed
    monkeypatch.setattr(extras, "installed", lambda m: m not in modules and real(m))


def test_command_without_its_extra_names_it(tiny_nuscenes, tmp_path, monkeypatch, capsys):
    """`rvdata build nuscenes` without the devkit: one line, exit 2, nothing written."""
    _hide(monkeypatch, "nuscenes")
    out = tmp_path / "cache"
    code = cli_rvdata.main(["build", "nuscenes", "--dataroot", str(tiny_nuscenes.dataroot),
                            "--version", tiny_nuscenes.version, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err == "rvdata build nuscenes needs the nuscenes extra: pip install 'rvfuse[nuscenes]'\n"
    assert not out.exists()


def test_rvmodel_without_torch_names_the_train_extra(monkeypatch, capsys):
    _hide(monkeypatch, "torch")
    assert cli_rvmodel.main(["--help"]) == 2
    assert capsys.readouterr().err == "rvmodel needs the train extra: pip install 'rvfuse[train]'\n"


class _Hidden:
    """A meta path finder that finds none of ``modules``, as if they were not installed."""

    def __init__(self, *modules: str) -> None:
        self.modules = modules

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.modules:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


def test_a_missing_optional_import_names_its_extra(tiny_cache, tmp_path, monkeypatch, capsys):
    """A module imported inside the function that needs it (matplotlib, by rvdata.render)
    surfaces as one line naming the extra, past the up-front check too."""
    for name in [m for m in sys.modules if m.split(".")[0] == "matplotlib" or m == "rvdata.render"]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [_Hidden("matplotlib"), *sys.meta_path])
    monkeypatch.setattr(extras, "COMMAND_EXTRAS", {})
    code = cli_rvdata.main(["render", tiny_cache.url, "--out", str(tmp_path / "x.png")])
    assert code == 2
    assert capsys.readouterr().err == "rvdata render needs the plot extra: pip install 'rvfuse[plot]'\n"
    assert not (tmp_path / "x.png").exists()
