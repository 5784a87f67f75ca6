"""The results table as Parquet: every column with its dtype and unit, the run metadata in the
schema, the README's one-liners (pandas, polars, pyarrow) on a file simulate_batch wrote, and a
bitwise round trip through load_results (NaN payloads, -0.0, inf; traces found beside it).

pandas and polars are imported inside the tests, not skipped: CI installs the 'tables' extra,
so a missing one is a failure."""

import json
import os

import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest

import quavjax.mc as mc
from quavjax.mc import metrics as metrics_mod
from quavjax.mc import results as results_mod
from quavjax.mc.status import STATUS_NAMES
from quavjax.params import VECTOR_FIELDS, field_names

KW = dict(t_final=0.05, dt=0.01, chunk_size=8, block_size=4, progress=False, devices=1)


def _batch(n=6):
    spec = {"fields": {"kappa1": {"kind": "uniform", "low": 2, "high": 20},
                       "K": {"kind": "uniform", "low": 0, "high": 1}}}
    return mc.sample(spec, n, seed=3)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A small simulate_batch with an out_dir (the engine writes results.npz and results.parquet),
    every registered metric, and traces kept as part files beside the table."""
    d = tmp_path_factory.mktemp("readme") / "run1"  # the README's folder name
    res = mc.simulate_batch(_batch(), **KW, metrics=sorted(metrics_mod.REGISTRY), save_traces=2,
                            out_dir=str(d), meta={"seed": 3})
    return d, res


def _bits(a):
    a = np.ascontiguousarray(a)
    return a.view(np.uint8) if a.dtype != bool else a


def _same_tables(a: dict, b: dict):
    assert list(a) == list(b)
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape, (k, x.dtype, y.dtype)
        assert np.array_equal(_bits(x), _bits(y)), k  # bit for bit: NaN payloads, -0.0


# --- units: one entry per Params field and per column a metric of the engine can produce -----


def test_every_param_field_and_metric_column_has_a_unit():
    assert set(results_mod.PARAM_UNITS) == set(field_names())
    # what each metric class of the registry produces (one compile-free shape pass per metric set)
    from quavjax import sim
    from quavjax.mc.engine import _output_names

    b = _batch(2)
    host = {f: np.asarray(getattr(b, f)) for f in field_names()}
    setup = sim.make_setup()
    growth = metrics_mod.GrowthRate.for_run()
    static = dict(dt=0.01, n_steps=5, model="intermediary", law="scalar", compensated=False, unroll=1)
    dtype = jnp.result_type(float)
    names = _output_names(host, None, setup, jnp.asarray(1e6, dtype), dtype,
                          {**static, "metrics": metrics_mod.resolve([*sorted(metrics_mod.REGISTRY), growth])})
    metric_cols = [k for k in names if k not in ("status", "fail_step")]
    assert {"rms_e1", "ultimate_rms_e1", "growth_rate", "growth_flow_rate"} <= set(metric_cols)
    missing_unit = [k for k in metric_cols if k not in metrics_mod.UNITS]
    missing_desc = [k for k in metric_cols if k not in results_mod.METRIC_DESCRIPTIONS]
    assert not missing_unit, f"metrics without a unit in metrics.UNITS: {missing_unit}"
    assert not missing_desc, f"metrics without a description in results.METRIC_DESCRIPTIONS: {missing_desc}"
    for k in metric_cols + list(results_mod.FIXED_COLUMNS) + ["K_x", "inertia_z", "kappa1", "dist_seed"]:
        unit, desc = mc.column_unit(k)
        assert unit is not None and desc, k
    assert mc.column_unit("K_y") == ("kg/s", "parameter K (y axis): aerodynamic damping diag(Kx, Ky, Kz) (2.3)")
    assert mc.column_unit("my_metric")[0] is None  # a user's metric: no unit invented
    assert mc.column_unit("my_metric", {"my_metric": "m"})[0] == "m"  # the run's recorded units first


# --- the engine's files and the one-liners ----------------------------------------------------


def test_engine_writes_parquet_beside_npz_and_the_one_liners(run_dir, monkeypatch):
    import pandas as pd
    import polars as pl

    d, res = run_dir
    assert (d / "results.npz").is_file() and (d / "results.parquet").is_file()
    assert not list(d.glob("*.tmp-*"))
    monkeypatch.chdir(d.parent)
    # the README's one-liners, as written there
    df = pd.read_parquet("run1/results.parquet")
    dl = pl.read_parquet("run1/results.parquet")
    field_md = pq.read_schema("run1/results.parquet").field("max_e1").metadata
    meta = json.loads(pq.read_schema("run1/results.parquet").metadata[b"quavjax"])
    codes = json.loads(pq.read_schema("run1/results.parquet").metadata[b"quavjax.status_codes"])
    back = mc.load_results("run1/results.parquet")

    assert field_md == {b"description": b"max ||e1|| over the run", b"unit": b"m"}
    assert codes == {"0": "ok", "1": "diverged", "2": "non-finite", "3": "unfinished"}
    _same_tables(back.table, res.table)
    monkeypatch.chdir(d)
    assert list(df.columns) == list(res.table) == dl.columns and len(df) == len(dl) == res.n == 6
    for k, v in res.table.items():
        assert df[k].dtype == v.dtype, k  # float32 stays float32, status int8, ...
        np.testing.assert_array_equal(df[k].to_numpy(), v, err_msg=k)
        np.testing.assert_array_equal(dl[k].to_numpy(), v, err_msg=k)
    assert str(dl["status"].dtype) == "Int8" and str(dl["max_e1"].dtype) == "Float32"
    assert meta == json.loads((d / "results.json").read_text())  # the same metadata as the npz's .json
    assert meta["meta"]["seed"] == 3 and meta["config"]["n"] == 6
    schema = pq.read_schema("results.parquet")
    assert json.loads(schema.metadata[b"quavjax.status_codes"]) == {str(k): v for k, v in STATUS_NAMES.items()}
    units = json.loads(schema.metadata[b"quavjax.units"])
    assert set(units) == set(res.table)  # every column of an engine run has a unit
    assert units["K_x"] == "kg/s" and units["max_U"] == "m/s²" and units["fail_time"] == "s"
    assert units["status"] == "" and units["cmd_zeta"] == "1"
    for f in schema:
        assert f.metadata[b"unit"].decode() == units[f.name] and f.metadata[b"description"], f.name
        assert not f.nullable


def test_load_parquet_equals_load_npz_with_its_traces(run_dir):
    d, res = run_dir
    a = mc.load_results(str(d / "results.npz"))
    b = mc.load_results(str(d / "results.parquet"))
    _same_tables(b.table, a.table)
    _same_tables(b.table, res.table)
    assert b.metadata == a.metadata
    assert isinstance(b.traces, results_mod.TraceParts)  # the index to_npz wrote, found by the stem
    assert list(b.traces) == list(a.traces)
    for k in a.traces:
        np.testing.assert_array_equal(b.traces[k], a.traces[k], err_msg=k)
    assert all(b.table[k].flags.writeable for k in b.table)
    assert b.params().K.shape == (6, 3)


# --- round trip of an arbitrary table ---------------------------------------------------------


def _odd_results(n=9):
    bits = np.array([0x7FC00001, 0xFFC00000, 0x7F800001], np.uint32).view(np.float32)  # NaN payloads
    f32 = np.concatenate([np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 1.5], np.float32), bits])[:n]
    table = {
        "kappa1": f32,
        "K_x": np.broadcast_to(np.float32(0.25), (n,)),  # a broadcast constant (param_columns)
        "max_e1": np.concatenate([-f32[:6].astype(np.float64),
                                  np.array([0x7FF8000000000001, 0xFFF8000000000000, 0x7FF0000000000001],
                                           np.uint64).view(np.float64)])[:n],
        "sample_index": np.arange(n, dtype=np.int64),
        "status": np.array([0, 1, 2, 3, 0, 0, 0, 0, 0], np.int8)[:n],
        "fail_step": np.full(n, -1, np.int32),
        "flag": np.arange(n) % 2 == 0,
        "my_metric": np.linspace(0, 1, n, dtype=np.float32),
    }
    traces = {"t": np.linspace(0, 1, 5), "sample_index": np.array([0, 4]), "selected_by": np.array(["chosen", "worst"]),
              "e1_norm": np.array([[0.0, np.nan, 1, 2, 3], [np.inf, 0, 0, 0, -0.0]])}
    meta = {"config": {"n": n, "dt": 0.01, "nan": float("nan")}, "status_codes": {0: "ok", 1: "diverged"},
            "units": {"my_metric": "m/s"}, "meta": {"seed": 7, "spec": [1, None, "x"]}}
    return mc.Results(table=table, traces=traces, metadata=meta)


def test_round_trip_is_bitwise(tmp_path):
    r = _odd_results()
    p = r.to_parquet(str(tmp_path / "odd.parquet"))
    assert p == str(tmp_path / "odd.parquet")
    assert sorted(os.listdir(tmp_path)) == ["odd.parquet", "odd.traces.npz"]  # metadata in the schema
    back = mc.load_results(p)
    _same_tables(back.table, r.table)
    via_npz = mc.load_results(r.to_npz(str(tmp_path / "odd.npz")))
    _same_tables(back.table, via_npz.table)
    m = json.loads(json.dumps(r.metadata, default=repr))  # what JSON keeps: NaN, str keys
    assert json.dumps(back.metadata, sort_keys=True) == json.dumps(m, sort_keys=True) \
        == json.dumps(via_npz.metadata, sort_keys=True)
    for k in r.traces:
        assert np.array_equal(_bits(back.traces[k]), _bits(np.asarray(r.traces[k]))), k
    schema = pq.read_schema(p)
    assert schema.field("my_metric").metadata[b"unit"] == b"m/s"  # the run's recorded unit
    assert schema.field("flag").metadata.get(b"unit") is None  # unknown: no unit invented
    assert schema.metadata[b"quavjax.format"] == results_mod.TABLE_FORMAT.encode()
    assert json.loads(schema.metadata[b"quavjax.status_codes"]) == {"0": "ok", "1": "diverged"}
    # polars and pandas see the same dtypes
    import pandas as pd
    import polars as pl

    assert list(pd.read_parquet(p).dtypes.astype(str)) == [str(np.asarray(v).dtype) for v in r.table.values()]
    np.testing.assert_array_equal(r.to_polars()["kappa1"].to_numpy(), r.table["kappa1"])
    assert r.to_polars().schema == pl.read_parquet(p).schema


def test_traces_false_and_overwrite_and_no_partial_file(tmp_path):
    r = _odd_results()
    p = r.to_parquet(str(tmp_path / "t"), traces=False)  # no extension: .parquet added
    assert sorted(os.listdir(tmp_path)) == ["t.parquet"]
    assert mc.load_results(p).traces is None
    r.table["my_metric"] = r.table["my_metric"] + 1
    r.to_parquet(p)  # overwrites atomically
    np.testing.assert_array_equal(mc.load_results(p).table["my_metric"], r.table["my_metric"])
    bad = mc.Results(table={"status": np.zeros((3, 2), np.int8)}, traces=None, metadata={})
    with pytest.raises(ValueError, match="1-D"):
        bad.to_parquet(str(tmp_path / "bad.parquet"))
    assert sorted(os.listdir(tmp_path)) == ["t.parquet", "t.traces.npz"]  # no partial file, no temp


def test_a_trace_parts_table_copied_elsewhere_streams_its_traces(run_dir, tmp_path):
    d, _ = run_dir
    back = mc.load_results(str(d / "results.parquet"))
    p = back.to_parquet(str(tmp_path / "elsewhere" / "r.parquet"))  # the parts are not beside it: one file
    assert os.path.isfile(tmp_path / "elsewhere" / "r.traces.npz")
    copy = mc.load_results(p)
    assert isinstance(copy.traces, dict)
    for k in back.traces:
        np.testing.assert_array_equal(copy.traces[k], back.traces[k], err_msg=k)


def test_vector_fields_have_their_units_per_axis():
    for f in VECTOR_FIELDS:
        for a in "xyz":
            assert mc.column_unit(f"{f}_{a}")[0] == results_mod.PARAM_UNITS[f][0]


def test_the_app_writes_mc_results_parquet_beside_the_npz(tmp_path):
    from quavjax.app import compose
    from quavjax.app.cli import run_experiment

    cfg = compose(["experiment=robustness", "mc.n_samples=8", "mc.save_traces=2", "mc.worst_traces=0",
                   "integrator.t_final=0.2", "integrator.dt=0.01", "integrator.save_dt=0.05", "mc.check_accuracy=0",
                   "jax.cache=false", "progress=false"])
    run_experiment(cfg, str(tmp_path))
    a = mc.load_results(str(tmp_path / "mc_results.npz"))
    b = mc.load_results(str(tmp_path / "mc_results.parquet"))
    _same_tables(b.table, a.table)
    assert b.metadata == a.metadata and "params_replaced_by_uncertainty" in b.metadata
    assert list(b.traces) == list(a.traces)  # mc_results.traces.npz, found by the stem
    for k in a.traces:
        np.testing.assert_array_equal(b.traces[k], a.traces[k], err_msg=k)
