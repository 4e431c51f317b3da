"""pipelines/experiments/fusion_ablation: config checks, the cropped evaluation view, seed
statistics, and (slow) the whole script on tiny settings: synthetic data -> cache -> 3
fusions x 2 seeds -> evaluation -> report, then a rerun that resumes without retraining."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipelines.experiments.fusion_ablation import report
from pipelines.experiments.fusion_ablation.experiment import Experiment
from pipelines.experiments.fusion_ablation.run import main
from rvdata.errors import ConfigError
from rvmodel.data import CroppedCache

TINY_TOML = """
[experiment]
fusions = ["early", "late", "incremental"]
baseline = "early"
seeds = [0, 1]
workers = 2
[synth]
version = "v1.0-mini"
scenes = 2
seconds = 3.0
seed = 0
[eval]
scenes = ["scene-0103"]
warp_every = 3
max_samples = 6
[model]
encoder_channels = 8
encoder_layers = 1
backbone_channels = [8, 16]
blocks_per_stage = 1
groups = 4
[data]
batch_size = 2
block_size = 2
split = []
scenes = ["scene-0061"]
crop_width = 256
crop_center_deg = 90.0  # ahead of the ego, where scene-0103 has 4-8 vehicles with cells
[train]
steps = 3
checkpoint_every = 2
"""


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "ablation.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(("old", "new", "message"), [
    ('baseline = "early"', 'baseline = "none"', "baseline"),
    ('fusions = ["early", "late", "incremental"]', 'fusions = ["early", "sideways"]', "fusions"),
    ("seeds = [0, 1]", "seeds = [1, 1]", "distinct seeds"),
    ('scenes = ["scene-0103"]', 'scenes = ["scene-0061"]', "both trained and evaluated"),
    ("seconds = 3.0", "seconds = 3.0\nwheels = 4", "[synth]"),
])
def test_bad_config_is_a_config_error_naming_the_key(tmp_path: Path, old: str, new: str, message: str) -> None:
    assert old in TINY_TOML
    path = _write(tmp_path, TINY_TOML.replace(old, new, 1))
    with pytest.raises(ConfigError, match=message):
        Experiment.from_toml(path)


def test_cli_exits_2_on_a_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, TINY_TOML.replace("seeds = [0, 1]", "seeds = []"))
    assert main(["--config", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "experiment.seeds" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_run_config_differs_only_in_fusion_and_seed(tmp_path: Path) -> None:
    exp = Experiment.from_toml(_write(tmp_path, TINY_TOML))
    a, b = exp.run_config("early", 0), exp.run_config("incremental", 1)
    assert (a.model.fusion, a.train.seed, b.model.fusion, b.train.seed) == ("early", 0, "incremental", 1)
    assert (a.loss, a.data) == (b.loss, b.data)
    assert a.train.steps == b.train.steps == 3
    assert a.model.encoder_channels == b.model.encoder_channels == 8


def test_cropped_view_counts_only_cells_inside_the_crop(tiny_cache) -> None:  # type: ignore[no-untyped-def]
    from rvdata import open_cache

    cache = open_cache(tiny_cache.url)
    W = tiny_cache.samples[0]["valid"].shape[-1]
    width = 128
    c0 = (W - width) // 2
    checked_outside = 0
    for i, full in enumerate(tiny_cache.samples):
        got = CroppedCache(cache, width)[i]
        assert got["valid"].shape[-1] == width
        inst = full["cell_instance"][:, c0 : c0 + width][full["valid"][-1][:, c0 : c0 + width]]
        M = len(full["boxes"])
        want = np.array([np.count_nonzero(inst == m) for m in range(M)], np.int32)
        np.testing.assert_array_equal(got["box_num_points"], want)
        np.testing.assert_array_equal(got["boxes"], full["boxes"])  # boxes kept, only counts change
        checked_outside += int(np.sum((want == 0) & (full["box_num_points"] > 0)))
    assert checked_outside > 0  # some objects with points lie outside the crop: they stop counting


def test_stat_is_mean_and_half_range_ignoring_missing() -> None:
    s = report._stat([0.2, 0.6, None])
    assert math.isclose(s["mean"], 0.4)
    assert math.isclose(s["spread"], 0.2)
    assert report._stat([None, None])["mean"] is None
    assert report._fmt(report._stat([0.1, 0.3]), 100, 1) == "20.0 ± 10.0"
    assert report._fmt(report._stat([0.1, None]), 100, 1) == "10.0 (n=1)"  # no fake zero spread


@pytest.mark.slow
def test_whole_ablation_on_tiny_settings_and_resume(tmp_path: Path) -> None:
    config = _write(tmp_path, TINY_TOML)
    out, results = tmp_path / "work", tmp_path / "results"
    args = ["--config", str(config), "--out", str(out), "--results", str(results)]
    assert main(args) == 0

    doc = json.loads((results / "summary.json").read_text())
    assert not doc["partial"]
    names = [f"{f}-s{s}" for s in (0, 1) for f in ("early", "late", "incremental")]
    per_run = {n: json.loads((out / "eval" / n / "metrics.json").read_text()) for n in names}
    for n, m in per_run.items():
        assert (m["fusion"], m["crop_width"], m["scenes"]) == (n.split("-")[0], 256, ["scene-0103"])
        assert m["num_samples"] == 6
        assert m["classes"]["1"]["num_gt"] > 0  # vehicles in the crop count as ground truth
        assert set(m["mean"]["l2_zero_motion_m"]) == {"0", "1", "3"}  # rvmodel's measure, baseline beside
    for f in ("early", "late", "incremental"):  # the table's means are the per-seed metrics' means
        ap = [per_run[f"{f}-s{s}"]["mean"]["ap"]["0.7"] for s in (0, 1)]
        assert math.isclose(doc["summary"]["headline"][f]["ap_0.7"]["mean"], float(np.mean(ap)))
    # seeds changed the training: the two seeds' weights differ for one fusion
    import torch

    w = [torch.load(out / "runs" / f"late-s{s}" / "checkpoint.pt", weights_only=True)["model"] for s in (0, 1)]
    assert any(not torch.equal(w[0][k], w[1][k]) for k in w[0])
    assert doc["warp_loss"]["samples"] == 2  # 6 held-out samples, every 3rd
    md = (results / "results.md").read_text()
    for text in ("Incremental Fusion", "± ", "k->current", "fig4_speed_bins.png", "zero-motion 3s (cm)",
                 "zero-motion 3s Early Fusion (cm)"):
        assert text in md
    for png in ("fig4_speed_bins.png", "seed0/speed_bins_l2_3s.png", "seed1/speed_bins_l2_3s.png"):
        assert (results / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # a rerun trains nothing again (checkpoints untouched) and reports the same numbers
    stamps = {n: (out / "runs" / n / "checkpoint.pt").stat().st_mtime_ns for n in names}
    assert main(args) == 0
    assert stamps == {n: (out / "runs" / n / "checkpoint.pt").stat().st_mtime_ns for n in names}
    again = json.loads((results / "summary.json").read_text())
    assert again["summary"] == doc["summary"]

    # a partial report: seed 1's incremental run is not finished -> only seed 0, labelled
    (out / "runs" / "incremental-s1" / "done.json").unlink()
    assert main([*args, "--report-only"]) == 0
    partial = json.loads((results / "summary.json").read_text())
    assert partial["partial"]
    assert partial["config"]["seeds"] == [0]
    assert "PARTIAL RESULTS" in (results / "results.md").read_text()


def test_report_does_not_import_the_runner() -> None:
    """run.py drives report.py; report.py only needs the config (experiment.py)."""
    import ast

    import pipelines.experiments.fusion_ablation.report as report_module

    tree = ast.parse(Path(report_module.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert "pipelines.experiments.fusion_ablation.run" not in imported
    assert "pipelines.experiments.fusion_ablation.experiment" in imported
