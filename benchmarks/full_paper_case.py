"""The paper's own case on the `full` model (quaternion attitude), float32 and float64.

    python benchmarks/full_paper_case.py [--out benchmarks/results/full-paper-case.json] [--report DIR]

Runs ``quavjax.report.full_case.measure()``: quavjax.simulate(paper_params(), model="full",
t_final=20, dt=1e-3) (the paper's helix, (4.1) as printed) and the same with U_z floored at 0,
each beside the ideal_attitude model, a gentler-gain case where the rotors can follow, and what
the floored ideal-attitude trajectory asks of the rotors. Prints the facts (finite, max ||e1||
over t >= 15 s, max tilt, max rotor speed against omega_max, quaternion norm, in float32 and
float64), writes them as JSON and the report section (quavjax.report.full_case) as Markdown
beside it (and with --report into that folder). About 30 s on one core.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "results", "full-paper-case.json"))
    ap.add_argument("--report", default=None, help="folder for the rendered section (report.md)")
    args = ap.parse_args(argv)

    from quavjax.report import document, full_case

    t0 = time.time()
    facts = full_case.measure()
    facts["wall_s"] = round(time.time() - t0, 1)
    st = facts["settings"]
    print(f"paper's case on the full model: t_final = {st['t_final']} s, dt = {st['dt']} s "
          f"(criterion: max ||e1|| over t >= {st['tail_from']} s below {st['tail_limit']} m)")
    print("| case | model | dtype | finite | max ||e1||, t >= 15 s [m] | ||e1|| > 1e3 m at [s] | growth of ||e1|| [1/s] "
          "| max tilt [deg] | max rotor speed [rad/s] (omega_max) | max | |q| - 1 | | max |pitch| [deg] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for d in st["dtypes"]:
        for case, runs in (("printed (4.1)", facts[d]["paper"]["printed"]), ("Uz floored at 0", facts[d]["paper"]["floored"]),
                           ("start 10 cm below", facts[d]["demo"])):
            for model in ("full", "ideal_attitude"):
                r = runs[model]
                extra = (f"{r['max_rotor_speed']:.4g} ({r['omega_max']}) | {r['max_quat_norm_dev']:.2g} | "
                         f"{r['max_abs_pitch_deg']:.4g}" if model == "full" and r.get("max_rotor_speed") is not None
                         else " | | ")
                print(f"| {case} | {model} | {d} | {r['finite']} | {r['max_e1_tail']:.4g} | {r['blowup_t']} | "
                      f"{r['e1_growth_rate']} | {r['max_tilt_deg']} | {extra} |")
    req = facts["requirement"]
    print(f"floored ideal-attitude trajectory (float64, dt = {req['dt']} s): Uz(0) = {req['Uz0']:.4g} m/s^2, "
          f"thrust(0) = {req['u_p0']:.4g} N = {req['thrust_to_weight0']:.4g} x weight (rotor speed "
          f"{req['rotor_speed_for_u_p0']:.4g} rad/s, hover {req['hover_rotor_speed']:.4g}); thrust direction up to "
          f"{req['max_dir_rate']:.4g} rad/s at t = {req['max_dir_rate_t']:.4g} s; required / available angular acceleration "
          f"up to {req['max_ratio']:.3g} ({req['acc_at_max_ratio']:.4g} / {req['bound_at_max_ratio']:.4g} rad/s^2 at "
          f"t = {req['max_ratio_t']:.4g} s, thrust {req['u_p_at_max_ratio']:.4g} N), above the bound for "
          f"{req['time_over_bound']:.4g} s (t = {req['over_from']:.4g}..{req['over_to']:.4g} s, the thrust direction turning "
          f"{req['turn_deg_while_over']:.4g} deg)")
    print(f"start 10 cm below: float32 vs float64 max position difference "
          f"{facts.get('demo_float32_vs_float64_max_position_diff')} m; wall {facts['wall_s']} s")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        obj, non_finite = document.strict_json(facts)  # inf / nan as null, listed by JSON Pointer
        json.dump({**obj, "non_finite": non_finite}, fh, indent=1, sort_keys=True)
    print(f"wrote {args.out}")
    # the report section (Markdown) beside the JSON, and with --report in that folder too
    sec = full_case.section(facts, os.path.dirname(os.path.abspath(args.out)))
    md = document.to_markdown([sec], "The full model on the paper's case")
    for path in [os.path.splitext(args.out)[0] + ".md"] + ([os.path.join(args.report, "report.md")] if args.report else []):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as fh:
            fh.write(md)
        print(f"wrote {path}")
    return facts


if __name__ == "__main__":
    main()
