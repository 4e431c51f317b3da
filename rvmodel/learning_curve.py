"""Learning curves: held-out evaluation during training (``[train] eval_every``).

Every ``eval_every`` steps, and at the last step, rank 0 measures the model on held-out
samples with rvmodel.evaluate.measure (the same predict / decode / metrics as
``rvmodel eval``, on the training crop as ``rvmodel eval`` applies it), adds the columns
``HELDOUT_COLUMNS`` to that step's row of ``metrics.csv``, and redraws
``learning_curve.png`` (rvmodel.plots.plot_learning_curve) from the whole file.

Which samples (``held_out_indices``), always variant 0 (no augmentation):

* ``eval_split`` given: the samples of those splits (as ``rvmodel eval --split``);
* else the samples training never sees: not (split in ``data.split`` and scene in
  ``data.scenes``), an empty filter matching everything; e.g. ``mini_val`` when training on
  ``mini_train``. A ConfigError when there are none (training on every split and scene).

At most ``eval_max_samples`` of them (0: all), evenly spaced over the held-out set so that
a few dozen samples still cover every held-out scene. The samples are read once and kept
in memory (up to ``MEMO_BYTES``) between evaluations, so an evaluation costs the model's
forward passes and the decoding, not the reads.

Notation: S: held-out samples.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rvdata.errors import ConfigError
from rvmodel.config import DataConfig, TrainConfig

log = logging.getLogger(__name__)

CURVE_NAME = "learning_curve.png"
MEMO_BYTES = 512 << 20
# metrics.csv columns of a held-out evaluation (empty on the other rows).
HELDOUT_COLUMNS = ("heldout_ap_0.5", "heldout_ap_0.7", "heldout_l2_1s_m", "heldout_l2_3s_m",
                   "heldout_zero_motion_l2_1s_m", "heldout_zero_motion_l2_3s_m", "heldout_samples", "heldout_s")


def held_out_indices(manifest: Any, data: DataConfig, eval_split: tuple[str, ...] = (), *,
                     max_samples: int = 0, where: str = "cache") -> np.ndarray:
    """Cache indices of the held-out samples (module doc), sorted, at most ``max_samples``."""
    from rvmodel.data import select_samples

    variant0 = select_samples(manifest, variants=(0,))
    if eval_split:
        idx = select_samples(manifest, split=eval_split, variants=(0,))
        what = f"split in {list(eval_split)}"
    else:
        trained = select_samples(manifest, split=data.split, scenes=data.scenes)
        idx = np.setdiff1d(variant0, trained)
        what = f"held out from training (data.split {list(data.split)}, data.scenes {list(data.scenes)})"
    if idx.size == 0:
        have = sorted(set(manifest.column("split").to_pylist())) if "split" in manifest.column_names else []
        raise ConfigError(f"{where}: train.eval_every needs held-out samples: none with variant 0 and {what}; "
                          f"the cache has splits {have}; set train.eval_split")
    if max_samples and idx.size > max_samples:
        idx = idx[np.unique(np.linspace(0, idx.size - 1, max_samples).round().astype(np.int64))]
    return idx


class _Memo:
    """A cache view whose samples, once read, are kept (up to ``budget`` bytes)."""

    def __init__(self, cache: Any, budget: int) -> None:
        self._cache, self._budget, self._bytes = cache, budget, 0
        self._kept: dict[int, dict[str, np.ndarray]] = {}
        self.manifest, self.spec = cache.manifest, cache.spec

    def __len__(self) -> int:
        return len(self._cache)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if i in self._kept:
            return self._kept[i]
        sample = self._cache[i]
        size = sum(v.nbytes for v in sample.values() if isinstance(v, np.ndarray))
        if self._bytes + size <= self._budget:
            self._kept[i], self._bytes = sample, self._bytes + size
        return sample


class HeldoutEval:
    """The held-out evaluation of one run (module doc). Built on every rank, so that a bad
    ``eval_split`` fails everywhere at once; only rank 0 calls it."""

    def __init__(self, cache_url: str, cfg: TrainConfig, *, device: str | torch.device = "cpu",
                 batch_size: int = 4) -> None:
        from rvdata import open_cache
        from rvmodel.data import CroppedCache
        from rvmodel.metrics import EvalConfig

        tc, dc = cfg.train, cfg.data
        self.every, self.last_step, self.device, self.batch_size = tc.eval_every, tc.steps, device, batch_size
        cache = open_cache(cache_url, **dc.storage)
        self.indices = held_out_indices(cache.manifest, dc, tc.eval_split, max_samples=tc.eval_max_samples,
                                        where=cache_url)
        if "ego_speed_mps" not in cache.manifest.column_names:
            raise ConfigError(f"{cache_url}: manifest has no ego_speed_mps column")
        self.ego = cache.manifest.column("ego_speed_mps").to_numpy(zero_copy_only=False)
        view = CroppedCache(cache, dc.crop_width, dc.crop_center_deg) if dc.crop_width else cache
        self.view = _Memo(view, MEMO_BYTES)
        self.eval_config = EvalConfig(classes=tuple(range(1, cfg.model.num_classes + 1)))
        self.metrics: dict[str, Any] | None = None  # the last evaluation's full metrics dict

    def due(self, step: int) -> bool:
        return self.every > 0 and (step % self.every == 0 or step == self.last_step)

    def __call__(self, model: torch.nn.Module, step: int) -> dict[str, float | int | str]:
        """Measure ``model`` (left in eval mode) -> the HELDOUT_COLUMNS of this step's row."""
        from rvmodel.evaluate import measure

        t0 = time.perf_counter()
        m = measure(model, self.view, self.indices, ego_speed_mps=self.ego, eval_config=self.eval_config,
                    batch_size=self.batch_size, device=self.device)
        self.metrics = m
        row = heldout_row(m, seconds=time.perf_counter() - t0)
        log.info("held-out step %d: %s", step, ", ".join(f"{k[8:]} {v}" for k, v in row.items()))
        return row

    def plot(self, metrics_csv: Path) -> Path:
        from rvmodel.plots import plot_learning_curve

        return plot_learning_curve(metrics_csv.with_name(CURVE_NAME), read_rows(metrics_csv))


def heldout_row(metrics: dict[str, Any], *, seconds: float) -> dict[str, float | int | str]:
    """A metrics dict (rvmodel.metrics) -> the HELDOUT_COLUMNS values ("" where undefined)."""
    mean = metrics["mean"]

    def v(x: float | None) -> float | str:
        return "" if x is None or not math.isfinite(x) else round(float(x), 6)

    return {
        "heldout_ap_0.5": v(mean["ap"].get("0.5")), "heldout_ap_0.7": v(mean["ap"].get("0.7")),
        "heldout_l2_1s_m": v(mean["l2_m"].get("1")), "heldout_l2_3s_m": v(mean["l2_m"].get("3")),
        "heldout_zero_motion_l2_1s_m": v(mean["l2_zero_motion_m"].get("1")),
        "heldout_zero_motion_l2_3s_m": v(mean["l2_zero_motion_m"].get("3")),
        "heldout_samples": int(metrics["num_samples"]), "heldout_s": round(seconds, 3),
    }


def read_rows(metrics_csv: Path) -> list[dict[str, str]]:
    with Path(metrics_csv).open(newline="") as f:
        return list(csv.DictReader(f))
