"""The analyses an experiment can run, one registered function each.

An experiment preset (``configs/experiment/NAME.yaml``) lists analyses by name in
``analyses: [...]``; each name maps to one function here, registered with
``@analysis("name", needs=(...modules...))``. Adding an experiment is a YAML file plus, for a
new kind of analysis, one registration (a producer ``run_x(params, *, t_final, dt, model,
law, reference, basis, ...) -> result`` with ``result.summary()``, and ``report.x.section``)::

    simple_analysis("worst_case", "quavjax.analysis.worstcase:run_worst_case", "quavjax.report.worstcase")

or, for anything else, one function decorated with ``@analysis("name", needs=(...))``
taking a Context and returning an Output.

Options under ``analysis.<name>.*`` in the config are passed as keyword arguments to the
analysis' producer; unknown ones are refused before anything runs (``check_options``).
Nothing here knows Hydra: it takes the validated plain config.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
from typing import Any, Callable, Optional

from .schema import ConfigError

log = logging.getLogger("quavjax")


class AnalysisUnavailable(RuntimeError):
    """An experiment names an analysis whose code is not in this install."""


@dataclasses.dataclass
class Output:
    section: Any  # quavjax.report.section.Section
    summary: Optional[dict] = None  # goes into summary.json under the analysis name
    headline: Optional[dict] = None  # a few numbers for multirun comparison tables


@dataclasses.dataclass
class Analysis:
    name: str
    fn: Callable
    needs: tuple  # modules (optionally "module:attr") the analysis imports
    producer: Optional[str] = None  # "module:function" whose keyword arguments analysis.<name>.* feeds
    description: str = ""
    report: Optional[str] = None  # "module:section": options it takes as keywords go to it instead
    extra_options: tuple = ()  # options the analysis function itself takes
    adaptive: bool = False  # runs integrator.method=dopri5 (the others integrate by fixed-step RK4)


ANALYSES: dict[str, Analysis] = {}


def analysis(name: str, *, needs=(), producer=None, description="", report=None, extra_options=(), adaptive=False):
    def deco(fn):
        ANALYSES[name] = Analysis(name, fn, tuple(needs), producer, description, report, tuple(extra_options),
                                  bool(adaptive))
        return fn

    return deco


def _resolve(spec: str):
    mod, _, attr = spec.partition(":")
    m = importlib.import_module(mod)
    return getattr(m, attr) if attr else m


def missing(name: str) -> list[str]:
    """The modules/attributes of an analysis that cannot be imported (empty: available)."""
    a = ANALYSES[name]
    out = []
    for spec in a.needs + ((a.producer,) if a.producer else ()):
        try:
            _resolve(spec)
        except (ImportError, AttributeError) as e:
            out.append(f"{spec} ({type(e).__name__}: {e})")
    return out


def check(cfg: dict) -> None:
    """Refuse unknown analyses, unavailable ones and unknown options, before anything runs."""
    from quavjax.sim import did_you_mean

    for name in cfg["analyses"]:
        if name not in ANALYSES:
            raise ConfigError(f"analyses: unknown analysis {name!r}{did_you_mean(name, sorted(ANALYSES))} "
                              f"(known: {', '.join(sorted(ANALYSES))})")
        miss = missing(name)
        if miss:
            raise AnalysisUnavailable(
                f"the {name!r} analysis is not available in this install: missing {'; '.join(miss)}"
            )
    method = (cfg.get("integrator") or {}).get("method", "rk4")
    if method != "rk4":
        fixed = [a for a in cfg["analyses"] if not ANALYSES[a].adaptive]
        if fixed:
            ok = sorted(a for a, v in ANALYSES.items() if v.adaptive)
            raise ConfigError(
                f"integrator.method={method} is supported by the Monte Carlo run ({', '.join(ok)}) only; this "
                f"experiment also runs {', '.join(fixed)} (fixed-step RK4): use integrator=rk4, or analyses=[{ok[0]}]"
            )
    for name, opts in (cfg.get("analysis") or {}).items():
        if name not in ANALYSES:
            raise ConfigError(f"analysis.{name}: unknown analysis{did_you_mean(name, sorted(ANALYSES))} "
                              f"(known: {', '.join(sorted(ANALYSES))})")
        if opts is None:
            continue
        if not isinstance(opts, dict):
            raise ConfigError(f"analysis.{name} must be a mapping of options, got {opts!r}")
        a = ANALYSES[name]
        if name in cfg["analyses"] and a.producer:
            allowed = _keywords(a.producer) | _keywords(a.report) | set(a.extra_options)
            if None in allowed:  # a **kwargs producer takes anything
                continue
            for k in opts:
                if k not in allowed:
                    raise ConfigError(
                        f"analysis.{name}.{k} is not an option of {a.producer}"
                        + (f" or {a.report}" if a.report else "") + did_you_mean(k, sorted(allowed))
                        + f" (options: {', '.join(sorted(allowed))})"
                    )


_STRUCTURAL = {"params", "result", "results", "outdir"}


def _keywords(spec: Optional[str]) -> set:
    """Keyword names a function takes ({None} if it takes **kwargs)."""
    if not spec:
        return set()
    from quavjax.options import keywords

    names, any_kw = keywords(_resolve(spec))
    return (names - _STRUCTURAL) | ({None} if any_kw else set())


def split_options(a: "Analysis", opts: dict) -> tuple[dict, dict]:
    """(producer options, report-section options) of analysis.<name>.*."""
    rep = _keywords(a.report) - {None}
    prod = _keywords(a.producer)
    to_report = {k: v for k, v in opts.items() if k in rep and k not in prod}
    return {k: v for k, v in opts.items() if k not in to_report}, to_report


# ----------------------------------------------------------------------------- context


class Context:
    """What an analysis function gets: the validated config, the output folder and the
    config turned into the library's objects (Params, basis, reference)."""

    def __init__(self, cfg: dict, outdir: str):
        self.cfg = cfg
        self.outdir = outdir
        self.notes: list[str] = []  # plain-word notes for the "what was run" section
        self.cache: dict = {}

    # --- library objects
    @property
    def params(self):
        if "params" not in self.cache:
            from quavjax.params import Params

            self.cache["params"] = Params(**self.cfg["params"]).as_arrays()
        return self.cache["params"]

    @property
    def basis(self):
        if "basis" not in self.cache:
            from quavjax.basis import make_basis

            b = self.cfg["basis"]
            if b["kind"] == "diagonal":
                kw = dict(count=b["count"], low=b["low"], high=b["high"], width=b["width"])
            else:
                kw = dict(per_axis=b["per_axis"], low=b["low"], high=b["high"], width=b["width"])
            self.cache["basis"] = make_basis(b["kind"], **kw)
        return self.cache["basis"]

    @property
    def reference(self):
        if "reference" not in self.cache:
            from quavjax.reference import make_reference

            self.cache["reference"] = make_reference(dict(self.cfg["reference"]))
        return self.cache["reference"]

    @property
    def model(self) -> str:
        return self.cfg["model"]["name"]

    @property
    def law(self) -> str:
        return self.cfg["law"]["name"]

    def sim_kwargs(self, adaptive_ok: bool = False) -> dict:
        """The structural settings every simulating analysis takes."""
        it = self.cfg["integrator"]
        if it.get("method", "rk4") != "rk4" and not adaptive_ok:
            raise ConfigError(f"integrator.method={it['method']} is supported by the Monte Carlo run "
                              "(experiment=robustness) only; use integrator.method=rk4 here")
        return dict(
            t_final=it["t_final"], dt=it["dt"], model=self.model, law=self.law,
            reference=self.reference, basis=self.basis, save_every=it["save_every"],
            compensated=it["compensated"],
        )

    def options(self, name: str) -> dict:
        """analysis.<name>.* meant for the producer (those the report section takes are not)."""
        return split_options(ANALYSES[name], self.all_options(name))[0]

    def report_options(self, name: str) -> dict:
        return split_options(ANALYSES[name], self.all_options(name))[1]

    def all_options(self, name: str) -> dict:
        return dict((self.cfg.get("analysis") or {}).get(name) or {})

    def call(self, fn: Callable, *args, _analysis: str = "", _defaults: Optional[dict] = None, **kwargs):
        """Call fn with the keyword arguments it accepts. A setting it does not take is noted
        in the report when its value is not the library default (so a reader knows that, e.g.,
        the paper reproduction ran both laws whatever ``law=`` said)."""
        from quavjax.options import keywords

        sig, any_kw = keywords(fn)
        if any_kw:
            return fn(*args, **kwargs)
        use = {k: v for k, v in kwargs.items() if k in sig}
        defaults = {"model": "intermediary", "law": "scalar", "compensated": False, **(_defaults or {})}
        for k, v in kwargs.items():
            if k in use or k not in defaults:
                continue
            if v != defaults[k]:
                who = _analysis or getattr(fn, "__qualname__", "analysis")
                self.notes.append(f"The {who} analysis does not take `{k}`; `{k}={v}` did not apply to it.")
        return fn(*args, **use)

    # --- the Monte Carlo batch, shared by every analysis of a run that wants it
    def mc_results(self):
        if "mc" not in self.cache:
            self.cache["mc"] = _run_mc(self)
        return self.cache["mc"]


# ----------------------------------------------------------------------------- analyses


def _section_or_fail(mod, result, outdir, name, **options):
    sec = mod.section(result, outdir, **options)
    from quavjax.report.section import Section

    if not isinstance(sec, Section):
        raise TypeError(f"{mod.__name__}.section returned {type(sec).__name__}, not a Section ({name})")
    return sec


def _summary_of(result) -> Optional[dict]:
    fn = getattr(result, "summary", None)
    return fn() if callable(fn) else None


@analysis(
    "paper",
    needs=("quavjax.analysis.paper:run_paper", "quavjax.report.paper:section"),
    producer="quavjax.analysis.paper:run_paper",
    report="quavjax.report.paper:section",
    description="the paper's Section 4 case, both laws, Figures 2-7",
)
def _paper(ctx: Context) -> Output:
    from quavjax.analysis.paper import run_paper
    from quavjax.report import paper as rp

    kw = {**ctx.sim_kwargs(), **ctx.options("paper")}  # analysis.paper.* (dt, save_every, ...) win
    result = ctx.call(run_paper, ctx.params, _analysis="paper", **kw)
    sec = _section_or_fail(rp, result, ctx.outdir, "paper", **ctx.report_options("paper"))
    facts = getattr(result, "facts", {}) or {}
    head = {}
    law = facts.get("law", "scalar") if isinstance(facts, dict) else "scalar"
    sc = facts.get(law, {}) if isinstance(facts, dict) else {}  # the configured law's numbers
    for k in ("rms_e1", "rms_e1_tail", "max_e1", "adapt_final", "nn_term_peak_over_kappa2", "Uz_le0_time"):
        if isinstance(sc.get(k), (int, float)):
            head[f"paper.{k}"] = sc[k]
    return Output(sec, summary=_summary_of(result), headline=head)


@analysis(
    "nominal",
    needs=("quavjax.kernel:simulate", "quavjax.analysis.paper:trajectory_facts", "quavjax.report.nominal:section"),
    description="one closed loop with the configured model, law, reference and basis",
)
def _nominal(ctx: Context) -> Output:
    import jax
    import numpy as np

    from quavjax.analysis.paper import trajectory_facts
    from quavjax.reference import describe
    from quavjax.report import nominal as rn
    from quavjax.kernel import simulate

    kw = ctx.sim_kwargs()
    tr = simulate(ctx.params, **kw)
    tr = jax.tree.map(np.asarray, tr)
    facts = trajectory_facts(tr, ctx.params, kw["dt"] * kw["save_every"], ctx.basis)
    settings = {"model": ctx.model, "law": ctx.law, "reference": describe(ctx.reference)["kind"],
                "basis_width": float(np.asarray(ctx.basis.width)), "basis_size": ctx.basis.size,
                "dt": kw["dt"], "t_final": kw["t_final"], "dtype": str(tr.p.dtype)}
    sec = _section_or_fail(rn, {"trajectory": tr, "facts": facts, "settings": settings}, ctx.outdir, "nominal")
    head = {f"nominal.{k}": v for k, v in sec.data.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
            and v is not None}
    head["nominal.diverged"] = float(sec.data["diverged"])
    return Output(sec, summary={"facts": facts, "settings": settings}, headline=head)


def _run_mc(ctx: Context):
    import quavjax.mc as mc
    from quavjax.mc.spec import UncertaintySpec

    try:
        spec = UncertaintySpec.from_dict(ctx.cfg["uncertainty"], where="uncertainty")
    except ValueError as e:
        raise ConfigError(str(e)) from None
    m, tol = ctx.cfg["mc"], ctx.cfg["integrator"].get("tol")
    batch = mc.sample(spec, m["n_samples"], m["seed"], ctx.params, reference=ctx.reference)
    kw = ctx.sim_kwargs(adaptive_ok=True)
    kw.pop("save_every", None)
    structural = {k: kw[k] for k in ("t_final", "model", "law", "reference", "basis")}
    it = ctx.cfg["integrator"]
    adaptive = {}
    if it.get("method", "rk4") == "dopri5":  # dt is the metric grid; the step adapts per block
        adaptive = dict(integrator="dopri5", rtol=float(it["rtol"]), group_by=it.get("group_by"))
        kw.pop("compensated", None)
    meta = {"seed": int(m["seed"]), "spec": spec.to_dict(), "design": spec.design}
    if tol is not None:  # the user asked for an accuracy, not a dt
        kw["dt"], info = mc.choose_dt(batch, tol, seed=m["seed"], return_info=True, **structural)
        meta["dt_choice"] = {"tol": tol, "dt": info.dt, "n_steps": info.n_steps, "est_error": info.est_error}
    kw.update(chunk_size=m["chunk_size"], save_traces=m["save_traces"], worst_traces=m["worst_traces"],
              out_dir=m["out_dir"], progress=ctx.cfg["progress"], meta=meta)
    if m["workers"]:  # one campaign over submitit workers sharing one chunk store, then gathered here
        import os

        from quavjax.mc import campaign

        from quavjax.options import keywords

        takes = keywords(mc.simulate_batch)[0]
        ckw = {k: v for k, v in {**kw, **adaptive, **ctx.options("robustness")}.items()
               if k in takes and k not in ("out_dir", "meta", "chunk_size")}
        out = m["out_dir"] or os.path.join(ctx.outdir, "campaign")
        log.info("campaign: %d samples by %d %s workers into %s", m["n_samples"], m["workers"], m["launcher"], out)
        results = campaign.run_campaign(spec, m["n_samples"], m["seed"], base=ctx.params, out_dir=out,
                                        workers=m["workers"], executor=m["launcher"],
                                        executor_options=dict(m["executor"]), chunk_size=m["chunk_size"], **ckw)
        results.metadata["meta"].update(meta)
    else:
        # the config's names become the run's objects here (one table: quavjax.options.FLAT)
        from quavjax.options import FLAT, from_flat

        flat = {**kw, **adaptive, **ctx.options("robustness")}
        loop, solver, output, runner = from_flat("mc", {k: flat.pop(k) for k in list(flat) if k in FLAT})
        results = mc.simulate_batch(batch, loop, solver, output=output, runner=runner, **flat)
    if m["check_accuracy"]:  # the achieved error, measured after the run against a tight solve
        extra = ({"integrator": "dopri5", "rtol": adaptive["rtol"], "group_by": adaptive["group_by"],
                  "block_size": results.metadata["config"]["block_size"]} if adaptive
                 else {"compensated": kw["compensated"]})
        acc = mc.check_accuracy(batch, kw["dt"], subsample=m["check_accuracy"], seed=m["seed"], table=results.table,
                                **extra, **structural)
        results.metadata["accuracy"] = {k: acc[k] for k in ("max_pos_error", "worst_index", "t_at_max", "indices",
                                                            "n_compared", "not_comparable", "table_check", "grid", "steps") if k in acc}
        tc = acc["table_check"]
        if acc["not_comparable"]:
            log.info("accuracy: %d of %d checked samples diverge in the DOP853 reference too (%s): no position "
                     "error is measured for them", len(acc["not_comparable"]), len(acc["indices"]), acc["not_comparable"])
        if not acc["n_compared"]:
            log.warning("accuracy: no checked sample stays bounded, so the run's accuracy is not measured")
        log.info("accuracy: max position error %.3g m against DOP853 on %d bounded samples; the table's own metrics of "
                 "the %d comparable ones agree with the reference's to %.2g relative (worst: %s)%s",
                 acc["max_pos_error"], acc["n_compared"], tc["n_compared"], tc["max_rel"],
                 tc["worst_metric"], f"; {len(tc['status_disagrees'])} table status(es) contradict a bounded "
                 f"reference: {tc['status_disagrees']}" if tc["status_disagrees"] else "")
    return results


@analysis(
    "full_case",
    needs=("quavjax.report.full_case:measure", "quavjax.report.full_case:section"),
    description="the paper's own case (its parameters, whatever params.* and model= say) on the full "
                "quadrotor model: does it fly, and if not, why, with numbers; and from a feasible start",
)
def _full_case(ctx: Context) -> Output:
    from quavjax.report import full_case

    facts = full_case.measure()  # the paper's parameters: its text speaks of the paper's case
    sec = _section_or_fail(full_case, facts, ctx.outdir, "full_case")
    return Output(sec, summary=facts)


@analysis(
    "robustness",
    needs=("quavjax.mc:sample", "quavjax.mc:simulate_batch", "quavjax.mc:summary", "quavjax.mc.spec:UncertaintySpec",
           "quavjax.report.mc:section"),
    producer="quavjax.mc:simulate_batch",
    report="quavjax.report.mc:section",
    description="Monte Carlo over the uncertain quantities (uncertainty.*, mc.*)",
    adaptive=True,
)
def _robustness(ctx: Context) -> Output:
    import os

    import quavjax.mc as mc
    from quavjax.report import mc as rmc

    results = ctx.mc_results()
    results.metadata["params_replaced_by_uncertainty"] = _params_replaced(ctx)  # said loudly in the section
    results.to_npz(os.path.join(ctx.outdir, "mc_results.npz"))
    results.to_parquet(os.path.join(ctx.outdir, "mc_results.parquet"), traces=False)  # traces: to_npz wrote them
    ropts = ctx.report_options("robustness")
    sec = _section_or_fail(rmc, results, ctx.outdir, "robustness", **ropts)
    skw = {k: ropts[k] for k in ("tol", "metric") if k in ropts}
    s = mc.summary(results, **skw)
    head = {}
    succ = s.get("success") or {}
    if isinstance(succ.get("rate"), (int, float)):
        head["mc.success_rate"] = succ["rate"]
    for k, v in (s.get("counts") or {}).items():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and k in ("n", "ok", "diverged", "non_finite"):
            head[f"mc.{k}"] = v
    for k, v in (sec.data or {}).items():  # the section's own numbers, settings (tol, level...) left out
        if (isinstance(v, (int, float)) and not isinstance(v, bool) and len(head) < 8
                and k not in ("tol", "settle_time", "level", "n_worst", "seed")):
            head.setdefault(f"mc.{k}", v)
    return Output(sec, summary=s, headline=head)


def _params_replaced(ctx: Context) -> list:
    """params.* fields set to a value other than the default that the Monte Carlo does not use,
    because uncertainty.fields has an entry for them (the sample's value comes from the entry).
    The Monte Carlo keeps drawing them (the experiment's uncertainty box is what it is); the
    report says so with a WARNING verdict, so a set value is never replaced silently."""
    import numpy as np

    from quavjax.params import Params

    fields = (ctx.cfg.get("uncertainty") or {}).get("fields") or {}
    default = Params()
    out = []
    for name in fields:
        if name not in ctx.cfg["params"]:
            continue
        v, d = np.asarray(ctx.cfg["params"][name], float), np.asarray(getattr(default, name), float)
        if v.shape != d.shape or not np.allclose(v, d, rtol=1e-12, atol=0, equal_nan=True):
            out.append({"field": name, "value": _short(v), "default": _short(d)})
    return out


def _params_not_default(ctx: Context) -> list:
    """(field, value) of the params.* that differ from the library's defaults."""
    import numpy as np

    from quavjax.params import Params

    default = Params()
    out = []
    for name, v in ctx.cfg["params"].items():
        if not hasattr(default, name):
            continue
        a, d = np.asarray(v, float), np.asarray(getattr(default, name), float)
        if a.shape != d.shape or not np.allclose(a, d, rtol=1e-12, atol=0, equal_nan=True):
            out.append((name, _short(a)))
    return out


def _short(a) -> str:
    import numpy as np

    a = np.asarray(a, float)
    return f"{float(a):g}" if a.ndim == 0 else "[" + ", ".join(f"{x:g}" for x in a.reshape(-1)) + "]"


def simple_analysis(name: str, producer: str, report_module: str, *, description: str = "", extra=None,
                    headline=None):
    """Register the usual shape of analysis: ``result = producer(params, **settings, **options)``,
    ``section = report_module.section(result, outdir)``, ``summary = result.summary()``.

    extra(ctx) -> dict: more keyword arguments (e.g. the sample count); like the structural
    settings they are passed only when the producer takes them; ``analysis.<name>.*`` win."""

    def fn(ctx: Context) -> Output:
        run = _resolve(producer)
        rep = _resolve(report_module)
        kw = {**ctx.sim_kwargs(), **(extra(ctx) if extra else {}), **ctx.options(name)}
        result = ctx.call(run, ctx.params, _analysis=name, **kw)
        sec = _section_or_fail(rep, result, ctx.outdir, name, **ctx.report_options(name))
        summ = _summary_of(result)
        head = headline(summ) if headline else _flat_numbers(summ, name)
        return Output(sec, summary=summ, headline=head)

    fn.__name__ = f"_{name}"
    analysis(name, needs=(producer, f"{report_module}:section"), producer=producer, description=description,
             report=f"{report_module}:section")(fn)
    return fn


def _mc_settings(ctx: Context) -> dict:
    m = ctx.cfg["mc"]
    return {"n_samples": m["n_samples"], "seed": m["seed"], "progress": ctx.cfg["progress"]}


def _bound_headline(summ) -> dict:
    head = {}
    for ch, d in ((summ or {}).get("choices") or {}).items():
        for k in ("c_over_a", "max_L2_over_envelope"):
            v = d.get(k)
            if isinstance(v, dict):  # a batch: the median
                v = v.get("50", v.get(50, v.get("p50")))
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                head[f"bounds.{ch}.{k}"] = v
    return head


simple_analysis(
    "bound_check", "quavjax.analysis.bounds:run_bound_check", "quavjax.report.bounds",
    description="Theorem 1's SGUUB bound c/a and envelope (3.27), for each Psi choice", headline=_bound_headline,
)
@analysis(
    "gain_conditions",
    needs=("quavjax.analysis.gains:run_gain_study", "quavjax.report.gains:section"),
    producer="quavjax.analysis.gains:run_gain_conditions",
    report="quavjax.report.gains:section",
    extra_options=("scenarios",),
    description="kappa1, kappa2 across and below the theorem's region (kappa1 > 1/2, kappa2 > 1), in three "
    "scenarios: non-negative damping, negative damping, ideal attitude with thrust and tilt limits",
)
def _gain_conditions(ctx: Context) -> Output:
    from quavjax.analysis.gains import SCENARIOS, run_gain_study
    from quavjax.report import gains as rg

    m, it = ctx.cfg["mc"], ctx.cfg["integrator"]
    opts = ctx.options("gain_conditions")
    scen = opts.pop("scenarios", None)
    scenarios = SCENARIOS if scen is None else {k: SCENARIOS[k] for k in scen}
    if ctx.model != "intermediary":
        ctx.notes.append("The gain_conditions analysis sets the model per scenario; `model=` did not apply to it.")
    kw = dict(law=ctx.law, reference=ctx.reference, basis=ctx.basis, base=ctx.params, t_final=it["t_final"],
              dt=it["dt"], chunk_size=m["chunk_size"])
    kw.update(opts)
    results = run_gain_study(m["n_samples"], m["seed"], scenarios=scenarios, **kw)
    sec = _section_or_fail(rg, results, ctx.outdir, "gain_conditions", **ctx.report_options("gain_conditions"))
    summ = {r.name: r.summary() for r in results}
    head = {}
    for r in results:
        s = r.summary()
        n = max(1, s["n"])
        for c in ("tracks", "diverged"):
            head[f"gains.{r.name}.{c}_rate"] = s["counts"][c] / n
    return Output(sec, summary=summ, headline=head)


@analysis(
    "claims",
    needs=("quavjax.analysis.claims:run_claims", "quavjax.report.claims:section"),
    producer="quavjax.analysis.claims:run_claims",
    report="quavjax.report.claims:section",
    description="the paper's claims: cost per step, adaptive amplitude, NN activity",
)
def _claims(ctx: Context) -> Output:
    from quavjax.analysis.claims import run_claims
    from quavjax.report import claims as rc

    m, it = ctx.cfg["mc"], ctx.cfg["integrator"]
    for k, default in (("model", "intermediary"), ("law", "scalar")):
        if ctx.cfg[k]["name"] != default:
            ctx.notes.append(f"The claims analysis runs its own fixed cases; `{k}={ctx.cfg[k]['name']}` did not apply to it.")
    set_params = _params_not_default(ctx)
    if set_params:  # its "paper's case" is paper_params(), whatever params.* say
        ctx.notes.append("The claims analysis runs the paper's case (quavjax.paper_params()) and its own draws; "
                         + ", ".join(f"`params.{k}={v}`" for k, v in set_params) + " did not apply to it.")
    if ctx.cfg["reference"].get("kind", "helix") != "helix":
        ctx.notes.append(f"The claims analysis runs the paper's helix; `reference={ctx.cfg['reference']['kind']}` "
                         "did not apply to it.")
    kw = dict(n_samples=m["n_samples"], seed=m["seed"], t_final=it["t_final"], dt=it["dt"])
    kw.update(ctx.options("claims"))
    result = run_claims(**kw)
    sec = _section_or_fail(rc, result, ctx.outdir, "claims", **ctx.report_options("claims"))
    summ = _summary_of(result) or {}
    head = {}
    comp = summ.get("computation") or {}
    if comp.get("counts") and comp.get("speedup"):
        head[f"claims.speedup_scalar_vs_matrix_at_{comp['counts'][-1]}"] = comp["speedup"][-1]
    amp = (summ.get("amplitude") or {}).get("psi_smaller") or {}
    if isinstance(amp.get("rate"), (int, float)):
        head["claims.psi_hat_smaller_than_W_rate"] = amp["rate"]
    return Output(sec, summary=summ, headline=head or _flat_numbers(summ, "claims"))


simple_analysis(
    "worst_case", "quavjax.analysis.worstcase:run_worst_case", "quavjax.report.worstcase",
    description="gradient-based worst-case search over the uncertainty box, against Monte Carlo",
)
simple_analysis(
    "tuning", "quavjax.analysis.tuning:run_tuning", "quavjax.report.tuning",
    description="gain tuning with optax, judged on a held-out Monte Carlo set",
)
simple_analysis(
    "sensitivity", "quavjax.analysis.sensitivity:run_sensitivity", "quavjax.report.sensitivity",
    description="Sobol indices and local elasticities of a metric over the uncertainty box",
)


def _flat_numbers(d, prefix, limit=8) -> dict:
    out = {}
    if not isinstance(d, dict):
        return out

    def walk(x, path):
        if len(out) >= limit:
            return
        if isinstance(x, dict):
            for k, v in x.items():
                if k not in ("config", "level"):
                    walk(v, f"{path}.{k}")
        elif isinstance(x, (int, float)) and not isinstance(x, bool):
            out[path] = x

    walk(d, prefix)
    return out
