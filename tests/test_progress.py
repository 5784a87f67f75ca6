"""Progress lines (quavjax.mc.progress) and the analyses that report them: one rule (None = auto:
only on a terminal; True forced; False off), a rate and an ETA on every line, and no effect on
any result."""

import io
import re

import jax.numpy as jnp
import numpy as np
import pytest

from quavjax.mc.progress import Progress, chunk_feed, make_progress, part_length, progress_enabled

LINE = re.compile(r"\| [\d,.]+ (samples|iterations)/s .*ETA (\d+:)?\d+:\d\d")


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_the_rule():
    assert progress_enabled(None, io.StringIO()) is False  # auto, not a terminal: off
    assert progress_enabled(None, _Tty()) is True  # auto, a terminal: on
    assert progress_enabled(True, io.StringIO()) is True  # forced
    assert progress_enabled(False, _Tty()) is False
    assert progress_enabled(np.bool_(True)) is True
    for bad in ("yes", 1, 0.5):
        with pytest.raises(ValueError, match="progress must be True"):
            progress_enabled(bad)


def test_forced_into_a_stream_writes_lines_with_rate_and_eta():
    out = io.StringIO()
    bar = Progress(1000, 10, 50, enabled=True, stream=out, label="test")
    for i in range(10):
        (bar.warm if i == 0 else bar.update)(100)
    bar.close()
    lines = out.getvalue().splitlines()
    assert 1 <= len(lines) <= 21 and "\r" not in out.getvalue()
    assert all(line.startswith("[test] chunk ") and LINE.search(line) for line in lines), lines
    assert lines[-1].startswith("[test] chunk 10/10 100.0% 1,000/1,000 samples")
    assert "sample-steps/s" in lines[-1]


def test_auto_writes_nothing_to_a_non_terminal():
    out = io.StringIO()
    bar = Progress(1000, 10, 50, enabled=None, stream=out)
    for _ in range(10):
        bar.update(100)
    bar.close()
    assert out.getvalue() == ""


def test_at_most_twenty_lines_off_a_terminal():
    out = io.StringIO()
    with make_progress(True, 5000, label="it", unit="iterations", stream=out) as bar:
        for _ in range(5000):
            bar.update(1)
    lines = out.getvalue().splitlines()
    assert 15 <= len(lines) <= 21
    assert LINE.search(lines[-1]) and "iterations/s" in lines[-1] and "chunk" not in lines[-1]


def test_a_terminal_gets_one_rewritten_line_and_a_newline():
    out = _Tty()
    bar = Progress(3, None, enabled=None, stream=out, label="t", unit="iterations")
    bar.warm(1)
    bar.update(1)
    bar.update(1)
    bar.close()
    text = out.getvalue()
    assert text.startswith("\r[t]") and text.endswith("\n") and text.count("\n") == 1
    assert LINE.search(text.strip().split("\r")[-1])


def test_a_lent_progress_is_fed_not_closed():
    out = io.StringIO()
    bar = Progress(20, None, enabled=True, stream=out, label="all")
    for _ in range(2):
        with make_progress(bar, 10, label="part") as sub:
            sub.update(10)
    assert bar.done == 20 and bar.enabled  # still open: the owner closes it
    bar.close()
    assert "[part]" not in out.getvalue() and "20/20" in out.getvalue()


def test_chunk_feed_credits_exactly_n():
    out = io.StringIO()
    bar = Progress(1003, None, enabled=False, stream=out)
    feed = chunk_feed(bar, 1003)
    for i in range(7):
        feed(i, 7)
    assert bar.done == 1003 and bar.warm_done == 1003 // 7 and out.getvalue() == ""


def test_part_length():
    assert part_length(30) == 2 and part_length(60) == 3 and part_length(12) == 1
    assert part_length(31) == 1 and part_length(1000) == 50 and part_length(1) == 1
    for n in range(1, 200):
        L = part_length(n)
        assert n % L == 0 and 1 <= L <= -(-n // 20)


# ----------------------------------------------------------------------------- in the analyses

WC = dict(n_starts=3, n_iters=6, t_final=1.0, dt=1e-2, mc_chunk=32, measure_cost=False, box={"K": (0.0, 1.0)})


def _searches(r):
    return {k: (rec.runs, rec.best, rec.worst_value, rec.worst_x, rec.n_diverged) for k, rec in r.searches.items()}


def _same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, tuple):
        for x, y in zip(a, b):
            _same(x, y)
    else:
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


@pytest.fixture(scope="module")
def worst_case_runs():
    from quavjax.analysis.worstcase import run_worst_case

    return run_worst_case, run_worst_case(progress=False, **WC)


def test_worst_case_progress_on_and_off_give_the_same_bits(worst_case_runs, capsys):
    run_worst_case, off = worst_case_runs
    on = run_worst_case(progress=True, **WC)
    err = capsys.readouterr().err
    _same(_searches(on), _searches(off))
    assert on.worst_value == off.worst_value and on.nominal_value == off.nominal_value
    grad = [line for line in err.splitlines() if line.startswith("[worst_case gradient]")]
    mc = [line for line in err.splitlines() if line.startswith("[worst_case mc]")]
    assert grad and mc and all(LINE.search(line) for line in grad + mc), err
    assert "6/6 iterations" in grad[-1] and "iterations/s" in grad[-1]
    auto = run_worst_case(**WC)  # auto: stderr is captured here, not a terminal
    assert capsys.readouterr().err == ""
    _same(_searches(auto), _searches(off))


def test_ascent_in_parts_equals_one_program():
    """The search runs the ascent in parts (progress between them); the parts give the bits of
    the single compiled scan."""
    import jax

    from quavjax.analysis import objective as ob
    from quavjax.analysis import worstcase as wc
    from quavjax.params import paper_params

    bx = ob.make_box(WC["box"])
    cfg = ob.SimConfig(t_final=WC["t_final"], dt=WC["dt"])
    base = paper_params().as_arrays()
    dtype = jnp.result_type(float)
    lo, hi = jnp.asarray(bx.lo, dtype), jnp.asarray(bx.hi, dtype)
    args = (jax.random.uniform(jax.random.PRNGKey(3), (3, bx.dim), dtype), jnp.asarray(0.05, dtype), lo, hi, base,
            ob.make_context(), ob.make_weights(), jnp.asarray(1e-9, dtype), jnp.asarray(1e4, dtype),
            jnp.asarray(ob.metric_index("ultimate_e1"), jnp.int32))
    kw = dict(layout=bx.layout, cfg=cfg, n_iters=4)  # parts of 1 step
    one = wc._ascent(*args, **kw)
    parts = wc._run_ascent(*args, bar=Progress(4, enabled=False), **kw)
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(parts)):
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


def test_tuning_in_parts_equals_one_program():
    import jax

    from quavjax.analysis import objective as ob
    from quavjax.analysis import tuning as tu
    from quavjax.params import paper_params

    base = paper_params().as_arrays()
    bx = ob.make_box({"K": (0.0, 1.0)})
    dtype = jnp.result_type(float)
    z = jax.random.uniform(jax.random.PRNGKey(0), (3, bx.dim), dtype)
    batch = jax.vmap(lambda xi: bx.to_params(base, xi))(bx.from_unit(z))
    gains = ("kappa1", "kappa2")
    theta0 = jnp.log(jnp.stack([jnp.asarray(getattr(base, g), dtype) for g in gains]))
    args = (theta0, theta0 - 2.0, theta0 + 2.0, jnp.asarray(0.05, dtype), batch,
            ob.make_context(thrust_limit=20.0, tilt_limit=1.0), ob.make_weights(), jnp.asarray(0.1, dtype))
    kw = dict(gains=gains, cfg=ob.SimConfig(t_final=0.5, dt=1e-2), objective="mean", n_iters=4)
    one = tu._optimise(*args, **kw)
    parts = tu._run_optimise(*args, bar=Progress(4, enabled=False), **kw)
    for a, b in zip(one, parts):
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


def test_analyses_refuse_a_bad_progress_value():
    from quavjax.analysis.bounds import run_bound_check
    from quavjax.analysis.gains import run_gain_conditions
    from quavjax.analysis.sensitivity import run_sensitivity
    from quavjax.analysis.tuning import run_tuning
    from quavjax.analysis.worstcase import run_worst_case

    for fn in (run_bound_check, run_sensitivity, run_tuning, run_worst_case):
        with pytest.raises(ValueError, match="progress must be"):
            fn(progress="on")
    with pytest.raises(ValueError, match="progress must be"):
        run_gain_conditions(8, progress="on")
