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
metrics (no second evaluation). After a failure the sample's metric updates stop, so NaN or inf
never enters a metric carry; its state is not held (nothing reads it: its trace records are NaN
from the fail step on).
status: 0 ok, 1 diverged (some |state component| > blowup), 2 non-finite (state or signals),
3 unfinished (integrator="dopri5" only: the block ran out of max_steps);
fail_step: the step index k whose state failed (-1 if none).

integrator="dopri5" replaces the per-sample RK4 scan by one shared-step adaptive solve per
block (quavjax/kernel.py, the shared-step solver); dt is then the grid the metrics are sampled on.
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
from .. import sim
from ..params import VECTOR_FIELDS, Params, check_params, field_names
from ..reference import describe
from . import metrics as metrics_mod
from .. import disturbance as dist_mod
from ..kernel import _one_sample, block_fn
from . import grouping
from ..options import FLAT, ClosedLoop, Dopri5, Output, flat_keywords, from_flat
from ..runner import Runner
from .results import Results, TraceParts, param_columns

from .status import STATUS_NAMES

_STATIC = ("dt", "n_steps", "model", "law", "metrics", "compensated", "unroll", "block", "integrator", "max_steps",
           "every")


MIN_BLOCKS = 3  # the block loop reads arrays of at least this many blocks (see _blocked)


def _blocked(fn, block, *, records=False):
    """Apply fn (kernel.block_fn's function: a block of ``block`` samples -> per-sample outputs,
    or with ``records`` the pair (outputs, trace records))
    to a local batch, one block after another (a loop), so the compiled per-block code does not
    depend on the chunk size or on how many devices share the chunk: that is what makes results
    bitwise independent of both (for the shared-step integrator too: a block's step sequence
    depends only on it), and what lets a trace re-run of one block reproduce the table.

    XLA would otherwise compile a loop over one or two blocks differently from one over three or
    more: it inlines a loop it knows runs once, and LLVM specialises the reads of the block's
    inputs (a dynamic slice, clamped to the block count) when the count is 2, which changed how
    the full model's fusions were vectorised and rounded (13 of 128 samples changed). So the loop's
    inputs are padded to MIN_BLOCKS blocks (rows that are never run) and its trip count is hidden
    from XLA (an optimization barrier): one, two or many blocks give the same bits."""

    def local(params, extras, setup, blowup, tol):
        nloc = jax.tree.leaves(params)[0].shape[0]
        nb = nloc // block
        split = lambda x: x.reshape((nb, block) + x.shape[1:])  # noqa: E731
        pe = jax.tree.map(split, (params, extras))
        nbp = max(nb, MIN_BLOCKS)
        if nbp > nb:
            pe = jax.tree.map(lambda x: jnp.concatenate([x, jnp.broadcast_to(x[-1:], (nbp - nb,) + x.shape[1:])]), pe)
        n_iter = jax.lax.optimization_barrier(jnp.int32(nb))
        shapes = jax.eval_shape(lambda a: fn(a[0], a[1], setup, blowup, tol), jax.tree.map(lambda x: x[0], pe))
        rows = lambda tree, r: jax.tree.map(lambda s: jnp.zeros((r,) + s.shape, s.dtype), tree)  # noqa: E731
        # the table's columns in buffers of nbp blocks too (their writes compiled as for any count);
        # trace records in nb: they are large, and no table value depends on how they are written
        bufs = (rows(shapes[0], nbp), rows(shapes[1], nb)) if records else rows(shapes, nbp)

        def body(i, bufs):
            a = jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, keepdims=False), pe)
            o = fn(a[0], a[1], setup, blowup, tol)
            return jax.tree.map(lambda b, v: jax.lax.dynamic_update_index_in_dim(b, v, i, 0), bufs, o)

        out = jax.lax.fori_loop(jnp.int32(0), n_iter, body, bufs)
        return jax.tree.map(lambda x: x[:nb].reshape((nloc,) + x.shape[2:]), out)

    return local


@functools.partial(jax.jit, static_argnames=_STATIC)
def _run_local(params, extras, setup, blowup, tol, *, dt, n_steps, model, law, metrics, compensated, unroll, block,
               integrator, max_steps, every=None):
    """One device's share of a chunk, as a loop over blocks (_blocked). Every device runs this
    same single-device program, dispatched to each device in turn (not one SPMD-partitioned
    program: XLA CPU contracts a*b+c into FMAs within a fusion, so a differently fused program
    rounds differently, and partitioning changed the fusion of the attitude models). With
    ``every``, the blocks' traces are recorded too (the trace re-run of simulate_batch)."""
    record = None if every is None else (lambda sig, y: _trace_record(sig, y, law))
    fn = block_fn(dt=dt, n_steps=n_steps, model=model, law=law, metrics=metrics, compensated=compensated,
                  unroll=unroll, integrator=integrator, max_steps=max_steps, every=every, record=record)
    return _blocked(fn, block, records=every is not None)(params, extras, setup, blowup, tol)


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


def _take(tree, idx):
    return jax.tree.map(lambda x: x[idx], tree)


def _hash_arrays(h, tree):
    for x in jax.tree.leaves(tree):
        a = np.ascontiguousarray(np.asarray(x))
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())


def _trace_every(n_steps, trace_every):
    if trace_every is None:
        want = max(1, math.ceil(n_steps / 2000))
        for e in range(want, n_steps + 1):
            if n_steps % e == 0:
                return e
    if isinstance(trace_every, bool) or not isinstance(trace_every, int) or trace_every < 1 or n_steps % trace_every:
        raise ValueError(f"trace_every must be an int >= 1 dividing the step count {n_steps}, got {trace_every!r}")
    return trace_every


@flat_keywords(FLAT)
def simulate_batch(
    params_batch: Params,
    loop: Optional[ClosedLoop] = None,
    solver=None,
    *,
    t_final: float = 20.0,
    output: Optional[Output] = None,
    runner: Optional[Runner] = None,
    extras=None,
    meta: Optional[dict] = None,
    _only_chunks=None,
    **flat,
) -> Results:
    """Run every sample of a Params batch (leading axis N), streaming metrics.

    loop: a ``quavjax.ClosedLoop`` (model, law, reference, basis, psi_star, disturbance; default
      the paper's). ``disturbance="auto"`` (its default) compiles gusts / noise / delay in iff
      some sample sets a field of theirs, decided on the concrete batch.
    solver: ``quavjax.RK4(dt)`` (the default, dt = 1e-3) or ``quavjax.Dopri5(dt, rtol, atol,
      max_steps)``: one adaptive step per block of block_size samples, dt the grid of the
      metrics; the table then gains the block's n_accepted / n_rejected counts. Not with sensor
      noise (a piecewise-constant random input defeats step control); gusts and delay are fine.
    t_final: the horizon [s], a whole number of steps dt.
    output: a ``quavjax.Output``: the metrics, the divergence threshold (blowup), the traces kept.
      Traces (every ``trace_every`` steps): t, ||e1||, e1, p, ||U||, Uz, thrust, tilt (of the
      realised input), psi_hat (or ||W||), NN term, L2 of the chosen samples (save_traces) and
      of the worst ones (worst_traces, worst_by: failed first, then the largest worst_by),
      re-run after the table by the table's own block program on their own block, so their
      status, fail step and metrics are the table's bit for bit (checked:
      ``traces["reproduces_table"]``, and a warning if not). Trace memory: the M traced samples
      are re-run in parts of at most C = chunk size traces, so the re-run holds one part (C x T
      records of ~14 values, T = n_steps / trace_every + 1: about 0.2 MB per trace at T = 2001
      in float64) plus one block's records; without out_dir the M returned traces are in memory
      too; with out_dir each part is written to out_dir/traces_*.npz and dropped, and
      ``Results.traces`` is a ``TraceParts`` that reads them on access. A rerun loads them.
    runner: a ``quavjax.Runner``: chunk_size, block_size, devices, out_dir (stream and resume),
      progress, on_chunk. Nothing in it changes a result (bitwise, for one block_size).
    extras: an optional pytree with the sample axis on every leaf, passed to metrics as ctx.extras.
    meta: a JSON-able dict stored in the metadata (seed, spec...).
    flat keywords: the fields of those objects by name (``dt=``, ``model=``, ``integrator=
      "dopri5"``, ``rtol=``, ``chunk_size=``, ``save_traces=`` ...: ``quavjax.options.FLAT``), as
      earlier versions took them; each may be given here or in its object, not both.

    (``_only_chunks``: a campaign worker's share, quavjax/mc/campaign.py: compute only these chunk
    indices into out_dir, skip those already there, assemble nothing; returns a dict of what it did.)
    """
    t_start = time.perf_counter()
    _xla.warn_if_unconfigured()
    loop, solver, output, runner = from_flat("simulate_batch", flat, loop=loop, solver=solver, output=output,
                                             runner=runner)
    model, law, integrator = loop.model, loop.law, solver.name
    dt = float(solver.dt)
    n_steps = sim.steps_for(t_final, dt)
    metric_objs = metrics_mod.resolve(output.metrics)
    adaptive = isinstance(solver, Dopri5)
    rtol, atol = solver.tolerances if adaptive else (1e-6, 1e-6)  # (unused by rk4)
    # shapes, an empty batch, every value in its field's range (quavjax.params.RANGES; the full
    # model's rules and the disturbance fields included); a NaN in a field every loop reads is
    # flagged per sample (status non-finite), not refused
    check_params(params_batch, where="params_batch", batched=True, model=model, dt=dt)
    host, n = _host_batch(params_batch)
    host_ex = _host_extras(extras, n)
    devs, block, chunk, n_chunks = runner.layout(n)
    n_dev = len(devs)
    trace_idx = _trace_indices(output.save_traces, n)
    every = (_trace_every(n_steps, output.trace_every) if (len(trace_idx) or output.worst_traces) else None)

    dtype = jnp.result_type(float)
    disturbance = loop.disturbance
    if isinstance(disturbance, str) and disturbance == "auto":
        disturbance = dist_mod.spec_for(params_batch, dt)
    setup = sim.make_setup(loop.reference, loop.basis, loop.psi_star, disturbance)
    sim.check_integrator_options(integrator, noise=setup.disturbance is not None and setup.disturbance.noise)
    # the run order (Dopri5(group_by="stiffness"): blocks of like stiffness); the table keeps the batch's
    order = inv = None  # run row r holds sample order[r]; sample i sits in run row inv[i]
    if adaptive and solver.group_by == "stiffness":
        key = grouping.stiffness(host, setup, model=model, law=law, dtype=dtype)
        order = grouping.block_order(key, chunk=chunk, block=block, n_devices=n_dev)
        inv = np.argsort(order)
        host = {f: v[order] for f, v in host.items()}
        host_ex = None if host_ex is None else jax.tree.map(lambda x: x[order], host_ex)
        trace_idx = inv[trace_idx]  # run rows of the chosen samples
    # per device: the replicated inputs, and its share of every chunk (contiguous rows)
    blowup = output.blowup
    dev_args = [jax.device_put((setup, jnp.asarray(blowup, dtype), jnp.asarray([rtol, atol], dtype)), d) for d in devs]
    share = chunk // n_dev
    compensated = bool(getattr(solver, "compensated", False))
    unroll = int(getattr(solver, "unroll", 1))
    max_steps = int(getattr(solver, "max_steps", 100_000))
    static = dict(dt=dt, n_steps=n_steps, model=model, law=law, metrics=metric_objs,
                  compensated=compensated, unroll=unroll, integrator=integrator, max_steps=max_steps)
    local_static = dict(static, block=block)

    config = {
        "n": n, "t_final": float(t_final), "dt": dt, "n_steps": n_steps, "model": model, "law": law,
        "reference": _meta.jsonable(describe(setup.reference)),
        "basis": {"size": setup.basis.size, "width": float(np.asarray(setup.basis.width))},
        "psi_star": float(np.asarray(loop.psi_star)), "disturbance": repr(disturbance),
        "metrics": [repr(m) for m in metric_objs], "chunk_size": chunk, "n_chunks": n_chunks,
        "blowup": float(blowup), "compensated": compensated, "unroll": unroll, "block_size": block,
        "dtype": np.dtype(dtype).name, "integrator": integrator,
    }
    if adaptive:
        config.update({"rtol": float(rtol), "atol": float(atol), "max_steps": max_steps, "metric_dt": dt,
                       "group_by": solver.group_by})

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
    if adaptive:
        names += ["n_accepted", "n_rejected"]

    # the run's key (resume): its configuration and every input array
    st = None
    if runner.out_dir is not None:
        h = hashlib.sha256(json.dumps({k: v for k, v in config.items() if k != "n_chunks"}, sort_keys=True).encode())
        _hash_arrays(h, host)
        _hash_arrays(h, host_ex)
        _hash_arrays(h, setup)
        st = runner.open_store(h.hexdigest(), n_chunks, _meta.jsonable(config))
    layout = dict(n=n, chunk=chunk, n_chunks=n_chunks, n_steps=n_steps, st=st)
    if _only_chunks is not None:  # a campaign worker: its chunks only, into the shared store
        done = runner.run_share(launch, names, _only_chunks, **layout)
        return {**done, "wall_s": time.perf_counter() - t_start}
    out_cols, timing = runner.run_chunks(launch, names, t_start=t_start, **layout)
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
    worst_idx = (_worst_indices(table, output.worst_by, output.worst_traces) if output.worst_traces
                 else np.zeros(0, np.int64))
    all_idx = np.concatenate([trace_idx, worst_idx]).astype(np.int64)
    if len(all_idx):
        traces = _collect_traces(all_idx, len(trace_idx), lambda rows: rows_inputs(rows, devs[0]), chunk, block, n,
                                 table, static=local_static, every=every, dev_args=dev_args[0], st=st,
                                 sample_index=None if order is None else order[all_idx])
    if order is not None:  # back to the batch's order (the table was built in the run's)
        table = {k: v[inv] for k, v in table.items()}
        table["sample_index"] = np.arange(n, dtype=np.int64)

    metadata = {
        "config": config,
        "devices": [str(d) for d in devs],
        "n_devices": n_dev,
        "columns": {"metrics": [k for k in names if k not in ("status", "fail_step", "n_accepted", "n_rejected")], "params": [k for k in param_columns(_take(host, slice(0, 1)), dtype)]},
        "status_codes": STATUS_NAMES,
        "units": metrics_mod.UNITS,
        "settle_time": _settle_meta(metric_objs, t_final),
        "timing": {"wall_s": t_end - t_start, **timing},
        "versions": _meta.versions(),
        "xla": _xla.status(),
        "git": _meta.git_revision(),
        "meta": _meta.jsonable(meta or {}),
    }
    if st is not None:
        metadata["out_dir"] = os.path.abspath(runner.out_dir)
    res = Results(table=table, traces=traces, metadata=metadata)
    if st is not None:
        res.to_npz(os.path.join(runner.out_dir, "results.npz"))
        res.to_parquet(os.path.join(runner.out_dir, "results.parquet"), traces=False)  # traces: to_npz wrote them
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
    after = (status[:, None] != 0) & (ks[None, :] >= fstep[:, None])  # from the fail step on: NaN
    for k, v in recs.items():
        mask = after.reshape(after.shape + (1,) * (v.ndim - 2))
        recs[k] = np.where(mask, np.nan, v).astype(v.dtype)
    return {"status": status, "fail_step": fstep, "reproduces_table": same, **recs}


_PART_SMALL = ("status", "fail_step", "reproduces_table")


def _collect_traces(idx, n_chosen, rows_inputs, chunk, block, n, table, *, static, every, dev_args, st=None,
                    sample_index=None):
    """Traces of the samples idx (rows of the run; chosen, then worst), in parts of at most ``chunk`` traces
    (consecutive rows of idx): each part is re-run (_trace_part) and copied into the returned
    arrays, or, with a store st (out_dir), written to its own part file and dropped, the result
    then reading them on access (results.TraceParts). Memory held by the re-run: one part (at
    most chunk traces) and one block's records; without out_dir, plus the returned traces.
    Parts already in st for this run and selection are loaded, not re-run (resume). sample_index:
    the samples' indices in the batch where the run's rows are in another order (default idx)."""
    m = len(idx)
    n_rec = static["n_steps"] // every + 1
    ks = np.arange(n_rec) * every
    sample_index = np.asarray(idx if sample_index is None else sample_index, np.int64)
    small = {"t": (ks * static["dt"]).astype(np.float64), "sample_index": sample_index,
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
                      f"reproduce the table bit for bit (first: sample {int(sample_index[bad[0]])}); this "
                      "process's XLA settings give non-repeatable results", RuntimeWarning, stacklevel=3)
    if st is not None:
        return TraceParts(small, paths, specs, run_key=st.key, trace_key=trace_key)
    return {**small, **big}


def run(spec, n: Optional[int], seed: int, *, base: Optional[Params] = None, **kw) -> Results:
    """sample(spec, n, seed, base) then simulate_batch; the spec and seed go into the metadata."""
    from .sampling import sample
    from .spec import UncertaintySpec

    spec = spec.validate() if isinstance(spec, UncertaintySpec) else UncertaintySpec.from_dict(spec)
    loop = kw.get("loop")
    batch = sample(spec, n, seed, base, reference=kw.get("reference") if loop is None else loop.reference)
    meta = dict(kw.pop("meta", None) or {})
    meta.update({"seed": int(seed), "spec": spec.to_dict(), "design": spec.design})
    return simulate_batch(batch, meta=meta, **kw)
