"""The XLA settings quavjax chooses change no answer, and the API gets them by default.

Each check that depends on XLA flags runs in a fresh process: XLA reads its flags when the
backend starts, and this test process's backend is already up.
"""

import json
import os
import pathlib
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quavjax as q
from quavjax import _xla
from quavjax.mc import accuracy

ROOT = pathlib.Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"


def _clean_env(**over):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "QUAVJAX_XLA", "JAX_NUM_CPU_DEVICES")}
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(over)
    return env


def _py(code, **env_over):
    out = subprocess.run([sys.executable, "-c", code], env=_clean_env(**env_over), capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def test_arctan_reproducer_under_every_product_setting():
    """The fault of --xla_cpu_prefer_vector_width=512 (jnp.arctan reads garbage through a byval
    pointer, jaxlib 0.10.2) must not appear under any setting quavjax may choose: none, and what
    importing quavjax sets. If a future XLA setting of ours brings it back, this fails."""
    code = (f"import sys; sys.path.insert(0, {str(BENCH)!r}); import quavjax, json, os, xla_atan_repro as r; "
            "print(json.dumps({'flags': os.environ.get('XLA_FLAGS', ''), 'probe': r.probe()}))")
    for env in ({"QUAVJAX_XLA": "0"}, {}):
        res = json.loads(_py(code, **env).stdout.strip().splitlines()[-1])
        assert _xla.WIDE_VECTORS not in res["flags"]
        bad = {k: v for k, v in res["probe"].items() if not (v["max_err"] < 1e-5 and v["repeatable"])}
        assert not bad, (res["flags"], bad)


def test_the_reproducer_sees_the_fault_it_guards_against():
    """The probe is not vacuous: under the refused flag it reports the miscompile, where the
    CPU has AVX-512 (on other CPUs the flag does nothing and the probe must pass)."""
    sys.path.insert(0, str(BENCH))
    import xla_atan_repro as r

    res = r.run(_xla.WIDE_VECTORS)
    has_avx512 = "avx512f" in pathlib.Path("/proc/cpuinfo").read_text() if os.path.exists("/proc/cpuinfo") else False
    wrong = [k for k, v in res.items() if v["max_err"] > 1e-5]
    if has_avx512 and jax.__version__ == "0.10.2":
        assert wrong and all("n=16" not in k for k in wrong), res  # arrays of >= 64 elements only
    elif not has_avx512:
        assert not wrong


def test_import_applies_the_settings_and_the_user_wins():
    code = ("import quavjax, jax, os; from quavjax import _xla; "
            "print(os.environ.get('XLA_FLAGS', ''), '|', jax.device_count(), '|', _xla.cores())")
    flags, n, cores = (x.strip() for x in _py(code).stdout.strip().splitlines()[-1].split("|"))
    assert flags.split() == _xla.xla_flags() and _xla.YNN_OFF in flags.split() and _xla.WIDE_VECTORS not in flags
    assert (_xla.TILING in flags.split()) == (_xla._jaxlib_version() in _xla.TILING_JAXLIB)
    assert int(n) == max(1, min(_xla.MAX_AUTO_DEVICES, int(cores)))
    # the user's own choices are kept: their device count, their XLA_FLAGS, or everything off
    assert _py(code, JAX_NUM_CPU_DEVICES="1").stdout.split("|")[1].strip() == "1"
    mine = "--xla_force_host_platform_device_count=3"  # their device count stays; quavjax's flags are added
    out = _py(code, XLA_FLAGS=mine).stdout.strip().splitlines()[-1].split("|")
    assert out[0].strip() == " ".join([mine] + _xla.xla_flags()) and out[1].strip() == "3"
    for mine, option in (("--xla_cpu_experimental_ynn_fusion_type=invalid", "ynn_fusion_type"),
                         ("--xla_cpu_experimental_enable_tiling_propagation=false", "tiling_propagation")):
        # a flag of theirs naming one of quavjax's options: left alone, the others added
        out = _py(code.replace("jax.device_count()", "0"), XLA_FLAGS=mine).stdout.strip().splitlines()[-1].split("|")
        assert out[0].strip() == " ".join([mine] + [f for f in _xla.xla_flags() if option not in f])
    out = _py(code, QUAVJAX_XLA="0").stdout.strip().splitlines()[-1].split("|")
    assert out[0].strip() == "" and out[1].strip() == "1"


def test_configure_takes_back_only_the_flags_it_added():
    code = ("import os, quavjax; from quavjax import _xla; a = os.environ.get('XLA_FLAGS', ''); "
            "_xla.configure(fast_flags=False); print(a, '|', os.environ.get('XLA_FLAGS', ''))")
    added, after = (x.strip() for x in _py(code).stdout.strip().splitlines()[-1].split("|"))
    assert added.split() == _xla.xla_flags() and after == ""
    mine = "--xla_cpu_experimental_ynn_fusion_type=invalid"
    added, after = (x.strip() for x in _py(code, XLA_FLAGS=mine).stdout.strip().splitlines()[-1].split("|"))
    assert added.split()[0] == mine and after == mine


def test_command_line_chooses_what_the_api_chooses():
    api = ("import quavjax, jax, os; print(os.environ.get('XLA_FLAGS', ''), '|', jax.device_count())")
    cli = ("import quavjax, os; from quavjax.app import env; info = env.configure({}, 'float32'); "
           "print(info['xla_flags'], '|', info['devices'])")
    a = _py(api).stdout.strip().splitlines()[-1]
    c = _py(cli, QUAVJAX_CACHE_DIR=os.environ.get("QUAVJAX_CACHE_DIR", "/tmp/quavjax-test-cache")).stdout
    assert a == c.strip().splitlines()[-1]


def test_warns_once_when_the_backend_came_first():
    code = ("import warnings, jax, jax.numpy as jnp\n"
            "jnp.zeros(1).block_until_ready()\n"
            "import quavjax as q\n"
            "p = q.params.broadcast_batch(q.paper_params(), 4)\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    q.simulate_batch(p, t_final=0.1, dt=0.01, progress=False)\n"
            "    q.simulate_batch(p, t_final=0.1, dt=0.01, progress=False)\n"
            "msgs = [str(x.message) for x in w if 'quavjax: JAX started' in str(x.message)]\n"
            "print(len(msgs)); print(msgs[0] if msgs else '')")
    out = _py(code).stdout.strip().splitlines()
    assert out[-2] == "1", out
    assert "ynn fusion is on" in out[-1] and "Import quavjax before" in out[-1] and _xla.YNN_OFF in out[-1]
    # no warning when quavjax came first
    code2 = ("import warnings, quavjax as q; p = q.params.broadcast_batch(q.paper_params(), 4)\n"
             "with warnings.catch_warnings(record=True) as w:\n"
             "    warnings.simplefilter('always'); q.simulate_batch(p, t_final=0.1, dt=0.01, progress=False)\n"
             "print(sum('quavjax: JAX started' in str(x.message) for x in w))")
    assert _py(code2).stdout.strip().splitlines()[-1] == "0"


def test_differential_harness_every_model_and_integrator(tmp_path):
    """Every (model, integrator) pair, with every law, disturbance and dtype among them, N = 64:
    the same statuses and metrics under XLA's defaults and under quavjax's settings, identical
    bits on a repeat, and traces that reproduce the table (benchmarks/differential.py --ci)."""
    out = tmp_path / "diff.json"
    p = subprocess.run([sys.executable, str(BENCH / "differential.py"), "--ci", "--json", str(out)],
                       env=_clean_env(), capture_output=True, text=True, timeout=1200)
    rep = json.loads(out.read_text()) if out.exists() else None
    assert rep is not None, p.stderr[-3000:]
    failed = [r["config"] for r in rep["rows"] if not r["ok"]]
    assert not failed, (failed, p.stdout[-6000:])
    assert p.returncode == 0
    # every (model, integrator) pair and every value of every factor, and the settings really differed
    d = _load_differential()
    assert sorted({(r["model"], r["integrator"]) for r in rep["rows"]}) == sorted(
        (m, i) for m in d.MODELS for i in d.INTEGRATORS)
    for factor, values in (("model", d.MODELS), ("law", d.LAWS), ("integrator", d.INTEGRATORS),
                           ("disturbance", d.DISTURBANCES), ("dtype", d.DTYPES)):
        assert {r[factor] for r in rep["rows"]} == set(values)
    flags = {s["xla_flags"] for r in rep["rows"] for s in r["settings"].values()}
    assert "" in flags and any(_xla.YNN_OFF in f for f in flags)
    # some samples fail and some do not: the comparisons are not vacuous
    st = np.sum([r["settings"]["none"]["statuses"] for r in rep["rows"]], axis=0)
    assert st[0] > 0 and st[1] > 0


def _load_differential():
    sys.path.insert(0, str(BENCH))
    import differential

    return differential


# --- in-process: traces and the accuracy check vouch for the table ---------------------------


def _issue_batch(n=96):
    spec = q.UncertaintySpec.from_dict({"design": "random", "fields": {
        "kappa1": {"kind": "uniform", "low": 1.0, "high": 30.0}, "kappa2": {"kind": "uniform", "low": 2.0, "high": 20.0},
        "K": {"kind": "uniform", "low": 0.0, "high": 1.0}, "p0": {"kind": "uniform", "low": -1.0, "high": 1.0},
        "v0": {"kind": "uniform", "low": -1.0, "high": 1.0}}})
    return q.sample(spec, n, seed=0)


@pytest.mark.parametrize("integrator", ["rk4", "dopri5"])
def test_traces_reproduce_the_table(integrator):
    """The issue's case (ideal_attitude, (4.1) as printed: many samples flip and diverge): every
    traced sample, chosen or worst, has the table's status, fail step and metrics bit for bit."""
    b = _issue_batch()
    kw = dict(t_final=3.0, dt=0.01, model="ideal_attitude", law="matrix", progress=False, save_traces=5,
              worst_traces=6, trace_every=1, block_size=32, chunk_size=64, integrator=integrator)
    if integrator == "dopri5":
        kw["rtol"] = 1e-5
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a non-reproducing re-run would warn
        r = q.simulate_batch(b, **kw)
    t, tr = r.table, r.traces
    assert (t["status"] != 0).sum() > 6 and (t["status"] == 0).sum() > 6  # both kinds present
    assert tr["reproduces_table"].all()
    idx = tr["sample_index"]
    np.testing.assert_array_equal(tr["status"], t["status"][idx])
    np.testing.assert_array_equal(tr["fail_step"], t["fail_step"][idx])
    # the every-step trace gives the table's metrics
    e = tr["e1_norm"].astype(np.float64)
    np.testing.assert_allclose(np.nanmax(e, axis=1), t["max_e1"][idx], rtol=1e-6)
    last = [e[i][~np.isnan(e[i])][-1] for i in range(len(idx))]
    np.testing.assert_allclose(last, t["final_e1"][idx], rtol=1e-6)
    np.testing.assert_allclose(np.nanmax(tr["L2"], axis=1), t["max_L2"][idx], rtol=1e-6)
    # failed traces end (NaN) at the table's fail step
    for i, s in enumerate(idx):
        if t["status"][s] != 0:
            assert np.isnan(e[i, t["fail_step"][s]:]).all() and np.isfinite(e[i, : t["fail_step"][s]]).all()


def test_accuracy_check_vouches_for_the_table():
    """check_accuracy(table=...) recomputes the checked rows' metrics from the DOP853 solution:
    it agrees with an honest table, and it catches a table that is wrong."""
    b = _issue_batch(64).replace(uz_min=jnp.zeros(64))
    r = q.simulate_batch(b, t_final=2.0, dt=5e-3, model="ideal_attitude", progress=False)
    chk = accuracy.check_accuracy(b, 5e-3, t_final=2.0, model="ideal_attitude", subsample=6, table=r.table)
    tc = chk["table_check"]
    assert tc["n_compared"] == 6 and tc["status_disagrees"] == []
    assert tc["max_rel"] < 2e-3, tc  # float32 RK4 at 5 ms against float64 DOP853
    assert set(tc["per_metric"]) >= {"rms_e1", "max_e1", "final_e1", "max_tilt", "max_L2"}
    # a corrupted table (as the 512-bit miscompile made): one metric 10 % off, one status flipped
    bad = {k: np.array(v) for k, v in r.table.items()}
    i, j = chk["indices"][0], chk["indices"][1]
    bad["max_e1"][i] *= 1.1
    bad["status"][j] = 1
    tc2 = accuracy.check_accuracy(b, 5e-3, t_final=2.0, model="ideal_attitude", subsample=6, table=bad)["table_check"]
    assert tc2["per_metric"]["max_e1"]["max_rel"] > 0.09 and tc2["per_metric"]["max_e1"]["index"] == i
    assert tc2["status_disagrees"] == [j]


def test_differential_envelope_excuses_only_rounding_sensitive_samples():
    """The harness's rule, on synthetic tables: a difference between settings fails unless the
    sample also moves under a rounding-level perturbation of its inputs (the envelope)."""
    d = _load_differential()
    n = 6
    base = {"status": np.zeros(n, np.int8), "fail_step": np.full(n, -1, np.int32),
            "rms_e1": np.linspace(1.0, 2.0, n).astype(np.float32)}
    other = {k: v.copy() for k, v in base.items()}
    other["rms_e1"][1] *= 1.01          # a metric beyond RTOL
    other["status"][3] = 1              # a status flip
    other["fail_step"][3] = 40
    other["rms_e1"][5] *= 1 + 1e-6      # rounding: within RTOL
    pert = {k: v.copy() for k, v in base.items()}
    pert["rms_e1"][3] *= 1.2            # sample 3 moves under the perturbation: sensitive
    args = ("float32", set(), "rk4", 200)
    sens = d.sample_differs(base, pert, *args)[0]
    assert sens.tolist() == [False, False, False, True, False, False]
    c = d.compare_tables(base, other, *args, sensitive=sens)
    assert (c["samples_differ"], c["differ_sensitive"], c["unexplained"]) == (2, 1, 1)  # sample 1 is not excused
    assert not d.row_ok({"settings": {}, "pairs": {"a vs b": c}})
    other["rms_e1"][1] = base["rms_e1"][1]
    c = d.compare_tables(base, other, *args, sensitive=sens)
    assert c["unexplained"] == 0 and d.row_ok({"settings": {}, "pairs": {"a vs b": c}})
    # dopri5 rows agree to the solver's tolerance, not to rounding
    assert d.compare_tables(base, other, "float32", set(), "dopri5", 200)["metrics_differ"] == {}


def test_differential_envelope_range_explains_only_what_lies_inside_it():
    """The range rule: perturbed re-runs each within tolerance of the first setting (no sample
    is 'sensitive') still span a range; another setting inside that range is explained, one
    outside it is not (fail step, metric and status each)."""
    d = _load_differential()
    n = 5
    base = {"status": np.array([1, 1, 0, 0, 0], np.int8), "fail_step": np.array([46, 46, -1, -1, -1], np.int32),
            "max_thrust": np.array([1.0, 1.0, 1100.0, 1100.0, 5.0], np.float32)}
    p1 = {k: v.copy() for k, v in base.items()}
    p2 = {k: v.copy() for k, v in base.items()}
    p1["fail_step"][:2], p2["fail_step"][:2] = 43, 49      # shifts of 3 (< 2 % of 200 steps): not sensitive
    p1["max_thrust"][2:4], p2["max_thrust"][2:4] = 1095.0, 1108.0  # 0.5 - 0.7 %: within the dopri5 1 %
    args = ("float32", set(), "dopri5", 200)
    assert not (d.sample_differs(base, p1, *args)[0] | d.sample_differs(base, p2, *args)[0]).any()
    other = {k: v.copy() for k, v in base.items()}
    other["fail_step"][0] = 41            # 46 - 5: beyond 4 steps of the base, inside [43 - 4, 49 + 4]
    other["fail_step"][1] = 60            # outside the range
    other["max_thrust"][2] = 1114.0       # 1.3 % from the base, inside [1095, 1108] widened by 1 %
    other["max_thrust"][3] = 1125.0       # outside
    other["status"][4] = 1                # a status none of the runs gave
    other["fail_step"][4] = 100
    inside = d.within_envelope([base, p1, p2], other, *args)
    assert inside.tolist() == [True, False, True, False, False]
    c = d.compare_tables(base, other, *args, sensitive=inside)
    assert (c["samples_differ"], c["unexplained"]) == (5, 3)


def test_differential_perturbation_is_rounding_level():
    d = _load_differential()
    b = d.batch_for({"model": "intermediary", "disturbance": "noise"}, 32)
    pb = d.perturbed(b, 1)
    eps = np.finfo(np.float32).eps
    for k in ("kappa1", "K", "p0", "m"):
        x, y = np.asarray(getattr(b, k), np.float64), np.asarray(getattr(pb, k), np.float64)
        rel = np.abs(y - x) / np.abs(x)
        assert 0 < rel.max() <= (d.PERTURB_ULPS + 1) * eps, k
    for k in d.NOT_PERTURBED:
        assert np.array_equal(np.asarray(getattr(b, k)), np.asarray(getattr(pb, k))), k
