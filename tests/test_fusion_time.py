"""benchmarks/fusion_time.py: self times from a trace's nested events (each op's time counted
once), and the script on a tiny batch."""

import pathlib
import sys

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import fusion_time  # noqa: E402


def _ev(name, ts, dur, tid=1):
    return {"ph": "X", "name": name, "ts": ts, "dur": dur, "pid": 1, "tid": tid}


def test_self_times_subtract_nested_events_per_thread():
    events = [_ev("outer", 0, 10), _ev("a", 1, 3), _ev("cond", 5, 4), _ev("inner", 6, 1), _ev("a", 11, 2),
              _ev("outer", 0, 5, tid=2), _ev("b", 0, 5, tid=2)]  # another thread: nested there only
    t = fusion_time.self_times(events)
    assert t["outer"] == (3 + 0, 2)  # 10 - 3 - 4 on thread 1, 5 - 5 on thread 2
    assert t["cond"] == (3, 1) and t["inner"] == (1, 1) and t["a"] == (5, 2) and t["b"] == (5, 1)
    assert sum(v[0] for v in t.values()) == 10 + 2 + 5  # the wall covered, each microsecond once


def test_the_script_profiles_a_tiny_batch(capsys):
    assert fusion_time.main(["--n", "256", "--steps", "20", "--block-size", "128", "--repeats", "1", "--cases",
                             "nominal,delay", "--no-write"]) == 0
    out = capsys.readouterr().out
    rows = [ln for ln in out.splitlines() if ln.startswith(("| nominal", "| delay"))]
    assert len(rows) == 2
    ops = [float(r.split("|")[2]) for r in rows]
    assert all(x > 0 for x in ops)  # the trace held the loop's ops
    assert "1.00" in rows[0].split("|")[4]
