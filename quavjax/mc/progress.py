"""A tiny progress line on stderr: done/total, rate (samples/s or iterations/s), ETA.

One rule for every long computation (``simulate_batch`` and the analyses of quavjax.analysis):
a ``progress`` argument of
  None   auto: a line only when the stream (stderr) is a terminal, nothing otherwise;
  True   forced on, into whatever the stream is (a log file, a pipe, a test's captured stream);
  False  off;
  a Progress: count into that one (a driver running several computations shows one line,
         with one ETA over all of them).
On a terminal the line is rewritten in place (at most ~10 times a second); into anything else
at most ~20 lines per run are written, one per 5 % of the work. Only the Python level between
compiled calls writes; nothing inside a jitted function does, so no result depends on it.

Rates count only what was computed in this run, and leave out the "warm" parts: the first
chunk of each compiled program (it includes the compilation) and anything loaded from a store
rather than computed (``skip``). The ETA is (total - done) / rate.
"""

from __future__ import annotations

import sys
import time

import numpy as np

__all__ = ["Progress", "chunk_feed", "make_progress", "part_length", "progress_enabled"]


def _fmt_time(s: float) -> str:
    if s != s or s == float("inf"):
        return "?"
    s = int(round(s))
    h, r = divmod(s, 3600)
    m, s = divmod(r, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def _fmt_rate(r: float) -> str:
    if r >= 100:
        return f"{r:,.0f}"
    if r >= 10:
        return f"{r:.1f}"
    return f"{r:.2f}"


def _fmt_si(r: float) -> str:
    for scale, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if r >= scale:
            return f"{_fmt_rate(r / scale)} {prefix} "
    return f"{_fmt_rate(r)} "


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except Exception:  # no isatty, or a closed stream
        return False


def progress_enabled(progress, stream=None) -> bool:
    """The rule: True (forced) -> on; False -> off; None (auto) -> on iff the stream (default
    sys.stderr) is a terminal; a Progress -> whether it writes. Anything else is refused."""
    if progress is None:
        return _isatty(sys.stderr if stream is None else stream)
    if isinstance(progress, (bool, np.bool_)):
        return bool(progress)
    if isinstance(progress, (Progress, _Shared)):
        return bool(progress.enabled)
    raise ValueError("progress must be True (on), False (off) or None (auto: on when stderr is a terminal), "
                     f"got {progress!r}")


class Progress:
    """done/total of one computation (or of several, fed in turn), as one line.

    n: the total (samples, or iterations: ``unit``); n_chunks: the number of parts the work
    comes in, shown as "chunk i/C" (None: not shown); n_steps: time steps per sample, for the
    sample-steps/s figure (0: not shown); enabled: None / True / False (``progress_enabled``);
    label: the bracketed name that starts the line."""

    def __init__(self, n: int, n_chunks=None, n_steps: int = 0, *, enabled=None, stream=None, label: str = "mc",
                 unit: str = "samples"):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = progress_enabled(enabled, self.stream)
        self.n, self.n_chunks, self.n_steps = int(n), n_chunks, int(n_steps or 0)
        self.label, self.unit = label, unit
        self.tty = _isatty(self.stream)
        self.t0 = time.perf_counter()
        self._t_last = self.t0
        self.done = 0
        self.loaded = 0
        self.chunks = 0
        self.warm_done = 0  # samples of the warm parts (left out of the rate) ...
        self.warm_time = 0.0  # ... and their wall time
        self._printed = 0
        self._t_print = -float("inf")
        self._next_mark = 0  # non-terminal: print when done reaches the next 5 % of n
        self._width = 0

    # --- feeding
    def warm(self, samples: int, chunks: int = 1) -> None:
        """A part that includes compilation (the first chunk of a compiled program): counted
        as done, left out of the rate."""
        now = time.perf_counter()
        self.warm_time += now - self._t_last
        self.warm_done += int(samples)
        self._advance(samples, chunks, now)

    def update(self, samples: int, chunks: int = 1) -> None:
        """A computed part of `samples` samples (iterations)."""
        self._advance(samples, chunks, time.perf_counter())

    def skip(self, samples: int, chunks: int) -> None:
        """Parts loaded rather than computed: done, not in the rate."""
        self.loaded += int(samples)
        self.done += int(samples)
        self.chunks += int(chunks)

    def _advance(self, samples, chunks, now) -> None:
        self.done += int(samples)
        self.chunks += int(chunks)
        self._t_last = now
        if not self.enabled:
            return
        last = self.done >= self.n
        if self.tty:
            if last or now - self._t_print >= 0.1:
                self._print(now)
        elif last or self.done >= self._next_mark:
            self._print(now)
            step = max(1, -(-self.n // 20))
            self._next_mark = (self.done // step + 1) * step

    # --- the line
    def rate(self, now=None) -> float:
        """units per second over the computed, non-warm parts (over everything computed while
        only warm parts are done)."""
        now = time.perf_counter() if now is None else now
        el = now - self.t0
        steady = self.done - self.loaded - self.warm_done
        if steady > 0:
            return steady / max(el - self.warm_time, 1e-9)
        return (self.done - self.loaded) / el if el > 0 else 0.0

    def eta(self, now=None) -> float:
        r = self.rate(now)
        return max(self.n - self.done, 0) / r if r > 0 else float("inf")

    def line(self, now=None) -> str:
        now = time.perf_counter() if now is None else now
        el = now - self.t0
        rate = self.rate(now)
        eta = max(self.n - self.done, 0) / rate if rate > 0 else float("inf")
        pct = 100.0 * self.done / self.n if self.n else 100.0
        head = f"[{self.label}]"
        if self.n_chunks is not None:
            head += f" chunk {self.chunks}/{self.n_chunks}"
        extra = f", {self.loaded:,} loaded" if self.loaded else ""
        steps = f" | {_fmt_si(rate * self.n_steps)}sample-steps/s" if self.n_steps else ""
        return (f"{head} {pct:5.1f}% {self.done:,}/{self.n:,} {self.unit}{extra} | "
                f"{_fmt_rate(rate)} {self.unit}/s{steps} | elapsed {_fmt_time(el)} ETA {_fmt_time(eta)}")

    def _print(self, now=None) -> None:
        text = self.line(now)
        if self.tty:
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self._printed += 1
        self._t_print = time.perf_counter() if now is None else now

    def close(self) -> None:
        """End the line (a terminal's rewritten line gets its newline; the last state is shown
        if it was not)."""
        if not self.enabled:
            return
        if self.tty:
            if self._printed:
                self._print()
                self.stream.write("\n")
                self.stream.flush()
        elif not self._printed:
            self._print()
        self.enabled = False  # closed: a second close, or a late feed, writes nothing

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class _Shared:
    """A caller's Progress lent to a sub-computation: feeds it, leaves closing to its owner."""

    def __init__(self, bar: Progress):
        self._bar = bar

    def __getattr__(self, name):
        return getattr(self._bar, name)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def make_progress(progress, n: int, *, label: str, unit: str = "samples", n_chunks=None, n_steps: int = 0,
                  stream=None):
    """The Progress for a computation of n units under the ``progress`` argument: a new one
    (None / True / False), or, given a Progress, that one (fed, not closed here)."""
    if isinstance(progress, (Progress, _Shared)):
        return _Shared(progress if isinstance(progress, Progress) else progress._bar)
    return Progress(n, n_chunks, n_steps, enabled=progress, stream=stream, label=label, unit=unit)


def chunk_feed(bar, n: int):
    """An ``on_chunk(chunk_index, n_chunks)`` callback for quavjax.mc.simulate_batch that feeds
    bar with the run's n samples (the first chunk counted as warm: it includes compilation).
    Each chunk is credited n / n_chunks samples (the run's chunks are equal but for the last),
    so the run's total is exactly n."""
    state = {"k": 0}

    def on_chunk(i, n_chunks):
        k0 = state["k"]
        k = k0 + 1
        state["k"] = k
        n_chunks = max(int(n_chunks), k)
        s = (n * k) // n_chunks - (n * k0) // n_chunks
        if k0 == 0:
            bar.warm(s)
        else:
            bar.update(s)

    return on_chunk


def part_length(n: int, parts: int = 20) -> int:
    """The steps per compiled part of an n-step loop that reports progress between parts: the
    largest divisor of n that is at most ceil(n / parts), so every part has the same length
    (one compile) and there are about `parts` of them (one step per part for a prime n)."""
    n = int(n)
    if n < 1:
        raise ValueError(f"part_length: n must be >= 1, got {n}")
    target = max(1, -(-n // int(parts)))
    return max(d for d in range(1, target + 1) if n % d == 0)
