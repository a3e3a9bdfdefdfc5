"""Files and the terminal: writes that never leave a half-written file behind, progress bars,
and the persistent compilation cache."""

from __future__ import annotations

import atexit
import contextlib
import os
import re
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

from piwan_jax.base import hosts


def _umask() -> int:
    # os.umask can only be read by setting it; put it straight back.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def usual_mode(directory: bool = False) -> int:
    """The mode a plain ``open`` or ``mkdir`` would give: 0666 or 0777 less the umask
    (``mkstemp`` and ``mkdtemp`` create 0600 and 0700 instead)."""
    return (0o777 if directory else 0o666) & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    The rename is atomic on POSIX, so readers see the old file or the new one, never a torn
    one; on any error the temporary file is removed and ``path`` is left as it was. The file
    gets the usual permissions (0666 less the umask), not ``mkstemp``'s 0600. In a run over
    several processes only process 0 writes: elsewhere the temporary file lives in the
    system's temporary folder and is dropped, and nothing touches ``path``'s folder (which
    process 0 may be renaming).
    """
    path = Path(path)
    main = hosts.is_main()
    if main:
        path.parent.mkdir(parents=True, exist_ok=True)
    folder = path.parent if main else None
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=folder)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if main:
            os.chmod(tmp_path, usual_mode())
            os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_bytes(path: str | os.PathLike, blob: bytes) -> Path:
    """Write ``blob`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(blob)
    return Path(path)


def digest(path: str | os.PathLike) -> str:
    """SHA-256 of a file, or of a directory's files in path order (a ROS 2 bag, a model
    directory): what a record names to say which log it read or which model it scored."""
    import hashlib

    root = Path(path)
    if not root.exists():
        raise ValueError(f"nothing at {root} to take a checksum of")
    h = hashlib.sha256()
    for file in sorted(root.rglob("*")) if root.is_dir() else [root]:
        if file.is_file():
            h.update(file.read_bytes())
    return h.hexdigest()


class _Silent:
    def update(self, n):
        pass

    def close(self):
        pass


def progress_bar(total: int, desc: str, enabled: bool, unit: str = "episode"):
    """A tqdm bar over ``total`` units, or an object with the same two methods that prints
    nothing when ``enabled`` is false (or on any process but 0 of a multi-process run)."""
    if enabled and hosts.is_main():
        try:
            from tqdm.auto import tqdm

            return tqdm(total=total, desc=desc, unit=unit, leave=False)
        except ImportError:  # pragma: no cover - tqdm is a dependency
            pass
    return _Silent()


# XLA:CPU (jaxlib 0.10.1) records the LLVM *tuning* attributes +prefer-no-gather and
# +prefer-no-scatter among the "features" of every executable it writes to the persistent
# cache, and its AOT loader then checks them against the host's ISA features, which never
# list them. Every cache hit logs one multi-kilobyte error line per attribute ("... could
# lead to execution errors such as SIGILL") although the executable was built on this very
# machine and runs correctly. Open upstream: openxla/xla#44565, jax-ml/jax#38445. Only these
# lines are dropped; every other line written to stderr passes through unchanged.
_SPURIOUS_AOT = re.compile(rb"cpu_aot_loader\.cc:\d+\] .*Target machine feature \+prefer-no-")
_filter_lock = threading.Lock()
_filter: dict = {}


def _pump(read_fd: int, out_fd: int) -> None:
    with os.fdopen(read_fd, "rb", buffering=0) as pipe:
        pending = b""
        while True:
            chunk = pipe.read(65536)
            if not chunk:
                break
            pending += chunk
            *lines, pending = pending.split(b"\n")
            kept = [line + b"\n" for line in lines if not _SPURIOUS_AOT.search(line)]
            if kept:
                os.write(out_fd, b"".join(kept))
        if pending and not _SPURIOUS_AOT.search(pending):
            os.write(out_fd, pending)


def _restore_stderr() -> None:
    with _filter_lock:
        if not _filter:
            return
        os.dup2(_filter["stderr"], 2)  # closes the pipe's last write end: the pump sees EOF
        _filter["thread"].join(timeout=5.0)
        os.close(_filter["stderr"])
        _filter.clear()


def silence_spurious_cache_warnings() -> None:
    """Drop exactly XLA's spurious ``+prefer-no-gather/-scatter`` cache-load errors from
    this process's stderr (see the comment above); idempotent. stderr passes through a pipe
    whose reader forwards every other line, and is restored (flushed) at exit."""
    with _filter_lock:
        if _filter:
            return
        try:
            original = os.dup(2)
            read_fd, write_fd = os.pipe()
        except OSError:  # no stderr to filter
            return
        thread = threading.Thread(target=_pump, args=(read_fd, original), daemon=True)
        thread.start()
        os.dup2(write_fd, 2)
        os.close(write_fd)
        _filter.update(stderr=original, thread=thread)
    atexit.register(_restore_stderr)


def enable_compilation_cache(*, quiet: bool = True) -> Path | None:
    """Persist compiled XLA programs between runs in ``$PIWAN_JAX_CACHE`` (default
    ``~/.cache/piwan_jax/xla``; ``PIWAN_JAX_CACHE=`` turns it off), so a second run skips
    most of its compile time. Called by the ``piwan`` command and the test suite, never on
    import. ``quiet`` drops XLA's spurious cache-load errors (``silence_spurious_cache_warnings``).
    Returns the directory, or ``None`` when disabled or not writable."""
    import jax

    default = Path.home() / ".cache" / "piwan_jax" / "xla"
    directory = os.environ.get("PIWAN_JAX_CACHE", str(default))
    if not directory:
        return None
    try:
        Path(directory).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home only costs compile time
    if quiet:
        silence_spurious_cache_warnings()
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return Path(directory)


# XLA:CPU's older (non-MLIR) fusion emitters: the command's closed loops compile in about
# 0.8-0.9x the time and run as fast or faster (fast_compile_cpu; docs/benchmarks.md).
FAST_COMPILE_XLA_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _add_xla_flags(flags: list[str]) -> None:
    """Append ``flags`` to ``XLA_FLAGS`` (the library's one write of the environment, made
    when a user or the command asks for a CPU setting)."""
    os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *flags]).strip()


def _backend_started() -> bool:
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def fast_compile_cpu() -> None:
    """Set XLA:CPU up to compile fast (``FAST_COMPILE_XLA_FLAG``): what a command that
    compiles its closed loops and flies them for seconds wants. The ``piwan`` command and the
    test suite call it; the library never does on import, and ``PIWAN_XLA_DEFAULTS=1`` keeps
    the command on XLA's defaults. Must be called before JAX's CPU backend starts (XLA reads
    its flags then): a later call raises a ``ValueError``, unless the flag is set already. A
    value the user gave the flag in ``XLA_FLAGS`` wins."""
    if FAST_COMPILE_XLA_FLAG.split("=")[0] in os.environ.get("XLA_FLAGS", ""):
        return
    if _backend_started():
        raise ValueError(
            "fast_compile_cpu() must run before JAX's backend starts (before the first jax "
            f"array or jit call); call it first thing, or set XLA_FLAGS={FAST_COMPILE_XLA_FLAG!r}"
            " yourself"
        )
    _add_xla_flags([FAST_COMPILE_XLA_FLAG])


LOW_LATENCY_XLA_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def low_latency_cpu() -> None:
    """Set up the CPU runtime for one small solve per call (a control loop flying one
    vehicle): XLA:CPU schedules the kernels of a program one after another instead of handing
    independent ones to its worker threads (``LOW_LATENCY_XLA_FLAG``), and a call runs on the
    calling thread (``jax_cpu_enable_async_dispatch=False``). On this project's CPU a
    single-problem MPC solve then makes no context switch (4.75 per call before) and runs
    about 15 % faster (``experiments/bench_mpc.py``); batched sweeps gain nothing from it.
    Must be called before JAX's CPU backend starts (before the first array is made): XLA
    reads its flags then, so a later call raises a ``ValueError`` that says so."""
    import jax

    if _backend_started():
        flags = os.environ.get("XLA_FLAGS", "")
        if LOW_LATENCY_XLA_FLAG in flags and not jax.config.values["jax_cpu_enable_async_dispatch"]:
            return  # already set up before the backend started
        raise ValueError(
            "low_latency_cpu() must run before JAX's backend starts (before the first jax "
            "array or jit call); call it first thing, or set XLA_FLAGS="
            f"{LOW_LATENCY_XLA_FLAG!r} and jax_cpu_enable_async_dispatch=False yourself"
        )
    if LOW_LATENCY_XLA_FLAG not in os.environ.get("XLA_FLAGS", ""):
        _add_xla_flags([LOW_LATENCY_XLA_FLAG])
    jax.config.update("jax_cpu_enable_async_dispatch", False)
