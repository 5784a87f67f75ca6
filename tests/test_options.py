"""The option objects (quavjax.options, quavjax.runner): the same run by objects or by the flat
keywords of earlier versions, bit for bit; each field checked where the object is made; one
table (options.FLAT) that maps each flat name to its object; the analyses take the same
ClosedLoop / RK4 objects; plants and laws are objects, each name in one registry."""

import dataclasses

import jax
import numpy as np
import pytest

import quavjax as q
from quavjax import mc, options
from quavjax.mc.spec import UncertaintySpec

SPEC = UncertaintySpec.from_dict({"fields": {"K": {"kind": "uniform", "low": 0.0, "high": 0.5},
                                             "m": {"kind": "uniform", "low": 0.4, "high": 0.6}}})


@pytest.fixture(scope="module")
def batch():
    return mc.sample(SPEC, 24, 3)


def _eq(x, y):
    x, y = np.asarray(x), np.asarray(y)
    return np.array_equal(x, y, equal_nan=x.dtype.kind in "fc")


def _same_table(a, b):
    assert sorted(a.table) == sorted(b.table)
    for k in a.table:
        assert _eq(a.table[k], b.table[k]), k


def test_objects_and_flat_keywords_give_the_same_run_bit_for_bit(batch):
    flat = q.simulate_batch(batch, t_final=1.0, dt=2e-3, model="ideal_attitude", compensated=True, block_size=8,
                            chunk_size=16, save_traces=2, worst_traces=1, blowup=1e5)
    obj = q.simulate_batch(batch, q.ClosedLoop(model="ideal_attitude"), q.RK4(dt=2e-3, compensated=True),
                           t_final=1.0, output=q.Output(save_traces=2, worst_traces=1, blowup=1e5),
                           runner=q.Runner(block_size=8, chunk_size=16))
    _same_table(flat, obj)
    for k in flat.traces:
        assert _eq(flat.traces[k], obj.traces[k]), k
    assert flat.metadata["config"] == obj.metadata["config"]


def test_dopri5_object_is_the_flat_integrator(batch):
    flat = q.simulate_batch(batch, t_final=1.0, dt=0.05, integrator="dopri5", rtol=1e-5, max_steps=5000)
    obj = q.simulate_batch(batch, solver=q.Dopri5(dt=0.05, rtol=1e-5, max_steps=5000), t_final=1.0)
    _same_table(flat, obj)
    assert "n_accepted" in obj.table and obj.metadata["config"]["integrator"] == "dopri5"


def test_simulate_takes_the_objects(batch):
    p = q.paper_params()
    a = q.simulate(p, t_final=0.5, dt=1e-3, model="ideal_attitude", save_every=5)
    b = q.simulate(p, q.ClosedLoop(model="ideal_attitude"), q.RK4(dt=1e-3), t_final=0.5, save_every=5)
    for x, y in zip(a, b):
        if x is not None:
            assert _eq(x, y)
    with pytest.raises(ValueError, match="fixed-step RK4"):
        q.simulate(p, solver=q.Dopri5(), t_final=0.5)
    with pytest.raises(TypeError, match="unexpected keyword argument 'chunk_size'"):
        q.simulate(p, t_final=0.5, chunk_size=4)


@pytest.mark.parametrize("make, match", [
    (lambda: q.RK4(dt=0), "dt must be a finite number > 0"),
    (lambda: q.RK4(dt=float("nan")), "dt must be a finite number > 0"),
    (lambda: q.RK4(unroll=0), "unroll must be an int >= 1"),
    (lambda: q.RK4(compensated=1), "compensated must be True or False"),
    (lambda: q.Dopri5(rtol=-1.0), "rtol must be a finite number > 0"),
    (lambda: q.Dopri5(atol=0.0), "atol must be a finite number > 0 or None"),
    (lambda: q.Dopri5(max_steps=2.5), "max_steps must be an int >= 1"),
    (lambda: q.Output(blowup=0), "blowup must be a number > 0"),
    (lambda: q.Output(blowup=float("nan")), "blowup must be a number > 0"),
    (lambda: q.Output(worst_traces=-1), "worst_traces must be an int >= 0"),
    (lambda: q.Output(trace_every=0), "trace_every must be an int >= 1 or None"),
    (lambda: q.Runner(chunk_size=0), "chunk_size must be an int >= 1 or None"),
    (lambda: q.Runner(block_size=1.5), "block_size must be an int >= 1"),
    (lambda: q.Runner(on_chunk=3), "on_chunk must be a callable"),
    (lambda: q.ClosedLoop(model="fulll"), "model must be one of .*did you mean 'full'"),
    (lambda: q.ClosedLoop(law="nn"), "law must be one of"),
])
def test_each_field_is_checked_where_the_object_is_made(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_flat_keywords_are_checked_and_said_once(batch):
    with pytest.raises(TypeError, match="unexpected keyword argument 'chunksize'; did you mean 'chunk_size'"):
        q.simulate_batch(batch, t_final=1.0, chunksize=8)
    with pytest.raises(ValueError, match="dt set both as keyword.* and through the solver object"):
        q.simulate_batch(batch, solver=q.RK4(), dt=1e-3, t_final=1.0)
    with pytest.raises(ValueError, match="model set both"):
        q.simulate_batch(batch, q.ClosedLoop(), model="full", t_final=1.0)
    with pytest.raises(ValueError, match="compensated=True is for integrator='rk4'"):
        q.simulate_batch(batch, t_final=1.0, integrator="dopri5", compensated=True)
    with pytest.raises(ValueError, match="unroll is an option of integrator='rk4', not of 'dopri5'"):
        q.simulate_batch(batch, t_final=1.0, integrator="dopri5", unroll=2)
    q.options.solver_from("dopri5", compensated=False, unroll=1)  # another solver's defaults: accepted
    assert q.Output(blowup=float("inf")).blowup == float("inf")  # no divergence test
    with pytest.raises(ValueError, match="integrator must be one of"):
        q.simulate_batch(batch, t_final=1.0, integrator="euler")
    with pytest.raises(ValueError, match="rtol must be a finite number > 0"):  # checked with rk4 too
        q.simulate_batch(batch, t_final=1.0, rtol=-1.0)
    with pytest.raises(ValueError, match="solver must be one of RK4, Dopri5"):
        q.simulate_batch(batch, solver="rk4", t_final=1.0)
    with pytest.raises(ValueError, match="loop must be a quavjax.ClosedLoop"):
        q.simulate_batch(batch, {"model": "full"}, t_final=1.0)


def test_one_table_maps_every_flat_name_to_a_field_of_its_object():
    from quavjax.runner import Runner

    fields = {"loop": q.ClosedLoop, "solver": (q.RK4, q.Dopri5), "output": q.Output, "runner": Runner}
    for name, part in options.FLAT.items():
        classes = fields[part] if isinstance(fields[part], tuple) else (fields[part],)
        has = [name in {f.name for f in dataclasses.fields(c)} for c in classes]
        assert any(has) or (part, name) == ("solver", "integrator"), (name, part)
    # every field of every object has its flat name
    for part, classes in fields.items():
        for c in (classes if isinstance(classes, tuple) else (classes,)):
            for f in dataclasses.fields(c):
                assert options.FLAT.get(f.name) == part, (c.__name__, f.name)
    names, any_kw = options.keywords(q.simulate_batch)
    assert not any_kw and set(options.FLAT) <= names and {"loop", "solver", "output", "runner"} <= names
    assert options.SOLVERS == {"rk4": q.RK4, "dopri5": q.Dopri5}


def test_the_analyses_take_the_same_loop_and_solver_objects():
    from quavjax.analysis.worstcase import run_worst_case

    kw = dict(n_starts=2, n_iters=1, t_final=0.5, measure_cost=False, mc_chunk=8, progress=False)
    flat = run_worst_case(model="ideal_attitude", dt=0.02, **kw)
    obj = run_worst_case(loop=q.ClosedLoop(model="ideal_attitude"), solver=q.RK4(dt=0.02), **kw)
    assert flat.config == obj.config and flat.config["model"] == "ideal_attitude"
    assert flat.worst_value == obj.worst_value and np.array_equal(flat.worst_x, obj.worst_x)
    with pytest.raises(ValueError, match="run_tuning does not take the loop's psi_star"):
        from quavjax.analysis.tuning import run_tuning

        run_tuning(loop=q.ClosedLoop(psi_star=1.0), n_iters=1)
    with pytest.raises(ValueError, match="run_worst_case runs uncompensated RK4"):
        run_worst_case(solver=q.RK4(compensated=True), **kw)
    with pytest.raises(ValueError, match="fixed-step RK4"):
        run_worst_case(solver=q.Dopri5(), **kw)
    with pytest.raises(TypeError, match="unexpected keyword argument 'compensated'"):
        run_worst_case(compensated=True, **kw)


def test_the_paper_run_keeps_its_compensated_default():
    from quavjax.analysis import paper

    loop, solver = options.loop_and_solver("run_paper", {}, dt=1e-3, compensated=True, takes=paper._FLAT)
    assert solver == q.RK4(dt=1e-3, compensated=True) and loop.model == "intermediary"
    _, solver = options.loop_and_solver("run_paper", {"dt": 2e-3}, dt=1e-3, compensated=True, takes=paper._FLAT)
    assert solver == q.RK4(dt=2e-3, compensated=True)


def test_the_gain_study_sets_each_scenario_model_in_the_given_loop():
    from quavjax.analysis.gains import run_gain_study

    sc = {"a": dict(model="ideal_attitude", K_range=(0.0, 1.0))}
    kw = dict(scenarios=sc, t_final=0.5, progress=False)
    flat = run_gain_study(16, 1, reference={"kind": "hover", "point": [0.0, 0.0, 1.0]}, dt=0.01, **kw)[0]
    obj = run_gain_study(16, 1, loop=q.ClosedLoop(reference={"kind": "hover", "point": [0.0, 0.0, 1.0]}),
                         solver=q.RK4(dt=0.01), **kw)[0]
    assert flat.config == obj.config and obj.config["model"] == "ideal_attitude"
    for k in flat.table:
        assert _eq(flat.table[k], obj.table[k]), k


def test_plants_and_laws_are_objects_named_by_one_registry_each():
    import jax.numpy as jnp

    from quavjax import controller, plant, sim

    assert tuple(sim.PLANTS) == plant.MODELS == ("intermediary", "ideal_attitude", "full")
    assert tuple(controller.LAWS) == ("scalar", "matrix")
    assert [sim.PLANTS[m].attitude_states for m in plant.MODELS] == [False, False, True]
    for name, pl in sim.PLANTS.items():
        assert pl.name == name and sim.plant_of(pl) is pl and sim.plant_of(name) is pl
    for name, lw in controller.LAWS.items():
        assert lw.name == name and controller.law_of(lw) is lw
    with pytest.raises(ValueError, match="law must be one of"):
        controller.law_of("nn")
    # the closed loop's equations give the same numbers for a plant / law object and its name
    p = q.paper_params()
    setup = sim.make_setup()
    for model in plant.MODELS:
        for law in controller.LAWS:
            y = sim.initial_state(p, setup.basis, law, model=model, setup=setup)
            a = sim.signals_and_rate(jnp.float32(0.3), y, p, setup, model=model, law=law)
            b = sim.signals_and_rate(jnp.float32(0.3), y, p, setup, model=sim.PLANTS[model],
                                     law=controller.LAWS[law])
            for x, z in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
                assert _eq(x, z), (model, law)
    # a ClosedLoop takes the objects too, and holds their names (the compiled programs' key)
    for model, pl in sim.PLANTS.items():
        for law, lw in controller.LAWS.items():
            loop = q.ClosedLoop(model=pl, law=lw)
            assert (loop.model, loop.law) == (model, law)

    class MyPlant(plant.IdealAttitude):  # not a registered plant: refused, not taken by its name
        pass

    with pytest.raises(ValueError, match="MyPlant is not one of quavjax's models"):
        q.ClosedLoop(model=MyPlant())
    with pytest.raises(ValueError, match="is not one of quavjax's laws"):
        q.ClosedLoop(law=plant.Intermediary())


def test_the_largest_analyses_group_their_own_options_in_objects():
    from quavjax.analysis.gains import Classify, GainDraws, run_gain_conditions
    from quavjax.analysis.worstcase import Search, run_worst_case

    kw = dict(t_final=0.5, mc_chunk=8, progress=False)
    flat = run_worst_case(n_starts=2, n_iters=1, measure_cost=False, **kw)
    obj = run_worst_case(search=Search(n_starts=2, n_iters=1, measure_cost=False), **kw)
    assert flat.config == obj.config and flat.worst_value == obj.worst_value
    with pytest.raises(ValueError, match="n_iters set both as keyword.* and through the Search object"):
        run_worst_case(search=Search(n_starts=2), n_iters=1, **kw)
    names, any_kw = options.keywords(run_worst_case)
    assert not any_kw and {"n_starts", "cem_pop", "measure_cost", "search", "dt", "model"} <= names
    gk = dict(t_final=0.5, progress=False)
    a = run_gain_conditions(8, 2, K_range=(0.0, 0.5), track_tol=0.5, dt=0.01, **gk)
    b = run_gain_conditions(8, 2, draw=GainDraws(K_range=(0.0, 0.5)), classify=Classify(track_tol=0.5),
                            solver=q.RK4(dt=0.01), **gk)
    assert a.config == b.config
    for k in a.table:
        assert _eq(a.table[k], b.table[k]), k
    assert {"kappa1_range", "draws", "rate_tol", "classify", "draw"} <= options.keywords(run_gain_conditions)[0]


def test_tuning_sensitivity_and_the_bound_check_group_their_options_too():
    from quavjax.analysis.bounds import BoundFit, run_bound_check
    from quavjax.analysis.sensitivity import Sobol, run_sensitivity
    from quavjax.analysis.tuning import Training, run_tuning

    # a group's fields reach the same checks as the flat names, and are refused given both ways
    for flat_call, obj_call, match in (
        (lambda: run_tuning(seed=3, test_seed=3), lambda: run_tuning(seed=3, train=Training(test_seed=3)),
         "test_seed must differ"),
        (lambda: run_sensitivity(interval="normal"), lambda: run_sensitivity(sobol=Sobol(interval="normal")),
         "interval"),
        (lambda: run_bound_check(psi_choices=("best",), t_final=0.1, dt=0.02),
         lambda: run_bound_check(fit=BoundFit(psi_choices=("best",)), t_final=0.1, dt=0.02), "psi_choices"),
    ):
        for call in (flat_call, obj_call):
            with pytest.raises(ValueError, match=match):
                call()
    with pytest.raises(ValueError, match="n_iters set both as keyword.* and through the Training object"):
        run_tuning(train=Training(), n_iters=2)
    with pytest.raises(ValueError, match="expected a Sobol"):
        run_sensitivity(sobol=Training())
    for fn, group, names in ((run_tuning, "train", {"n_train", "test_seed", "lr"}),
                             (run_sensitivity, "sobol", {"n", "replicates", "per_axis"}),
                             (run_bound_check, "fit", {"omega", "min_c_steps", "level"})):
        declared, any_kw = options.keywords(fn)
        assert not any_kw and {group, "dt", "model"} | names <= declared, fn.__name__
    # and the same run either way, bit for bit
    kw = dict(t_final=1.0, dt=0.02, n_traces=1, save_every=5, progress=False)
    a = run_bound_check(q.paper_params(), psi_choices=("zero", "ridge"), tail_frac=0.5, **kw)
    b = run_bound_check(q.paper_params(), fit=BoundFit(psi_choices=("zero", "ridge"), tail_frac=0.5), **kw)
    assert a.config == b.config
    for k in a.table:
        assert _eq(a.table[k], b.table[k]), k
