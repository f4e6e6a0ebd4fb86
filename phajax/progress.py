"""A small progress bar on stderr (no dependency): a fraction, a rate and an estimate of the time left."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: int, label: str = "", unit: str = "", stream=None, enabled: bool | None = None):
        self.total, self.label, self.unit = max(int(total), 1), label, unit
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.t0 = time.perf_counter()
        self.done = 0
        self._last = ""
        self._done_prev = 0

    def update(self, done: int, extra: str = ""):
        self.done = done
        el = time.perf_counter() - self.t0
        rate = done / el if el > 0 else 0.0
        left = (self.total - done) / rate if rate > 0 else float("nan")
        frac = done / self.total
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        line = (f"{self.label} [{bar}] {done}/{self.total} {self.unit} "
                f"{rate:.1f}/s, {el:.0f} s elapsed, ~{left:.0f} s left {extra}").rstrip()
        if self.enabled:
            self.stream.write("\r" + line.ljust(len(self._last)))
            self.stream.flush()
        elif done == self.total or done == 0 or int(10 * done / self.total) > int(10 * self._done_prev / self.total):
            self.stream.write(line + "\n")  # not a terminal: a line at every tenth
        self._done_prev = done
        self._last = line

    def close(self):
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
