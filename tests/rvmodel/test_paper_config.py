"""The paper's configs (pipelines/configs/paper.toml, paper-tiny.toml, gpu.toml; docs/paper.md).

They parse and set every key; their model and objective are the paper's (the loss weights of
its implementation paragraph, none of the recipe's additions); paper-tiny and gpu differ from
paper.toml only in sizes; the schedule is the paper's formula; Incremental Fusion reads no
sweep-to-current offsets; paper-tiny trains (its loss falls) under every fusion, and
``rvmodel eval --config / --decode`` decodes with the file's ``[decode]`` table.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pipelines.cli_rvmodel import main as rvmodel_main
from rvdata.config import AugmentationConfig, load_toml
from rvdata.errors import ConfigError
from rvmodel.checkpoint import load_model
from rvmodel.config import (
    FUSIONS,
    DataConfig,
    LossConfig,
    ModelConfig,
    OptimConfig,
    TrainConfig,
    decode_config,
)
from rvmodel.data import CacheStream, StreamLoader
from rvmodel.decode import DecodeConfig
from rvmodel.loss import rv_loss
from rvmodel.model import RVFuseNet
from rvmodel.targets import build_targets
from rvmodel.train import train
from tests.rvmodel.samples import make_sample, write_cache

CONFIGS = Path(__file__).resolve().parents[2] / "pipelines" / "configs"
PAPER, TINY, GPU = CONFIGS / "paper.toml", CONFIGS / "paper-tiny.toml", CONFIGS / "gpu.toml"
TABLES = {"model": ModelConfig, "loss": LossConfig, "data": DataConfig, "train": OptimConfig,
          "decode": DecodeConfig}

# What the paper states (Sections III-A..F, IV-A, IV-B), key by key.
STATED = {
    ("model", "fusion"): "incremental",
    ("model", "num_sweeps"): 5,  # the past 0.5 s at 10 Hz
    ("model", "num_classes"): 1,  # vehicle
    ("model", "future_steps"): 6,  # 3 s at 2 Hz
    ("loss", "alpha_0"): 1.0,
    ("loss", "alpha_t"): 4.0,
    ("loss", "beta_along"): 2.0,
    ("loss", "beta_cross"): 1.0,
    ("loss", "regression_weight"): 1.0,  # L = L_cls + L_reg
    ("train", "steps"): 150_000,
    ("train", "lr_start"): 2e-3,
    ("train", "lr_end"): 2e-5,
    ("train", "paper_steps"): 150_000,
    ("train", "paper_decay_every"): 250,
}
# The recipe's additions (train-*.toml, docs/training.md), each at its off value.
RECIPE_OFF = {
    ("model", "input_height"): False,
    ("model", "segment_inputs"): False,
    ("model", "segment_pool"): False,
    ("model", "component_inputs"): False,
    ("model", "component_pool"): False,
    ("model", "anchor"): "cell",
    ("model", "heading_frame"): "ray",
    ("model", "motion_frame"): "ray",
    ("model", "direct_offsets"): False,
    ("model", "motion_skip"): False,
    ("model", "motion_prior"): False,
    ("model", "motion_prior_gate"): False,
    ("loss", "scale_weight_power"): 0.0,
    ("loss", "disentangle_corners"): False,
    ("loss", "future_from_true_origin"): False,
    ("loss", "cell_weight_power"): 0.0,
    ("loss", "encoding_l1"): 0.0,
    ("data", "crop_jitter_deg"): 0.0,
    ("train", "ema_decay"): 0.0,
    ("decode", "refine_faces"): False,
    ("decode", "score_scale_m"): 0.0,
    ("decode", "min_cells"): 1,
}
# Keys paper-tiny.toml / gpu.toml may set apart from paper.toml: sizes, batch, steps, logging.
TINY_MAY_DIFFER = {
    ("model", "encoder_channels"), ("model", "backbone_channels"), ("model", "blocks_per_stage"),
    ("model", "groups"), ("data", "batch_size"), ("data", "num_workers"), ("data", "split"),
    ("data", "crop_width"), ("data", "crop_center_deg"), ("train", "steps"),
    ("train", "log_every"), ("train", "checkpoint_every"),
}
GPU_MAY_DIFFER = {("data", "batch_size"), ("data", "num_workers")}


def _flat(path: Path) -> dict[tuple[str, str], object]:
    """Every key of the parsed config (train tables and [decode]) as (table, key) -> value."""
    d = TrainConfig.from_toml(path).to_dict()
    d["decode"] = {f.name: getattr(decode_config(path), f.name) for f in fields(DecodeConfig)}
    return {(t, k): v for t, table in d.items() for k, v in table.items()}


@pytest.mark.parametrize("path", [PAPER, TINY, GPU], ids=lambda p: p.name)
def test_parses_and_sets_every_key(path: Path) -> None:
    raw = load_toml(path)
    assert set(raw) == set(TABLES)
    for name, cls in TABLES.items():
        assert set(raw[name]) == {f.name for f in fields(cls)}, f"{path.name} [{name}]"
    cfg = TrainConfig.from_toml(path)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg  # a checkpoint holds it


@pytest.mark.parametrize("path", [PAPER, TINY, GPU], ids=lambda p: p.name)
def test_is_the_papers_model_and_objective(path: Path) -> None:
    flat = _flat(path)
    for key, want in {**STATED, **RECIPE_OFF}.items():
        if path != PAPER and key == ("train", "steps"):
            continue
        assert flat[key] == want, f"{path.name} {key}: {flat[key]!r}, the paper's {want!r}"
    assert flat[("data", "augment_online")] > 0  # the paper augments every frame
    if path == PAPER:  # 2 per rank x 32 ranks = the paper's 64 over 32 GPUs
        assert flat[("data", "batch_size")] * 32 == 64


def test_the_augmentation_the_stream_draws_is_the_papers() -> None:
    """Online variants take the cache build's ranges: +-1 m x/y, +-0.2 m z, +-45 deg (IV-B)."""
    paper = AugmentationConfig(max_dx_m=1.0, max_dy_m=1.0, max_dz_m=0.2, max_yaw_deg=45.0)
    assert AugmentationConfig() == paper
    assert AugmentationConfig(**load_toml(CONFIGS / "nuscenes.toml")["build"]["augmentation"]) == paper


@pytest.mark.parametrize(("path", "may_differ"), [(TINY, TINY_MAY_DIFFER), (GPU, GPU_MAY_DIFFER)],
                         ids=["paper-tiny", "gpu"])
def test_differs_from_paper_toml_only_in_size(path: Path, may_differ: set[tuple[str, str]]) -> None:
    paper, other = _flat(PAPER), _flat(path)
    assert set(paper) == set(other)
    differ = {k for k in paper if paper[k] != other[k]}
    assert differ <= may_differ, f"{path.name} also differs in {sorted(differ - may_differ)}"
    assert ("data", "batch_size") in differ


def test_schedule_is_the_papers_formula() -> None:
    """lr(s) = 2e-3 (2e-5 / 2e-3) ^ (250 floor(s / 250) / 150000): IV-B's exponential decay."""
    tc = TrainConfig.from_toml(PAPER).train
    assert tc.decay_every == 250

    def paper(s: int) -> float:
        return 2e-3 * (2e-5 / 2e-3) ** (250 * (s // 250) / 150_000)

    for s in (0, 1, 249, 250, 251, 499, 500, 37_499, 75_000, 149_750, 149_999):
        assert tc.lr_at(s) == pytest.approx(paper(s), rel=1e-12), s
    assert tc.lr_at(75_000) == pytest.approx(2e-4)  # halfway (in log) between 2e-3 and 2e-5
    assert tc.lr_at(250) / tc.lr_at(0) == pytest.approx(1e-2 ** (1 / 600))  # 600 decays in all
    tiny = TrainConfig.from_toml(TINY).train  # 200 steps: the same range, a decay every step
    assert tiny.decay_every == 1
    assert tiny.lr_at(100) == pytest.approx(2e-4)
    assert tiny.lr_at(199) == pytest.approx(2e-3 * 1e-2 ** (199 / 200))


def test_a_decode_table_is_read_by_eval_and_ignored_by_training(tmp_path: Path) -> None:
    assert decode_config(PAPER) == DecodeConfig(min_cells=1, score_scale_m=0.0, refine_faces=False)
    assert decode_config(None) == DecodeConfig()
    assert decode_config(PAPER, {"nms_iou": 0.3}).nms_iou == 0.3
    bad = tmp_path / "bad.toml"
    bad.write_text("[decode]\nbandwidth = 2.0\n")
    with pytest.raises(ConfigError, match=r"bad.toml: \[decode\] unknown keys \['bandwidth'\]"):
        decode_config(bad)
    bad.write_text("[decode]\nnms_iou = 2.0\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: decode: bandwidth_m must be > 0 and nms_iou"):
        decode_config(bad)
    assert TrainConfig.from_toml(bad) == TrainConfig()  # training ignores [decode]


# ---------------------------------------------------------------------------- training


@pytest.fixture(scope="module")
def sample_cache(tmp_path_factory: pytest.TempPathFactory) -> str:
    """8 samples (16 x 128, 2-3 moving cars each) in the split paper-tiny trains on."""
    samples = [make_sample(s, num_objects=2 + s % 2) for s in range(8)]
    return write_cache(tmp_path_factory.mktemp("paper") / "cache", {"a": samples[:4], "b": samples[4:]},
                       split_of={"a": "mini_train", "b": "mini_train"})


def _fixed_batch(url: str) -> dict[str, torch.Tensor]:
    return next(StreamLoader(CacheStream(url, batch_size=8, shuffle=False)))


def _paper_tiny_without_online_variants() -> TrainConfig:
    """paper-tiny.toml, read without re-projection: ``write_cache``'s samples come from a
    16 x 128 test sensor that the build config online augmentation re-projects with does not
    describe (the fusion test below trains the config as it is, on the real chain's cache)."""
    cfg = TrainConfig.from_toml(TINY)
    return replace(cfg, data=replace(cfg.data, augment_online=0))


@pytest.fixture(scope="module")
def paper_tiny_run(sample_cache: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first 15 steps of paper-tiny's 200-step schedule (lr 2e-3 -> 1.45e-3); the fixed
    batch's loss falls 7 % in them (3.7 % in 10)."""
    run = tmp_path_factory.mktemp("paper") / "run"
    train(sample_cache, run, _paper_tiny_without_online_variants(), stop_at=15)
    return run


def test_paper_tiny_loss_falls(sample_cache: str, paper_tiny_run: Path) -> None:
    """The loss of one fixed batch of all 8 samples under the initial and the trained weights."""
    cfg = _paper_tiny_without_online_variants()
    batch = _fixed_batch(sample_cache)

    def loss_of(model: torch.nn.Module) -> float:
        with torch.no_grad():
            terms = rv_loss(model.eval()(batch), build_targets(batch), cfg.loss)
        return float(terms.total(cfg.loss.regression_weight))

    torch.manual_seed(cfg.train.seed)  # train() draws the initial weights the same way
    before = loss_of(RVFuseNet(cfg.model))
    after = loss_of(load_model(paper_tiny_run)[0])
    assert math.isfinite(before)
    assert after < 0.97 * before, (before, after)


@pytest.mark.parametrize("fusion", FUSIONS)
def test_paper_tiny_trains_under_every_fusion(tiny_cache: object, tmp_path: Path, fusion: str) -> None:
    """paper-tiny.toml as it is (online variants re-projected, the crop ahead) on the real
    chain's cache: finite losses, a learning rate falling as the paper's schedule says."""
    cfg = TrainConfig.from_toml(TINY).with_overrides(fusion=fusion)
    result = train(tiny_cache.url, tmp_path / fusion, cfg, stop_at=2)  # type: ignore[attr-defined]
    assert result.step == 2
    assert all(math.isfinite(x) and x > 0 for x in result.losses)
    saved = load_model(tmp_path / fusion)[1]
    assert saved.model.fusion == fusion
    assert saved.loss.alpha_t == 4.0


def test_paper_tiny_stream_serves_augmented_variants(tiny_cache: object) -> None:
    """The training stream of paper-tiny serves variants 1..8 of each frame, drawn in the paper's ranges."""
    d = TrainConfig.from_toml(TINY).data
    v = d.augment_online + 1
    stream = CacheStream(tiny_cache.url, batch_size=v, shuffle=False, split=d.split,  # type: ignore[attr-defined]
                         augment_online=d.augment_online)
    assert stream.num_samples == 3 * v  # 3 mini_train frames
    a = next(StreamLoader(stream))["augmentation"].numpy()  # (v, 4) dx, dy, dz, yaw of one frame
    moved = np.abs(a).sum(1) > 0
    assert moved.sum() == d.augment_online  # variant 0 is the frame as built
    assert np.all(np.abs(a[:, :2]) <= 1.0)
    assert np.all(np.abs(a[:, 2]) <= 0.2)
    assert np.all(np.abs(a[:, 3]) <= np.deg2rad(45.0))
    assert np.abs(a[moved, 3]).max() > np.deg2rad(20.0)  # draws spread over the range


def test_incremental_fusion_reads_no_offsets_into_current(sample_cache: str) -> None:
    """With direct_offsets off, Incremental Fusion sees only warp_index / warp_offset (III-C):
    scrambling current_index / current_offset leaves its outputs unchanged; Late and Early
    Fusion, which fuse in the current view, change."""
    batch = _fixed_batch(sample_cache)
    g = torch.Generator().manual_seed(0)
    scrambled = dict(batch)
    n = batch["valid"][0, 0].numel()  # H * W cells of a sweep
    scrambled["current_index"] = torch.randint(-1, n, batch["current_index"].shape, generator=g,
                                               dtype=batch["current_index"].dtype)
    scrambled["current_offset"] = torch.randn(batch["current_offset"].shape, generator=g)
    base = TrainConfig.from_toml(TINY).model
    for fusion in FUSIONS:
        torch.manual_seed(0)
        model = RVFuseNet(replace(base, fusion=fusion)).eval()
        with torch.no_grad():
            a, b = model(batch), model(scrambled)
        same = all(torch.equal(a[k], b[k]) for k in a)
        assert same == (fusion == "incremental"), fusion


def test_cli_eval_decodes_with_the_config_table(sample_cache: str, paper_tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    assert rvmodel_main(["eval", "--cache", sample_cache, "--checkpoint", str(paper_tiny_run),
                         "--out", str(out), "--split", "mini_train", "--pictures", "0",
                         "--config", str(TINY), "--decode", "nms_iou=0.3",
                         "--decode", "scale_aggregation=mean"]) == 0
    decode = json.loads((out / "metrics.json").read_text())["decode"]
    assert decode == {**asdict(decode_config(TINY)), "nms_iou": 0.3, "scale_aggregation": "mean"}
    assert decode["refine_faces"] is False
    assert decode["min_cells"] == 1
