"""Evaluation pictures (matplotlib, Agg canvas, PNG).

* ``plot_bev``: the paper's Fig. 5 -- a bird's-eye view of one sample with the current
  sweep's points (grey), ground truth in green (t = 0 box and future centres), predictions
  in red (t = 0 box and trajectory) and the 1-sigma position uncertainty in blue at every
  future step (an ellipse with semi-axes sqrt(2) b_AT, sqrt(2) b_CT, the standard
  deviations of the Laplace scales, along the along-track direction).
* ``plot_speed_bins``: the paper's Fig. 4 -- per actor-speed and ego-speed bin, the
  relative improvement (%) of every run over a baseline run (e.g. Early Fusion) on one
  metric (L2 at 3 s by default), as grouped bars.
* ``plot_learning_curve``: a run's metrics.csv against steps -- the training losses, the
  held-out AP, and the held-out L2 at 1 s and 3 s with the zero-motion L2 of the same true
  positives dashed beside it (rvmodel.learning_curve).

Notation: M: ground-truth objects, D: detections, S = T + 1 = 7 steps.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection
from matplotlib.figure import Figure
from numpy.typing import NDArray

from rvdata.geometry.boxes import boxes_bev_polygons
from rvmodel.decode import Detections
from rvmodel.metrics import relative_improvement

log = logging.getLogger(__name__)

GT_COLOUR = "#00b000"
PRED_COLOUR = "#e00000"
SIGMA_COLOUR = "#1f4fff"
POINT_COLOUR = "#a0a0a0"


def _save(fig: Figure, out_path: str | Path) -> Path:
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    fig.savefig(tmp, format="png")
    tmp.replace(out)
    return out


def plot_bev(
    out_path: str | Path,
    *,
    gt_boxes: NDArray[np.floating],  # (M, S, 7) in current
    gt_valid: NDArray[np.bool_],  # (M, S)
    detections: Detections | None = None,
    points_xy: NDArray[np.floating] | None = None,  # (P, 2) current sweep, in current
    extent_m: float | None = None,
    title: str = "",
    dpi: int = 100,
) -> Path:
    """Draw one sample's BEV (module doc). ``extent_m``: half-size of the view (default: fit)."""
    fig = Figure(figsize=(8, 8), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_facecolor("white")
    if points_xy is not None and len(points_xy):
        ax.scatter(points_xy[:, 0], points_xy[:, 1], s=1.0, c=POINT_COLOUR, linewidths=0, zorder=1)
    gt = np.asarray(gt_boxes, dtype=np.float64)
    valid = np.asarray(gt_valid, dtype=bool)
    xy_all = [np.zeros((1, 2))]
    if len(gt):
        show = np.flatnonzero(valid[:, 0])
        ax.add_collection(PolyCollection(list(boxes_bev_polygons(gt[show, 0])), facecolors="none",
                                         edgecolors=GT_COLOUR, linewidths=1.6, zorder=3))
        tracks = [gt[m, valid[m], :2] for m in show]
        ax.add_collection(LineCollection(tracks, colors=GT_COLOUR, linewidths=1.2, zorder=3))
        if tracks:
            dots = np.concatenate(tracks)
            ax.scatter(dots[:, 0], dots[:, 1], s=10, c=GT_COLOUR, linewidths=0, zorder=3)
            xy_all.extend(tracks)
    if detections is not None and len(detections):
        det = detections
        ax.add_collection(PolyCollection(list(boxes_bev_polygons(det.boxes[:, 0])), facecolors="none",
                                         edgecolors=PRED_COLOUR, linewidths=1.4, zorder=4))
        ax.add_collection(LineCollection(list(det.boxes[:, :, :2]), colors=PRED_COLOUR, linewidths=1.2, zorder=4))
        std = math.sqrt(2.0) * det.scale_m[:, 1:]  # (D, S-1, 2) future steps
        centres = det.boxes[:, 1:, :2].reshape(-1, 2)
        ax.add_collection(EllipseCollection(
            widths=2 * std[..., 0].ravel(), heights=2 * std[..., 1].ravel(),
            angles=np.degrees(det.along_rad[:, 1:]).ravel(), units="xy", offsets=centres,
            offset_transform=ax.transData, facecolors=SIGMA_COLOUR, edgecolors=SIGMA_COLOUR,
            alpha=0.3, linewidths=0.8, zorder=2))
        xy_all.append(det.boxes[:, :, :2].reshape(-1, 2))
    if extent_m is None:
        xy = np.concatenate(xy_all)
        lo, hi = xy.min(axis=0) - 6.0, xy.max(axis=0) + 6.0
        half = max(float(np.max(hi - lo)) / 2, 10.0)
        mid = (lo + hi) / 2
    else:
        half, mid = float(extent_m), np.zeros(2)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, current)")
    ax.set_ylabel("y (m, current)")
    n_det = 0 if detections is None else len(detections)
    ax.set_title(title or f"{int(valid[:, 0].sum()) if len(valid) else 0} ground truth (green), "
                 f"{n_det} predictions (red), 1-sigma (blue)", fontsize=9)
    fig.tight_layout()
    out = _save(fig, out_path)
    log.info("wrote %s", out)
    return out


def _bin_label(b: dict[str, Any]) -> str:
    return f"{b['lo']:g}+" if b["hi"] is None else f"{b['lo']:g}-{b['hi']:g}"


def plot_speed_bins(
    out_path: str | Path,
    runs: dict[str, dict[str, Any]],
    *,
    baseline: str,
    metric: str = "l2_m",
    key: str = "3",
    class_id: int = 1,
    dpi: int = 100,
) -> Path:
    """Fig. 4 style: improvement % of each run over ``baseline`` per actor- and ego-speed bin.

    ``runs``: name -> metrics dict (rvmodel.metrics.MetricAccumulator.compute / metrics.json).
    """
    if baseline not in runs:
        raise KeyError(f"baseline run {baseline!r} not among {sorted(runs)}")
    others = [n for n in runs if n != baseline]
    fig = Figure(figsize=(11, 4.2), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    what = f"L2 at {key} s" if metric == "l2_m" else f"AP@{key}"
    for ax, by, name in zip(axes, ("actor_speed_bins", "ego_speed_bins"), ("actor speed", "ego speed"),
                            strict=True):
        width = 0.8 / max(len(others), 1)
        labels: list[str] = []
        for j, run in enumerate(others):
            rows = relative_improvement(runs[run], runs[baseline], by=by, metric=metric, key=key,
                                        class_id=class_id)
            labels = [_bin_label(r) for r in rows]
            vals = np.array([np.nan if r["improvement_pct"] is None else r["improvement_pct"] for r in rows])
            x = np.arange(len(rows)) + (j - (len(others) - 1) / 2) * width
            ax.bar(x, np.nan_to_num(vals), width=width, label=run, color=f"C{j}")
            for xi, v in zip(x, vals, strict=True):
                if np.isnan(v):
                    ax.text(xi, 0, "n/a", ha="center", va="bottom", fontsize=7)
        ax.axhline(0.0, color="black", linewidth=0.8)
        ax.set_xticks(np.arange(len(labels)))
        ax.set_xticklabels(labels)
        ax.set_xlabel(f"{name} (m/s)")
        ax.set_ylabel(f"improvement over {baseline} (%)")
        ax.set_title(f"{what}: {name}", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        if others:
            ax.legend(fontsize=8)
    fig.tight_layout()
    out = _save(fig, out_path)
    log.info("wrote %s", out)
    return out


def _column(rows: list[dict[str, str]], key: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(steps, values) of the rows where ``key`` holds a number."""
    pairs = [(float(r["step"]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
    a = np.array(pairs, dtype=np.float64).reshape(-1, 2)
    return a[:, 0], a[:, 1]


def plot_learning_curve(out_path: str | Path, rows: list[dict[str, str]], *, dpi: int = 100) -> Path:
    """Three panels against steps: training loss (log scale), held-out AP, held-out L2 (module doc).

    ``rows``: metrics.csv rows as csv.DictReader gives them (held-out columns empty between
    evaluations)."""
    fig = Figure(figsize=(15, 4.2), dpi=dpi)
    FigureCanvasAgg(fig)
    ax_loss, ax_ap, ax_l2 = fig.subplots(1, 3)
    for key, colour in (("loss", "black"), ("cls_loss", "C0"), ("reg_loss", "C1")):
        x, y = _column(rows, key)
        pos = y > 0  # a batch without objects has no regression term: not a loss of 0 on a log axis
        if pos.any():
            ax_loss.plot(x[pos], y[pos], color=colour, linewidth=0.8, label=key)
    ax_loss.set_yscale("log")
    ax_loss.set_title("training loss", fontsize=10)
    for key, colour in (("heldout_ap_0.5", "C2"), ("heldout_ap_0.7", "C3")):
        x, y = _column(rows, key)
        ax_ap.plot(x, y, "o-", color=colour, markersize=3, label=f"AP@{key[-3:]}")
    ax_ap.set_ylim(0.0, 1.0)
    ax_ap.set_title("held-out AP", fontsize=10)
    for h, colour in (("1s", "C0"), ("3s", "C1")):
        x, y = _column(rows, f"heldout_l2_{h}_m")
        ax_l2.plot(x, y, "o-", color=colour, markersize=3, label=f"L2 {h}")
        x, y = _column(rows, f"heldout_zero_motion_l2_{h}_m")
        ax_l2.plot(x, y, "--", color=colour, linewidth=1.0, label=f"zero motion {h}")
    ax_l2.set_ylim(bottom=0.0)
    ax_l2.set_ylabel("m")
    ax_l2.set_title("held-out L2 of true positives (dashed: held still)", fontsize=10)
    for ax in (ax_loss, ax_ap, ax_l2):
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out = _save(fig, out_path)
    log.info("wrote %s", out)
    return out
