"""The result store (quavjax/mc/store.py): the run key in every chunk (foreign chunks refused,
keyless ones recomputed), two writers on one out_dir, stale temp files of dead writers only,
and traces re-run and written in parts of at most one chunk (bitwise the one-chunk run's).

Small runs: N = 32, t_final = 0.2, dt = 0.01, block 8, one device."""

import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import quavjax.mc as mc
from quavjax.mc import engine, store
from quavjax.mc.results import _HOST, TraceParts

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N = 32
KW = dict(t_final=0.2, dt=0.01, block_size=8, chunk_size=8, progress=False, devices=1)
SPEC = {"fields": {"kappa1": {"kind": "uniform", "low": 2, "high": 20},
                   "K": {"kind": "uniform", "low": 0, "high": 1}}}


def batch(seed=0):
    return mc.sample(SPEC, N, seed=seed)


def _same(a, b, keys=None):
    for k in keys or list(a):
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), k


@pytest.fixture(scope="module")
def single():
    """The reference: one process, no out_dir."""
    return mc.simulate_batch(batch(0), **KW)


def _key(d):
    import json

    return json.loads((d / "manifest.json").read_text())["key"]


def test_foreign_chunk_is_refused(tmp_path, single):
    a, b = tmp_path / "seed0", tmp_path / "seed1"
    mc.simulate_batch(batch(0), **KW, out_dir=str(a))
    mc.simulate_batch(batch(1), **KW, out_dir=str(b))
    with np.load(a / "chunk_000002.npz") as z:
        assert str(z[store.RUN_KEY]) == _key(a)  # the run key is in every chunk
    shutil.copy(b / "chunk_000001.npz", a / "chunk_000001.npz")  # another seed's chunk copied in
    with pytest.raises(ValueError, match="chunk_000001.npz") as e:
        mc.simulate_batch(batch(0), **KW, out_dir=str(a))
    assert _key(a) in str(e.value) and _key(b) in str(e.value)
    assert isinstance(e.value, store.ForeignChunkError)
    # this run's chunk 0 copied over chunk 1: the key fits, the rows do not
    shutil.copy(a / "chunk_000000.npz", a / "chunk_000001.npz")
    with pytest.raises(ValueError, match="chunk_000001.npz.*rows of another chunk"):
        mc.simulate_batch(batch(0), **KW, out_dir=str(a))
    # removed, it is recomputed, and the run is the single-process run bitwise
    os.remove(a / "chunk_000001.npz")
    again = mc.simulate_batch(batch(0), **KW, out_dir=str(a))
    assert again.metadata["timing"]["chunks_computed"] == 1
    _same(again.table, single.table)


def test_keyless_chunk_is_recomputed(tmp_path, single):
    d = tmp_path / "run"
    mc.simulate_batch(batch(0), **KW, out_dir=str(d))
    p = d / "chunk_000003.npz"
    with np.load(p) as z:  # as an older quavjax wrote it: no run key
        cols = {k: z[k] for k in z.files if k != store.RUN_KEY}
    np.savez(p, **cols)
    with pytest.warns(RuntimeWarning, match="without a run key"):
        r = mc.simulate_batch(batch(0), **KW, out_dir=str(d))
    assert r.metadata["timing"]["chunks_computed"] == 1 and r.metadata["timing"]["chunks_loaded"] == 3
    _same(r.table, single.table)
    with np.load(p) as z:
        assert str(z[store.RUN_KEY]) == _key(d)  # overwritten with the key
    st = store.ChunkStore(str(d), key=_key(d), n_chunks=4, config={})
    assert st.finished() == [0, 1, 2, 3]


_WRITER = textwrap.dedent("""
    import os, sys, time
    sys.path.insert(0, {root!r})
    import quavjax.mc as mc
    out, mine, go = sys.argv[1], sys.argv[2], sys.argv[3]
    b = mc.sample({spec!r}, {n}, seed=0)
    open(mine, "w").close()
    while not os.path.exists(go):  # both writers start together
        time.sleep(0.01)
    r = mc.simulate_batch(b, **{kw!r}, out_dir=out, on_chunk=lambda i, n: time.sleep(0.05))
    r.to_npz(mine + ".npz")
""")


def test_two_writers_on_one_out_dir(tmp_path, single):
    out = tmp_path / "shared"
    script = tmp_path / "writer.py"
    script.write_text(_WRITER.format(root=ROOT, spec=SPEC, n=N, kw=KW))
    go = tmp_path / "go"
    ready = [tmp_path / f"w{j}" for j in range(2)]
    procs = [subprocess.Popen([sys.executable, str(script), str(out), str(r), str(go)], stderr=subprocess.PIPE,
                              text=True) for r in ready]
    try:
        import time

        t0 = time.time()
        while not all(r.exists() for r in ready) and time.time() - t0 < 60:
            time.sleep(0.01)
        go.touch()
        errs = [p.communicate(timeout=120)[1] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [0, 0], errs
    for r in ready:  # each writer's own result is the single-process run's
        _same(mc.load_results(str(r) + ".npz").table, single.table)
    # the store is complete and correct: every chunk with the key, the saved table bitwise
    key = _key(out)
    st = store.ChunkStore(str(out), key=key, n_chunks=4, config={})
    assert st.finished() == [0, 1, 2, 3]
    _same(mc.load_results(str(out / "results.npz")).table, single.table)
    assert not list(out.glob("*.tmp-*"))
    resumed = mc.simulate_batch(batch(0), **KW, out_dir=str(out))
    assert resumed.metadata["timing"]["chunks_computed"] == 0
    _same(resumed.table, single.table)


def test_stale_temp_of_a_dead_writer_only(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # exited and reaped: its pid is not alive
    assert not store.pid_alive(dead.pid) and store.pid_alive(os.getpid())
    names = {
        "dead": f"chunk_000000.npz.tmp-{_HOST}-{dead.pid}-0123abcd",
        "legacy_dead": f"chunk_000001.npz.tmp-{dead.pid}",  # the older name: pid only
        "live": f"chunk_000002.npz.tmp-{_HOST}-{os.getpid()}-4567ef01",
        "other_host": f"chunk_000003.npz.tmp-elsewhere{_HOST}-{dead.pid}-89ab",
    }
    for v in names.values():
        (d / v).write_bytes(b"partial")
    store.ChunkStore(str(d), key="k" * 64, n_chunks=4, config={})
    left = {p.name for p in d.iterdir()}
    assert names["dead"] not in left and names["legacy_dead"] not in left
    assert names["live"] in left and names["other_host"] in left  # a live writer's, another host's: kept
    # the manifest is claimed once: a second run's store on this out_dir is refused
    with pytest.raises(ValueError, match="holds a different run"):
        store.ChunkStore(str(d), key="j" * 64, n_chunks=4, config={})
    assert store._claim(str(d / "x.json"), "{}") and not store._claim(str(d / "x.json"), "{}")


def test_traces_in_parts_bitwise_and_bounded(tmp_path, monkeypatch):
    tw = dict(save_traces=N, worst_traces=4)
    one = mc.simulate_batch(batch(0), **{**KW, "chunk_size": N}, **tw)  # one chunk: one part
    assert isinstance(one.traces, dict) and len(one.traces["sample_index"]) == N + 4

    rows_per_call, part_sizes = [], []
    run_local, trace_part = engine._run_local, engine._trace_part

    def counting_run(*a, every=None, **k):
        if every is not None:
            rows_per_call.append(len(a[0].kappa1))
        return run_local(*a, every=every, **k)

    def counting_part(idx, *a, **k):
        part_sizes.append(len(idx))
        return trace_part(idx, *a, **k)

    monkeypatch.setattr(engine, "_run_local", counting_run)
    monkeypatch.setattr(engine, "_trace_part", counting_part)
    mem = mc.simulate_batch(batch(0), **KW, **tw)  # 4 chunks of 8, no out_dir
    assert part_sizes == [8, 8, 8, 8, 4] and max(rows_per_call) == 8  # one part of <= chunk_size at a time
    assert isinstance(mem.traces, dict)
    _same(mem.traces, one.traces)

    part_sizes.clear()
    d = tmp_path / "run"
    disk = mc.simulate_batch(batch(0), **KW, **tw, out_dir=str(d))
    assert part_sizes == [8, 8, 8, 8, 4]
    tr = disk.traces
    assert isinstance(tr, TraceParts) and [len(p["e1_norm"]) for p in tr.iter_parts()] == [8, 8, 8, 8, 4]
    assert len(list(d.glob("traces_*.npz"))) == 5
    _same(tr, one.traces)
    assert tr["reproduces_table"].all()
    back = mc.load_results(str(d / "results.npz"))  # an index of the parts, read on access
    assert isinstance(back.traces, TraceParts)
    _same(back.traces, one.traces)
    copy = mc.load_results(back.to_npz(str(tmp_path / "elsewhere" / "r.npz")))  # streamed into one file
    assert isinstance(copy.traces, dict)
    _same(copy.traces, one.traces)
    # resume: chunks and trace parts loaded, nothing re-run
    part_sizes.clear()
    rows_per_call.clear()
    again = mc.simulate_batch(batch(0), **KW, **tw, out_dir=str(d))
    assert part_sizes == [] and rows_per_call == [] and again.metadata["timing"]["chunks_loaded"] == 4
    _same(again.traces, one.traces)
    # a trace part of another run is refused on access
    with np.load(tr.paths[0]) as z:
        cols = {k: z[k] for k in z.files}
    np.savez(tr.paths[0], **{**cols, store.RUN_KEY: np.array("f" * 64)})
    with pytest.raises(ValueError, match="belongs to another run"):
        back.traces["e1_norm"]
