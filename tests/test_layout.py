"""The package's layout rules and the file-handling contracts: one default per constant,
imports running one way, permissions, atomic file pairs, model swaps, the cache filter."""

import ast
import json
import os
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from piwan_jax import cli
from piwan_jax.base import defaults, io
from piwan_jax.base.notices import Notice
from piwan_jax.control import controllers, layout, registry, settings_files
from piwan_jax.learn import dataset as data_lib
from piwan_jax.model import checkpoint
from piwan_jax.model import networks as models

PACKAGE = Path(__file__).resolve().parents[1] / "piwan_jax"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("piwan_jax"):
            found |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("piwan_jax")}
    return found


# The package's layers, lowest first: its subpackages by concept. A module imports only
# modules of its own subpackage (the graph among them acyclic) or of a subpackage below; the
# package root sits above the library and only the command above the root.
LAYERS = (
    ("base",),  # constants, pytrees, algebra, atomic files, hosts, devices, stored graphs
    ("model",),  # nominal model, vehicle, aerodynamic laws, prediction models, nets, world
    ("estimators",),  # the observer, PI-WAN's f_w, physics-dob's filter, the remainder
    ("control",),  # the loop's interface types, the MPC, the controllers, the registry
    ("sim",),  # the truth: the plant, sensing, the state estimator
    ("loop",),  # scenarios, one batched episode scan, run / fly / track
    ("learn",),  # datasets, collection, training, tuning through the loop
    ("logs",),  # CSV, ULog, ROS bags, frames, the rows-to-dataset step
    ("evaluation",),  # Tables I and II, sweeps, the matrix, figures, the report
    ("__init__",),  # the package root
    ("cli",),  # the piwan command reads everything; nothing imports it
)
SUBPACKAGES = tuple(names[0] for names in LAYERS if names[0] != "__init__")
# What may not see the simulator: the MPC and the estimators run on the vehicle.
SIMULATOR_FREE = ("base", "model", "estimators", "control")


def _layer_of(module: str) -> str:
    return module.split(".")[0]


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE).with_suffix("")
    name = ".".join(rel.parts)
    return name[: -len(".__init__")] if name.endswith(".__init__") and "." in name else name


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """``{module: modules of the package it imports}``, every import statement counted
    (function-local ones too), module names relative to the package (``plant``)."""
    modules = {_module_name(p): p for p in package.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                # ``from piwan_jax.x import y`` reads x, or the module x.y when there is one
                targets = [f"{node.module}.{a.name}" for a in node.names]
            for target in targets:
                if target != "piwan_jax" and not target.startswith("piwan_jax."):
                    continue
                target = target[len("piwan_jax.") :]
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                target = target or "__init__"  # the package root itself
                if target != name and not name.startswith(target + "."):
                    found.add(target)
        graph[name] = found
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def layering_violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import of a higher layer, and every module no layer lists."""
    layer = {m: i for i, names in enumerate(LAYERS) for m in names}
    bad = [f"{m} is in no layer of LAYERS" for m in graph if _layer_of(m) not in layer]
    for module, targets in graph.items():
        for target in targets:
            mine, theirs = layer.get(_layer_of(module)), layer.get(_layer_of(target))
            if mine is not None and theirs is not None and theirs > mine:
                bad.append(f"{module} (layer {mine}) imports {target} ({theirs})")
    return sorted(bad)


def test_imports_run_one_way_function_local_ones_included():
    graph = import_graph()
    assert _cycles(graph) == []
    assert layering_violations(graph) == []
    # The pass sees function-local imports and would catch a cycle hidden by them.
    assert "control.types" in graph["sim.sensing"] and "loop.episode" in graph["learn.tuning"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    upward = dict(graph, **{"sim.sensing": graph["sim.sensing"] | {"loop.closed_loop"}})
    assert layering_violations(upward) == ["sim.sensing (layer 4) imports loop.closed_loop (5)"]
    # Every subpackage is a layer, and every module sits in one: no module at the top level
    # but the root (at most eight are allowed; there is one).
    found = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert found == set(SUBPACKAGES)
    assert [p.name for p in PACKAGE.glob("*.py")] == ["__init__.py"]


def simulator_imports(graph: dict[str, set[str]]) -> list[str]:
    """Every import of ``sim`` by a module of ``SIMULATOR_FREE``."""
    return sorted(
        f"{m} imports {t}"
        for m, targets in graph.items()
        if _layer_of(m) in SIMULATOR_FREE
        for t in targets
        if _layer_of(t) == "sim"
    )


def test_control_and_estimation_never_import_the_simulator():
    """The vehicle's parameters and the drag laws live on the model side, which the plant
    and the estimators both read: nothing the vehicle would run imports ``sim``."""
    graph = import_graph()
    assert simulator_imports(graph) == []
    assert "model.vehicle" in graph["estimators.aero_filter"]  # the law's coefficients
    bad = dict(graph, **{"estimators.aero_filter": graph["estimators.aero_filter"] | {"sim.plant"}})
    assert simulator_imports(bad) == ["estimators.aero_filter imports sim.plant"]


def test_every_module_of_the_package_imports_in_the_default_tier():
    """The default tier imports every module (coverage of a module no test imports would
    read as 0 %, and an import error would hide until the slow tier), and none of them
    changes JAX's configuration on import."""
    import importlib

    import jax

    before = dict(jax.config.values)
    names = sorted(import_graph())
    assert len(names) >= 40 and "sim.plant" in names and "cli" in names
    for name in names:
        module = "piwan_jax" if name == "__init__" else f"piwan_jax.{name}"
        assert importlib.import_module(module).__name__ == module
    assert dict(jax.config.values) == before


def test_no_library_module_imports_the_package_root_or_the_cli():
    for path in PACKAGE.rglob("*.py"):
        if path.parent == PACKAGE or path.parent.name == "cli":
            continue
        names = _imports(path)
        assert "piwan_jax" not in names, path  # `import piwan_jax` reads the root
        for name in names:  # `from piwan_jax import x`: x must be a module, not the root's
            parts = name.split(".")[1:]
            where = PACKAGE.joinpath(*parts)
            assert where.with_suffix(".py").is_file() or where.is_dir() or len(parts) > 1, name
        assert "piwan_jax.cli" not in names, path


def test_the_closed_loop_does_not_load_checkpoints_itself():
    for stage in (
        "control/types",
        "loop/scenarios",
        "control/flatness",
        "control/mpc_controller",
        "loop/episode",
        "loop/closed_loop",
    ):
        names = _imports(PACKAGE / f"{stage}.py")
        assert not any(n.endswith(".checkpoint") for n in names), stage
        assert "os.environ" not in (PACKAGE / f"{stage}.py").read_text(), stage
    for path in PACKAGE.rglob("*.py"):  # the library reads the variable, never writes it
        text = path.read_text().replace('os.environ["PIWAN', "")
        if path.name == "io.py":  # the one write: XLA's flags, when a user asks for it
            assert text.count("os.environ[") == 1
            text = text.replace('os.environ["XLA_FLAGS"] = ', "")
        assert "os.environ[" not in text, path


def test_the_defaults_module_is_jax_free_and_the_cli_reads_it():
    src = (PACKAGE / "base" / "defaults.py").read_text()
    assert "import jax" not in src and "import numpy" not in src
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices

    def default(command, dest):
        return next(a for a in sub[command]._actions if a.dest == dest)

    assert default("collect", "wind_x").default == defaults.TRAIN_WIND_X
    assert default("collect", "wind_y").default == defaults.TRAIN_WIND_Y
    assert default("collect", "trajectories").default == defaults.TRAINING_TRAJECTORIES
    assert default("sweep", "wind_x").default == defaults.HEATMAP_WIND_X
    assert default("sweep", "wind_y").default == defaults.HEATMAP_WIND_Y
    assert default("sweep", "controllers").default == defaults.CONTROLLERS
    assert default("sweep", "trajectories").default == defaults.HEATMAP_TRAJECTORIES
    assert tuple(default("train", "variant").choices) == (
        *defaults.VARIANTS,
        defaults.PHYSICS_VARIANT,
    )
    assert default("import-csv", "dt").default == defaults.CONTROL_DT
    for command in ("fly", "track", "collect", "sweep", "evaluate", "demo", "reproduce"):
        assert tuple(default(command, "backend").choices) == defaults.PLANT_BACKENDS, command
    for command in ("track", "demo", "sweep", "evaluate"):
        assert default(command, "models").default is None, command
    # ... and the library agrees with it.
    import piwan_jax as pw
    from piwan_jax.evaluation import tracking as evaluate
    from piwan_jax.learn import collect, train, tuning

    assert pw.model.vehicle.QuadParams().control_dt == pytest.approx(defaults.CONTROL_DT)
    assert collect.CollectConfig().wind_x == defaults.TRAIN_WIND_X
    assert tuning.TUNE_WINDS == defaults.TRAIN_WINDS and evaluate.TEST_WINDS == defaults.TEST_WINDS
    assert train.VARIANTS == defaults.VARIANTS and registry.names() == defaults.CONTROLLERS
    assert pw.trajectories.names() == defaults.TRAJECTORIES
    assert pw.plant.BACKENDS == defaults.PLANT_BACKENDS


def test_one_rule_finds_the_models(tmp_path, monkeypatch):
    monkeypatch.delenv(defaults.CHECKPOINTS_ENV, raising=False)
    shipped = layout.shipped_root()
    assert (shipped / "pi-wan" / "model.json").is_file()
    assert layout.checkpoint_root() == shipped
    monkeypatch.setenv(defaults.CHECKPOINTS_ENV, str(tmp_path / "env"))
    assert layout.checkpoint_root() == tmp_path / "env"
    assert layout.checkpoint_root(tmp_path / "given") == tmp_path / "given"
    assert controllers.model_directory("tcn", tmp_path) == tmp_path / "tcn"
    with pytest.raises(ValueError, match="no model directory"):
        controllers.resolve("pi-wan")  # $PIWAN_CHECKPOINTS names an empty place


def test_one_rule_covers_aerodynamics_and_sensing_together(tmp_path, capsys):
    """``<root>[/<aero>][/<profile>]/<variant>``: both, else the aerodynamics' ideal model,
    else the profile's basic one, else the root's; a notice whenever it falls back."""
    for level in ("pi-wan", "mocap/pi-wan", "full/pi-wan", "full/onboard/pi-wan"):
        (tmp_path / level).mkdir(parents=True)
    # the P loop's levels (the PID's own level falls back to them: test_rate_loop)
    look = lambda profile, aero: controllers.model_directory(  # noqa: E731
        "pi-wan", tmp_path, profile, aero, rate_loop="p"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error", Notice)  # no fallback, no notice
        assert look("ideal", "basic") == tmp_path / "pi-wan"
        assert look("onboard", "full") == tmp_path / "full/onboard/pi-wan"
    with pytest.warns(Notice, match="no mocap full-aero model of pi-wan"):
        assert look("mocap", "full") == tmp_path / "full/pi-wan"
    assert look("mocap", "basic") == tmp_path / "mocap/pi-wan"
    with pytest.warns(Notice, match="no onboard model of pi-wan"):
        assert look("onboard", "basic") == tmp_path / "pi-wan"
    # derived controllers read their variant's model, their tuned file stays the root's
    assert controllers.model_directory("pi-wan-adaptive", tmp_path, "ideal", "full") == (
        tmp_path / "full/pi-wan"
    )
    model = registry.entry("pi-wan-adaptive").model
    assert settings_files.adaptation_file(model, tmp_path).parent == tmp_path / "pi-wan"
    # physics-dob's file: the aerodynamics' own where there is one
    with pytest.warns(Notice, match="no "):
        assert settings_files.physics_file(tmp_path, "full") == tmp_path / "physics-dob.json"
    (tmp_path / "full" / "physics-dob.json").write_text("{}")
    assert settings_files.physics_file(tmp_path, "full") == tmp_path / "full" / "physics-dob.json"


def test_written_files_get_the_usual_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        path = io.write_text(tmp_path / "a.txt", "x")
        assert path.stat().st_mode & 0o777 == 0o644
        os.umask(0o002)
        path = io.write_bytes(tmp_path / "b.bin", b"x")
        assert path.stat().st_mode & 0o777 == 0o664
        spec = models.ModelSpec(kind="mlp", window=4, channels=4)
        params = _seeded_params(spec)
        target = checkpoint.save_model(
            tmp_path / "m", spec, params, models.Normalizer.identity(), {"seeds": 1}
        )
        assert target.stat().st_mode & 0o777 == 0o775
        for sub in target.rglob("*"):
            want = 0o775 if sub.is_dir() else 0o664
            assert sub.stat().st_mode & 0o777 == want, sub
    finally:
        os.umask(old)


def _seeded_params(spec):
    import jax

    one = models.init(spec, jax.random.PRNGKey(0))
    return jax.tree.map(lambda a: a[None], one)


def _tiny_dataset(value: float, control_dt: float = 0.02) -> data_lib.Dataset:
    e, n = 2, 6
    states = np.zeros((e, n, 10), np.float32)
    states[..., 3] = 1.0
    z3 = np.full((e, n, 3), value, np.float32)
    return data_lib.Dataset(
        states=jnp.asarray(states),
        inputs=jnp.zeros((e, n, 4)),
        accel=jnp.asarray(z3),
        nominal=jnp.zeros((e, n, 3)),
        wind=jnp.zeros((e, n, 3)),
        episode_wind=jnp.zeros((e, 3)),
        names=("a", "b"),
        meta=json.dumps({"kind": "test", "value": value}),
        control_dt=control_dt,
    )


def test_a_reader_never_sees_a_mismatched_npz_and_sidecar(tmp_path):
    """The npz carries its own metadata; between the two renames of a save (new npz, old
    sidecar) a reader gets the new version whole, and the control period travels along."""
    old = data_lib.save(_tiny_dataset(1.0), tmp_path / "d.npz")
    new = data_lib.save(_tiny_dataset(2.0, control_dt=0.01), tmp_path / "new" / "d.npz")
    shutil.copy(new, old)  # the npz renamed in, the sidecar not yet
    got = data_lib.load(old)
    assert json.loads(got.meta)["value"] == 2.0 and float(got.accel[0, 0, 0]) == 2.0
    assert got.control_dt == 0.01
    shutil.copy(new.with_suffix(".json"), old.with_suffix(".json"))  # now both are new
    assert json.loads(data_lib.load(old).meta)["value"] == 2.0
    old.with_suffix(".json").unlink()  # the sidecar is a copy: the npz alone is enough
    assert data_lib.load(old).control_dt == 0.01
    side = json.loads(new.with_suffix(".json").read_text())
    assert side["control_dt"] == 0.01 and len(side["sha256"]) == 64


def test_a_model_swap_in_progress_leaves_a_readable_model(tmp_path):
    spec = models.ModelSpec(kind="mlp", window=4, channels=4)
    norm = models.Normalizer.identity()
    target = checkpoint.save_model(tmp_path / "m", spec, _seeded_params(spec), norm, {"seeds": 1})
    first = checkpoint.load_model(target)
    # The instant between 'old aside' and 'new in': only the aside copy exists.
    target.rename(tmp_path / ".m.old")
    assert checkpoint.load_model(target).spec == first.spec
    # A save after an interrupted swap recovers the name and replaces the model.
    checkpoint.save_model(target, spec, _seeded_params(spec), norm, {"seeds": 1, "v": 2})
    assert json.loads(checkpoint.load_model(target).meta)["v"] == 2
    assert not (tmp_path / ".m.old").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


@pytest.mark.slow
def test_spurious_cache_load_errors_are_dropped_and_nothing_else(tmp_path):
    """With a warm cache, XLA logs its +prefer-no-gather/-scatter feature mismatch on every
    load (see io.py); the filter drops exactly those lines, the cache still hits, and other
    stderr lines (and a failing exit's message) pass through."""
    script = textwrap.dedent(
        """
        import os, sys
        from piwan_jax.base import io
        io.enable_compilation_cache()
        import jax, jax.numpy as jnp
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        print(float(jax.jit(lambda x: jnp.sin(x) @ x.T + 1)(jnp.ones((4, 4))).sum()))
        os.write(2, b"a genuine message\\n")
        raise SystemExit("the exit message")
        """
    )
    env = dict(os.environ, PIWAN_JAX_CACHE=str(tmp_path / "cache"))
    runs = [
        subprocess.run(
            [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
        )
        for _ in range(2)
    ]
    for run in runs:
        assert run.returncode == 1 and float(run.stdout) == pytest.approx(69.85414)
        assert "cpu_aot_loader" not in run.stderr, run.stderr[:300]
        assert run.stderr.splitlines() == ["a genuine message", "the exit message"]
    # Without the filter the same warm run logs them where this CPU's XLA build does (the
    # mismatch is between feature sets: some machines never log it, and then the filter has
    # nothing to drop); the genuine line passes either way.
    loud = script.replace("enable_compilation_cache()", "enable_compilation_cache(quiet=False)")
    run = subprocess.run(
        [sys.executable, "-c", loud], env=env, capture_output=True, text=True, timeout=120
    )
    assert "a genuine message" in run.stderr
    logged = [line for line in run.stderr.splitlines() if "cpu_aot_loader" in line]
    assert all("+prefer-no-gather is not" in line or "-scatter" in line for line in logged)


@pytest.mark.slow
def test_low_latency_cpu_sets_the_runtime_up_before_the_backend_and_refuses_after():
    """``io.low_latency_cpu`` in a fresh process: XLA's sequential scheduling flag and
    synchronous dispatch are set and a jitted solve still gives the same answer; once the
    backend has started, it raises a ValueError that says so (and is a no-op when it was
    already set up). ``io.fast_compile_cpu`` the same way, in the same processes, started
    without the suite's XLA flags."""
    env = dict(os.environ, XLA_FLAGS="")
    code = textwrap.dedent(
        """
        import os, jax, jax.numpy as jnp
        from piwan_jax.base import io
        from piwan_jax.control import mpc
        from piwan_jax.model import nominal
        io.low_latency_cpu()
        io.fast_compile_cpu()
        assert io.LOW_LATENCY_XLA_FLAG in os.environ["XLA_FLAGS"]
        assert io.FAST_COMPILE_XLA_FLAG in os.environ["XLA_FLAGS"]
        assert not jax.config.values["jax_cpu_enable_async_dispatch"]
        m = mpc.make(horizon=5)
        x0 = nominal.hover_state((0.1, 0.0, 1.0))
        x_ref = jnp.tile(nominal.hover_state((0, 0, 1.0)), (6, 1))
        u_ref = jnp.tile(nominal.hover_input(), (5, 1))
        solve = jax.jit(lambda s, x: mpc.update(m, s, x, x_ref, u_ref))
        u, _ = solve(mpc.init(m, x0), x0)
        print(float(u[0]))
        io.low_latency_cpu()  # already set up: fine
        io.fast_compile_cpu()
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert 5.0 < float(out.stdout.strip().splitlines()[-1]) < 15.0  # a thrust near hover
    late = "import jax.numpy as jnp; jnp.ones(2).block_until_ready()\n"
    late += "from piwan_jax.base import io\n"
    late += "try:\n    io.low_latency_cpu()\nexcept ValueError as e:\n"
    late += "    print('refused:', e)\n"
    late += "try:\n    io.fast_compile_cpu()\nexcept ValueError as e:\n    print('refused:', e)\n"
    out = subprocess.run([sys.executable, "-c", late], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert "refused: low_latency_cpu() must run before" in out.stdout
    assert "refused: fast_compile_cpu() must run before" in out.stdout


def test_physics_dob_under_full_reads_its_own_coefficients_and_the_tuned_settings(tmp_path):
    """A root's ``full/physics-dob.json`` (what ``piwan identify --out ROOT/full`` writes: no
    settings) gives the coefficients under ``full``; the settings stay the root's, tuned on the
    basic plant. Without one (as shipped) ``full`` flies the root's coefficients."""
    shipped = layout.shipped_root()
    base = json.loads((shipped / "physics-dob.json").read_text())
    (tmp_path / "physics-dob.json").write_text(json.dumps(base))
    own = {"format": 1, "identified": dict(base["identified"], rotor_drag=0.2, aero="full")}
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "physics-dob.json").write_text(json.dumps(own))
    for profile in ("ideal", "mocap"):
        full = controllers.make_estimator("physics-dob", profile=profile, aero="full",
                                       models_dir=tmp_path)  # fmt: skip
        basic = controllers.make_estimator("physics-dob", profile=profile, models_dir=tmp_path)
        np.testing.assert_allclose(full.physics.prior.rotor_drag, 0.2)
        np.testing.assert_allclose(basic.physics.prior.cda, base["identified"]["cda"])
        assert full.n_t == basic.n_t == base["profiles"][profile]["params"]["n_t"]
        as_shipped = controllers.make_estimator("physics-dob", profile=profile, aero="full")
        np.testing.assert_allclose(
            as_shipped.physics.prior.rotor_drag, base["identified"]["rotor_drag"]
        )


def _python_blocks(path: Path) -> list[str]:
    text = path.read_text()
    return [b.split("```", 1)[0] for b in text.split("```python\n")[1:]]


def test_the_public_contract_and_the_readme_names_are_importable_as_written():
    """``../shared/design.md``'s contract (``pw.nominal``, ``pw.trajectories``, ``pw.wind``,
    ``pw.plant``, ``pw.closed_loop``) and every ``piwan_jax`` name the examples of the README
    and of every page under docs/ use resolve, with no forwarding module in between."""
    import importlib

    import piwan_jax as pw
    from piwan_jax.cli import build_parser

    for chain in (
        "nominal.xdot", "nominal.step", "trajectories.names", "trajectories.get",
        "trajectories.custom", "wind.constant", "wind.sinusoid", "wind.dryden",
        "closed_loop.track", "closed_loop.track_many", "closed_loop.run", "closed_loop.fly",
        "plant.make",
    ):  # fmt: skip
        obj = pw
        for part in chain.split("."):
            obj = getattr(obj, part)
        assert callable(obj), chain
    assert pw.plant.__name__ == "piwan_jax.sim.plant"
    assert pw.closed_loop.__name__ == "piwan_jax.loop.closed_loop"
    # `piwan import-csv` stays an alias of `piwan import`
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert sub.choices["import-csv"] is sub.choices["import"]
    root = PACKAGE.parent
    seen = 0
    for page in (root / "README.md", *sorted((root / "docs").glob("*.md"))):
        for block in _python_blocks(page):
            tree = ast.parse(block)
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom) and node.module.startswith("piwan_jax"):
                    module = importlib.import_module(node.module)
                    for alias in node.names:
                        assert hasattr(module, alias.name), (page.name, node.module, alias.name)
                        seen += 1
                elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute):
                    inner = node.value
                    if isinstance(inner.value, ast.Name) and inner.value.id == "pw":
                        assert hasattr(getattr(pw, inner.attr), node.attr), (page.name, node.attr)
                        seen += 1
    assert seen >= 8


def test_at_most_three_library_functions_are_over_80_lines_each_with_its_reason():
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        lines = path.read_text().splitlines()
        for node in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                if node.end_lineno - node.lineno + 1 > 80:
                    first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                    above = "\n".join(lines[max(0, first - 4) : first - 1])
                    long.append((f"{path.relative_to(PACKAGE)}:{node.name}", above))
    assert len(long) <= 3, [name for name, _ in long]
    for name, above in long:
        assert "# Over 80 lines" in above, f"{name} needs a one-line reason above it"
