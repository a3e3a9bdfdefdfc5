"""Several processes: two joined on localhost give the one-process results, write every
file once and print once; bad setups end with one line within the timeout."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from piwan_jax.base import hosts, io

SCRIPT = Path(__file__).with_name("_two_process_run.py")
PIWAN = [sys.executable, "-m", "piwan_jax.cli"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)  # one device per process
    return env


def _together(commands, timeout=400):
    """Start every command at once; their (returncode, stdout, stderr). Output goes to files,
    not pipes: a process blocked on a full pipe would stall the collectives of the others."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        files = [(Path(tmp, f"{i}.out"), Path(tmp, f"{i}.err")) for i in range(len(commands))]
        procs = []
        try:
            for c, (out, err) in zip(commands, files, strict=True):
                with open(out, "w") as o, open(err, "w") as e:
                    procs.append(subprocess.Popen(c, env=_env(), stdout=o, stderr=e, text=True))
            deadline = time.monotonic() + timeout
            codes = [p.wait(timeout=max(1.0, deadline - time.monotonic())) for p in procs]
        finally:
            for p in procs:
                p.kill()
        return [
            (rc, out.read_text(), err.read_text())
            for rc, (out, err) in zip(codes, files, strict=True)
        ]


def _joined(i, n, port, timeout="60"):
    return ["--coordinator", f"127.0.0.1:{port}", "--processes", str(n), "--process-id",
            str(i), "--join-timeout", timeout]  # fmt: skip


def _last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_two_processes_on_localhost_match_one_process(tmp_path):
    port = _free_port()
    alone = _together([[sys.executable, str(SCRIPT), "--out", str(tmp_path / "alone")]])
    args = [
        "--coordinator",
        f"127.0.0.1:{port}",
        "--processes",
        "2",
        "--out",
        str(tmp_path / "two"),
    ]
    pair = _together([[sys.executable, str(SCRIPT), *args, "--process-id", str(i)] for i in (0, 1)])
    codes = [rc for rc, _, _ in alone + pair]
    assert codes == [0, 0, 0], "\n---\n".join(err[-2500:] for _, _, err in alone + pair)
    one = _last_json(alone[0][1])
    assert one["processes"] == 1 and one["devices"] == 1
    for i, (_, out, _) in enumerate(pair):
        got = _last_json(out)
        assert got["process"] == i and got["processes"] == 2 and got["devices"] == 2
        assert got["train_devices"] == 2  # the training state lived on both processes
        np.testing.assert_allclose(got["sweep"], one["sweep"], rtol=1e-5, atol=1e-5)
        for a, b in zip(got["params"], one["params"], strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        # the collective checkpoints hold what was trained, read back by every process:
        # the model directory, and the resumable state a rerun resumes from (no new epoch)
        for key in ("restored", "resumed"):
            for a, b in zip(got[key], got["params"], strict=True):
                np.testing.assert_array_equal(a, b)
    # both processes asked to write the file; process 0 did, and nothing else was left
    assert json.loads((tmp_path / "two" / "written.json").read_text()) == {"by_process": 0}
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["model", "work", "written.json"]
    assert (tmp_path / "two" / "work" / "history.json").is_file()


@pytest.mark.slow
def test_the_command_over_two_processes_writes_and_prints_once(tmp_path):
    sweep = ["sweep", "--backend", "jax", "--controllers", "nom", "--trajectories", "circle",
             "--wind-x", "0,3", "--wind-y", "0", "--seconds", "0.5", "--json"]  # fmt: skip
    port = _free_port()
    runs = _together(
        [[*PIWAN, *_joined(i, 2, port), *sweep, "--out", str(tmp_path / f"p{i}")] for i in (0, 1)]
        + [[*PIWAN, *sweep, "--out", str(tmp_path / "alone")]]
    )  # fmt: skip
    for rc, _, err in runs:
        assert rc == 0, err[-3000:]
    (_, out0, _), (_, out1, _), (_, alone, _) = runs
    assert out1 == ""  # only process 0 prints the answer...
    assert not (tmp_path / "p1").exists() or not any((tmp_path / "p1").iterdir())  # ...and writes
    assert json.loads(out0)["out"] == str(tmp_path / "p0")
    two = json.loads((tmp_path / "p0" / "sweep.json").read_text())
    one = json.loads((tmp_path / "alone" / "sweep.json").read_text())
    np.testing.assert_allclose(two["rmse"]["nom"], one["rmse"]["nom"], rtol=1e-5)


@pytest.mark.slow
def test_bad_setups_end_with_one_line_within_the_timeout():
    track = ["track", "--backend", "jax", "--seconds", "0.1"]
    port = _free_port()
    start = time.monotonic()
    [(rc, out, err)] = _together([[*PIWAN, *_joined(1, 2, port, "3"), *track]], timeout=60)
    elapsed = time.monotonic() - start
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2 and out == "" and len(lines) == 1, err
    assert lines[0].startswith("piwan: error: no coordinator answered") and "3 s" in lines[0]
    assert elapsed < 3 + 30, elapsed  # the timeout, plus starting Python and importing JAX
    # counts that disagree: refused on both sides, before JAX's runtime starts
    port = _free_port()
    runs = _together(
        [[*PIWAN, *_joined(i, n, port, "20"), *track] for i, n in ((0, 2), (1, 3))],
        timeout=60,
    )  # fmt: skip
    for rc, _, err in runs:
        lines = [line for line in err.splitlines() if line.strip()]
        assert rc == 2 and len(lines) == 1, err
        assert "was started with --processes 3, process 0 with 2" in lines[0]
    # a process that never comes: process 0 names it
    port = _free_port()
    [(rc, _, err)] = _together([[*PIWAN, *_joined(0, 3, port, "2"), *track]], timeout=60)
    assert rc == 2 and "missing process ids [1, 2]" in err, err


def test_one_process_is_the_default_and_bad_joins_are_refused(tmp_path, monkeypatch):
    assert hosts.count() == 1 and hosts.index() == 0 and hosts.is_main()
    tree = {"a": np.arange(3.0)}
    assert hosts.gather(tree) is tree and hosts.replicated(tree) is tree
    hosts.barrier("nothing to wait for")
    hosts.join(None, 1, 0)  # a run of one process: nothing to join
    for args, words in (
        (("localhost", 2, 0), "HOST:PORT"),
        (("localhost:99999", 2, 0), "HOST:PORT"),
        (("127.0.0.1:1", 2, 2), "process id must be in 0..1"),
        (("127.0.0.1:1", 0, 0), "positive count"),
    ):
        with pytest.raises(ValueError, match=words):
            hosts.join(*args)
    with pytest.raises(ValueError, match="timeout must be positive"):
        hosts.join("127.0.0.1:1", 2, 1, timeout_s=0)
    # a process other than 0 writes nothing, makes no folder and leaves no temporary file
    monkeypatch.setattr(hosts, "is_main", lambda: False)
    io.write_text(tmp_path / "new" / "x.json", "{}")
    assert list(tmp_path.iterdir()) == []
