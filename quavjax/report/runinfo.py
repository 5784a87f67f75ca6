"""The "What was run" section: experiment, config, seeds, versions, git revision, [choice]s."""

from __future__ import annotations

import json

from .section import Section, Table


def section(meta: dict) -> Section:
    """meta: {experiment, description, analyses, choices (group -> option), overrides, config,
    seeds, versions, git, host, jax, paper_choices (lines), notes, timings (analysis -> s)}."""
    git = meta.get("git") or {}
    commit = git.get("commit") or "unknown (not a git checkout)"
    if git.get("dirty"):
        commit += " (with uncommitted changes)"
    jx = meta.get("jax") or {}
    cfg = meta.get("config") or {}
    it = cfg.get("integrator", {})
    mc = cfg.get("mc", {})
    lines = [
        f"Experiment **{meta.get('experiment', '?')}**"
        + (f": {meta['description']}" if meta.get("description") else "")
        + f". Analyses run: {', '.join(meta.get('analyses', []))}.",
        "",
        f"- Command: `{' '.join(meta.get('host', {}).get('argv', []))}`",
        f"- Overrides: {', '.join(f'`{o}`' for o in meta.get('overrides', [])) or 'none'}",
        f"- Model `{cfg.get('model', {}).get('name')}`, law `{cfg.get('law', {}).get('name')}`, "
        f"reference `{cfg.get('reference', {}).get('kind')}`, basis `{cfg.get('basis', {}).get('kind')}` "
        f"(width {cfg.get('basis', {}).get('width')})",
        f"- Integrator {it.get('method')} dt = {it.get('dt')} s, t_final = {it.get('t_final')} s, "
        f"precision {cfg.get('precision')} (x64 {'on' if jx.get('x64') else 'off'})",
    ]
    if set(meta.get("analyses", [])) - {"paper", "nominal", "bound_check"}:
        lines.append(
            f"- Samples: mc.n_samples = {mc.get('n_samples')}, mc.seed = {mc.get('seed')}; Monte Carlo design "
            f"`{(cfg.get('uncertainty') or {}).get('design', 'random')}` (analyses with their own sampling "
            "options state them in their section)"
        )
    lines += [
        f"- Devices: {jx.get('devices')} × {jx.get('platform')} {jx.get('device_kind', '')}; "
        f"compilation cache: `{jx.get('compilation_cache') or 'off'}`",
        f"- git revision: `{commit}`; started {meta.get('host', {}).get('started_utc', '?')} "
        f"on {meta.get('host', {}).get('hostname', '?')}",
    ]
    notes = meta.get("notes") or []
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    pc = meta.get("paper_choices") or []
    if pc and "paper" not in meta.get("analyses", []):  # the paper section lists its own
        lines += ["", "The paper's open [choice]s as used in this run (docs/equations.md):", ""] + [f"- {c}" for c in pc]
    lines += ["", "The full composed configuration:", "", "```yaml", meta.get("config_yaml", "").rstrip(), "```"]
    tables = []
    choices = meta.get("choices") or {}
    if choices:
        tables.append(Table("Config groups in force", ["group", "option"], [[k, str(v)] for k, v in choices.items()]))
    vers = meta.get("versions") or {}
    if vers:
        tables.append(Table("Versions", ["package", "version"], [[k, v] for k, v in vers.items()]))
    tim = meta.get("timings") or {}
    if tim:
        tables.append(Table("Wall time per analysis (s, including compilation)", ["analysis", "seconds"],
                            [[k, float(v)] for k, v in tim.items()]))
    data = {k: meta.get(k) for k in ("experiment", "analyses", "choices", "overrides", "seeds", "versions", "git",
                                     "jax", "host", "timings", "notes")}
    json.dumps(data, default=str)  # fail early if something is not serialisable
    return Section(key="run", title="What was run", text="\n".join(lines), tables=tables, data=data)
