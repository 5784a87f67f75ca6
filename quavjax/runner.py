"""How a batch run is executed: chunks, blocks, devices, out_dir / resume, progress, callbacks.

``Runner`` holds those settings and runs the chunk loop of ``simulate_batch`` (and of a campaign
worker's share), separate from what is solved (quavjax.options). Nothing in it changes a
result: results are bitwise independent of chunk_size and of the device count for a given
block_size (every block runs the same compiled code), and a resumed run loads finished chunks
instead of recomputing them.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Optional

import jax
import numpy as np

DEFAULT_CHUNK = 16384


def chunk_layout(n: int, chunk_size: int, unit: int) -> tuple[int, int]:
    """(chunk, n_chunks): balanced chunks, as many as chunk_size asks for, each a whole number of
    units (block_size x devices), so padding stays below one unit per chunk."""
    n_chunks = -(-n // chunk_size)
    chunk = -(-(-(-n // n_chunks)) // unit) * unit
    return chunk, -(-n // chunk)


def local_devices(devices):
    """None (all local devices), an int (the first n) or a non-empty list of devices -> list."""
    if devices is None:
        return list(jax.local_devices())
    if isinstance(devices, int) and not isinstance(devices, bool):
        all_dev = jax.local_devices()
        if not 1 <= devices <= len(all_dev):
            raise ValueError(f"devices must be between 1 and {len(all_dev)} (local devices), got {devices}")
        return list(all_dev[:devices])
    try:
        devices = list(devices)
    except TypeError:
        devices = []
    if not devices:
        raise ValueError("devices must be None, an int >= 1 or a non-empty list of jax devices")
    return devices


def _fetch(out, names, lo, hi) -> dict:
    """The columns ``names`` of one chunk's per-device outputs, on the host, padding cut off."""
    return {k: np.concatenate([np.asarray(o[k]) for o in out])[: hi - lo] for k in names}


def _write(st, i, cols, lo, hi):
    st.write(i, {**cols, "sample_index": np.arange(lo, hi, dtype=np.int64)})


def _count(name, val, nullable=False):
    if val is None and nullable:
        return
    if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 1:
        raise ValueError(f"{name} must be an int >= 1{' or None' if nullable else ''}, got {val!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class Runner:
    """Execution settings of a batch run.

    chunk_size: the most samples per compiled call (default 16384); the run uses
      ceil(N / chunk_size) equal chunks, each rounded up to a multiple of block_size x devices
      (the last chunk padded by repeating its last sample). Memory is bounded by it, not by N.
    block_size: samples per compiled block (each device runs its share of a chunk as a loop over
      blocks of this size); capped at N. Results are bitwise independent of chunk_size and of the
      device count for a given block_size (and dtype, flags and machine). With RK4 they were
      also bitwise the same for every block_size measured (8 to 4,096: tests/test_disturbance.py,
      benchmarks/block_size.py), so there it is a speed setting only; the shared-step dopri5
      takes one step for the whole block, so its block_size is part of the answer.
    devices: None (all local devices), an int (the first n) or a list of devices; each chunk is
      split into one contiguous share per device, all run by the same single-device program.
    out_dir: stream each finished chunk atomically to out_dir/chunk_*.npz (each with the run key);
      a rerun with the same inputs resumes (finished chunks are loaded, not recomputed); a chunk of
      another run is refused (ValueError). Two processes may compute the same run into one out_dir.
    progress: a progress line over chunks on stderr: None (when stderr is a terminal), True, False.
    on_chunk: optional callback(chunk_index, n_chunks) after each finished chunk.
    """

    chunk_size: Optional[int] = None
    block_size: int = 1024
    devices: Any = None
    out_dir: Optional[str] = None
    progress: Any = None
    on_chunk: Optional[Callable] = None

    def __post_init__(self):
        _count("chunk_size", self.chunk_size, nullable=True)
        _count("block_size", self.block_size)
        if self.on_chunk is not None and not callable(self.on_chunk):
            raise ValueError(f"on_chunk must be a callable (chunk_index, n_chunks) or None, got {self.on_chunk!r}")

    def layout(self, n: int):
        """(devices, block, chunk, n_chunks) for a batch of n samples."""
        devs = local_devices(self.devices)
        block = int(min(self.block_size, n))  # no block larger than the batch
        chunk = min(n, DEFAULT_CHUNK) if self.chunk_size is None else int(self.chunk_size)
        chunk, n_chunks = chunk_layout(n, chunk, block * len(devs))
        return devs, block, chunk, n_chunks

    def open_store(self, key: str, n_chunks: int, config: dict):
        """The run's chunk store in out_dir (None without one)."""
        if self.out_dir is None:
            return None
        from .mc import store

        return store.ChunkStore(self.out_dir, key=key, n_chunks=n_chunks, config=config)

    def run_chunks(self, launch, names, *, n: int, chunk: int, n_chunks: int, n_steps: int, st=None,
                   t_start: Optional[float] = None):
        """Every chunk not finished in the store st, then the finished ones loaded: columns
        ``names`` of all n samples, and the timing. launch(i) dispatches chunk i and returns
        (per-device outputs, lo, hi); chunk i + 1 is dispatched before chunk i is fetched (the
        first runs alone: compile + one chunk, timed from t_start)."""
        from .mc.progress import Progress

        t_start = time.perf_counter() if t_start is None else t_start
        done = {} if st is None else st.load_finished()
        todo = [i for i in range(n_chunks) if i not in done]
        bar = Progress(n, n_chunks, n_steps, enabled=self.progress)
        bar.skip(sum(min((i + 1) * chunk, n) - i * chunk for i in done), len(done))
        out_cols: Optional[dict] = None

        def put(cols, lo, hi):
            nonlocal out_cols
            if out_cols is None:
                out_cols = {k: np.empty((n,) + np.shape(v)[1:], dtype=np.asarray(v).dtype) for k, v in cols.items()}
            for k, v in cols.items():
                out_cols[k][lo:hi] = v[: hi - lo]

        for i, cols in done.items():
            missing = [k for k in names if k not in cols]
            if missing:
                raise ValueError(f"out_dir chunk {i} lacks columns {missing}; delete {self.out_dir!r} to start over")
            rows = cols.get("sample_index")
            if rows is not None and not np.array_equal(rows, np.arange(i * chunk, min((i + 1) * chunk, n))):
                raise ValueError(f"out_dir file {st.path(i)!r} holds the rows of another chunk (sample_index "
                                 f"{int(rows[0]) if rows.size else '-'}..); delete it to recompute it")
            put({k: cols[k] for k in names}, i * chunk, min((i + 1) * chunk, n))

        t_first = t_after_first = None
        computed = 0
        pending = launch(todo[0]) if todo else None
        for j, i in enumerate(todo):
            out, lo, hi = pending
            if j == 0:
                jax.block_until_ready(out)
            pending = launch(todo[j + 1]) if j + 1 < len(todo) else None
            cols = _fetch(out, names, lo, hi)
            now = time.perf_counter()
            if t_first is None:
                t_first, t_after_first = now - t_start, now
                bar.warm(hi - lo)
            else:
                computed += hi - lo
                bar.update(hi - lo)
            if st is not None:
                _write(st, i, cols, lo, hi)
            put(cols, lo, hi)
            if self.on_chunk is not None:
                self.on_chunk(i, n_chunks)
        bar.close()
        t_end = time.perf_counter()
        steady = computed * n_steps / (t_end - t_after_first) if computed and t_end > t_after_first else None
        timing = {"first_chunk_s": t_first, "chunks_computed": len(todo), "chunks_loaded": len(done),
                  "steady_sample_steps_per_s": steady}
        return out_cols, timing

    def run_share(self, launch, names, share_of, *, n: int, chunk: int, n_chunks: int, n_steps: int, st):
        """A campaign worker's share (quavjax/mc/campaign.py): compute only the chunks share_of
        into the shared store st, skip those already there, assemble nothing."""
        from .mc.progress import Progress

        if st is None:
            raise ValueError("_only_chunks needs out_dir (the campaign's shared store)")
        share_of = [int(i) for i in share_of]
        bad = [i for i in share_of if not 0 <= i < n_chunks]
        if bad:
            raise ValueError(f"chunk indices {bad} are outside this run's 0..{n_chunks - 1}")
        there = set(st.finished())
        todo = [i for i in share_of if i not in there]
        bar = Progress(sum(min((i + 1) * chunk, n) - i * chunk for i in todo), len(todo), n_steps,
                       enabled=self.progress)
        pending = launch(todo[0]) if todo else None
        for j, i in enumerate(todo):
            out, lo, hi = pending
            pending = launch(todo[j + 1]) if j + 1 < len(todo) else None
            cols = _fetch(out, names, lo, hi)
            (bar.warm if j == 0 else bar.update)(hi - lo)
            _write(st, i, cols, lo, hi)
            if self.on_chunk is not None:
                self.on_chunk(i, n_chunks)
        bar.close()
        return {"computed": todo, "already_there": [i for i in share_of if i in there], "n_chunks": n_chunks,
                "chunk": chunk, "key": st.key}
