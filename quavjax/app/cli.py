"""The ``quavjax`` command (also ``python -m quavjax``): a Hydra 1.3 app.

    quavjax                                   # experiment=paper: paper reproduction + small MC
    quavjax experiment=robustness mc.n_samples=20000 mc.seed=3
    quavjax experiment=bound_check precision=float64
    quavjax sweep=law_model                   # a multirun from sweeps/ (see sweeps/README.md)

Every run writes report.html, report.md and summary.json into its own Hydra output folder
(``outputs/<experiment>/<date>/<time>``). A bad value stops the run before anything is
computed with one message naming the key, exit status 2, and no report.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from typing import Optional

log = logging.getLogger("quavjax")

EXIT_CONFIG = 2
REPORT_FILES = ("report.html", "report.md", "summary.json")


def _hydra_meta() -> dict:
    """Choices and overrides of the current Hydra job (empty outside Hydra)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        hc = HydraConfig.get()
    except Exception:
        return {}
    choices = {k: v for k, v in dict(hc.runtime.choices).items() if not k.startswith("hydra/")}
    return {
        "choices": {k: (str(v) if v is not None else None) for k, v in choices.items()},
        "overrides": list(hc.overrides.task),
        "output_dir": hc.runtime.output_dir,
        "job_num": hc.job.get("num", None),
    }


def run_experiment(cfg, outdir: str, *, meta: Optional[dict] = None) -> dict:
    """Validate ``cfg`` (DictConfig or plain dict), run its analyses, write the report into
    outdir; return the summary dict. Raises ConfigError / AnalysisUnavailable before
    anything is computed; on a failure later, removes the files it wrote (no half report)."""
    from . import env, experiments, schema

    meta = dict(meta or {})
    c = schema.validate(cfg)
    config_yaml = _yaml(c)
    try:
        from quavjax.mc.spec import UncertaintySpec
    except ImportError:  # the Monte Carlo engine is missing: experiments.check says so if needed
        UncertaintySpec = None
    if UncertaintySpec is not None:
        try:
            UncertaintySpec.from_dict(c["uncertainty"], where="uncertainty")
        except ValueError as e:
            raise schema.ConfigError(str(e)) from None
    experiments.check(c)
    os.makedirs(outdir, exist_ok=True)
    clash = [f for f in REPORT_FILES if os.path.exists(os.path.join(outdir, f))]
    if clash:
        raise schema.ConfigError(
            f"hydra.run.dir: the output folder {outdir} already holds a report ({clash[0]}); "
            "quavjax never overwrites an earlier run: choose a new folder"
        )
    jax_info = env.configure(c["jax"], c["precision"])

    before = set(_listing(outdir))
    try:
        return _run(c, outdir, meta, config_yaml, jax_info)
    except BaseException:
        for p in sorted(set(_listing(outdir)) - before, reverse=True):
            try:
                os.remove(p)
            except OSError:
                pass
        raise


def _yaml(c: dict) -> str:
    import yaml

    from quavjax.report.document import jsonable

    plain = {k: v for k, v in jsonable(c).items()}
    return yaml.safe_dump(plain, default_flow_style=None, sort_keys=False, width=100)


def _listing(d):
    for root, _, files in os.walk(d):
        for f in files:
            yield os.path.join(root, f)


def _run(c: dict, outdir: str, meta: dict, config_yaml: str, jax_info: dict) -> dict:
    from quavjax.report import document
    from quavjax.report import runinfo as rrun

    from . import experiments, runinfo

    ctx = experiments.Context(c, outdir)
    sections, extra, timings, headline = [], {}, {}, {}
    for name in c["analyses"]:
        t0 = time.perf_counter()
        log.info("running %s ...", name)
        out = experiments.ANALYSES[name].fn(ctx)
        timings[name] = round(time.perf_counter() - t0, 3)
        log.info("%s done in %.1f s", name, timings[name])
        sections.append(out.section)
        if out.summary is not None:
            extra[name] = out.summary
        headline.update(out.headline or {})
    paper_choices = []
    try:
        from quavjax.choices import choices_in_force

        it = c["integrator"]
        paper_choices = choices_in_force(
            ctx.params, model=ctx.model, law=ctx.law, reference=ctx.reference, basis=ctx.basis,
            dt=it["dt"], t_final=it["t_final"],
        )
    except ImportError:
        pass
    info = {
        "experiment": c["name"],
        "description": c["description"],
        "analyses": list(c["analyses"]),
        "choices": meta.get("choices") or {},
        "overrides": meta.get("overrides") or [],
        "config": c,
        "config_yaml": config_yaml,
        "seeds": {"mc.seed": c["mc"]["seed"]},
        "versions": runinfo.versions(),
        "git": runinfo.git_revision(),
        "host": runinfo.host(),
        "jax": jax_info,
        "paper_choices": paper_choices,
        "notes": ctx.notes,
        "timings": timings,
    }
    run_sec = rrun.section(info)
    all_secs = [run_sec] + sections
    all_secs.append(document.collect_verdicts(all_secs))
    title = c["report"]["title"] or f"quavjax report: {c['name']}"
    sub = (
        f"{c['name']} experiment, {info['host']['started_utc']}, quavjax {info['versions'].get('quavjax', '?')}, "
        f"git {str(info['git'].get('commit') or 'unknown')[:10]}"
    )
    extra_top = {
        "experiment": c["name"],
        "run": {k: info[k] for k in ("analyses", "choices", "overrides", "seeds", "versions", "git", "jax",
                                     "timings", "notes")},
        "config": c,
        "headline": headline,
        **extra,
    }
    paths = document.write_report(all_secs, outdir, title=title, subtitle=sub, extra=extra_top,
                                  formats=c["report"]["formats"])
    for fmt, p in paths.items():
        log.info("wrote %s", p)
    return document.summary_dict(all_secs, extra_top)


def _task(cfg) -> Optional[dict]:
    from .experiments import AnalysisUnavailable
    from .schema import ConfigError

    meta = _hydra_meta()
    outdir = meta.get("output_dir") or os.getcwd()
    try:
        summary = run_experiment(cfg, outdir, meta=meta)
    except (ConfigError, AnalysisUnavailable) as e:
        _die(e)
    except ValueError as e:  # an API boundary refused an argument: its message names it
        if os.environ.get("HYDRA_FULL_ERROR") == "1" or os.environ.get("QUAVJAX_DEBUG"):
            raise
        _die(e)
    print(f"quavjax: report written to {os.path.join(outdir, 'report.html')}", file=sys.stderr)
    return {"output_dir": outdir, "headline": summary.get("headline", {}), "verdicts": summary.get("verdicts", [])}


def _die(e: BaseException):
    print(f"quavjax: error: {e}", file=sys.stderr)
    sys.stderr.flush()
    # SystemExit passes through Hydra's job runner (it catches Exception only): exit 2, no traceback
    raise SystemExit(EXIT_CONFIG)


def main() -> None:
    """Console-script entry point (``quavjax``)."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from . import register

    register()
    import hydra

    decorated = hydra.main(config_path="pkg://quavjax.configs", config_name="config", version_base="1.3")(_task)
    decorated()


if __name__ == "__main__":  # pragma: no cover
    main()
