"""Several processes in one run: joining them, which one writes, and gathering results.

A run over several processes (several hosts, or several processes on one machine) starts
the same command in every process with the same coordinator address and process count and
each its own id (``piwan --coordinator HOST:PORT --processes N --process-id I COMMAND``, or
``join`` from Python). ``jax.devices()`` then lists every process's devices, sweeps and
training split their batch across all of them (``piwan_jax.base.sharding``), and:

* every process ends with the whole result (``gather``), so the code after a sweep is the
  same as on one process;
* orbax checkpoints are written collectively, as orbax expects (every process calls save
  with the same path);
* every other file (datasets, JSON, figures, reports) is written by process 0 only, and
  progress bars and printed tables come from process 0 only.

``jax.distributed.initialize`` ends a process that cannot reach its coordinator with a
C++ abort and a stack trace, and it accepts processes that disagree about the process count.
``join`` therefore first meets the other processes on the coordinator's port with a plain
TCP handshake that checks the count and the ids, and ends a bad setup with one
``SetupError`` line within ``timeout_s``; only then does it start JAX's distributed runtime
(on the same port, now free).
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time

import jax
import numpy as np

from piwan_jax.base import defaults

DEFAULT_TIMEOUT_S = defaults.JOIN_TIMEOUT_S  # s, for the processes to meet and JAX to start
_POLL_S = 0.2  # s between attempts to reach a coordinator that is not listening yet


class SetupError(ValueError):
    """The processes of a run could not be joined (the message says why and what to fix)."""


def count() -> int:
    """How many processes this run has (1 unless ``jax.distributed`` was initialised; asking
    does not start JAX's backend)."""
    return jax.process_count() if jax.distributed.is_initialized() else 1


def index() -> int:
    """This process's id (0 on one process)."""
    return jax.process_index() if jax.distributed.is_initialized() else 0


def is_main() -> bool:
    """Whether this process writes files and prints (process 0, or the only one)."""
    return index() == 0


def _address(coordinator: str) -> tuple[str, int]:
    host, sep, port = str(coordinator).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SetupError(
            f"coordinator must be HOST:PORT (e.g. 127.0.0.1:4321), got {coordinator!r}"
        )
    return host.strip("[]"), int(port)


def _send(conn: socket.socket, message: dict) -> None:
    conn.sendall((json.dumps(message) + "\n").encode())


def _receive(conn: socket.socket, deadline: float) -> dict:
    data = b""
    while not data.endswith(b"\n"):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError
        conn.settimeout(remaining)
        chunk = conn.recv(4096)
        if not chunk:
            raise ConnectionError("closed")
        data += chunk
    try:
        message = json.loads(data)
    except ValueError as err:
        raise ConnectionError("not a piwan process") from err
    if not isinstance(message, dict):
        raise ConnectionError("not a piwan process")
    return message


def _host(port: int, processes: int, deadline: float, timeout_s: float) -> None:
    """Process 0: wait for the other ``processes - 1`` and check what each was told."""
    try:
        server = socket.create_server(("", port))
    except OSError as err:
        raise SetupError(
            f"process 0 cannot listen on port {port} ({err.strerror}): choose a free port "
            "in --coordinator"
        ) from None
    peers: dict[int, socket.socket] = {}  # process id -> its connection
    refused: list[socket.socket] = []  # the connection whose hello was wrong
    problem = None
    try:
        while len(peers) < processes - 1 and problem is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                missing = sorted(set(range(1, processes)) - set(peers))
                problem = (
                    f"{len(peers)} of the {processes - 1} other processes joined within "
                    f"{timeout_s:g} s (missing process ids {missing}): start every process "
                    "with the same --coordinator and --processes, each with its own "
                    "--process-id"
                )
                break
            server.settimeout(remaining)
            try:
                conn, _ = server.accept()
            except (TimeoutError, OSError):
                continue  # the deadline is checked above
            try:
                hello = _receive(conn, min(deadline, time.monotonic() + 5.0))
            except (TimeoutError, ConnectionError, OSError):
                conn.close()  # a stray connection; keep waiting for the real ones
                continue
            n, i = hello.get("processes"), hello.get("process_id")
            if n != processes:
                problem = (
                    f"process {i} was started with --processes {n}, process 0 with "
                    f"{processes}: give every process the same count"
                )
            elif not isinstance(i, int) or not 0 < i < processes or i in peers:
                problem = (
                    f"process id {i} is {'taken' if i in peers else 'out of range'}: give "
                    f"each process its own --process-id from 1 to {processes - 1} "
                    "(0 is the coordinator's)"
                )
            if problem is None:
                peers[i] = conn
            else:
                refused.append(conn)
        for conn in [*peers.values(), *refused]:
            try:
                _send(conn, {"error": problem} if problem else {"ok": True})
            except OSError:
                pass
    finally:
        for conn in [*peers.values(), *refused]:
            conn.close()
        server.close()
    if problem:
        raise SetupError(problem)


def _join_host(host: str, port: int, processes: int, process_id: int, deadline: float,
               timeout_s: float) -> None:  # fmt: skip
    """Processes 1..N-1: reach process 0 (it may start later) and hear its verdict."""
    conn = None
    while conn is None:
        try:
            conn = socket.create_connection((host, port), timeout=_POLL_S * 5)
        except OSError:
            if time.monotonic() >= deadline:
                raise SetupError(
                    f"no coordinator answered at {host}:{port} within {timeout_s:g} s: start "
                    "process 0 with the same --coordinator (and check the address and port)"
                ) from None
            time.sleep(_POLL_S)
    try:
        _send(conn, {"processes": processes, "process_id": process_id})
        reply = _receive(conn, deadline)
    except TimeoutError:
        raise SetupError(
            f"the coordinator at {host}:{port} did not let the run start within "
            f"{timeout_s:g} s: some processes never joined (every one needs the same "
            "--coordinator and --processes, each its own --process-id)"
        ) from None
    except (ConnectionError, OSError):
        raise SetupError(
            f"{host}:{port} is not a piwan coordinator, or it ended the handshake: check "
            "--coordinator, and process 0's error"
        ) from None
    finally:
        conn.close()
    if reply.get("error"):
        raise SetupError(reply["error"])


def join(
    coordinator: str, processes: int, process_id: int, *, timeout_s: float = DEFAULT_TIMEOUT_S
) -> None:
    """Join this process to a run of ``processes`` processes coordinated by process 0 at
    ``coordinator`` (``HOST:PORT``, reachable from every process); call it before any other
    JAX computation. Raises ``SetupError`` (one line) when the processes disagree about the
    count or the ids, or do not all meet within ``timeout_s`` seconds."""
    if not isinstance(processes, int) or processes < 1:
        raise SetupError(f"processes must be a positive count, got {processes!r}")
    if not isinstance(process_id, int) or not 0 <= process_id < processes:
        raise SetupError(
            f"process id must be in 0..{processes - 1} for {processes} processes, "
            f"got {process_id!r}"
        )
    if not timeout_s > 0:
        raise SetupError(f"timeout must be positive seconds, got {timeout_s!r}")
    if processes == 1:
        return
    if jax.distributed.is_initialized():
        raise SetupError("this process already joined a run (jax.distributed is initialised)")
    host, port = _address(coordinator)
    deadline = time.monotonic() + timeout_s
    if process_id == 0:
        _host(port, processes, deadline, timeout_s)
    else:
        _join_host(host, port, processes, process_id, deadline, timeout_s)
    # Every process has been heard: JAX's runtime now comes up in well under the timeout.
    jax.distributed.initialize(
        f"{host}:{port}", processes, process_id,
        initialization_timeout=max(10, int(deadline - time.monotonic()) + 10),
    )  # fmt: skip
    # The CPU collectives (Gloo) print a line to stdout when they first connect; connect
    # them now, with stdout pointed at stderr, so `--json` output stays one JSON object.
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        barrier("piwan_jax.hosts.join")
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def gather(tree):
    """``tree`` with every array that spans other processes' devices replaced by the whole
    array, on every process (a no-op on one process)."""
    if count() == 1:
        return tree
    from jax.experimental import multihost_utils

    def whole(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            return jax.numpy.asarray(multihost_utils.process_allgather(a, tiled=True))
        return a

    return jax.tree.map(whole, tree)


def replicated(tree):
    """``tree`` (the same values on every process) as arrays replicated over every process's
    devices: what orbax saves collectively (a no-op on one process)."""
    if count() == 1:
        return tree
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    spec = NamedSharding(Mesh(np.asarray(jax.devices()), ("all",)), PartitionSpec())

    def one(a):
        return jax.make_array_from_process_local_data(spec, np.asarray(a))

    return jax.tree.map(one, gather(tree))


def barrier(name: str) -> None:
    """Wait until every process reaches the barrier ``name`` (a no-op on one process)."""
    if count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def from_main(value: int | None) -> int | None:
    """Process 0's ``value`` (a whole number or ``None``) on every process: for a decision
    read from the file system (the latest checkpoint step), which another process may see a
    moment earlier or later, and which must be the same everywhere."""
    if count() == 1:
        return value
    from jax.experimental import multihost_utils

    sent = np.int64(-1 if value is None else value)
    got = int(multihost_utils.broadcast_one_to_all(sent))
    return None if got < 0 else got


def shared_token() -> int:
    """A random number, the same on every process (process 0's draw)."""
    token = np.random.default_rng().integers(0, 2**31 - 1, dtype=np.int64)
    if count() == 1:
        return int(token)
    from jax.experimental import multihost_utils

    return int(multihost_utils.broadcast_one_to_all(np.int32(token)))
