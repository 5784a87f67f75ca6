"""A tiny progress line over chunks (stderr): samples, samples/s, sample-steps/s, ETA.

On a terminal it rewrites one line; otherwise it prints at most ~20 lines per run.
Rates count only chunks computed in this call (resumed chunks are reported as loaded).
"""

from __future__ import annotations

import sys
import time


def _fmt_time(s: float) -> str:
    if s != s or s == float("inf"):
        return "?"
    s = int(round(s))
    h, r = divmod(s, 3600)
    m, s = divmod(r, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    def __init__(self, n: int, n_chunks: int, n_steps: int, *, enabled: bool = True, stream=None):
        self.n, self.n_chunks, self.n_steps = n, n_chunks, n_steps
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.done = 0
        self.loaded = 0
        self.chunks = 0
        self._printed = 0
        self._every = max(1, n_chunks // 20)
        self.first = 0
        self.t_warm = None

    def warm(self, samples: int) -> None:
        """The first computed chunk (includes compilation): rates count from its end."""
        self.done += samples
        self.chunks += 1
        self.first = samples
        self.t_warm = time.perf_counter()
        if self.enabled and (self.tty or self.chunks % self._every == 0 or self.chunks == self.n_chunks):
            self._print()

    def skip(self, samples: int, chunks: int) -> None:
        self.loaded += samples
        self.done += samples
        self.chunks += chunks

    def update(self, samples: int) -> None:
        self.done += samples
        self.chunks += 1
        if self.enabled and (self.tty or self.chunks % self._every == 0 or self.chunks == self.n_chunks):
            self._print()

    def line(self) -> str:
        now = time.perf_counter()
        el = now - self.t0
        if self.t_warm is not None and self.done - self.loaded - self.first > 0:
            rate = (self.done - self.loaded - self.first) / max(now - self.t_warm, 1e-9)
        else:
            rate = (self.done - self.loaded) / el if el > 0 else 0.0
        eta = (self.n - self.done) / rate if rate > 0 else float("inf")
        pct = 100.0 * self.done / self.n if self.n else 100.0
        extra = f", {self.loaded:,} loaded" if self.loaded else ""
        return (f"[mc] chunk {self.chunks}/{self.n_chunks} {pct:5.1f}% {self.done:,}/{self.n:,} samples{extra} | "
                f"{rate:,.0f} samples/s | {rate * self.n_steps / 1e6:,.2f} M sample-steps/s | "
                f"elapsed {_fmt_time(el)} ETA {_fmt_time(eta)}")

    def _print(self) -> None:
        text = self.line()
        if self.tty:
            self.stream.write("\r" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self._printed += 1

    def close(self) -> None:
        if self.enabled and self.tty and self._printed:
            self.stream.write("\n")
            self.stream.flush()
