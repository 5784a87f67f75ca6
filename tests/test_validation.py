"""Property-based checks of the one validation (quavjax.params.RANGES) at every entry.

Hypothesis generates more than 1,000 configs and API calls, valid and invalid, and asserts:
no exception other than the documented ValueError / ConfigError, a message that names the
field (and the value) for every refusal, and nothing written when a run is refused. The bulk
calls the validation itself (``cli.preflight``, ``cli.check_command_line``, ``sim.check_simulate``,
``params.check_params``) and the real entry points only where they refuse before compiling
anything, so nothing is simulated here; a few real ``quavjax`` subprocesses check the command
as a user types it.
"""

from __future__ import annotations

import copy
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import quavjax as q
from quavjax import params as P
from quavjax import sim
from quavjax.app import cli, compose, schema
from quavjax.app.experiments import AnalysisUnavailable
from quavjax.mc import sample
from quavjax.mc.spec import UncertaintySpec

FIELDS = P.field_names()
VEC = set(P.VECTOR_FIELDS)
TINY = ["experiment=robustness", "mc.n_samples=16", "integrator.t_final=0.2", "integrator.dt=0.01",
        "mc.check_accuracy=0", "jax.cache=false", "progress=false"]
DT = 0.01
FAST = settings(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def fast(n: int):
    """n examples, derandomized (the same examples in every run), no example database."""
    return settings(FAST, max_examples=n)

# A few physical facts, stated here independently of RANGES (the test's own oracle).
MUST_BE_POSITIVE = ("kappa1", "kappa2", "m", "g", "inertia", "rotor_b", "rotor_d", "arm",
                    "cmd_omega", "cmd_zeta", "noise_period", "gust_omega")
MUST_BE_NONNEG = ("gamma", "Gamma", "beta", "sigma", "motor_tau", "kappa3", "kappa4", "gamma_a", "beta_a",
                  "gust_std", "noise_p", "noise_v", "noise_att", "noise_rate", "delay", "dist_seed")


@pytest.fixture(scope="module")
def base_cfg():
    """The composed tiny robustness config, as a plain dict (composed once: Hydra is slow)."""
    return schema.to_plain(compose(TINY))


def _numbers():
    special = st.sampled_from([0.0, -0.0, 1.0, -1.0, 0.5, 1e-3, 0.02, 2.0**24, 1.5, math.nan, math.inf, -math.inf])
    return st.one_of(special, st.floats(-1e3, 1e3, allow_nan=False), st.floats(allow_nan=True, allow_infinity=True))


def _value(field):
    """A value for a config's params.<field>: numbers, and values of the wrong type or shape."""
    num = _numbers()
    if field in VEC:
        return st.one_of(st.lists(num, min_size=3, max_size=3), st.lists(num, min_size=0, max_size=5),
                         num, st.just("abc"))
    return st.one_of(num, num, num, st.just("abc"), st.just(True), st.lists(num, min_size=1, max_size=3))


@st.composite
def param_change(draw):
    field = draw(st.sampled_from(FIELDS))
    return field, draw(_value(field))


def _api_allows(field, value, model, dt) -> bool:
    """What the API (check_params on one parameter set) says of the same value."""
    try:
        P.check_params(P.Params().replace(**{field: value}), model=model, dt=dt)
        return True
    except ValueError:
        return False


def _oracle_refuses(field, value, shape=True) -> bool:
    """The test's own physical facts: True when the value must be refused."""
    try:
        x = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return True
    if shape and x.shape != ((3,) if field in VEC else ()):
        return True
    if np.any(np.isnan(x)):
        return True
    if field in MUST_BE_POSITIVE and np.any(x <= 0):
        return True
    if field in MUST_BE_NONNEG and np.any(x < 0):
        return True
    return False


# ----------------------------------------------------------------------------- the command line's pre-run check


@fast(400)
@given(changes=st.lists(param_change(), min_size=1, max_size=3), model=st.sampled_from(["intermediary", "full"]))
def test_config_params_refused_with_their_key_and_nothing_written(base_cfg, tmp_path_factory, changes, model):
    cfg = copy.deepcopy(base_cfg)
    cfg["model"]["name"] = model
    for f, v in changes:
        cfg["params"][f] = v
    outdir = str(tmp_path_factory.getbasetemp() / "never-created" / "run")
    try:
        cli.preflight(cfg, outdir)
        refused = None
    except schema.ConfigError as e:
        refused = str(e)
    assert not os.path.exists(outdir)
    # one validation: the command line refuses a value exactly when the API does
    last = {}
    for f, v in changes:
        last[f] = v
    api_ok = all(_api_allows(f, v, model, DT) for f, v in last.items()
                 if not (isinstance(v, (str, bool)) or isinstance(v, list) and f not in VEC))
    typed_ok = all(not isinstance(v, (str, bool)) and (isinstance(v, list) == (f in VEC)) for f, v in last.items())
    if refused is None:
        assert api_ok and typed_ok
        assert not any(_oracle_refuses(f, v) for f, v in last.items())
    else:
        assert refused.startswith("params.") and any(f"params.{f}" in refused for f in last), refused
        assert "\n" not in refused
        assert not (api_ok and typed_ok), refused


@st.composite
def distribution(draw):
    kind = draw(st.sampled_from(["uniform", "uniform", "loguniform", "normal", "truncnormal", "fixed", "choice"]))
    a, b = draw(_numbers()), draw(_numbers())
    if kind in ("uniform", "loguniform"):
        return {"kind": kind, "low": min(a, b) if draw(st.booleans()) else a, "high": max(a, b)}
    if kind == "normal":
        return {"kind": kind, "mean": a, "std": abs(b)}
    if kind == "truncnormal":
        return {"kind": kind, "mean": a, "std": draw(st.floats(1e-3, 10)), "low": min(a, b) - 1, "high": max(a, b)}
    if kind == "fixed":
        return {"kind": kind, "value": a}
    return {"kind": kind, "values": draw(st.lists(_numbers(), min_size=0, max_size=4))}


@fast(300)
@given(field=st.sampled_from(FIELDS), dist=distribution(), model=st.sampled_from(["intermediary", "full"]))
def test_spec_accepted_only_if_every_draw_is_allowed(field, dist, model):
    """A spec is refused with a message naming its field, or every sample it draws is in range."""
    spec = {"design": "random", "fields": {field: dist}}
    try:
        s = UncertaintySpec.from_dict(spec, model=model, dt=DT)
    except ValueError as e:
        assert f"uncertainty.fields.{field}" in str(e), str(e)
        return
    batch = sample(s, 64, seed=1)
    P.check_params(batch, where="sample", batched=True, model=model, dt=DT)  # raises if a draw left its range


@fast(100)
@given(field=st.sampled_from(FIELDS), dist=distribution())
def test_config_spec_refusals_name_the_field_and_write_nothing(base_cfg, tmp_path_factory, field, dist):
    cfg = copy.deepcopy(base_cfg)
    cfg["uncertainty"]["fields"][field] = dist
    out = tmp_path_factory.getbasetemp() / "spec-never-created"
    try:
        cli.preflight(cfg, str(out / "run"))
    except schema.ConfigError as e:
        msg = str(e)
        assert f"uncertainty.fields.{field}" in msg or "integrator.method" in msg, msg
    assert not out.exists()


_KEYS = ["params.kappa1", "params.m", "params.K", "mc.n_samples", "mc.seed", "integrator.dt", "integrator.rtol",
         "reference.radius", "basis.width", "precision", "model", "law", "integrator"]


@st.composite
def override(draw):
    """One command-line override: a known key with a good or bad value, or a misspelled key."""
    key = draw(st.sampled_from(_KEYS))
    kind = draw(st.sampled_from(["value", "value", "typo"]))
    if kind == "typo":
        i = draw(st.integers(0, len(key) - 1))
        if key[i] == ".":
            i -= 1
        key = key[:i] + key[i] * 2 + key[i + 1:]  # a doubled letter: kappa1 -> kapppa1
    val = draw(st.sampled_from(["1", "-1", "0", "abc", "nan", "inf", "1e12", "[1,2]", "full", "fulll", "float16",
                                "dopri5", "0.003"]))
    return key, f"{key}={val}"


@fast(12)
@given(ov=override())
def test_command_line_check_in_process(tmp_path_factory, ov):
    """The pre-run check of ``quavjax <overrides>``, as main() runs it: None, or one line naming the key."""
    key, text = ov
    run = tmp_path_factory.getbasetemp() / "cli-never-created"
    msg = cli.check_command_line([*TINY, text, f"hydra.run.dir={run}"])
    assert not run.exists()
    if msg is not None:
        assert len(msg.splitlines()) == 1 and "Traceback" not in msg, msg
        head = key.split(".")[0]
        assert head in msg or key in msg, (text, msg)


def test_combinations_refused_as_the_api_refuses_them():
    msg = cli.check_command_line([*TINY, "integrator=dopri5", "integrator.compensated=true"])
    assert msg.startswith("integrator.compensated=True is for integrator.method='rk4'"), msg
    msg = cli.check_command_line([*TINY, "integrator=dopri5", "params.noise_p=[0.01,0,0]"])
    assert "does not support sensor noise" in msg and "params.noise_p" in msg, msg
    msg = cli.check_command_line([*TINY[1:], "experiment=paper", "integrator=dopri5"])
    assert "Monte Carlo run" in msg and "paper" in msg, msg


def test_misspelled_keys_get_did_you_mean():
    assert "did you mean 'params.kappa1'" in cli.check_command_line([*TINY, "params.kapa1=2"])
    assert "did you mean 'full'" in cli.check_command_line([*TINY, "model=fulll"])
    msg = cli.check_command_line([*TINY, "params.m=abc"])
    assert msg.startswith("params.m:") and "abc" in msg
    # an optional group Hydra would skip silently, and a multirun's keys (its first job)
    assert "did you mean 'law_model'" in cli.check_command_line(["sweep=law_modl"])
    assert "did you mean 'params.kappa1'" in cli.check_command_line(["-m", "params.kapa1=1,2"])
    assert cli.check_command_line(["-m", "params.kappa1=1,2"]) is None  # a valid multirun: left to Hydra


def test_existing_run_folder_is_not_touched(tmp_path):
    run = tmp_path / "R"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text("- mc.seed=0\n")
    (run / "report.html").write_text("earlier")
    msg = cli.check_command_line([*TINY, "mc.seed=5", f"hydra.run.dir={run}"])
    assert msg and "never overwrites" in msg
    assert (run / ".hydra" / "overrides.yaml").read_text() == "- mc.seed=0\n"


def test_paths_and_sizes_refused_before_anything(tmp_path):
    f = tmp_path / "README.md"
    f.write_text("a file")
    assert "is a file, not a folder" in cli.check_command_line([*TINY, f"mc.out_dir={f}/x",
                                                                f"hydra.run.dir={tmp_path}/r1"])
    assert "is a file, not a folder" in cli.check_command_line([*TINY, f"hydra.run.dir={f}/x"])
    msg = cli.check_command_line([*TINY, "mc.n_samples=1000000000000", f"hydra.run.dir={tmp_path}/r2"])
    assert msg.startswith("mc.n_samples=1000000000000 needs about") and "memory" in msg
    assert sorted(os.listdir(tmp_path)) == ["README.md"]


# ----------------------------------------------------------------------------- the Python API


_MODELS = st.sampled_from(["intermediary", "ideal_attitude", "full"])


@st.composite
def api_params(draw):
    changes = draw(st.lists(param_change(), min_size=0, max_size=2))
    kw = {}
    for f, v in changes:
        if isinstance(v, list):
            v = np.asarray(v, dtype=float) if all(isinstance(x, float) for x in v) else v
        kw[f] = v
    return kw


def _named(msg, names) -> bool:
    return any(n in msg for n in names)


@fast(250)
@given(kw=api_params(), model=_MODELS, dt=st.sampled_from([0.01, 0.02, -0.01, 0.0]),
       t_final=st.sampled_from([0.2, 0.0, 0.25]), ref=st.sampled_from([None, {"kind": "hover", "point": [1, 2]},
                                                                        {"kind": "step", "tau": 0}, {"kind": "hovr"},
                                                                        {"kind": "hover", "point": [1, -1, 2]}]))
def test_simulate_refuses_with_the_field_named(kw, model, dt, t_final, ref):
    """simulate's checks (sim.check_simulate): ValueError naming what is wrong, or nothing; the
    refused ones are also refused by simulate itself, before anything compiles."""
    p = q.paper_params().replace(**kw)
    args = dict(t_final=t_final, dt=dt, save_every=1, model=model, reference=ref)
    try:
        sim.check_simulate(p, **args)
    except ValueError as e:
        msg = str(e)
        assert "\n" not in msg
        assert _named(msg, [f"params.{f}" for f in kw] + ["dt", "t_final", "reference"]), msg
        with pytest.raises(ValueError) as real:
            q.simulate(p, **args)
        assert str(real.value) == msg
        return
    for f, v in kw.items():
        assert not _oracle_refuses(f, v), (f, v)


@fast(150)
@given(kw=api_params(), n=st.sampled_from([0, 1, 4]), model=_MODELS, bad_row=st.booleans())
def test_simulate_batch_refuses_before_running(kw, n, model, bad_row):
    """The batch entry's check (params.check_params, called at the top of simulate_batch): a
    refusal names params_batch.<field> (and the sample); simulate_batch raises it itself."""
    p = P.Params().replace(**kw)
    cols = {}
    for f in FIELDS:  # the batch in NumPy (broadcast views); a leaf of another shape stays as given
        v = getattr(p, f)
        try:
            cols[f] = np.broadcast_to(np.asarray(v, dtype=float), (n, 3) if f in VEC else (n,))
        except (TypeError, ValueError):
            cols[f] = v
    b = P.Params(**cols)
    if bad_row and n > 1:
        b = b.replace(m=np.array([0.5] * (n - 1) + [-0.5]))
    try:
        got = P.check_params(b, where="params_batch", batched=True, model=model, dt=DT)
    except ValueError as e:
        msg = str(e)
        assert msg.startswith("params_batch") and "\n" not in msg, msg
        with pytest.raises(ValueError) as real:
            q.simulate_batch(b, t_final=0.2, dt=DT, model=model, progress=False)
        assert str(real.value) == msg
        return
    assert got == n >= 1 and not (bad_row and n > 1)
    for f, v in kw.items():
        if f not in P.NAN_FLAGGED:  # broadcast over the batch: the values matter, not the shape
            assert not _oracle_refuses(f, v, shape=False), (f, v)


@fast(150)
@given(kw=api_params(), n=st.sampled_from([0, 1, 8, None, -3, 2.5, True]), seed=st.sampled_from([0, 3, -1, None]),
       spec=st.sampled_from([{}, {"fields": {"kappa1": {"kind": "uniform", "low": -5, "high": -1}}},
                             {"fields": {"m": {"kind": "uniform", "low": 0.4, "high": 0.6}}},
                             {"design": "grid", "fields": {"K": {"kind": "uniform", "low": 0, "high": 1}}}]))
def test_sample_refuses_or_draws_in_range(kw, n, seed, spec):
    try:
        base = q.paper_params().replace(**kw)
        b = sample(spec, n, seed, base)
    except ValueError as e:
        msg = str(e)
        assert _named(msg, [f"base.{f}" for f in kw] + ["uncertainty.fields", "n ", "n must", "seed"]), msg
        return
    P.check_params(b, batched=True)


def test_api_reproducers_of_the_issue():
    p = q.paper_params()
    import jax.numpy as jnp

    with pytest.raises(ValueError, match=r"params\.m must be > 0 .*got -0\.5"):
        q.simulate(p.replace(m=-0.5), t_final=0.2, dt=DT)
    with pytest.raises(ValueError, match=r"params\.kappa1 must be > 0 .*got nan"):
        q.simulate(p.replace(kappa1=math.nan), t_final=0.2, dt=DT)
    with pytest.raises(ValueError, match=r"params\.K must have shape \(3,\)"):
        q.simulate(p.replace(K=jnp.array([0.1, 0.2])), t_final=0.2, dt=DT)
    with pytest.raises(ValueError, match=r"reference\.point must be a list of 3 numbers"):
        q.simulate(p, reference={"kind": "hover", "point": [1, 2]}, t_final=0.2, dt=DT)
    with pytest.raises(ValueError, match="looks like a batch"):
        q.simulate(P.broadcast_batch(p, 4), t_final=0.2, dt=DT)
    with pytest.raises(ValueError, match=r"params_batch\.m must be > 0 .*sample 1"):
        q.simulate_batch(P.broadcast_batch(p, 2).replace(m=np.array([0.5, -0.5])), t_final=0.2, dt=DT)
    with pytest.raises(ValueError, match="params_batch is empty"):
        q.simulate_batch(P.broadcast_batch(p, 0), t_final=0.2, dt=DT)
    with pytest.raises(ValueError, match=r"params_batch\.motor_tau must be 0 \(off\) or >= dt"):
        q.simulate_batch(P.broadcast_batch(p.replace(motor_tau=1e-3), 2), t_final=0.2, dt=DT, model="full")
    with pytest.raises(ValueError, match="compensated=True is for"):
        q.simulate_batch(P.broadcast_batch(p, 2), t_final=0.2, dt=DT, integrator="dopri5", compensated=True)
    with pytest.raises(ValueError, match=r"uncertainty\.fields\.kappa1: kappa1 must be > 0"):
        sample({"fields": {"kappa1": {"kind": "uniform", "low": 0, "high": 1}}}, 4, 0)
    with pytest.raises(ValueError, match=r"reference\(t\) must return"):
        q.simulate(p, reference=lambda t: (1, 2), t_final=0.2, dt=DT)


def test_normal_reach_covers_the_sampler():
    from quavjax.mc import sampling
    from quavjax.mc.spec import NORMAL_Z_MAX

    z = sampling.ndtri(np.array([2.0**-53, 1 - 2.0**-53]))
    assert np.all(np.abs(z) < NORMAL_Z_MAX)


def test_every_range_is_described_and_consistent():
    for f in FIELDS:
        r = P.range_of(f)
        d = r.describe(model="full", dt=DT)
        assert d and "nan" not in d
        default = np.asarray(getattr(P.Params(), f), dtype=float)
        assert np.all(r.allowed(default, model="full", dt=DT)), (f, d)  # the defaults are allowed
        assert not np.any(r.allowed(np.full(default.shape, np.nan)))


# ----------------------------------------------------------------------------- the command as typed (a few)


@pytest.mark.parametrize("override, key", [  # the others: test_app.py::test_cli_bad_input_one_message_no_report
    ("+uncertainty.fields.kappa1={kind:uniform,low:-5,high:-1}", "uncertainty.fields.kappa1"),
])
def test_command_refuses_in_one_line_and_writes_nothing(override, key, cache_env, tmp_path):
    r = subprocess.run([sys.executable, "-m", "quavjax", *TINY[:-2], *override.split()], capture_output=True,
                       text=True, env=cache_env, cwd=tmp_path, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if "Warning" not in ln and not ln.startswith("  warnings")]
    assert len(lines) <= 2 and key in r.stderr and "Traceback" not in r.stderr + r.stdout, r.stderr
    assert os.listdir(tmp_path) == [], os.listdir(tmp_path)  # no outputs/, no .hydra, no log


def test_a_lambda_reference_works_as_the_readme_promises():
    """Any callable reference(t) -> (p_r, dp_r, ddp_r): the same trace as the equivalent dict."""
    hover = q.make_reference({"kind": "hover", "point": [1, -1, 2]})
    kw = dict(t_final=0.2, dt=DT, save_every=5)
    a = q.simulate(q.paper_params(), reference=lambda t: hover(t), **kw)
    b = q.simulate(q.paper_params(), reference={"kind": "hover", "point": [1, -1, 2]}, **kw)
    np.testing.assert_array_equal(np.asarray(a.p), np.asarray(b.p))
    from quavjax.reference import describe

    step = q.make_reference({"kind": "step"})
    d1, d2 = describe(q.make_reference(lambda t: step(t))), describe(q.make_reference(lambda t: step(t + 1.0)))
    assert d1["kind"] == "callable" and d1 == describe(q.make_reference(lambda t: step(t)))  # resumable
    assert d1 != d2  # two lambdas of one name, told apart by their values (the resume key)
