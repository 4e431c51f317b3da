"""Progress for the command line: a tqdm bar on a terminal, plain periodic lines otherwise.

A bar redraws in place, which only a terminal understands; in a log file (CI, a cluster
job, ``make demo > log``) every redraw would become text. So when the stream is not a
terminal, ``Progress`` writes one line at most every ``every_s`` seconds and one at the
end, e.g. ``build: 120/900 frames (13%), 12.3 frames/s, scenes 3/20``.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

PLAIN_EVERY_S = 10.0


class Progress:
    """``update(n)``, ``set(n)``, ``postfix(text)``, ``close()``; also a context manager."""

    def __init__(self, total: int, *, unit: str, desc: str, enabled: bool = True,
                 stream: TextIO | None = None, every_s: float = PLAIN_EVERY_S) -> None:
        self.total = int(total)
        self.unit = unit
        self.desc = desc
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.every_s = every_s
        self.n = 0
        self.extra = ""
        self._start = time.monotonic()
        self._last_line = self._start
        self._bar: Any = None
        self._closed = False
        if enabled and _isatty(self.stream) and (tqdm := _tqdm()) is not None:
            self._bar = tqdm(total=self.total, unit=unit, desc=desc, file=self.stream,
                             dynamic_ncols=True, smoothing=0.1)

    @property
    def plain(self) -> bool:
        """True when progress goes out as plain lines (not a terminal)."""
        return self.enabled and self._bar is None

    def update(self, n: int) -> None:
        self.set(self.n + n)

    def set(self, n: int) -> None:
        self.n = int(n)
        if self._bar is not None:
            self._bar.n = self.n
            self._bar.refresh()
        else:
            self._maybe_line()

    def postfix(self, text: str) -> None:
        self.extra = text
        if self._bar is not None:
            self._bar.set_postfix_str(text)

    def line(self) -> str:
        elapsed = max(time.monotonic() - self._start, 1e-9)
        pct = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        extra = f", {self.extra}" if self.extra else ""
        return (f"{self.desc}: {self.n}/{self.total} {self.unit}s{pct}, "
                f"{self.n / elapsed:.1f} {self.unit}s/s{extra}")

    def _maybe_line(self, force: bool = False) -> None:
        if not self.plain:
            return
        now = time.monotonic()
        if force or now - self._last_line >= self.every_s:
            self._last_line = now
            try:
                print(self.line(), file=self.stream, flush=True)
            except (BrokenPipeError, ValueError):  # the reader went away: progress is cosmetic
                self.enabled = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        else:
            self._maybe_line(force=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()


def _isatty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _tqdm() -> Any:
    """tqdm's bar class; None without tqdm (it comes with the build and train extras; the core
    install writes plain lines)."""
    try:
        from tqdm import tqdm
    except ModuleNotFoundError:
        return None
    return tqdm
