"""Shared by the side-by-side benchmarks (disturbed_speed.py, metrics_cost.py): cases timed in
interleaved warm rounds in one process, rates and ratios to a reference case, and the result
written as JSON + Markdown under benchmarks/results/."""

from __future__ import annotations

import datetime
import json
import os
import statistics
import subprocess
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def git(*args):
    """git's output in the repository ("" where git is missing or fails)."""
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=30).stdout.strip()
    except Exception:  # noqa: BLE001
        return ""


def interleaved(cases, run, repeats):
    """run(case) -> info dict, once per case to compile (timed apart), then ``repeats`` rounds
    timing every case once each (a noisy machine hits every case alike).
    Returns (first-call walls, per-case lists of warm walls, per-case info)."""
    first, walls, info = {}, {c: [] for c in cases}, {}
    for c in cases:
        t0 = time.perf_counter()
        info[c] = run(c)
        first[c] = time.perf_counter() - t0
        print(f"compile+run {c}: {first[c]:.1f} s  {info[c]}", flush=True)
    for rep in range(repeats):
        for c in cases:
            t0 = time.perf_counter()
            run(c)
            walls[c].append(time.perf_counter() - t0)
        print(f"round {rep + 1}: " + ", ".join(f"{c} {walls[c][-1]:.2f} s" for c in cases), flush=True)
    return first, walls, info


def rate_rows(cases, first, walls, info, work, ref):
    """Per case: walls, rate = work / wall (min and median wall), ratio to the case ``ref``."""
    rows = {c: {"walls_s": walls[c], "first_call_s": first[c], "rate_min_wall": work / min(walls[c]),
                "rate_median_wall": work / statistics.median(walls[c]), **info[c]} for c in cases}
    for c in cases:
        rows[c]["ratio_min"] = rows[c]["rate_min_wall"] / rows[ref]["rate_min_wall"]
        rows[c]["ratio_median"] = rows[c]["rate_median_wall"] / rows[ref]["rate_median_wall"]
    return rows


def table(cases, rows, ref):
    """The Markdown table of rate_rows (M sample-steps/s, x ref; min and median walls)."""
    lines = [f"| case | M sample-steps/s (min wall) | x {ref} (min) | M sample-steps/s (median wall) "
             f"| x {ref} (median) | compile+first call [s] |", "|---|---|---|---|---|---|"]
    for c in cases:
        r = rows[c]
        lines.append(f"| {c} | {r['rate_min_wall'] / 1e6:.2f} | {r['ratio_min']:.2f} | {r['rate_median_wall'] / 1e6:.2f} "
                     f"| {r['ratio_median']:.2f} | {r['first_call_s']:.1f} |")
    return lines


def stamp():
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def write(name, stamp_, text, meta):
    """benchmarks/results/<name>-<stamp>.json (meta) and .md (text)."""
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    path = os.path.join(HERE, "results", f"{name}-{stamp_}")
    with open(path + ".json", "w") as fh:
        json.dump(meta, fh, indent=1, default=str)
    with open(path + ".md", "w") as fh:
        fh.write(text + "\n")
    print("wrote", path + ".json", path + ".md")
