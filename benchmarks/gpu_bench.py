"""GPU benchmark (issue 14, item 4): the kernel, simulate_batch and the time to an answer at
large N, float32 and float64, with compile time, warm time and peak memory, in one command.

    python benchmarks/gpu_bench.py                                   # N = 1e5, 1e6, 1e7; float32, float64
    python benchmarks/gpu_bench.py --n 1e7 --dtype float64           # one size, one dtype
    python benchmarks/gpu_bench.py --n 1e7 --dtype float32 --kinds kernel --block-size 65536
    python benchmarks/gpu_bench.py --n 256,512 --steps 50 --quick    # CPU smoke run (~1 min; tests/test_gpu_bench.py)

Options: --n (comma list, 1e5 notation allowed), --dtype (float32,float64), --kinds
(kernel,batch,answer: the rows to run), --steps (RK4 steps at dt = 1e-3 for the kernel and
simulate_batch rows, default 2000), --out (default
benchmarks/results/), --chunk-size / --block-size ("auto" or an int), --reps (warm repetitions,
best of), --time-limit (per row: no further warm repetition once a row has run this long),
--row-timeout (per row: its process is stopped, the row recorded 'timed out'), --budget (the whole run: a row predicted not to fit in what is left is skipped, a running row is
stopped when the budget ends), --answer-t-final / --answer-rtol / --answer-grid / --check-samples
(the time-to-answer rows), --quick (smaller defaults: N = 1e3,1e4, 200 steps, a 2 s answer
horizon, 4 checked samples, one warm repetition).

Workload: the paper's closed loop of benchmarks/workload.py (scalar law, intermediary model,
helix, 16 diagonal centres; kappa1 ~ U[1, 30], kappa2 ~ U[2, 20], K ~ U[0, 1]^3, p0, v0 ~
U[-1, 1]^3, psi0 ~ U[0, 1]), seed 0 -- the loop benchmarks/bench.py and api_speed.py measure.

Rows, per (N, dtype), each in its own process (clean device memory peak, an out-of-memory row
cannot take the others down; x64 is switched on at the start of a float64 row's process, as in
bench.py):

kernel   the bare kernel of bench.py (``bench._kernel_fn``: core ``make_step`` + ``vector_field``,
         jit(vmap(scan)) of RK4 at dt = 1e-3, no metrics, no table) over the whole batch at once,
         sharded over the local devices (``bench._shard``). compile = ``jit.lower().compile()``
         (ahead of time), first call = compile + first execution, warm = best execution after.
batch    ``quavjax.simulate_batch`` with its default metrics (the product: 13 metrics in the scan
         carry, table on the host), RK4 at dt = 1e-3, chunk and block sizes as recorded.
         first call = simulate_batch on the first chunk's rows (compile + one chunk);
         compile (est.) = first call - the warm run's time for that many rows; warm = the full
         batch, best of the warm repetitions.
answer   the time to an answer: ``simulate_batch(integrator="dopri5", rtol=atol=--answer-rtol)``
         over --answer-t-final seconds (20 s: the paper's horizon, as bench.py's part b) with the
         default metrics on a --answer-grid grid; timed as the batch row. Beside it, the achieved
         error: ``mc.check_accuracy`` on --check-samples samples (a quarter stiffest, a quarter
         least damped, the rest random): the max position error of dopri5 at this rtol (the
         subsample run as one block of its own) against SciPy DOP853 at rtol = atol = 1e-12
         (float64), and the run's own table metrics of those samples against the reference's
         (``table_check``). A bigger block shares its step with more samples and so takes steps
         no larger in the usual case: the subsample's error is the one to expect of the run.
         Rate column: N x (t_final / 1e-3) RK4-equivalent sample-steps / s (also samples/s).

Sizes: on a GPU, chunk = the batch in ceil(N / (2^20 x devices)) equal chunks (at most 2^20
samples per device at once), block = a device's whole share of the chunk (one vmap over up to
2^20 samples: a GPU needs ~1e5 threads in flight, simulate_batch's CPU default of 1024 would
leave it idle); on a CPU, the library's defaults (chunk 16384, block 1024, or less at small N).
--chunk-size / --block-size override; both are recorded per row.

Memory: on a GPU the device's ``memory_stats()['peak_bytes_in_use']`` (max over the local
devices) at the end of the row's process; on a CPU (no device statistics) the process's host
peak RSS (``resource.getrusage``); the source is written beside every figure. Host peak RSS is
recorded on a GPU too. XLA_PYTHON_CLIENT_MEM_FRACTION defaults to 0.90 here (XLA's own default
0.75 would refuse N = 1e7 float64 sooner) unless already set; it is recorded.

An out-of-memory row (RESOURCE_EXHAUSTED, MemoryError, or the process killed by a signal) is
recorded as 'out of memory' with its chunk size, and the run goes on. After each row the table
line is printed and the result files are rewritten (a run cut short keeps what it measured):
<out>/gpu-bench-<UTC stamp>.json and .md, with the device (kind, platform, count), jax / jaxlib
versions, ``nvidia-smi`` driver information when available, and the XLA flags in effect.

The H100 target (issue 14): >= 1e9 sample-steps/s for the paper's loop in float32 (the best
float32 kernel row); evaluated only on a GPU.

XLA settings: importing quavjax applies quavjax._xla's CPU settings (ynn fusion off through
XLA_FLAGS, one CPU device per core through jax_num_cpu_devices). Both touch only the CPU
backend: on a GPU the default backend is the GPU, ``_xla.lost_settings()`` reports nothing, and
the ynn flag is a CPU-compiler option the GPU compiler does not read. They are recorded, not
changed.

Expected duration of the default set on one H100 (an estimate: no GPU has run it yet), if the float32 kernel meets the target
(1e9 sample-steps/s: N = 1e7 x 2000 steps = 20 s a pass) and float64 runs 3-5x slower: each row
pays ~5 s of process start (CUDA, the 1e7 batch) and 5-30 s of compile (more for dopri5);
float32 ~4 min (N = 1e7: kernel 2 passes, batch and answer ~1.1 passes each, the answer's
SciPy check ~10-20 s a row), float64 ~3-5 min, the N = 1e7 float64 rows the largest. The
default --budget of 450 s (7.5 min) keeps one prepared call under 8 minutes: rows run float32
first, N ascending, and a row predicted (from the same kind at the previous N) not to fit in
what is left is skipped and recorded as such, so the N = 1e7 float64 rows are the first to go;
run them alone with ``--n 1e7 --dtype float64``. On this project's 2-core CPU the default set
would take hours: use --quick or small --n there.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import resource
import signal
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TARGET = 1e9  # sample-steps/s, the paper's loop, float32, on an H100 (issue 14)
DT = 1e-3
KINDS = ("kernel", "batch", "answer")
GPU_CHUNK_PER_DEVICE = 2 ** 20
CPU_CHUNK, CPU_BLOCK = 16384, 1024  # simulate_batch's own defaults (quavjax.mc.engine)
MEM_FRACTION = "0.90"


# --------------------------------------------------------------------------- worker side


def _setup_worker(dtype):
    """Paths, the memory fraction, quavjax's import-time settings (as a user gets them), x64."""
    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", MEM_FRACTION)
    import quavjax  # noqa: F401  (applies quavjax._xla.configure() before the backend starts)
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    return jax


def _host_rss_bytes():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: kilobytes


def _memory(jax):
    """(peak bytes, source) for this process: the devices' peak_bytes_in_use, else host RSS."""
    peaks = []
    for d in jax.local_devices():
        try:
            st = d.memory_stats()
        except Exception:  # noqa: BLE001 - some backends raise instead of returning None
            st = None
        if st and "peak_bytes_in_use" in st:
            peaks.append(int(st["peak_bytes_in_use"]))
    if peaks:
        return max(peaks), f"device peak_bytes_in_use (max over {len(peaks)} device(s))"
    return _host_rss_bytes(), f"host peak RSS (resource.getrusage; no device memory stats on {jax.devices()[0].platform})"


def _is_oom(exc):
    text = f"{type(exc).__name__}: {exc}"
    return isinstance(exc, MemoryError) or "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def _warm_reps(fn, a, t_row0, at_least_one):
    """Best wall of up to a['reps'] calls of fn (which blocks); no call starts once the row has
    run a['time_limit'] seconds (but the first one when at_least_one). Returns (best or None,
    calls done, last result)."""
    best, done, out = None, 0, None
    while done < a["reps"]:
        if (done or not at_least_one) and time.perf_counter() - t_row0 > a["time_limit"]:
            break
        t0 = time.perf_counter()
        out = fn()
        w = time.perf_counter() - t0
        best = w if best is None else min(best, w)
        done += 1
    return best, done, out


def w_probe(a):
    """The device, versions and XLA settings, as a row's process sees them."""
    jax = _setup_worker("float32")
    import importlib.metadata as md

    import jaxlib

    from quavjax import _xla

    devs = jax.devices()
    info = {"platform": devs[0].platform, "device_kind": devs[0].device_kind, "device_count": len(devs),
            "local_device_count": jax.local_device_count(), "default_backend": jax.default_backend(),
            "jax": jax.__version__, "jaxlib": getattr(jaxlib, "__version__", "?"),
            "xla": _xla.status(), "quavjax_cpu_settings_lost": _xla.lost_settings(),
            "XLA_PYTHON_CLIENT_MEM_FRACTION": os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION"),
            "XLA_PYTHON_CLIENT_PREALLOCATE": os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE"),
            "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS"),
            "compilation_cache_dir": getattr(jax.config, "jax_compilation_cache_dir", None) or None}
    plugins = {}
    for dist in ("jax-cuda12-plugin", "jax-cuda12-pjrt", "jax-cuda13-plugin", "jax-cuda13-pjrt", "jax-rocm60-plugin"):
        try:
            plugins[dist] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    info["plugins"] = plugins
    try:
        st = devs[0].memory_stats()
        info["memory_bytes_limit"] = int(st["bytes_limit"]) if st and "bytes_limit" in st else None
    except Exception:  # noqa: BLE001
        info["memory_bytes_limit"] = None
    return info


def w_kernel(a):
    t_row0 = time.perf_counter()
    jax = _setup_worker(a["dtype"])
    import numpy as np

    import bench
    import workload

    from quavjax import sim

    n, steps = a["n"], a["steps"]
    n_dev = len(jax.devices())
    fn = bench._kernel_fn(jax, steps, DT, a.get("unroll", 1))
    setup = sim.make_setup()
    pb = workload.params_batch(n, seed=0)
    pb = bench._shard(jax, pb) if n % n_dev == 0 else pb
    jax.block_until_ready(pb)
    t0 = time.perf_counter()
    compiled = fn.lower(pb, setup).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    y = jax.block_until_ready(compiled(pb, setup))
    first_exec_s = time.perf_counter() - t0
    warm, reps, _ = _warm_reps(lambda: jax.block_until_ready(compiled(pb, setup)), a, t_row0, at_least_one=False)
    note = ""
    if warm is None:  # the first execution already ran past the time limit: it is the warm figure
        warm, note = first_exec_s, "warm = the first execution after the ahead-of-time compile (time limit)"
    finite = float(np.mean(np.all(np.isfinite(np.asarray(y.p)), axis=-1)))
    return {"compile_s": compile_s, "first_call_s": compile_s + first_exec_s, "first_exec_s": first_exec_s,
            "warm_s": warm, "warm_reps": reps, "rate": n * steps / warm, "finite_fraction": finite,
            "dtype_run": str(y.p.dtype), "chunk_size": n, "block_size": None, "n_chunks": 1,
            "layout": "whole batch, one jit(vmap(scan)) sharded over the devices", "devices": n_dev, "note": note}


def _batch_like(a, jax, kw, t_row0):
    """First call on the first chunk's rows, then warm full runs: the shared timing of the
    batch and answer rows. Returns (fields, last Results, params batch)."""
    import workload

    from quavjax.mc import simulate_batch
    from quavjax.runner import chunk_layout

    n = a["n"]
    n_dev = len(jax.devices())
    pb = workload.params_batch(n, seed=0)
    block = min(a["block_size"], n)
    chunk, n_chunks = chunk_layout(n, a["chunk_size"], block * n_dev)
    first_rows = min(n, chunk)
    kw = dict(kw, chunk_size=a["chunk_size"], block_size=a["block_size"], progress=False)
    first_pb = pb if first_rows == n else jax.tree.map(lambda x: x[:first_rows], pb)
    t0 = time.perf_counter()
    simulate_batch(first_pb, **kw)  # compile + one chunk (the same compiled shape as every chunk below)
    first_call_s = time.perf_counter() - t0
    warm, reps, res = _warm_reps(lambda: simulate_batch(pb, **kw), a, t_row0, at_least_one=True)
    timing = res.metadata["timing"]
    return {"first_call_s": first_call_s, "first_call_rows": first_rows,
            "compile_s": max(0.0, first_call_s - warm * first_rows / n), "compile_estimated": True,
            "warm_s": warm, "warm_reps": reps, "chunk_size": chunk, "n_chunks": n_chunks, "block_size": block,
            "chunk_size_asked": a["chunk_size"], "block_size_asked": a["block_size"], "devices": n_dev,
            "steady_sample_steps_per_s": timing.get("steady_sample_steps_per_s"),
            "warm_first_chunk_s": timing.get("first_chunk_s"), "counts": res.counts(),
            "dtype_run": res.metadata["config"]["dtype"],
            "xla": res.metadata.get("xla")}, res, pb


def w_batch(a):
    t_row0 = time.perf_counter()
    jax = _setup_worker(a["dtype"])
    out, _, _ = _batch_like(a, jax, dict(t_final=a["steps"] * DT, dt=DT), t_row0)
    out["rate"] = a["n"] * a["steps"] / out["warm_s"]
    out["layout"] = "simulate_batch: chunks of blocks, default metrics"
    return out


def w_answer(a):
    t_row0 = time.perf_counter()
    jax = _setup_worker(a["dtype"])
    import numpy as np

    from quavjax.mc import check_accuracy

    t_final, grid, rtol = a["t_final"], a["grid_dt"], a["rtol"]
    kw = dict(t_final=t_final, dt=grid, integrator="dopri5", rtol=rtol)
    out, res, pb = _batch_like(a, jax, kw, t_row0)
    steps = np.asarray(res.table["n_accepted"]) + np.asarray(res.table["n_rejected"])
    t0 = time.perf_counter()
    chk = check_accuracy(pb, grid, t_final=t_final, subsample=a["check_samples"], seed=0, integrator="dopri5",
                         rtol=rtol, table=res.table)
    check_s = time.perf_counter() - t0
    tc = chk.get("table_check") or {}
    out.update({
        "answer_s": out["warm_s"], "rate": a["n"] * (t_final / DT) / out["warm_s"],
        "samples_per_s": a["n"] / out["warm_s"], "achieved_error": chk["max_pos_error"],
        "error_t_at_max": chk["t_at_max"], "error_n_compared": chk["n_compared"], "check_s": check_s,
        "check_reference": chk["reference_solver"], "check_integrator": chk["integrator"],
        "table_check_max_rel": tc.get("max_rel"), "table_check_worst_metric": tc.get("worst_metric"),
        "table_check_status_disagrees": tc.get("status_disagrees"),
        "steps_per_block_median": float(np.median(steps)), "steps_per_block_max": int(np.max(steps)),
        "layout": "simulate_batch(integrator='dopri5'): one shared adaptive step per block, default metrics on the grid",
    })
    return out


WORKERS = {"probe": w_probe, "kernel": w_kernel, "batch": w_batch, "answer": w_answer}


def worker_main(name, args):
    out = {}
    try:
        out = WORKERS[name](args)
        out["status"] = "ok"
    except Exception as exc:  # noqa: BLE001 - every failure is a row, not a crash
        msg = f"{type(exc).__name__}: {exc}"
        out = {"status": "out of memory" if _is_oom(exc) else "error", "error": msg[-1500:]}
        if out["status"] == "error":
            import traceback

            out["traceback"] = traceback.format_exc()[-3000:]
    if "jax" in sys.modules and name != "probe":
        try:
            out["peak_memory_bytes"], out["memory_source"] = _memory(sys.modules["jax"])
        except Exception as exc:  # noqa: BLE001
            out["peak_memory_bytes"], out["memory_source"] = None, f"unavailable ({exc})"
    out["host_peak_rss_bytes"] = _host_rss_bytes()
    out["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    print("RESULT " + json.dumps(out, default=str), flush=True)
    return 0


# --------------------------------------------------------------------------- orchestration


def _run_sub(name, args, timeout):
    """Run one worker process; returns its RESULT dict (status 'timed out' / 'out of memory' /
    'error' when it did not report). The process gets its own process group, killed on timeout."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--worker", name, "--args", json.dumps(args)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    try:
        stdout, stderr = p.communicate(timeout=max(1.0, timeout))
        timed_out = False
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        stdout, stderr = p.communicate()
        timed_out = True
    lines = [ln for ln in (stdout or "").splitlines() if ln.startswith("RESULT ")]
    if lines:
        out = json.loads(lines[-1][7:])
    elif timed_out:
        out = {"status": "timed out", "error": f"stopped after {timeout:.0f} s (--row-timeout or the budget)"}
    elif p.returncode is not None and p.returncode < 0:
        sig = -p.returncode
        out = {"status": "out of memory" if sig == signal.SIGKILL else "error",
               "error": f"killed by signal {sig}" + (" (host out of memory?)" if sig == signal.SIGKILL else "")
               + ": " + (stderr or "")[-800:]}
    else:
        out = {"status": "error", "error": (stderr or stdout or "")[-1500:]}
    out["process_s"] = time.perf_counter() - t0
    out["returncode"] = p.returncode
    return out


def _nvidia_smi():
    """Driver and board information, or None; never fails."""
    try:
        p = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total,clocks.max.sm,power.limit",
                            "--format=csv,noheader"], capture_output=True, text=True, timeout=15)
        if p.returncode == 0 and p.stdout.strip():
            return [ln.strip() for ln in p.stdout.strip().splitlines()]
    except Exception:  # noqa: BLE001 - absent, hung or refused: no driver line
        pass
    return None


def _parse_ns(text):
    out = []
    for tok in text.split(","):
        tok = tok.strip()
        if tok:
            v = float(tok)
            if not (v >= 1 and v == int(v)):
                raise argparse.ArgumentTypeError(f"N must be a whole number >= 1, got {tok!r}")
            out.append(int(v))
    if not out:
        raise argparse.ArgumentTypeError("--n needs at least one size")
    return out


def _parse_dtypes(text):
    out = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in out if t not in ("float32", "float64")]
    if bad or not out:
        raise argparse.ArgumentTypeError(f"--dtype takes float32 and/or float64, got {text!r}")
    return out


def _parse_kinds(text):
    out = [t.strip() for t in text.split(",") if t.strip()]
    if not out or any(t not in KINDS for t in out):
        raise argparse.ArgumentTypeError(f"--kinds takes {','.join(KINDS)}, got {text!r}")
    return [k for k in KINDS if k in out]


def _size_opt(text):
    if text == "auto":
        return "auto"
    v = int(float(text))
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected 'auto' or an int >= 1, got {text!r}")
    return v


def layout(n, n_dev, gpu, chunk_opt, block_opt):
    """(chunk_size, block_size) to pass to simulate_batch for a batch of n on n_dev devices."""
    if chunk_opt == "auto":
        if gpu:
            cap = GPU_CHUNK_PER_DEVICE * n_dev
            n_chunks = -(-n // cap)
            chunk = -(-(-(-n // n_chunks)) // n_dev) * n_dev  # equal chunks, a multiple of the devices
        else:
            chunk = min(n, CPU_CHUNK)
    else:
        chunk = min(n, chunk_opt)
    if block_opt == "auto":
        share = -(-chunk // n_dev)
        block = share if gpu else min(CPU_BLOCK, share)
    else:
        block = block_opt
    return int(chunk), int(block)


def plan(ns):
    rows = []
    for dtype in ns.dtype:  # float32 first by default: the target is float32
        for n in sorted(ns.n):
            for kind in ns.kinds:
                rows.append((kind, dtype, n))
    return rows


def _predict(rows, kind, dtype, n, reps, time_limit, first_rows=None):
    """Seconds the row should take, from the same kind and dtype at the largest smaller N that
    ran: its fixed part (process start, compile, the accuracy check) plus its passes over the
    batch scaled by N, with the warm repetitions the time limit would allow. first_rows: the rows
    of the batch and answer rows' first call (one chunk; default n)."""
    prev = [r for r in rows if r["kind"] == kind and r["dtype"] == dtype and r["n"] < n and r["status"] == "ok"]
    if not prev:
        return None
    r = max(prev, key=lambda r: r["n"])
    if kind == "kernel":
        first = r["first_exec_s"]
    else:
        first = r["warm_s"] * r["first_call_rows"] / r["n"]
    work = first + r["warm_s"] * r["warm_reps"]
    fixed = max(0.0, r["process_s"] - work)
    scale = n / r["n"]
    if kind == "kernel":
        t = fixed + first * scale  # the first execution: a whole pass
    else:
        t = fixed + r["warm_s"] / r["n"] * (n if first_rows is None else min(n, first_rows))  # one chunk
    done = 0
    while done < reps and (done == 0 and kind != "kernel" or t - 3.0 <= time_limit):  # ~3 s: process start
        t += r["warm_s"] * scale
        done += 1
    return t


def _fmt_bytes(b):
    if b is None:
        return "—"
    return f"{b / 2 ** 30:.2f} GiB" if b >= 2 ** 30 else f"{b / 2 ** 20:.0f} MiB"


def _f(x, spec=".2f"):
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


HEADER = ("| row | dtype | N | work | chunk / block | devices | compile [s] | first call [s] | warm [s] (reps) | "
          "M sample-steps/s | peak memory | achieved error [m] | status, notes |")
RULE = "|---|---|---|---|---|---|---|---|---|---|---|---|---|"


def md_row(r):
    a = r["args"]
    if r["kind"] == "kernel":
        work = f"RK4 {a['steps']} steps"
    elif r["kind"] == "batch":
        work = f"RK4 {a['steps']} steps, default metrics"
    else:
        work = f"dopri5 rtol {a['rtol']:g}, {a['t_final']:g} s, metrics every {a['grid_dt']:g} s"
    cb = "whole batch" if r["kind"] == "kernel" else f"{r.get('chunk_size', a.get('chunk_size'))} / {r.get('block_size', a.get('block_size'))}"
    if r["status"] != "ok":
        why = r.get("error", "").strip().splitlines()[-1:] or [""]
        return (f"| {r['kind']} | {r['dtype']} | {r['n']:,} | {work} | {cb} | | | | | | {_fmt_bytes(r.get('peak_memory_bytes'))} | | "
                f"**{r['status']}**: {why[0][:160].replace('|', '/')} |")
    comp = _f(r["compile_s"], ".1f") + (" (est.)" if r.get("compile_estimated") else "")
    notes = [f"process {r['process_s']:.0f} s"]
    if r["kind"] == "answer":
        notes.insert(0, f"{r['samples_per_s'] / 1e6:.3g} M samples/s; steps per block median {r['steps_per_block_median']:.0f}, "
                        f"max {r['steps_per_block_max']}; table check max rel {_f(r.get('table_check_max_rel'), '.2g')}; "
                        f"check {r['check_s']:.0f} s")
    if r["kind"] == "batch" and r.get("steady_sample_steps_per_s"):
        notes.insert(0, f"steady {r['steady_sample_steps_per_s'] / 1e6:.4g} M/s over chunks after the first")
    if r.get("note"):
        notes.append(r["note"])
    err = _f(r.get("achieved_error"), ".3g") if r["kind"] == "answer" else ""
    return (f"| {r['kind']} | {r['dtype']} | {r['n']:,} | {work} | {cb} | {r['devices']} | {comp} | {r['first_call_s']:.2f} | "
            f"{r['warm_s']:.3f} ({r['warm_reps']}) | {r['rate'] / 1e6:.4g} | {_fmt_bytes(r.get('peak_memory_bytes'))} | {err} | "
            + "; ".join(notes) + " |")


def target_line(machine, rows):
    best = [r["rate"] for r in rows if r["kind"] == "kernel" and r["dtype"] == "float32" and r["status"] == "ok"]
    if machine.get("platform") not in ("gpu", "cuda", "rocm"):
        return ("H100 target (issue 14): >= 1e9 sample-steps/s, the paper's loop (benchmarks/workload.py), float32, "
                f"bare kernel: not a GPU: target not evaluated (platform {machine.get('platform')}).")
    if not best:
        return ("H100 target (issue 14): >= 1e9 sample-steps/s, the paper's loop, float32, bare kernel: "
                "no float32 kernel row measured: target not evaluated.")
    b = max(best)
    kind = machine.get("device_kind", "?")
    caveat = "" if "H100" in kind else f" (measured on {kind}, not an H100)"
    return (f"H100 target (issue 14): >= 1e9 sample-steps/s, the paper's loop, float32, bare kernel: best float32 "
            f"kernel row {b / 1e9:.3g}e9 sample-steps/s: {'MET' if b >= TARGET else 'NOT MET'}{caveat}.")


def render(doc):
    m = doc["machine"]
    lines = [f"# quavjax GPU benchmark, {doc['stamp']}", "",
             f"Device: {m.get('device_count')} x {m.get('device_kind')} (platform {m.get('platform')}); "
             f"jax {m.get('jax')}, jaxlib {m.get('jaxlib')}"
             + (f", plugins {m['plugins']}" if m.get("plugins") else "") + "; "
             + (f"nvidia-smi: {'; '.join(m['nvidia_smi'])}" if m.get("nvidia_smi") else "nvidia-smi: not available") + ".",
             f"Host: {m.get('cpu', '?')}, {m.get('cpus')} CPUs, Python {m.get('python')}.",
             f"XLA_FLAGS in effect: `{(m.get('xla') or {}).get('xla_flags', '')}` (quavjax's import-time CPU settings; "
             f"they touch only the CPU backend); XLA_PYTHON_CLIENT_MEM_FRACTION = {m.get('XLA_PYTHON_CLIENT_MEM_FRACTION')}.",
             f"Command: `{doc['command']}`", ""]
    if m.get("compilation_cache_dir"):
        lines += [f"A persistent compilation cache was on (`{m['compilation_cache_dir']}`): a compile time is a cache "
                  "load where the cache already held the program.", ""]
    lines += ["Workload: the paper's loop (benchmarks/workload.py, seed 0). kernel: bench.py's bare kernel (jit(vmap(scan)) "
              "RK4, no metrics), compiled ahead of time, first call = compile + first execution; batch: simulate_batch, "
              "default metrics, first call = simulate_batch on the first chunk's rows (compile + one chunk), compile (est.) "
              "= first call minus that chunk's share of the warm run; warm = the whole batch, best of (reps); answer: simulate_batch(integrator='dopri5'), rate = "
              "N x t_final / 1e-3 RK4-equivalent sample-steps/s, achieved error = check_accuracy's max position error on "
              f"the subsample vs SciPy DOP853 1e-12. Memory: {doc.get('memory_note', '')}.", "", HEADER, RULE]
    lines += [md_row(r) for r in doc["rows"]]
    lines += ["", doc["target"], ""]
    if doc.get("skipped"):
        lines += ["Skipped: " + "; ".join(doc["skipped"]), ""]
    return "\n".join(lines)


def machine_info(probe):
    m = dict(probe)
    m.update({"python": platform.python_version(), "host": platform.platform(), "cpus": os.cpu_count(),
              "nvidia_smi": _nvidia_smi()})
    from bench import cpu_model  # bench.py imports nothing heavy at module level

    cpu = cpu_model()
    if cpu:
        m["cpu"] = cpu
    return m


def write(doc, base):
    doc["target"] = target_line(doc["machine"], doc["rows"])
    text = render(doc)
    for ext, data in ((".json", json.dumps(doc, indent=1, default=str)), (".md", text + "\n")):
        tmp = base + ext + ".tmp"
        with open(tmp, "w") as fh:
            fh.write(data)
        os.replace(tmp, base + ext)
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 epilog="See the module docstring for what each row measures.")
    ap.add_argument("--n", type=_parse_ns, default=None, help="sample counts, comma list (default 1e5,1e6,1e7; --quick 1e3,1e4)")
    ap.add_argument("--dtype", type=_parse_dtypes, default=["float32", "float64"], help="float32,float64")
    ap.add_argument("--kinds", type=_parse_kinds, default=list(KINDS), help="rows per (N, dtype): kernel,batch,answer")
    ap.add_argument("--steps", type=int, default=None, help="RK4 steps at dt = 1e-3 (default 2000; --quick 200)")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="directory of the result files")
    ap.add_argument("--chunk-size", type=_size_opt, default="auto", help="simulate_batch chunk_size (auto: see docstring)")
    ap.add_argument("--block-size", type=_size_opt, default="auto", help="simulate_batch block_size (auto: see docstring)")
    ap.add_argument("--reps", type=int, default=None, help="warm repetitions, best of (default 2; --quick 1)")
    ap.add_argument("--time-limit", type=float, default=60.0, help="per row: no more warm repetitions after this many s")
    ap.add_argument("--row-timeout", type=float, default=300.0, help="per row: stop its process after this many s")
    ap.add_argument("--budget", type=float, default=450.0, help="whole run [s]: skip rows that will not fit")
    ap.add_argument("--answer-t-final", type=float, default=None, help="time-to-answer horizon [s] (default 20; --quick 2)")
    ap.add_argument("--answer-rtol", type=float, default=1e-4, help="dopri5 rtol = atol (1e-4 gives ~6e-5 m, bench.py)")
    ap.add_argument("--answer-grid", type=float, default=None, help="metric grid of the answer [s] (default 0.01; --quick 0.05)")
    ap.add_argument("--check-samples", type=int, default=None, help="samples in the accuracy check (default 16; --quick 4)")
    ap.add_argument("--quick", action="store_true", help="small defaults (a smoke run; the CPU test)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--args", help=argparse.SUPPRESS)
    ns = ap.parse_args(argv)
    if ns.worker:
        return worker_main(ns.worker, json.loads(ns.args))
    q = ns.quick
    ns.n = ns.n or ([1000, 10000] if q else [100_000, 1_000_000, 10_000_000])
    ns.steps = ns.steps or (200 if q else 2000)
    ns.reps = ns.reps or (1 if q else 2)
    t_final = ns.answer_t_final or (2.0 if q else 20.0)
    grid = ns.answer_grid or (0.05 if q else 0.01)
    check_samples = ns.check_samples or (4 if q else 16)

    t_start = time.perf_counter()
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    os.makedirs(ns.out, exist_ok=True)
    base = os.path.join(ns.out, f"gpu-bench-{stamp}")
    probe = _run_sub("probe", {}, timeout=min(300.0, ns.budget))
    if probe.get("status") != "ok":
        print("device probe failed: " + probe.get("error", ""), file=sys.stderr)
        return 2
    machine = machine_info({k: v for k, v in probe.items()
                            if k not in ("status", "process_s", "returncode", "host_peak_rss_bytes", "xla_flags")})
    gpu = machine["platform"] in ("gpu", "cuda", "rocm")
    n_dev = machine["local_device_count"]
    mem_note = ("device peak_bytes_in_use at the end of each row's own process (max over the devices); host peak RSS "
                "in the JSON" if gpu else "host peak RSS of each row's own process (resource.getrusage): a CPU has no "
                "device memory statistics")
    doc = {"stamp": stamp, "command": " ".join(["python benchmarks/gpu_bench.py"] + (sys.argv[1:] if argv is None else list(argv))),
           "machine": machine, "memory_note": mem_note,
           "settings": {"n": ns.n, "dtype": ns.dtype, "kinds": ns.kinds, "steps": ns.steps, "dt": DT, "reps": ns.reps,
                        "time_limit_s": ns.time_limit, "row_timeout_s": ns.row_timeout, "budget_s": ns.budget,
                        "chunk_size": ns.chunk_size, "block_size": ns.block_size, "answer_t_final": t_final,
                        "answer_rtol": ns.answer_rtol, "answer_grid_dt": grid, "check_samples": check_samples,
                        "quick": q, "target_sample_steps_per_s": TARGET},
           "rows": [], "skipped": []}
    print(f"quavjax GPU benchmark {stamp}: {n_dev} x {machine['device_kind']} ({machine['platform']}), "
          f"jax {machine['jax']}; budget {ns.budget:.0f} s", flush=True)
    print(HEADER + "\n" + RULE, flush=True)
    for kind, dtype, n in plan(ns):
        chunk, block = layout(n, n_dev, gpu, ns.chunk_size, ns.block_size)
        args = {"dtype": dtype, "n": n, "steps": ns.steps, "reps": ns.reps, "time_limit": ns.time_limit,
                "chunk_size": chunk, "block_size": block}
        if kind == "answer":
            args.update(t_final=t_final, grid_dt=grid, rtol=ns.answer_rtol, check_samples=check_samples)
        left = ns.budget - (time.perf_counter() - t_start)
        pred = _predict(doc["rows"], kind, dtype, n, ns.reps, ns.time_limit, first_rows=chunk)
        if left < 5 or (pred is not None and pred > left):
            why = f"{kind} {dtype} N={n:,}: " + (f"predicted {pred:.0f} s > {left:.0f} s left of the budget"
                                                 if pred is not None else f"{left:.0f} s left of the budget")
            doc["skipped"].append(why)
            r = {"kind": kind, "dtype": dtype, "n": n, "args": args, "predicted_s": pred, "status": "skipped (budget)",
                 "error": why}
            doc["rows"].append(r)
            print(md_row(r), flush=True)
            write(doc, base)
            continue
        r = _run_sub(kind, args, timeout=min(ns.row_timeout, left))
        r.update({"kind": kind, "dtype": dtype, "n": n, "args": args, "predicted_s": pred})
        if r["status"] == "out of memory":
            where = f"the whole batch of {n:,} at once" if kind == "kernel" else f"chunk {chunk}, block {block}"
            r["error"] = where + ": " + r.get("error", "")
        doc["rows"].append(r)
        print(md_row(r), flush=True)
        write(doc, base)
    doc["wall_s"] = time.perf_counter() - t_start
    write(doc, base)
    print("\n" + doc["target"])
    if doc["skipped"]:
        print("skipped: " + "; ".join(doc["skipped"]))
    print(f"written {base}.json / .md ({doc['wall_s']:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
