"""One campaign over several worker processes (submitit's local executor): a killed worker loses
only its in-flight chunk, a rerun computes only the missing chunks, no chunk is computed twice,
and the gathered table is bitwise the single-process run's (issue 15)."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import quavjax.mc as mc
from quavjax.mc import campaign

SPEC = {"fields": {"kappa1": {"kind": "uniform", "low": 2.0, "high": 6.0},
                   "m": {"kind": "uniform", "low": 0.4, "high": 0.6}}}
KW = dict(t_final=4.0, dt=1e-3, block_size=128)
N, SEED, CHUNK = 4096, 5, 256  # 16 chunks, 4 per worker


def _killer(out_dir, victim, killed):
    """SIGKILL worker `victim` as soon as it has written its first chunk."""
    t0 = time.time()
    while time.time() - t0 < 240:
        for w in campaign.status(out_dir)["workers"]:
            if w["worker"] == victim and len(w["computed"]) >= 1:
                killed.update(pid=w["pid"], done_at_kill=list(w["computed"]), chunks=list(w["chunks"]))
                os.kill(w["pid"], signal.SIGKILL)
                return
        time.sleep(0.02)


def test_campaign_killed_worker_rerun_bitwise(tmp_path):
    out = str(tmp_path / "store")
    killed = {}

    def on_submit(jobs, shares):
        assert len(jobs) == 4 and sorted(i for s in shares for i in s) == list(range(16))
        threading.Thread(target=_killer, args=(out, 0, killed), daemon=True).start()

    with pytest.raises(campaign.CampaignIncomplete) as e:
        campaign.run_campaign(SPEC, N, SEED, out_dir=out, workers=4, chunk_size=CHUNK, poll_s=0.1,
                              on_submit=on_submit, **KW)
    missing = e.value.missing
    assert killed, "worker 0 was never seen running"
    # only the killed worker's unfinished chunks are missing; what it finished is kept
    assert missing and set(missing) <= set(killed["chunks"]) - set(killed["done_at_kill"])
    s0 = campaign.status(out)
    assert s0["launch"] == "launch_0"
    by = {w["worker"]: w for w in s0["workers"]}
    assert by[0]["state"] == "lost" and "worker 0" in str(e.value)
    assert all(by[k]["state"] == "done" and sorted(by[k]["computed"]) == sorted(by[k]["chunks"]) for k in (1, 2, 3))
    first = [i for w in s0["workers"] for i in w["computed"]]
    assert len(first) == len(set(first)) == 16 - len(missing)  # no chunk computed twice

    res = campaign.run_campaign(SPEC, N, SEED, out_dir=out, workers=2, chunk_size=CHUNK, poll_s=0.1, **KW)
    s1 = campaign.status(out)
    assert s1["launch"] == "launch_1"
    second = [i for w in s1["workers"] for i in w["computed"]]
    assert sorted(second) == sorted(missing)  # the rerun computed exactly the missing chunks
    assert not set(first) & set(second)
    assert all(w["state"] == "done" for w in s1["workers"]) and s1["samples_done"] == len(missing) * CHUNK
    assert res.metadata["timing"]["chunks_computed"] == 0  # the gather computes nothing
    launches = res.metadata["campaign"]["launches"]
    assert [ln["launch"] for ln in launches] == ["launch_0", "launch_1"]
    assert launches[0]["workers"][0]["state"] == "lost"
    assert not os.path.exists(os.path.join(out, "campaign.json"))  # the launcher's claim released

    ref = mc.run(SPEC, N, SEED, progress=False, **KW)  # one process, default chunking and devices
    assert set(ref.table) == set(res.table)
    for k, v in ref.table.items():
        assert v.dtype == res.table[k].dtype and np.array_equal(v, res.table[k], equal_nan=True), k
    assert res.counts()["n"] == N

    # the status command, from another process
    txt = subprocess.run([sys.executable, "-m", "quavjax.mc.campaign", "status", out], capture_output=True,
                         text=True, check=True).stdout
    assert "launch_1" in txt and "worker 0" in txt and "done" in txt and "samples/s" in txt

    # a third call finds everything there: nothing is submitted
    again = campaign.run_campaign(SPEC, N, SEED, out_dir=out, workers=2, chunk_size=CHUNK,
                                  on_submit=lambda *a: pytest.fail("submitted although complete"), **KW)
    assert np.array_equal(again.table["max_e1"], res.table["max_e1"], equal_nan=True)
    assert campaign.status(out)["launch"] == "launch_1"

    # another campaign (another seed) is refused by the store before any worker starts
    with pytest.raises(ValueError, match="holds a different run"):
        campaign.run_campaign(SPEC, N, SEED + 1, out_dir=out, workers=2, chunk_size=CHUNK,
                              on_submit=lambda *a: pytest.fail("submitted into a foreign store"), **KW)


def test_campaign_launcher_claim_and_arguments(tmp_path):
    out = tmp_path / "store"
    out.mkdir()
    # a live launcher on this host holds the store: refused, naming it
    (out / "campaign.json").write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "workers": 3}))
    with pytest.raises(RuntimeError, match="held by a campaign launcher"):
        campaign.run_campaign(SPEC, 64, 0, out_dir=str(out), workers=2, t_final=0.1, dt=1e-2)
    # a dead launcher's claim is taken over (and released at the end)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / "campaign.json").write_text(json.dumps({"host": socket.gethostname(), "pid": dead.pid, "workers": 3}))
    r = campaign.run_campaign(SPEC, 64, 0, out_dir=str(out), workers=1, t_final=0.1, dt=1e-2, chunk_size=32)
    assert r.counts()["n"] == 64 and not (out / "campaign.json").exists()
    for bad, match in (({"workers": 0}, "workers must be an int >= 1"), ({"out_dir": None}, "needs out_dir"),
                       ({"devices": 1}, "sets \\['devices'\\] itself"), ({"executor": "pbs"}, "executor must be")):
        kw = dict(dict(out_dir=str(tmp_path / "other"), workers=1, t_final=0.1, dt=1e-2), **bad)
        with pytest.raises(ValueError, match=match):
            campaign.run_campaign(SPEC, 64, 0, **kw)


def test_worker_devices_keep_the_layout():
    c = campaign.plan(SPEC, 10_000, 0, out_dir="/tmp/x", chunk_size=4096, block_size=1024)
    assert (c.chunk, c.n_chunks) == (4096, 3)
    # 4 blocks per chunk: 1, 2 or 4 devices keep the layout, 8 would make 8192-sample chunks
    assert [campaign.worker_devices(c, a) for a in (1, 2, 3, 4, 8)] == [1, 2, 2, 4, 4]
    c = campaign.plan(SPEC, 10_000, 0, out_dir="/tmp/x", chunk_size=5000, block_size=1000)
    assert (c.chunk, c.n_chunks) == (5000, 2)  # 5 blocks: only 1 or 5 devices
    assert [campaign.worker_devices(c, a) for a in (2, 4, 5, 8)] == [1, 1, 5, 5]


def test_campaign_from_the_command_line(tmp_path):
    """``mc.workers=2``: the same table as the in-process command, and the campaign recorded."""
    env = dict(os.environ, MPLBACKEND="Agg")
    base = ["experiment=robustness", "mc.n_samples=2048", "integrator.t_final=1", "mc.check_accuracy=0",
            "mc.save_traces=4", "mc.worst_traces=0", "mc.chunk_size=1024"]
    tables = {}
    for w in (0, 2):
        run = tmp_path / f"w{w}"
        r = subprocess.run([sys.executable, "-m", "quavjax", *base, f"mc.workers={w}", f"hydra.run.dir={run}"],
                           capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        tables[w] = mc.load_results(str(run / "mc_results.npz"))
    assert (tmp_path / "w2" / "campaign" / "manifest.json").exists()
    camp = tables[2].metadata["campaign"]
    assert camp["n_chunks"] == 2 and [w["state"] for w in camp["launches"][0]["workers"]] == ["done", "done"]
    for k, v in tables[0].table.items():
        assert np.array_equal(v, tables[2].table[k], equal_nan=True), k
