"""``simulate_batch``: many closed loops per call, metrics streamed in the scan carry.

Layout of one call:
  host Params batch (N) -> fixed-size chunks (C, a multiple of the device count; the last one
  padded by repeating its last row, so one compiled kernel serves every chunk) -> each chunk
  split into one contiguous share per local device, each share ``device_put`` on its device
  and run by the same single-device program (_run_local: a loop over blocks of block_size
  samples, each block jit(vmap(scan))) -> per-sample metrics, status -> host table.
  Chunk i + 1 is dispatched before chunk i is fetched, so host work overlaps device work.
  Results are bitwise independent of chunk_size and of the device count (for one block_size,
  dtype, XLA version and machine): every block runs the same compiled code. Traces of chosen
  and worst samples are re-run by that same program on their own block (bits checked).

Per sample (quavjax/kernel.py, ``_one_sample``: the loop simulate runs too), the scan carry
holds (k, y, Kahan term, metric carries, status, fail step, the
disturbance carry of quavjax.disturbance's fast path: () when no disturbance is on). In step
k the RK4 first stage evaluates ``sim.signals_and_rate(t_k, y_k)``; the same Signals feed the
metrics (no second evaluation). After a failure the sample's state is frozen at its last good
value and its metric updates stop, so NaN or inf never enters a metric carry.
status: 0 ok, 1 diverged (some |state component| > blowup), 2 non-finite (state or signals),
3 unfinished (integrator="dopri5" only: the block ran out of max_steps);
fail_step: the step index k whose state failed (-1 if none).

integrator="dopri5" replaces the per-sample RK4 scan by one shared-step adaptive solve per
block (quavjax/mc/shared_step.py); dt is then the grid the metrics are sampled on.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import time
import warnings
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import _meta, _xla
from .. import basis as rbf
from .. import controller, plant, sim
from ..params import VECTOR_FIELDS, Params, check_params, field_names
from ..reference import describe
from . import metrics as metrics_mod
from . import shared_step, store
from .. import disturbance as dist_mod
from ..kernel import _one_sample
from .progress import Progress
from .results import Results, TraceParts, param_columns

from .status import STATUS_NAMES
INTEGRATORS = ("rk4", "dopri5")
DEFAULT_CHUNK = 16384

_MODELS = tuple(plant.MODELS)  # intermediary, ideal_attitude, full


_STATIC = ("dt", "n_steps", "model", "law", "metrics", "compensated", "unroll", "block", "integrator", "max_steps",
           "every")


def _blocked(block_fn, block):
    """Apply block_fn (a block of ``block`` samples -> per-sample outputs) to a local batch, one
    block after another (lax.map), so the compiled per-block code does not depend on the chunk
    size or on how many devices share the chunk: that is what makes results bitwise independent
    of both (for the shared-step integrator too: a block's step sequence depends only on it)."""

    def local(params, extras, setup, blowup, tol):
        nloc = jax.tree.leaves(params)[0].shape[0]
        nb = nloc // block
        split = lambda x: x.reshape((nb, block) + x.shape[1:])  # noqa: E731
        pe = jax.tree.map(split, (params, extras))
        out = jax.lax.map(lambda a: block_fn(a[0], a[1], setup, blowup, tol), pe)
        return jax.tree.map(lambda x: x.reshape((nloc,) + x.shape[2:]), out)

    return local


def _block_fn(*, dt, n_steps, model, law, metrics, compensated, unroll, integrator, max_steps, every=None,
              record=None):
    """(params, extras, setup, blowup, (rtol, atol)) of one block -> per-sample output dict
    (and, with ``every``, the records of every sample of the block: traces)."""
    if integrator == "dopri5":
        def adaptive(p, ex, setup, blowup, tol):
            return shared_step.block_solve(p, ex, setup, blowup, tol[0], tol[1], dt=dt, n_steps=n_steps, model=model,
                                           law=law, metrics=metrics, max_steps=max_steps, every=every, record=record)

        return adaptive
    fn = functools.partial(
        _one_sample, dt=dt, n_steps=n_steps, model=model, law=law, metrics=metrics,
        compensated=compensated, unroll=unroll, every=every, record=record,
    )
    return lambda p, ex, setup, blowup, tol: jax.vmap(fn, in_axes=(0, 0, None, None))(p, ex, setup, blowup)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _run_local(params, extras, setup, blowup, tol, *, dt, n_steps, model, law, metrics, compensated, unroll, block,
               integrator, max_steps, every=None):
    """One device's share of a chunk, as a loop over blocks (_blocked). Every device runs this
    same single-device program, dispatched to each device in turn (not one SPMD-partitioned
    program: XLA CPU contracts a*b+c into FMAs within a fusion, so a differently fused program
    rounds differently, and partitioning changed the fusion of the attitude models). With
    ``every``, the blocks' traces are recorded too (the trace re-run of simulate_batch)."""
    record = None if every is None else (lambda sig, y: _trace_record(sig, y, law))
    fn = _block_fn(dt=dt, n_steps=n_steps, model=model, law=law, metrics=metrics, compensated=compensated,
                   unroll=unroll, integrator=integrator, max_steps=max_steps, every=every, record=record)
    return _blocked(fn, block)(params, extras, setup, blowup, tol)


def _tilt(a):
    """Angle of the realised input acceleration from the vertical (as metrics.MaxTilt)."""
    return jnp.arccos(jnp.clip(a[2] / jnp.sqrt(jnp.maximum(jnp.sum(a * a), 1e-30)), -1.0, 1.0))


def _trace_record(sig, y, law):
    return {
        "e1_norm": jnp.sqrt(jnp.sum(sig.e1 * sig.e1)),
        "e1": sig.e1,
        "p": y.p,
        "U_norm": jnp.sqrt(jnp.sum(sig.U * sig.U)),
        "Uz": sig.U[2],
        "thrust": sig.thrust,
        "tilt": _tilt(sig.accel_in),
        "adapt": sig.adapt_norm,
        "nn_term": sig.nn_term,
        "L2": sig.L2,
    }


# --- host side -------------------------------------------------------------------------------


def _host_batch(params_batch) -> tuple[dict[str, np.ndarray], int]:
    """Params batch -> dict of host arrays with the sample axis; unbatched leaves broadcast."""
    if not isinstance(params_batch, Params):
        raise ValueError(f"params_batch must be a quavjax Params batch, got {type(params_batch).__name__}")
    raw = {f: np.asarray(getattr(params_batch, f)) for f in field_names()}
    n = None
    for f, v in raw.items():
        unbatched = (3,) if f in VECTOR_FIELDS else ()
        if v.shape != unbatched:
            if v.ndim == 0 or (f in VECTOR_FIELDS and v.shape[1:] != (3,)) or (f not in VECTOR_FIELDS and v.ndim != 1):
                raise ValueError(
                    f"params_batch.{f} must have shape (N,{' 3' if f in VECTOR_FIELDS else ''}), got {v.shape}"
                )
            if n is None:
                n = v.shape[0]
            elif v.shape[0] != n:
                raise ValueError(f"params_batch.{f} has {v.shape[0]} samples, other fields have {n}")
    if n is None:
        raise ValueError("params_batch has no sample axis (use params.broadcast_batch(p, n) or mc.sample)")
    out = {}
    for f, v in raw.items():
        target = (n, 3) if f in VECTOR_FIELDS else (n,)
        out[f] = np.broadcast_to(v, target) if v.shape != target else v
    return out, int(n)


def _host_extras(extras, n):
    if extras is None:
        return None
    leaves = jax.tree.leaves(extras)
    for x in leaves:
        if np.ndim(x) == 0 or np.shape(x)[0] != n:
            raise ValueError(f"extras: every leaf needs the sample axis of length {n}, got shape {np.shape(x)}")
    return jax.tree.map(np.asarray, extras)


def chunk_layout(n: int, chunk_size: int, unit: int) -> tuple[int, int]:
    """(chunk, n_chunks): balanced chunks, as many as chunk_size asks for, each a whole number of
    units (block_size x devices), so padding stays below one unit per chunk."""
    n_chunks = -(-n // chunk_size)
    chunk = -(-(-(-n // n_chunks)) // unit) * unit
    return chunk, -(-n // chunk)


def _take(tree, idx):
    return jax.tree.map(lambda x: x[idx], tree)


def _local_devices(devices):
    if devices is None:
        return list(jax.local_devices())
    if isinstance(devices, int):
        all_dev = jax.local_devices()
        if not 1 <= devices <= len(all_dev):
            raise ValueError(f"devices must be between 1 and {len(all_dev)} (local devices), got {devices}")
        return list(all_dev[:devices])
    devices = list(devices)
    if not devices:
        raise ValueError("devices must be None, an int >= 1 or a non-empty list of jax devices")
    return devices


def _hash_arrays(h, tree):
    for x in jax.tree.leaves(tree):
        a = np.ascontiguousarray(np.asarray(x))
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())


def _json_safe(x):
    return json.loads(json.dumps(x, default=lambda o: repr(o)))


def _trace_every(n_steps, trace_every):
    if trace_every is None:
        want = max(1, math.ceil(n_steps / 2000))
        for e in range(want, n_steps + 1):
            if n_steps % e == 0:
                return e
    if isinstance(trace_every, bool) or not isinstance(trace_every, int) or trace_every < 1 or n_steps % trace_every:
        raise ValueError(f"trace_every must be an int >= 1 dividing the step count {n_steps}, got {trace_every!r}")
    return trace_every


def simulate_batch(
    params_batch: Params,
    *,
    t_final: float = 20.0,
    dt: float = 1e-3,
    model: str = "intermediary",
    law: str = "scalar",
    reference=None,
    basis: Optional[rbf.Basis] = None,
    psi_star=0.0,
    disturbance="auto",
    metrics="default",
    chunk_size: Optional[int] = None,
    save_traces=0,
    trace_every: Optional[int] = None,
    worst_traces: int = 0,
    worst_by: str = "max_e1_after",
    extras=None,
    out_dir: Optional[str] = None,
    progress: Optional[bool] = None,
    devices=None,
    blowup: float = 1e6,
    compensated: bool = False,
    unroll: int = 1,
    block_size: int = 1024,
    integrator: str = "rk4",
    rtol: float = 1e-6,
    atol: Optional[float] = None,
    max_steps: int = 100_000,
    meta: Optional[dict] = None,
    on_chunk=None,
    _only_chunks=None,
) -> Results:
    """Run every sample of a Params batch (leading axis N), streaming metrics.

    t_final, dt, model, law, reference, basis, psi_star, compensated: as ``quavjax.simulate``.
    disturbance: "auto" (default: gusts / noise / delay compiled in iff some sample sets a field of
        theirs, decided on the concrete batch), None (off), or what ``sim.make_setup`` accepts.
    metrics: "default" (``metrics.default_metrics()``) or a list of Metric objects / names.
    chunk_size: the most samples per compiled call (default 16384); the run uses
      ceil(N / chunk_size) equal chunks, each rounded up to a multiple of block_size x devices
      (the last chunk is padded by repeating its last sample). Memory is bounded by it, not by N.
    save_traces: int m (m evenly spaced samples) or a list of sample indices whose decimated
      traces (every ``trace_every`` steps; default: at most ~2000 points) are kept, re-run after
      the table by the table's own block program on their own block, so their status, fail step
      and metrics are the table's bit for bit (checked: ``traces["reproduces_table"]``, and a
      warning if not):
      t, ||e1||, e1, p, ||U||, Uz, thrust, tilt (of the realised input), psi_hat (or ||W||), NN
      term, L2.
    worst_traces, worst_by: also keep the traces of the k worst samples (failed ones first,
      then the largest ``worst_by``), re-run the same way.
      Trace memory: the M traced samples are re-run in parts of at most C = chunk size traces
      (consecutive rows, each table block re-run once per part), so the re-run holds one part
      (C x T records of ~14 values, T = n_steps / trace_every + 1: about 0.2 MB per trace at
      T = 2001 in float64) plus one block's records; without out_dir the M returned traces are
      in memory too; with out_dir each part is written to out_dir/traces_*.npz and dropped, and
      ``Results.traces`` is a ``TraceParts`` that reads them on access (``tr[k]`` holds column
      k of all M traces, ``tr.iter_parts()`` one part at a time). Parts are bitwise the
      one-part run's; a rerun loads them instead of re-running.
    extras: an optional pytree with the sample axis on every leaf, passed to metrics as ctx.extras.
    out_dir: stream each finished chunk atomically to out_dir/chunk_*.npz (each with the run
      key); a rerun with the same inputs resumes (finished chunks are loaded, not recomputed);
      a chunk of another run is refused (ValueError), one without a key recomputed. Two
      processes may compute the same run into one out_dir (quavjax/mc/store.py).
    progress: a progress line over chunks on stderr (samples/s, sample-steps/s, ETA): None (the
      default) when stderr is a terminal, True always (at most ~20 lines into a file), False never.
    devices: None (all local devices), an int (the first n) or a list of devices; each chunk is
      split into one contiguous share per device, all run by the same single-device program.
    blowup: a sample whose |state component| exceeds this is flagged diverged (status 1).
    block_size: samples per compiled block (each device runs its share of a chunk as a loop over
      blocks of this size); results are bitwise independent of chunk_size and of the device
      count for a given block_size (and dtype, flags and machine). Capped at N.
    unroll: lax.scan unroll factor. meta: JSON-able dict stored in the metadata (seed, spec...).
    integrator: "rk4" (fixed step dt, the default) or "dopri5": Dormand-Prince 5(4) with one
      adaptive step per block of block_size samples (error <= rtol |y| + atol per state
      component, max over the block's live samples; atol defaults to rtol); dt is then the grid
      of the metrics (states from the dense output), max_steps the most steps (accepted +
      rejected) per block, and the table gains the block's n_accepted / n_rejected counts.
      Not with sensor noise (a piecewise-constant random input defeats step control); gusts and
      the measurement delay are fine.
    on_chunk: optional callback(chunk_index, n_chunks) after each finished chunk.

    (``_only_chunks``: a campaign worker's share, quavjax/mc/campaign.py: compute only these chunk
    indices into out_dir, skip those already there, assemble nothing; returns a dict of what it did.)
    """
    t_start = time.perf_counter()
    _xla.warn_if_unconfigured()
    sim.check_choice("model", model, _MODELS)
    sim.check_choice("law", law, controller.LAWS)
    n_steps = sim.steps_for(t_final, dt)
    dt = float(dt)
    metric_objs = metrics_mod.resolve(metrics)
    if not (isinstance(blowup, (int, float)) and not isinstance(blowup, bool) and blowup > 0):
        raise ValueError(f"blowup must be a number > 0, got {blowup!r}")
    if isinstance(unroll, bool) or not isinstance(unroll, int) or unroll < 1:
        raise ValueError(f"unroll must be an int >= 1, got {unroll!r}")
    sim.check_choice("integrator", integrator, INTEGRATORS)
    atol = rtol if atol is None else atol
    for name, val in (("rtol", rtol), ("atol", atol)):
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not (math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {val!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    sim.check_integrator_options(integrator, compensated=compensated)
    # shapes, an empty batch, every value in its field's range (quavjax.params.RANGES; the full
    # model's rules and the disturbance fields included); a NaN in a field every loop reads is
    # flagged per sample (status non-finite), not refused
    check_params(params_batch, where="params_batch", batched=True, model=model, dt=dt)
    host, n = _host_batch(params_batch)
    host_ex = _host_extras(extras, n)
    devs = _local_devices(devices)
    n_dev = len(devs)
    if chunk_size is None:
        chunk = min(n, DEFAULT_CHUNK)
    else:
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
            raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}")
        chunk = int(chunk_size)
    if isinstance(block_size, bool) or not isinstance(block_size, (int, np.integer)) or block_size < 1:
        raise ValueError(f"block_size must be an int >= 1, got {block_size!r}")
    block = int(min(block_size, n))  # no block larger than the batch
    chunk, n_chunks = chunk_layout(n, chunk, block * n_dev)
    trace_idx = _trace_indices(save_traces, n)
    if isinstance(worst_traces, bool) or not isinstance(worst_traces, int) or worst_traces < 0:
        raise ValueError(f"worst_traces must be an int >= 0, got {worst_traces!r}")
    every = _trace_every(n_steps, trace_every) if (len(trace_idx) or worst_traces) else None

    dtype = jnp.result_type(float)
    if isinstance(disturbance, str) and disturbance == "auto":
        disturbance = dist_mod.spec_for(params_batch, dt)
    setup = sim.make_setup(reference, basis, psi_star, disturbance)
    sim.check_integrator_options(integrator, noise=setup.disturbance is not None and setup.disturbance.noise)
    # per device: the replicated inputs, and its share of every chunk (contiguous rows)
    dev_args = [jax.device_put((setup, jnp.asarray(blowup, dtype), jnp.asarray([rtol, atol], dtype)), d) for d in devs]
    share = chunk // n_dev
    static = dict(dt=dt, n_steps=n_steps, model=model, law=law, metrics=metric_objs,
                  compensated=bool(compensated), unroll=unroll, integrator=integrator, max_steps=max_steps)
    local_static = dict(static, block=block)

    config = {
        "n": n, "t_final": float(t_final), "dt": dt, "n_steps": n_steps, "model": model, "law": law,
        "reference": _json_safe(describe(setup.reference)),
        "basis": {"size": setup.basis.size, "width": float(np.asarray(setup.basis.width))},
        "psi_star": float(np.asarray(psi_star)), "disturbance": repr(disturbance),
        "metrics": [repr(m) for m in metric_objs], "chunk_size": chunk, "n_chunks": n_chunks,
        "blowup": float(blowup), "compensated": bool(compensated), "unroll": unroll, "block_size": block,
        "dtype": np.dtype(dtype).name, "integrator": integrator,
    }
    if integrator == "dopri5":
        config.update({"rtol": float(rtol), "atol": float(atol), "max_steps": max_steps, "metric_dt": dt})

    def rows_inputs(idx, device):
        p = Params(**{f: np.asarray(v[idx], dtype=dtype) for f, v in host.items()})
        ex = None if host_ex is None else jax.tree.map(lambda x: np.asarray(x[idx]), host_ex)
        return jax.device_put((p, ex), device)

    def launch(i):
        lo, hi = i * chunk, min((i + 1) * chunk, n)
        idx = np.minimum(np.arange(lo, lo + chunk), hi - 1)  # pad by repeating the last row
        outs = [_run_local(*rows_inputs(idx[d * share:(d + 1) * share], dev), *dev_args[d], **local_static)
                for d, dev in enumerate(devs)]  # dispatched asynchronously: the devices run together
        return outs, lo, hi

    names = _output_names(host, host_ex, dev_args[0][0], dev_args[0][1], dtype, static)
    if integrator == "dopri5":
        names += ["n_accepted", "n_rejected"]

    # resume
    st = None
    done: dict[int, dict[str, np.ndarray]] = {}
    if out_dir is not None:
        h = hashlib.sha256(json.dumps({k: v for k, v in config.items() if k != "n_chunks"}, sort_keys=True).encode())
        _hash_arrays(h, host)
        _hash_arrays(h, host_ex)
        _hash_arrays(h, setup)
        st = store.ChunkStore(out_dir, key=h.hexdigest(), n_chunks=n_chunks, config=_json_safe(config))
        if _only_chunks is None:
            done = st.load_finished()
    if _only_chunks is not None:  # a campaign worker: its chunks only, into the shared store
        if st is None:
            raise ValueError("_only_chunks needs out_dir (the campaign's shared store)")
        share_of = [int(i) for i in _only_chunks]
        bad = [i for i in share_of if not 0 <= i < n_chunks]
        if bad:
            raise ValueError(f"chunk indices {bad} are outside this run's 0..{n_chunks - 1}")
        there = set(st.finished())
        todo = [i for i in share_of if i not in there]
        bar = Progress(sum(min((i + 1) * chunk, n) - i * chunk for i in todo), len(todo), n_steps, enabled=progress)
        pending = launch(todo[0]) if todo else None
        for j, i in enumerate(todo):
            out, lo, hi = pending
            pending = launch(todo[j + 1]) if j + 1 < len(todo) else None
            cols = {k: np.concatenate([np.asarray(o[k]) for o in out])[: hi - lo] for k in names}
            (bar.warm if j == 0 else bar.update)(hi - lo)
            st.write(i, {**cols, "sample_index": np.arange(lo, hi, dtype=np.int64)})
            if on_chunk is not None:
                on_chunk(i, n_chunks)
        bar.close()
        return {"computed": todo, "already_there": [i for i in share_of if i in there], "n_chunks": n_chunks,
                "chunk": chunk, "key": st.key, "wall_s": time.perf_counter() - t_start}

    todo = [i for i in range(n_chunks) if i not in done]
    bar = Progress(n, n_chunks, n_steps, enabled=progress)
    bar.skip(sum(min((i + 1) * chunk, n) - i * chunk for i in done), len(done))
    out_cols: Optional[dict[str, np.ndarray]] = None

    def put(cols, lo, hi):
        nonlocal out_cols
        if out_cols is None:
            out_cols = {k: np.empty((n,) + np.shape(v)[1:], dtype=np.asarray(v).dtype) for k, v in cols.items()}
        for k, v in cols.items():
            out_cols[k][lo:hi] = v[: hi - lo]

    for i, cols in done.items():
        missing = [k for k in names if k not in cols]
        if missing:
            raise ValueError(f"out_dir chunk {i} lacks columns {missing}; delete {out_dir!r} to start over")
        rows = cols.get("sample_index")
        if rows is not None and not np.array_equal(rows, np.arange(i * chunk, min((i + 1) * chunk, n))):
            raise ValueError(f"out_dir file {st.path(i)!r} holds the rows of another chunk (sample_index "
                             f"{int(rows[0]) if rows.size else '-'}..); delete it to recompute it")
        put({k: cols[k] for k in names}, i * chunk, min((i + 1) * chunk, n))

    t_first = None
    computed_samples = 0
    t_after_first = None
    # the first chunk runs alone (compile + one chunk, timed); then chunk i + 1 is dispatched
    # before chunk i is fetched
    pending = launch(todo[0]) if todo else None
    for j, i in enumerate(todo):
        out, lo, hi = pending
        if j == 0:
            jax.block_until_ready(out)
        pending = launch(todo[j + 1]) if j + 1 < len(todo) else None
        cols = {k: np.concatenate([np.asarray(o[k]) for o in out])[: hi - lo] for k in names}
        now = time.perf_counter()
        if t_first is None:
            t_first = now - t_start
            t_after_first = now
            bar.warm(hi - lo)
        else:
            computed_samples += hi - lo
            bar.update(hi - lo)
        if st is not None:
            st.write(i, {**cols, "sample_index": np.arange(lo, hi, dtype=np.int64)})
        put(cols, lo, hi)
        if on_chunk is not None:
            on_chunk(i, n_chunks)
    bar.close()
    t_end = time.perf_counter()

    table = param_columns(host, dtype)
    table["sample_index"] = np.arange(n, dtype=np.int64)
    assert out_cols is not None
    status = out_cols.pop("status").astype(np.int8)
    fail_step = out_cols.pop("fail_step").astype(np.int32)
    table.update(out_cols)
    table["status"] = status
    table["fail_step"] = fail_step
    table["fail_time"] = np.where(fail_step >= 0, fail_step * dt, np.nan)

    # traces (chosen samples, then the worst ones)
    traces = None
    worst_idx = _worst_indices(table, worst_by, worst_traces) if worst_traces else np.zeros(0, np.int64)
    all_idx = np.concatenate([trace_idx, worst_idx]).astype(np.int64)
    if len(all_idx):
        traces = _collect_traces(all_idx, len(trace_idx), lambda rows: rows_inputs(rows, devs[0]), chunk, block, n,
                                 table, static=local_static, every=every, dev_args=dev_args[0], st=st)

    steady = (computed_samples * n_steps / (t_end - t_after_first)) if computed_samples and t_end > t_after_first else None
    metadata = {
        "config": config,
        "devices": [str(d) for d in devs],
        "n_devices": n_dev,
        "columns": {"metrics": [k for k in names if k not in ("status", "fail_step", "n_accepted", "n_rejected")], "params": [k for k in param_columns(_take(host, slice(0, 1)), dtype)]},
        "status_codes": STATUS_NAMES,
        "units": metrics_mod.UNITS,
        "settle_time": _settle_meta(metric_objs, t_final),
        "timing": {
            "wall_s": t_end - t_start,
            "first_chunk_s": t_first,
            "chunks_computed": len(todo),
            "chunks_loaded": len(done),
            "steady_sample_steps_per_s": steady,
        },
        "versions": _meta.versions(),
        "xla": _xla.status(),
        "git": _meta.git_revision(),
        "meta": _json_safe(meta or {}),
    }
    if st is not None:
        metadata["out_dir"] = os.path.abspath(out_dir)
    res = Results(table=table, traces=traces, metadata=metadata)
    if st is not None:
        res.to_npz(os.path.join(out_dir, "results.npz"))
        res.to_parquet(os.path.join(out_dir, "results.parquet"), traces=False)  # traces: to_npz wrote them
    return res


_NAMES: dict = {}  # _output_names by the shapes and static settings it depends on


def _shapes(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((np.shape(x), jnp.result_type(x).str) for x in leaves)


def _output_names(host, host_ex, setup, blowup, dtype, static) -> list[str]:
    """Output columns in the metrics' declaration order (jit returns dicts sorted by key).
    Tracing the per-sample loop for them costs ~0.2 s: kept per shapes and static settings."""
    static = {k: v for k, v in static.items() if k not in ("integrator", "max_steps")}
    try:
        key = (tuple((f, np.shape(v)[1:]) for f, v in host.items()), _shapes(host_ex), _shapes(setup),
               _shapes(blowup), np.dtype(dtype).str, tuple(sorted(static.items())))
        hash(key)
    except TypeError:  # an unhashable metric or reference: no cache
        key = None
    if key is not None and key in _NAMES:
        return list(_NAMES[key])
    p1 = Params(**{f: jax.ShapeDtypeStruct(np.shape(v)[1:], dtype) for f, v in host.items()})
    ex1 = None if host_ex is None else jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x)[1:], x.dtype), host_ex)
    names = []

    def f(p, ex):
        out = _one_sample(p, ex, setup, blowup, **static)
        names.extend(out)
        return out

    jax.eval_shape(f, p1, ex1)
    if key is not None:
        _NAMES[key] = tuple(names)
    return names


def _settle_meta(metric_objs, t_final):
    for m in metric_objs:
        if isinstance(m, metrics_mod.MaxE1After):
            return 0.5 * float(t_final) if m.settle_time is None else float(m.settle_time)
    return None


def _trace_indices(save_traces, n) -> np.ndarray:
    if isinstance(save_traces, bool):
        raise ValueError(f"save_traces must be an int >= 0 or a list of sample indices, got {save_traces!r}")
    if isinstance(save_traces, (int, np.integer)):
        m = int(save_traces)
        if m < 0:
            raise ValueError(f"save_traces must be >= 0, got {m}")
        m = min(m, n)
        return np.unique(np.round(np.linspace(0, n - 1, m)).astype(np.int64)) if m else np.zeros(0, np.int64)
    idx = np.asarray(list(save_traces), dtype=np.int64)
    if idx.ndim != 1 or (idx.size and (idx.min() < 0 or idx.max() >= n)):
        raise ValueError(f"save_traces indices must lie in [0, {n - 1}], got {list(save_traces)[:10]}")
    return idx


def _worst_indices(table, by, k) -> np.ndarray:
    if by not in table:
        raise ValueError(f"worst_by must be a metric column, one of {sorted(table)}; got {by!r}")
    n = len(table["status"])
    failed = table["status"] != 0
    val = np.asarray(table[by], dtype=np.float64)
    # failed first (earliest failure first), then ok samples by descending value (NaN last)
    key_fail = np.where(failed, table["fail_step"].astype(np.float64), np.inf)
    key_val = np.where(failed | ~np.isfinite(val), np.inf, -val)
    order = np.lexsort((np.arange(n), key_val, key_fail))
    return order[: min(k, n)].astype(np.int64)


def _trace_part(idx, rows_inputs, chunk, block, n, table, *, static, every, dev_args):
    """Traces of the samples idx (one part), re-run by the table pass's own block function on the
    table pass's block layout (the block of ``block`` rows holding each sample, padded as its
    chunk was; each block once), so statuses, fail steps and metrics agree with the table bit
    for bit (checked: reproduces_table). Held: the part's traces and one block's records."""
    m = len(idx)
    n_rec = static["n_steps"] // every + 1
    recs, status, fstep = None, np.zeros(m, np.int8), np.zeros(m, np.int32)
    same = np.ones(m, bool)
    by_block: dict[tuple[int, int], list[int]] = {}
    for j, s in enumerate(idx):
        by_block.setdefault((int(s) // chunk, (int(s) % chunk) // block), []).append(j)
    for (i, b), js in sorted(by_block.items()):
        lo, hi = i * chunk, min((i + 1) * chunk, n)
        rows = np.minimum(np.arange(lo + b * block, lo + (b + 1) * block), hi - 1)
        out, rec = _run_local(*rows_inputs(rows), *dev_args, every=every, **static)
        out = jax.tree.map(np.asarray, out)
        rec = jax.tree.map(np.asarray, rec)
        if recs is None:
            recs = {k: np.empty((m, n_rec) + v.shape[2:], v.dtype) for k, v in rec.items()}
        for j in js:
            r = int(idx[j]) - lo - b * block
            for k in recs:
                recs[k][j] = rec[k][r]
            status[j], fstep[j] = out["status"][r], out["fail_step"][r]
            for k, v in out.items():
                if k in table and not np.array_equal(np.asarray(table[k][idx[j]]), v[r], equal_nan=True):
                    same[j] = False
        del out, rec
    ks = np.arange(n_rec) * every
    after = (status[:, None] != 0) & (ks[None, :] >= fstep[:, None])  # frozen after a failure: NaN
    for k, v in recs.items():
        mask = after.reshape(after.shape + (1,) * (v.ndim - 2))
        recs[k] = np.where(mask, np.nan, v).astype(v.dtype)
    return {"status": status, "fail_step": fstep, "reproduces_table": same, **recs}


_PART_SMALL = ("status", "fail_step", "reproduces_table")


def _collect_traces(idx, n_chosen, rows_inputs, chunk, block, n, table, *, static, every, dev_args, st=None):
    """Traces of the samples idx (chosen, then worst), in parts of at most ``chunk`` traces
    (consecutive rows of idx): each part is re-run (_trace_part) and copied into the returned
    arrays, or, with a store st (out_dir), written to its own part file and dropped, the result
    then reading them on access (results.TraceParts). Memory held by the re-run: one part (at
    most chunk traces) and one block's records; without out_dir, plus the returned traces.
    Parts already in st for this run and selection are loaded, not re-run (resume)."""
    m = len(idx)
    n_rec = static["n_steps"] // every + 1
    ks = np.arange(n_rec) * every
    small = {"t": (ks * static["dt"]).astype(np.float64), "sample_index": idx,
             "selected_by": np.array(["chosen"] * n_chosen + ["worst"] * (m - n_chosen)),
             "status": np.zeros(m, np.int8), "fail_step": np.zeros(m, np.int32),
             "reproduces_table": np.ones(m, bool)}
    trace_key = None
    if st is not None:
        h = hashlib.sha256(f"{st.key} every={every} n_chosen={n_chosen}".encode())
        h.update(np.ascontiguousarray(idx, dtype=np.int64).tobytes())
        trace_key = h.hexdigest()
    big, specs, paths = {}, {}, []
    for c, j0 in enumerate(range(0, m, chunk)):
        j1 = min(j0 + chunk, m)
        part = None if st is None else st.load_trace_part(trace_key, c)
        if part is None or any(k not in part or len(part[k]) != j1 - j0 for k in _PART_SMALL):
            part = _trace_part(idx[j0:j1], rows_inputs, chunk, block, n, table, static=static, every=every,
                               dev_args=dev_args)
            if st is not None:
                st.write_trace_part(trace_key, c, part)
        if st is not None:
            paths.append(st.trace_path(trace_key, c))
        for k in _PART_SMALL:
            small[k][j0:j1] = part[k]
        for k, v in part.items():
            if k in _PART_SMALL:
                continue
            specs[k] = ((m,) + v.shape[1:], v.dtype)
            if st is None:
                if k not in big:
                    big[k] = np.empty((m,) + v.shape[1:], v.dtype)
                big[k][j0:j1] = v
        del part
    bad = np.flatnonzero(~small["reproduces_table"])
    if bad.size:
        warnings.warn(f"simulate_batch: the trace re-run of {len(set(idx[bad].tolist()))} sample(s) did not "
                      f"reproduce the table bit for bit (first: sample {int(idx[bad[0]])}); this "
                      "process's XLA settings give non-repeatable results", RuntimeWarning, stacklevel=3)
    if st is not None:
        return TraceParts(small, paths, specs, run_key=st.key, trace_key=trace_key)
    return {**small, **big}


def run(spec, n: Optional[int], seed: int, *, base: Optional[Params] = None, **kw) -> Results:
    """sample(spec, n, seed, base) then simulate_batch; the spec and seed go into the metadata."""
    from .sampling import sample
    from .spec import UncertaintySpec

    spec = spec.validate() if isinstance(spec, UncertaintySpec) else UncertaintySpec.from_dict(spec)
    batch = sample(spec, n, seed, base, reference=kw.get("reference"))
    meta = dict(kw.pop("meta", None) or {})
    meta.update({"seed": int(seed), "spec": spec.to_dict(), "design": spec.design})
    return simulate_batch(batch, meta=meta, **kw)
