"""Gather a multirun's jobs into one comparison table and one combined report."""

from __future__ import annotations

import csv
import json
import math
import os

from quavjax.report import comparison as rcomp
from quavjax.report import document
from quavjax.report.section import Section

from .callbacks import RESULT_FILE


def load_jobs(sweep_dir: str) -> list[dict]:
    """Every job_result.json under sweep_dir (one folder level down), sorted by job number."""
    jobs = []
    for entry in sorted(os.listdir(sweep_dir)):
        p = os.path.join(sweep_dir, entry, RESULT_FILE)
        if os.path.isfile(p):
            with open(p, encoding="utf-8") as fh:
                rec = json.load(fh)
            rec["folder"] = entry
            jobs.append(rec)
    jobs.sort(key=lambda r: (r.get("num") is None, r.get("num") or 0, r["folder"]))
    return jobs


def comparison(jobs: list[dict]) -> tuple[list[str], list[list], list[str]]:
    """(columns, rows, metric names): one row per job, its swept overrides, status and the
    headline numbers every job reports; a last row gives each metric's relative spread
    (max - min) / max|value| across the completed jobs."""
    varied = _varied_keys(jobs)
    metrics: list[str] = []
    for j in jobs:
        for k in ((j.get("result") or {}).get("headline") or {}):
            if k not in metrics:
                metrics.append(k)
    columns = ["job"] + varied + ["status"] + metrics
    rows = []
    for j in jobs:
        ov = _override_dict(j)
        head = (j.get("result") or {}).get("headline") or {}
        rows.append([j.get("num")] + [ov.get(k, "") for k in varied] + [j.get("status")] +
                    [head.get(m) for m in metrics])
    if len(jobs) > 1 and metrics:
        spread = []
        for m in metrics:
            vals = [float(r[columns.index(m)]) for r in rows
                    if isinstance(r[columns.index(m)], (int, float)) and math.isfinite(float(r[columns.index(m)]))]
            if len(vals) >= 2:
                scale = max(abs(v) for v in vals)
                spread.append((max(vals) - min(vals)) / scale if scale > 0 else 0.0)
            else:
                spread.append(None)
        rows.append(["spread"] + [""] * len(varied) + [""] + spread)
    return columns, rows, metrics


def _override_dict(j):
    out = {}
    for o in j.get("overrides") or []:
        k, _, v = o.partition("=")
        out[k.lstrip("+~")] = v
    return out


def _varied_keys(jobs):
    keys = []
    for j in jobs:
        for k in _override_dict(j):
            if k not in keys:
                keys.append(k)
    vals = {k: {_override_dict(j).get(k) for j in jobs} for k in keys}
    varied = [k for k in keys if len(vals[k]) > 1]
    return varied or keys


def gather(sweep_dir: str) -> dict:
    """Write comparison.csv, comparison.md and report.html / report.md / summary.json into
    sweep_dir; return {format: path}."""
    jobs = load_jobs(sweep_dir)
    if not jobs:
        raise FileNotFoundError(f"no {RESULT_FILE} under {sweep_dir}: no job finished")
    columns, rows, metrics = comparison(jobs)
    varied = _varied_keys(jobs)
    with open(os.path.join(sweep_dir, "comparison.csv"), "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for r in rows:
            w.writerow(["" if v is None else v for v in r])
    sections = [rcomp.section(jobs, columns, rows, metrics, sweep_dir)]
    for j in jobs:
        res = j.get("result") or {}
        folder = j["folder"]
        ov = _override_dict(j)
        label = ", ".join(f"{k}={ov[k]}" for k in varied if k in ov) or ", ".join(j.get("overrides") or []) \
            or "(no overrides)"
        all_ov = ", ".join(j.get("overrides") or []) or "none"
        has_report = os.path.isfile(os.path.join(sweep_dir, folder, "report.html"))
        text = f"Overrides: `{all_ov}`. Status: {j.get('status')}."
        if has_report:
            text += f" Full report: [{folder}/report.html]({folder}/report.html)."
        if j.get("error"):
            text += f"\n\nError: `{j['error']}`"
        sections.append(Section(
            key=f"job{j.get('num', folder)}", title=f"Job {j.get('num', folder)}: {label}", text=text,
            verdicts=list(res.get("verdicts") or []),
            data={"overrides": j.get("overrides"), "status": j.get("status"), "headline": res.get("headline"),
                  "folder": folder},
        ))
    sections.append(document.collect_verdicts(sections))
    md_table = document.to_markdown(
        [Section(key="comparison", title="Comparison", tables=sections[0].tables[:1])], "quavjax sweep comparison")
    with open(os.path.join(sweep_dir, "comparison.md"), "w", encoding="utf-8") as fh:
        fh.write(md_table)
    extra = {"sweep_dir": os.path.abspath(sweep_dir), "n_jobs": len(jobs),
             "comparison": {"columns": columns, "rows": rows}}
    return document.write_report(sections, sweep_dir, title="quavjax sweep report",
                                 subtitle=f"{len(jobs)} jobs in {os.path.abspath(sweep_dir)}", extra=extra)


def main(argv=None) -> None:
    """``python -m quavjax.app.gather SWEEP_DIR``: (re)build the combined report of a sweep,
    e.g. after some jobs were rerun or an interrupted sweep finished its jobs."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        raise SystemExit("usage: python -m quavjax.app.gather SWEEP_DIR")
    for fmt, p in gather(args[0]).items():
        print(f"{fmt}: {p}")


if __name__ == "__main__":
    main()
