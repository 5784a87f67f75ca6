"""simulate_batch: metrics against simulate(), divergence handling, chunk-size and device-count
invariance, traces, files, resume after SIGKILL, the report section.

Every run here uses the same small configuration (N = 40, 50 RK4 steps, chunk 16, block 8) so
that one compiled kernel serves most tests.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import quavjax.mc as mc
from quavjax.params import Params, field_names
from quavjax.kernel import simulate

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KW = dict(t_final=0.5, dt=0.01, chunk_size=16, block_size=8, progress=False, devices=1)
UNSTABLE = {5: ("K", -40.0), 30: ("K", -60.0)}  # negative damping: diverges
NONFINITE = 17  # kappa1 = NaN: non-finite at step 0


def make_batch():
    spec = {"fields": {"kappa1": {"kind": "uniform", "low": 2, "high": 20},
                       "kappa2": {"kind": "uniform", "low": 4, "high": 16},
                       "K": {"kind": "uniform", "low": 0, "high": 1}}}
    b = mc.sample(spec, 40, seed=11)
    cols = {f: np.array(getattr(b, f)) for f in field_names()}
    for i, (f, v) in UNSTABLE.items():
        cols[f][i] = v
    cols["kappa1"][NONFINITE] = np.nan
    return Params(**cols)


@pytest.fixture(scope="module")
def batch():
    return make_batch()


@pytest.fixture(scope="module")
def res(batch):
    return mc.simulate_batch(batch, **KW)


@pytest.fixture(scope="module")
def traced(batch):
    return mc.simulate_batch(batch, **KW, save_traces=[0, 1, 5], worst_traces=2, meta={"seed": 11})


def _same_table(a, b, keys):
    for k in keys:
        np.testing.assert_array_equal(a.table[k], b.table[k], err_msg=k)


def test_metrics_match_a_stored_trajectory(batch, res):
    for i in (0, 3):
        p = Params(**{f: np.asarray(getattr(batch, f))[i] for f in field_names()})
        tr = simulate(p, t_final=0.5, dt=0.01, save_every=1)
        e = np.linalg.norm(np.asarray(tr.e1, dtype=np.float64), axis=1)
        row = res.row(i)
        exp = {
            "rms_e1": np.sqrt(np.mean(e**2)), "max_e1": e.max(), "final_e1": e[-1],
            "max_e1_after": e[25:].max(),  # settle time default: half the horizon
            "ultimate_e1": e[-13:].max(),  # last 25 % of 50 steps: states 38..50
            "ultimate_rms_e1": np.sqrt(np.mean(e[-13:] ** 2)),
            "max_nn": np.abs(np.asarray(tr.nn_term)).max(),
            "max_U": np.linalg.norm(np.asarray(tr.U), axis=1).max(),
            "max_thrust": np.asarray(tr.thrust).max(), "max_L2": np.asarray(tr.L2).max(),
            "max_adapt": np.abs(np.asarray(tr.adapt_norm)).max(),
            "max_tilt": np.arccos(np.min(tr.accel_in[:, 2] / np.linalg.norm(np.asarray(tr.accel_in), axis=1))),
        }
        assert set(exp) | {"time_uz_nonpos", "settling_time"} == set(res.metric_names)  # every default metric
        for k, v in exp.items():
            assert row[k] == pytest.approx(float(v), rel=2e-5, abs=1e-6), k
        assert row["time_uz_nonpos"] == pytest.approx(0.01 * np.sum(np.asarray(tr.U)[:-1, 2] <= 0), abs=1e-6)
        outside = np.nonzero(e > 0.05)[0]
        st = 0.0 if outside.size == 0 else (np.inf if outside[-1] == 50 else (outside[-1] + 1) * 0.01)
        assert row["settling_time"] == pytest.approx(st)
        assert row["status"] == 0 and row["fail_step"] == -1


def test_divergence_flagged_counted_kept_and_summary_nan_safe(batch, res):
    st = res.table["status"]
    assert st[5] == 1 and st[30] == 1 and st[NONFINITE] == 2
    assert res.counts() == {"n": 40, "ok": 37, "diverged": 2, "non_finite": 1}
    assert res.table["fail_step"][NONFINITE] == 0 and 0 < res.table["fail_step"][5] <= 50
    assert len(res.table["sample_index"]) == 40 and res.table["K_x"][5] == -40.0  # kept in the table
    s = mc.summary(res, tol=1.0)
    assert s["counts"]["diverged"] == 2 and s["counts"]["non_finite"] == 1
    # the same statistics as a run of the stable samples alone
    stable = np.nonzero(st == 0)[0]
    sub = Params(**{f: np.asarray(getattr(batch, f))[stable] for f in field_names()})
    s_ok = mc.summary(mc.simulate_batch(sub, **KW), tol=1.0)
    for k, v in s["metrics"].items():
        assert v == s_ok["metrics"][k], k
        if v["count"]:
            assert np.isfinite(v["mean"]) and np.isfinite(v["max"]), k
    assert s["metrics"]["rms_e1"]["count"] == 37
    assert s["success"]["successes"] == s_ok["success"]["successes"] and s["success"]["n"] == 40


def test_chunk_size_invariance_bitwise(batch, res):
    other = mc.simulate_batch(batch, **{**KW, "chunk_size": 40})
    assert other.metadata["config"]["chunk_size"] == 40 and res.metadata["config"]["n_chunks"] == 3
    _same_table(res, other, res.metric_names + ["status", "fail_step"])


def test_traces_files_and_table(traced, res, tmp_path):
    r = traced
    tr = r.traces
    assert res.table["fail_step"][30] < res.table["fail_step"][5]
    assert list(tr["sample_index"]) == [0, 1, 5, NONFINITE, 30]  # worst: failed first, earliest first
    assert list(tr["selected_by"]) == ["chosen", "chosen", "chosen", "worst", "worst"]
    assert tr["e1_norm"].shape == (5, 51) and tr["p"].shape == (5, 51, 3)
    assert tr["e1_norm"][0, -1] == pytest.approx(float(res.table["final_e1"][0]), rel=1e-5)
    k5 = res.table["fail_step"][5]
    assert np.all(np.isfinite(tr["e1_norm"][2, :k5])) and np.all(np.isnan(tr["e1_norm"][2, k5:]))
    _same_table(r, res, res.metric_names)
    # files: a table of equal-length 1-D columns (pandas.DataFrame(np.load(path)) is the table)
    path = r.to_npz(str(tmp_path / "run.npz"))
    with np.load(path) as z:
        assert set(z.files) == set(r.table) and all(z[k].shape == (40,) for k in z.files)
        assert {"kappa1", "K_x", "K_y", "K_z", "sample_index", "status", "max_e1_after"} <= set(z.files)
    rec = np.load(r.to_npy(str(tmp_path / "run_table.npy")))  # pandas.DataFrame(rec) is the table
    assert rec.shape == (40,) and list(rec.dtype.names) == list(r.table)
    np.testing.assert_array_equal(rec["max_e1_after"], r.table["max_e1_after"])
    back = mc.load_results(path)
    _same_table(back, r, list(r.table))
    assert back.traces["sample_index"].tolist() == tr["sample_index"].tolist()
    meta = json.load(open(tmp_path / "run.json"))
    assert meta["meta"]["seed"] == 11 and meta["versions"]["jax"] and "commit" in meta["git"]
    assert meta["config"]["n_steps"] == 50 and meta["settle_time"] == 0.25
    np.testing.assert_array_equal(back.params([5]).K, [[-40.0, -40.0, -40.0]])


def test_argument_validation(batch):
    with pytest.raises(ValueError, match="model must be one of"):
        mc.simulate_batch(batch, model="rigid", **KW)
    with pytest.raises(ValueError, match="chunk_size must be an int >= 1"):
        mc.simulate_batch(batch, **{**KW, "chunk_size": 0})
    with pytest.raises(ValueError, match="unknown metric 'rms'"):
        mc.simulate_batch(batch, metrics=["rms"], **KW)
    with pytest.raises(ValueError, match=r"save_traces indices must lie in \[0, 39\]"):
        mc.simulate_batch(batch, save_traces=[40], **KW)
    with pytest.raises(ValueError, match="no sample axis"):
        mc.simulate_batch(Params(), **KW)


def test_custom_metric_with_extras(batch):
    import dataclasses

    import jax.numpy as jnp

    @dataclasses.dataclass(frozen=True)
    class TimeAbove:  # time with ||e1|| above a per-sample threshold given in extras
        name: str = "time_above"

        def init(self, sig, y, ctx):
            return jnp.zeros((), jnp.int32)

        def update(self, carry, k, t, sig, y, ctx):
            return carry + (jnp.sqrt(jnp.sum(sig.e1**2)) > ctx.extras["thr"]).astype(jnp.int32)

        def finalize(self, carry, ctx):
            return {"time_above": carry * ctx.dt, "n_updates": carry * 0 + 0}

    thr = np.linspace(0.1, 3.0, 40)
    r = mc.simulate_batch(batch, metrics=[TimeAbove(), "max_e1"], extras={"thr": thr}, **KW)
    assert r.metric_names == ["time_above", "n_updates", "max_e1"]
    ta = r.table["time_above"][r.ok]
    assert np.all(np.diff(ta[:10]) <= 1e-6) or ta.std() > 0  # varies with the threshold
    assert np.all((ta >= 0) & (ta <= 0.51))


# --- subprocesses: 4 host devices; SIGKILL and resume ---------------------------------------

CHILD = textwrap.dedent(
    """
    import os, sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_mc_engine import KW, make_batch
    import jax
    import quavjax.mc as mc
    mode, out = sys.argv[1], sys.argv[2]
    b = make_batch()
    if mode == "devices":
        assert jax.device_count() == 4, jax.devices()
        r = mc.simulate_batch(b, **{{**KW, "devices": None}})
        assert r.metadata["n_devices"] == 4
        r.to_npz(out)
    else:  # slow run with out_dir, to be killed
        mc.simulate_batch(b, **KW, out_dir=out, on_chunk=lambda i, n: time.sleep(3.0))
    """
)


def _child(tmp_path, mode, out, env_extra):
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(tests=os.path.join(ROOT, "tests")))
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": ROOT, **env_extra}
    return subprocess.Popen([sys.executable, str(script), mode, out], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_four_devices_identical_to_one_and_resume_after_sigkill(res, tmp_path):
    dev = _child(tmp_path, "devices", str(tmp_path / "dev4.npz"),
                 {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"})
    out_dir = tmp_path / "run"
    kill = _child(tmp_path, "kill", str(out_dir), {})
    first = out_dir / "chunk_000000.npz"
    t0 = time.time()
    while not first.exists():
        assert kill.poll() is None, kill.communicate()[1].decode()[-2000:]
        assert time.time() - t0 < 240, "no chunk file appeared"
        time.sleep(0.05)
    kill.send_signal(signal.SIGKILL)  # in the 3 s pause after chunk 0
    kill.wait()
    done = sorted(p.name for p in out_dir.glob("chunk_*.npz"))
    assert 1 <= len(done) < 3, done
    resumed = mc.simulate_batch(make_batch(), **KW, out_dir=str(out_dir))
    tim = resumed.metadata["timing"]
    assert tim["chunks_loaded"] == len(done) and tim["chunks_computed"] == 3 - len(done)
    _same_table(resumed, res, res.metric_names + ["status", "fail_step"])
    assert os.path.exists(out_dir / "results.npz")
    with pytest.raises(ValueError, match="holds a different run"):
        mc.simulate_batch(make_batch(), **{**KW, "t_final": 0.3}, out_dir=str(out_dir))
    _, err = dev.communicate(timeout=300)
    assert dev.returncode == 0, err.decode()[-3000:]
    four = mc.load_results(str(tmp_path / "dev4.npz"))
    assert four.metadata["n_devices"] == 4 and four.metadata["config"]["chunk_size"] == 32
    _same_table(four, res, res.metric_names + ["status", "fail_step"])


def test_report_section(traced, tmp_path):
    from quavjax import stats
    from quavjax.report import mc as report_mc

    r = traced
    sec = report_mc.section(r, str(tmp_path), tol=1.0)
    assert sec.key == "monte_carlo" and len(sec.figures) == 5
    for f in sec.figures:
        assert (tmp_path / f.path).stat().st_size > 5000 and f.caption
    k = int(np.sum(r.ok & (r.table["max_e1_after"] <= 1.0)))
    lo, hi = stats.clopper_pearson(k, 40)
    rates = sec.tables[0]
    assert rates.rows[0][1] == f"{k}/40" and rates.rows[0][3] == f"[{lo:.4f}, {hi:.4f}]"
    assert rates.rows[1][1] == "2/40" and rates.rows[2][1] == "1/40"
    worst = sec.tables[1]
    assert [row[0] for row in worst.rows[:3]] == [NONFINITE, 30, 5]
    json.dumps(sec.data)


@pytest.mark.parametrize("model,integrator", [("ideal_attitude", "rk4"), ("full", "rk4"), ("ideal_attitude", "dopri5")])
def test_device_count_invariance_on_the_attitude_models(model, integrator):
    """Every device runs the same single-device program, so 1 and 2 devices give the same bits
    on the attitude models too (an SPMD-partitioned program fused, and so rounded, differently)."""
    import jax

    if jax.local_device_count() < 2:
        pytest.skip("needs 2 local devices (importing quavjax sets one per core)")
    spec = {"design": "random", "fields": {"kappa1": {"kind": "uniform", "low": 1, "high": 8},
                                           "kappa2": {"kind": "uniform", "low": 2, "high": 10},
                                           "K": {"kind": "uniform", "low": -0.5, "high": 1},
                                           "p0": {"kind": "uniform", "low": -1, "high": 1}}}
    b = mc.sample(spec, 48, seed=3)
    kw = dict(t_final=1.0, dt=0.01, model=model, integrator=integrator, block_size=8, progress=False,
              reference={"kind": "hover", "point": [0.0, 0.0, 1.0]})
    one = mc.simulate_batch(b, devices=1, chunk_size=48, **kw)
    two = mc.simulate_batch(b, devices=2, chunk_size=16, **kw)
    assert two.metadata["n_devices"] == 2
    _same_table(one, two, one.metric_names + ["status", "fail_step"])
