"""Sweeps: every definition in sweeps/ composes as a multirun; a tiny multirun goes through
the gathering callback with the basic, joblib and submitit_local launchers."""

from __future__ import annotations

import csv
import itertools
import json
import re
import subprocess
import sys

import pytest

from quavjax.app import compose, schema, sweeps
from quavjax.app.gather import comparison, gather

# the same program as test_app.py's CLI run: the session's compilation cache serves every job
TINY = ["analyses=[nominal]", "integrator.t_final=4.0", "integrator.dt=0.02", "integrator.save_dt=0.04"]
NAMES = sorted(sweeps.files())


def test_the_structural_sweeps_exist():
    assert {"law_model", "reference_basis", "precision", "integrator_step"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_sweep_composes_as_multirun_and_every_job_validates(name):
    cfg = compose([f"sweep={name}"], return_hydra_config=True)
    assert str(cfg.hydra.mode) == "RunMode.MULTIRUN"
    params = dict(cfg.hydra.sweeper.params)
    assert params, name
    grid = [[f"{k}={v.strip()}" for v in str(vals).split(",")] for k, vals in params.items()]
    jobs = list(itertools.product(*grid))
    assert len(jobs) >= 2
    for job in jobs:  # every job of the sweep is a valid run
        c = schema.validate(compose([f"sweep={name}", *job]))
        assert c["name"] == name


def test_gather_builds_table_with_spread(tmp_path):
    for i, (dt, v) in enumerate([("0.01", 1.0), ("0.005", 1.5)]):
        d = tmp_path / str(i)
        d.mkdir()
        (d / "job_result.json").write_text(json.dumps({
            "num": i, "overrides": [f"integrator.dt={dt}", "analyses=[paper]"], "status": "COMPLETED",
            "result": {"headline": {"m": v, "k": 2.0}, "verdicts": [f"verdict {i}"]}}))
    cols, rows, metrics = comparison(__import__("quavjax.app.gather", fromlist=["x"]).load_jobs(str(tmp_path)))
    assert cols == ["job", "integrator.dt", "status", "m", "k"]  # only the varied override is a column
    assert rows[-1][0] == "spread" and rows[-1][3] == pytest.approx(0.5 / 1.5) and rows[-1][4] == 0.0
    paths = gather(str(tmp_path))
    html = open(paths["html"]).read()
    assert "verdict 0" in html and "verdict 1" in html and "data:image/png;base64," in html


def _multirun(args, env, cwd, timeout=300):
    r = subprocess.run([sys.executable, "-m", "quavjax", "-m", *args], capture_output=True, text=True,
                       env=env, cwd=cwd, timeout=timeout)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-4000:])
    return r


def _check_sweep_dir(d, n_jobs):
    for i in range(n_jobs):
        rec = json.loads((d / str(i) / "job_result.json").read_text())
        assert rec["status"] == "COMPLETED", rec
        assert (d / str(i) / "report.html").is_file()
        assert rec["result"]["headline"]["nominal.rms_e1"] > 0
    rows = list(csv.reader(open(d / "comparison.csv")))
    assert len(rows) == 1 + n_jobs + (1 if n_jobs > 1 else 0)
    html = (d / "report.html").read_text()
    assert re.findall(r'<img[^>]*\ssrc="data:image/png;base64,', html)
    s = json.loads((d / "summary.json").read_text())
    assert s["n_jobs"] == n_jobs and len(s["comparison"]["rows"]) == len(rows) - 1
    return rows


def test_tiny_multirun_gathers_one_table_and_report(cache_env, tmp_path):
    d = tmp_path / "sweep"
    _multirun([*TINY, "params.kappa1=10,18", f"hydra.sweep.dir={d}"], cache_env, tmp_path)
    rows = _check_sweep_dir(d, 2)
    assert rows[0][:3] == ["job", "params.kappa1", "status"] and [r[1] for r in rows[1:3]] == ["10", "18"]


def test_joblib_launcher_runs_jobs_in_parallel_processes(cache_env, tmp_path):
    d = tmp_path / "sweep"
    _multirun([*TINY, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "params.kappa1=10,18",
               f"hydra.sweep.dir={d}"], cache_env, tmp_path)
    _check_sweep_dir(d, 2)


def test_submitit_local_launcher_path_runs(cache_env, tmp_path):
    d = tmp_path / "sweep"
    _multirun([*TINY, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10", "hydra.launcher.cpus_per_task=1",
               "params.kappa2=12", f"hydra.sweep.dir={d}"], cache_env, tmp_path)
    _check_sweep_dir(d, 1)
    assert (d / ".submitit").is_dir()  # the job really went through submitit
