"""benchmarks/layout_cost.py on a tiny block: the script runs its workers (one per flag set) and
prints a row per setting with every shape's time."""

import pathlib
import sys

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import layout_cost  # noqa: E402


def test_layout_cost_prints_one_row_per_flag_set(capsys):
    flags = "--xla_cpu_experimental_enable_tiling_propagation=true"
    assert layout_cost.main(["--b", "16", "--iters", "50", "--flags=" + flags, "--no-write"]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| ") and "us]" not in ln]
    assert [r.split(" | ")[0] for r in rows] == ["| (the API's settings)", "| " + flags]
    for r in rows:
        cells = [c.strip() for c in r.strip(" |").split("|")][1:]
        assert len(cells) == len(layout_cost.SHAPES) + 1 and all(float(c) > 0 for c in cells)


def test_shapes_hold_the_same_numbers():
    assert {layout_cost.shape_of(s, 4) for s in ("B,3", "3,B", "3B")} == {(4, 3), (3, 4), (12,)}
