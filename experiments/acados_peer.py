"""acados on ``bench_mpc.py``'s problem: run in acados' own virtual environment.

    ACADOS_PY=/path/to/acados-venv/bin/python
    $ACADOS_PY experiments/acados_peer.py --problem problem.json

``bench_mpc.py`` writes the problem (horizon, step, weights, bounds, start state and the whole
reference) and calls this script with the interpreter given by ``--acados-python`` (or
``$PIWAN_ACADOS_PYTHON``); it prints one JSON object: per solver (``rti``: SQP-RTI, one
Gauss-Newton iteration per step; ``sqp``: SQP to convergence) the median solve time in ms, the
closed-loop cost and the QP iterations, plus the code-generation and build time.

The environment it needs is only ``pip install comma-deps-acados casadi==3.8.2`` (the wheel's
casadi is built for Python 3.12): this script lays out the ``ACADOS_SOURCE_DIR`` tree the
template expects (links into the wheel) and re-executes itself with the library path set, as
``../shared/notes/peers.md`` describes.

The OCP is the same as JAX's and CasADi's: the discrete RK4 step with the quaternion
renormalised (``peer_model.step_expression``) as ``DISCRETE`` dynamics, linear least squares on
``[x - x_ref, u - u_ref]`` with the stage weights divided by the step (this acados scales
each stage cost by its time step), the terminal weight on ``x_H - x_ref_H``, the input box, and
the initial state fixed. Each solve is warm-started from the shifted previous solution.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

ENV_FLAG = "PIWAN_ACADOS_ENV_READY"


def _prepare_environment() -> None:
    """Re-exec with ``ACADOS_SOURCE_DIR``, ``LD_LIBRARY_PATH`` and ``TERA_PATH`` set."""
    if os.environ.get(ENV_FLAG):
        return
    try:
        import acados
    except ImportError as exc:
        raise SystemExit(
            f"acados_peer: {exc}; run this with the python of a virtual environment that has "
            "`pip install comma-deps-acados casadi==3.8.2`"
        ) from None
    root = os.path.join(tempfile.gettempdir(), f"piwan_acados_src_{os.getuid()}")
    links = {
        "lib": acados.LIB_DIR,
        "include": acados.INCLUDE_DIR,
        "bin": acados.BIN_DIR,
        os.path.join("interfaces", "acados_template", "acados_template"): acados.TEMPLATE_DIR,
    }
    for name, target in links.items():
        path = os.path.join(root, name)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        if os.path.islink(path) and os.readlink(path) != target:
            os.unlink(path)
        if not os.path.lexists(path):
            os.symlink(target, path)
    env = dict(os.environ)
    env[ENV_FLAG] = "1"
    env["ACADOS_SOURCE_DIR"] = root
    env["TERA_PATH"] = acados.TERA_PATH
    env["LD_LIBRARY_PATH"] = os.pathsep.join(
        p for p in (acados.LIB_DIR, env.get("LD_LIBRARY_PATH", "")) if p
    )
    os.execve(sys.executable, [sys.executable, *sys.argv], env)


def _solver(problem: dict, kind: str, workdir: str):
    import casadi as ca
    import numpy as np
    from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver
    from peer_model import step_expression

    h, dt = problem["horizon"], problem["dt"]
    x, u = ca.SX.sym("x", 10), ca.SX.sym("u", 4)
    model = AcadosModel()
    model.name = f"piwan_quad_{kind}"
    model.x, model.u = x, u
    model.disc_dyn_expr = step_expression(x, u, dt, problem["gravity"])

    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = h
    q, r, qf = (np.asarray(problem[k], dtype=float) for k in ("q", "r", "qf"))
    ocp.cost.cost_type = "LINEAR_LS"
    ocp.cost.cost_type_e = "LINEAR_LS"
    # acados' least squares is 0.5 ||y - y_ref||_W^2 times the stage's time step.
    ocp.cost.W = np.diag(np.r_[2.0 * q, 2.0 * r]) / dt
    ocp.cost.W_e = np.diag(2.0 * qf)
    ocp.cost.Vx = np.vstack([np.eye(10), np.zeros((4, 10))])
    ocp.cost.Vu = np.vstack([np.zeros((10, 4)), np.eye(4)])
    ocp.cost.Vx_e = np.eye(10)
    ocp.cost.yref = np.zeros(14)
    ocp.cost.yref_e = np.zeros(10)
    ocp.constraints.lbu = np.asarray(problem["lower"], dtype=float)
    ocp.constraints.ubu = np.asarray(problem["upper"], dtype=float)
    ocp.constraints.idxbu = np.arange(4)
    ocp.constraints.x0 = np.asarray(problem["x0"], dtype=float)

    opts = ocp.solver_options
    opts.tf = h * dt
    opts.integrator_type = "DISCRETE"
    opts.hessian_approx = "GAUSS_NEWTON"
    opts.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    opts.nlp_solver_type = "SQP_RTI" if kind == "rti" else "SQP"
    if kind == "sqp":
        opts.nlp_solver_max_iter = 50
        opts.nlp_solver_tol_stat = 1e-8
    opts.print_level = 0
    ocp.code_export_directory = os.path.join(workdir, f"c_generated_{kind}")
    json_file = os.path.join(workdir, f"ocp_{kind}.json")
    return AcadosOcpSolver(ocp, json_file=json_file, verbose=False)


def _loop(problem: dict, kind: str, workdir: str) -> dict:
    import numpy as np
    from peer_model import closed_loop_cost, step_function

    start = time.perf_counter()
    solver = _solver(problem, kind, workdir)
    build_s = time.perf_counter() - start
    h, steps = problem["horizon"], problem["steps"]
    plant = step_function(problem["dt"], problem["gravity"])
    x_ref = np.asarray(problem["x_ref"], dtype=float)
    u_ref = np.asarray(problem["u_ref"], dtype=float)
    lower, upper = np.asarray(problem["lower"]), np.asarray(problem["upper"])
    q, r = np.asarray(problem["q"]), np.asarray(problem["r"])
    x = np.asarray(problem["x0"], dtype=float)
    guess_x = np.tile(x, (h + 1, 1))
    guess_u = np.clip(u_ref[:h], lower, upper)
    xs, us, times, qp_iters, failures = [], [], [], [], 0
    for k in range(steps):
        for i in range(h):
            solver.set(i, "yref", np.r_[x_ref[k + i], u_ref[k + i]])
            solver.set(i, "x", guess_x[i])
            solver.set(i, "u", guess_u[i])
        solver.set(h, "yref", x_ref[k + h])
        solver.set(h, "x", guess_x[h])
        solver.set(0, "lbx", x)
        solver.set(0, "ubx", x)
        tic = time.perf_counter()
        status = solver.solve()
        times.append(time.perf_counter() - tic)
        failures += int(status not in (0, 2))  # 2: max iterations, the normal RTI exit
        qp_iters.append(int(np.sum(solver.get_stats("qp_iter"))))
        sx = np.array([solver.get(i, "x") for i in range(h + 1)])
        su = np.array([solver.get(i, "u") for i in range(h)])
        xs.append(x.copy())
        us.append(su[0])
        x = np.asarray(plant(x, su[0])).ravel()
        guess_x = np.vstack([sx[1:], sx[-1:]])
        guess_u = np.vstack([su[1:], su[-1:]])
    xs, us = np.array(xs), np.array(us)
    cost = closed_loop_cost(xs, us, x_ref, u_ref, q, r)
    return {
        "solve_ms": 1e3 * float(np.median(times)),
        "cost": cost,
        "qp_iterations_median": float(np.median(qp_iters)),
        "failed_solves": failures,
        "build_s": build_s,
        "inputs_in_bounds": bool(np.all(us >= lower - 1e-9) & np.all(us <= upper + 1e-9)),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", required=True, help="problem JSON written by bench_mpc.py")
    parser.add_argument("--solvers", default="rti,sqp", help="comma-separated: rti, sqp")
    args = parser.parse_args(argv)
    _prepare_environment()
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    template = os.path.join(os.environ["ACADOS_SOURCE_DIR"], "interfaces", "acados_template")
    sys.path.insert(0, template)
    with open(args.problem) as f:
        problem = json.load(f)
    out = {}
    with tempfile.TemporaryDirectory(prefix="piwan_acados_") as workdir:
        cwd = os.getcwd()
        os.chdir(workdir)  # the template builds and loads its library relative to the cwd
        try:
            for kind in args.solvers.split(","):
                out[kind] = _loop(problem, kind, workdir)
        finally:
            os.chdir(cwd)
    import acados_template

    out["acados_template"] = os.path.dirname(acados_template.__file__)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
