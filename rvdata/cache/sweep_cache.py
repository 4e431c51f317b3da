"""Decoded sweep rows of 3.x parts, kept for the samples that share them (reader side).

Consecutive frames share K-1 of their K sweeps (SPEC.md section 4), so a reader that serves
a run of frames (``Cache.read_many``; ``CacheStream`` reads one block of consecutive frames
per batch) decodes each sweep row once and derives what depends on that sweep alone once
(its points and the warp offset into it: rvdata.derive.SweepMemo) instead of once per
sample. Entries are keyed by (group, sweep row): a row's bytes never change within a group
(a group is one write attempt, immutable once committed). Every cached value is exactly
what a fresh decode / derivation computes, so samples are bit for bit those of
``cache[i]`` (tests/rvdata/test_sweep_cache.py).

Bounded: at most ``max_rows`` rows (least recently used evicted; one row with its derived
arrays is about 2.4 MB at 32 x 1088). A sample's own K rows are never evicted while it
is read (max_rows >= 2 K).

Notation: K: sweeps.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from rvdata.derive import SweepMemo

PER_CALL_ROWS = 32  # read_many without a kept cache: the bound of its own, per call


@dataclass
class SweepEntry:
    """One sweep row: its decoded arrays by array path (owned, never handed out) and the
    derivation's per-sweep values."""

    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    memo: SweepMemo = field(default_factory=SweepMemo)


class SweepCache:
    """(group, sweep row) -> SweepEntry, least recently used first out beyond ``max_rows``."""

    def __init__(self, max_rows: int, K: int) -> None:
        self.max_rows = max(int(max_rows), 2 * K)
        self.rows: OrderedDict[tuple[str, int], SweepEntry] = OrderedDict()
        self.hits = self.misses = self.evicted = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.rows)

    def entry(self, group: str, row: int) -> SweepEntry:
        """The entry of a sweep row (a new, empty one if not kept), most recently used now."""
        key = (group, row)
        with self._lock:
            e = self.rows.get(key)
            if e is None:
                self.misses += 1
                e = self.rows[key] = SweepEntry()
            else:
                self.hits += 1
                self.rows.move_to_end(key)
            return e

    def trim(self) -> None:
        """Evict the least recently used rows beyond the bound (after a sample is read)."""
        with self._lock:
            while len(self.rows) > self.max_rows:
                self.rows.popitem(last=False)
                self.evicted += 1

    def clear(self) -> None:
        with self._lock:
            self.rows.clear()
