"""Detection and forecasting metrics: rotated BEV IoU, AP, L2 at horizons, speed bins.

Which ground truth counts (``EvalConfig``): an object of the sample that is valid at
t = 0, whose t = 0 center lies in the ROI square (|x|, |y| <= ``roi_half_size_m`` in
``current``) and that has at least ``min_points`` points of the current sweep in its
t = 0 box (``box_num_points``). Objects that do not count are *ignored*: a detection
matched to one is neither a true nor a false positive (as COCO's crowd boxes).

Detections whose t = 0 centre lies outside the ROI square are dropped before matching
(the cache holds no ground truth there).

Matching (``match_detections``): detections of one sample, by descending score (ties
keep input order), each take the counted ground truth of the same class with the
highest BEV IoU >= the threshold that no earlier detection took; failing that, a
detection overlapping an ignored ground truth by >= the threshold is dropped; the rest
are false positives. Each ground truth is matched at most once.

AP (``average_precision``): detections of all samples sorted by score; precision and
recall after each; the precision envelope p(r) = max_{r' >= r} p(r'); AP = sum over the
recall steps of (r_k - r_{k-1}) p(r_k) ("all-point interpolation", VOC 2010+).

L2 at horizon h: over the true positives matched at IoU >= ``l2_iou`` at t = 0, the
Euclidean distance between predicted and ground-truth BEV centers at step h / 0.5 s,
wherever the ground truth is valid at that step; the mean is reported in metres.

Zero-motion baseline, beside every L2 (``l2_zero_motion_m``): the same true positives, at
the same steps, with their predicted t = 0 centre held still (the detection's own t = 0
error included, so the ratio measures only the forecast); ``l2_vs_zero_motion`` = model
L2 / zero-motion L2 (< 1: the forecast beats holding still; 1 at t = 0 by construction).
``gt_motion_m``: the mean ground-truth displacement from t = 0 over the same true positives
and steps, i.e. the zero-motion L2 of a perfect detector. An object moving at 10 m/s has a
zero-motion L2 of 30 m at 3 s under a perfect detector.

Actor speed of a ground truth: |c_j - c_0| / (0.5 s * j) with j the last valid future
step (the net displacement over the valid future divided by its duration); undefined
(NaN, left out of actor-speed bins) when no future step is valid. Ego speed is the
manifest's ``ego_speed_mps`` of the sample. Bins are half-open [lo, hi).

Notation: N, M: boxes, D: detections, G: ground truths, T + 1 = 7 time steps
(t = 0, 0.5, ..., 3.0 s), BEV box = (x, y, length, width, yaw).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rvdata.errors import ConfigError
from rvdata.geometry.boxes import boxes_bev_polygons

STEP_S = 0.5
_PAIR_CHUNK = 1 << 15


# ---------------------------------------------------------------------------- BEV IoU


def _as_bev(boxes: ArrayLike, name: str) -> NDArray[np.float64]:
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 5:
        raise ValueError(f"{name} must be (N, 5) (x, y, length, width, yaw), got {b.shape}")
    return b


def _clip(
    poly: NDArray[np.float64], count: NDArray[np.int64], e0: NDArray[np.float64], e1: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """One Sutherland-Hodgman step in batch: keep the left side of the directed edge e0 -> e1.

    poly (P, S, 2) with count (P,) valid vertices each; e0, e1 (P, 2). Returns (P, S', 2), (P,).
    """
    P, S, _ = poly.shape
    idx = np.arange(S)[None, :]
    valid = idx < count[:, None]  # (P, S)
    nxt = np.where(idx + 1 < count[:, None], idx + 1, 0)  # (P, S) cyclic within count
    cur = poly
    nx = np.take_along_axis(poly, nxt[..., None], axis=1)  # (P, S, 2)
    e = (e1 - e0)[:, None, :]  # (P, 1, 2)
    d_cur = e[..., 0] * (cur[..., 1] - e0[:, None, 1]) - e[..., 1] * (cur[..., 0] - e0[:, None, 0])
    d_nx = e[..., 0] * (nx[..., 1] - e0[:, None, 1]) - e[..., 1] * (nx[..., 0] - e0[:, None, 0])
    in_cur, in_nx = d_cur >= 0, d_nx >= 0
    crossing = valid & (in_cur != in_nx)
    denom = np.where(crossing, d_cur - d_nx, 1.0)
    t = np.where(crossing, d_cur / denom, 0.0)
    inter = cur + t[..., None] * (nx - cur)  # (P, S, 2)
    # Per input edge cur -> nx: the intersection (if it crosses), then nx (if inside).
    cand = np.stack([inter, nx], axis=2).reshape(P, 2 * S, 2)
    keep = np.stack([crossing, valid & in_nx], axis=2).reshape(P, 2 * S)
    new_count = keep.sum(axis=1)
    order = np.argsort(~keep, axis=1, kind="stable")
    width = max(int(new_count.max(initial=0)), 1)
    out = np.take_along_axis(cand, order[:, :width, None], axis=1)
    return out, new_count


def _polygon_area(poly: NDArray[np.float64], count: NDArray[np.int64]) -> NDArray[np.float64]:
    """Shoelace area of (P, S, 2) polygons with count (P,) vertices; 0 below 3 vertices."""
    S = poly.shape[1]
    idx = np.arange(S)[None, :]
    filled = np.where((idx < count[:, None])[..., None], poly, poly[:, :1, :])  # pad with vertex 0
    nxt = np.roll(filled, -1, axis=1)
    area = 0.5 * np.sum(filled[..., 0] * nxt[..., 1] - nxt[..., 0] * filled[..., 1], axis=1)
    return np.where(count >= 3, np.maximum(area, 0.0), 0.0)


def intersection_area(poly_a: NDArray[np.float64], poly_b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pairwise-aligned (P, 4, 2) counter-clockwise quads -> (P,) exact intersection areas."""
    P = len(poly_a)
    poly = poly_a
    count = np.full(P, 4, dtype=np.int64)
    for k in range(4):
        poly, count = _clip(poly, count, poly_b[:, k], poly_b[:, (k + 1) % 4])
    return _polygon_area(poly, count)


def bev_iou(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Rotated BEV IoU of (N, 5) and (M, 5) boxes (x, y, length, width, yaw) -> (N, M).

    Exact convex intersection (Sutherland-Hodgman on 4-gons, in batch). Only pairs whose
    circumscribed circles overlap are clipped; the rest are 0. Degenerate boxes
    (zero area) have IoU 0.
    """
    a = _as_bev(a, "a")
    b = _as_bev(b, "b")
    out = np.zeros((len(a), len(b)), dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return out
    a = a.copy()
    b = b.copy()
    a[:, 2:4] = np.abs(a[:, 2:4])
    b[:, 2:4] = np.abs(b[:, 2:4])
    ra = 0.5 * np.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * np.hypot(b[:, 2], b[:, 3])
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])  # (N, M)
    ia, ib = np.nonzero(dist < ra[:, None] + rb[None, :])
    if ia.size == 0:
        return out
    pa, pb = boxes_bev_polygons(a), boxes_bev_polygons(b)  # (N, 4, 2), CCW
    area_a, area_b = a[:, 2] * a[:, 3], b[:, 2] * b[:, 3]
    for s in range(0, ia.size, _PAIR_CHUNK):
        i, j = ia[s : s + _PAIR_CHUNK], ib[s : s + _PAIR_CHUNK]
        inter = intersection_area(pa[i], pb[j])
        union = area_a[i] + area_b[j] - inter
        out[i, j] = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.clip(out, 0.0, 1.0)


# ----------------------------------------------------------------------- matching, AP


def match_detections(
    det_boxes: ArrayLike,
    det_scores: ArrayLike,
    gt_boxes: ArrayLike,
    gt_counted: ArrayLike,
    iou_threshold: float,
) -> tuple[NDArray[np.int8], NDArray[np.int64]]:
    """Greedy matching of one sample's detections to its ground truth (see module doc).

    det_boxes (D, 5), det_scores (D,), gt_boxes (G, 5), gt_counted (G,) bool.
    Returns status (D,) int8: 1 true positive, 0 false positive, -1 ignored; and
    matched (D,) int64: the ground-truth index of each true positive, else -1.
    """
    det_scores = np.asarray(det_scores, dtype=np.float64)
    counted = np.asarray(gt_counted, dtype=bool)
    D = len(det_scores)
    status = np.zeros(D, dtype=np.int8)
    matched = np.full(D, -1, dtype=np.int64)
    if D == 0 or len(counted) == 0:
        return status, matched
    iou = bev_iou(det_boxes, gt_boxes)  # (D, G)
    taken = np.zeros(len(counted), dtype=bool)
    for d in np.argsort(-det_scores, kind="stable"):
        cand = np.where(counted & ~taken & (iou[d] >= iou_threshold), iou[d], -1.0)
        g = int(np.argmax(cand))
        if cand[g] >= 0:
            status[d], matched[d] = 1, g
            taken[g] = True
        elif np.any(~counted & (iou[d] >= iou_threshold)):
            status[d] = -1
    return status, matched


def average_precision(scores: ArrayLike, is_tp: ArrayLike, num_gt: int) -> float:
    """All-point interpolated AP of scored detections (see module doc); NaN when num_gt = 0."""
    if num_gt <= 0:
        return math.nan
    scores = np.asarray(scores, dtype=np.float64)
    tp = np.asarray(is_tp, dtype=bool)[np.argsort(-scores, kind="stable")]
    if tp.size == 0:
        return 0.0
    ctp = np.cumsum(tp)
    precision = ctp / np.arange(1, tp.size + 1)
    recall = ctp / num_gt
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.diff(np.concatenate([[0.0], recall]))
    return float(np.sum(steps * envelope))


# ------------------------------------------------------------------------ ground truth


@dataclass(frozen=True)
class EvalConfig:
    """What is measured and which ground truth counts (module doc)."""

    ap_ious: tuple[float, ...] = (0.7, 0.5)
    l2_iou: float = 0.5
    horizons_s: tuple[float, ...] = (0.0, 1.0, 3.0)
    roi_half_size_m: float = 50.0
    min_points: int = 1
    classes: tuple[int, ...] = (1,)
    ego_speed_bins_mps: tuple[float, ...] = (0.0, 1.0, 5.0, 10.0, 15.0, math.inf)
    actor_speed_bins_mps: tuple[float, ...] = (0.0, 1.0, 3.0, 6.0, 10.0, math.inf)

    def __post_init__(self) -> None:
        for name in ("ap_ious", "horizons_s", "classes", "ego_speed_bins_mps", "actor_speed_bins_mps"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not self.ap_ious or not all(0 < v <= 1 for v in (*self.ap_ious, self.l2_iou)):
            raise ConfigError(f"eval: IoU thresholds must be in (0, 1], got {self.ap_ious}, {self.l2_iou}")
        for h in self.horizons_s:
            j = h / STEP_S
            if not (0 <= j <= 6 and abs(j - round(j)) < 1e-9):
                raise ConfigError(f"eval.horizons_s: {h} is not a multiple of {STEP_S} s in [0, 3]")
        if self.roi_half_size_m <= 0 or self.min_points < 0:
            raise ConfigError("eval: roi_half_size_m must be > 0 and min_points >= 0")
        if not self.classes or not all(1 <= c <= 254 for c in self.classes):
            raise ConfigError(f"eval.classes: expected class ids 1..254, got {self.classes}")
        for name in ("ego_speed_bins_mps", "actor_speed_bins_mps"):
            edges = getattr(self, name)
            if len(edges) < 2 or any(hi <= lo for lo, hi in itertools.pairwise(edges)):
                raise ConfigError(f"eval.{name}: expected >= 2 increasing edges, got {edges}")

    def steps(self) -> list[int]:
        return [round(h / STEP_S) for h in self.horizons_s]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for name in ("ego_speed_bins_mps", "actor_speed_bins_mps"):
            d[name] = [None if math.isinf(v) else v for v in d[name]]
        return d


def counted_ground_truth(
    boxes: NDArray[np.floating], box_valid: NDArray[np.bool_], box_num_points: NDArray[np.integer],
    config: EvalConfig,
) -> NDArray[np.bool_]:
    """(M, T+1, 7), (M, T+1), (M,) -> (M,) the objects that count (module doc)."""
    c = boxes[:, 0, :2]
    in_roi = np.all(np.abs(c) <= config.roi_half_size_m, axis=1)
    return box_valid[:, 0] & in_roi & (box_num_points >= config.min_points)


def actor_speed_mps(boxes: NDArray[np.floating], box_valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """(M, T+1, 7), (M, T+1) -> (M,) net displacement over the valid future / its duration."""
    M, S = box_valid.shape
    steps = np.arange(S)
    last = np.max(np.where(box_valid, steps[None, :], 0), axis=1)  # (M,)
    ok = (last > 0) & box_valid[:, 0]
    end = boxes[np.arange(M), last, :2]
    disp = np.hypot(*(end - boxes[:, 0, :2]).T)
    return np.where(ok, disp / np.maximum(last, 1) / STEP_S, np.nan)


def bin_index(values: ArrayLike, edges: tuple[float, ...]) -> NDArray[np.int64]:
    """Half-open bins [lo, hi): index 0..len(edges)-2, or -1 outside / NaN."""
    v = np.asarray(values, dtype=np.float64)
    i = np.searchsorted(np.asarray(edges), v, side="right") - 1
    return np.where(np.isfinite(v) & (i >= 0) & (i < len(edges) - 1), i, -1)


# ------------------------------------------------------------------------ accumulator


@dataclass
class _ClassRecords:
    scores: dict[float, list[NDArray[np.float64]]] = field(default_factory=dict)
    status: dict[float, list[NDArray[np.int8]]] = field(default_factory=dict)
    det_ego: list[NDArray[np.float64]] = field(default_factory=list)
    gt_ego: list[NDArray[np.float64]] = field(default_factory=list)  # one entry per counted GT
    l2_err: list[NDArray[np.float64]] = field(default_factory=list)  # (TP, T+1), NaN invalid
    l2_zero: list[NDArray[np.float64]] = field(default_factory=list)  # (TP, T+1) zero-motion error
    l2_motion: list[NDArray[np.float64]] = field(default_factory=list)  # (TP, T+1) GT displacement
    l2_actor: list[NDArray[np.float64]] = field(default_factory=list)
    l2_ego: list[NDArray[np.float64]] = field(default_factory=list)


class MetricAccumulator:
    """Accumulates one run's detections sample by sample; ``compute()`` -> metrics dict."""

    def __init__(self, config: EvalConfig | None = None) -> None:
        self.config = config or EvalConfig()
        self.num_samples = 0
        self._rec = {c: _ClassRecords() for c in self.config.classes}

    def add(
        self,
        *,
        det_boxes: NDArray[np.floating],  # (D, T+1, 5)
        det_scores: NDArray[np.floating],  # (D,)
        det_labels: NDArray[np.integer],  # (D,)
        boxes: NDArray[np.floating],  # (M, T+1, 7) ground truth
        box_valid: NDArray[np.bool_],  # (M, T+1)
        box_class: NDArray[np.integer],  # (M,)
        box_num_points: NDArray[np.integer],  # (M,)
        ego_speed_mps: float,
    ) -> None:
        cfg = self.config
        self.num_samples += 1
        det_boxes = np.asarray(det_boxes, dtype=np.float64).reshape(len(det_scores), np.shape(boxes)[1], 5)
        in_roi = np.all(np.abs(det_boxes[:, 0, :2]) <= cfg.roi_half_size_m, axis=1)  # (D,)
        det_boxes, det_scores = det_boxes[in_roi], np.asarray(det_scores)[in_roi]
        det_labels = np.asarray(det_labels)[in_roi]
        gt_bev = np.asarray(boxes, dtype=np.float64)[:, :, [0, 1, 3, 4, 6]]  # (M, T+1, 5)
        counted_all = counted_ground_truth(boxes, box_valid, box_num_points, cfg)
        speed_all = actor_speed_mps(np.asarray(boxes, dtype=np.float64), box_valid)
        for c, rec in self._rec.items():
            dm, gm = np.asarray(det_labels) == c, np.asarray(box_class) == c
            d_boxes, d_scores = det_boxes[dm], np.asarray(det_scores, dtype=np.float64)[dm]
            g_bev, g_valid, counted = gt_bev[gm], box_valid[gm], counted_all[gm]
            rec.gt_ego.append(np.full(int(counted.sum()), ego_speed_mps))
            rec.det_ego.append(np.full(len(d_scores), ego_speed_mps))
            for thr in cfg.ap_ious:
                status, _ = match_detections(d_boxes[:, 0], d_scores, g_bev[:, 0], counted, thr)
                rec.scores.setdefault(thr, []).append(d_scores)
                rec.status.setdefault(thr, []).append(status)
            status, matched = match_detections(d_boxes[:, 0], d_scores, g_bev[:, 0], counted, cfg.l2_iou)
            tp = np.flatnonzero(status == 1)
            g = matched[tp]
            err = np.hypot(*np.moveaxis(d_boxes[tp, :, :2] - g_bev[g, :, :2], -1, 0))  # (TP, T+1)
            rec.l2_err.append(np.where(g_valid[g], err, np.nan))
            zero = np.hypot(*np.moveaxis(d_boxes[tp, :1, :2] - g_bev[g, :, :2], -1, 0))  # t = 0 held still
            motion = np.hypot(*np.moveaxis(g_bev[g, :1, :2] - g_bev[g, :, :2], -1, 0))
            rec.l2_zero.append(np.where(g_valid[g], zero, np.nan))
            rec.l2_motion.append(np.where(g_valid[g], motion, np.nan))
            rec.l2_actor.append(speed_all[gm][g])
            rec.l2_ego.append(np.full(len(tp), ego_speed_mps))

    def _l2(self, err: NDArray[np.float64]) -> tuple[dict[str, float | None], dict[str, int]]:
        l2, n = {}, {}
        for h, j in zip(self.config.horizons_s, self.config.steps(), strict=True):
            col = err[:, j] if len(err) else np.zeros(0)
            ok = np.isfinite(col)
            n[f"{h:g}"] = int(ok.sum())
            l2[f"{h:g}"] = float(col[ok].mean()) if ok.any() else None
        return l2, n

    def _l2_entry(self, err: NDArray[np.float64], zero: NDArray[np.float64],
                  motion: NDArray[np.float64]) -> dict[str, Any]:
        """L2 per horizon of one set of true positives, with the zero-motion baseline beside it."""
        l2, n = self._l2(err)
        zm, _ = self._l2(zero)
        return {"l2_m": l2, "l2_count": n, "l2_zero_motion_m": zm, "l2_vs_zero_motion": _ratios(l2, zm),
                "gt_motion_m": self._l2(motion)[0]}

    def compute(self) -> dict[str, Any]:
        cfg = self.config
        classes: dict[str, Any] = {}
        for c, rec in self._rec.items():
            cat = lambda xs, w=None: np.concatenate(xs) if xs else np.zeros((0,) if w is None else (0, w))  # noqa: E731
            det_ego, gt_ego = cat(rec.det_ego), cat(rec.gt_ego)
            err, zero, motion = cat(rec.l2_err, 7), cat(rec.l2_zero, 7), cat(rec.l2_motion, 7)
            actor, ego = cat(rec.l2_actor), cat(rec.l2_ego)
            res: dict[str, Any] = {"num_gt": len(gt_ego), "num_det": len(det_ego), "ap": {}}
            scores = {t: cat(rec.scores[t]) for t in cfg.ap_ious}
            tps = {t: cat(rec.status[t]) for t in cfg.ap_ious}
            for t in cfg.ap_ious:
                keep = tps[t] >= 0
                res["ap"][f"{t:g}"] = _none_if_nan(average_precision(scores[t][keep], tps[t][keep] == 1, len(gt_ego)))
            res.update(self._l2_entry(err, zero, motion))
            res["ego_speed_bins"] = []
            edges = cfg.ego_speed_bins_mps
            db, gb, lb = bin_index(det_ego, edges), bin_index(gt_ego, edges), bin_index(ego, edges)
            for k in range(len(edges) - 1):
                entry = _bin_entry(edges, k)
                entry["num_gt"] = int((gb == k).sum())
                entry["ap"] = {}
                for t in cfg.ap_ious:
                    keep = (tps[t] >= 0) & (db == k)
                    entry["ap"][f"{t:g}"] = _none_if_nan(
                        average_precision(scores[t][keep], tps[t][keep] == 1, entry["num_gt"]))
                entry.update(self._l2_entry(err[lb == k], zero[lb == k], motion[lb == k]))
                res["ego_speed_bins"].append(entry)
            res["actor_speed_bins"] = []
            edges = cfg.actor_speed_bins_mps
            ab = bin_index(actor, edges)
            for k in range(len(edges) - 1):
                entry = _bin_entry(edges, k)
                entry.update(self._l2_entry(err[ab == k], zero[ab == k], motion[ab == k]))
                res["actor_speed_bins"].append(entry)
            classes[str(c)] = res
        return {"num_samples": self.num_samples, "config": cfg.to_dict(), "classes": classes,
                "mean": _mean_over_classes(classes)}


def _none_if_nan(v: float) -> float | None:
    return None if math.isnan(v) else v


def _ratios(num: dict[str, float | None], den: dict[str, float | None]) -> dict[str, float | None]:
    """num / den per key; None where either is missing or den is 0."""
    out: dict[str, float | None] = {}
    for k, a in num.items():
        b = den.get(k)
        out[k] = None if a is None or b is None or b == 0 else a / b
    return out


def _bin_entry(edges: tuple[float, ...], k: int) -> dict[str, Any]:
    hi = edges[k + 1]
    return {"lo": edges[k], "hi": None if math.isinf(hi) else hi}


def _mean_over_classes(classes: dict[str, Any]) -> dict[str, Any]:
    def mean(vals: list[float | None]) -> float | None:
        v = [x for x in vals if x is not None]
        return float(np.mean(v)) if v else None

    first = next(iter(classes.values()))
    out: dict[str, Any] = {"ap": {t: mean([c["ap"][t] for c in classes.values()]) for t in first["ap"]}}
    for key in ("l2_m", "l2_zero_motion_m", "gt_motion_m"):
        out[key] = {h: mean([c[key][h] for c in classes.values()]) for h in first[key]}
    out["l2_vs_zero_motion"] = _ratios(out["l2_m"], out["l2_zero_motion_m"])
    return out


# ------------------------------------------------------------------ run-vs-run change


def relative_improvement(
    run: dict[str, Any], baseline: dict[str, Any], *, by: str = "actor_speed_bins",
    metric: str = "l2_m", key: str = "3", class_id: int = 1,
) -> list[dict[str, Any]]:
    """Per bin of ``by`` (``ego_speed_bins`` | ``actor_speed_bins``): improvement % of ``run``
    over ``baseline`` on ``metric`` at ``key`` (a horizon for ``l2_m``, an IoU for ``ap``).

    For L2 (lower is better): 100 (base - run) / base; for AP: 100 (run - base) / base.
    None where either value is missing or the baseline is 0.
    """
    if by not in ("ego_speed_bins", "actor_speed_bins") or metric not in ("l2_m", "ap"):
        raise ConfigError(f"relative_improvement: bad by={by!r} or metric={metric!r}")
    rb = run["classes"][str(class_id)][by]
    bb = baseline["classes"][str(class_id)][by]
    if [(b["lo"], b["hi"]) for b in rb] != [(b["lo"], b["hi"]) for b in bb]:
        raise ConfigError("relative_improvement: the runs were evaluated with different bins")
    out = []
    for r, b in zip(rb, bb, strict=True):
        rv, bv = r.get(metric, {}).get(key), b.get(metric, {}).get(key)
        pct = None
        if rv is not None and bv is not None and bv != 0:
            pct = 100.0 * ((bv - rv) if metric == "l2_m" else (rv - bv)) / bv
        out.append({"lo": r["lo"], "hi": r["hi"], "run": rv, "baseline": bv, "improvement_pct": pct})
    return out
