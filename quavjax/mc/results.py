"""The per-sample table of a Monte Carlo run, its files, and a NaN-safe summary.

Files of ``results.to_npz("run.npz")``:
  run.npz          the table: one 1-D array per column, all of length N (no pickles), so
                   ``pandas.DataFrame(dict(np.load("run.npz")))`` is the table (pandas reads an
                   NpzFile without dict() as a list of names);
  run.json         metadata: config, seed and spec (under "meta"), versions, git revision, timing;
  run.traces.npz   the decimated traces, if any were saved, or
  run.traces.json  an index of the trace part files beside it (simulate_batch's out_dir: the
                   traces stay in out_dir/traces_*.npz, read on access; results.TraceParts).
``results.to_npy("run.npy")`` writes the table as one structured array instead, for which
``pandas.DataFrame(np.load("run.npy"))`` is the one-liner.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import secrets
import socket
import zipfile
from collections.abc import Mapping
from typing import Any, Optional

import numpy as np

from ..params import VECTOR_FIELDS, Params, field_names

AXES = ("x", "y", "z")


def param_columns(host: dict, dtype) -> dict[str, np.ndarray]:
    """Params leaves (N,) / (N, 3) -> table columns f / f_x, f_y, f_z, in the simulated dtype."""
    def conv(x):
        x = np.asarray(x)
        if x.ndim == 1 and x.size > 1 and x.strides[0] == 0:  # a broadcast constant: stay a view
            return np.broadcast_to(np.asarray(x[0], dtype=dtype), x.shape)
        return np.ascontiguousarray(x, dtype=dtype)

    cols = {}
    for f, v in host.items():
        v = np.asarray(v)
        if f in VECTOR_FIELDS:
            for i, a in enumerate(AXES):
                cols[f"{f}_{a}"] = conv(v[:, i])
        else:
            cols[f] = conv(v)
    return cols


_HOST = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:32] or "host"
_TMP_RE = re.compile(r"\.tmp-(?:(?P<host>[A-Za-z0-9]+)-)?(?P<pid>[0-9]+)(?:-(?P<token>[0-9a-f]+))?$")


def _tmp_name(path) -> str:
    """A temp name beside path that is this writer's alone: host, pid and a random token (two
    writers, threads or processes, never share one, and nobody but its writer removes it while
    its pid is alive: see store.remove_stale_temps)."""
    return f"{path}.tmp-{_HOST}-{os.getpid()}-{secrets.token_hex(6)}"


def _atomic_write(path, write, mode="wb"):
    """write(fh) into this writer's own temp file, fsync, os.replace onto path (atomic: a reader
    sees the old file or the new one, never a partial one); the temp file is removed on error."""
    tmp = _tmp_name(path)
    try:
        with open(tmp, mode) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise


def _atomic_save_npz(path, arrays):
    """arrays: a dict of arrays (np.savez), or a TraceParts (streamed part by part, so the
    memory held is one part of one column)."""
    if isinstance(arrays, TraceParts):
        _atomic_write(path, arrays._write_npz)
    else:
        _atomic_write(path, lambda fh: np.savez(fh, **arrays))


def _atomic_write_text(path, text: str):
    _atomic_write(path, lambda fh: fh.write(text), mode="w")


class TraceParts(Mapping):
    """Traces kept on disk as part files of consecutive rows (written by simulate_batch with an
    out_dir, at most one chunk's worth of traces each) and read on access: ``tr[k]`` of a
    per-sample signal reads column k from every part (only that column is held); the small
    columns (t, sample_index, selected_by, status, fail_step, reproduces_table) are in memory.
    ``iter_parts()`` yields one part at a time (bounded memory). Each part file carries the run
    key and the trace key it was written for; a part of another run or selection is refused."""

    def __init__(self, small: dict, paths: list, specs: dict, *, run_key: str, trace_key: str):
        self.small = dict(small)
        self.paths = [os.path.abspath(p) for p in paths]
        self.specs = {k: (tuple(int(d) for d in shape), np.dtype(dt)) for k, (shape, dt) in specs.items()}
        self.run_key, self.trace_key = run_key, trace_key

    def _open(self, path):
        z = np.load(path, allow_pickle=False)
        keys = {k: str(z[k]) if k in z.files else None for k in ("_run_key", "_trace_key")}
        if keys != {"_run_key": self.run_key, "_trace_key": self.trace_key}:
            z.close()
            raise ValueError(f"trace part {path!r} belongs to another run or trace selection (its run key "
                             f"{keys['_run_key']}, trace key {keys['_trace_key']}; expected {self.run_key}, "
                             f"{self.trace_key})")
        return z

    def iter_column(self, k):
        for p in self.paths:
            with self._open(p) as z:
                yield z[k]

    def iter_parts(self):
        """One dict of per-sample signals per part file, in row order."""
        for p in self.paths:
            with self._open(p) as z:
                yield {k: z[k] for k in self.specs}

    def __getitem__(self, k):
        if k in self.small:
            return self.small[k]
        if k not in self.specs:
            raise KeyError(k)
        shape, dt = self.specs[k]
        out = np.empty(shape, dt)
        r = 0
        for a in self.iter_column(k):
            out[r:r + len(a)] = a
            r += len(a)
        assert r == shape[0], (k, r, shape)
        return out

    def __iter__(self):
        yield from self.small
        yield from self.specs

    def __len__(self):
        return len(self.small) + len(self.specs)

    def __repr__(self):
        return f"TraceParts({len(self.small.get('sample_index', ()))} traces in {len(self.paths)} part file(s))"

    def index(self, base_dir) -> dict:
        """The JSON index load_results reads (part paths relative to base_dir)."""
        return {"format": "quavjax-trace-parts-1", "run_key": self.run_key, "trace_key": self.trace_key,
                "parts": [os.path.relpath(p, base_dir) for p in self.paths],
                "specs": {k: [list(s), d.str] for k, (s, d) in self.specs.items()}}

    def _write_npz(self, fh):
        """The same .npz np.savez writes, streamed: one part of one column in memory at a time."""
        from numpy.lib import format as npf

        with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for k in self:
                with zf.open(k + ".npy", "w", force_zip64=True) as f:
                    if k in self.small:
                        npf.write_array(f, np.asanyarray(self.small[k]), allow_pickle=False)
                        continue
                    shape, dt = self.specs[k]
                    npf.write_array_header_1_0(f, {"descr": npf.dtype_to_descr(dt), "fortran_order": False,
                                                   "shape": shape})
                    for a in self.iter_column(k):
                        f.write(np.ascontiguousarray(a, dtype=dt).tobytes())


def _remove(path):
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


def _stem(path: str) -> str:
    return path[:-4] if path.endswith(".npz") else path


@dataclasses.dataclass
class Results:
    """table: column name -> (N,) NumPy array (parameters, sample_index, metrics, status,
    fail_step, fail_time). traces: dict of arrays (t (T,), sample_index (M,), selected_by (M,),
    status, fail_step, and per-signal (M, T) or (M, T, 3)), a TraceParts (the same keys, read
    from part files on access), or None. metadata: JSON-able dict."""

    table: dict
    traces: Optional[dict]
    metadata: dict

    @property
    def n(self) -> int:
        return int(len(self.table["status"]))

    @property
    def ok(self) -> np.ndarray:
        return self.table["status"] == 0

    @property
    def metric_names(self) -> list[str]:
        return list(self.metadata.get("columns", {}).get("metrics", []))

    def counts(self) -> dict:
        s = self.table["status"]
        out = {"n": int(s.size), "ok": int(np.sum(s == 0)), "diverged": int(np.sum(s == 1)),
               "non_finite": int(np.sum(s == 2))}
        if np.any(s == 3):  # integrator="dopri5" ran out of max_steps
            out["unfinished"] = int(np.sum(s == 3))
        return out

    def params(self, indices=None) -> Params:
        """The Params batch of the given rows (all by default), rebuilt from the table columns."""
        idx = slice(None) if indices is None else np.asarray(indices)
        kw = {}
        for f in field_names():
            if f in VECTOR_FIELDS:
                kw[f] = np.stack([self.table[f"{f}_{a}"][idx] for a in AXES], axis=-1)
            else:
                kw[f] = self.table[f][idx]
        return Params(**kw)

    def row(self, i: int) -> dict:
        return {k: v[i].item() for k, v in self.table.items()}

    def to_npz(self, path: str) -> str:
        """Write path (table), <stem>.json (metadata), <stem>.traces.npz (traces); atomic each."""
        stem = _stem(path)
        os.makedirs(os.path.dirname(os.path.abspath(stem)), exist_ok=True)
        _atomic_save_npz(stem + ".npz", self.table)
        base = os.path.dirname(os.path.abspath(stem))
        index, npz = stem + ".traces.json", stem + ".traces.npz"
        if isinstance(self.traces, TraceParts) and all(os.path.dirname(q) == base for q in self.traces.paths):
            # the parts already lie beside the table (simulate_batch's out_dir): an index, no copy
            _atomic_write_text(index, json.dumps({**self.traces.index(base), "small": {
                k: [np.asarray(v).tolist(), np.asarray(v).dtype.str] for k, v in self.traces.small.items()}}, indent=1))
            _remove(npz)
        elif self.traces is not None:
            _atomic_save_npz(npz, self.traces)  # a TraceParts is streamed part by part
            _remove(index)
        _atomic_write_text(stem + ".json", json.dumps(self.metadata, indent=1, sort_keys=True, default=repr))
        return stem + ".npz"

    def to_npy(self, path: str) -> str:
        """The table as one structured (record) array: ``pd.DataFrame(np.load(path))`` works."""
        if not path.endswith(".npy"):
            path = path + ".npy"
        rec = np.empty(self.n, dtype=[(k, np.asarray(v).dtype) for k, v in self.table.items()])
        for k, v in self.table.items():
            rec[k] = v
        _atomic_write(path, lambda fh: np.save(fh, rec))
        return path

    def to_pandas(self):
        try:
            import pandas as pd
        except ImportError as e:  # pragma: no cover - pandas is optional
            raise ImportError("Results.to_pandas needs pandas (not a quavjax dependency): pip install pandas") from e
        return pd.DataFrame(self.table)


def load_results(path: str) -> Results:
    """Read what Results.to_npz wrote."""
    stem = _stem(path)
    with np.load(stem + ".npz", allow_pickle=False) as z:
        table = {k: z[k] for k in z.files}
    traces = None
    if os.path.exists(stem + ".traces.json"):  # trace part files beside the table, read on access
        with open(stem + ".traces.json") as fh:
            ix = json.load(fh)
        base = os.path.dirname(os.path.abspath(stem))
        specs = {k: (s, np.dtype(d)) for k, (s, d) in ix["specs"].items()}
        small = {k: np.asarray(v, dtype=d) for k, (v, d) in ix["small"].items()}
        traces = TraceParts(small, [os.path.join(base, q) for q in ix["parts"]], specs,
                            run_key=ix["run_key"], trace_key=ix["trace_key"])
    elif os.path.exists(stem + ".traces.npz"):
        with np.load(stem + ".traces.npz", allow_pickle=False) as z:
            traces = {k: z[k] for k in z.files}
    meta = {}
    if os.path.exists(stem + ".json"):
        with open(stem + ".json") as fh:
            meta = json.load(fh)
    return Results(table=table, traces=traces, metadata=meta)


# --- NaN-safe summary ------------------------------------------------------------------------

PERCENTILES = (1, 5, 25, 50, 75, 95, 99)


def column_stats(x: np.ndarray, mask: Optional[np.ndarray] = None, qs=PERCENTILES) -> dict:
    """Statistics over the finite entries of x[mask]: count (used), excluded (non-finite), mean,
    std, min, max, and percentiles (linear interpolation), each with the count it rests on."""
    x = np.asarray(x, dtype=np.float64)
    if mask is not None:
        x = x[mask]
    fin = np.isfinite(x)
    v = x[fin]
    out: dict[str, Any] = {"count": int(v.size), "non_finite": int(x.size - v.size)}
    if v.size == 0:
        out.update({"mean": None, "std": None, "min": None, "max": None,
                    "percentiles": {f"p{q}": None for q in qs}})
        return out
    out.update({
        "mean": float(np.mean(v)),
        "std": float(np.std(v, ddof=1)) if v.size > 1 else 0.0,
        "min": float(np.min(v)),
        "max": float(np.max(v)),
        "percentiles": {f"p{q}": float(np.percentile(v, q)) for q in qs},
    })
    return out


def summary(results: Results, tol: Optional[float] = 0.05, metric: str = "max_e1_after", qs=PERCENTILES) -> dict:
    """Counts of ok / diverged / non-finite, and per-metric statistics over the ok samples with
    finite values only (each with its count). With tol: the success count, ok and
    ``metric`` <= tol (default: max ||e1|| after the settling time within tol metres)."""
    t = results.table
    ok = t["status"] == 0
    counts = results.counts()
    fs = t["fail_step"][~ok]
    counts["first_failure_step"] = int(fs.min()) if fs.size else None
    names = results.metric_names or [k for k in t if k not in ("sample_index", "status", "fail_step", "fail_time")]
    stats = {k: column_stats(t[k], ok, qs) for k in names if k in t}
    out = {"counts": counts, "metrics": stats, "percentile_levels": list(qs)}
    if tol is not None:
        if metric not in t:
            raise ValueError(f"summary: metric {metric!r} is not a column; columns: {sorted(t)}")
        val = np.asarray(t[metric], dtype=np.float64)
        success = ok & np.isfinite(val) & (val <= tol)
        out["success"] = {
            "metric": metric, "tol": float(tol), "successes": int(success.sum()), "n": counts["n"],
            "rate": float(success.mean()) if counts["n"] else None,
            "settle_time": results.metadata.get("settle_time"),
        }
    return out


def format_summary(s: dict) -> str:
    c = s["counts"]
    lines = [f"samples {c['n']}: ok {c['ok']}, diverged {c['diverged']}, non-finite {c['non_finite']}"
             + (f", unfinished (max_steps) {c['unfinished']}" if c.get("unfinished") else "")]
    if "success" in s:
        sc = s["success"]
        lines.append(f"success ({sc['metric']} <= {sc['tol']}): {sc['successes']}/{sc['n']}")
    lines.append(f"{'metric':<16}{'count':>8}{'mean':>12}{'p5':>12}{'p50':>12}{'p95':>12}{'max':>12}")
    for k, v in s["metrics"].items():
        if v["count"] == 0:
            lines.append(f"{k:<16}{0:>8}  (no finite values)")
            continue
        p = v["percentiles"]
        lines.append(
            f"{k:<16}{v['count']:>8}{v['mean']:>12.4g}{p.get('p5', float('nan')):>12.4g}"
            f"{p.get('p50', float('nan')):>12.4g}{p.get('p95', float('nan')):>12.4g}{v['max']:>12.4g}"
        )
    return "\n".join(lines)
