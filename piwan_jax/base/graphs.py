"""Exported episode graphs: a traced and lowered graph stored on disk, so that a second run
of the same command skips Python tracing (seconds for an MJX episode) as the persistent
compilation cache skips XLA compilation.

``call(name, fn, args, static=...)`` runs the jitted ``fn(*args)``. When a graph directory
is enabled (``enable``; the ``piwan`` command enables ``<compilation cache>/../exported``),
the graph is exported once with ``jax.export`` and read back on later calls. The file's key
covers everything the graph depends on: the package's own source files (their SHA-256), the
jax, jaxlib and mujoco versions, the pytree structure of ``args`` with every static field
(pickled), every leaf's shape, dtype and weak type, and ``static`` (the closure's own
settings, e.g. the step count and the hooks). ``Exported.call`` checks the structure again, so
a graph never runs on arguments it was not traced for. Any failure to export, read or call a
stored graph falls back to the plain jitted call. Nothing is written unless enabled.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import pickle
from pathlib import Path

import jax

from piwan_jax.base import defaults
from piwan_jax.base import io as io_lib

_STATE: dict = {"dir": None}
_CALLABLES: dict = {}  # key -> jitted Exported.call, per process


def enable(directory) -> Path | None:
    """Store exported graphs under ``directory`` (``None`` turns it off)."""
    if directory is None:
        _STATE["dir"] = None
        return None
    path = Path(directory)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        _STATE["dir"] = None
        return None
    _STATE["dir"] = path
    return path


def directory() -> Path | None:
    return _STATE["dir"]


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    root = Path(__file__).resolve().parents[1]  # the whole package: any module may change a graph
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _versions() -> str:
    out = [defaults.VERSION, jax.__version__]
    for dist in ("jaxlib", "mujoco", "mujoco-mjx"):
        try:
            out.append(importlib.metadata.version(dist))
        except importlib.metadata.PackageNotFoundError:
            out.append("-")
    return ",".join(out)


def key(name: str, args, static) -> str | None:
    """The graph's key, or ``None`` when the arguments cannot be keyed (then no file)."""
    leaves, tree = jax.tree.flatten(args)
    try:
        structure = pickle.dumps(tree)
        # ``static`` is keyed by its repr; a local class (a hook written inside a function)
        # or a lambda could change its code and keep its repr, so such settings, which do not
        # pickle, get no stored graph either.
        pickle.dumps(static)
    except Exception:  # noqa: BLE001 - an unpicklable static field: no stored graph
        return None
    h = hashlib.sha256()
    for part in (name, _versions(), _source_digest(), repr(static), jax.default_backend()):
        h.update(part.encode())
        h.update(b"\0")
    h.update(structure)
    for leaf in leaves:
        aval = jax.typeof(leaf)
        h.update(f"{aval.shape}{aval.dtype}{getattr(aval, 'weak_type', False)};".encode())
    return h.hexdigest()


def _flat(fn, in_tree, box: dict):
    """``fn`` on the flat leaves of its arguments, returning flat leaves: ``jax.export``
    serialises arrays, not this package's pytree types; the output structure is recorded
    in ``box`` while tracing and stored beside the graph."""

    def flat(*leaves):
        out = fn(*jax.tree.unflatten(in_tree, leaves))
        out_leaves, box["out_tree"] = jax.tree.flatten(out)
        return out_leaves

    return jax.jit(flat)


def _load_or_export(path: Path, fn, leaves, in_tree):
    if path.is_file():
        try:
            stored = pickle.loads(path.read_bytes())  # our own cache directory
            return jax.export.deserialize(bytearray(stored["graph"])), stored["out_tree"]
        except Exception:  # noqa: BLE001 - a torn or foreign file: export it again
            pass
    box: dict = {}
    exported = jax.export.export(_flat(fn, in_tree, box))(*leaves)
    blob = pickle.dumps({"graph": bytes(exported.serialize()), "out_tree": box["out_tree"]})
    io_lib.write_bytes(path, blob)
    return exported, box["out_tree"]


def _committed(leaf):
    """``leaf`` committed to its device (the default one for a host value): the jitted
    ``Exported.call`` compiles again for a committed argument where it was first called with
    an uncommitted one, as a loop that feeds a graph its own outputs does (``tuning.tune``)."""
    if not isinstance(leaf, jax.Array):
        return jax.device_put(leaf, jax.devices()[0])
    devices = leaf.devices()
    return jax.device_put(leaf, next(iter(devices))) if len(devices) == 1 else leaf


def call(name: str, fn, args, *, static=()):
    """``fn(*args)`` (``fn`` jitted), through a stored graph when enabled (module notes)."""
    folder = directory()
    k = None if folder is None else key(name, args, static)
    if k is None:
        return fn(*args)
    leaves, in_tree = jax.tree.flatten(args)
    try:
        entry = _CALLABLES.get(k)
        if entry is None:
            path = folder / f"{name}-{k[:40]}.jaxexport"
            exported, out_tree = _load_or_export(path, fn, leaves, in_tree)
            entry = (jax.jit(exported.call), out_tree)
            _CALLABLES[k] = entry
        runner, out_tree = entry
        return jax.tree.unflatten(out_tree, runner(*map(_committed, leaves)))
    except Exception:  # noqa: BLE001 - export is an optimisation: never its failure
        _CALLABLES.pop(k, None)
        return fn(*args)
