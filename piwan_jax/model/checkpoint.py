"""Trained models on disk: orbax arrays plus a ``model.json`` sidecar.

A model directory holds the best-validation parameters of every training seed (leading
axis), the input/output normaliser, and a sidecar with the model spec, the training config,
the dataset's hash, the package version and the command that produced it. Reads restore into
an abstract target built from the sidecar, so a mismatched or truncated checkpoint fails with
a clear ``ValueError``.

Writes swap a complete new directory in with renames that never leave the model without a
readable version: the new model is written to a temporary name beside the target, the old
one is renamed aside (``.NAME.old``), the new one renamed in, the old one removed. A reader
that finds no ``NAME`` but the aside copy (the instant between two renames) reads the aside
copy, so it always sees the old model or the new one, never nothing.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import jax
from flax import struct

from piwan_jax.base import hosts, pytrees
from piwan_jax.base import io as io_lib
from piwan_jax.model import networks as models

MODEL_FORMAT = 1


@struct.dataclass
class TrainedModel:
    """A trained variant: parameters of every seed (leading axis), normaliser and metadata."""

    params: dict  # leaves with a leading (S,) seed axis
    norm: models.Normalizer
    spec: models.ModelSpec = struct.field(pytree_node=False)
    meta: str = struct.field(pytree_node=False, default="{}")  # the JSON sidecar

    @property
    def aero(self) -> str:
        """The plant aerodynamics of the data it was trained on (``"basic"`` where the
        sidecar does not say: every model before ``aero`` existed)."""
        return str(json.loads(self.meta or "{}").get("aero", "basic"))

    @property
    def rate_loop(self) -> str:
        """The plant's body-rate loop of the data it was trained on (``"p"`` where the
        sidecar does not say: every model before the PID existed)."""
        return str(json.loads(self.meta or "{}").get("rate_loop", "p"))

    @property
    def seeds(self) -> int:
        return int(jax.tree.leaves(self.params)[0].shape[0])

    def seed_params(self, i: int):
        return pytrees.index(self.params, i)

    def predict(self, windows: jax.Array, seed: int = 0) -> jax.Array:
        """Predicted ``v'`` ``(M, 3)`` for windows ``(M, T, 11)`` with one seed's model."""
        params = self.seed_params(seed)
        return jax.vmap(lambda w: models.predict(self.spec, params, self.norm, w))(windows)


def _aside(directory: Path) -> Path:
    return directory.with_name(f".{directory.name}.old")


def _swap_in(tmp: Path, directory: Path, old: Path) -> None:
    for path in (tmp, *tmp.rglob("*")):
        path.chmod(io_lib.usual_mode(directory=path.is_dir()))
    if old.exists():
        if directory.exists():
            shutil.rmtree(old)  # a leftover of an interrupted swap; the name is intact
        else:
            old.rename(directory)  # an interrupted swap left only the aside copy
    if directory.exists():
        directory.rename(old)
        tmp.rename(directory)
        shutil.rmtree(old)
    else:
        tmp.rename(directory)


def save_model(directory, spec: models.ModelSpec, params, norm, meta: dict) -> Path:
    """Write ``directory`` (orbax arrays + ``model.json``; ``meta`` must say ``seeds``,
    the size of the parameters' leading axis), swapped in as the module notes describe;
    files and folders get the usual permissions (the umask's). Over several processes every
    process calls it: orbax writes the arrays collectively, process 0 the sidecar and the
    swap, and every process returns once the new model is in place."""
    import orbax.checkpoint as ocp

    directory = Path(directory).resolve()
    directory.parent.mkdir(parents=True, exist_ok=True)
    main = hosts.is_main()
    if hosts.count() == 1:
        tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    else:
        # orbax saves collectively: every process names the same temporary directory.
        tmp = directory.with_name(f".{directory.name}.{hosts.shared_token():08x}")
        if main:
            tmp.mkdir()
        hosts.barrier(f"save_model:{tmp.name}:made")
    old = _aside(directory)
    try:
        with ocp.StandardCheckpointer() as ckpt:
            ckpt.save(tmp / "arrays", hosts.replicated({"params": params, "norm": norm}))
        sidecar = dict(meta)
        sidecar.update(format=MODEL_FORMAT, spec=spec.to_dict())
        io_lib.write_text(tmp / "model.json", json.dumps(sidecar, indent=1, sort_keys=True))
        if main:  # the swap is process 0's; the others wait for it below
            _swap_in(tmp, directory, old)
    finally:
        if main and tmp.exists():
            shutil.rmtree(tmp)
    hosts.barrier(f"save_model:{tmp.name}:done")
    return directory


def load_model(directory) -> TrainedModel:
    """Read a model written by ``save_model`` / ``piwan train`` (restored into an abstract
    target built from its own sidecar, so shapes and dtypes are checked); see the module
    notes for a swap in progress."""
    directory = Path(directory)
    for _ in range(3):  # a swap in progress moves the model between two names
        if directory.is_dir():
            break
        if _aside(directory).is_dir():
            try:
                return _load(_aside(directory))
            except ValueError:
                continue  # the aside copy went away under us: look again
    else:
        raise ValueError(f"no model directory at {directory}: train one with `piwan train`")
    return _load(directory)


def _load(directory: Path) -> TrainedModel:
    import orbax.checkpoint as ocp

    sidecar = directory / "model.json"
    if not directory.is_dir():
        raise ValueError(f"no model directory at {directory}: train one with `piwan train`")
    if not sidecar.is_file() or not (directory / "arrays").is_dir():
        raise ValueError(f"{directory} is not a piwan_jax model (model.json or arrays/ missing)")
    try:
        meta = json.loads(sidecar.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{sidecar} is corrupt ({err})") from err
    if meta.get("format") != MODEL_FORMAT:
        raise ValueError(
            f"{directory} has model format {meta.get('format')}; this piwan_jax reads "
            f"{MODEL_FORMAT}: retrain it with `piwan train`"
        )
    spec = models.ModelSpec.from_dict(meta["spec"])
    seeds = int(meta["seeds"])
    # Shapes only: initialising the network for real would compile its init (seconds, most of
    # a warm `piwan track`); abstract evaluation traces it and allocates nothing.
    one = jax.eval_shape(lambda: models.init(spec, jax.random.PRNGKey(0)))
    abstract = {
        "params": jax.tree.map(lambda a: jax.ShapeDtypeStruct((seeds, *a.shape), a.dtype), one),
        "norm": jax.tree.map(ocp.utils.to_shape_dtype_struct, models.Normalizer.identity()),
    }
    try:
        with ocp.StandardCheckpointer() as ckpt:
            restored = ckpt.restore((directory / "arrays").resolve(), abstract)
    except Exception as err:  # noqa: BLE001 - any orbax failure means a bad checkpoint
        raise ValueError(
            f"{directory} could not be restored ({type(err).__name__}: {err})"
        ) from err
    return TrainedModel(
        params=restored["params"], norm=restored["norm"], spec=spec, meta=json.dumps(meta)
    )
