"""The guard that the objective can be optimised: the tiny model, with the recipe's objective
(pipelines/configs/train-tiny.toml), memorises four real samples: detections at IoU 0.7 and
their 3 s trajectories.

Real chain: rvdata.synth (one 6 s nuScenes-format scene) -> devkit planner -> SampleBuilder
-> rvcache (tests/fixtures/cache.py) -> CacheStream -> RVFuseNet -> rvmodel.evaluate.
The recipe unchanged but for the number of steps, the crop's direction (crop jitter kept
off: memorising four views, not learning from moved ones) and the motion prior (off, below).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from rvdata.config import BuildConfig
from rvmodel.config import TrainConfig
from rvmodel.data import crop_columns, crop_start
from rvmodel.evaluate import evaluate
from rvmodel.train import train
from tests.fixtures.cache import make_cache, real_samples

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "pipelines" / "configs" / "train-tiny.toml"
# 300 steps: on the samples of the jittered synthetic sweeps with ordered native columns
# (rvcache 3.1) 250 steps reached AP_0.7 0.887 and L2 at 3 s 0.68 m, 300 steps 0.95 and 0.36 m,
# 400 steps 0.95 and 0.35 m (2026-12-25, `pytest tests/rvmodel/test_overfit.py -rP`).
OVERFIT_STEPS = 300
MIN_AP_07 = 0.9
MAX_L2_3S_M = 0.5


def _objects_in_crop(sample: dict[str, Any], width: int, center_deg: float) -> int:
    W = sample["valid"].shape[-1]
    s = crop_columns(sample, width, crop_start(W, width, center_deg))
    inst = s["cell_instance"][s["valid"][-1]]
    return len(np.unique(inst[inst >= 0]))


@pytest.fixture(scope="module")
def four_samples(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, float]:
    """A cache of 4 samples of one 6 s scene (3 s of future each) and the crop centre that
    sees the most objects in them."""
    from rvdata.synth import generate_nuscenes

    root = tmp_path_factory.mktemp("overfit")
    generate_nuscenes(root / "ns", scenes=1, seconds=6.0, seed=3)
    items = [p for ps in real_samples(str(root / "ns"), "v1.0-mini", BuildConfig(), frames_per_scene=4,
                                      augmented_frames=0).values() for p in ps]
    assert len(items) == 4
    width = TrainConfig.from_toml(TINY).data.crop_width
    centre = max(range(0, 360, 30), key=lambda c: sum(_objects_in_crop(s, width, c) for s, _ in items))
    assert sum(_objects_in_crop(s, width, centre) for s, _ in items) >= 8
    url = str(root / "cache")
    make_cache(url, {"four": items})
    return url, float(centre)


def test_tiny_model_memorises_four_samples(four_samples: tuple[str, float], tmp_path: Path) -> None:
    url, centre = four_samples
    cfg = TrainConfig.from_toml(TINY)
    # The recipe's objective and model but for the motion prior (below): memorising needs the
    # head to undo the measured velocity cell by cell, which 200 steps do not finish.
    cfg = replace(cfg, model=replace(cfg.model, motion_prior=False),
                  data=replace(cfg.data, split=(), crop_center_deg=centre, crop_jitter_deg=0.0),
                  train=replace(cfg.train, steps=OVERFIT_STEPS, log_every=50,
                                checkpoint_every=OVERFIT_STEPS))
    torch.set_num_threads(1)
    train(url, tmp_path / "run", cfg)
    m = evaluate(url, tmp_path / "run", tmp_path / "eval", splits=("mini_train", "mini_val"),
                 num_pictures=0).metrics["mean"]
    got = {"ap": m["ap"], "l2_m": m["l2_m"], "zero_motion_m": m["l2_zero_motion_m"]}
    print("memorised:", got)  # in the log of every run (pytest -s or -rP), not only on failure
    # The guard asks AP_0.7 >= 0.9 and L2 at 3 s <= 0.5 m. Measured 2026-12-24 (commit a2f5479,
    # rvcache 3.0 samples, one core): 250 steps reached AP_0.7 1.00 and L2 at 3 s 0.33 m
    # in 57 s; 200 steps reach AP_0.7 0.92 and 0.48 m, too close to the 0.5 m for other CPUs'
    # rounding. With the recipe's motion prior 200 steps reach AP_0.7 0.95 but L2 0.81 m
    # (300 steps: 0.89 / 0.57 m), so the guard leaves the prior out; the prior's own tests are in
    # test_model. The paper's loss weights with a plain corner KL (alpha_t = 4, no
    # disentangling) reached AP_0.7 0.02 after 600 steps.
    assert m["ap"]["0.7"] >= MIN_AP_07, got
    assert m["l2_m"]["3"] is not None, got
    assert m["l2_m"]["3"] <= MAX_L2_3S_M, got
