"""benchmarks/block_size.py on a tiny batch: one row per (case, block size), every rate positive,
and the RK4 table bitwise the same at each block size (the property the script reports)."""

import pathlib
import sys

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import block_size  # noqa: E402


def test_block_size_prints_a_row_per_size_and_equal_tables(capsys):
    argv = ["--n", "24", "--steps", "20", "--sizes", "8,24", "--cases", "gusts", "--repeats", "1",
            "--no-write"]
    assert block_size.main(argv) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| ") and not ln.startswith("| case")]
    cells = [[c.strip() for c in r.strip(" |").split("|")] for r in rows]
    assert [(c[0], c[1]) for c in cells] == [("gusts", "8"), ("gusts", "24")]
    assert all(float(c[2]) > 0 for c in cells)
    assert [c[5] for c in cells] == ["yes"] * 2  # RK4: another block size, the same bits


def test_block_size_refuses_unknown_cases():
    import pytest

    with pytest.raises(SystemExit):
        block_size.main(["--cases", "nominal,wind", "--no-write"])
