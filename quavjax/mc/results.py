"""The per-sample table of a Monte Carlo run, its files, and a NaN-safe summary.

Files of ``results.to_parquet("run.parquet")`` (the table for the field's tools):
  run.parquet      the table, one column per table column with its exact dtype (float32 stays
                   float32, status int8, ...; NaN and inf are values, not nulls). Each field's
                   metadata gives its unit (b"unit": SI, "1" dimensionless, "" none: a code, an
                   index, or a quantity of no single unit) and a description (b"description");
                   the schema metadata holds the run metadata as JSON (b"quavjax"), the status
                   codes (b"quavjax.status_codes") and every column's unit (b"quavjax.units").
                   ``pd.read_parquet("run.parquet")`` / ``pl.read_parquet("run.parquet")`` is the
                   table; ``pq.read_schema("run.parquet").field("max_e1").metadata`` its unit;
  run.traces.npz / run.traces.json   the traces, as below (``traces=False``: leave them to a
                   to_npz of the same stem).
Files of ``results.to_npz("run.npz")``:
  run.npz          the table: one 1-D array per column, all of length N (no pickles), so
                   ``pandas.DataFrame(dict(np.load("run.npz")))`` is the table (pandas reads an
                   NpzFile without dict() as a list of names);
  run.json         metadata: config, seed and spec (under "meta"), versions, git revision, timing;
  run.traces.npz   the decimated traces, if any were saved, or
  run.traces.json  an index of the trace part files beside it (simulate_batch's out_dir: the
                   traces stay in out_dir/traces_*.npz, read on access; results.TraceParts).
``results.to_npy("run.npy")`` writes the table as one structured array instead, for which
``pandas.DataFrame(np.load("run.npy"))`` is the one-liner. ``load_results`` reads a .parquet or
a .npz (the same table, bit for bit, and the same metadata) with its traces.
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
from .status import STATUS_NAMES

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


# --- units and descriptions of the table's columns (the Parquet file's field metadata) --------
#
# unit: SI, "1" for a dimensionless number, "" for none (a code, an index, or a quantity that
# has no single unit: the description says why). Params fields here (params.py's docstring and
# RANGES give some units in words; this is the table of all of them); metric units in
# metrics.UNITS, the one table of them (simulate_batch also records it in metadata["units"]);
# descriptions of metric columns below. tests/test_parquet.py fails when a Params field, or a
# column a metric of the engine produces, has no entry.

PARAM_UNITS: dict[str, tuple[str, str]] = {
    "kappa1": ("1/s", "backstepping gain kappa1 (3.6)"),
    "kappa2": ("1/s", "backstepping gain kappa2 (3.14)"),
    "gamma": ("1/m", "adaptation gain gamma of the scalar law (3.15) (the unit that makes (3.14)-(3.15) "
                     "consistent, ||varpi||^2 being dimensionless)"),
    "beta": ("1/s", "adaptation decay beta of the scalar law (3.15)"),
    "K": ("kg/s", "aerodynamic damping diag(Kx, Ky, Kz) (2.3)"),
    "m": ("kg", "mass"),
    "g": ("m/s²", "gravity"),
    "p0": ("m", "initial position p(0)"),
    "v0": ("m/s", "initial velocity v(0)"),
    "psi0": ("m/s", "psi_hat(0) of the scalar law (the unit that makes (3.14)-(3.15) consistent)"),
    "yaw": ("rad", "commanded yaw psi of (4.1)"),
    "Gamma": ("1/s²", "matrix-law gain Gamma: dW/dt = Gamma (varpi e2^T - sigma W)"),
    "sigma": ("s", "matrix-law sigma-modification (sigma W has the unit of varpi e2^T)"),
    "thrust_max": ("N", "thrust limit of ideal_attitude (inf = none)"),
    "tilt_max": ("rad", "tilt limit of ideal_attitude (inf = none)"),
    "uz_min": ("m/s²", "floor on Uz before (4.1), ideal_attitude (-inf = none)"),
    "wind": ("m/s²", "constant external acceleration disturbance added to (2.3)"),
    "inertia": ("kg m²", "principal inertia diag(Ix, Iy, Iz), full model"),
    "rotor_b": ("N s²", "rotor thrust coefficient b (2.4), full model"),
    "rotor_d": ("N m s²", "rotor drag coefficient d (2.4), full model"),
    "arm": ("m", "arm length l (2.4), full model"),
    "omega_max": ("rad/s", "rotor-speed limit, full model (inf = none)"),
    "motor_tau": ("s", "first-order motor lag, full model (0 = none)"),
    "kappa3": ("1/s", "attitude gain kappa3 (5.5), full model"),
    "kappa4": ("1/s", "attitude gain kappa4 (5.7), full model"),
    "gamma_a": ("1/rad", "attitude adaptation gain gamma_a (5.8), full model"),
    "beta_a": ("1/s", "attitude adaptation decay beta_a (5.8), full model"),
    "psi_a0": ("rad/s", "psi_hat_a(0) of the attitude law (5.8), full model"),
    "cmd_omega": ("rad/s", "natural frequency of the command filter on (5.3), full model"),
    "cmd_zeta": ("1", "damping ratio of the command filter on (5.3), full model"),
    "gust_std": ("m/s²", "RMS gust acceleration"),
    "gust_omega": ("rad/s", "corner frequency of the gust spectrum"),
    "noise_p": ("m", "position measurement-noise std"),
    "noise_v": ("m/s", "velocity measurement-noise std"),
    "noise_att": ("rad", "attitude measurement-noise std, full model"),
    "noise_rate": ("rad/s", "body-rate measurement-noise std, full model"),
    "noise_period": ("s", "sensor sample period"),
    "delay": ("s", "latency of the p, v measurements (0 = none)"),
    "dist_seed": ("", "seed of the sample's gusts and noise (a whole number)"),
}

METRIC_DESCRIPTIONS: dict[str, str] = {
    "rms_e1": "RMS of ||e1|| = ||p - p_r|| over the n_steps + 1 states",
    "max_e1": "max ||e1|| over the run",
    "final_e1": "||e1|| at t_final (at the last good state if the sample failed)",
    "max_e1_after": "max ||e1|| over t >= settle_time (metadata settle_time; NaN if never reached)",
    "ultimate_e1": "max ||e1|| over the last fraction of the horizon (default 25 %)",
    "ultimate_rms_e1": "RMS of ||e1|| over the last fraction of the horizon (default 25 %)",
    "max_U": "max ||U|| of the requested intermediary control (3.14)",
    "max_thrust": "max thrust u_p (3.3)",
    "max_tilt": "max angle between the realised input acceleration and the vertical (> pi/2: Uz < 0)",
    "time_uz_nonpos": "time with Uz <= 0 (the quadrotor cannot push down)",
    "max_adapt": "max |psi_hat| [m/s] (scalar law) or max ||W_hat||_F [m/s²] (matrix law): no single unit",
    "max_nn": "peak NN term: gamma psi_hat ||varpi||^2 [1/s] (scalar law) or ||W_hat^T varpi|| [m/s²] "
              "(matrix law): no single unit",
    "max_L2": "max of the Lyapunov function L2 (3.22), a sum of m², m²/s² and psi_hat² terms: no single unit",
    "settling_time": "time after which ||e1|| stays <= tol to the end (0: always inside; inf: not settled)",
    "growth_rate": "growth rate of perturbations: (1/tau) log of the spectral radius of the propagator "
                   "over the window (GrowthRate)",
    "growth_rate_norm": "(1/tau) log ||Phi(T, t0)||_2, the finite-time Lyapunov exponent (GrowthRate)",
    "growth_window": "tau, the time the growth-rate window covered (GrowthRate)",
    "growth_rate_early": "growth_rate over the window's first half (GrowthRate)",
    "growth_rate_late": "growth_rate over the window's second half (GrowthRate)",
    "growth_step_mismatch": "max relative difference of the metric's own step and the engine's next state "
                            "(GrowthRate)",
    "growth_flow_rate": "growth rate of the run's own step size, second half against first (GrowthRate)",
}

# the columns simulate_batch adds to every table (n_accepted / n_rejected: integrator="dopri5")
FIXED_COLUMNS: dict[str, tuple[str, str]] = {
    "sample_index": ("", "row of the sample in the batch (0 .. N-1)"),
    "status": ("", "status code; the codes in the schema metadata b'quavjax.status_codes'"),
    "fail_step": ("", "index of the first failed state (-1: none)"),
    "fail_time": ("s", "time of the first failed state, fail_step * dt (NaN: none)"),
    "n_accepted": ("1", "accepted adaptive steps of the sample's block (integrator dopri5)"),
    "n_rejected": ("1", "rejected adaptive steps of the sample's block (integrator dopri5)"),
}


def column_unit(name: str, units: Optional[Mapping] = None) -> tuple[Optional[str], str]:
    """(unit, description) of a table column; unit None where quavjax has none (a user-defined
    metric not in metrics.UNITS). units: the run's recorded metric units (metadata["units"]),
    looked up before metrics.UNITS."""
    from . import metrics as metrics_mod

    if name in FIXED_COLUMNS:
        return FIXED_COLUMNS[name]
    base, axis = name, None
    if name[-2:] in ("_x", "_y", "_z") and name[:-2] in VECTOR_FIELDS:
        base, axis = name[:-2], name[-1]
    if base in PARAM_UNITS:
        u, d = PARAM_UNITS[base]
        return u, f"parameter {base}" + (f" ({axis} axis)" if axis else "") + f": {d}"
    desc = METRIC_DESCRIPTIONS.get(name, "a metric column")
    for table in (units or {}), metrics_mod.UNITS:
        if name in table:
            return str(table[name]), desc
    return None, desc + " (no unit known to quavjax)"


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
    for ext in (".npz", ".parquet"):
        if path.endswith(ext):
            return path[:-len(ext)]
    return path


TABLE_FORMAT = "quavjax-table-1"  # schema metadata b"quavjax.format" of the Parquet table
# pyarrow.parquet.write_table's options: without dictionary encoding, which random float columns
# cannot use, the write is 3-6x faster at the same size (a constant column compresses anyway)
PARQUET_OPTIONS = dict(compression="snappy", use_dictionary=False)


def _status_codes(metadata: dict) -> dict:
    codes = metadata.get("status_codes")
    if not codes:
        codes = STATUS_NAMES
    return {str(k): str(v) for k, v in codes.items()}


def _metadata_json(metadata: dict, **kw) -> str:
    return json.dumps(metadata, sort_keys=True, default=repr, **kw)


def _load_traces(stem: str):
    """The traces beside a table of this stem: an index of part files (read on access), a
    .traces.npz, or None."""
    if os.path.exists(stem + ".traces.json"):  # trace part files beside the table, read on access
        with open(stem + ".traces.json") as fh:
            ix = json.load(fh)
        base = os.path.dirname(os.path.abspath(stem))
        specs = {k: (s, np.dtype(d)) for k, (s, d) in ix["specs"].items()}
        small = {k: np.asarray(v, dtype=d) for k, (v, d) in ix["small"].items()}
        return TraceParts(small, [os.path.join(base, q) for q in ix["parts"]], specs,
                          run_key=ix["run_key"], trace_key=ix["trace_key"])
    if os.path.exists(stem + ".traces.npz"):
        with np.load(stem + ".traces.npz", allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    return None


def _read_parquet(path: str):
    """(table, metadata) of a Parquet table Results.to_parquet wrote: the columns as writable
    NumPy arrays of their stored dtypes, the run metadata from the schema (b"quavjax")."""
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    table = {}
    for name in t.column_names:
        col = t.column(name)
        if col.null_count:
            raise ValueError(f"{path}: column {name!r} has {col.null_count} nulls; a quavjax table has none "
                             f"(NaN is a value)")
        a = col.to_numpy()
        table[name] = a if a.flags.writeable else a.copy()
    raw = (t.schema.metadata or {}).get(b"quavjax")
    return table, (json.loads(raw) if raw is not None else {})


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

    def _write_traces(self, stem: str) -> None:
        """<stem>.traces.json (an index of part files already beside the table) or
        <stem>.traces.npz; atomic each; nothing when there are no traces."""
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

    def to_npz(self, path: str) -> str:
        """Write path (table), <stem>.json (metadata), <stem>.traces.npz (traces); atomic each."""
        stem = _stem(path)
        os.makedirs(os.path.dirname(os.path.abspath(stem)), exist_ok=True)
        _atomic_save_npz(stem + ".npz", self.table)
        self._write_traces(stem)
        _atomic_write_text(stem + ".json", _metadata_json(self.metadata, indent=1))
        return stem + ".npz"

    def to_arrow(self):
        """The table as a pyarrow.Table: every column with its exact dtype (no nulls: NaN and inf
        are values), each field's metadata b"unit" and b"description", the schema metadata
        b"quavjax" (the run metadata, JSON), b"quavjax.status_codes", b"quavjax.units" (JSON
        {column: unit}) and b"quavjax.format"."""
        import pyarrow as pa

        rec_units = self.metadata.get("units") if isinstance(self.metadata.get("units"), Mapping) else None
        fields, arrays, units = [], [], {}
        for k, v in self.table.items():
            a = np.asarray(v)
            if a.ndim != 1:
                raise ValueError(f"to_arrow: column {k!r} has shape {a.shape}; a table column is 1-D")
            arr = pa.array(np.ascontiguousarray(a))  # a broadcast constant is written out
            unit, desc = column_unit(k, rec_units)
            md = {b"description": desc.encode()}
            if unit is not None:
                md[b"unit"] = unit.encode()
                units[k] = unit
            fields.append(pa.field(k, arr.type, nullable=False, metadata=md))
            arrays.append(arr)
        meta = {b"quavjax": _metadata_json(self.metadata).encode(),
                b"quavjax.format": TABLE_FORMAT.encode(),
                b"quavjax.status_codes": json.dumps(_status_codes(self.metadata)).encode(),
                b"quavjax.units": json.dumps(units, ensure_ascii=False).encode()}
        return pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=meta))

    def to_parquet(self, path: str, *, traces: bool = True) -> str:
        """Write <stem>.parquet (the table of to_arrow, atomic: a temp file, fsync, os.replace)
        and, with traces, <stem>.traces.npz / .traces.json as to_npz does (traces=False: leave
        them to a to_npz of the same stem). The run metadata is in the schema, no .json file.
        Returns the .parquet path; ``load_results`` reads it back bit for bit."""
        import pyarrow.parquet as pq

        stem = _stem(path)
        out = stem + ".parquet"
        os.makedirs(os.path.dirname(os.path.abspath(stem)), exist_ok=True)
        table = self.to_arrow()
        _atomic_write(out, lambda fh: pq.write_table(table, fh, **PARQUET_OPTIONS))
        if traces:
            self._write_traces(stem)
        return out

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

    def to_polars(self):
        """The table as a polars.DataFrame (the same dtypes; polars keeps no units)."""
        import polars as pl

        return pl.from_arrow(self.to_arrow())


def load_results(path: str) -> Results:
    """Read what Results.to_npz (path .npz, or no extension) or Results.to_parquet (path
    .parquet) wrote: the table, the metadata (<stem>.json, or the Parquet schema's) and the
    traces beside it (<stem>.traces.json / <stem>.traces.npz, either way)."""
    stem = _stem(path)
    if path.endswith(".parquet"):
        table, meta = _read_parquet(path)
    else:
        with np.load(stem + ".npz", allow_pickle=False) as z:
            table = {k: z[k] for k in z.files}
        meta = {}
        if os.path.exists(stem + ".json"):
            with open(stem + ".json") as fh:
                meta = json.load(fh)
    return Results(table=table, traces=_load_traces(stem), metadata=meta)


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
