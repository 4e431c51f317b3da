"""rvmodel.evaluate: model -> decode -> metrics, the report tables, and run comparison."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from rvdata.errors import ConfigError, InputError
from rvmodel.config import ModelConfig
from rvmodel.decode import DecodeConfig, Detections
from rvmodel.evaluate import compare_runs, load_metrics, markdown_table, predict
from rvmodel.metrics import EvalConfig, MetricAccumulator
from rvmodel.model import RVFuseNet
from tests.rvmodel.eval_factories import make_ground_truth, make_sample

TINY = ModelConfig(encoder_channels=8, encoder_layers=1, backbone_channels=(8, 16), blocks_per_stage=1, groups=4)


def _metrics(offset_m: float, *, miss: int = 0, name: str = "run") -> dict:
    acc = MetricAccumulator(EvalConfig())
    for s in range(3):
        gt = make_ground_truth(5, seed=s)
        det = gt["boxes"][:, :, [0, 1, 3, 4, 6]].astype(np.float64)[miss:]
        det[:, 1:, 0] += offset_m
        acc.add(det_boxes=det, det_scores=np.full(len(det), 0.8), det_labels=np.ones(len(det), int),
                boxes=gt["boxes"], box_valid=gt["box_valid"], box_class=gt["box_class"],
                box_num_points=gt["box_num_points"], ego_speed_mps=6.0 * s)
    m = acc.compute()
    m["name"] = name
    return m


def test_predict_runs_the_model_and_decodes_every_sample() -> None:
    torch.manual_seed(0)
    model = RVFuseNet(TINY)
    samples = [make_sample(3, seed=s, width=128) for s in range(3)]
    # Threshold 0 keeps every cell of the untrained model: clusters exist and are finite.
    out = list(predict(model, samples, [2, 0, 1], decode_config=DecodeConfig(score_threshold=0.0), batch_size=2))
    assert [i for i, _, _ in out] == [2, 0, 1]
    for i, sample, det in out:
        assert sample is samples[i]
        assert isinstance(det, Detections)
        assert len(det) >= 1
        assert np.all(np.isfinite(det.boxes))
        assert det.boxes.shape[1:] == (7, 5)
        assert int(det.num_cells.sum()) <= int(sample["valid"][-1].sum())
    # The untrained head starts at p(background) = 0.99 (focal prior): nothing passes 0.5.
    _, _, det = next(predict(model, samples, [0], decode_config=DecodeConfig(), batch_size=1))
    assert len(det) == 0


def test_markdown_table_matches_the_paper_layout() -> None:
    table = markdown_table({"incremental": _metrics(0.25, miss=1), "early": _metrics(0.5)})
    lines = table.strip().splitlines()
    assert lines[0].startswith("| Method | AP_0.7 (%) | L2 0s (cm) | L2 1s (cm) | L2 3s (cm)")
    # 4 of 5 objects found per sample at full precision: AP = 80 %; L2 25 cm at 1 s and 3 s.
    assert lines[2].split("|")[1:6] == [" incremental ", " 80.0 ", " 0 ", " 25 ", " 25 "]
    assert lines[3].split("|")[1:6] == [" early ", " 100.0 ", " 0 ", " 50 ", " 50 "]


def test_compare_runs_writes_table_and_speed_bin_plot(tmp_path) -> None:
    dirs = {}
    for name, off in (("early", 0.8), ("late", 0.6), ("incremental", 0.4)):
        d = tmp_path / name
        d.mkdir()
        (d / "metrics.json").write_text(json.dumps(_metrics(off, name=name)))
        dirs[name] = d
    res = compare_runs(list(dirs.values()), tmp_path / "cmp", baseline="early")
    assert res["runs"] == ["early", "late", "incremental"]
    md = (tmp_path / "cmp" / "comparison.md").read_text()
    assert "| late |" in md
    assert "| incremental | 100.0 | 0 | 40 | 40 |" in md
    # Per-bin table: ego bin [5, 10) holds sample 1 (6 m/s): 80 cm -> 40 cm is +50 %, each L2
    # beside the zero-motion L2 of the same objects (the detections' t = 0 boxes are exact,
    # so it is the ground truth's own displacement, the same for every run).
    zm = _metrics(0.8)["classes"]["1"]["ego_speed_bins"][2]
    moved = 100 * zm["gt_motion_m"]["3"]
    assert zm["l2_zero_motion_m"]["3"] == pytest.approx(zm["gt_motion_m"]["3"])
    assert moved > 100.0
    assert f"| 5-10 | 5 | 80 / {moved:.0f} | 60 / {moved:.0f} (+25.0%) | 40 / {moved:.0f} (+50.0%) |" in md
    assert (tmp_path / "cmp" / "speed_bins_l2_3s.png").stat().st_size > 10_000
    with pytest.raises(ConfigError, match="baseline"):
        compare_runs(list(dirs.values()), tmp_path / "cmp2", baseline="nope")


def test_load_metrics_names_the_bad_file(tmp_path) -> None:
    with pytest.raises(InputError, match=r"metrics\.json not found"):
        load_metrics(tmp_path)
    bad = tmp_path / "metrics.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match=re.escape(str(bad))):
        load_metrics(bad)
    bad.write_text("{}")
    with pytest.raises(InputError, match=r"not an rvmodel metrics\.json"):
        load_metrics(bad)


# ----------------------------------------------------------------- end to end on a real cache


@pytest.fixture
def tiny_eval_run(tmp_path):
    """A real rvcache (2 val scenes + 1 train scene, 2 variants each) and an (untrained)
    checkpoint written by rvmodel.checkpoint, as rvmodel train leaves it."""
    from rvmodel.checkpoint import save_checkpoint
    from rvmodel.config import TrainConfig
    from tests.rvmodel.samples import make_sample as make_cache_sample
    from tests.rvmodel.samples import write_cache

    parts = {f"scene-{p}": [make_cache_sample(seed=10 * p + i, num_objects=2) for i in range(2)] for p in range(3)}
    url = write_cache(tmp_path / "cache", parts, split_of={"scene-0": "val", "scene-1": "val", "scene-2": "train"},
                      variants=2)
    torch.manual_seed(0)
    cfg = TrainConfig(model=TINY)
    save_checkpoint(tmp_path / "run" / "checkpoint.pt",
                    {"model": RVFuseNet(TINY).state_dict(), "config": cfg.to_dict(), "step": 0})
    return url, tmp_path / "run", parts


def test_evaluate_end_to_end_on_a_tiny_cache(tiny_eval_run, tmp_path) -> None:
    from rvmodel.evaluate import evaluate
    from rvmodel.metrics import counted_ground_truth

    url, run, parts = tiny_eval_run
    res = evaluate(url, run, tmp_path / "eval", splits=("val",), decode_config=DecodeConfig(score_threshold=0.0),
                   num_pictures=2, batch_size=3)
    m = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert m == json.loads(json.dumps(res.metrics))
    # Only variant 0 of the two val scenes: 4 samples, and every counted object of them.
    assert m["num_samples"] == 4
    expected_gt = sum(int(counted_ground_truth(s["boxes"], s["box_valid"], s["box_num_points"], EvalConfig()).sum())
                      for p in ("scene-0", "scene-1") for s in parts[p])
    assert m["classes"]["1"]["num_gt"] == expected_gt > 0
    assert m["classes"]["1"]["num_det"] > 0
    assert m["name"] == "run"
    assert m["model"]["encoder_channels"] == 8
    table = (tmp_path / "eval" / "table.md").read_text()
    assert table.startswith("| Method | AP_0.7 (%)")
    assert "zero-motion 3s (cm)" in table
    assert "by actor speed" in table
    assert set(m["mean"]["l2_zero_motion_m"]) == {"0", "1", "3"}
    assert len(res.pictures) == 2
    assert all(p.stat().st_size > 10_000 for p in res.pictures)
    with pytest.raises(ConfigError, match=r"splits \['train', 'val'\]"):
        evaluate(url, run, tmp_path / "eval2", splits=("test",))


def test_cli_eval_render_and_export_mcap(tiny_eval_run, tmp_path, capsys) -> None:
    from pipelines.cli_rvdata import main as rvdata_main
    from pipelines.cli_rvmodel import main as rvmodel_main
    from rvmodel.export_mcap import PRED_TOPIC, read_mcap_messages

    url, run, _ = tiny_eval_run
    assert rvmodel_main(["eval", "--cache", url, "--checkpoint", str(run), "--out", str(tmp_path / "e"),
                         "--split", "val", "--pictures", "1", "--score-threshold", "0"]) == 0
    assert "| run |" in capsys.readouterr().out
    assert rvmodel_main(["eval", "--compare", str(tmp_path / "e"), "--out", str(tmp_path / "cmp")]) == 0
    assert (tmp_path / "cmp" / "comparison.md").exists()
    assert rvmodel_main(["export-mcap", "--cache", url, "--checkpoint", str(run), "--out",
                         str(tmp_path / "x.mcap"), "--split", "val"]) == 0
    msgs = read_mcap_messages(tmp_path / "x.mcap")
    assert sum(t == PRED_TOPIC for t, _, _ in msgs) == 4
    assert rvdata_main(["render", url, "--index", "1", "--out", str(tmp_path / "r.png")]) == 0
    assert (tmp_path / "r.png").stat().st_size > 10_000
    # Bad input: a clear error and exit code, no traceback.
    assert rvdata_main(["render", url, "--index", "99", "--out", str(tmp_path / "bad.png")]) == 1
    assert "out of range" in capsys.readouterr().err


def test_oracle_cell_predictions_on_a_real_cache_give_perfect_metrics(tiny_eval_run) -> None:
    """decode + metrics on the cell labels of samples read back from a real rvcache: cells of
    each object predicting its ground truth decode to it (AP 1, L2 0)."""
    from rvdata import open_cache
    from rvmodel.decode import decode
    from tests.rvmodel.eval_factories import cells_from_sample

    url, _, _ = tiny_eval_run
    cache = open_cache(url)
    acc = MetricAccumulator(EvalConfig())
    for i in range(len(cache)):
        s = cache[i]
        det = decode(*cells_from_sample(s, seed=i), DecodeConfig(refine_faces=False))
        acc.add(det_boxes=det.boxes, det_scores=det.score, det_labels=det.label, boxes=s["boxes"],
                box_valid=s["box_valid"], box_class=s["box_class"], box_num_points=s["box_num_points"],
                ego_speed_mps=0.0)
    c = acc.compute()["classes"]["1"]
    assert c["num_gt"] > 0
    assert c["ap"]["0.7"] == pytest.approx(1.0)
    assert c["l2_m"]["3"] == pytest.approx(0.0, abs=1e-5)
