"""One Monte Carlo campaign, many workers: the chunks of one run computed by several processes or
machines into one shared chunk store, then gathered into the table a single process would give.

The engine is submitit (its SLURM executor on a cluster, its local executor on one machine):
no scheduler of quavjax's own. A campaign is defined once (``plan``: spec, n, seed, base Params,
the simulate_batch options, the chunk layout); its chunks are the unit of work.

- The launcher (``run_campaign``) claims ``out_dir/campaign.json`` (one live launcher per
  store), lists the chunks not yet in the store and hands each worker a disjoint, fixed share
  of them (round robin), so two workers never compute or write the same chunk.
- A worker (``work``) draws the batch from the seed itself (no batch is shipped), computes its
  chunks with the table's own block program, writes each one atomically as it finishes and its
  progress to ``out_dir/workers/<launch>/w<k>.json``. The store's run key (a hash of the config
  and of every input array) makes a worker whose inputs differ (another seed, another quavjax)
  fail loudly instead of writing: the store refuses chunks of another campaign.
- A killed worker loses only its in-flight chunk. The launcher then stops with
  ``CampaignIncomplete`` naming the missing chunks; the same call (or command) again computes
  only those.
- When every chunk is there, the launcher gathers: ``simulate_batch`` on the same store loads
  them all (nothing is recomputed), re-runs the traced samples if any were asked for and writes
  ``results.npz``. The table is bitwise the single-process run's: chunks are computed by the
  same per-block program, and results do not depend on chunk size or device count.

Why not ``jax.distributed``: it joins the hosts into one SPMD program whose collectives span
them; a campaign's chunks never communicate, so independent processes are simpler, survive a
lost node, and need no coordinator. A multi-GPU node runs one worker that shards each chunk over
all of its local devices (simulate_batch does that), or one worker per GPU
(``CUDA_VISIBLE_DEVICES`` per task).
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import sys
import time
from typing import Any, Optional, Sequence

import jax

from . import engine
from ..runner import DEFAULT_CHUNK, chunk_layout
from .progress import _fmt_time, progress_enabled
from .results import Results, _atomic_write_text
from .store import ChunkStore, _claim, _read_json, pid_alive

# simulate_batch options a campaign sets itself
_RESERVED = ("out_dir", "devices", "on_chunk", "_only_chunks", "progress", "chunk_size", "meta")


class CampaignIncomplete(RuntimeError):
    """Some chunks are missing after every worker stopped: rerun the campaign to compute them."""

    def __init__(self, message: str, missing: list[int]):
        super().__init__(message)
        self.missing = missing


@dataclasses.dataclass(frozen=True)
class Campaign:
    """What defines a campaign: its inputs and its chunk layout (chunk, n_chunks). Picklable."""

    spec: dict
    n: int
    seed: int
    out_dir: str
    base: Any
    options: dict
    chunk: int
    n_chunks: int
    block: int


def plan(spec, n: int, seed: int, *, out_dir: str, base=None, chunk_size: Optional[int] = None,
         block_size: int = 1024, **options) -> Campaign:
    """The campaign of ``mc.run(spec, n, seed, base=base, **options)`` in the store out_dir.

    chunk_size: samples per chunk, the unit of work (default the engine's 16384). The layout uses
    whole blocks of block_size and does not depend on any machine's device count."""
    from .spec import UncertaintySpec

    bad = sorted(k for k in options if k in _RESERVED)
    if bad:
        raise ValueError(f"a campaign sets {bad} itself; pass out_dir= and chunk_size= to plan/run_campaign")
    spec = spec.validate() if isinstance(spec, UncertaintySpec) else UncertaintySpec.from_dict(spec)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    if isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1:
        raise ValueError(f"block_size must be an int >= 1, got {block_size!r}")
    if out_dir is None or not str(out_dir).strip():
        raise ValueError("a campaign needs out_dir: the chunk store its workers share")
    block = min(block_size, n)
    c = DEFAULT_CHUNK if chunk_size is None else chunk_size
    if isinstance(c, bool) or not isinstance(c, int) or c < 1:
        raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}")
    chunk, n_chunks = chunk_layout(n, min(c, n), block)
    assert chunk_layout(n, chunk, block) == (chunk, n_chunks)  # a fixed point: workers rebuild it
    return Campaign(spec=spec.to_dict(), n=n, seed=int(seed), out_dir=os.path.abspath(out_dir), base=base,
                    options={**options, "block_size": block_size}, chunk=chunk, n_chunks=n_chunks, block=block)


def worker_devices(c: Campaign, available: Optional[int] = None) -> int:
    """The most local devices (<= available) that keep the campaign's chunk layout: every
    device's share of a chunk must be a whole number of blocks."""
    available = len(jax.local_devices()) if available is None else available
    for d in range(available, 0, -1):
        if chunk_layout(c.n, c.chunk, c.block * d) == (c.chunk, c.n_chunks):
            return d
    return 1


def _run_kw(c: Campaign, **kw) -> dict:
    return dict(c.options, base=c.base, out_dir=c.out_dir, chunk_size=c.chunk, devices=worker_devices(c), **kw)


def _write_status(path: str, d: dict) -> None:
    _atomic_write_text(path, json.dumps(d, indent=1))


def work(c: Campaign, chunks: Sequence[int], worker: int, status_dir: str) -> dict:
    """A worker: compute ``chunks`` of campaign c into its store (those already there are
    skipped), writing its progress to status_dir/w<worker>.json after each chunk."""
    path = os.path.join(status_dir, f"w{worker}.json")
    sizes = {int(i): min((i + 1) * c.chunk, c.n) - i * c.chunk for i in chunks}
    st = {"worker": worker, "host": socket.gethostname(), "pid": os.getpid(), "state": "starting",
          "chunks": [int(i) for i in chunks], "computed": [], "samples": sum(sizes.values()), "samples_done": 0,
          "rate": None, "eta_s": None, "started": time.time(), "updated": time.time(), "error": None}
    _write_status(path, st)
    t_first = []

    def on_chunk(i, _n):
        now = time.time()
        st["computed"].append(int(i))
        st["samples_done"] += sizes[int(i)]
        if not t_first:  # the first chunk includes compilation: rates count from its end
            t_first.append((now, st["samples_done"]))
        else:
            t0, s0 = t_first[0]
            st["rate"] = (st["samples_done"] - s0) / max(now - t0, 1e-9)
            st["eta_s"] = (st["samples"] - st["samples_done"]) / st["rate"] if st["rate"] > 0 else None
        st["state"], st["updated"] = "running", now
        _write_status(path, st)

    st["state"] = "running"
    _write_status(path, st)
    try:
        did = engine.run(c.spec, c.n, c.seed, **_run_kw(c, progress=False, on_chunk=on_chunk, _only_chunks=list(chunks)))
    except BaseException as e:
        st.update(state="failed", error=f"{type(e).__name__}: {e}", updated=time.time())
        _write_status(path, st)
        raise
    st.update(state="done", updated=time.time(), already_there=did["already_there"], eta_s=0.0)
    _write_status(path, st)
    return {"worker": worker, **did}


def _executor(executor, folder: str, options: Optional[dict]):
    import submitit

    options = dict(options or {})
    if isinstance(executor, str):
        if executor == "local":
            ex = submitit.LocalExecutor(folder=folder)
            options.setdefault("timeout_min", 24 * 60)
        elif executor == "slurm":
            ex = submitit.AutoExecutor(folder=folder, cluster="slurm")
        else:
            raise ValueError(f"executor must be 'local', 'slurm' or a submitit Executor, got {executor!r}")
    elif hasattr(executor, "submit"):
        ex = executor
    else:
        raise ValueError(f"executor must be 'local', 'slurm' or a submitit Executor, got {executor!r}")
    if options:
        ex.update_parameters(**options)
    return ex


def _lock(out_dir: str, workers: int) -> str:
    """Claim out_dir/campaign.json for this launcher; a dead launcher's claim on this host is taken over."""
    path = os.path.join(out_dir, "campaign.json")
    me = {"host": socket.gethostname(), "pid": os.getpid(), "workers": workers, "started": time.time()}
    for _ in range(2):
        if _claim(path, json.dumps(me)):
            return path
        try:
            old = _read_json(path)
        except (FileNotFoundError, json.JSONDecodeError):
            continue
        if old.get("host") == me["host"] and not pid_alive(int(old.get("pid", -1))):
            os.remove(path)  # its launcher died: take over
            continue
        raise RuntimeError(
            f"out_dir {out_dir!r} is held by a campaign launcher (pid {old.get('pid')} on {old.get('host')}, "
            f"{old.get('workers')} workers; {path}); wait for it, or remove that file if no launcher runs")
    raise RuntimeError(f"could not claim {path}")


def _launches(out_dir: str) -> list[str]:
    root = os.path.join(out_dir, "workers")
    if not os.path.isdir(root):
        return []
    return sorted((d for d in os.listdir(root) if d.startswith("launch_")), key=lambda d: int(d.split("_")[1]))


def _workers(folder: str) -> list[dict]:
    ws = []
    for f in sorted(os.listdir(folder)):
        if f.startswith("w") and f.endswith(".json"):
            try:
                ws.append(_read_json(os.path.join(folder, f)))
            except (OSError, json.JSONDecodeError):
                pass
    return sorted(ws, key=lambda w: w["worker"])


def status(out_dir: str) -> dict:
    """The latest launch's workers as they last reported (their w<k>.json files), and totals."""
    launches = _launches(out_dir)
    if not launches:
        return {"launch": None, "workers": [], "samples": 0, "samples_done": 0, "rate": None, "eta_s": None}
    ws = _workers(os.path.join(out_dir, "workers", launches[-1]))
    rates = [w["rate"] for w in ws if w.get("rate") and w.get("state") == "running"]
    total, done = sum(w["samples"] for w in ws), sum(w["samples_done"] for w in ws)
    rate = sum(rates) if rates else None
    return {"launch": launches[-1], "workers": ws, "samples": total, "samples_done": done, "rate": rate,
            "eta_s": (total - done) / rate if rate else None}


def format_status(s: dict) -> str:
    if not s["workers"]:
        return "no campaign workers have reported"
    lines = [f"[campaign] {s['launch']}: {s['samples_done']:,}/{s['samples']:,} samples computed"
             + (f" | {s['rate']:,.0f} samples/s | ETA {_fmt_time(s['eta_s'])}" if s["rate"] else "")]
    for w in s["workers"]:
        rate = f"{w['rate']:,.0f} samples/s, ETA {_fmt_time(w['eta_s'] or 0.0)}" if w.get("rate") else "-"
        lines.append(f"  worker {w['worker']} ({w['host']} pid {w['pid']}): {w['state']}, "
                     f"{len(w['computed'])}/{len(w['chunks'])} chunks, {rate}"
                     + (f" | {w['error']}" if w.get("error") else ""))
    return "\n".join(lines)


def run_campaign(spec, n: int, seed: int, *, out_dir: str, workers: int = 2, executor="local",
                 executor_options: Optional[dict] = None, base=None, chunk_size: Optional[int] = None,
                 progress: Optional[bool] = None, poll_s: float = 1.0, on_submit=None, **options) -> Results:
    """``mc.run(spec, n, seed, base=base, **options)`` computed by ``workers`` submitit jobs into the
    shared store out_dir, then gathered here; the Results are bitwise the single-process run's.

    executor: "local" (worker processes on this machine), "slurm" (one SLURM job per worker, through
      submitit.AutoExecutor), or a configured submitit Executor; executor_options are passed to its
      update_parameters (for SLURM e.g. slurm_partition, timeout_min, gpus_per_node, cpus_per_task,
      mem_gb; the folder for its logs is out_dir/submitit).
    chunk_size: samples per chunk (default: the engine's 16384, reduced so that every worker gets
      at least 4 chunks, when n allows).
    progress: the campaign's progress (samples computed, samples/s over the workers, ETA) on
      stderr; None: on a terminal only. Each worker's own state: ``status(out_dir)`` or
      ``python -m quavjax.mc.campaign status OUT_DIR`` from anywhere that sees the store.
    on_submit: optional callback(jobs, shares) once the workers are submitted (tests kill one).
    Raises CampaignIncomplete (naming the missing chunks and the workers that failed) if chunks
    are missing when every worker stopped: call again with the same arguments, and only the
    missing chunks are computed.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if chunk_size is None:
        chunk_size = max(1, min(DEFAULT_CHUNK, -(-n // (4 * workers)))) if isinstance(n, int) else None
    c = plan(spec, n, seed, out_dir=out_dir, base=base, chunk_size=chunk_size, **options)
    os.makedirs(c.out_dir, exist_ok=True)
    lock = _lock(c.out_dir, workers)
    try:
        # open the store (its manifest is claimed here, so a foreign store is refused before any
        # job starts) and list what is missing: computing nothing reads only the chunk keys
        key = engine.run(c.spec, c.n, c.seed, **_run_kw(c, progress=False, _only_chunks=[]))["key"]
        store = ChunkStore(c.out_dir, key=key, n_chunks=c.n_chunks, config={})
        missing = _missing(c, store)
        if missing:
            _launch_and_wait(c, store, missing, workers, executor, executor_options, progress, poll_s, on_submit)
        res = engine.run(c.spec, c.n, c.seed, **_run_kw(c, progress=False))
        res.metadata["campaign"] = {
            "out_dir": c.out_dir, "chunk": c.chunk, "n_chunks": c.n_chunks,
            "executor": executor if isinstance(executor, str) else type(executor).__name__,
            "launches": [{"launch": name, "workers": [
                {k: w.get(k) for k in ("worker", "host", "pid", "state", "computed", "rate", "error")}
                for w in _workers(os.path.join(c.out_dir, "workers", name))]} for name in _launches(c.out_dir)]}
        return res
    finally:
        try:
            os.remove(lock)
        except OSError:
            pass


def _missing(c: Campaign, store: ChunkStore) -> list[int]:
    """The chunks not in the store with this campaign's key (a foreign one raises)."""
    have = set(store.finished())
    return [i for i in range(c.n_chunks) if i not in have]


def _launch_and_wait(c, store, missing, workers, executor, executor_options, progress, poll_s, on_submit):
    shares = [missing[k::workers] for k in range(workers)]
    shares = [s for s in shares if s]
    launches = _launches(c.out_dir)
    launch = f"launch_{int(launches[-1].split('_')[1]) + 1 if launches else 0}"
    status_dir = os.path.join(c.out_dir, "workers", launch)
    os.makedirs(status_dir, exist_ok=True)
    ex = _executor(executor, os.path.join(c.out_dir, "submitit"), executor_options)
    jobs = [ex.submit(work, c, share, k, status_dir) for k, share in enumerate(shares)]
    if on_submit is not None:
        on_submit(jobs, shares)
    show = progress_enabled(progress)
    total = sum(min((i + 1) * c.chunk, c.n) - i * c.chunk for i in missing)
    last = 0.0
    try:
        while not all(j.done() for j in jobs):
            time.sleep(poll_s)
            if show and (sys.stderr.isatty() or time.time() - last > 30):
                s = status(c.out_dir)
                line = (f"[campaign] {s['samples_done']:,}/{total:,} samples by {len(jobs)} workers"
                        + (f" | {s['rate']:,.0f} samples/s | ETA {_fmt_time(s['eta_s'])}" if s["rate"]
                           else " (compiling)"))
                sys.stderr.write(("\r" + line) if sys.stderr.isatty() else line + "\n")
                sys.stderr.flush()
                last = time.time()
    except KeyboardInterrupt:
        for j in jobs:
            try:
                j.cancel()
            except Exception:
                pass
        raise
    if show and sys.stderr.isatty():
        sys.stderr.write("\n")
    errors = {}
    for k, j in enumerate(jobs):
        try:
            j.result()
        except Exception as e:  # a failed or killed worker: its finished chunks are kept
            errors[k] = f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
            path = os.path.join(status_dir, f"w{k}.json")
            try:  # a killed worker could not say so itself
                w = _read_json(path)
                if w.get("state") != "failed":
                    w.update(state="lost", error=errors[k], updated=time.time())
                    _write_status(path, w)
            except (OSError, json.JSONDecodeError):
                pass
    still = _missing(c, store)
    if still:
        who = "; ".join(f"worker {k}: {v}" for k, v in errors.items()) or "no worker reported an error"
        raise CampaignIncomplete(
            f"campaign in {c.out_dir!r}: {len(still)} of {c.n_chunks} chunks missing ({still[:10]}"
            f"{' ...' if len(still) > 10 else ''}) after every worker stopped ({who}). The finished chunks are "
            "kept: run the same campaign again to compute only the missing ones "
            f"(worker logs: {os.path.join(c.out_dir, 'submitit')})", still)


def _main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m quavjax.mc.campaign", description="a campaign's progress")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("status", help="every worker's state, chunks, samples/s and ETA")
    p.add_argument("out_dir")
    a = ap.parse_args(argv)
    print(format_status(status(a.out_dir)))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main())


__all__ = ["Campaign", "CampaignIncomplete", "format_status", "plan", "run_campaign", "status", "work",
           "worker_devices"]
