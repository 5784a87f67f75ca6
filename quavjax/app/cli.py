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
    c = preflight(cfg, outdir)
    config_yaml = _yaml(c)
    try:
        os.makedirs(outdir, exist_ok=True)
    except OSError as e:
        raise schema.ConfigError(f"hydra.run.dir: cannot create the output folder {outdir} ({e.strerror or e})") from None
    jax_info = env.configure(c["jax"], c["precision"])
    if set(c["analyses"]) & set(MC_ANALYSES):
        n, steps = c["mc"]["n_samples"], c["integrator"]["n_steps"]
        log.info("run size: %d samples x %d steps = %.3g sample-steps (at about 2e7 sample-steps/s on 2 CPU cores, "
                 "about %.3g s per pass)", n, steps, n * steps, n * steps / 2e7)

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


# ----------------------------------------------------------------------------- the pre-run check

MC_ANALYSES = ("robustness", "gain_conditions", "claims")  # analyses that draw mc.n_samples samples
TABLE_COLUMNS = 32  # about how many per-sample numbers a results table holds besides the drawn fields


def preflight(cfg, outdir: Optional[str] = None, *, hydra_dir: bool = False) -> dict:
    """Everything that can be checked before a run starts, without writing anything and
    without starting JAX: the config's types and ranges (schema.validate, whose parameter
    ranges are quavjax.params.RANGES), the sampling spec (each distribution's support inside
    its field's range), the analyses and their options, the combinations of options, the sample
    count against the design and against this machine's memory, and the paths the run would
    write (mc.out_dir, the output folder). Returns the validated plain config; raises
    ConfigError / AnalysisUnavailable naming the key. hydra_dir: outdir is a Hydra run folder
    (an earlier run's .hydra record there is not overwritten either)."""
    from . import experiments, schema

    c = schema.validate(cfg)
    model, it = c["model"]["name"], c["integrator"]
    dt = None if it.get("tol") is not None else it["dt"]
    spec = None
    try:
        from quavjax.mc.spec import UncertaintySpec
    except ImportError:  # the Monte Carlo engine is missing: experiments.check says so if needed
        UncertaintySpec = None
    if UncertaintySpec is not None:
        try:
            spec = UncertaintySpec.from_dict(c["uncertainty"], where="uncertainty", model=model, dt=dt)
        except ValueError as e:
            raise schema.ConfigError(str(e)) from None
    experiments.check(c)
    _check_combinations(c, spec)
    if spec is not None and set(c["analyses"]) & set(MC_ANALYSES):
        _check_size(c, spec)
    if c["mc"].get("out_dir"):
        _check_folder("mc.out_dir", c["mc"]["out_dir"])
    if outdir is not None:
        _check_folder("hydra.run.dir", outdir)
        clash = [f for f in REPORT_FILES if os.path.exists(os.path.join(outdir, f))]
        if hydra_dir and os.path.exists(os.path.join(outdir, ".hydra", "overrides.yaml")):
            clash.append(os.path.join(".hydra", "overrides.yaml"))
        if clash:
            raise schema.ConfigError(
                f"hydra.run.dir: the output folder {outdir} already holds a run ({clash[0]}); "
                "quavjax never overwrites an earlier run: choose a new folder"
            )
    return c


def _check_combinations(c: dict, spec) -> None:
    """Options that are valid alone and not together (the API's own rules: sim.check_integrator_options)."""
    from quavjax.disturbance import NOISE_FIELDS
    from quavjax.sim import check_integrator_options

    from .schema import _INTEGRATOR_KEYS, ConfigError

    it = c["integrator"]
    noisy = [f"params.{f}" for f in NOISE_FIELDS if any(float(x) != 0 for x in c["params"][f])]
    if spec is not None:
        for f in NOISE_FIELDS:
            fs = spec.fields.get(f)
            if fs is not None:
                dists = fs.axes if fs.axes is not None else (fs.dist,)
                if any(d.support() != (0.0, 0.0) for d in dists):
                    noisy.append(f"uncertainty.fields.{f}")
    try:
        check_integrator_options(it["method"], compensated=it.get("compensated", False), tol=it.get("tol"),
                                 noise=bool(noisy), names={**_INTEGRATOR_KEYS, "noise": ", ".join(noisy)})
    except ValueError as e:
        raise ConfigError(str(e)) from None


def _available_memory() -> Optional[int]:
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def _bytes(x: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if x < 1024 or unit == "EiB":
            return f"{x:.3g} {unit}"
        x /= 1024
    return f"{x:.3g} EiB"  # pragma: no cover


def _check_size(c: dict, spec) -> None:
    """mc.n_samples against the design (grid size, Sobol's 2^32 points) and against this
    machine's memory: the drawn parameters and the results table stay on the host."""
    from quavjax.mc import sampling

    from .schema import ConfigError

    n = c["mc"]["n_samples"]
    from quavjax.params import VECTOR_FIELDS

    width = sum(3 if f in VECTOR_FIELDS else 1 for f in spec.fields)
    per_sample = sampling.bytes_per_sample(spec) + 8 * (width + TABLE_COLUMNS)
    need = n * per_sample
    avail = _available_memory()
    if avail is not None and need > avail:
        raise ConfigError(
            f"mc.n_samples={n} needs about {_bytes(need)} of host memory ({per_sample} bytes per sample for the "
            f"drawn parameters and the results table), more than the {_bytes(avail)} available: lower "
            "mc.n_samples, or split the run over several seeds (mc.seed)"
        )
    if "robustness" in c["analyses"]:  # the count the design can make (grid: its size; Sobol: 2^32)
        try:
            sampling.check_size(spec, n, where="mc.n_samples")
        except ValueError as e:
            raise ConfigError(str(e)) from None


def _check_folder(key: str, path) -> None:
    """The folder can be created (or exists as a folder) and written: nothing is created here."""
    from .schema import ConfigError

    p = str(path)
    if "\0" in p:
        raise ConfigError(f"{key}={p!r}: a path cannot contain a NUL character")
    full = os.path.abspath(os.path.expanduser(p))
    for part in full.split(os.sep):
        if len(part.encode("utf-8", "surrogateescape")) > 255:
            raise ConfigError(f"{key}: the path component {part[:40]}... is longer than 255 bytes")
    if os.path.exists(full) and not os.path.isdir(full):
        raise ConfigError(f"{key}={p}: {full} is a file, not a folder")
    anc = full
    while not os.path.exists(anc):
        parent = os.path.dirname(anc)
        if parent == anc:
            break
        anc = parent
    if not os.path.isdir(anc):
        raise ConfigError(f"{key}={p} cannot be created: {anc} is a file, not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise ConfigError(f"{key}={p} cannot be {'written' if anc == full else 'created'}: no permission to "
                          f"write in {anc}")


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


def _debug() -> bool:
    return os.environ.get("HYDRA_FULL_ERROR") == "1" or bool(os.environ.get("QUAVJAX_DEBUG"))


def _task(cfg) -> Optional[dict]:
    from .experiments import AnalysisUnavailable
    from .schema import ConfigError

    meta = _hydra_meta()
    outdir = meta.get("output_dir") or os.getcwd()
    try:
        summary = run_experiment(cfg, outdir, meta=meta)
    except (ConfigError, AnalysisUnavailable) as e:
        _die(e)
    except (ValueError, OSError, MemoryError) as e:  # an API boundary refused an argument, a path, a size
        if _debug():
            raise
        _die(e)
    print(f"quavjax: report written to {os.path.join(outdir, 'report.html')}", file=sys.stderr)
    return {"output_dir": outdir, "headline": summary.get("headline", {}), "verdicts": summary.get("verdicts", [])}


def _die(e):
    msg = str(e) if not isinstance(e, (OSError, MemoryError)) else _os_message(e)
    print(f"quavjax: error: {msg}", file=sys.stderr)
    sys.stderr.flush()
    # SystemExit passes through Hydra's job runner (it catches Exception only): exit 2, no traceback
    raise SystemExit(EXIT_CONFIG)


def _os_message(e) -> str:
    if isinstance(e, MemoryError):
        return f"out of memory ({e or 'MemoryError'}): lower mc.n_samples or mc.chunk_size"
    where = f": {e.filename}" if getattr(e, "filename", None) else ""
    return f"{e.strerror or type(e).__name__}{where}" if e.strerror else str(e)


# ----------------------------------------------------------------------------- before Hydra starts


def _plain_run(argv) -> Optional[list]:
    """The overrides of a plain single run (the case the pre-run check covers), else None:
    --help, --cfg, --info, --multirun, another config ... are left to Hydra."""
    try:
        from hydra._internal.utils import get_args_parser

        args = get_args_parser().parse_args(list(argv))
    except (SystemExit, Exception):  # argparse's own error: Hydra prints it
        return None
    if (args.help or args.hydra_help or args.cfg or args.info or args.shell_completion or args.multirun
            or args.config_path or args.config_name or args.config_dir or args.experimental_rerun):
        return None
    return list(args.overrides)


def _multirun_first_job(argv) -> Optional[list]:
    """For ``quavjax -m <overrides>``: the overrides with every sweep replaced by its first value
    (enough to find unknown keys and missing choices, which do not depend on the value), or None
    when that cannot be done faithfully (a glob, a value that does not read back alone)."""
    try:
        from hydra._internal.utils import get_args_parser
        from hydra.core.override_parser.overrides_parser import OverridesParser

        args = get_args_parser().parse_args(list(argv))
        if not args.multirun or args.config_path or args.config_name or args.config_dir or args.cfg or args.help:
            return None
        parser = OverridesParser.create()
        out = []
        for o in parser.parse_overrides(list(args.overrides)):
            if o.is_sweep_override():
                first = f"{o.get_key_element()}={next(iter(o.sweep_string_iterator()))}"
                if parser.parse_override(first).is_sweep_override():
                    return None
                out.append(first)
            else:
                out.append(o.input_line)
        return out
    except Exception:
        return None


def check_command_line(argv) -> Optional[str]:
    """The pre-run check of ``quavjax <argv>``, in-process and before Hydra writes anything
    (no run folder, no .hydra record, no log): None when the run may start (or when the command
    is not a plain single run, left to Hydra), else the one- or two-line message it is refused
    with. Composition errors (unknown keys, wrong types, missing choices, bad syntax) are said
    in one line with a "did you mean"; then ``preflight``."""
    from omegaconf import OmegaConf, open_dict, read_write

    from . import compose
    from .experiments import AnalysisUnavailable
    from .schema import ConfigError

    overrides = _plain_run(argv)
    if overrides is None:
        first = _multirun_first_job(argv)
        if first is None:
            return None
        try:  # a multirun: the keys and choices of its first job (its values are checked per job)
            compose(first)
        except Exception as e:
            from hydra.errors import MissingConfigException

            if isinstance(e, MissingConfigException) or "Could not override" in str(e):
                return explain_compose_error(e, first)
        return None
    try:
        cfg = compose(overrides, return_hydra_config=True)
    except Exception as e:
        return explain_compose_error(e, overrides)
    try:  # an optional group Hydra skips silently when the name is not there
        sweep = OmegaConf.select(cfg, "hydra.runtime.choices.sweep")
    except Exception:  # pragma: no cover
        sweep = None
    if sweep is not None:
        from . import sweeps
        from .schema import did_you_mean

        names = list(sweeps.files())
        if sweep not in names:
            return f"sweep={sweep}: there is no sweep {sweep!r}{did_you_mean(sweep, names)} (sweeps: {', '.join(names)})"
    try:
        if str(OmegaConf.select(cfg, "hydra.mode") or "").endswith("MULTIRUN"):
            return None
        outdir = str(OmegaConf.select(cfg, "hydra.run.dir"))
        with read_write(cfg), open_dict(cfg):
            cfg.pop("hydra")
    except Exception:  # pragma: no cover (Hydra's own config): let the run report it
        return None
    try:
        preflight(cfg, outdir, hydra_dir=True)
    except (ConfigError, AnalysisUnavailable, ValueError) as e:
        return str(e)
    except (OSError, MemoryError) as e:
        return _os_message(e)
    return None


def explain_compose_error(e: BaseException, overrides=()) -> Optional[str]:
    """One line for Hydra's composition errors, naming the key, with "did you mean"; None for
    an error this does not know (Hydra then reports it itself)."""
    import re

    from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException

    from .schema import did_you_mean

    text = str(e)
    first = text.strip().splitlines()[0] if text.strip() else type(e).__name__
    if isinstance(e, OverrideParseException):
        bad = _unparsable(overrides)
        grammar = "https://hydra.cc/docs/advanced/override_grammar/basic/"
        return f"cannot read the override {bad!r}: {first} (syntax: {grammar})" if bad else f"{first} ({grammar})"
    if isinstance(e, MissingConfigException):
        m = re.search(r"Could not find '([^']+)/([^']+)'", text)
        if m:
            group, name = m.group(1), m.group(2)
            opts = [ln.strip() for ln in text.splitlines() if ln.startswith("\t") and "=" not in ln]
            return (f"{group}={name}: there is no {group} {name!r}{did_you_mean(name, opts)}"
                    + (f" (choices: {', '.join(opts)})" if opts else ""))
        return first
    if isinstance(e, ConfigCompositionException):
        cause = e.__cause__
        m = re.search(r"Could not override '([^']+)'", text)
        if m:
            key = m.group(1)
            missing = getattr(cause, "full_key", None) or key  # the first part of key that is not there
            if not (key == missing or key.startswith(missing + ".")):
                missing = key
            parent, _, last = missing.rpartition(".")
            keys = _sibling_keys(parent, [o for o in overrides if not _override_key(o) == key])
            hint = did_you_mean(last, keys) if keys else ""
            if hint:
                hint = hint.replace("did you mean '", f"did you mean '{parent + '.' if parent else ''}")
            elif keys is not None:
                hint = f" (keys of {parent or 'the config'}: {', '.join(sorted(keys)[:16])}"\
                       f"{', ...' if len(keys) > 16 else ''})"
            if parent.split(".")[0] in _OPEN_NODES:  # mappings that take new entries with +
                hint += f"; to add it, write +{missing}=..."
            return f"{missing} is not a config key{hint}"
        key = getattr(cause, "full_key", None)
        msg = getattr(cause, "msg", None) or (str(cause) if cause is not None else "")
        msg = msg.strip().splitlines()[0] if msg.strip() else ""
        if key and msg:
            return f"{key}: {msg}"
        return f"{first}{': ' + msg if msg else ''}"
    return None


_OPEN_NODES = ("uncertainty", "analysis", "reference")  # Dict[str, Any] nodes of the schema


def _override_key(o: str) -> str:
    return o.lstrip("+~").split("=", 1)[0].split("@", 1)[0]


def _unparsable(overrides) -> Optional[str]:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    for o in overrides:
        try:
            parser.parse_override(o)
        except Exception:
            return o
    return None


def _sibling_keys(parent: str, overrides) -> Optional[list]:
    """The keys beside a misspelled one: of its parent node in the config composed without it."""
    from omegaconf import DictConfig, OmegaConf

    from . import compose

    try:
        cfg = compose(overrides)
    except Exception:
        return None
    node = OmegaConf.select(cfg, parent) if parent else cfg
    while not isinstance(node, DictConfig) and parent:  # a parent that is itself missing: go up
        parent = parent.rpartition(".")[0]
        node = OmegaConf.select(cfg, parent) if parent else cfg
    return [str(k) for k in node.keys()] if isinstance(node, DictConfig) else None


def main() -> None:
    """Console-script entry point (``quavjax``)."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from . import register

    register()
    try:
        refusal = check_command_line(sys.argv[1:])
    except Exception:  # the check itself failed: the run's own validation still reports
        if _debug():
            raise
        refusal = None
    if refusal is not None:
        print(f"quavjax: error: {refusal}", file=sys.stderr)
        sys.stderr.flush()
        raise SystemExit(EXIT_CONFIG)
    import hydra

    decorated = hydra.main(config_path="pkg://quavjax.configs", config_name="config", version_base="1.3")(_task)
    decorated()


if __name__ == "__main__":  # pragma: no cover
    main()
