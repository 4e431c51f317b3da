"""Training configuration: model, loss, data and optimisation, frozen and validated.

A run's config is one TOML file with four tables, ``[model]``, ``[loss]``, ``[data]`` and
``[train]`` (see pipelines/configs/train-tiny.toml). Each table maps onto one frozen
dataclass; ``TrainConfig.to_dict`` gives plain primitives only, so a checkpoint can hold it
and still load with ``torch.load(..., weights_only=True)``. A fifth table, ``[decode]``,
is the evaluation's decoding (``decode_config``, ``rvmodel eval --config``); training
ignores it (pipelines/configs/paper.toml states the paper's model with all five).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

from rvdata.config import load_toml
from rvdata.errors import ConfigError

if TYPE_CHECKING:
    from rvmodel.decode import DecodeConfig

Fusion = Literal["incremental", "late", "early"]
FUSIONS: tuple[str, ...] = get_args(Fusion)
Anchor = Literal["cell", "segment", "component"]
ANCHORS: tuple[str, ...] = get_args(Anchor)
Frame = Literal["ray", "sensor"]
FRAMES: tuple[str, ...] = get_args(Frame)
PriorEstimator = Literal["mean", "median", "track"]
PRIOR_ESTIMATORS: tuple[str, ...] = get_args(PriorEstimator)


def _positive(where: str, **values: float) -> None:
    for name, v in values.items():
        if not (isinstance(v, int | float) and v > 0):
            raise ConfigError(f"{where}.{name}: expected a number > 0, got {v!r}")


@dataclass(frozen=True)
class ModelConfig:
    """RV-FuseNet sizes. The range image width must divide by 2 ** (len(backbone_channels) - 1)."""

    fusion: Fusion = "incremental"
    num_sweeps: int = 5  # K
    num_classes: int = 1  # C (class 0 = background is extra)
    future_steps: int = 6  # T
    encoder_channels: int = 32  # per-sweep feature width
    encoder_layers: int = 2
    backbone_channels: tuple[int, ...] = (32, 64, 128)  # one per scale, width halves per scale
    blocks_per_stage: int = 2
    groups: int = 8  # GroupNorm groups (per-sample statistics: DDP-exact, batch-size free)
    range_scale_m: float = 50.0  # input normalisation of ranges
    intensity_scale: float = 100.0
    # Extra input channel: the point's height z = r sin(elevation) / height_scale_m in its
    # sweep's own frame (LaserNet's height channel; the paper lists r, theta, e, r0, theta0).
    input_height: bool = False
    height_scale_m: float = 2.0
    # Row-segment context (rvmodel.segments, an rvfuse addition): ``segment_inputs`` adds six
    # input channels per sweep (ray-frame offsets to its row segment's mean, first and last
    # point, / offset_scale_m); ``segment_pool`` concatenates the backbone features averaged
    # over each current-sweep cell's segment before the heads (one more residual block).
    segment_inputs: bool = False
    segment_pool: bool = False
    # Surface components (rvmodel.segments, off in every config): row segments joined across rows where
    # the surface is steep. ``component_inputs`` adds eight input channels per sweep (the
    # component's mean, visible height, top, rows, extents, size; scaled in rvmodel.model);
    # ``component_pool`` makes segment_pool average over the component instead of the row run.
    component_inputs: bool = False
    component_pool: bool = False
    # Where a cell's t = 0 centre offset starts (rvmodel.model): "cell" (LaserNet: the head
    # regresses the whole offset from the cell's point), "segment" / "component": the head
    # regresses the residual from the mean point of the cell's row segment / surface component.
    anchor: Anchor = "cell"
    # The frame the box head predicts headings (yaw, every step) and future motion (t >= 1)
    # in: "ray" (LaserNet: relative to the cell's azimuth) or "sensor" (the current sensor's
    # axes; rvmodel.model rotates them into the ray-relative encoding, so loss and decode are
    # unchanged). The t = 0 centre offset is always in the ray frame.
    heading_frame: Frame = "ray"
    motion_frame: Frame = "ray"
    # Incremental fusion only: the fused image also carries, for every past sweep k, its
    # direct current_offset[k] and hit (4 (K-1) channels, as Late fusion gathers them): the
    # displacement over 0.1-0.4 s seen at once, besides the recurrence over 0.1 s steps.
    direct_offsets: bool = False
    # A linear path from every past sweep's hit and current_offset[k] at the cell (and their
    # mean over its row segment, with segment_pool) into the box head's future-motion channels,
    # added to the head's output: a forecast that scales with the measured displacement, also
    # at speeds the training scenes rarely hold (rvmodel.model).
    motion_skip: bool = False
    # The future motion channels start from a constant-velocity forecast: each cell's velocity
    # measured from every past sweep's current_offset (where the index map hit) over its time
    # to the current sweep, held for 0.5 t s; cells without a hit take their row segment's
    # mean; the head learns the residual (rvmodel.model).
    motion_prior: bool = False
    motion_prior_max_mps: float = 40.0  # a sweep implying more (per axis) is another surface: ignored
    motion_prior_agree_mps: float = 0.0  # > 0: a sweep further than this from the sweeps' median: ignored
    motion_prior_gate: bool = False  # the prior of step t is scaled by a learned sigmoid gate per cell
    motion_prior_pool: bool = False  # every cell's measured velocity is its row segment's mean
    # "mean" (with motion_prior_pool: the segment's mean), "median" (the segment's median per
    # axis), "track" (radial: the median; tangential: the segment's centroid tracked through
    # the index maps): rvmodel.model.measured_velocity
    motion_prior_estimator: PriorEstimator = "mean"
    # "track": > 0, a tracked sample whose radial velocity differs from the offsets' by more is dropped
    motion_prior_track_agree_mps: float = 0.0
    offset_scale_m: float = 2.0  # normalisation of warp / current offsets
    motion_scale_m: float = 2.0  # box head output unit of motion per 0.5 s future step

    def __post_init__(self) -> None:
        object.__setattr__(self, "backbone_channels", tuple(int(c) for c in self.backbone_channels))
        if self.anchor not in ANCHORS:
            raise ConfigError(f"model.anchor: expected one of {ANCHORS}, got {self.anchor!r}")
        for name in ("heading_frame", "motion_frame"):
            if getattr(self, name) not in FRAMES:
                raise ConfigError(f"model.{name}: expected one of {FRAMES}, got {getattr(self, name)!r}")
        if self.motion_prior_estimator not in PRIOR_ESTIMATORS:
            raise ConfigError(f"model.motion_prior_estimator: expected one of {PRIOR_ESTIMATORS}, "
                              f"got {self.motion_prior_estimator!r}")
        if self.fusion not in FUSIONS:
            raise ConfigError(f"model.fusion: expected one of {FUSIONS}, got {self.fusion!r}")
        if self.num_sweeps < 2:
            raise ConfigError(f"model.num_sweeps: expected >= 2, got {self.num_sweeps}")
        if not self.backbone_channels:
            raise ConfigError("model.backbone_channels: needs at least one scale")
        _positive("model", num_classes=self.num_classes, future_steps=self.future_steps,
                  encoder_channels=self.encoder_channels, encoder_layers=self.encoder_layers,
                  blocks_per_stage=self.blocks_per_stage, groups=self.groups,
                  range_scale_m=self.range_scale_m, intensity_scale=self.intensity_scale,
                  height_scale_m=self.height_scale_m,
                  offset_scale_m=self.offset_scale_m, motion_scale_m=self.motion_scale_m,
                  motion_prior_max_mps=self.motion_prior_max_mps)
        for c in (self.encoder_channels, *self.backbone_channels):
            if c % self.groups:
                raise ConfigError(f"model: channel width {c} is not a multiple of groups={self.groups}")

    @property
    def width_multiple(self) -> int:
        return 2 ** (len(self.backbone_channels) - 1)


@dataclass(frozen=True)
class LossConfig:
    """Weights of Section III-F: L = L_cls + 1/(T+1) sum_t alpha_t sum_a beta_a L_{a,t}."""

    focal_gamma: float = 2.0
    alpha_0: float = 1.0
    alpha_t: float = 0.1  # per future step (the paper: 4; the recipe: 0.3, docs/training.md)
    beta_along: float = 2.0
    beta_cross: float = 1.0
    gt_scale_m: float = 0.1  # Laplace scale of the ground-truth corner distribution Q
    min_motion_m: float = 0.5  # displacement below which along-track falls back to heading
    regression_weight: float = 1.0
    # Future steps: the corner means' KL gradient is multiplied by the detached predicted
    # scale to this power (beta-NLL, Seitzer et al. 2022; rvmodel.loss.corner_kl): 1 gives
    # them an L1 gradient whatever sigma has learned, 0 is the paper's plain KL (whose mean
    # gradient shrinks as 1 / sigma: a growing sigma absorbs the error).
    scale_weight_power: float = 1.0
    detach_future_origin: bool = True  # future steps do not move the t = 0 box (rvmodel.targets)
    # Training only: a future step's centre is the predicted motion added to the *true* t = 0
    # centre, so the motion head learns the object's displacement and not, besides it, the
    # cell's t = 0 centre error (rvmodel.loss; with detach_future_origin, else the future
    # steps still pull the t = 0 centre).
    future_from_true_origin: bool = False
    # Object j's loss (the mean over its cells) weighs |cells(j)| ** p: 0 is the paper's
    # 1/M sum_j (every object alike), 1 the mean over all foreground cells (rvmodel.loss).
    cell_weight_power: float = 0.0
    # Disentangled corners (Simonelli et al. 2019): the corner KL is the mean of three, each
    # with one parameter group (centre, size, yaw) predicted and the others true, so that a
    # wrong yaw or size no longer cancels the centre's L1 corner gradient (rvmodel.loss).
    disentangle_corners: bool = False
    # Weight of an auxiliary L1 loss on each foreground cell's t = 0 encoding (log l, log w,
    # and the centre offset in the cell's ray frame, rvmodel.targets), added to the cell's
    # loss l_i: a per-cell signal for where the centre lies (0: the paper's corner KL only).
    encoding_l1: float = 0.0

    def __post_init__(self) -> None:
        if not self.focal_gamma >= 0:
            raise ConfigError(f"loss.focal_gamma: expected >= 0, got {self.focal_gamma!r}")
        _positive("loss", alpha_0=self.alpha_0, alpha_t=self.alpha_t, beta_along=self.beta_along,
                  beta_cross=self.beta_cross, gt_scale_m=self.gt_scale_m,
                  min_motion_m=self.min_motion_m, regression_weight=self.regression_weight)
        if not 0 <= self.scale_weight_power <= 1:
            raise ConfigError(f"loss.scale_weight_power: expected in [0, 1], got {self.scale_weight_power!r}")
        if not 0 <= self.cell_weight_power <= 1:
            raise ConfigError(f"loss.cell_weight_power: expected in [0, 1], got {self.cell_weight_power!r}")
        if not self.encoding_l1 >= 0:
            raise ConfigError(f"loss.encoding_l1: expected >= 0, got {self.encoding_l1!r}")


@dataclass(frozen=True)
class DataConfig:
    """What to stream and how. ``batch_size`` is per rank (global batch = batch_size x ranks)."""

    batch_size: int = 4
    num_workers: int = 0
    block_size: int = 8  # consecutive samples of one part kept together by the block shuffle
    shuffle: bool = True
    split: tuple[str, ...] = ("train",)  # empty: every split
    variants: tuple[int, ...] = ()  # empty: every variant
    scenes: tuple[str, ...] = ()  # empty: every scene
    crop_width: int = 0  # 0: full width; else keep this many columns centred on crop_center_deg
    crop_center_deg: float = 0.0  # azimuth of the crop centre in the sensor frame (nuScenes: 90 = ahead)
    crop_jitter_deg: float = 0.0  # training only: the crop centre moves by U(-j, j) deg per sample
    # N > 0: variant-0 samples are also served as variants 1..N, re-projected in the loader
    # with the build's augmentation draws (rvdata.augment_online; for caches built without them)
    augment_online: int = 0
    storage: dict[str, Any] = field(default_factory=dict)  # fsspec options to reach the cache

    def __post_init__(self) -> None:
        for name in ("split", "variants", "scenes"):
            v = getattr(self, name)
            object.__setattr__(self, name, (v,) if isinstance(v, str | int) else tuple(v))
        _positive("data", batch_size=self.batch_size, block_size=self.block_size)
        if self.num_workers < 0 or self.crop_width < 0:
            raise ConfigError("data.num_workers and data.crop_width must be >= 0")
        if isinstance(self.augment_online, bool) or not isinstance(self.augment_online, int) \
                or self.augment_online < 0:
            raise ConfigError(f"data.augment_online: expected an integer >= 0, got {self.augment_online!r}")
        if not 0 <= self.crop_jitter_deg <= 180:
            raise ConfigError(f"data.crop_jitter_deg: expected in [0, 180], got {self.crop_jitter_deg!r}")
        if not isinstance(self.storage, dict):
            raise ConfigError(f"data.storage: expected a table of fsspec options, got {self.storage!r}")


@dataclass(frozen=True)
class OptimConfig:
    """Adam with the paper's exponential schedule, rescaled to ``steps``.

    The paper decays from lr_start to lr_end over 150k steps, a step every 250; a run of
    ``steps`` decays every ``max(1, round(250 * steps / 150000))`` steps over the same range.
    """

    steps: int = 1000
    lr_start: float = 2e-3
    lr_end: float = 2e-5
    paper_steps: int = 150_000
    paper_decay_every: int = 250
    weight_decay: float = 0.0
    grad_clip: float = 10.0  # max global grad norm; 0 disables
    # Polyak averaging: evaluation and export use an exponential moving average of the
    # weights with this decay (0: the last weights). Warm-up: the decay used at step n is
    # min(ema_decay, (1 + n) / (10 + n)), so early averages do not remember the initial weights.
    ema_decay: float = 0.0
    seed: int = 0
    log_every: int = 1
    checkpoint_every: int = 100
    # Held-out evaluation during training (rvmodel.learning_curve): every eval_every steps
    # (0: never) on eval_split (empty: the samples training never sees), at most
    # eval_max_samples of them (0: all).
    eval_every: int = 0
    eval_split: tuple[str, ...] = ()
    eval_max_samples: int = 64

    def __post_init__(self) -> None:
        if isinstance(self.eval_split, str):
            object.__setattr__(self, "eval_split", (self.eval_split,))
        object.__setattr__(self, "eval_split", tuple(self.eval_split))
        if not (isinstance(self.eval_every, int) and isinstance(self.eval_max_samples, int)
                and self.eval_every >= 0 and self.eval_max_samples >= 0):
            raise ConfigError(f"train.eval_every and train.eval_max_samples: expected integers >= 0, "
                              f"got {self.eval_every!r}, {self.eval_max_samples!r}")
        _positive("train", steps=self.steps, lr_start=self.lr_start, lr_end=self.lr_end,
                  paper_steps=self.paper_steps, paper_decay_every=self.paper_decay_every,
                  log_every=self.log_every, checkpoint_every=self.checkpoint_every)
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ConfigError("train.weight_decay and train.grad_clip must be >= 0")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ConfigError(f"train.ema_decay: expected in [0, 1), got {self.ema_decay!r}")

    @property
    def decay_every(self) -> int:
        return max(1, round(self.paper_decay_every * self.steps / self.paper_steps))

    def lr_at(self, step: int) -> float:
        """Learning rate for (0-based) ``step``: piecewise constant, exponential in steps."""
        frac = min(1.0, (step // self.decay_every) * self.decay_every / self.steps)
        return self.lr_start * (self.lr_end / self.lr_start) ** frac


_SECTIONS: dict[str, type] = {
    "model": ModelConfig, "loss": LossConfig, "data": DataConfig, "train": OptimConfig,
}
# Tables a training run ignores: ``[decode]`` is the evaluation's decoding (``rvmodel eval
# --config``; ``decode_config`` below), so one file can state a model end to end (paper.toml).
_OTHER_TABLES = ("decode",)


@dataclass(frozen=True)
class TrainConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: OptimConfig = field(default_factory=OptimConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of str / int / float / bool / list only (safe for weights_only loads)."""
        def plain(v: Any) -> Any:
            return [plain(x) for x in v] if isinstance(v, tuple | list) else v

        return {name: {k: plain(v) for k, v in asdict(getattr(self, name)).items()}
                for name in _SECTIONS}

    @staticmethod
    def from_dict(d: dict[str, Any], *, source: str = "config") -> TrainConfig:
        unknown = set(d) - set(_SECTIONS) - set(_OTHER_TABLES)
        if unknown:
            raise ConfigError(f"{source}: unknown tables {sorted(unknown)}; known: {sorted(_SECTIONS)}")
        parts: dict[str, Any] = {}
        for name, cls in _SECTIONS.items():
            table = d.get(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: [{name}] must be a table")
            known = {f.name for f in fields(cls)}
            bad = set(table) - known
            if bad:
                raise ConfigError(f"{source}: [{name}] unknown keys {sorted(bad)}; known: {sorted(known)}")
            try:
                parts[name] = cls(**table)
            except (TypeError, ValueError) as e:
                raise ConfigError(f"{source}: [{name}] {e}") from None
            except ConfigError as e:
                raise ConfigError(f"{source}: {e}") from None
        return TrainConfig(**parts)

    @staticmethod
    def from_toml(path: str | Path) -> TrainConfig:
        return TrainConfig.from_dict(load_toml(path), source=str(path))

    def with_overrides(self, *, fusion: str | None = None, steps: int | None = None,
                       eval_every: int | None = None, eval_split: tuple[str, ...] | None = None) -> TrainConfig:
        """The command-line overrides (``--fusion``, ``--steps``, ``--eval-every``, ``--eval-split``)."""
        cfg = self
        if eval_every is not None:
            cfg = replace(cfg, train=replace(cfg.train, eval_every=eval_every))
        if eval_split is not None:
            cfg = replace(cfg, train=replace(cfg.train, eval_split=tuple(eval_split)))
        if fusion is not None:
            cfg = replace(cfg, model=replace(cfg.model, fusion=fusion))  # type: ignore[arg-type]
        if steps is not None:
            cfg = replace(cfg, train=replace(cfg.train, steps=steps))
        return cfg


def decode_config(path: str | Path | None = None,
                  overrides: dict[str, Any] | None = None) -> DecodeConfig:
    """rvmodel.decode.DecodeConfig from a config file's ``[decode]`` table (no file or no
    table: the defaults) with ``overrides`` (key -> value) on top; a ConfigError names the
    file and the bad key."""
    from rvmodel.decode import DecodeConfig

    source = str(path) if path is not None else "decode options"
    raw = load_toml(path).get("decode", {}) if path is not None else {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: [decode] must be a table")
    table = {**raw, **(overrides or {})}
    known = {f.name for f in fields(DecodeConfig)}
    bad = set(table) - known
    if bad:
        raise ConfigError(f"{source}: [decode] unknown keys {sorted(bad)}; known: {sorted(known)}")
    try:
        return DecodeConfig(**table)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: [decode] {e}") from None
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
