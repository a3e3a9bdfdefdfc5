"""Files: writes that never leave a half-written file behind, and the compilation cache."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    The rename is atomic on POSIX, so readers see the old file or the new one, never a torn
    one; on any error the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def enable_compilation_cache() -> Path | None:
    """Persist compiled XLA programs between runs in ``$PIWAN_JAX_CACHE`` (default
    ``~/.cache/piwan_jax/xla``; ``PIWAN_JAX_CACHE=`` turns it off), so a second run skips
    most of its compile time. Called by the ``piwan`` command and the test suite, never on
    import. Returns the directory, or ``None`` when disabled or not writable."""
    import jax

    default = Path.home() / ".cache" / "piwan_jax" / "xla"
    directory = os.environ.get("PIWAN_JAX_CACHE", str(default))
    if not directory:
        return None
    try:
        Path(directory).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home only costs compile time
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return Path(directory)
