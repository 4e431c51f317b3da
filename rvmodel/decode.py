"""Per-cell predictions -> detections with trajectories and uncertainties (LaserNet, Sec. 3.4-3.5,
extended over time as in RV-FuseNet, Sec. III-E).

For each class c (1..C), independently:

1. Threshold: keep the cells with p(c) >= ``score_threshold``.
2. Approximate mean shift on their predicted t = 0 centers (LaserNet): bin the centers on a
   grid of cell size Delta = ``bandwidth_m``; each bin b holds the mean m0_b of its centers
   and their count n_b. Each bin's estimate m_b (starting at m0_b) is moved to
   sum_j K_bj n_j m0_j / sum_j K_bj n_j over the bins j in the 3 x 3 grid cells around the
   cell of m_b, K_bj = exp(-|m_b - m0_j|^2 / Delta^2), for ``mean_shift_iterations`` steps
   (or until it moves less than 1e-4 Delta). Bins whose modes end within Delta / 2 of each
   other (transitively) are merged; every cell goes to the mode of its bin.
3. Aggregate each cluster's per-cell trajectories, weighted by the inverse variance
   (LaserNet: b = sum_i w_i b_i / sum_i w_i, sigma^2 = (sum_i 1 / sigma_i^2)^-1, w_i = 1 / sigma_i^2),
   step by step: the centre is the information-weighted mean of the cells' centres, each
   with covariance R(a_i) diag(s_AT^2, s_CT^2) R(a_i)^T (a_i its along-track direction),
   and the fused covariance is the inverse of the summed information (``scale_aggregation =
   "fused"``; ``"mean"`` uses the inverse of the *mean* information instead, which does not
   shrink with the number of cells). Length and width are means weighted by
   1 / (s_AT s_CT); yaw (defined up to pi) the weighted doubled-angle mean. Score = mean
   p(c) of the cluster's cells; with ``score_scale_m`` s0 > 0 it is divided by
   1 + mean(s_AT s_CT) / s0^2 over the cells at t = 0 (an rvfuse addition: a box its cells
   are unsure of ranks lower; docs/training.md).
4. With ``refine_faces`` (an rvfuse addition, docs/training.md): each
   cluster's t = 0 box is moved onto its own cells' points, one box axis at a time (length
   along the yaw, then width across it). Let q be the points' coordinates on the axis from
   the box centre, lo / hi their robust extremes (the (k+1)-th smallest / largest of n, k =
   max(1, n ``refine_percentile`` / 100): one stray return never places a face), h the half
   extent and s the sensor's coordinate (the origin of ``current``). If s > h the + face
   faces the sensor; if the points also spread along that face over at least
   ``refine_min_spread`` of its length (else they lie on another face: the end of a far
   truck seen at a grazing angle), it is seen: it is put at hi, and the extent grows to reach
   lo if the points go past the far face (s < -h: mirrored). Otherwise the box only grows to
   [lo, hi] or moves the least to contain it. The whole trajectory moves with the t = 0
   centre and takes the new size. A seen face is where the laser stopped: centimetres, where
   a small network's per-cell centres scatter by metres.
5. Rotated NMS on the t = 0 BEV boxes of the ``pre_nms_top_k`` best clusters: by
   descending score, drop every box whose IoU with a kept box exceeds ``nms_iou``; keep at
   most ``max_detections`` (over all classes).

The along-track direction at step t is that of c_{t+1} - c_{t-1} (one-sided at the ends),
falling back to the box yaw when the object moves less than ``min_motion_m`` over that
span (as the loss does, rvmodel.targets.along_track_angle). Scales are Laplace scales b
(mean absolute deviation); a standard deviation is sqrt(2) b.

Notation: N: cells, T + 1 = 7 steps, G: clusters, D: detections,
BEV box = (x_m, y_m, length_m, width_m, yaw_rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from rvdata.errors import ConfigError
from rvmodel.metrics import bev_iou

_KEY_OFFSET = 1 << 20  # grid coordinates are shifted by this before packing into int64 keys
_NEIGHBOURS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=np.int64)


@dataclass(frozen=True)
class DecodeConfig:
    # Chosen on training samples (docs/training.md): per-cell centres of a small model
    # scatter by metres, so a 1 m bandwidth splits one vehicle into fragments that a 0.3 NMS
    # keeps; clusters of fewer than 2 cells are dropped, and the score ranks by the cells'
    # scales (score_scale_m = 1 m; training-sample AP_0.5 0.148 -> 0.239 with both).
    score_threshold: float = 0.5
    bandwidth_m: float = 2.0
    mean_shift_iterations: int = 5
    nms_iou: float = 0.1
    min_cells: int = 2
    max_detections: int = 256
    pre_nms_top_k: int = 2048
    min_motion_m: float = 0.5
    scale_aggregation: Literal["fused", "mean"] = "fused"
    score_scale_m: float = 1.0  # 0: score = mean p(c); > 0: ranked by the cells' t = 0 scales too
    # Step 4: held-out AP_0.5 0.40 / 0.35 / 0.20 and AP_0.7 0.01 / 0.10 / 0.06 on
    # mini_val / seed-1 / seed-2 sets (means of four training seeds) against 0.21 / 0.33 / 0.19
    # and 0.00 / 0.04 / 0.03 without (2026-12-15; docs/training.md).
    refine_faces: bool = True  # faces that face the sensor moved onto the cluster's points
    refine_percentile: float = 2.0  # robust extremes: at least 1, else this share (percent), left out
    refine_min_spread: float = 0.25  # a face is seen if its points span this share of it

    def __post_init__(self) -> None:
        if not 0.0 <= self.score_threshold <= 1.0:
            raise ConfigError(f"decode.score_threshold: expected 0..1, got {self.score_threshold!r}")
        if not self.bandwidth_m > 0 or not 0.0 <= self.nms_iou <= 1.0:
            raise ConfigError("decode: bandwidth_m must be > 0 and nms_iou in [0, 1]")
        if (self.mean_shift_iterations < 0 or self.min_cells < 1 or self.max_detections < 1
                or self.pre_nms_top_k < 1):
            raise ConfigError("decode: mean_shift_iterations >= 0; min_cells, max_detections and "
                              "pre_nms_top_k >= 1")
        if self.score_scale_m < 0:
            raise ConfigError(f"decode.score_scale_m: expected >= 0, got {self.score_scale_m!r}")
        if not 0.0 <= self.refine_min_spread <= 1.0:
            raise ConfigError(f"decode.refine_min_spread: expected 0..1, got {self.refine_min_spread!r}")
        if not 0.0 <= self.refine_percentile < 50.0:
            raise ConfigError(f"decode.refine_percentile: expected 0..50, got {self.refine_percentile!r}")
        if self.min_motion_m < 0:
            raise ConfigError(f"decode.min_motion_m: expected >= 0, got {self.min_motion_m!r}")
        if self.scale_aggregation not in ("fused", "mean"):
            raise ConfigError(f"decode.scale_aggregation: 'fused' or 'mean', got {self.scale_aggregation!r}")


@dataclass(frozen=True)
class Detections:
    """Detections of one sample, in ``current``.

    boxes (D, T+1, 5) BEV boxes; scale_m (D, T+1, 2) Laplace scale of the position,
    (along-track, cross-track); along_rad (D, T+1) along-track direction; score (D,);
    label (D,) class 1..C; num_cells (D,) cells aggregated.
    """

    boxes: NDArray[np.float64]
    scale_m: NDArray[np.float64]
    along_rad: NDArray[np.float64]
    score: NDArray[np.float64]
    label: NDArray[np.int64]
    num_cells: NDArray[np.int64]

    def __post_init__(self) -> None:
        D = len(self.score)
        if self.boxes.ndim != 3 or self.boxes.shape[0] != D or self.boxes.shape[2] != 5:
            raise ValueError(f"Detections.boxes must be ({D}, T+1, 5), got {self.boxes.shape}")
        S = self.boxes.shape[1]
        for name, shape in (("scale_m", (D, S, 2)), ("along_rad", (D, S)), ("label", (D,)),
                            ("num_cells", (D,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"Detections.{name} must be {shape}, got {getattr(self, name).shape}")

    def __len__(self) -> int:
        return len(self.score)

    @staticmethod
    def empty(steps: int = 7) -> Detections:
        return Detections(np.zeros((0, steps, 5)), np.zeros((0, steps, 2)), np.zeros((0, steps)),
                          np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64))

    def take(self, idx: ArrayLike) -> Detections:
        i = np.asarray(idx, dtype=np.int64)
        return Detections(self.boxes[i], self.scale_m[i], self.along_rad[i], self.score[i],
                          self.label[i], self.num_cells[i])

    @staticmethod
    def concat(parts: list[Detections], steps: int = 7) -> Detections:
        if not parts:
            return Detections.empty(steps)
        return Detections(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                            ("boxes", "scale_m", "along_rad", "score", "label", "num_cells")))


# --------------------------------------------------------------------- mean shift


def _keys(cells: NDArray[np.int64]) -> NDArray[np.int64]:
    c = np.clip(cells, -_KEY_OFFSET + 2, _KEY_OFFSET - 2) + _KEY_OFFSET
    return c[..., 0] * (2 * _KEY_OFFSET) + c[..., 1]


def mean_shift(
    centers_xy: ArrayLike, bandwidth_m: float, iterations: int = 5
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Approximate (binned) mean shift of (N, 2) centers (module doc, step 2).

    Returns labels (N,) in 0..G-1 and modes (G, 2), the count-weighted mean of the merged
    bins' modes.
    """
    x = np.asarray(centers_xy, dtype=np.float64).reshape(-1, 2)
    if len(x) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    bw = float(bandwidth_m)
    keys = _keys(np.floor(x / bw).astype(np.int64))
    ukeys, bin_of = np.unique(keys, return_inverse=True)  # ukeys sorted
    n = np.bincount(bin_of).astype(np.float64)  # (B,)
    m0 = np.stack([np.bincount(bin_of, x[:, 0]), np.bincount(bin_of, x[:, 1])], axis=1) / n[:, None]
    m = m0.copy()
    for _ in range(iterations):
        q = np.floor(m / bw).astype(np.int64)  # (B, 2) cell of each estimate
        k = _keys(q[:, None, :] + _NEIGHBOURS[None])  # (B, 9)
        pos = np.clip(np.searchsorted(ukeys, k), 0, len(ukeys) - 1)
        found = ukeys[pos] == k  # (B, 9)
        mj = m0[pos]  # (B, 9, 2)
        w = np.where(found, n[pos], 0.0) * np.exp(-np.sum((m[:, None] - mj) ** 2, axis=-1) / bw**2)
        wsum = w.sum(axis=1)
        new = np.where(wsum[:, None] > 0, (w[..., None] * mj).sum(axis=1) / np.maximum(wsum, 1e-300)[:, None], m)
        shift = float(np.max(np.abs(new - m)))
        m = new
        if shift < 1e-4 * bw:
            break
    pairs = cKDTree(m).query_pairs(0.5 * bw, output_type="ndarray")  # (P, 2)
    B = len(m)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(B, B))
    G, comp = connected_components(graph, directed=False)
    cnt = np.bincount(comp, n, minlength=G)
    modes = np.stack([np.bincount(comp, n * m[:, 0], G), np.bincount(comp, n * m[:, 1], G)], axis=1)
    return comp[bin_of].astype(np.int64), modes / cnt[:, None]


# --------------------------------------------------------------------- aggregation


def along_track_rad(boxes: NDArray[np.float64], min_motion_m: float) -> NDArray[np.float64]:
    """(N, S, 5) trajectories -> (N, S) direction of c_{t+1} - c_{t-1}, else the yaw."""
    c = boxes[..., :2]
    S = c.shape[1]
    idx = np.arange(S)
    d = c[:, np.minimum(idx + 1, S - 1)] - c[:, np.maximum(idx - 1, 0)]  # (N, S, 2)
    moving = np.hypot(d[..., 0], d[..., 1]) >= max(min_motion_m, 1e-9)
    return np.where(moving, np.arctan2(d[..., 1], d[..., 0]), boxes[..., 4])


def aggregate_clusters(
    boxes: NDArray[np.float64], log_sigma: NDArray[np.float64], prob: NDArray[np.float64],
    labels: NDArray[np.int64], num_clusters: int, config: DecodeConfig,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Inverse-variance aggregation (module doc, step 3).

    boxes (N, S, 5), log_sigma (N, S, 2), prob (N,), labels (N,) in 0..G-1.
    Returns boxes (G, S, 5), scale_m (G, S, 2), along_rad (G, S), score (G,), num_cells (G,).
    """
    S = boxes.shape[1]
    G = num_clusters
    b = np.exp(np.clip(log_sigma, -10.0, 10.0))  # (N, S, 2) Laplace scale
    lam_a, lam_c = 1.0 / b[..., 0] ** 2, 1.0 / b[..., 1] ** 2  # (N, S) information along / cross
    a = along_track_rad(boxes, config.min_motion_m)
    ca, sa = np.cos(a), np.sin(a)
    info_xx = lam_a * ca**2 + lam_c * sa**2
    info_yy = lam_a * sa**2 + lam_c * ca**2
    info_xy = (lam_a - lam_c) * ca * sa
    x, y = boxes[..., 0], boxes[..., 1]
    flat = (labels[:, None] * S + np.arange(S)[None, :]).ravel()  # (N*S,) cluster-step bin

    def total(v: NDArray[Any]) -> NDArray[np.float64]:
        out: NDArray[np.float64] = np.bincount(flat, v.ravel(), minlength=G * S).astype(np.float64).reshape(G, S)
        return out

    Lxx, Lyy, Lxy = total(info_xx), total(info_yy), total(info_xy)
    hx, hy = total(info_xx * x + info_xy * y), total(info_xy * x + info_yy * y)
    det = Lxx * Lyy - Lxy**2
    cx, cy = (Lyy * hx - Lxy * hy) / det, (Lxx * hy - Lxy * hx) / det  # (G, S)
    w = 1.0 / (b[..., 0] * b[..., 1])  # (N, S) scalar weight for size and yaw
    wsum = total(w)
    length, width = total(w * boxes[..., 2]) / wsum, total(w * boxes[..., 3]) / wsum
    yaw = 0.5 * np.arctan2(total(w * np.sin(2 * boxes[..., 4])), total(w * np.cos(2 * boxes[..., 4])))
    out = np.stack([cx, cy, length, width, yaw], axis=-1)  # (G, S, 5)
    count = np.bincount(labels, minlength=G)
    # Fused covariance = inverse of the summed information; "mean": of the mean information.
    cov_xx, cov_yy, cov_xy = Lyy / det, Lxx / det, -Lxy / det
    if config.scale_aggregation == "mean":
        cov_xx, cov_yy, cov_xy = (v * count[:, None] for v in (cov_xx, cov_yy, cov_xy))
    along = along_track_rad(out, config.min_motion_m)
    c, s = np.cos(along), np.sin(along)
    var_a = c**2 * cov_xx + 2 * c * s * cov_xy + s**2 * cov_yy
    var_c = s**2 * cov_xx - 2 * c * s * cov_xy + c**2 * cov_yy
    scale = np.sqrt(np.maximum(np.stack([var_a, var_c], axis=-1), 0.0))
    score = np.bincount(labels, prob, minlength=G) / np.maximum(count, 1)
    if config.score_scale_m > 0:  # mean over the cells of s_AT s_CT at t = 0, in m^2
        area = np.bincount(labels, b[:, 0, 0] * b[:, 0, 1], minlength=G) / np.maximum(count, 1)
        score = score / (1.0 + area / config.score_scale_m**2)
    return out, scale, along, score, count.astype(np.int64)


# ------------------------------------------------------------------ face refinement


def refine_faces(box: NDArray[np.float64], points_xy: NDArray[np.float64], percentile: float,
                 min_spread: float = 0.25, sensor_xy: tuple[float, float] = (0.0, 0.0)) -> NDArray[np.float64]:
    """One BEV box (5,) (x, y, l, w, yaw) moved onto its points (P, 2) (module doc, step 4).
    Fewer than 3 points: the box unchanged."""
    out = np.array(box, dtype=np.float64)
    pts = np.asarray(points_xy, dtype=np.float64)
    if len(pts) < 3:
        return out
    c = out[:2].copy()
    e_len = np.array([math.cos(out[4]), math.sin(out[4])])
    axes = ((e_len, 2), (np.array([-e_len[1], e_len[0]]), 3))
    sensor = np.asarray(sensor_xy, dtype=np.float64)
    # Robust extremes: the (k+1)-th smallest and largest, k = max(1, n * percentile / 100):
    # one stray return (a ground cell the classifier took) never places a face.
    n = len(pts)
    k_out = min(max(1, int(n * percentile / 100.0)), (n - 1) // 2)

    def extremes(q: NDArray[np.float64]) -> tuple[float, float]:
        srt = np.sort(q)
        return float(srt[k_out]), float(srt[n - 1 - k_out])

    ext = [extremes(pts @ e) for e, _ in axes]  # per axis, in the sensor's frame
    spread = [hi_e - lo_e for lo_e, hi_e in ext]  # the points' extent along each axis
    for a, (e, k) in enumerate(axes):
        h = 0.5 * out[k]
        origin = float(c @ e)  # moves along this axis only: the other axis' move is orthogonal
        lo, hi = ext[a][0] - origin, ext[a][1] - origin
        s = float((sensor - c) @ e)
        # A face is only seen if the points spread along it: a few points on the other face
        # (a far object's end) say nothing about where this one is.
        on_face = spread[1 - a] >= min_spread * out[axes[1 - a][1]]
        if s > h and on_face:  # the + face faces the sensor: onto hi; grow to lo
            shift = hi - h
            new_h = max(h, 0.5 * (hi - lo))
            c = c + (shift - (new_h - h)) * e
        elif s < -h and on_face:
            shift = lo + h
            new_h = max(h, 0.5 * (hi - lo))
            c = c + (shift + (new_h - h)) * e
        else:  # no face on this axis is seen: contain [lo, hi]
            new_h = max(h, 0.5 * (hi - lo))
            move = min(0.0, lo + new_h) + max(0.0, hi - new_h)  # the least move that contains it
            c = c + move * e
        out[k] = 2.0 * new_h
    out[:2] = c
    return out


# ----------------------------------------------------------------------------- NMS


def rotated_nms(boxes_bev: ArrayLike, scores: ArrayLike, iou_threshold: float) -> NDArray[np.int64]:
    """Greedy NMS on (D, 5) BEV boxes -> indices kept, by descending score."""
    s = np.asarray(scores, dtype=np.float64)
    order = np.argsort(-s, kind="stable")
    if len(order) == 0:
        return order.astype(np.int64)
    iou = bev_iou(np.asarray(boxes_bev)[order], np.asarray(boxes_bev)[order])  # (D, D)
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= iou[i] > iou_threshold
    return order[np.asarray(keep, dtype=np.int64)]


# -------------------------------------------------------------------------- decode


def decode(
    boxes: ArrayLike, log_sigma: ArrayLike, class_prob: ArrayLike, config: DecodeConfig | None = None,
    *, points_xy: ArrayLike | None = None,
) -> Detections:
    """Per-cell predictions of one sample -> Detections (module doc).

    boxes (N, T+1, 5) and log_sigma (N, T+1, 2) as rvmodel.targets.CellPredictions;
    class_prob (N, C+1) with column 0 = background, or (N,) for a single class 1;
    points_xy (N, 2): the cells' points in ``current`` (CellPredictions.xy), needed by
    ``refine_faces``.
    """
    cfg = config or DecodeConfig()
    bx = np.asarray(boxes, dtype=np.float64)
    ls = np.asarray(log_sigma, dtype=np.float64)
    p = np.asarray(class_prob, dtype=np.float64)
    if p.ndim == 1:
        p = np.stack([1.0 - p, p], axis=1)
    N = len(p)
    if bx.ndim != 3 or bx.shape[0] != N or bx.shape[2] != 5 or ls.shape != (*bx.shape[:2], 2):
        raise ValueError(f"decode: expected boxes (N, S, 5), log_sigma (N, S, 2), class_prob (N, C+1) "
                         f"with N = {N}; got {bx.shape}, {ls.shape}, {p.shape}")
    S = bx.shape[1]
    pts = None
    if cfg.refine_faces:
        if points_xy is None:
            raise ValueError("decode: refine_faces needs the cells' points (points_xy)")
        pts = np.asarray(points_xy, dtype=np.float64)
        if pts.shape != (N, 2):
            raise ValueError(f"decode: points_xy must be (N, 2) with N = {N}, got {pts.shape}")
    finite = np.all(np.isfinite(bx[:, 0, :]), axis=1) & np.all(np.isfinite(ls), axis=(1, 2))
    parts: list[Detections] = []
    for c in range(1, p.shape[1]):
        sel = np.flatnonzero(finite & (p[:, c] >= cfg.score_threshold))
        if sel.size == 0:
            continue
        labels, modes = mean_shift(bx[sel, 0, :2], cfg.bandwidth_m, cfg.mean_shift_iterations)
        out, scale, along, score, count = aggregate_clusters(
            bx[sel], ls[sel], p[sel, c], labels, len(modes), cfg)
        ok = np.flatnonzero((count >= cfg.min_cells) & np.all(np.isfinite(out), axis=(1, 2)))
        if pts is not None:
            cluster_pts = pts[sel]
            for g in ok:
                moved = refine_faces(out[g, 0], cluster_pts[labels == g], cfg.refine_percentile,
                                     cfg.refine_min_spread)
                out[g, :, :2] += moved[:2] - out[g, 0, :2]
                out[g, :, 2:4] = moved[2:4]
        ok = ok[np.argsort(-score[ok], kind="stable")[: cfg.pre_nms_top_k]]
        keep = ok[rotated_nms(out[ok, 0], score[ok], cfg.nms_iou)]
        parts.append(Detections(out[keep], scale[keep], along[keep], score[keep],
                                np.full(len(keep), c, dtype=np.int64), count[keep]))
    det = Detections.concat(parts, S)
    if len(det) > cfg.max_detections:
        det = det.take(np.argsort(-det.score, kind="stable")[: cfg.max_detections])
    return det


def sigma_to_std_m(scale_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Laplace scale b -> standard deviation sqrt(2) b."""
    return math.sqrt(2.0) * np.asarray(scale_m)
