"""Test configuration: strict JAX, a persistent compilation cache, the suite's shape
vocabulary and the graph count.

MJX graphs take seconds to compile on a 2-core CPU; the cache (outside the repository, so a
fresh clone on the same machine reuses it) keeps reruns of the suite fast. Most of a cold
run is XLA compiling, so tests share graphs: the episode lengths, batch sizes and observer
setting below are the suite's vocabulary, and a test flies something else only where that
is its subject. The count of XLA compiles (summed over the xdist workers) is printed at the
end of every run: the graphs that took 0.5 s or more to compile (what the persistent cache
keeps), every compile (each eager operation is one) and the graphs read from the cache.
"""

import functools
import hashlib
import json
import os
import pickle
import types
from pathlib import Path

# Most of the suite's time is XLA compiling short closed loops. XLA's older (non-MLIR) CPU
# fusion emitters (io.fast_compile_cpu, what the piwan command sets too) and, in the tests
# only, LLVM's optimisation level 0 compile a closed loop in about 0.4x the time (5.9 -> 2.1 s
# for a 0.5 s twin episode, 8.6 -> 3.4 s for a 10 s MJX one, 2-core CPU). The command keeps
# LLVM's default: at -O0 the batched loop at 1024 runs 13x slower (docs/benchmarks.md), which
# the suite's short episodes do not feel. Set before JAX creates its CPU backend (it reads
# XLA_FLAGS then).
_TESTS_ONLY_XLA_FLAG = "--xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _TESTS_ONLY_XLA_FLAG).strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from piwan_jax.base import graphs, io  # noqa: E402

io.fast_compile_cpu()  # before the first array: the backend reads XLA_FLAGS when it starts

_CACHE = io.enable_compilation_cache()
# Stored episode graphs beside the cache, as the piwan command keeps them: a rerun of the
# suite reads each closed loop's traced and lowered graph back instead of tracing it again
# (seconds of Python per episode; the persistent cache skips only XLA's compile).
# ``PIWAN_EXPORTED=0`` turns them off, as it does for the command: a graph read back is not
# traced, so a coverage run on a warm store (.ci/run) would miss the lines only tracing runs.
if _CACHE is not None and os.environ.get("PIWAN_EXPORTED", "1") != "0":
    graphs.enable(_CACHE.parent / "exported")
# The library caches graphs that took 0.5 s or more to compile; the suite keeps every one, so
# that the two workers and the slow tier after the default one share them, eager operations
# too: a suite compiles about 5000 of them (each ~20-40 ms here), and one read from the cache
# costs about half of one compiled.
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

# --- the shape vocabulary -----------------------------------------------------------------
SHORT_S = 0.5  # s, the short episode (25 control steps)
LONG_S = 1.0  # s, the long one (50 control steps)
BATCHES = (1, 2)  # episodes per batch

# --- the graph count ----------------------------------------------------------------------
_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"  # jax's dispatch event
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_LARGE_S = 0.5  # s: a graph the library's persistent cache keeps (io.enable_compilation_cache)
# this process's counts: every backend compile (eager primitives too), the graphs that took
# at least _LARGE_S to compile, and the graphs loaded from the persistent cache instead
_COUNTS = {"compiles": 0, "large": 0, "cache_hits": 0}
_TOTALS = dict.fromkeys(_COUNTS, 0)  # the workers', on the xdist controller
_HIT = {"pending": False}  # a cache hit is reported inside the compile it replaces
_PER_TEST: dict = {}  # test id -> [compiles, seconds], with PIWAN_GRAPH_REPORT set
_CURRENT = {"test": "(collection)"}


def _on_duration(event: str, duration: float, **_) -> None:
    if event != _BACKEND_COMPILE:
        return
    hit, _HIT["pending"] = _HIT["pending"], False
    if hit:
        return
    _COUNTS["compiles"] += 1
    _COUNTS["large"] += duration >= _LARGE_S
    entry = _PER_TEST.setdefault(_CURRENT["test"], [0, 0.0])
    entry[0] += 1
    entry[1] += duration


def _on_event(event: str, **_) -> None:
    if event == _CACHE_HIT:
        _COUNTS["cache_hits"] += 1
        _HIT["pending"] = True


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _CURRENT["test"] = item.nodeid
    try:
        return (yield)
    finally:
        _CURRENT["test"] = "(between tests)"


jax.monitoring.register_event_duration_secs_listener(_on_duration)
jax.monitoring.register_event_listener(_on_event)


def pytest_sessionfinish(session):
    out = getattr(session.config, "workeroutput", None)
    if out is not None:  # an xdist worker: its counts travel to the controller
        out["xla_graphs"] = dict(_COUNTS)
    report = os.environ.get("PIWAN_GRAPH_REPORT")
    if report:  # per test: XLA compiles and their seconds, one JSON file per process
        import json

        name = f"{report}.{os.getpid()}.json"
        with open(name, "w") as f:
            json.dump(_PER_TEST, f)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    for key, value in getattr(node, "workeroutput", {}).get("xla_graphs", {}).items():
        _TOTALS[key] += value


def pytest_terminal_summary(terminalreporter):
    controller = not hasattr(terminalreporter.config, "workerinput")
    counts = _TOTALS if controller and any(_TOTALS.values()) else _COUNTS
    terminalreporter.write_line(
        f"XLA graphs: {counts['large']} compiled in {_LARGE_S} s or more, "
        f"{counts['compiles']} compiles in all (eager operations included), "
        f"{counts['cache_hits']} loaded from the persistent cache"
    )


# --- the order the files run in ---------------------------------------------------------
# In the default tier xdist hands a worker a whole file at a time (``--dist loadfile``: the
# tests of a file share their traced graphs in one process), in collection order
# (``--no-loadscope-reorder``). The longest files go first (in the slow tier, the longest
# tests), so that the two workers finish together instead of one running a long file alone
# at the end (longest processing time first). Seconds per test from one cold run of each
# tier (``tests/durations.json``, refreshed by ``tests/_durations.py``); a test it does not
# know weighs one second.
_DURATIONS = json.loads((Path(__file__).parent / "durations.json").read_text())


def _by_test(config) -> bool:
    """The slow tier shares few graphs between its tests (most run subprocesses): its tests,
    not its files, are spread over the workers (its longest file, the experiment smokes,
    would otherwise be most of the tier on one worker)."""
    return config.getoption("markexpr") == "slow"


@pytest.hookimpl(trylast=True)  # after ``-m`` deselected: weigh only the tests that run
def pytest_collection_modifyitems(config, items):
    if _by_test(config):
        # work stealing gives each worker a contiguous half to start with: deal the tests
        # out longest first, alternately, so that both halves start with their longest
        ranked = sorted(items, key=lambda item: -_DURATIONS.get(item.nodeid, 1.0))
        items[:] = ranked[0::2] + ranked[1::2]
        return
    weight: dict = {}
    for item in items:
        weight[item.path] = weight.get(item.path, 0.0) + _DURATIONS.get(item.nodeid, 1.0)
    items.sort(key=lambda item: -weight[item.path])  # stable: a file keeps its own order


@pytest.hookimpl(optionalhook=True)  # the CLI tests also run with ``-p no:xdist``
def pytest_xdist_make_scheduler(config, log):
    """Work stealing, test by test, in the slow tier (``_by_test``); xdist's own otherwise."""
    if _by_test(config):
        from xdist.scheduler import WorkStealingScheduling

        return WorkStealingScheduling(config, log)
    return None


@pytest.fixture(autouse=True)
def strict_rank_promotion(request):
    """Our code never relies on implicit rank promotion; MJX's internals do, so tests that
    run MJX (through the ``mjx_plant`` fixture) keep JAX's default."""
    if "mjx_plant" in request.fixturenames:
        yield
        return
    with jax.numpy_rank_promotion("raise"):
        yield


@pytest.fixture(scope="session")
def mjx_plant():
    import piwan_jax as pw

    return pw.plant.make("mjx")


@pytest.fixture(scope="session")
def twin_plant():
    import piwan_jax as pw

    return pw.plant.make("jax")


def fresh_model(cfg, seeds: int = 1, windows=None, labels=None):
    """Freshly initialised parameters of ``cfg.spec`` for ``seeds`` seeds (leading axis) and
    a normaliser (fitted on ``windows``/``labels`` when given): what layout and file-handling
    tests need of a model, without training one."""
    from piwan_jax.model import networks as models

    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    params = jax.vmap(lambda k: models.init(cfg.spec, k))(keys)
    norm = (
        models.Normalizer.identity() if windows is None else models.Normalizer.fit(windows, labels)
    )
    return params, norm


# --- a test's own graphs, stored --------------------------------------------------------
# The float64 gradient tests differentiate a closed loop through closures of their own, so the
# library's stored episodes do not cover them, and their tracing (linearising nested scans,
# 15-25 s each here) is most of what they cost on a rerun. ``stored_jit`` stores them beside
# the library's graphs, keyed by what the closure holds.


class _Unkeyable(Exception):
    """A closure holds something ``_digest`` cannot key by value: no stored graph."""


def _digest(obj, h, seen: set) -> None:
    """Feed ``h`` everything ``obj`` computes with: for a function its code, the bytes of
    the file it is written in (the helpers it calls), its defaults and its closure's values,
    recursively; arrays by value; pytrees by structure and leaves."""
    if id(obj) in seen:
        h.update(b"<seen>")
        return
    if isinstance(obj, (types.FunctionType, functools.partial)):
        seen.add(id(obj))
    if isinstance(obj, functools.partial):
        for part in (obj.func, obj.args, obj.keywords):
            _digest(part, h, seen)
    elif isinstance(obj, types.FunctionType):
        # the code of the library's functions is in graphs.key's source digest, an installed
        # package's in its version: their names; a test's code and the file it is in
        versioned = _versioned(obj.__code__.co_filename)
        if versioned:
            h.update(f"{obj.__module__}.{obj.__qualname__}".encode())
        else:
            _code(obj.__code__, h)
            h.update(_file_digest(obj.__code__.co_filename).encode())
        for part in (obj.__defaults__, obj.__kwdefaults__, getattr(obj, "__wrapped__", None)):
            _digest(part, h, seen)
        for cell in obj.__closure__ or ():  # jax.grad's closure holds the test's function
            _digest(cell.cell_contents, h, seen)
        # the module-level values a test's function reads (a constant of conftest's)
        read = set() if versioned else _names(obj.__code__) & obj.__globals__.keys()
        for name in sorted(read):
            h.update(name.encode())
            value = obj.__globals__[name]
            if isinstance(value, type):
                h.update(f"{value.__module__}.{value.__qualname__}".encode())
            else:
                _digest(value, h, seen)
    elif isinstance(obj, types.ModuleType):
        h.update(obj.__name__.encode())  # the library's sources are in graphs.key already
    elif obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        h.update(repr(obj).encode())
    elif isinstance(obj, (tuple, list)) and not hasattr(obj, "_fields"):
        h.update(f"{type(obj).__name__}{len(obj)}(".encode())
        for part in obj:
            _digest(part, h, seen)
    elif isinstance(obj, dict):
        for k in sorted(obj, key=repr):
            h.update(repr(k).encode())
            _digest(obj[k], h, seen)
    else:
        leaves, tree = jax.tree.flatten(obj)
        if len(leaves) == 1 and leaves[0] is obj:  # not a pytree node: an array or a value
            if hasattr(obj, "shape") and hasattr(obj, "dtype"):
                value = np.asarray(obj)
                h.update(f"{value.dtype}{value.shape}".encode() + value.tobytes())
                return
            try:
                h.update(pickle.dumps(obj))
            except Exception as err:  # noqa: BLE001 - anything else: no stored graph
                raise _Unkeyable(repr(obj)) from err
            return
        try:
            h.update(pickle.dumps(tree))
        except Exception as err:  # noqa: BLE001
            raise _Unkeyable(repr(tree)) from err
        for leaf in leaves:
            _digest(leaf, h, seen)


def _code(code: types.CodeType, h) -> None:
    h.update(code.co_filename.encode() + code.co_code + repr(code.co_names).encode())
    for const in code.co_consts:  # literals, and the code of the functions written inside
        if isinstance(const, types.CodeType):
            _code(const, h)
        else:
            h.update(repr(const).encode())


def _names(code: types.CodeType) -> set:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _names(const)
    return names


_LIBRARY = Path(graphs.__file__).resolve().parent


def _versioned(filename: str) -> bool:
    path = Path(filename).resolve()
    return path.is_relative_to(_LIBRARY) or "site-packages" in path.parts


@functools.cache
def _file_digest(path: str) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return path


def stored_jit(fn, name: str):
    """``jax.jit(fn)``, called through ``graphs.call`` (stored and read back on a rerun, where
    a graph directory is enabled) when ``fn``'s closure can be keyed by value: the key is
    ``graphs.key``'s (the library's sources, the arguments' structure and shapes) plus a
    digest of ``fn`` (``_digest``), computed on the first call."""
    jitted = jax.jit(fn)
    box: dict = {}

    def call(*args):
        if "static" not in box:
            h = hashlib.sha256(np.__version__.encode())
            try:
                _digest(fn, h, set())
                box["static"] = (h.hexdigest(),)
            except (_Unkeyable, RecursionError):  # what it cannot key: jitted as usual
                box["static"] = None
        if box["static"] is None:
            return jitted(*args)
        return graphs.call(name, jitted, args, static=box["static"])

    return call


@pytest.fixture
def traced_episodes():
    """The closed loop through ``episode_jit`` (no stored graph), for a test of its cache."""
    previous = graphs.directory()
    graphs.enable(None)
    yield
    graphs.enable(previous)
