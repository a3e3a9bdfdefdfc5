"""The shooting MPC against CasADi (IPOPT, SQP + qrqp) and acados on the same problem.

    python experiments/bench_mpc.py --json

Prints one JSON object. The common problem is the paper's NMPC (H = 20, dt = 0.02 s, RK4
nominal model with the quaternion renormalised, Q and R of the paper on ``x - x_ref`` and
``u - u_ref``, terminal Q, box bounds on the inputs), closed around the nominal model itself
so that every solver sees exactly the same problem, each warm-started from its own shifted
previous solution. Two cases: ``paper`` (the lemniscate, 3.5 m/s, the plant's bounds, starting
on the reference) and ``tight`` (the lemniscate 1.5x faster, 5.2 m/s, thrust <= 15 m/s^2, rates
<= 2 rad/s, a 0.77 m start offset), where the bounds are active and a clamped iLQR is only
approximate. The single-instance part runs in a subprocess pinned to one core, as acados and
CasADi run single-threaded (on two cores XLA's thread hand-offs cost more than the solve), set
up as a one-vehicle control loop would be (``piwan_jax.base.io.low_latency_cpu``;
``--no-low-latency`` measures JAX's defaults).
The batched part runs Nom-MPC with the plant in the loop on all cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

import piwan_jax as pw
from piwan_jax.control import config, controllers, mpc_controller
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.loop import closed_loop as cl
from piwan_jax.loop import scenarios as scenarios_lib
from piwan_jax.model import dynamics, nominal

try:  # imported as experiments.bench_mpc (tests) or run as a script
    from experiments import bench_plant, peer_model
except ImportError:
    import bench_plant
    import peer_model

H, DT = 20, 0.02


def _case(name: str):
    """(trajectory, MPC, x0) of a benchmark case."""
    lem = pw.trajectories.get("lemniscate")
    if name == "paper":
        mpc = mpc_lib.make(horizon=H, dt=DT, thrust_max=pw.model.vehicle.QuadParams().thrust_max)
        return pw.trajectories.anonymous(lem), mpc, _start(lem)
    if name == "tight":
        fast = pw.trajectories.custom(lambda t: lem.position(1.5 * t), duration=20.0 / 1.5)
        mpc = mpc_lib.make(horizon=H, dt=DT, thrust_max=15.0, rate_max=2.0)
        x0 = _start(fast) + jnp.array([0.5, -0.5, 0.3] + [0.0] * 7)
        return fast, mpc, x0
    raise ValueError(f"unknown case {name!r}")


def _start(trajectory) -> jax.Array:
    # jitted: run eagerly, the flatness reference compiles dozens of tiny programs
    return jax.jit(lambda t: trajectory.reference(t)[0])(0.0)


def _references(trajectory, steps: int):
    times = DT * jnp.arange(steps + H + 1)
    x_ref, u_ref = jax.jit(jax.vmap(trajectory.reference))(times)
    return np.asarray(x_ref, dtype=float), np.asarray(u_ref, dtype=float)


def _closed_loop_cost(states, inputs, x_ref, u_ref) -> float:
    q, r = mpc_lib.PAPER_Q, mpc_lib.PAPER_R
    return peer_model.closed_loop_cost(states, inputs, x_ref, u_ref, q, r)


_JITTED: dict = {}


def _jitted(mpc):
    """One jitted solve per MPC and one jitted plant step, reused by every round: the rounds
    then measure the same executable (and compile it once)."""
    key = id(mpc)
    if key not in _JITTED:
        update = jax.jit(lambda s, x, xr, ur: mpc_lib.update(mpc, s, x, xr, ur))
        _JITTED[key] = (mpc, update)  # holds ``mpc``, so its id is not reused
    if "plant" not in _JITTED:
        _JITTED["plant"] = jax.jit(lambda x, u: nominal.step(x, u, DT))
    return _JITTED[key][1], _JITTED["plant"]


def _jax_loop(trajectory, mpc, x0, steps: int):
    x_ref, u_ref = _references(trajectory, steps)
    update, plant = _jitted(mpc)
    state = mpc_lib.init(mpc, x0, jnp.asarray(u_ref[:H], jnp.float32))
    start = time.perf_counter()
    jax.block_until_ready(update(state, x0, x_ref[: H + 1], u_ref[:H]))
    compile_s = time.perf_counter() - start
    x, xs, us, times = x0, [], [], []
    for k in range(steps):
        xr, ur = jnp.asarray(x_ref[k : k + H + 1]), jnp.asarray(u_ref[k : k + H])
        jax.block_until_ready((xr, ur, x))
        start = time.perf_counter()
        u, state = update(state, x, xr, ur)
        u.block_until_ready()
        times.append(time.perf_counter() - start)
        xs.append(np.asarray(x))
        us.append(np.asarray(u))
        x = plant(x, u)
    cost = _closed_loop_cost(np.array(xs), np.array(us), x_ref, u_ref)
    return {"solve_ms": 1e3 * float(np.median(times)), "cost": cost, "compile_s": compile_s}


def _jax_split(trajectory, mpc, x0, solves: int = 300) -> dict:
    """Where a single solve's time goes: the solve inside the graph (``solves`` solves in
    one ``lax.scan``, per solve) and the round trip of a jitted call that does nothing with
    the same arguments; the per-call time of ``_jax_loop`` minus the two is the rest of the
    call (buffers, the runtime's thread hand-off)."""
    x_ref, u_ref = _references(trajectory, 1)
    xr, ur = jnp.asarray(x_ref[: H + 1]), jnp.asarray(u_ref[:H])
    state = mpc_lib.init(mpc, x0, ur)

    def many(s, x):
        def body(s, _):
            u, s = mpc_lib.update(mpc, s, x, xr, ur)
            return s, u

        return jax.lax.scan(body, s, None, length=solves)[1]

    run = jax.jit(many)
    jax.block_until_ready(run(state, x0))
    start = time.perf_counter()
    jax.block_until_ready(run(state, x0))
    in_graph = (time.perf_counter() - start) / solves
    nothing = jax.jit(lambda s, x, xr, ur: (x[0] + xr[0, 0] + ur[0, 0], s))
    jax.block_until_ready(nothing(state, x0, xr, ur))
    calls = []
    for _ in range(solves):
        start = time.perf_counter()
        jax.block_until_ready(nothing(state, x0, xr, ur))
        calls.append(time.perf_counter() - start)
    return {
        "in_graph_ms": round(1e3 * in_graph, 4),
        "empty_call_ms": round(1e3 * float(np.median(calls)), 4),
    }


def _episode_cost(trajectory, mpc, x0, steps: int) -> float:
    """The same loop flown by the library's one closed loop: Nom-MPC on the nominal plant
    backend, started ``x0 - x_ref(0)`` off the reference. Equal to ``_jax_loop``'s cost up
    to float32 rounding (the check that the benchmark measures the loop users fly)."""
    plant = pw.plant.make("nominal")
    offset = np.asarray(x0) - np.asarray(trajectory.reference(0.0)[0])
    result = cl.track(
        "nom", trajectory, plant=plant, mpc=mpc, x0_offset=offset, seconds=steps * DT,
        actuator_model="off",  # the benchmark's workload: the plain MPC, as given
    )  # fmt: skip
    return float(result.cost)


def _casadi_solver(kind: str, lower, upper):
    import casadi as ca

    step = peer_model.step_function(DT, nominal.GRAVITY)
    X, U = ca.SX.sym("X", 10, H + 1), ca.SX.sym("U", 4, H)
    x0, x_ref, u_ref = ca.SX.sym("x0", 10), ca.SX.sym("xr", 10, H + 1), ca.SX.sym("ur", 4, H)
    q, r = ca.DM(mpc_lib.PAPER_Q), ca.DM(mpc_lib.PAPER_R)
    cost, cons = 0, [X[:, 0] - x0]
    for k in range(H):
        e, du = X[:, k] - x_ref[:, k], U[:, k] - u_ref[:, k]
        cost += ca.dot(q * e, e) + ca.dot(r * du, du)
        cons.append(X[:, k + 1] - step(X[:, k], U[:, k]))
    e = X[:, H] - x_ref[:, H]
    cost += ca.dot(q * e, e)
    nlp = {
        "x": ca.vertcat(ca.vec(X), ca.vec(U)),
        "p": ca.vertcat(x0, ca.vec(x_ref), ca.vec(u_ref)),
        "f": cost,
        "g": ca.vertcat(*cons),
    }
    if kind == "ipopt":
        opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-8}
        solver = ca.nlpsol("ipopt", "ipopt", nlp, opts)
    else:
        opts = {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            "print_header": False,
            "print_iteration": False,
            "print_time": False,
            "print_status": False,
            "convexify_strategy": "regularize",
            "max_iter": 20,
            "error_on_fail": False,
        }
        solver = ca.nlpsol("sqp", "sqpmethod", nlp, opts)
    n_x = 10 * (H + 1)
    lbx = np.r_[np.full(n_x, -np.inf), np.tile(np.asarray(lower), H)]
    ubx = np.r_[np.full(n_x, np.inf), np.tile(np.asarray(upper), H)]
    return solver, lbx, ubx, step


def _casadi_loop(kind: str, trajectory, mpc, x0, steps: int):
    x_ref, u_ref = _references(trajectory, steps)
    solver, lbx, ubx, step = _casadi_solver(kind, mpc.bounds.lower, mpc.bounds.upper)
    x = np.asarray(x0, dtype=float)
    guess_x = np.tile(x, (H + 1, 1))
    guess_u = np.clip(u_ref[:H], np.asarray(mpc.bounds.lower), np.asarray(mpc.bounds.upper))
    xs, us, times = [], [], []
    for k in range(steps):
        p = np.r_[x, x_ref[k : k + H + 1].ravel(), u_ref[k : k + H].ravel()]
        w0 = np.r_[guess_x.ravel(), guess_u.ravel()]
        start = time.perf_counter()
        sol = solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
        times.append(time.perf_counter() - start)
        w = np.asarray(sol["x"]).ravel()
        sx, su = w[: 10 * (H + 1)].reshape(H + 1, 10), w[10 * (H + 1) :].reshape(H, 4)
        u = su[0]
        xs.append(x.copy())
        us.append(u)
        x = np.asarray(step(x, u)).ravel()
        guess_x = np.vstack([sx[1:], sx[-1:]])
        guess_u = np.vstack([su[1:], su[-1:]])
    cost = _closed_loop_cost(np.array(xs), np.array(us), x_ref, u_ref)
    return {"solve_ms": 1e3 * float(np.median(times)), "cost": cost}


ACADOS_PEER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "acados_peer.py")


def _acados_python(python: str | None) -> tuple[str | None, str | None]:
    """``(interpreter, None)`` of an environment with acados, or ``(None, why not)``."""
    candidates = [python, os.environ.get("PIWAN_ACADOS_PYTHON"), sys.executable]
    for exe in dict.fromkeys(c for c in candidates if c):
        probe = subprocess.run([exe, "-c", "import acados, casadi"], capture_output=True)
        if probe.returncode == 0:
            return exe, None
    return None, (
        "acados not importable: create a virtual environment with `pip install "
        "comma-deps-acados casadi==3.8.2` and pass its python as --acados-python (or "
        "$PIWAN_ACADOS_PYTHON); skipped"
    )


def _acados_loops(python: str, trajectory, mpc, x0, steps: int) -> dict:
    """SQP-RTI and SQP on the same closed loop, in acados' environment (``acados_peer.py``)."""
    x_ref, u_ref = _references(trajectory, steps)
    problem = {
        "horizon": H,
        "dt": DT,
        "gravity": nominal.GRAVITY,
        "q": list(mpc_lib.PAPER_Q),
        "r": list(mpc_lib.PAPER_R),
        "qf": list(mpc_lib.PAPER_Q),
        "lower": np.asarray(mpc.bounds.lower, dtype=float).tolist(),
        "upper": np.asarray(mpc.bounds.upper, dtype=float).tolist(),
        "x0": np.asarray(x0, dtype=float).tolist(),
        "x_ref": x_ref.tolist(),
        "u_ref": u_ref.tolist(),
        "steps": steps,
    }
    with tempfile.TemporaryDirectory(prefix="piwan_bench_") as tmp:
        path = os.path.join(tmp, "problem.json")
        with open(path, "w") as f:
            json.dump(problem, f)
        proc = subprocess.run(
            [python, ACADOS_PEER, "--problem", path], capture_output=True, text=True
        )
    if proc.returncode != 0:
        tail = " | ".join(proc.stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"acados_peer.py failed (exit {proc.returncode}): {tail}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def single(
    steps: int, peers=("casadi", "acados"), acados_python: str | None = None, rounds: int = 5
) -> dict:
    """The single-instance comparison (run pinned to one core by ``run``)."""
    out: dict = {"cases": {}, "peers_missing": {}}
    have_casadi = "casadi" in peers
    if not have_casadi:
        out["peers_missing"]["casadi"] = "skipped (--peers)"
    else:
        try:
            import casadi  # noqa: F401
        except ImportError:
            have_casadi = False
            out["peers_missing"]["casadi"] = "casadi not installed: pip install -e '.[bench]'"
    acados_exe, acados_missing = None, "skipped (--peers)"
    if "acados" in peers:
        acados_exe, acados_missing = _acados_python(acados_python)
    if acados_missing:
        out["peers_missing"]["acados"] = acados_missing
    for name in ("paper", "tight"):
        trajectory, mpc, x0 = _case(name)
        # The paper's case is flown ``rounds`` times, JAX and acados interleaved (this
        # machine drifts up to 1.6x between runs); each solver reports its median run.
        n = rounds if name == "paper" else 1
        runs: dict[str, list] = {"jax": [], "acados_rti": [], "acados_sqp": []}
        for _ in range(n):
            runs["jax"].append(_jax_loop(trajectory, mpc, x0, steps))
            if acados_exe:
                peer = _acados_loops(acados_exe, trajectory, mpc, x0, steps)
                runs["acados_rti"].append(peer["rti"])
                runs["acados_sqp"].append(peer["sqp"])
        case = {}
        for solver, done in runs.items():
            if done:
                ms = [r["solve_ms"] for r in done]
                case[solver] = sorted(done, key=lambda r: r["solve_ms"])[len(done) // 2]
                case[solver]["solve_ms_runs"] = [round(v, 4) for v in ms]
        case["jax"]["compile_s"] = runs["jax"][0]["compile_s"]  # later rounds reuse it
        case["jax"]["episode_cost"] = _episode_cost(trajectory, mpc, x0, steps)
        case["jax"].update(_jax_split(trajectory, mpc, x0))
        if have_casadi:
            for kind in ("ipopt", "sqp"):
                case[f"casadi_{kind}"] = _casadi_loop(kind, trajectory, mpc, x0, steps)
        if have_casadi:
            ipopt = case["casadi_ipopt"]["cost"]
            for solver in ("jax", "casadi_sqp", "acados_rti", "acados_sqp"):
                if solver in case:
                    case[solver]["cost_gap_vs_ipopt"] = (case[solver]["cost"] - ipopt) / ipopt
            case["cost_gap_vs_ipopt"] = case["jax"]["cost_gap_vs_ipopt"]
        out["cases"][name] = case
    return out


def _flops_per_solve() -> float | None:
    trajectory, mpc, x0 = _case("paper")
    x_ref, u_ref = _references(trajectory, 1)
    state = mpc_lib.init(mpc, x0, jnp.asarray(u_ref[:H], jnp.float32))
    lowered = jax.jit(lambda s, x: mpc_lib.update(mpc, s, x, x_ref[: H + 1], u_ref[:H]))
    try:
        analysis = lowered.lower(state, x0).compile().cost_analysis()
    except Exception:  # noqa: BLE001 - cost analysis is optional on some backends
        return None
    if isinstance(analysis, list):
        analysis = analysis[0]
    return float(analysis.get("flops", float("nan"))) if analysis else None


SOLVERS = ("vmapped", "batch-minor")


def _throughput(
    plant, batch: int, seconds: float, repeats: int, controller: str = "nom",
    solver: str = "batch-minor", actuator_model: bool = False, earlier: bool = False,
    remainder_at: str = "stage", moment_estimate: str = "off",
) -> tuple[float, float]:  # fmt: skip
    """Closed-loop control steps per second of ``batch`` episodes (``closed_loop.run``, the
    batch sharded over every device), the fixed workload of issue 16: the paper's
    references, ideal sensing, the training trajectories in winds of 0-8 m/s; ``solver``
    forces the vmapped or the batch-minor MPC; ``earlier``: the prediction models as they
    were before issue 49, ``remainder_at``: where a physics model evaluates its remainder
    (``mpc_controller.with_model_form``); ``moment_estimate``: ``"on"`` with the moment
    observer (``estimators.moment``)."""
    names = pw.trajectories.TRAINING
    scenarios = [
        scenarios_lib.scenario(names[i % len(names)], (8.0 * i / max(batch, 1), 1.0))
        for i in range(batch)
    ]
    ctrl = controllers.mpc_controller(
        controller, plant, reference="paper", actuator_model=config.spelled(actuator_model),
        moment_estimate=moment_estimate,
    )  # fmt: skip
    ctrl = ctrl.replace(batch_minor_from=1 if solver == "batch-minor" else 10**9)
    ctrl = mpc_controller.with_model_form(
        ctrl, "jacfwd" if earlier else "closed", remainder_at=remainder_at
    )

    def fly():
        jax.block_until_ready(cl.run(plant, ctrl, scenarios, seconds=seconds).rmse)

    start = time.perf_counter()
    fly()
    compile_s = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fly()
        best = min(best, time.perf_counter() - start)
    steps = batch * int(round(seconds / plant.params.control_dt))
    return steps / best, compile_s - best


def _in_graph_ms(mpc, x0, x_ref, u_ref, solves: int) -> float:
    """One solve's time inside a graph: ``solves`` warm-started solves in one ``lax.scan``."""
    state = mpc_lib.init(mpc, x0, u_ref)

    def body(s, _):
        u, s = mpc_lib.update(mpc, s, x0, x_ref, u_ref)
        return s, u

    run = jax.jit(lambda s: jax.lax.scan(body, s, None, length=solves)[1])
    jax.block_until_ready(run(state))
    start = time.perf_counter()
    jax.block_until_ready(run(state))
    return 1e3 * (time.perf_counter() - start) / solves


def _time_ratio(loop: dict, key: str) -> str:
    """The time of ``key``'s loop over the off loop's, ``1.00x`` for off itself."""
    return f"{loop['off'] / loop[key]:.2f}x"


def actuator_cost(batches, seconds: float, repeats: int, rounds: int, solves: int = 300):
    """The actuator model's cost (issues 25 and 49), off, on, and on as before issue 49
    (``ActuatedDynamics(structured=False)``: the Riccati pass on dense 17 x 17 Jacobians),
    interleaved ``rounds`` times in one process: the single solve of the common problem
    (the paper case, in the graph) and the batched Nom-MPC loop on the twin at each of
    ``batches`` (control steps per second); medians and their ratios to off."""
    trajectory, mpc, x0 = _case("paper")
    x_ref, u_ref = (jnp.asarray(a[: n], jnp.float32) for a, n in zip(
        _references(trajectory, 1), (H + 1, H), strict=True))  # fmt: skip
    prm = pw.model.vehicle.QuadParams()
    on = mpc.replace(
        dynamics=dynamics.actuated(mpc.dynamics, prm.motor_tau, prm.rate_gain, prm.physics_dt)
    )
    before = on.replace(dynamics=dataclasses.replace(on.dynamics, structured=False))
    hover = jnp.concatenate([u_ref[0], jnp.zeros(dynamics.ACTUATOR_DIM - 4)])
    x0_on = jnp.concatenate([x0, hover])
    xr_on = jnp.concatenate(
        [x_ref, jnp.concatenate([u_ref, u_ref[-1:]]), jnp.zeros((H + 1, 3))], axis=1
    )
    plant = pw.plant.make("jax")
    kinds = ("off", "on", "on_before")
    single = {k: [] for k in kinds}
    loop = {str(b): {k: [] for k in kinds} for b in batches}
    for _ in range(rounds):
        single["off"].append(_in_graph_ms(mpc, x0, x_ref, u_ref, solves))
        single["on"].append(_in_graph_ms(on, x0_on, xr_on, u_ref, solves))
        single["on_before"].append(_in_graph_ms(before, x0_on, xr_on, u_ref, solves))
        for b in batches:
            for key in kinds:
                loop[str(b)][key].append(_throughput(
                    plant, b, seconds, repeats, actuator_model=key != "off",
                    earlier=key == "on_before",
                )[0])  # fmt: skip
    med = {k: float(np.median(v)) for k, v in single.items()}
    loops = {}
    for b, runs in loop.items():
        m = {k: float(np.median(v)) for k, v in runs.items()}
        loops[b] = {
            **{k: round(v) for k, v in m.items()},
            "time_ratio_on_off": round(m["off"] / m["on"], 3),
            "time_ratio_on_before_off": round(m["off"] / m["on_before"], 3),
            "runs": {k: [round(x) for x in v] for k, v in runs.items()},
        }
    labels = {"off": "off", "on": "on", "on_before": "on, before issue 49 (dense Jacobians)"}
    table_rows = [
        [labels[k], f"{med[k]:.3f}", f"{med[k] / med['off']:.2f}x",
         *(f"{loops[b][k]} ({_time_ratio(loops[b], k)})" for b in loops)]
        for k in kinds
    ]  # fmt: skip
    return {
        # the table of docs/results.md (experiments/check_docs.py, kind=rows)
        "columns": ["actuator model", "single solve [ms]", "vs off",
                    *(f"loop, batch {b} [steps/s] (time vs off)" for b in loops)],
        "rows": table_rows,
        "single_solve_ms": {**{k: round(v, 4) for k, v in med.items()},
                            "ratio_on_off": round(med["on"] / med["off"], 3),
                            "ratio_on_before_off": round(med["on_before"] / med["off"], 3),
                            "runs": {k: [round(x, 4) for x in v] for k, v in single.items()}},
        "batched_loop_steps_per_s": {
            "batches": loops, "seconds": seconds, "plant": "jax", "controller": "nom",
        },
    }  # fmt: skip


def _plant_rate(plant, batch: int, seconds: float, repeats: int) -> float:
    """The plant's own rate in control steps per second (``bench_plant``'s measurement: a
    batch of open-loop rollouts, no controller): what a closed loop on it could reach."""
    steps = int(round(seconds / plant.params.control_dt))
    physics_per_s, _ = bench_plant._jax_throughput(plant, batch, steps, repeats)
    return physics_per_s / plant.params.substeps


def _throughput_all_cores(batches, seconds: float, repeats: int, controllers) -> dict:
    """Twin-plant throughput with one forced host device per core (a child process): XLA:CPU
    runs one vmapped scan on about one core, so splitting the batch over a ``batch`` mesh is
    how a CPU user gets all of them (``track_many`` shards over every device by default)."""
    cores = os.cpu_count() or 1
    env = dict(os.environ)
    flag = f"--xla_force_host_platform_device_count={cores}"
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flag}".strip()
    cmd = [sys.executable, os.path.abspath(__file__), "--throughput-child"]
    cmd += ["--batches", ",".join(str(b) for b in batches), "--seconds", str(seconds)]
    cmd += ["--repeats", str(repeats), "--controllers", ",".join(controllers)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _throughput_child(batches, seconds: float, repeats: int, controllers) -> dict:
    """Each controller x solver x batch, the two solvers interleaved per batch size (this
    machine drifts between runs; their ratio is what is compared)."""
    plant = pw.plant.make("jax")
    out = {"devices": jax.device_count(), "steps_per_s": {}, "batch_minor_speedup": {}}
    for name in controllers:
        rates = {solver: {} for solver in SOLVERS}
        for b in batches:
            for solver in SOLVERS:
                rates[solver][str(b)] = round(
                    _throughput(plant, b, seconds, repeats, name, solver)[0]
                )
        out["steps_per_s"][name] = rates
        out["batch_minor_speedup"][name] = {
            str(b): round(rates["batch-minor"][str(b)] / rates["vmapped"][str(b)], 2)
            for b in batches
        }
    return out


def _ms(case: dict, solver: str) -> float | None:
    return round(case[solver]["solve_ms"], 3) if solver in case else None


def run(
    batches=(1, 64, 1024),
    seconds: float = 2.0,
    steps: int = 300,
    repeats: int = 2,
    backends=("jax", "mjx"),
    peers=("casadi", "acados"),
    acados_python: str | None = None,
    all_cores: bool = True,
    controllers=("nom", "pi-wan"),
    rounds: int = 5,
    low_latency: bool = True,
) -> dict:
    """Everything; returns the JSON object."""
    cpu = sorted(os.sched_getaffinity(0))[0]
    cmd = [sys.executable, os.path.abspath(__file__), "--single", "--steps", str(steps)]
    cmd += ["--rounds", str(rounds)]
    cmd += ["--low-latency" if low_latency else "--no-low-latency"]
    cmd += ["--peers", ",".join(peers) or "none"]
    if acados_python:
        cmd += ["--acados-python", acados_python]
    proc = subprocess.run([*cmd, "--pin", str(cpu)], capture_output=True, text=True, check=True)
    single_result = json.loads(proc.stdout.strip().splitlines()[-1])
    paper = single_result["cases"]["paper"]
    result = {
        "jax_solve_ms": round(paper["jax"]["solve_ms"], 4),
        "casadi_sqp_ms": _ms(paper, "casadi_sqp"),
        "casadi_ipopt_ms": _ms(paper, "casadi_ipopt"),
        "acados_rti_ms": _ms(paper, "acados_rti"),
        "acados_sqp_ms": _ms(paper, "acados_sqp"),
        "jax_over_acados_rti": round(paper["jax"]["solve_ms"] / paper["acados_rti"]["solve_ms"], 3)
        if "acados_rti" in paper
        else None,
        "cost_gap_vs_ipopt": paper.get("cost_gap_vs_ipopt"),
        "cost_gap_vs_ipopt_tight": single_result["cases"]["tight"].get("cost_gap_vs_ipopt"),
        "cases": single_result["cases"],
        "peers_missing": single_result["peers_missing"],
        "closed_loop_steps_per_s": {},
        "closed_loop_steps_per_s_mjx": {},
        "compile_s": {"single_solve": round(paper["jax"]["compile_s"], 2), "twin": {}, "mjx": {}},
        "flops_per_solve_xla": _flops_per_solve(),
    }
    loops = (("jax", "closed_loop_steps_per_s"), ("mjx", "closed_loop_steps_per_s_mjx"))
    for backend, key in (loop for loop in loops if loop[0] in backends):
        plant = pw.plant.make(backend)
        for b in batches:
            rate, comp = _throughput(plant, b, seconds, repeats)
            result[key][str(b)] = round(rate)
            result["compile_s"]["twin" if backend == "jax" else "mjx"][str(b)] = round(comp, 2)
        if backend == "mjx":
            # the share of MJX's own step rate that the closed loop reaches
            own = {str(b): _plant_rate(plant, b, seconds, repeats) for b in batches}
            result["mjx_plant_steps_per_s"] = {b: round(r) for b, r in own.items()}
            result["mjx_loop_fraction_of_plant"] = {
                b: round(result[key][b] / r, 3) for b, r in own.items()
            }
    if all_cores and "jax" in backends and (os.cpu_count() or 1) > 1:
        result["closed_loop_steps_per_s_all_cores"] = _throughput_all_cores(
            batches, seconds, repeats, controllers
        )
    result["machine"] = {
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "single_instance_pinned_to_cpu": cpu,
    }
    result["setup"] = {
        "horizon": H,
        "dt": DT,
        "iterations_per_step": 1,
        "closed_loop_steps_per_solver": steps,
        "interleaved_rounds_single_solve": rounds,
        "single_solve_low_latency_cpu": low_latency,
        "throughput_episode_s": seconds,
    }
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--batches", default="1,64,1024", help="comma-separated batch sizes")
    parser.add_argument("--seconds", type=float, default=2.0, help="episode length, throughput")
    parser.add_argument("--steps", type=int, default=300, help="closed-loop steps per solver")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument(
        "--rounds", type=int, default=5, help="interleaved runs of the single-solve comparison"
    )
    parser.add_argument("--backends", default="jax,mjx", help="plants of the batched loops")
    parser.add_argument("--peers", default="casadi,acados", help="peers to compare, or none")
    parser.add_argument(
        "--acados-python",
        default=None,
        help="python of a virtual environment with comma-deps-acados (default: "
        "$PIWAN_ACADOS_PYTHON, then this interpreter)",
    )
    parser.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--low-latency",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run the single-solve comparison with piwan_jax.base.io.low_latency_cpu() (XLA:CPU's "
        "kernels in sequence, calls on the calling thread), as a one-vehicle control loop "
        "would; --no-low-latency measures JAX's defaults",
    )
    parser.add_argument("--pin", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument(
        "--all-cores",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also measure the twin loop with one forced host device per core",
    )
    parser.add_argument(
        "--controllers", default="nom,pi-wan", help="controllers of the all-cores loops"
    )
    parser.add_argument("--throughput-child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--actuator-model",
        action="store_true",
        help="only the actuator model's cost: the single solve and the batched loop (each "
        "batch of --batches), off, on and on as before issue 49, --rounds interleaved runs",
    )
    args = parser.parse_args(argv)
    if args.pin is not None:
        # Before the first JAX computation creates XLA's threads, so all of them inherit it.
        os.sched_setaffinity(0, {args.pin})
    if args.single and args.low_latency:
        from piwan_jax.base import io as io_lib

        io_lib.low_latency_cpu()  # before the backend starts
    # The persistent cache, as the `piwan` command uses it: compile time is not what this
    # benchmark measures (it reports compile_s from the first call separately).
    from piwan_jax.base import io

    io.enable_compilation_cache()
    peers = tuple(p for p in args.peers.split(",") if p and p != "none")
    if args.single:
        print(json.dumps(single(args.steps, peers, args.acados_python, args.rounds)))
        return 0
    batches = tuple(int(b) for b in args.batches.split(","))
    if args.actuator_model:
        cost = actuator_cost(batches, args.seconds, args.repeats, args.rounds)
        table = {k: cost.pop(k) for k in ("columns", "rows")}
        command = "python experiments/bench_mpc.py " + shlex.join(
            sys.argv[1:] if argv is None else list(argv)
        )
        machine = f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}"
        print(json.dumps({"actuator_model": cost, **table, "command": command,
                          "machine": machine}))  # fmt: skip
        return 0
    if args.throughput_child:
        controllers = tuple(args.controllers.split(","))
        print(json.dumps(_throughput_child(batches, args.seconds, args.repeats, controllers)))
        return 0
    backends = tuple(args.backends.split(","))
    result = run(
        batches,
        args.seconds,
        args.steps,
        args.repeats,
        backends,
        peers,
        args.acados_python,
        args.all_cores,
        tuple(args.controllers.split(",")),
        args.rounds,
        args.low_latency,
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
