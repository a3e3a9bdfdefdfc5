"""Stored episode graphs: the same numbers as tracing, keys that see every setting, and a
bad file never costs more than a fresh export."""

import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax.base import graphs
from piwan_jax.control import controllers, types
from piwan_jax.loop import closed_loop as cl
from piwan_jax.loop import scenarios

_OFFSET = 1.0  # read by a closure in test_a_tests_own_graph_is_keyed_by_what_its_closure_holds


@pytest.fixture
def graph_dir(tmp_path):
    previous = graphs.directory()  # the suite's own (tests/conftest.py)
    graphs._CALLABLES.clear()
    graphs.enable(tmp_path / "exported")
    yield tmp_path / "exported"
    graphs.enable(previous)
    graphs._CALLABLES.clear()


@pytest.mark.slow  # a flight traced, stored and read back (21 s cold); slow tier: the 6 minutes
def test_a_stored_graph_flies_the_traced_numbers(graph_dir, twin_plant):
    ctrl = controllers.mpc_controller("dob", twin_plant)
    sc = [scenarios.scenario("circle", (3.0, 1.0))]
    graphs.enable(None)
    plain = cl.run(twin_plant, ctrl, sc, seconds=0.3)
    graphs.enable(graph_dir)
    first = cl.run(twin_plant, ctrl, sc, seconds=0.3)  # exports and stores
    files = list(graph_dir.iterdir())
    assert len(files) == 1 and files[0].stat().st_size > 1000
    graphs._CALLABLES.clear()  # as a new process would: read the file back
    again = cl.run(twin_plant, ctrl, sc, seconds=0.3)
    for result in (first, again):
        np.testing.assert_array_equal(np.asarray(result.states), np.asarray(plain.states))
        np.testing.assert_array_equal(np.asarray(result.rmse), np.asarray(plain.rmse))
    assert len(list(graph_dir.iterdir())) == 1  # nothing new was exported

    # A torn file is exported again, with the same numbers.
    files[0].write_bytes(b"torn")
    graphs._CALLABLES.clear()
    torn = cl.run(twin_plant, ctrl, sc, seconds=0.3)
    np.testing.assert_array_equal(np.asarray(torn.states), np.asarray(plain.states))
    assert files[0].stat().st_size > 1000


def test_a_graph_fed_its_own_outputs_compiles_once(graph_dir):
    """A loop that hands a stored graph its outputs (committed arrays, where the first call
    had uncommitted ones, as ``tuning.tune``'s optimiser steps do) reuses the one compile."""
    import jax
    import jax.numpy as jnp

    step = jax.jit(lambda a, n: (a * 0.5 + 1.0, n + 1))
    state = (jnp.ones(3), jnp.zeros((), jnp.int32))
    for _ in range(3):
        state = graphs.call("halve", step, state)
    np.testing.assert_allclose(np.asarray(state[0]), 1.875)
    assert int(state[1]) == 3
    ((runner, _),) = graphs._CALLABLES.values()
    assert runner._cache_size() == 1
    assert len(list(graph_dir.iterdir())) == 1


def test_the_key_sees_static_fields_steps_and_hooks(twin_plant):
    ctrl = controllers.mpc_controller("nom", twin_plant)
    batch = scenarios.stack_scenarios([scenarios.scenario("circle")])
    args = (twin_plant, ctrl, batch)
    base = graphs.key("episode", args, (10, types.Hooks()))
    assert base == graphs.key("episode", args, (10, types.Hooks()))
    shorter = ctrl.replace(mpc=ctrl.mpc.replace(horizon=19))
    assert graphs.key("episode", (twin_plant, shorter, batch), (10, types.Hooks())) != base
    assert graphs.key("episode", args, (11, types.Hooks())) != base
    sensed = pw.sim.sensing.hooks(pw.sim.sensing.resolve("mocap"), twin_plant.params)
    assert graphs.key("episode", args, (10, sensed)) != base
    two = scenarios.stack_scenarios([scenarios.scenario("circle")] * 2)
    assert graphs.key("episode", (twin_plant, ctrl, two), (10, types.Hooks())) != base
    # a setting whose code its repr does not show (a local class, a lambda): no key
    local = type("Local", (), {"__repr__": lambda self: "Local()"})()
    assert graphs.key("episode", args, (10, types.Hooks(sample=lambda sub: sub.accel))) is None
    assert graphs.key("episode", args, (10, local)) is None


def test_a_tests_own_graph_is_keyed_by_what_its_closure_holds(graph_dir, monkeypatch):
    """``conftest.stored_jit`` (the gradient tests' graphs): a closure over other values,
    or other code, is another graph; the same closure is read back; a closure it cannot key
    by value is jitted as usual and stores nothing."""
    import hashlib
    import sys
    import threading

    import jax
    import jax.numpy as jnp
    from conftest import _digest, _Unkeyable, stored_jit

    def scaled_by(scale, power=2):
        return lambda v: jnp.sum(scale * v**power)

    def digest(fn):
        h = hashlib.sha256()
        _digest(fn, h, set())
        return h.hexdigest()

    one, two = jnp.ones(3), 2.0 * jnp.ones(3)
    base = digest(jax.grad(scaled_by(one)))
    assert base == digest(jax.grad(scaled_by(jnp.ones(3))))
    assert base != digest(jax.grad(scaled_by(two)))
    assert base != digest(jax.grad(scaled_by(one, power=3)))
    assert base != digest(jax.grad(lambda v: jnp.sum(one * v**2)))  # other code

    # a module-level value it reads (here this file's _OFFSET) is keyed by value too
    shifted = digest(jax.grad(lambda v: jnp.sum((v - _OFFSET) ** 2)))
    monkeypatch.setattr(sys.modules[__name__], "_OFFSET", 2.0)
    assert shifted != digest(jax.grad(lambda v: jnp.sum((v - _OFFSET) ** 2)))

    x = jnp.arange(3.0)
    for _ in range(2):  # exported, then read back as a new process would
        graphs._CALLABLES.clear()
        np.testing.assert_allclose(stored_jit(jax.grad(scaled_by(two)), "g")(x), 4.0 * x)
    assert len(list(graph_dir.iterdir())) == 1
    np.testing.assert_allclose(stored_jit(jax.grad(scaled_by(one)), "g")(x), 2.0 * x)
    assert len(list(graph_dir.iterdir())) == 2

    lock = threading.Lock()  # pickles to nothing: no key

    def locked(v):
        with lock:
            return jnp.sum(v)

    with pytest.raises(_Unkeyable):
        digest(locked)
    np.testing.assert_allclose(stored_jit(locked, "g")(x), 3.0)
    assert len(list(graph_dir.iterdir())) == 2


def test_host_built_arrays_equal_jax_ones_and_compile_nothing():
    """``pytrees.array`` / ``prng_key`` (what the constructors of trajectories, winds,
    scenarios and the MPC use) give what ``jnp.asarray`` / ``jax.random.PRNGKey`` give, and
    building a scenario, the MPC and a model-free estimator compiles no XLA program."""
    import jax
    import jax.numpy as jnp

    from piwan_jax.base import pytrees
    from piwan_jax.control import mpc as mpc_lib

    for value, dtype in [((1.0, 2.0), None), (3, None), (0.5, float), (np.zeros((2, 3)), None)]:
        mine, theirs = pytrees.array(value, dtype), jnp.asarray(value, dtype)
        assert mine.dtype == theirs.dtype and mine.shape == theirs.shape
        np.testing.assert_array_equal(mine, theirs)
    for seed in (0, 7, 2**31 + 5, 2**40 + 3):
        np.testing.assert_array_equal(pytrees.prng_key(seed), jax.random.PRNGKey(seed))
    traced = jax.jit(lambda v: pytrees.array(v, float) * 2.0)(jnp.ones(3))
    np.testing.assert_array_equal(traced, 2.0 * np.ones(3))

    jax.clear_caches()
    compiled = []
    real = jax._src.interpreters.pxla._cached_compilation

    def counting(*args, **kwargs):
        compiled.append(1)
        return real(*args, **kwargs)

    jax._src.interpreters.pxla._cached_compilation = counting
    try:
        scenarios.scenario("circle", (3.0, 1.0), seed=4)
        mpc_lib.make()
        pw.estimators.disturbance.make("dob", gain=(1.0, 1.0, 1.0))
    finally:
        jax._src.interpreters.pxla._cached_compilation = real
    assert not compiled


def test_map_batch_is_vmap_and_a_batch_of_one_skips_the_batching_trace():
    """``pytrees.map_batch`` gives ``jax.vmap``'s values (unmapped arguments too) at every
    batch size; a batch of one traces ``f``'s scan once, unbatched."""
    import jax
    import jax.numpy as jnp

    from piwan_jax.base import pytrees

    def f(x, c):  # a scan inside, as in a closed-loop step
        y, ys = jax.lax.scan(lambda s, a: (s * c + a, s), x["a"], x["b"])
        return {"y": y, "ys": ys}, jnp.sum(ys)

    for batch in (1, 3):
        x = {"a": jnp.arange(batch, dtype=float), "b": jnp.ones((batch, 4))}
        ours = pytrees.map_batch(f, in_axes=(0, None))(x, 0.5)
        theirs = jax.vmap(f, in_axes=(0, None))(x, 0.5)
        for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs), strict=True):
            assert a.shape == b.shape
            np.testing.assert_array_equal(a, b)
    one = {"a": jnp.zeros(1), "b": jnp.ones((1, 4))}
    jaxpr = jax.make_jaxpr(lambda x: pytrees.map_batch(f, in_axes=(0, None))(x, 0.5))(one)
    (scan,) = [e for e in jaxpr.eqns if e.primitive.name == "scan"]
    assert scan.params["jaxpr"].in_avals[0].shape == ()  # the carry of one episode, unbatched
