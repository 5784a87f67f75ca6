"""benchmarks/unroll_speed.py and benchmarks/unroll_differential.py on tiny batches: the scripts
run, and on the paper's loop the unrolled scan gives the same table, bit for bit."""

import pathlib
import sys

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import unroll_differential  # noqa: E402
import unroll_speed  # noqa: E402


def test_unroll_speed_prints_a_bitwise_equal_nominal_row(capsys):
    assert unroll_speed.main(["--n", "64", "--steps", "20", "--repeats", "1", "--cases", "nominal", "--no-write"]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| nominal")]
    assert len(rows) == 1 and rows[0].rstrip(" |").endswith("True")


def test_unroll_differential_one_row_within_rounding(capsys):
    assert unroll_differential.main(["--only", "intermediary-scalar-rk4-none-float32", "--n", "8", "--t-final", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "1 fixed-step RK4 configurations (unroll 2 against 1)" in out and "bitwise True" in out


def test_default_unroll_restores_the_solver_default():
    import quavjax as q

    with unroll_differential.default_unroll(3):
        assert q.RK4().unroll == 3 and q.RK4(dt=0.01).unroll == 3
    assert q.RK4().unroll == 1
