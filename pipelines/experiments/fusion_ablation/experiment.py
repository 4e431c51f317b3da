"""The fusion ablation's configuration (config.toml), shared by run.py and report.py.

``Experiment.from_toml`` reads the experiment's tables (``[experiment]``, ``[synth]``,
``[build]``, ``[eval]``) and the training tables (``[model]``, ``[loss]``, ``[data]``,
``[train]``, rvmodel.config.TrainConfig) of one TOML file; see config.toml for the keys.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

from rvdata.errors import ConfigError
from rvdata.synth import SynthConfig
from rvmodel.config import FUSIONS, TrainConfig

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]


@dataclass(frozen=True)
class Experiment:
    """The resolved config TOML (see config.toml for the meaning of each key)."""

    out: Path
    results: Path
    fusions: tuple[str, ...]
    baseline: str
    seeds: tuple[int, ...]
    workers: int
    version: str
    scenes: int
    synth: SynthConfig
    build_config: Path
    eval_splits: tuple[str, ...]
    eval_scenes: tuple[str, ...]
    warp_every: int
    eval_batch_size: int
    eval_max_samples: int | None
    train: TrainConfig
    source: str
    eval_ap_ious: tuple[float, ...] = (0.7, 0.5)
    eval_l2_iou: float = 0.5
    tag: str = ""  # runs and evaluations go to out/runs/<tag>/, out/eval/<tag>/ (dataset + cache shared)

    def __post_init__(self) -> None:
        bad = [f for f in self.fusions if f not in FUSIONS]
        if bad or not self.fusions:
            raise ConfigError(f"{self.source}: experiment.fusions: expected some of {FUSIONS}, got {self.fusions}")
        if self.baseline not in self.fusions:
            raise ConfigError(f"{self.source}: experiment.baseline {self.baseline!r} is not in fusions")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"{self.source}: experiment.seeds: expected distinct seeds, got {self.seeds}")
        if not (self.eval_splits or self.eval_scenes):
            raise ConfigError(f"{self.source}: [eval] needs splits or scenes (the held-out samples)")
        overlap = set(self.eval_scenes) & set(self.train.data.scenes)
        if overlap:
            raise ConfigError(f"{self.source}: scenes both trained and evaluated on: {sorted(overlap)}")
        if 0.7 not in self.eval_ap_ious:
            raise ConfigError(f"{self.source}: eval.ap_ious must include 0.7 (the paper's AP)")
        if self.warp_every < 1 or self.eval_batch_size < 1:
            raise ConfigError(f"{self.source}: eval.warp_every and eval.batch_size must be >= 1")

    @staticmethod
    def from_toml(path: str | Path, *, out: str | Path | None = None, results: str | Path | None = None) -> Experiment:
        p = Path(path)
        try:
            d = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{p}: config file not found") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: invalid TOML: {e}") from None
        exp, synth, build, ev = (dict(d.pop(k, {})) for k in ("experiment", "synth", "build", "eval"))
        version, scenes = synth.pop("version", "v1.0-mini"), int(synth.pop("scenes", 10))
        try:
            synth_cfg = SynthConfig(**synth)
        except TypeError as e:
            raise ConfigError(f"{p}: [synth] {e}") from None
        train = TrainConfig.from_dict(d, source=str(p))

        def path_of(v: str | Path) -> Path:
            q = Path(v)
            return q if q.is_absolute() else REPO / q

        max_samples = int(ev.get("max_samples", 0))
        return Experiment(
            out=path_of(out or exp.get("out", "exp_out/fusion_ablation")),
            results=path_of(results or exp.get("results", HERE / "results")),
            fusions=tuple(exp.get("fusions", ("early", "late", "incremental"))),
            baseline=str(exp.get("baseline", "early")), seeds=tuple(int(s) for s in exp.get("seeds", (0, 1))),
            workers=int(exp.get("workers", 2)), version=version, scenes=scenes, synth=synth_cfg,
            build_config=path_of(build.get("config", "pipelines/configs/nuscenes.toml")),
            eval_splits=tuple(ev.get("splits", ())), eval_scenes=tuple(ev.get("scenes", ())),
            warp_every=int(ev.get("warp_every", 2)),
            eval_batch_size=int(ev.get("batch_size", 4)), eval_max_samples=max_samples or None,
            train=train, source=str(p), tag=str(exp.get("tag", "")),
            eval_ap_ious=tuple(float(v) for v in ev.get("ap_ious", (0.7, 0.5))),
            eval_l2_iou=float(ev.get("l2_iou", 0.5)),
        )

    @property
    def runs_dir(self) -> Path:
        return self.out / "runs" / self.tag

    @property
    def eval_dir(self) -> Path:
        return self.out / "eval" / self.tag

    def run_config(self, fusion: str, seed: int) -> TrainConfig:
        cfg = self.train.with_overrides(fusion=fusion)
        return replace(cfg, train=replace(cfg.train, seed=seed))
