"""The ``piwan`` command. Nothing in the library imports this module."""

from __future__ import annotations

import argparse
import os
import sys

from piwan_jax.base import defaults
from piwan_jax.cli.common import _add_aero_args, _Parser, _positive
from piwan_jax.cli.data import _setup_collect, _setup_import_csv
from piwan_jax.cli.evaluate import _setup_evaluate, _setup_reproduce, _setup_sweep
from piwan_jax.cli.fly import _setup_demo, _setup_fly, _setup_track
from piwan_jax.cli.learn import _setup_identify, _setup_train

_SEVERAL_PROCESSES = """\
several processes:
  Start the same command in every process, each with its own --process-id, e.g. two on
  this machine:
    piwan --coordinator 127.0.0.1:4321 --processes 2 --process-id 0 sweep --out runs/s &
    piwan --coordinator 127.0.0.1:4321 --processes 2 --process-id 1 sweep --out runs/s
  Sweeps and training split their batch over every process's devices; orbax checkpoints
  are saved collectively (a folder every process can reach); every other file (datasets,
  JSON, figures, reports), the printed answer and the progress bars come from process 0
  only. Processes that disagree about --processes or --process-id, or that do not all join
  within --join-timeout seconds, end with one error line."""


def _env_int(name: str, default: int) -> int:
    text = os.environ.get(name)
    try:
        return default if text in (None, "") else int(text)
    except ValueError:
        raise SystemExit(f"piwan: error: {name} must be a whole number, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="piwan",
        description="PI-WAN in JAX: learned quadrotor dynamics under wind.",
        epilog=_SEVERAL_PROCESSES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    hosts_group = parser.add_argument_group(
        "several processes", "join a run over several processes before COMMAND (see below)"
    )
    hosts_group.add_argument(
        "--coordinator", metavar="HOST:PORT", default=os.environ.get("PIWAN_COORDINATOR"),
        help="process 0's address, reachable from every process (env PIWAN_COORDINATOR)",
    )  # fmt: skip
    hosts_group.add_argument(
        "--processes", type=int, metavar="N", default=_env_int("PIWAN_PROCESSES", 1),
        help="how many processes the run has (env PIWAN_PROCESSES; default 1)",
    )  # fmt: skip
    hosts_group.add_argument(
        "--process-id", type=int, metavar="I", default=_env_int("PIWAN_PROCESS_ID", 0),
        help="this process's id, 0 to N-1; 0 is the coordinator (env PIWAN_PROCESS_ID)",
    )  # fmt: skip
    hosts_group.add_argument(
        "--join-timeout", type=_positive, metavar="S", default=defaults.JOIN_TIMEOUT_S,
        help="seconds for every process to join before the run is refused (default "
        f"{defaults.JOIN_TIMEOUT_S:g})",
    )  # fmt: skip
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for setup in (
        _setup_demo,
        _setup_fly,
        _setup_track,
        _setup_collect,
        _setup_import_csv,
        _setup_train,
        _setup_identify,
        _setup_reproduce,
        _setup_sweep,
        _setup_evaluate,
    ):
        setup(sub)
    _add_aero_args(sub)
    return parser


def _interrupt(signum, frame):
    # SIGTERM (a scheduler's kill, `timeout`) unwinds like Ctrl-C, so checkpoints already
    # written stay valid and the message below says how to resume.
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from piwan_jax.base import graphs, hosts, io, notices

    notices.show_plainly()  # a fallback's notice: its text alone on stderr
    if os.environ.get("PIWAN_XLA_DEFAULTS", "0") != "1":
        try:
            io.fast_compile_cpu()  # compiles in 0.8-0.9x the time, runs as fast
        except ValueError:
            pass  # main() called in a process whose JAX backend runs already: its flags stay
    if args.processes != 1 or args.coordinator is not None:
        try:
            if args.processes > 1 and args.coordinator is None:
                raise hosts.SetupError("--processes above 1 needs --coordinator HOST:PORT")
            hosts.join(
                args.coordinator, args.processes, args.process_id, timeout_s=args.join_timeout
            )
        except hosts.SetupError as err:
            print(f"piwan: error: {err}", file=sys.stderr)
            return 2
    cache = io.enable_compilation_cache()  # here, not on import: no side effects there
    previous_graphs = graphs.directory()
    # Stored graphs are one process's: over several, every process traces its own.
    several = hosts.count() > 1
    if cache is not None and os.environ.get("PIWAN_EXPORTED", "1") != "0" and not several:
        graphs.enable(cache.parent / "exported")  # traced episode graphs, beside the cache
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return args.func(args)
    except ValueError as err:
        # The library's boundary checks raise ValueError with the fix in the message.
        message = " ".join(str(err).split())  # one line, whatever the cause's formatting
        print(f"piwan {args.command}: error: {message}", file=sys.stderr)
        return 2
    except FloatingPointError as err:
        print(f"piwan {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        hint = {
            "train": "rerun the same command to resume from the last finished epoch",
            "reproduce": "rerun the same command: finished stages are reused",
        }.get(args.command, "nothing was written")
        print(f"piwan {args.command}: interrupted; {hint}", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        graphs.enable(previous_graphs)  # a command's setting ends with it
