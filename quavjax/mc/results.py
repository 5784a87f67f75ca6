"""The per-sample table of a Monte Carlo run, its files, and a NaN-safe summary.

Files of ``results.to_npz("run.npz")``:
  run.npz          the table: one 1-D array per column, all of length N (no pickles), so
                   ``pandas.DataFrame(dict(np.load("run.npz")))`` is the table (pandas reads an
                   NpzFile without dict() as a list of names);
  run.json         metadata: config, seed and spec (under "meta"), versions, git revision, timing;
  run.traces.npz   the decimated traces, if any were saved.
``results.to_npy("run.npy")`` writes the table as one structured array instead, for which
``pandas.DataFrame(np.load("run.npy"))`` is the one-liner.
"""

from __future__ import annotations

import dataclasses
import json
import os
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


def _atomic_save_npz(path, arrays: dict):
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _atomic_write_text(path, text: str):
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _stem(path: str) -> str:
    return path[:-4] if path.endswith(".npz") else path


@dataclasses.dataclass
class Results:
    """table: column name -> (N,) NumPy array (parameters, sample_index, metrics, status,
    fail_step, fail_time). traces: dict of arrays (t (T,), sample_index (M,), selected_by (M,),
    status, fail_step, and per-signal (M, T) or (M, T, 3)) or None. metadata: JSON-able dict."""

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
        if self.traces is not None:
            _atomic_save_npz(stem + ".traces.npz", self.traces)
        _atomic_write_text(stem + ".json", json.dumps(self.metadata, indent=1, sort_keys=True, default=repr))
        return stem + ".npz"

    def to_npy(self, path: str) -> str:
        """The table as one structured (record) array: ``pd.DataFrame(np.load(path))`` works."""
        if not path.endswith(".npy"):
            path = path + ".npy"
        rec = np.empty(self.n, dtype=[(k, np.asarray(v).dtype) for k, v in self.table.items()])
        for k, v in self.table.items():
            rec[k] = v
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "wb") as fh:
            np.save(fh, rec)
        os.replace(tmp, path)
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
    if os.path.exists(stem + ".traces.npz"):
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
