"""A small progress bar on stderr, silent when stderr is not a terminal.

Hand-written instead of tqdm to keep the dependency set small; it redraws at
most every ``min_interval_s`` so it costs nothing measurable per message.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """Fraction-done bar with a message counter, rate and ETA.

    Call :meth:`update` as often as convenient and :meth:`close` at the end.
    """

    def __init__(
        self,
        label: str,
        *,
        enabled: bool | None = None,
        stream: TextIO | None = None,
        width: int = 30,
        min_interval_s: float = 0.2,
    ) -> None:
        """Create a bar.

        Args:
            label: text before the bar.
            enabled: force on/off; None = on only when ``stream`` is a TTY.
            stream: where to draw (stderr when None).
            width: bar characters.
            min_interval_s: minimum wall time between redraws (s).
        """
        self._stream = stream if stream is not None else sys.stderr
        if enabled is None:
            enabled = bool(getattr(self._stream, "isatty", lambda: False)())
        self.enabled = enabled
        self._label = label
        self._width = width
        self._min_interval_s = min_interval_s
        self._start = time.perf_counter()
        self._last_draw = -float("inf")
        self._drawn = False

    def update(self, fraction: float, count: int) -> None:
        """Redraw when due: ``fraction`` done in [0, 1], ``count`` items processed."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last_draw < self._min_interval_s:
            return
        self._last_draw = now
        self._draw(fraction, count, now)

    def _draw(self, fraction: float, count: int, now: float) -> None:
        fraction = min(max(fraction, 0.0), 1.0)
        elapsed = now - self._start
        rate = count / elapsed if elapsed > 0 else 0.0
        eta = elapsed * (1.0 - fraction) / fraction if fraction > 0 else float("nan")
        filled = round(fraction * self._width)
        bar = "#" * filled + "-" * (self._width - filled)
        eta_text = f"{eta:5.0f}s" if eta == eta else "    ?s"
        self._stream.write(
            f"\r{self._label} {100 * fraction:5.1f}% |{bar}| {count} msgs "
            f"{rate:8.0f} msg/s ETA {eta_text}"
        )
        self._stream.flush()
        self._drawn = True

    def close(self, count: int) -> None:
        """Draw the finished bar and end the line."""
        if not self.enabled:
            return
        self._draw(1.0, count, time.perf_counter())
        self._stream.write("\n")
        self._stream.flush()
