"""The Hydra app: every experiment composes, the schema follows Params, bad input gives one
clear message and a non-zero exit without a report, a run writes its report."""

from __future__ import annotations

import importlib.resources as ir
import json
import os
import re
import subprocess
import sys

import pytest
from hydra.errors import ConfigCompositionException

from quavjax.app import compose, experiments, schema
from quavjax.app.cli import run_experiment
from quavjax.params import VECTOR_FIELDS, Params, field_names

EXPERIMENTS = sorted(p.name[:-5] for p in ir.files("quavjax.configs").joinpath("experiment").iterdir()
                     if p.name.endswith(".yaml"))
# a run this small is dominated by compilation; the persistent cache is shared by the tests
TINY = ["integrator.t_final=4.0", "integrator.dt=0.02", "integrator.save_dt=0.04"]  # as in test_sweeps.py
PAPER_TINY = ["integrator.t_final=6.0", "integrator.dt=0.02", "integrator.save_dt=0.04"]


@pytest.fixture(autouse=True)
def _restore_jax_flags():
    """In-process runs set process-level JAX flags; give the other tests theirs back."""
    import jax

    x64 = jax.config.read("jax_enable_x64")
    yield
    jax.config.update("jax_enable_x64", x64)


def _inproc(overrides):
    # in-process runs leave the pytest process' compilation-cache setting alone
    return compose([*overrides, "jax.cache=false", "progress=false"])


def test_the_issue_presets_exist():
    assert {"paper", "robustness", "gain_conditions", "bound_check", "claims"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_composes_and_validates(name):
    cfg = compose([f"experiment={name}"])
    assert cfg.name == name
    c = schema.validate(cfg)
    assert c["analyses"], name
    for a in c["analyses"]:
        assert a in experiments.ANALYSES, f"experiment {name} names an unregistered analysis {a}"
    assert isinstance(c["params"]["kappa1"], float) and isinstance(c["integrator"]["dt"], float)


def test_default_is_paper_and_keys_follow_the_issue():
    cfg = compose(["params.kappa1=7", "params.K=[0.1,0.2,0.3]", "integrator.dt=0.002", "integrator.t_final=10",
                   "mc.n_samples=64", "mc.seed=5", "uncertainty.fields.K.high=0.5"])
    c = schema.validate(cfg)
    assert c["name"] == "paper"
    assert c["params"]["kappa1"] == 7.0 and c["params"]["K"] == [0.1, 0.2, 0.3]
    assert c["integrator"]["n_steps"] == 5000 and c["mc"] == {**c["mc"], "n_samples": 64, "seed": 5}
    assert c["uncertainty"]["fields"]["K"]["high"] == 0.5


def test_params_schema_is_generated_from_params():
    names = [f.name for f in __import__("dataclasses").fields(schema.ParamsCfg)]
    assert names == list(field_names())
    cfg = compose([])
    c = schema.validate(cfg)
    p = Params(**c["params"])
    for f in field_names():  # the config's defaults are Params' defaults
        a, b = getattr(p, f), getattr(Params(), f)
        assert (list(a) == list(b)) if f in VECTOR_FIELDS else (float(a) == float(b) or a == b), f


def test_groups_switch_variants():
    c = schema.validate(compose(["model=ideal_attitude", "law=matrix", "reference=hover", "basis=grid",
                                 "integrator=rk4_fine", "report=markdown", "uncertainty=none"]))
    assert (c["model"]["name"], c["law"]["name"], c["reference"]["kind"], c["basis"]["kind"]) == (
        "ideal_attitude", "matrix", "hover", "grid")
    assert c["integrator"]["dt"] == 0.001 and c["report"]["formats"] == ["md", "json"]


@pytest.mark.parametrize(
    "override, key",
    [
        ("params.m=-0.5", "params.m"),
        ("params.kappa1=0", "params.kappa1"),
        ("params.kappa2=-3", "params.kappa2"),
        ("integrator.dt=-0.001", "integrator.dt"),
        ("integrator.dt=0.003", "integrator.t_final"),  # 20 s is not a whole number of 3 ms steps
        ("+params.foo=1", "params.foo"),
        ("params.K=[1,2]", "params.K"),
        ("basis.low=10", "basis.low"),
        ("basis.width=0", "basis.width"),
        ("mc.n_samples=0", "mc.n_samples"),
        ("precision=float16", "precision"),
        ("reference.radiuss=3", "reference.radiuss"),
        ("analyses=[nope]", "nope"),
    ],
)
def test_bad_values_name_their_key(override, key):
    with pytest.raises((schema.ConfigError, ConfigCompositionException)) as ei:
        cfg = compose([override])
        c = schema.validate(cfg)
        experiments.check(c)
    assert key in str(ei.value)


def test_empty_uncertainty_range_names_its_key(tmp_path):
    cfg = compose(["uncertainty.fields.K.low=2"])
    with pytest.raises(schema.ConfigError, match=r"uncertainty\.fields\.K\.low"):
        run_experiment(cfg, str(tmp_path))
    assert not os.listdir(tmp_path)


def test_option_unknown_to_the_producer_is_refused():
    c = schema.validate(compose(["analyses=[paper]", "+analysis.paper.bogus=1"]))
    with pytest.raises(schema.ConfigError, match=r"analysis\.paper\.bogus is not an option"):
        experiments.check(c)


def test_unavailable_analysis_is_said_clearly(monkeypatch):
    monkeypatch.setitem(experiments.ANALYSES, "ghost", experiments.Analysis(
        "ghost", lambda ctx: None, needs=("quavjax.analysis.no_such_module:run",)))
    c = schema.validate(compose(["analyses=[ghost]"]))
    with pytest.raises(experiments.AnalysisUnavailable, match="'ghost' analysis is not available"):
        experiments.check(c)


def _cli(args, env, cwd, timeout=180):
    return subprocess.run([sys.executable, "-m", "quavjax", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=timeout)


@pytest.mark.parametrize(
    "override, key",
    [
        ("params.m=abc", "params.m"),  # wrong type (structured config)
        ("params.kappa1_typo=3", "params.kappa1_typo"),  # unknown key
        ("params.m=-1", "params.m"),  # negative mass
        ("integrator.dt=-0.01", "integrator.dt"),  # negative dt
        ("params.kappa2=0", "params.kappa2"),  # kappa <= 0
        ("uncertainty.fields.m.high=0.1", "uncertainty.fields.m"),  # empty range (low 0.4 > high 0.1)
        ("mc.out_dir=README.md/x", "mc.out_dir"),  # a folder under a regular file (OSError before)
        ("mc.n_samples=1000000000000", "mc.n_samples"),  # more memory than the machine has (MemoryError before)
        ("mc.launcher=pbs", "mc.launcher"),  # a campaign launcher submitit does not offer here
    ],
)
def test_cli_bad_input_one_message_no_report(override, key, cache_env, tmp_path):
    (tmp_path / "README.md").write_text("a file")
    r = _cli([override, f"hydra.run.dir={tmp_path}/run"], cache_env, tmp_path, timeout=120)
    assert r.returncode == 2, r.stderr
    assert key in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    assert "HYDRA_FULL_ERROR" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if "Warning" not in ln and not ln.startswith("  warnings")]
    assert len(lines) <= 2, r.stderr  # one message, not a wall
    written = [os.path.relpath(os.path.join(d, f), tmp_path) for d, _, fs in os.walk(tmp_path) for f in fs]
    assert written == ["README.md"], written  # nothing written: no run folder, no .hydra, no log


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper_run")
    cfg = _inproc(["analyses=[paper]", *PAPER_TINY])
    summary = run_experiment(cfg, str(out), meta={"choices": {"experiment": "paper"}, "overrides": PAPER_TINY})
    return out, summary


def test_in_process_run_writes_the_report(paper_run):
    out, summary = paper_run
    for f in ("report.html", "report.md", "summary.json"):
        assert (out / f).stat().st_size > 500, f
    html = (out / "report.html").read_text()
    srcs = re.findall(r'<img[^>]*\ssrc="([^"]+)"', html)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    md = (out / "report.md").read_text()
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (out / link).is_file(), link
    s = json.loads((out / "summary.json").read_text())
    assert set(s["sections"]) == {"run", "paper", "verdicts"}
    assert s["run"]["jax"]["x64"] is False and s["config"]["integrator"]["t_final"] == 6.0
    assert s["verdicts"] and s["headline"]["paper.rms_e1"] > 0
    assert "What was run" in html and "git revision" in html


def test_robustness_run_with_resumable_store(tmp_path):
    store = tmp_path / "store"
    cfg = _inproc(["experiment=robustness", "mc.n_samples=16", "mc.chunk_size=8", "mc.save_traces=2",
                   "mc.worst_traces=1", f"mc.out_dir={store}", "integrator.t_final=2.0", "integrator.dt=0.02"])
    out = tmp_path / "out"
    s = run_experiment(cfg, str(out))
    assert s["robustness"]["counts"]["n"] == 16
    assert "monte_carlo" in s["sections"] and s["headline"]["mc.n"] == 16
    manifest = json.loads((store / "manifest.json").read_text())  # mc.out_dir reached the engine's store
    chunks = [f for f in os.listdir(store) if f.startswith("chunk")]
    assert manifest["config"]["n"] == 16 and len(chunks) == manifest["n_chunks"] >= 1
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 2


def test_outputs_never_overwrite(paper_run):
    out, _ = paper_run
    with pytest.raises(schema.ConfigError, match="never overwrites"):
        run_experiment(_inproc(["analyses=[paper]", *PAPER_TINY]), str(out))


@pytest.mark.parametrize("precision, dtype", [("float64", "float64"), ("float32", "float32")])
def test_precision_is_set_before_the_first_array(precision, dtype, tmp_path, monkeypatch):
    seen = {}

    def probe(ctx):
        from quavjax.report.section import Section

        seen["dtype"] = str(ctx.params.kappa1.dtype)  # the first array of the run
        seen["basis"] = str(ctx.basis.centres.dtype)
        return experiments.Output(Section("probe", "Probe", text="dtypes"), headline={"probe.one": 1.0})

    monkeypatch.setitem(experiments.ANALYSES, "probe", experiments.Analysis("probe", probe, needs=()))
    run_experiment(_inproc(["analyses=[probe]", f"precision={precision}"]), str(tmp_path))
    assert seen == {"dtype": dtype, "basis": dtype}
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["run"]["jax"]["x64"] is (precision == "float64")
    assert s["headline"] == {"probe.one": 1.0}


def test_failure_mid_run_leaves_no_half_report(tmp_path, monkeypatch):
    def first(ctx):
        from quavjax.report import style
        from quavjax.report.section import Figure, Section

        fig, ax = style.figure("half")
        ax.plot([0, 1], [0, 1])
        return experiments.Output(Section("first", "First", figures=[Figure(style.save(fig, ctx.outdir, "a.png"), "a")]))

    def second(ctx):
        raise ValueError("second: kappa_range is empty")

    monkeypatch.setitem(experiments.ANALYSES, "first", experiments.Analysis("first", first, needs=()))
    monkeypatch.setitem(experiments.ANALYSES, "second", experiments.Analysis("second", second, needs=()))
    (tmp_path / "keep.txt").write_text("earlier file")
    with pytest.raises(ValueError, match="kappa_range"):
        run_experiment(_inproc(["analyses=[first,second]"]), str(tmp_path))
    assert sorted(os.listdir(tmp_path)) == ["keep.txt"]  # the figure of the first analysis was removed


def test_cli_run_writes_report_in_hydra_dir(cache_env, tmp_path):
    r = _cli(["analyses=[nominal]", *TINY, "jax.host_device_count=2", f"hydra.run.dir={tmp_path}/out"], cache_env,
             tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    out = tmp_path / "out"
    assert (out / "report.html").is_file() and (out / "summary.json").is_file()
    assert (out / ".hydra" / "config.yaml").is_file()
    assert "Unable to initialize backend" not in r.stderr  # quiet logs
    s = json.loads((out / "summary.json").read_text())
    assert "analyses=[nominal]" in s["run"]["overrides"] and "nominal" in s["sections"]
    cache = cache_env["QUAVJAX_CACHE_DIR"]
    assert s["run"]["jax"]["compilation_cache"] == cache and os.listdir(cache)  # persistent cache on by default
    assert s["run"]["jax"]["devices"] == 2  # XLA_FLAGS set before JAX started


def test_console_script_and_editable_mapping(cache_env, tmp_path):
    # the configs and sweeps resolve through the installed package (editable: the checkout)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfgs = ir.files("quavjax.configs")
    assert cfgs.joinpath("config.yaml").is_file() and cfgs.joinpath("experiment", "paper.yaml").is_file()
    assert ir.files("quavjax.sweeps").joinpath("law_model.yaml").is_file()
    if os.path.isdir(os.path.join(root, "configs")):
        assert os.path.samefile(str(cfgs.joinpath("config.yaml")), os.path.join(root, "configs", "config.yaml"))
    exe = os.path.join(os.path.dirname(sys.executable), "quavjax")
    if not os.path.exists(exe):
        pytest.fail(f"console script {exe} is not installed (pip install -e .)")
    r = subprocess.run([exe, "experiment=bound_check", "--cfg", "job"], capture_output=True, text=True,
                       env=cache_env, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "name: bound_check" in r.stdout and "kappa1: 18.0" in r.stdout
