"""benchmarks/gpu_bench.py runs end to end on the CPU at tiny sizes (no GPU is lent to CI): one
row per (N, dtype, kind), each with its rate, compile and warm times, memory and its source,
the achieved error of the time-to-answer rows, the device fields, and the target line."""

import json
import math
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_bench.py"
sys.path.insert(0, str(SCRIPT.parent))

import gpu_bench  # noqa: E402  (imports no JAX: the rows run in their own processes)

NS, DTYPES = (256, 512), ("float32", "float64")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu-bench")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    # one persistent compilation cache for the rows, and one chunk / block shape for both N, so the
    # N = 512 rows load the N = 256 rows' programs instead of compiling again (the script records it)
    env["JAX_COMPILATION_CACHE_DIR"] = str(out / "jaxcache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    for k in ("XLA_FLAGS", "QUAVJAX_XLA", "JAX_NUM_CPU_DEVICES", "JAX_ENABLE_X64"):
        env.pop(k, None)
    cmd = [sys.executable, str(SCRIPT), "--n", ",".join(map(str, NS)), "--dtype", ",".join(DTYPES), "--steps", "50",
           "--quick", "--chunk-size", "256", "--block-size", "128", "--answer-t-final", "1", "--out", str(out)]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    return p, out


def test_exit_code_and_files(run):
    p, out = run
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-3000:]
    assert len(list(out.glob("gpu-bench-*.json"))) == 1 and len(list(out.glob("gpu-bench-*.md"))) == 1
    assert "| kernel | float32 | 256 |" in p.stdout  # the table is printed as it goes


def _doc(out):
    return json.loads(next(out.glob("gpu-bench-*.json")).read_text())


def test_rows(run):
    doc = _doc(run[1])
    keys = [(r["n"], r["dtype"], r["kind"]) for r in doc["rows"]]
    assert sorted(keys) == sorted((n, d, k) for n in NS for d in DTYPES for k in gpu_bench.KINDS)
    for r in doc["rows"]:
        where = f"{r['kind']} {r['dtype']} {r['n']}: {r.get('error')}"
        assert r["status"] == "ok", where
        assert math.isfinite(r["rate"]) and r["rate"] > 0, where
        assert math.isfinite(r["compile_s"]) and r["compile_s"] >= 0, where
        assert math.isfinite(r["first_call_s"]) and r["first_call_s"] > 0, where
        assert math.isfinite(r["warm_s"]) and r["warm_s"] > 0 and r["warm_reps"] >= 1, where
        assert r["peak_memory_bytes"] > 0 and "host peak RSS" in r["memory_source"], where
        assert r["devices"] >= 1 and r["chunk_size"] >= 1, where
        assert r["dtype_run"] == r["dtype"], where  # x64 really on in the float64 rows' processes
        if r["kind"] == "answer":  # dopri5 at rtol 1e-4 gives ~1e-4 m (bench.py: 6.6e-5 m over 20 s)
            assert 0 < r["achieved_error"] < 1e-3, where
            assert r["error_n_compared"] >= 1 and "DOP853" in r["check_reference"], where
            assert r["table_check_max_rel"] < 1e-2, where
        elif r["kind"] == "batch":
            assert (r["chunk_size"], r["block_size"]) == (256, 128), where
        else:
            assert r["finite_fraction"] == 1.0, where


def test_device_fields(run):
    m = _doc(run[1])["machine"]
    assert m["platform"] == "cpu" and m["device_kind"] and m["device_count"] >= 1
    assert m["jax"] and m["jaxlib"] and "xla_flags" in m["xla"]
    assert "nvidia_smi" in m  # None here: no driver
    assert m["compilation_cache_dir"]  # recorded, since compile times may then be cache loads


def test_markdown_target_line(run):
    md = next(run[1].glob("gpu-bench-*.md")).read_text()
    assert "H100 target" in md and ">= 1e9 sample-steps/s" in md and "not a GPU: target not evaluated" in md
    assert md.count("\n| answer |") == len(NS) * len(DTYPES)
    assert "host peak RSS" in md


def test_gpu_layout_and_parsing():
    assert gpu_bench._parse_ns("1e5,1e6, 1e7") == [100_000, 1_000_000, 10_000_000]
    with pytest.raises(Exception):
        gpu_bench._parse_ns("1.5")
    # a GPU: equal chunks of at most 2^20 samples per device, one block per device share
    assert gpu_bench.layout(10_000_000, 1, True, "auto", "auto") == (1_000_000, 1_000_000)
    assert gpu_bench.layout(100_000, 1, True, "auto", "auto") == (100_000, 100_000)
    assert gpu_bench.layout(10_000_000, 8, True, "auto", "auto") == (5_000_000, 625_000)
    # a CPU: simulate_batch's own defaults
    assert gpu_bench.layout(100_000, 2, False, "auto", "auto") == (16384, 1024)
    assert gpu_bench.layout(300, 2, False, 4096, 64) == (300, 64)


def test_budget_prediction_and_oom():
    prev = {"kind": "batch", "dtype": "float32", "n": 1000, "status": "ok", "process_s": 10.0, "warm_s": 1.0,
            "warm_reps": 2, "first_call_rows": 1000, "first_exec_s": None}
    # fixed 7 s; at N = 1e4 one pass is 10 s: first chunk (10) + the one mandatory warm run (10); a
    # second warm run would start at ~27 s, past a 20 s time limit
    assert gpu_bench._predict([prev], "batch", "float32", 10_000, reps=2, time_limit=20.0) == pytest.approx(27.0)
    assert gpu_bench._predict([prev], "batch", "float64", 10_000, reps=2, time_limit=20.0) is None
    assert gpu_bench._is_oom(RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate"))
    assert gpu_bench._is_oom(MemoryError()) and not gpu_bench._is_oom(ValueError("bad"))
