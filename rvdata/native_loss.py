"""Native loss: where a sweep's points went when projected into its own (native) image.

Per sweep ``NativeLoss``; ``summarize`` adds up per-scene counters (``BuilderStats.
native_counters()``, as the build report stores them) and ``describe`` says it in one line
(build summary, ``rvdata inspect``).

"In their laser's row" is checked against the points, not against the ring the row came
from: ``laser_rows_verified`` counts the kept points in their laser's row whose ring the
sweep's own points measured at that row's elevation (rvdata.rings); ``rings_*`` say how
many rings were measured and how far the worst one sat from its row.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass


@dataclass(frozen=True)
class NativeLoss:
    """Points of one sweep and where the native projection put them (kept + dropped = points)."""

    points: int
    kept: int  # winners of a cell
    laser_rows: int  # kept points whose row came from their laser
    dropped_nonfinite: int
    dropped_too_close: int  # r < min_range_m (no-returns of sensors that write every firing)
    dropped_out_of_fov: int  # beyond the vertical field (nearest-elevation rows only)
    dropped_collision: int  # lost their cell to a nearer point (and found no free neighbour)
    moved_to_neighbour: int  # kept, not in their azimuth's column (neighbour / nearest rules)
    laser_rows_verified: int = 0  # laser_rows whose ring was measured at its row's elevation
    rings_recorded: int = 0  # distinct rings the sweep records
    rings_measured: int = 0  # ... measured on the points (rvdata.rings)
    rings_agree: int = 0  # ... within the tolerance of their row
    rings_close: int = 0  # ... within half the gap to the nearer neighbouring beam
    ring_worst_error_deg: float = 0.0  # the largest |measured - row| elevation of a measured ring

    @property
    def kept_fraction_of_returns(self) -> float:
        """kept / points at or beyond min_range_m (1.0 for a sweep without such points)."""
        returns = self.points - self.dropped_nonfinite - self.dropped_too_close
        return self.kept / returns if returns else 1.0


def summarize(per_scene: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Sum native counters (worst_kept_fraction: the minimum, ring_worst_error_deg: the
    maximum) and add kept_fraction (kept / points at or beyond min_range_m),
    laser_row_fraction and verified_row_fraction (of the kept points)."""
    totals: dict[str, float] = {}
    derived = ("kept_fraction", "laser_row_fraction", "verified_row_fraction")
    for stats in per_scene:
        for k, v in stats.items():
            if k == "worst_kept_fraction":
                totals[k] = min(totals.get(k, 1.0), v)
            elif k == "ring_worst_error_deg":
                totals[k] = max(totals.get(k, 0.0), v)
            elif k not in derived:
                totals[k] = totals.get(k, 0) + v
    if totals.get("points"):
        returns = totals["points"] - totals.get("dropped_nonfinite", 0) - totals.get("dropped_too_close", 0)
        totals["kept_fraction"] = totals.get("kept", 0) / returns if returns else 1.0
        kept = totals.get("kept", 0)
        totals["laser_row_fraction"] = totals.get("laser_rows", 0) / kept if kept else 0.0
        if "laser_rows_verified" in totals:  # reports before 3.1 did not check rows against the points
            totals["verified_row_fraction"] = totals["laser_rows_verified"] / kept if kept else 0.0
    return totals


def describe(totals: Mapping[str, float]) -> str:
    """One line: what the native images kept and why they dropped the rest."""
    def n(key: str) -> str:
        return f"{int(totals.get(key, 0)):,}"

    rings = ""
    if totals.get("rings_measured"):
        rings = (f" (rings checked on the points: {n('rings_agree')} of {n('rings_measured')} measured agree, "
                 f"{n('rings_close')} within half a beam gap, worst {totals.get('ring_worst_error_deg', 0.0):.2f} deg)")
    return (f"native images: kept {totals['kept_fraction']:.2%} of the points >= min range "
            f"(worst sweep {totals.get('worst_kept_fraction', 1.0):.2%}), "
            f"{totals.get('verified_row_fraction', totals.get('laser_row_fraction', 0.0)):.2%} of them in their "
            f"laser's row{rings}, "
            f"{n('moved_to_neighbour')} off their azimuth's column; dropped "
            f"{n('dropped_collision')} to collisions, {n('dropped_out_of_fov')} out of the vertical field, "
            f"{n('dropped_too_close')} too close, {n('dropped_nonfinite')} non-finite ({n('sweeps')} sweeps)")
